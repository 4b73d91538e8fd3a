"""InfiniteVGGT's rolling memory with fixed shapes: key-diversity eviction and the per-layer budgets.

The reference (``Attention.eviction`` and ``Aggregator._calculate_dynamic_budgets``,
InfiniteVGGT) concatenates a layer's cache with the current frame's K/V (``[B, heads, T, D]``,
``T`` growing) and, when ``T`` exceeds the layer's budget, keeps:

* the *anchor*: the first call's tokens (the first frame), never evicted;
* of the *candidates* (every other token, the current frame's included), the ``budget - anchor``
  whose L2-normalised key is least similar to the candidates' mean normalised key, **per
  head** (each head keeps its own tokens), in stream order.

The frame then attends over what is kept. Each layer's budget is its share of one total,
``floor(softmax((1 - s) / temperature) * total)`` over the layers, ``s`` the layer's average
similarity score at its last eviction (0 before its first).

Here the work buffer has ``work`` static slots with ``[0, T)`` valid (``T`` traced), so
:func:`evict` returns ``[B, heads, store]`` indices of which the first ``new_length`` are the
kept slots of each head (ascending), and the budgets are traced int32 scalars inside a static
capacity (:func:`max_budget`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["NORM_EPS", "evict", "layer_budgets", "max_budget", "similarity_scores"]

Array = jax.Array

#: ``F.normalize``'s floor on the norm.
NORM_EPS = 1e-12


def similarity_scores(k_work: Array, total: Array, n_anchor: int) -> tuple[Array, Array, Array]:
    """The reference's per-head scores of the candidate slots ``[n_anchor, total)``.

    Args:
      k_work: ``[B, heads, W, D]`` keys; slots ``>= total`` hold anything (even NaN).
      total: int32 ``[]`` valid slots ``T``.
      n_anchor: anchor slots ``[0, n_anchor)`` (not candidates); static, or int32 ``[]``
        (OVGGT's protected prefix grows with its anchors).

    Returns:
      ``(scores [B, heads, W] float32, candidate [W] bool, mean_score [] float32)``: ``scores_j =
      k̂_j · mean_i(k̂_i)`` over candidates ``i`` (``k̂ = k / max(||k||, 1e-12)``), 0 off the
      candidates; ``mean_score`` their mean over batch, heads and candidates (the statistic the
      budgets read; 0 when there is no candidate).
    """
    b, h, w, _ = k_work.shape
    j = jnp.arange(w, dtype=jnp.int32)
    total = jnp.asarray(total, jnp.int32)
    candidate = (j >= n_anchor) & (j < total)
    k = k_work.astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(k * k, axis=-1, keepdims=True))
    k_hat = k / jnp.maximum(norm, NORM_EPS)
    k_hat = jnp.where(candidate[:, None], k_hat, 0.0)  # garbage (NaN) never read
    count = jnp.maximum(total - n_anchor, 1).astype(jnp.float32)
    mean = jnp.sum(k_hat, axis=2, keepdims=True) / count  # [B, heads, 1, D]
    scores = jnp.where(candidate, jnp.sum(k_hat * mean, axis=-1), 0.0)  # [B, heads, W]
    mean_score = jnp.sum(scores) / (count * (b * h))
    return scores, candidate, mean_score


def evict(k_work: Array, total: Array, n_anchor: int, budget: Array, store: int) -> tuple[Array, Array, Array, Array]:
    """The kept slots of one step (before the step's attention).

    Args:
      k_work: ``[B, heads, W, D]`` keys of the work buffer (the stored past at ``[0, T - N)``,
        the current call's keys after it); ``W >= store``.
      total: int32 ``[]`` valid slots ``T``.
      n_anchor: static anchor size (the first call's tokens, slots ``[0, n_anchor)``).
      budget: int32 ``[]`` the layer's budget this step (clipped to ``[n_anchor, store]``).
      store: static slots the result indexes.

    Returns:
      ``(idx [B, heads, store] int32, new_length int32 [], evicted bool [], mean_score float32 [])``:
      when ``T <= budget`` (or no candidate exists) ``idx = 0..store-1`` and ``new_length = T``;
      otherwise each head's first ``budget`` entries are its anchor slots and its ``budget -
      n_anchor`` least similar candidates, ascending, and ``new_length = budget``. Entries past
      ``new_length`` are valid slot numbers holding garbage. Exact score ties keep the lower slot
      (``lax.top_k``; ``torch.topk`` leaves ties unspecified).
    """
    b, h, w, _ = k_work.shape
    if not n_anchor <= store <= w:
        raise ValueError(f"need n_anchor <= store <= work slots, got {n_anchor}, {store}, {w}")
    total = jnp.asarray(total, jnp.int32)
    budget = jnp.clip(jnp.asarray(budget, jnp.int32), n_anchor, store)
    evicted = (total > budget) & (total > n_anchor)
    scores, candidate, mean_score = similarity_scores(k_work, total, n_anchor)
    neg = jnp.where(candidate, -scores, -jnp.inf)  # most diverse first
    _, top = lax.top_k(neg, store)  # [B, heads, store]
    r = jnp.arange(store, dtype=jnp.int32)
    chosen = jnp.where(r < budget - n_anchor, top.astype(jnp.int32), w)  # w: "not kept"
    anchors = jnp.broadcast_to(jnp.arange(n_anchor, dtype=jnp.int32), (b, h, n_anchor))
    kept = jnp.sort(jnp.concatenate([anchors, chosen], axis=-1), axis=-1)[..., :store]
    kept = jnp.minimum(kept, w - 1)
    idx = jnp.where(evicted, kept, jnp.broadcast_to(r, (b, h, store)))
    new_length = jnp.where(evicted, budget, total).astype(jnp.int32)
    return idx, new_length, evicted, mean_score


def layer_budgets(scores: Array, total_budget: int, temperature: float) -> Array:
    """``floor(softmax((1 - scores) / temperature) * total_budget)`` per layer, in float32
    (``scores [L]`` float32 -> ``[L]`` int32), the reference's ``_calculate_dynamic_budgets``."""
    logits = (1.0 - scores.astype(jnp.float32)) / jnp.float32(temperature)
    shares = jax.nn.softmax(logits)
    return (shares * jnp.float32(max(total_budget, 0))).astype(jnp.int32)


def max_budget(total_budget: int, layers: int, temperature: float) -> int:
    """A bound on any layer's budget: scores are mean squared norms of means of unit vectors,
    in ``[0, 1]``, so the logits span ``[0, 1/temperature]`` and one layer's share is at most
    ``e^(1/t) / (e^(1/t) + layers - 1)`` (with a margin for float rounding)."""
    if layers <= 1:
        return total_budget
    top = math.exp(1.0 / temperature + 1e-3)
    share = top / (top + (layers - 1) * math.exp(-1e-3))
    return min(total_budget, math.ceil(share * total_budget) + 1)
