"""KIVI-style group quantization of the KV cache with real packed storage.

:func:`fake_quant` reproduces the XStreamVGGT ``prune_and_quantize`` branch's
``fake_quant_preserve_tokens`` / ``fake_quant_safe`` bit-exactly:
zero padding of a partial last group that takes part in min/max, ``scale = max((max-min)/(2^b-1),
eps)`` (eps 1e-12 for fp32, 1e-6 for fp16/bf16), an integer zero point
``clamp(nan_to_num(round(-min/scale)), 0, 2^b-1)``, codes ``clamp(round(x/scale) + zero)`` with
round-half-to-even, and ``out = scale * (q - zero)``, all in the input dtype.

Grouping (B = batch, h = heads, T/Cap = tokens, D = head_dim, gs = group size):

* per-channel (``axis=-2``): for each (head, channel), groups of ``gs`` consecutive tokens
  counted from token 0 (KIVI's K layout; the reference's "KC" / "VC").
* per-token (``axis=-1``): for each (head, token), groups of ``gs`` consecutive channels
  (``gs = D = 64`` in the reference: one group per (token, head)).

The two stored forms, :class:`PerChannelQuant` (registered as the storage format
``"per_channel"``) and :class:`PerTokenQuant` (``"per_token"``), are storage formats of
:mod:`xsv_jax.kvcache.formats`; ``QUANT_MODES`` names K's and V's format in each mode. They keep
``bits``-bit codes packed ``8 // bits`` per uint8 along the channel axis
(low bits = even channel) and compute the group parameters on a fixed-capacity work buffer
whose slots ``>= T`` are zeroed, which reproduces the reference's zero padding exactly since
groups start at slot 0. Per-channel parameters form a table of ``G = ceil(Cap / gs)`` groups of
the *pre-prune* grouping plus a per-token group id, so kept tokens dequantize with the
parameters they were quantized with (the reference re-quantizes the whole cache every step, so
the table never outlives one step).

Storage per stored element (heads h, D = 64, gs = 64, fp32 scales, uint8 zeros, 4 bits, one
group-id byte per token, S stored tokens, G groups):

* codes: 0.5 B.
* per-token (V in KCVT): (4 + 1) / gs = 0.078 B -> 0.578 B.
* per-channel (K in KCVT): table ``G * h * D * 5`` bytes plus ``S`` group-id bytes over
  ``S * h * D`` elements -> ``0.5 + 5 G / S + 1 / (h D)``. At 2K with N = 1041 (S_sat = 2082,
  Cap = 3123, G = 49, h = 16) that is 0.619 B.
* K and V together at that size: 2 551 490 B for 4 263 936 elements = 0.598 B per element
  (fp32 K and V would be 4 B; ``tests/test_quant.py`` checks the bound 0.6 on abstract shapes).

Bit-exactness notes: XLA rewrites ``x / broadcast(s)`` and ``x / constant`` into
``x * (1 / s)``, which is not IEEE division; every divisor here is materialized at full shape and
passed through ``lax.optimization_barrier``. With fp16/bf16 scale storage or bf16
inputs results are not bit-exact against the reference (XLA may keep excess precision in fused
bf16 arithmetic).
"""

from __future__ import annotations

import dataclasses
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from xsv_jax.kvcache.formats import BATCH, BATCH_HEADS, StorageFormat, get_format, register_format
from xsv_jax.kvcache.prune import gather_tokens

__all__ = [
    "PerChannelQuant",
    "PerTokenQuant",
    "QUANT_MODES",
    "QuantCache",
    "Quantizer",
    "dequantize",
    "fake_quant",
    "gather_quant",
    "group_id_dtype",
    "logical_shape",
    "pack_codes",
    "quantize_work",
    "unpack_codes",
]

_BITS = (2, 4)


# --------------------------------------------------------------------------------- validation


def _check_bits(bits: int) -> None:
    if bits not in _BITS:
        raise ValueError(f"bits must be one of {_BITS}, got {bits!r}")


