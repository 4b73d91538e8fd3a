"""XStreamVGGT KV-cache token selection with fixed shapes.

The reference (``Attention._prune_fast_vggt_protected``, XStreamVGGT main branch) prunes a
concatenated cache ``[B, heads, T, D]`` whose length T changes every frame. Here the cache lives
in a work buffer of static capacity ``Cap`` whose slots ``[0, T)`` are valid, with ``T`` a traced
int32 scalar, so the functions below run inside ``jit`` / ``lax.scan``: every shape depends only
on static Python ints (Cap, N, pool size, keep).

Pipeline of one cached attention call (N = tokens of the current call)::

    scores = xstream_scores(q_new, k_work, T, N, pool_size)          # [B, Cap]
    idx    = keep_indices(scores, keep=max(cache_size, 2 * N))       # [B, keep]
    k_kept = gather_tokens(k_work, idx)                              # [B, heads, keep, D]

The first ``min(T, keep)`` entries of ``idx`` are the reference's kept indices; later entries
(only while ``T < keep``) point at invalid slots and are garbage beyond the new valid length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "NUM_SPECIAL",
    "gather_per_head",
    "gather_tokens",
    "head_mean",
    "keep_indices",
    "pooled_queries",
    "protected_mask",
    "sliding_window_indices",
    "xstream_scores",
    "xstream_scores_from_mean",
]

#: The reference hard-codes 5 "special" query tokens (camera + 4 registers), also for N = 1.
NUM_SPECIAL = 5


def _exact_mean(x: jax.Array, axis: int, *, sequential: bool = False) -> jax.Array:
    """Mean as ``sum / count`` with an IEEE division.

    XLA rewrites a division by a constant into a multiplication by its reciprocal, which is not
    bit-equal to torch's ``mean`` for non-power-of-two counts; the barrier hides the constant.
    ``sequential`` adds the slices one by one in index order (the order torch and XLA use for a
    reduction over a leading axis, so the bits are the same): XLA:CPU runs a reduction over a
    non-minor axis of a large array much slower than these element-wise adds.
    """
    if sequential:
        parts = [lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
        total = parts[0]
        for part in parts[1:]:
            total = total + part
    else:
        total = jnp.sum(x, axis=axis)
    count = lax.optimization_barrier(jnp.full(total.shape, x.shape[axis], total.dtype))
    return total / count


def pooled_queries(q_new: jax.Array, pool_size: int, num_special: int = NUM_SPECIAL) -> jax.Array:
    """Head-averaged pooled queries of the current call (the reference's ``q_score``).

    Args:
      q_new: ``[B, heads, N, D]`` post-RoPE queries of the current call (N static, may be 1).
      pool_size: static group size for the non-special queries.
      num_special: leading queries kept as they are (the reference hard-codes 5).

    Returns:
      ``[B, R, D]`` with rows: the first ``min(N, num_special)`` queries, then (when more than one
      non-special query exists) the means of consecutive groups of ``pool_size`` of the remaining
      ``n = N - num_special`` queries plus, if ``n % pool_size != 0``, one row averaging the
      trailing partial group; a single non-special query is used raw. So
      ``R = min(N, 5) + (n // p + (n % p > 0) if n > 1 else max(n, 0))``.
      Pooling happens per head, then the rows are averaged over heads (reference order).
    """
    if pool_size < 1:
        raise ValueError(f"pool_size must be >= 1, got {pool_size}")
    b, h, _, d = q_new.shape
    special = q_new[:, :, :num_special, :]
    normal = q_new[:, :, num_special:, :]
    n = normal.shape[2]
    rows = [special]
    if n > 1:
        n_pool = n // pool_size
        if n_pool > 0:
            full = normal[:, :, : n_pool * pool_size, :].reshape(b, h, n_pool, pool_size, d)
            rows.append(_exact_mean(full, axis=3))
        if n % pool_size:
            rows.append(_exact_mean(normal[:, :, n_pool * pool_size :, :], axis=2)[:, :, None, :])
    else:
        rows.append(normal)
    q_light = jnp.concatenate(rows, axis=2)  # [B, heads, R, D]
    return _exact_mean(q_light, axis=1)


def protected_mask(cap: int, valid_len: jax.Array, n_new: int) -> jax.Array:
    """Slots the rule always keeps: the first frame ``[0, N)`` and the current frame ``[T-N, T)``.

    Args:
      cap: static buffer capacity.
      valid_len: int32 scalar T (stored + current frame).
      n_new: static N, tokens of the current call (also the protected size).

    Returns:
      ``[Cap]`` bool.
    """
    j = jnp.arange(cap, dtype=jnp.int32)
    valid_len = jnp.asarray(valid_len, jnp.int32)
    return (j < n_new) | ((j >= valid_len - n_new) & (j < valid_len))


def head_mean(k: jax.Array) -> jax.Array:
    """``[B, heads, L, D] -> [B, L, D]``: the keys averaged over heads, in the reference's order
    (slot by slot, so the mean of a buffer is the means of its parts put side by side)."""
    return _exact_mean(k, axis=1, sequential=True)


def xstream_scores(
    q_new: jax.Array,
    k_work: jax.Array,
    valid_len: jax.Array,
    n_new: int,
    pool_size: int,
) -> jax.Array:
    """Selection scores over a fixed-capacity work buffer.

    Args:
      q_new: ``[B, heads, N, D]`` post-RoPE queries of the current call.
      k_work: ``[B, heads, Cap, D]`` keys; slots ``[0, valid_len)`` are valid (the current frame at
        ``[T-N, T)``), later slots hold anything (even NaN). In the quantized variant these are the
        dequantized (fake-quantized) keys.
      valid_len: int32 scalar T (traced).
      n_new: static N (the protected / window size; the current call's token count).
      pool_size: static query pool size.

    Returns:
      ``[B, Cap]`` float32: ``+inf`` on protected slots, ``-inf`` on slots ``>= T``, and for the
      middle ``score_j = mean_r (q̄_r · k̄_j)`` with ``q̄ = pooled_queries`` and ``k̄`` the head
      mean of the keys (no 1/sqrt(D); computed in the reference's order so the ranking matches).
    """
    return xstream_scores_from_mean(q_new, head_mean(k_work), valid_len, n_new, pool_size)


def xstream_scores_from_mean(
    q_new: jax.Array, k_score: jax.Array, valid_len: jax.Array, n_new: int, pool_size: int
) -> jax.Array:
    """:func:`xstream_scores` from the head-averaged keys ``k_score`` ``[B, Cap, D]``
    (:func:`head_mean` of the work buffer)."""
    cap = k_score.shape[1]
    q_score = pooled_queries(q_new, pool_size)  # [B, R, D]
    per_row = jnp.einsum("brd,bkd->brk", q_score, k_score, precision=lax.Precision.HIGHEST)
    middle = _exact_mean(per_row, axis=1, sequential=True).astype(jnp.float32)  # [B, Cap]
    j = jnp.arange(cap, dtype=jnp.int32)
    valid = j < jnp.asarray(valid_len, jnp.int32)
    protected = protected_mask(cap, valid_len, n_new)
    scores = jnp.where(valid, middle, -jnp.inf)
    return jnp.where(protected, jnp.inf, scores)


def keep_indices(scores: jax.Array, keep: int) -> jax.Array:
    """The kept slots: ``top_k(scores, keep)`` sorted ascending.

    With ``keep = S_sat = max(cache_size, 2N)`` (and ``keep <= Cap``) this single rule equals the
    reference in every case, because protected slots score ``+inf``, valid middle slots a finite
    score and invalid slots ``-inf``:

    * ``T <= cache_size`` (reference: no prune): ``T <= keep``, so every valid slot outranks every
      ``-inf`` slot and all of ``[0, T)`` is kept; after the sort they come first.
    * middle empty, ``T <= 2N`` (reference: keep all): again ``T <= 2N <= keep``.
    * otherwise (``T > cache_size`` and ``T > 2N``): the 2N protected slots are disjoint and all
      chosen (``2N <= keep``); the remaining ``keep - 2N`` picks are the top middle scores. If
      ``cache_size >= 2N`` that is ``cache_size - 2N = middle_keep`` (and ``middle_keep < T - 2N``
      since ``T > cache_size``), so ``k = min(middle_keep, T - 2N)`` as in the reference; if
      ``cache_size < 2N`` it is ``0 = middle_keep``.

    Hence the stored length is ``min(T, S_sat)``. Exact score ties may resolve differently from
    ``torch.topk`` (``lax.top_k`` prefers the lower index).

    Args:
      scores: ``[B, Cap]`` from :func:`xstream_scores`.
      keep: static number of slots to keep (``<= Cap``).

    Returns:
      ``[B, keep]`` int32, ascending.
    """
    if not 0 < keep <= scores.shape[-1]:
        raise ValueError(f"keep must be in [1, Cap={scores.shape[-1]}], got {keep}")
    _, idx = lax.top_k(scores, keep)
    return jnp.sort(idx.astype(jnp.int32), axis=-1)


def sliding_window_indices(valid_len: jax.Array, keep: int, batch: int) -> jax.Array:
    """SlidingWindow mode: the last ``keep`` valid slots, or ``0..keep-1`` when ``T <= keep``.

    Args:
      valid_len: int32 scalar T (traced).
      keep: static window (the reference's cache_size).
      batch: static batch size B.

    Returns:
      ``[B, keep]`` int32, ascending.
    """
    start = jnp.maximum(jnp.asarray(valid_len, jnp.int32) - keep, 0)
    idx = start + jnp.arange(keep, dtype=jnp.int32)
    return jnp.broadcast_to(idx, (batch, keep))


def gather_tokens(x: jax.Array, idx: jax.Array) -> jax.Array:
    """Gather along the token axis with the same indices for every head.

    Args:
      x: ``[B, heads, Cap, ...]``.
      idx: ``[B, keep]`` int indices into ``Cap``.

    Returns:
      ``[B, heads, keep, ...]``.
    """
    return jax.vmap(lambda xb, ib: jnp.take(xb, ib, axis=1))(x, idx)


def gather_per_head(x: jax.Array, idx: jax.Array) -> jax.Array:
    """Gather along the token axis with each head's own indices.

    Args:
      x: ``[B, heads, Cap, D]``.
      idx: ``[B, heads, keep]`` int indices into ``Cap``.

    Returns:
      ``[B, heads, keep, D]``.
    """
    return jnp.take_along_axis(x, idx[..., None].astype(jnp.int32), axis=2)
