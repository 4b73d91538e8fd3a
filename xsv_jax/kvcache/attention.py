"""The attention kernels: softmax attention over all keys, and over a cache buffer's valid prefix.

:func:`prefix_attention` is what a cached layer runs (:meth:`xsv_jax.kvcache.cache.KVCache.attend`):
the buffer has a fixed number of slots, the valid keys are a prefix of it, and the kernel visits
whole blocks of that prefix so that the cost follows the valid length while every shape stays static.
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp

__all__ = ["ATTENTION_BLOCK", "ATTENTION_SPAN_BLOCKS", "computed_after", "dot_product_attention", "prefix_attention"]

Array = jax.Array

#: Keys per block of :func:`prefix_attention` (its cost is rounded up to whole blocks).
ATTENTION_BLOCK = 256
#: Blocks per span of :func:`prefix_attention` (a long valid prefix is attended a span at a time).
ATTENTION_SPAN_BLOCKS = 4


def dot_product_attention(q: Array, k: Array, v: Array, key_valid: Optional[Array] = None) -> Array:
    """softmax(q kᵀ / sqrt(D)) v, with invalid keys excluded.

    Args:
      q: ``[B, heads, N, D]``; k, v: ``[B, heads, L, D]``.
      key_valid: bool broadcastable to ``[B, heads, N, L]``; every query row must keep one key.
    Returns ``[B, heads, N, D]``.
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("bhnd,bhld->bhnl", q, k) * scale
    if key_valid is not None:
        logits = jnp.where(key_valid, logits, -jnp.inf)
    weights = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhnl,bhld->bhnd", weights, v)


def computed_after(x: Array, dep: Array) -> Array:
    """``x [B, heads, L, D]`` unchanged, computed no earlier than ``dep [B, heads, N, D]`` exists.

    XLA:CPU's scheduler computes work that depends on the state alone (a cached layer's masked
    or dequantized past) at the start of a step, for every layer at once, and holds each until
    its layer runs: tens of MiB of temporaries for the released model. Adding an exact zero
    derived from ``dep`` (the layer's current queries or keys) ties such work to its layer.
    ``0 * nan_to_num(.)`` is +-0 for any ``dep`` and XLA does not fold a float product with
    zero, so ``x`` keeps its value (a -0 may become +0); the zero is read from ``dep[:, :, :1]``,
    on the same devices as ``x`` under any batch / head sharding.
    """
    zero = 0 * jnp.nan_to_num(jax.lax.stop_gradient(dep[:, :, :1, :]).astype(x.dtype))
    return x + zero