def _check_float(x: jax.Array) -> None:
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"quantization needs a floating-point input, got dtype {x.dtype}")


def _check_group_size(group_size: int) -> None:
    if not (isinstance(group_size, (int, np.integer)) and group_size >= 1):
        raise ValueError(f"group_size must be a positive int, got {group_size!r}")


def _eps(dtype) -> float:
    """The reference's scale floor: 1e-6 for half types, 1e-12 otherwise."""
    return 1e-6 if jnp.dtype(dtype) in (jnp.dtype(jnp.float16), jnp.dtype(jnp.bfloat16)) else 1e-12


# ------------------------------------------------------------------------------ arithmetic


def _ieee_div(num: jax.Array, den: Union[jax.Array, float]) -> jax.Array:
    """``num / den`` as an IEEE division: the divisor is broadcast to full shape behind a barrier
    so XLA cannot turn it into a multiplication by a reciprocal."""
    den = jnp.broadcast_to(jnp.asarray(den, num.dtype), num.shape)
    return num / lax.optimization_barrier(den)


def _tree_reduce(x: jax.Array, axis: int, op) -> jax.Array:
    """``op``-reduction (max or min: exact in any order) over ``axis``, kept as size 1, by
    halving with element-wise ops: XLA:CPU reduces over a non-minor axis slowly."""
    while x.shape[axis] > 1:
        n = x.shape[axis]
        half = n // 2
        lo = lax.slice_in_dim(x, 0, half, axis=axis)
        hi = lax.slice_in_dim(x, half, 2 * half, axis=axis)
        rest = lax.slice_in_dim(x, 2 * half, n, axis=axis)
        x = jnp.concatenate([op(lo, hi), rest], axis=axis) if n % 2 else op(lo, hi)
    return x


def _group_params(xg: jax.Array, bits: int, axis: int = -1) -> tuple[jax.Array, jax.Array]:
    """Per-group scale and integer-valued zero point.

    Args:
      xg: ``[..., G, gs]`` grouped values (padding zeros included); with ``axis=-2``,
        ``[..., G, gs, D]`` (groups along the second-to-last axis).

    Returns:
      ``(scale, zero)``, each ``[..., G, 1]`` (``[..., G, 1, D]``) in ``xg.dtype``.
    """
    maxq = (1 << bits) - 1
    if axis == -1:
        xmax = jnp.max(xg, axis=-1, keepdims=True)
        xmin = jnp.min(xg, axis=-1, keepdims=True)
    else:
        xmax = _tree_reduce(xg, axis % xg.ndim, jnp.maximum)
        xmin = _tree_reduce(xg, axis % xg.ndim, jnp.minimum)
    scale = _ieee_div(xmax - xmin, maxq)
    scale = jnp.maximum(scale, jnp.asarray(_eps(xg.dtype), xg.dtype))
    zero = jnp.round(_ieee_div(-xmin, scale))
    zero = jnp.nan_to_num(zero, nan=0.0, posinf=maxq, neginf=0.0)
    return scale, jnp.clip(zero, 0, maxq)


def _group_codes(xg: jax.Array, scale: jax.Array, zero: jax.Array, bits: int) -> jax.Array:
    """Integer-valued codes ``clamp(round(x / scale) + zero, 0, 2^b - 1)`` in ``xg.dtype``.

    Args:
      xg: ``[..., G, gs]``; scale, zero: ``[..., G, 1]``.
    """
    maxq = (1 << bits) - 1
    q = jnp.round(_ieee_div(xg, scale)) + zero
    q = jnp.nan_to_num(q, nan=0.0, posinf=maxq, neginf=0.0)
    return jnp.clip(q, 0, maxq)


