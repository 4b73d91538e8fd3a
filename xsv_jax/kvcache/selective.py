"""OVGGT's self-selective caching with fixed shapes: token importance, hybrid eviction, anchors.

The reference (OVGGT, ``Block.forward``, ``Attention.eviction``, ``TokenImportanceScorer``,
``HistoryAnchorManager``) keeps, in each global layer's cache (``[B, heads, T, D]``: the
stored past and the current frame's ``N`` tokens, ``T`` growing):

* a *protected prefix* of ``A`` slots, never evicted: the first frame (``N`` tokens) plus
  ``floor(h * N * anchor_keep_ratio)`` for ``h`` history anchors (the count grows by one at
  every anchor frame up to ``max_anchors``, then stays: first in, first out, counted, not
  positioned -- the protected slots are the prefix of the cache as it stands);
* when ``T`` exceeds the layer's budget, of the *candidates* ``[A, T)`` the ``budget - A`` with
  the highest score. With the current frame's importance at hand (every global layer but the
  first of a frame: the previous layer's, :func:`ffn_importance` of its FFN residual, or with
  the ``baseline`` scorer :func:`kept_key_diversity` of its kept keys) the score is *hybrid*: the
  head-averaged key diversity ``1 - cos(k̂_j, mean k̂)`` of the old candidates ``[A, T - N)``
  and the importance of the new ones ``[T - N, T)``, each min-max normalised over its own
  group and weighted ``1 - w`` and ``w``; one set of slots for every head. Without it (the
  first global layer of a frame, or no old candidate) every head keeps its own most diverse
  candidates (InfiniteVGGT's rule, with the prefix ``A`` as the anchor).

The eviction happens before the frame's attention, which sees only what is kept. The mean of
the scores the ranking used (the hybrid scores, or the cosines) is the layer's statistic for
the next frame's per-layer budgets (:func:`xsv_jax.kvcache.diversity.layer_budgets`).

Here the work buffer has ``work`` static slots with ``[0, T)`` valid; ``A``, ``T`` and the budget
are traced int32 scalars, so :func:`evict` returns ``[B, heads, store]`` slot indices of which
the first ``new_length`` are kept (ascending).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from jax import lax

from xsv_jax.geometry import closed_form_inverse_se3, pose_encoding_to_extri_intri
from xsv_jax.kvcache.diversity import NORM_EPS, similarity_scores

Array = jax.Array

__all__ = [
    "coverage",
    "evict",
    "ffn_importance",
    "intra_frame_order",
    "kept_key_diversity",
    "key_diversity",
    "protected_count",
    "rank_scores",
]

#: The reference's 3x3 smoothing kernel (a binomial / Gaussian-like one, sum 1).
SMOOTHING_KERNEL = ((1.0, 2.0, 1.0), (2.0, 4.0, 2.0), (1.0, 2.0, 1.0))
#: The reference's guard in the min-max normalisation.
RANGE_EPS = 1e-8


def ffn_importance(residual: Array, special: int, grid: Optional[tuple[int, int]], alpha: Optional[float]) -> Array:
    """Each token's importance: the L2 norm of the block's FFN residual (``ls2(mlp(norm2(x)))``).

    Args:
      residual: ``[B, N, C]`` the current call's FFN residual.
      special: tokens before the patches (camera + registers); they keep their raw norm.
      grid: ``(gh, gw)`` patch grid, with ``special + gh * gw == N``; None: no smoothing.
      alpha: spatial weight (``repr_shift_spatial``): patch importance ``alpha * smooth(I) + (1 -
        alpha) * I`` with the 3x3 kernel over the patch grid (zero padded); None: the raw norm
        (``repr_shift``).

    Returns:
      ``[B, N]`` float32, higher = more important.
    """
    x = residual.astype(jnp.float32)
    shift = jnp.sqrt(jnp.sum(x * x, axis=-1))  # [B, N]
    if alpha is None or grid is None:
        return shift
    b, n = shift.shape
    gh, gw = grid
    if special + gh * gw != n:
        raise ValueError(f"patch grid {grid} and {special} special tokens do not make {n} tokens")
    patches = shift[:, special:].reshape(b, gh, gw)
    padded = jnp.pad(patches, ((0, 0), (1, 1), (1, 1)))
    smooth = jnp.zeros_like(patches)
    for di in range(3):
        for dj in range(3):
            smooth = smooth + (SMOOTHING_KERNEL[di][dj] / 16.0) * padded[:, di : di + gh, dj : dj + gw]
    combined = alpha * smooth + (1.0 - alpha) * patches
    return jnp.concatenate([shift[:, :special], combined.reshape(b, gh * gw)], axis=1)


def key_diversity(k: Array) -> Array:
    """The ``baseline`` scorer's importance of ``k [B, heads, N, D]`` (``TokenImportanceScorer.
    _baseline``): ``1 - mean_heads(k̂_j · mean_i(k̂_i))``, the mean over the ``N`` tokens given,
    ``k̂ = k / max(||k||, 1e-12)``.

    Returns:
      ``[B, N]`` float32, higher = more diverse = more important.
    """
    x = k.astype(jnp.float32)
    unit = x / jnp.maximum(jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True)), NORM_EPS)
    mean = jnp.mean(unit, axis=2, keepdims=True)  # [B, heads, 1, D]
    return 1.0 - jnp.mean(jnp.sum(unit * mean, axis=-1), axis=1)


def kept_key_diversity(k_work: Array, idx: Array, length: Array, n: int) -> Array:
    """The ``baseline`` importance a global layer hands to the next (the reference's
    ``Block.forward``: ``k[:, :, -N:]`` of the layer's cache after its eviction): the
    :func:`key_diversity` of each head's *last* ``n`` kept slots.

    Those are the current call's ``n`` tokens unless the eviction dropped some of them; then
    they include older kept tokens (of each head's own kept slots where the heads ranked
    apart), as in the reference.

    Args:
      k_work: ``[B, heads, W, D]`` the work buffer's keys (what the step attended over).
      idx, length: :func:`evict`'s kept slots ``[B, heads, store]`` and new length (``>= n``).
      n: static tokens of the current call.

    Returns:
      ``[B, n]`` float32.
    """
    tail = lax.dynamic_slice_in_dim(idx, jnp.asarray(length, jnp.int32) - n, n, axis=2)  # [B, heads, n]
    return key_diversity(jnp.take_along_axis(k_work, tail[..., None].astype(jnp.int32), axis=2))


def intra_frame_order(importance: Array, keep: int) -> Array:
    """Stage 1 of two-stage pruning (the reference's ``Attention.intra_frame_prune``): the
    ``keep`` most important of a call's tokens, in stream order.

    Args:
      importance: ``[B, N]`` the current tokens' importance (higher = keep).
      keep: static count, ``1 <= keep <= N``.

    Returns:
      ``[B, keep]`` int32 ascending token indices (exact ties keep the lower index, ``lax.top_k``).
    """
    _, top = lax.top_k(importance.astype(jnp.float32), keep)
    return jnp.sort(top.astype(jnp.int32), axis=-1)


def protected_count(n: int, anchors: Array, keep_ratio: float, max_anchors: int) -> Array:
    """The protected prefix ``A = n + floor(h * n * keep_ratio)`` for ``h`` (int32 ``[]``, clipped
    to ``[0, max_anchors]``) history anchors, exactly as the reference's Python ints."""
    table = jnp.asarray([n + int(h * n * keep_ratio) for h in range(max_anchors + 1)], jnp.int32)
    return table[jnp.clip(jnp.asarray(anchors, jnp.int32), 0, max_anchors)]


def _normalised(x: Array, member: Array) -> Array:
    """``(x - min) / (max - min + 1e-8)`` over the entries where ``member`` (last axis)."""
    lo = jnp.min(jnp.where(member, x, jnp.inf), axis=-1, keepdims=True)
    hi = jnp.max(jnp.where(member, x, -jnp.inf), axis=-1, keepdims=True)
    return (x - lo) / (hi - lo + RANGE_EPS)


def rank_scores(
    k_work: Array, total: Array, n: int, anchor: Array, importance: Optional[Array], hybrid: Array, weight: float
) -> tuple[Array, Array, Array]:
    """The scores one eviction ranks the candidates ``[anchor, total)`` by (higher = keep).

    Args:
      k_work: ``[B, heads, W, D]`` keys; slots ``>= total`` hold anything (even NaN).
      total: int32 ``[]`` valid slots ``T``; the current call's ``n`` tokens at ``[T - n, T)``.
      anchor: int32 ``[]`` protected prefix ``A``.
      importance: ``[B, n]`` the current tokens' importance, or None.
      hybrid: bool ``[]`` whether to use it (see the module docstring).
      weight: the importance weight ``w``.

    Returns:
      ``(scores [B, heads, W] float32, candidate [W] bool, mean [] float32)``: the hybrid scores
      (the same for every head) or the negated cosines, 0 off the candidates; ``mean`` the
      statistic the budgets read (the hybrid scores' mean, or the cosines').
    """
    b, h, w, _ = k_work.shape
    j = jnp.arange(w, dtype=jnp.int32)
    total = jnp.asarray(total, jnp.int32)
    cos, candidate, cos_mean = similarity_scores(k_work, total, anchor)  # InfiniteVGGT's cosines
    count = jnp.maximum(total - anchor, 1).astype(jnp.float32)
    if importance is None:
        return -cos, candidate, cos_mean
    old = candidate & (j < total - n)
    diversity = jnp.mean(1.0 - cos, axis=1)  # [B, W] head average
    new_imp = lax.dynamic_update_slice_in_dim(
        jnp.zeros((b, w), jnp.float32), importance.astype(jnp.float32), total - n, axis=1
    )
    new = (j >= total - n) & (j < total)
    mixed = jnp.where(
        old, (1.0 - weight) * _normalised(diversity, old), jnp.where(new, weight * _normalised(new_imp, new), 0.0)
    )
    mixed_mean = jnp.sum(jnp.where(candidate, mixed, 0.0)) / (count * b)
    scores = jnp.where(hybrid, jnp.broadcast_to(mixed[:, None], (b, h, w)), -cos)
    return scores, candidate, jnp.where(hybrid, mixed_mean, cos_mean)


def evict(
    k_work: Array,
    total: Array,
    n: int,
    anchor: Array,
    budget: Array,
    store: int,
    importance: Optional[Array] = None,
    has_importance: Array | bool = False,
    weight: float = 0.5,
) -> tuple[Array, Array, Array, Array, Array]:
    """The kept slots of one step (before the step's attention).

    Args:
      k_work: ``[B, heads, W, D]`` keys of the work buffer (the stored past, then the current
        call's ``n`` keys); ``W >= store``.
      total: int32 ``[]`` valid slots ``T``.
      n: static tokens of the current call.
      anchor: int32 ``[]`` the protected prefix ``A`` (:func:`protected_count`).
      budget: int32 ``[]`` the layer's budget (at most ``store``).
      importance, has_importance: the current tokens' importance ``[B, n]`` and whether it is
        there (the reference's ``prev_importance is not None``).
      weight: the importance weight.

    Returns:
      ``(idx [B, heads, store] int32, new_length int32 [], scored bool [], mean float32 [],
      scores [B, heads, W] float32)``: nothing evicted (``idx = 0..store-1``, ``new_length =
      T``) when ``T <= budget`` or the budget holds every candidate; only the prefix kept
      (``new_length = A``, ``scored`` False) when the budget is within it; otherwise each
      head's first ``budget`` entries are the prefix and its best ``budget - A`` candidates,
      ascending, and ``scored`` is True (``mean`` the statistic of :func:`rank_scores`).
      Exact ties keep the lower slot (``lax.top_k``).
    """
    b, h, w, _ = k_work.shape
    if not n <= store <= w:
        raise ValueError(f"need n <= store <= work slots, got {n}, {store}, {w}")
    total = jnp.asarray(total, jnp.int32)
    anchor = jnp.minimum(jnp.asarray(anchor, jnp.int32), store)
    budget = jnp.minimum(jnp.asarray(budget, jnp.int32), store)
    candidates = total - anchor
    keep = jnp.minimum(jnp.maximum(budget - anchor, 0), candidates)
    hybrid = jnp.asarray(has_importance, bool) & (candidates - n > 0)
    evicted = (total > budget) & (keep < candidates)
    scored = evicted & (keep > 0)
    scores, candidate, mean = rank_scores(
        k_work, total, n, anchor, importance if importance is not None else None, hybrid, weight
    )
    j = jnp.arange(w, dtype=jnp.int32)
    key = jnp.where(j < anchor, jnp.inf, jnp.where(candidate, scores, -jnp.inf))
    _, top = lax.top_k(key, store)  # [B, heads, store]
    r = jnp.arange(store, dtype=jnp.int32)
    new_length = jnp.where(evicted, anchor + keep, total).astype(jnp.int32)
    chosen = jnp.where(r < new_length, top.astype(jnp.int32), w)  # w: "not kept"
    kept = jnp.minimum(jnp.sort(chosen, axis=-1), w - 1)
    idx = jnp.where(evicted, kept, jnp.broadcast_to(r, (b, h, store)))
    return idx, new_length, scored, mean, scores


def coverage(anchor_depth: Array, anchor_pose: Array, current_pose: Array, image_hw: tuple[int, int]) -> Array:
    """The share of an anchor frame's depth points that the current camera sees (OVGGT's
    ``compute_coverage``, on every valid pixel instead of a random sample of them).

    Each pixel ``(u, v)`` of the anchor with depth ``> 1e-6`` is lifted into the anchor camera
    (``((u - cx) d / fx, (v - cy) d / fy, d)``, integer pixel coordinates), taken to the world
    and into the current camera (poses as 9-D encodings, :func:`xsv_jax.geometry.
    pose_encoding_to_extri_intri`), and counts as covered when it lies in front of it (``z >
    1e-6``) and projects inside ``[0, W) x [0, H)``.

    Args:
      anchor_depth: ``[B, H, W]``; anchor_pose, current_pose: ``[B, 9]``.

    Returns:
      ``[B]`` float32 in ``[0, 1]`` (0 for an anchor without a valid depth).
    """
    h, w = image_hw
    depth = anchor_depth.astype(jnp.float32)
    ext_a, int_a = pose_encoding_to_extri_intri(anchor_pose.astype(jnp.float32), (h, w))
    ext_c, int_c = pose_encoding_to_extri_intri(current_pose.astype(jnp.float32), (h, w))
    a2w = closed_form_inverse_se3(ext_a)  # [B, 4, 4]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    fx, fy = int_a[:, 0, 0, None, None], int_a[:, 1, 1, None, None]
    cx, cy = int_a[:, 0, 2, None, None], int_a[:, 1, 2, None, None]
    cam = jnp.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], axis=-1)  # [B, H, W, 3]
    world = jnp.einsum("bhwj,bij->bhwi", cam, a2w[:, :3, :3]) + a2w[:, None, None, :3, 3]
    cur = jnp.einsum("bhwj,bij->bhwi", world, ext_c[:, :3, :3]) + ext_c[:, None, None, :3, 3]
    z = cur[..., 2]
    in_front = z > 1e-6
    safe_z = jnp.where(in_front, z, 1.0)
    u_p = jnp.where(in_front, cur[..., 0] / safe_z * int_c[:, 0, 0, None, None] + int_c[:, 0, 2, None, None], 0.0)
    v_p = jnp.where(in_front, cur[..., 1] / safe_z * int_c[:, 1, 1, None, None] + int_c[:, 1, 2, None, None], 0.0)
    seen = in_front & (u_p >= 0) & (u_p < w) & (v_p >= 0) & (v_p < h)
    valid = depth > 1e-6
    count = jnp.sum(valid, axis=(1, 2))
    return jnp.where(count > 0, jnp.sum(seen & valid, axis=(1, 2)) / jnp.maximum(count, 1), 0.0).astype(jnp.float32)