def prefix_attention(
    q: Array,
    k: Array,
    v: Array,
    valid_len: Array,
    block: int = ATTENTION_BLOCK,
    current: Optional[tuple[Array, Array]] = None,
    span_blocks: int = ATTENTION_SPAN_BLOCKS,
) -> Array:
    """softmax(q kᵀ / sqrt(D)) v over the keys ``[0, valid_len)`` only, visiting whole blocks.

    An online softmax over the valid prefix, so the cost follows the valid length while every
    shape stays static (one compilation): ``fori_loop`` s with dynamic trip counts take the
    prefix in whole spans of ``span_blocks * block`` keys (one product each, unmasked: on a
    2-core CPU the score product over 1 024 keys runs about twice as fast per key as over 256),
    then in whole blocks, and one masked block holds the last valid keys; the cost is the valid
    length rounded up to ``block``. A buffer of up to two blocks is attended in one masked pass.

    Args:
      q: ``[B, heads, N, D]``; k, v: ``[B, heads, L, D]``.
      valid_len: int32 ``[]`` in ``[0, L]`` (``[1, L]`` without ``current``).
      block: keys per block.
      current: optional ``(k_cur, v_cur)`` ``[B, heads, M, D]``, keys that are all valid and are
        attended together with the prefix (the current call's own keys, kept out of the buffer:
        the result is attention over ``concat(k[:valid_len], k_cur)``).
      span_blocks: blocks per span.
    Returns ``[B, heads, N, D]``.
    """
    length = k.shape[2]
    valid_len = jnp.asarray(valid_len, jnp.int32)
    zero = jnp.zeros((), v.dtype)
    scale = 1.0 / math.sqrt(q.shape[-1])
    acc_dtype = jnp.promote_types(q.dtype, jnp.float32)
    if length <= 2 * block:
        valid = jnp.arange(length) < valid_len
        # slots past the valid length may hold anything (NaN included): their weight is 0 and
        # their values are zeroed, so 0 * NaN never reaches the output
        v = computed_after(jnp.where(valid[:, None], v, zero), q)
        if current is None:
            return dot_product_attention(q, k, v, valid[None, None, None, :])
        k_cur, v_cur = current
        s_past = jnp.where(valid, jnp.einsum("bhnd,bhld->bhnl", q, k) * scale, -jnp.inf)
        s_cur = jnp.einsum("bhnd,bhld->bhnl", q, k_cur) * scale
        m = jnp.maximum(jnp.max(s_past, axis=-1), jnp.max(s_cur, axis=-1))[..., None]
        p_past, p_cur = jnp.exp(s_past - m), jnp.exp(s_cur - m)
        denom = jnp.sum(p_past, axis=-1) + jnp.sum(p_cur, axis=-1)
        num = jnp.einsum("bhnl,bhld->bhnd", p_past, v) + jnp.einsum("bhnl,bhld->bhnd", p_cur, v_cur)
        return (num / denom[..., None]).astype(q.dtype)
    b, h, n, d = q.shape
    q_scaled = q * jnp.asarray(scale, q.dtype)

    def update(carry, kb, vb, keep=None):
        m, row_sum, acc = carry
        s = jnp.einsum("bhnd,bhld->bhnl", q_scaled, kb).astype(acc_dtype)
        if keep is not None:
            vb = jnp.where(keep[:, None], vb, zero)
            s = jnp.where(keep, s, -jnp.inf)
        m_new = jnp.maximum(m, jnp.max(s, axis=-1))  # finite: a valid key came first
        p = jnp.exp(s - m_new[..., None])
        corr = jnp.exp(m - m_new)
        row_sum = row_sum * corr + jnp.sum(p, axis=-1)
        acc = acc * corr[..., None] + jnp.einsum("bhnl,bhld->bhnd", p.astype(v.dtype), vb).astype(acc_dtype)
        return m_new, row_sum, acc

    def whole(carry, first, count, size):
        """``count`` unmasked blocks of ``size`` valid keys from slot ``first``."""

        def body(i, carry):
            at = first + i * size
            return update(
                carry,
                jax.lax.dynamic_slice_in_dim(k, at, size, axis=2),
                jax.lax.dynamic_slice_in_dim(v, at, size, axis=2),
            )

        return jax.lax.fori_loop(0, count, body, carry)

    carry = (
        jnp.full((b, h, n), -jnp.inf, acc_dtype),
        jnp.zeros((b, h, n), acc_dtype),
        jnp.zeros((b, h, n, d), acc_dtype),
    )
    if current is not None:  # first, so every later update has seen a valid key
        carry = update(carry, *current)
    span = span_blocks * block
    if span <= length:  # static: a buffer shorter than one span has no span loop
        spans = valid_len // span
        carry = whole(carry, 0, spans, span)
    else:
        spans = jnp.zeros((), jnp.int32)
    blocks = (valid_len - spans * span) // block
    carry = whole(carry, spans * span, blocks, block)
    first = spans * span + blocks * block  # the rest: fewer than `block` keys
    start = jnp.minimum(first, length - block)  # overlapping the keys before when at the end
    pos = start + jnp.arange(block, dtype=jnp.int32)
    carry = update(
        carry,
        jax.lax.dynamic_slice_in_dim(k, start, block, axis=2),
        jax.lax.dynamic_slice_in_dim(v, start, block, axis=2),
        (pos >= first) & (pos < valid_len),
    )
    _, row_sum, acc = carry
    return (acc / row_sum[..., None]).astype(q.dtype)