def _to_groups(x: jax.Array, group_size: int) -> jax.Array:
    """``[..., L] -> [..., ceil(L / gs), gs]``, zero-padding the last group."""
    length = x.shape[-1]
    pad = -length % group_size
    if pad:
        x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)])
    return x.reshape(*x.shape[:-1], (length + pad) // group_size, group_size)


def _quantize_last(x: jax.Array, bits: int, group_size: int):
    """Group-quantize along the last axis.

    Args:
      x: ``[..., L]``.

    Returns:
      ``(codes [..., G, gs], scale [..., G, 1], zero [..., G, 1])`` in ``x.dtype`` (codes and zero
      integer-valued), with ``G = ceil(L / gs)``.
    """
    xg = _to_groups(x, group_size)
    scale, zero = _group_params(xg, bits)
    return _group_codes(xg, scale, zero, bits), scale, zero


def fake_quant(
    x: jax.Array,
    *,
    axis: int,
    bits: int = 4,
    group_size: int = 64,
    num_skip: int = 0,
) -> jax.Array:
    """Reference fake quantization (quantize then dequantize), in ``x.dtype``.

    Args:
      x: ``[B, heads, T, D]`` (any rank >= 2; the token axis is -2, channels -1), floating.
      axis: the axis groups run along: ``-2`` per-channel (groups of ``group_size`` tokens for each
        channel), ``-1`` per-token (groups of ``group_size`` channels for each token). A partial
        last group is zero-padded and the zeros take part in min/max.
      bits: 2 or 4.
      group_size: elements per group.
      num_skip: the first ``num_skip`` tokens pass through unchanged and grouping starts after
        them (the reference's ``num_skip``; the branch always uses 0).

    Returns:
      Same shape and dtype as ``x``.
    """
    _check_bits(bits)
    _check_float(x)
    _check_group_size(group_size)
    if x.ndim < 2:
        raise ValueError(f"x needs a token and a channel axis, got shape {x.shape}")
    axis = axis % x.ndim
    if axis not in (x.ndim - 2, x.ndim - 1):
        raise ValueError(f"axis must be the token (-2) or channel (-1) axis, got {axis}")
    if not 0 <= num_skip <= x.shape[-2]:
        raise ValueError(f"num_skip must be in [0, {x.shape[-2]}], got {num_skip}")
    skipped, x = x[..., :num_skip, :], x[..., num_skip:, :]
    xt = jnp.swapaxes(x, axis, -1)
    codes, scale, zero = _quantize_last(xt, bits, group_size)
    deq = (scale * (codes - zero)).reshape(*codes.shape[:-2], -1)[..., : xt.shape[-1]]
    return jnp.concatenate([skipped, jnp.swapaxes(deq, axis, -1)], axis=-2)


# ------------------------------------------------------------------------------- packing


def pack_codes(codes: jax.Array, bits: int) -> jax.Array:
    """Pack ``8 // bits`` codes per byte along the last axis (low bits = even index).

    Args:
      codes: ``[..., n]`` uint8 (or any int) codes in ``[0, 2^bits)``; n need not be a multiple of
        ``8 // bits`` (zero-padded).

    Returns:
      ``[..., ceil(n * bits / 8)]`` uint8.
    """
    _check_bits(bits)
    per = 8 // bits
    codes = codes.astype(jnp.uint8)
    n = codes.shape[-1]
    pad = -n % per
    if pad:
        codes = jnp.pad(codes, [(0, 0)] * (codes.ndim - 1) + [(0, pad)])
    codes = codes.reshape(*codes.shape[:-1], (n + pad) // per, per)
    packed = codes[..., 0]
    for i in range(1, per):
        packed = packed | (codes[..., i] << np.uint8(bits * i))
    return packed


def unpack_codes(packed: jax.Array, bits: int, n: int) -> jax.Array:
    """Inverse of :func:`pack_codes`.

    Args:
      packed: ``[..., ceil(n * bits / 8)]`` uint8.
      n: static number of codes along the last axis.

    Returns:
      ``[..., n]`` uint8.
    """
    _check_bits(bits)
    per = 8 // bits
    mask = np.uint8((1 << bits) - 1)
    parts = [(packed >> np.uint8(bits * i)) & mask for i in range(per)]
    codes = jnp.stack(parts, axis=-1).reshape(*packed.shape[:-1], packed.shape[-1] * per)
    return codes[..., :n]


# ----------------------------------------------------------------------------- stored form


def group_id_dtype(num_groups: int):
    """Smallest integer dtype for per-token group ids: uint8, else int16, else int32."""
    if num_groups <= 256:
        return jnp.uint8
    if num_groups <= np.iinfo(np.int16).max + 1:
        return jnp.int16
    return jnp.int32


def _zero_invalid(x_work: jax.Array, valid_len: jax.Array) -> jax.Array:
    """Set token slots ``>= valid_len`` of ``[B, heads, Cap, D]`` to 0.0 (NaN garbage included)."""
    valid = jnp.arange(x_work.shape[2], dtype=jnp.int32) < jnp.asarray(valid_len, jnp.int32)
    return jnp.where(valid[:, None], x_work, jnp.zeros((), x_work.dtype))


def _check_work(x_work: jax.Array, bits: int, group_size: int) -> None:
    """The checks every packed format makes of its work buffer and settings."""
    _check_bits(bits)
    _check_float(x_work)
    _check_group_size(group_size)
    d = x_work.shape[-1]
    if (d * bits) % 8:
        raise ValueError(f"head_dim {d} does not pack into whole bytes at {bits} bits")


def _packed_shape(codes, bits: int) -> tuple[int, ...]:
    """``(..., K, D)`` of codes ``[..., K, D * bits / 8]`` packed ``8 // bits`` per byte."""
    *lead, nbytes = codes.shape
    return (*lead, nbytes * 8 // bits)


@register_format("per_channel")
@struct.dataclass
class PerChannelQuant(StorageFormat):
    """Per-channel quantized K or V (groups of ``gs`` consecutive tokens for each (head,
    channel), counted from slot 0: KIVI's K layout, the reference's "KC" / "VC").

    The group parameters form a table of the *pre-prune* grouping of the work buffer, and each
    stored token keeps the row it was quantized with, so :meth:`gather` moves codes and group
    ids and keeps the table whole.

    Attributes:
      codes: ``[B, heads, K, D * bits / 8]`` uint8 packed codes of the K stored tokens.
      group_id: ``[B, K]`` (uint8 / int16 / int32) row of ``scale`` / ``zero`` for each token.
      scale: ``[B, heads, G, D]`` per-(group, head, channel) scales, ``G = ceil(Cap / gs)``.
      zero: ``[B, heads, G, D]`` uint8 zero points.
      bits: static code width.
    """

    codes: jax.Array
    group_id: jax.Array
    scale: jax.Array
    zero: jax.Array
    bits: int = struct.field(pytree_node=False, default=4)

    @classmethod
    def quantize(
        cls,
        x_work: jax.Array,
        valid_len: jax.Array,
        *,
        bits: int = 4,
        group_size: int = 64,
        scale_dtype=jnp.float32,
        return_values: bool = False,
    ):
        """:func:`quantize_work` with groups along tokens: ``K = Cap``, group ids ``j // group_size``,
        a table of ``ceil(Cap / group_size)`` groups."""
        _check_work(x_work, bits, group_size)
        b, h, cap, d = x_work.shape
        x = _zero_invalid(x_work, valid_len)
        # groups of gs consecutive tokens, in place (no transposes): [B, h, G, gs, D]
        num_groups = -(-cap // group_size)
        xg = jnp.pad(x, ((0, 0), (0, 0), (0, num_groups * group_size - cap), (0, 0)))
        xg = xg.reshape(b, h, num_groups, group_size, d)
        scale, zero = _group_params(xg, bits, axis=-2)  # [B, h, G, 1, D]
        codes_g = _group_codes(xg, scale, zero, bits)  # [B, h, G, gs, D]
        codes = codes_g.reshape(b, h, num_groups * group_size, d)[:, :, :cap]
        gid = (jnp.arange(cap, dtype=jnp.int32) // group_size).astype(group_id_dtype(num_groups))
        stored = cls(
            codes=pack_codes(codes.astype(jnp.uint8), bits),
            group_id=jnp.broadcast_to(gid, (b, cap)),
            scale=scale[:, :, :, 0].astype(scale_dtype),
            zero=zero[:, :, :, 0].astype(jnp.uint8),
            bits=bits,
        )
        if not return_values:
            return stored
        if jnp.dtype(scale_dtype) != x_work.dtype:  # the values read the stored (rounded) scales
            return stored, stored.dequantize(x_work.dtype)
        values = (scale * (codes_g - zero)).reshape(b, h, num_groups * group_size, d)[:, :, :cap]
        return stored, values

    def gather(self, idx: jax.Array) -> "PerChannelQuant":
        """Codes and group ids of the slots ``idx [B, keep]``; the table kept whole."""
        return self.replace(
            codes=gather_tokens(self.codes, idx),
            group_id=jnp.take_along_axis(self.group_id, idx.astype(jnp.int32), axis=1),
        )

    def dequantize(self, dtype=jnp.float32) -> jax.Array:
        """``scale[group_id] * (q - zero[group_id])``: ``[B, heads, K, D]`` in ``dtype``."""
        d = _packed_shape(self.codes, self.bits)[-1]
        q = unpack_codes(self.codes, self.bits, d).astype(dtype)  # [B, h, K, D]
        gid = self.group_id.astype(jnp.int32)
        scale = gather_tokens(self.scale, gid).astype(dtype)  # [B, h, K, D]
        zero = gather_tokens(self.zero, gid).astype(dtype)
        return scale * (q - zero)

    def logical_shape(self) -> tuple[int, ...]:
        """``(B, heads, K, D)`` (leading axes such as a layer axis kept)."""
        return _packed_shape(self.codes, self.bits)

    def partition_specs(self) -> "PerChannelQuant":
        """Codes and the table by batch and heads, group ids by batch."""
        return self.replace(codes=BATCH_HEADS, group_id=BATCH, scale=BATCH_HEADS, zero=BATCH_HEADS)


@register_format("per_token")
@struct.dataclass
class PerTokenQuant(StorageFormat):
    """Per-token quantized K or V (groups of ``gs`` consecutive channels for each (head, token);
    ``gs = D = 64`` in the reference: one group per (token, head)).

    Attributes:
      codes: ``[B, heads, K, D * bits / 8]`` uint8 packed codes.
      scale: ``[B, heads, K, D / gs]`` scales.
      zero: ``[B, heads, K, D / gs]`` uint8 zero points.
      bits: static code width.
    """

    codes: jax.Array
    scale: jax.Array
    zero: jax.Array
    bits: int = struct.field(pytree_node=False, default=4)

    @classmethod
    def check(cls, head_dim: int, *, bits: int, group_size: int, mode: str) -> None:
        """Groups run along channels: ``group_size`` must divide ``head_dim``."""
        if head_dim % group_size:
            raise ValueError(
                f"group_size={group_size} does not divide head_dim={head_dim}, "
                f"which per-token quantization ({mode}) needs"
            )

    @classmethod
    def quantize(
        cls,
        x_work: jax.Array,
        valid_len: jax.Array,
        *,
        bits: int = 4,
        group_size: int = 64,
        scale_dtype=jnp.float32,
        return_values: bool = False,
    ):
        """:func:`quantize_work` with groups along channels (``group_size`` must divide D): ``K = Cap``."""
        _check_work(x_work, bits, group_size)
        b, h, cap, d = x_work.shape
        x = _zero_invalid(x_work, valid_len)
        if d % group_size:
            raise ValueError(f"per-token group_size {group_size} must divide head_dim {d}")
        codes, scale, zero = _quantize_last(x, bits, group_size)  # [B, h, Cap, D/gs, gs|1]
        stored = cls(
            codes=pack_codes(codes.reshape(b, h, cap, d).astype(jnp.uint8), bits),
            scale=scale[..., 0].astype(scale_dtype),
            zero=zero[..., 0].astype(jnp.uint8),
            bits=bits,
        )
        if not return_values:
            return stored
        if jnp.dtype(scale_dtype) != x_work.dtype:  # the values read the stored (rounded) scales
            return stored, stored.dequantize(x_work.dtype)
        return stored, (scale * (codes - zero)).reshape(b, h, cap, d)

    def gather(self, idx: jax.Array) -> "PerTokenQuant":
        """Codes and parameters of the slots ``idx [B, keep]``."""
        return self.replace(
            codes=gather_tokens(self.codes, idx),
            scale=gather_tokens(self.scale, idx),
            zero=gather_tokens(self.zero, idx),
        )

    def dequantize(self, dtype=jnp.float32) -> jax.Array:
        """``scale * (q - zero)`` per channel group: ``[B, heads, K, D]`` in ``dtype``."""
        b, h, k, d = _packed_shape(self.codes, self.bits)
        q = unpack_codes(self.codes, self.bits, d).astype(dtype)  # [B, h, K, D]
        groups = self.scale.shape[-1]
        qg = q.reshape(b, h, k, groups, d // groups)
        scale = self.scale.astype(dtype)[..., None]
        zero = self.zero.astype(dtype)[..., None]
        return (scale * (qg - zero)).reshape(b, h, k, d)

    def logical_shape(self) -> tuple[int, ...]:
        """``(B, heads, K, D)`` (leading axes such as a layer axis kept)."""
        return _packed_shape(self.codes, self.bits)

    def partition_specs(self) -> "PerTokenQuant":
        """Every leaf by batch and heads."""
        return self.replace(codes=BATCH_HEADS, scale=BATCH_HEADS, zero=BATCH_HEADS)


#: The stored form of a quantized K or V (any registered format).
QuantCache = StorageFormat


def logical_shape(stored: StorageFormat) -> tuple[int, ...]:
    """Shape of the float tensor a stored cache represents: ``(..., K, D)`` (leading axes such as
    a layer axis allowed; arrays or ``jax.ShapeDtypeStruct`` leaves)."""
    return stored.logical_shape()


def quantize_work(
    x_work: jax.Array,
    valid_len: jax.Array,
    *,
    storage: str,
    bits: int = 4,
    group_size: int = 64,
    scale_dtype=jnp.float32,
    return_values: bool = False,
):
    """Quantize a fixed-capacity work buffer into the stored form of the format ``storage``.

    Slots ``>= valid_len`` are zeroed first, which equals the reference's zero padding of the
    length-T cache (groups start at slot 0), so ``dequantize`` of any slot ``< valid_len`` is
    bit-equal to ``fake_quant`` of the length-T cache (``scale_dtype`` fp32).

    Args:
      x_work: ``[B, heads, Cap, D]`` floating; slots ``[0, valid_len)`` valid.
      valid_len: int32 scalar T (traced).
      storage: a registered format name (:func:`xsv_jax.kvcache.formats.format_names`): ``"per_channel"``
        (groups along tokens) or ``"per_token"`` (groups along channels).
      bits: 2 or 4. group_size: group length (per-token: must divide D).
      scale_dtype: storage dtype of the scales (math runs in ``x_work.dtype``).
      return_values: also return the fake-quantized values ``[B, heads, Cap, D]`` in
        ``x_work.dtype``, bit-equal to ``dequantize`` of the result (computed from the codes
        before packing when ``scale_dtype`` is ``x_work.dtype``, saving the unpack).

    Returns:
      The format's stored form (:class:`PerChannelQuant`, :class:`PerTokenQuant`) with ``K = Cap``.
    """
    return get_format(storage).quantize(
        x_work, valid_len, bits=bits, group_size=group_size, scale_dtype=scale_dtype, return_values=return_values
    )


def gather_quant(qt: StorageFormat, idx: jax.Array) -> StorageFormat:
    """Keep the slots ``idx [B, keep]`` of a stored cache (same indices for every head): the same
    format with ``keep`` tokens (:meth:`~xsv_jax.kvcache.formats.StorageFormat.gather`)."""
    return qt.gather(idx)


def dequantize(stored: StorageFormat, dtype=jnp.float32) -> jax.Array:
    """Dequantized values ``[B, heads, K, D]`` in ``dtype``; bit-equal to
    ``gather(fake_quant(full), idx)`` for fp32 inputs stored with fp32 scales."""
    return stored.dequantize(dtype)


# ------------------------------------------------------------------------------ description

#: The reference's mode names -> (K's storage format, V's): K per-Channel or per-Token, V
#: per-Channel or per-Token (names registered in :mod:`xsv_jax.kvcache.formats`).
QUANT_MODES: dict[str, tuple[str, str]] = {
    "KCVT": ("per_channel", "per_token"),
    "KTVT": ("per_token", "per_token"),
    "KTVC": ("per_token", "per_channel"),
    "KCVC": ("per_channel", "per_channel"),
}


@dataclasses.dataclass(frozen=True)
class Quantizer:
    """How a cached attention stores its K and V.

    Attributes:
      bits: code width, 2 or 4.
      k_format, v_format: registered storage format names (:mod:`xsv_jax.kvcache.formats`) of K and V.
      group_size: elements per group.
      scale_dtype: storage dtype of the scales (``"float32"`` is bit-exact with the reference).
    """

    bits: int = 4
    k_format: str = "per_channel"
    v_format: str = "per_token"
    group_size: int = 64
    scale_dtype: str = "float32"

    def __post_init__(self):
        get_format(self.k_format), get_format(self.v_format)  # unknown names refused here

    @classmethod
    def from_mode(cls, mode: str, **kw) -> "Quantizer":
        """``Quantizer.from_mode("KCVT", bits=4)``: a reference mode name (see ``QUANT_MODES``)."""
        if mode not in QUANT_MODES:
            raise ValueError(f"unknown quantization mode {mode!r}; expected one of {tuple(QUANT_MODES)} or None")
        k_format, v_format = QUANT_MODES[mode]
        return cls(k_format=k_format, v_format=v_format, **kw)

    def storage(self, which: str) -> type:
        """The :class:`~xsv_jax.kvcache.formats.StorageFormat` class of K (``which="k"``) or V (``"v"``)."""
        return get_format({"k": self.k_format, "v": self.v_format}[which])

    def _settings(self) -> dict:
        return dict(bits=self.bits, group_size=self.group_size, scale_dtype=jnp.dtype(self.scale_dtype))

    def check(self, head_dim: int, mode: str) -> None:
        """Raise a one-line ``ValueError`` when K's or V's format cannot store a ``head_dim``-wide
        attention with these settings (``mode`` names the setting in the message)."""
        for which in "kv":
            self.storage(which).check(head_dim, bits=self.bits, group_size=self.group_size, mode=mode)

    def quantize(self, x_work: jax.Array, valid_len: jax.Array, which: str, *, return_values: bool = False):
        """``x_work [B, heads, Cap, D]`` (valid ``[0, valid_len)``) in K's (``which="k"``) or V's
        stored form (:func:`quantize_work` with this quantizer's settings)."""
        return self.storage(which).quantize(x_work, valid_len, return_values=return_values, **self._settings())

    def empty(self, which: str, batch: int, heads: int, work: int, store: int, head_dim: int, dtype) -> StorageFormat:
        """K's or V's empty stored form: ``store`` slots, tables laid out for ``work`` slots
        (:meth:`~xsv_jax.kvcache.formats.StorageFormat.empty`)."""
        return self.storage(which).empty(batch, heads, work, store, head_dim, dtype, **self._settings())
