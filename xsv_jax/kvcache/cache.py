"""The streaming KV cache: its configuration, its layout, and one update step.

Layout (the one place that defines it)
--------------------------------------
Each cached attention layer (every global block of the aggregator; every camera trunk block)
owns one :class:`LayerCache`; a family of layers is a tuple of them (``StreamState.global_kv``,
``StreamState.camera_kv``), so each layer's buffers are separate arrays that a step updates in
place::

    k, v          # [B, heads, store, head_dim] float, or a storage format's stored form
                  # (xsv_jax.kvcache.formats: "per_channel" / "per_token" of xsv_jax.kvcache.quant)
    ids           # [B, store] int32 token identity (frame * tokens_per_frame + token), or None;
                  # [B, heads, store] under a policy that keeps tokens per head (infinite)
    length        # int32 []: slots [0, length) are valid (the same in every layer of a
                  # family, except under policy="infinite": each layer its own budget)
    spec          # static: the policy, the quantizer, the capacities (part of the tree's structure)
    policy_state  # the policy's own carried pytree (None for most; infinite: RollingState,
                  # the layer's last mean score and this frame's budget; ovggt: SelectiveState,
                  # also the frames taken in and the current frame's token importance; ovggt's
                  # camera trunk: TrunkState, its last_scores, budget, calls, the current
                  # token's importance and the global layers' anchor registrations)

Slots are a *valid prefix*: stored tokens sit at ``[0, length)`` in stream order, the rest is
garbage that attention never reads. Keys are stored after q/k-norm and RoPE (the positions of
every frame are the same, so caching rotated keys is exact).

One step of one layer (``N`` = tokens of the current call, ``T = length + N``), all in
:meth:`LayerCache.attend`. Slots are numbered as in a *work buffer* of ``work`` slots that
holds the stored past at ``[0, length)`` and the current K/V at ``[length, T)``:

1. :meth:`LayerCache.extend`: the work buffer is materialised (the past dequantized, the
   current K/V written at ``[length, T)``);
2. the current queries attend over slots ``< T`` only: :func:`xsv_jax.kvcache.attention.prefix_attention`
   visits key blocks up to ``T`` (a dynamic trip count), so attention costs what is valid, not
   what is allocated;
3. :meth:`LayerCache.compress`: optionally quantize the whole work buffer (slots ``>= T``
   zeroed), let the policy pick ``store`` slots (XStreamVGGT scores, a window, all) and gather
   them, so the new length is ``min(T, store)``.

A bounded cache stored as float skips step 1: the work buffer would only be a copy of the
past with the current K/V appended, so attention takes the past and the current K/V as two
parts (``prefix_attention(..., current=)``), the scores' head means are built per part, and
the gather reads each kept slot from its part. The kept slots and stored values are the same
bits as through the work buffer (``tests/test_attention.py``); the attention output differs
only in summation order.

A policy that evicts *before* attention (``evicts_before_attention``: ``infinite``,
InfiniteVGGT) reorders the step: the work buffer of step 1, then the policy's per-head kept
slots (``[B, heads, store]``, the first ``new_length`` of each head valid, ascending) from the
work buffer's keys and the layer's ``policy_state``, gathered per head; the current queries
attend over the kept slots only; the kept K/V are stored as they are, or quantized over
``[0, new_length)`` (:meth:`LayerCache._evict_and_attend`). Its layers share one budget: once a
frame, before the frame's first layer, :func:`begin_frame` lets the policy re-plan every
layer's ``policy_state`` (the budgets) from what the previous frame left in them, so such a
stream takes its frames one at a time (``stream_scan`` scans with a chunk of 1).

A policy that evicts after its block (``selects_after_block``: ``ovggt`` with
``intra_frame_keep_ratio < 1``) attends over the whole work buffer of step 1 and returns a
:class:`PendingCache` holding it; the block's :meth:`PendingCache.observe` (after the FFN) hands
the policy the FFN residual, then its per-head kept slots, gathered and stored as above.

A policy that ranks by the block's FFN residual (``"ffn_residual"`` in its ``signals``:
``ovggt``) is handed it after the block's FFN (:meth:`LayerCache.observe`, called by
:class:`xsv_jax.model.layers.Block`), and each global layer's cache reads what the layer before it
left in its state in the same frame before its step (:meth:`LayerCache.follow`, called by
:func:`xsv_jax.model.aggregator.run_layers`): OVGGT's current-frame importance travels from layer to
layer that way. A policy that reads the heads' predictions (``"predictions"``: OVGGT's
coverage anchors) gets a stored frame's depth and pose after the frame (:func:`end_frame`,
called by the stream).

A family may follow another family's history anchors (``follows_anchors``: ``ovggt``'s camera
trunk, :class:`~xsv_jax.kvcache.policies.OVGGTTrunk`, follows the global layers'). Its layers
share one budget (``camera_budget``) as above; before each frame's camera head the stream hands
it the global family's anchor registrations so far (:func:`anchor_registrations`, to
:func:`begin_frame`), which size its protected prefix (``iterations`` slots per anchor: the
first frame's and each history anchor's); after a registration (fixed interval: after that
frame's camera head; coverage: after the frame's :func:`end_frame`) :func:`sync_anchors` lets
each layer rearrange its valid prefix (a permutation of slots ``[0, length)``, gathered in the
stored form of K, V and ids) so that the anchor zone holds the new anchor frame's slots.

A chunk of frames (:class:`FrameChunk`; "Chunks of frames" in :mod:`xsv_jax.stream`) goes
through the same step once per frame, in a ``lax.scan`` over the chunk; a frame the stream
does not keep attends but leaves the cache as it was (:meth:`LayerCache.keep_if`).

Capacities (all static, so ``lax.scan`` over frames compiles once; each policy's
``capacity`` in :mod:`xsv_jax.kvcache.policies`):

=================  =========================  ======================
policy             store                      work
=================  =========================  ======================
``unbounded``      ``max_frames * N``         ``store`` (in place)
``xstream``        ``max(max_tokens, 2N)``    ``store + N``
``sliding_window`` ``max_tokens``             ``store + N``
``sink_window``    ``max(max_tokens, 2N)``    ``store + N``
``infinite``       the largest budget a layer ``store + N``
                   can get (a share of
                   ``max_tokens * layers``)
``ovggt``          as ``infinite``            ``store + N``
``ovggt`` camera   the largest budget a trunk ``store + 1``
trunk              layer can get (a share of
                   ``camera_budget``), at
                   least ``iterations * (1 +
                   max_anchors)``
=================  =========================  ======================

A cache of a policy that keeps everything until its budget is full (``keeps_prefix_until_full``:
``xstream``, ``sliding_window``, ``sink_window``) is sized by the stream when its length is
known (``init_state(max_frames=)``; ``stream_scan`` always) and the stream never fills the
budget: ``store = work = max_calls * N`` as for ``unbounded`` (``CacheSpec.holds_every_call``:
filled in place, nothing selected, a call past ``max_calls`` poisons the stream's outputs). The
camera trunk, one token a call, is the family this sizes down (``4 * max_frames`` slots a layer
instead of ``max_tokens``). A budget-sized cache of such a policy selects and gathers at every
step, also while its budget has room (the kept slots are then the valid ones, where they were;
what that costs: docs/benchmark.md, "What a bounded cache costs").

Gradients through the cache
---------------------------
The cache is an ordinary part of the differentiated program (``jax.grad`` through
``stream_scan`` / ``stream_step``); what each stage does to a gradient:

* **Attention** over the work buffer: the current K/V and every *float* stored K/V (an
  unquantized cache, or ``straight_through=True``) carry their exact gradient back to the
  step that computed them, through the ``lax.scan`` carry.
* **Pruning** (``xstream`` / ``sliding_window``): the kept indices come from ``lax.top_k`` /
  arithmetic on the length, so the *selection* is a stop-gradient (no gradient reaches the
  queries or keys through the scores); the *gather* is differentiable, so each kept token
  receives the gradient of its stored copy and a dropped token receives none from later steps.
* **Quantization**, packed storage (default): the stored codes and zero points are integers,
  so no gradient can flow through them, and :func:`_materialize` applies ``stop_gradient`` to
  the dequantized past as a whole (also to the float scales, whose only derivative would be
  that of each group's min/max) -- a packed quantized past is a *constant* to autodiff: the
  gradient of later frames w.r.t. the K/V (and so the inputs) of earlier frames is exactly 0
  along that path.
* **Quantization**, ``straight_through=True``: one step quantizes its work buffer as usual
  (same codes, same scores, same selection) and stores the fake-quantized values as float,
  ``sg(fake_quant(x)) + (x - sg(x))`` on the valid slots (``sg`` = ``stop_gradient``): bit-equal
  to dequantizing the packed codes, with the identity (straight-through) Jacobian w.r.t. the
  pre-quantization K/V ``x``. The next step attends over those floats, so a frame's gradient
  reaches earlier frames' K/V as if the quantizer were the identity. It costs the memory of an
  unquantized cache (float K/V), which is why it is an option for training and not the
  default. Slots past the valid length are stored as exact zeros (no gradient).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from xsv_jax.kvcache import formats, prune
from xsv_jax.kvcache.attention import computed_after, prefix_attention
from xsv_jax.kvcache.policies import (
    BlockSignals,
    CachePolicy,
    Capacity,
    EvictionStep,
    FramePredictions,
    SelectionStep,
    get_policy,
    policy_names,
)
from xsv_jax.kvcache.quant import QUANT_MODES, Quantizer

Array = jax.Array

# XStreamVGGT quantizes a cached attention only when its head_dim is 64 (the aggregator's
# global blocks in the released model, never the 128-wide camera trunk).
QUANT_HEAD_DIM = 64
SCALE_DTYPES = ("float32", "float16", "bfloat16")


@dataclasses.dataclass(frozen=True)
class CacheConfig:
    """How the streaming KV cache is bounded and stored.

    Attributes:
      policy: a registered policy name (:mod:`xsv_jax.kvcache.policies`): ``"xstream"`` (XStreamVGGT
        top-k pruning, the default), ``"sliding_window"`` (keep the last ``max_tokens``
        positions), ``"sink_window"`` (the first frame plus the most recent tokens),
        ``"infinite"`` (InfiniteVGGT: the first frame plus the most diverse keys, per head, in
        per-layer budgets), ``"ovggt"`` (OVGGT: a protected prefix of the first frame and history
        anchors, then the old tokens' key diversity mixed with the current tokens' importance,
        FFN-residual or kept-key diversity, in InfiniteVGGT's per-layer budgets) or
        ``"unbounded"`` (StreamVGGT: keep everything; capacity ``max_frames`` frames).
      max_tokens: token budget per cached attention (the reference's ``KV_CACHE_SIZE``); under
        ``"infinite"`` the global layers share ``max_tokens * layers`` (the reference's
        ``total_budget``) and each camera trunk layer has ``max_tokens``; under ``"ovggt"`` the
        global layers share it as under ``"infinite"`` and the camera trunk's layers share the
        policy option ``camera_budget`` (default 384, the reference's) instead.
      pool_size: query pooling group for the pruning scores (``KV_POOL_SIZE``).
      quant: ``"KCVT"`` | ``"KTVT"`` | ``"KTVC"`` | ``"KCVC"`` | ``None``; ``"auto"`` (default)
        means the policy's default: ``"KCVT"`` for ``policy="xstream"`` (the paper's setting),
        ``None`` for the others, whose references store unquantized.
      bits: 4 or 2.
      group_size: quantization group (consecutive tokens for per-channel, channels for
        per-token groups).
      scale_dtype: dtype of stored scales (``"float32"`` reproduces the reference exactly;
        ``"float16"`` / ``"bfloat16"`` save memory).
      record_ids: also keep each stored token's identity (for inspection and parity tests).
      straight_through: for training through a quantized cache: store the fake-quantized K/V
        as float with a straight-through gradient instead of packed codes (values bit-equal
        to the packed storage; memory of an unquantized cache). No effect without ``quant``.
        See "Gradients through the cache" in the module docstring.
      budget_cap: ``policy="infinite"`` (and ``"ovggt"``, whose budgets are the same) only:
        each layer's buffer holds at most ``budget_cap * max_tokens`` tokens (>= 1), and a
        larger budget is cut to it (the rest of the total is left unused). None (default): the
        largest budget the rule can give (``5.85 * max_tokens`` a layer for 24 layers), never
        cut: the reference's rule exactly. (OVGGT's camera trunk, whose layers share
        ``camera_budget``, is not capped.)
      policy_options: ``((field, value), ...)`` set on the policy object (a field of its class
        in :mod:`xsv_jax.kvcache.policies`), e.g. ``(("anchor_interval", 50),)`` for ``"ovggt"``.
    """

    policy: str = "xstream"
    max_tokens: int = 2048
    pool_size: int = 16
    quant: Optional[str] = "auto"
    bits: int = 4
    group_size: int = 64
    scale_dtype: str = "float32"
    record_ids: bool = False
    straight_through: bool = False
    budget_cap: Optional[float] = None
    policy_options: tuple = ()

    def __post_init__(self):
        policy_cls = get_policy(self.policy)
        if self.quant == "auto":
            object.__setattr__(self, "quant", policy_cls.default_quant)
        if self.quant is not None and self.quant not in QUANT_MODES:
            raise ValueError(f"unknown quantization mode {self.quant!r}; expected one of {tuple(QUANT_MODES)} or None")
        if self.bits not in (2, 4):
            raise ValueError(f"bits must be 2 or 4, got {self.bits}")
        if self.group_size <= 0:
            raise ValueError(f"group_size must be positive, got {self.group_size}")
        if self.max_tokens <= 0 or self.pool_size <= 0:
            raise ValueError("max_tokens and pool_size must be positive")
        if self.budget_cap is not None and not policy_cls.shares_budget:
            raise ValueError(f"budget_cap applies to policy='infinite' only, not {self.policy!r}")
        if self.budget_cap is not None and not (
            isinstance(self.budget_cap, (int, float)) and not isinstance(self.budget_cap, bool) and self.budget_cap >= 1
        ):
            raise ValueError(f"budget_cap must be None or a number >= 1 (times max_tokens), got {self.budget_cap!r}")
        if self.scale_dtype not in SCALE_DTYPES:
            raise ValueError(f"scale_dtype must be float32, float16 or bfloat16, got {self.scale_dtype!r}")
        if self.policy_options:
            object.__setattr__(self, "policy_options", tuple((str(k), v) for k, v in self.policy_options))
            fields = {f.name for f in dataclasses.fields(policy_cls)} if dataclasses.is_dataclass(policy_cls) else set()
            unknown = [k for k, _ in self.policy_options if k not in fields]
            if unknown:
                raise ValueError(f"policy {self.policy!r} has no option {unknown[0]!r}; its options: {sorted(fields)}")
            _ = self.selector  # the policy checks the values

    def replace(self, **changes) -> "CacheConfig":
        return dataclasses.replace(self, **changes)

    @property
    def selector(self) -> CachePolicy:
        """The policy object (from the registry in :mod:`xsv_jax.kvcache.policies`)."""
        policy = get_policy(self.policy).from_config(self)
        return dataclasses.replace(policy, **dict(self.policy_options)) if self.policy_options else policy

    @property
    def bounded(self) -> bool:
        return get_policy(self.policy).bounded

    def quantizer(self, head_dim: int) -> Optional[Quantizer]:
        """The quantizer of an attention with this head_dim, or None (the reference's rule:
        only head_dim 64 is quantized)."""
        if self.quant is None or head_dim != QUANT_HEAD_DIM:
            return None
        return Quantizer.from_mode(self.quant, bits=self.bits, group_size=self.group_size, scale_dtype=self.scale_dtype)

    def quantizes(self, head_dim: int) -> bool:
        """Whether an attention with this head_dim stores quantized K/V."""
        return self.quantizer(head_dim) is not None

    def check_tokens(self, n: int, head_dim: int, what: str) -> None:
        """Clear errors for settings that cannot work with ``n`` tokens per call."""
        self.selector.check(n, self.max_tokens, what)
        qz = self.quantizer(head_dim)
        if qz is not None:
            qz.check(head_dim, self.quant)

    def capacity(self, n: int, max_calls: int = 1) -> Capacity:
        """Static slot counts for ``n`` tokens per call (``max_calls`` calls when unbounded)."""
        return self.selector.capacity(n, self.max_tokens, max_calls)


@dataclasses.dataclass(frozen=True)
class CacheSpec:
    """The static description of one layer's cache (hashable; not a pytree leaf)."""

    policy: CachePolicy
    quantizer: Optional[Quantizer]
    straight_through: bool
    cap: Capacity
    n: int  # tokens per call
    #: The store holds every call the stream makes (``unbounded``, or a policy that keeps its
    #: prefix until full sized by the stream's length): nothing is ever selected, and a call
    #: past the store overflows (the stream poisons its outputs).
    holds_every_call: bool = False

    @property
    def packed(self) -> bool:
        """Whether K/V are stored as packed codes (quantized, not straight-through)."""
        return self.quantizer is not None and not self.straight_through


Stored = Union[Array, formats.StorageFormat]


def _materialize(stored: Stored, new: Array) -> Array:
    """Stored K or V -> float ``[B, heads, store, head_dim]`` in the dtype of ``new`` (the
    current call's K or V ``[B, heads, N, head_dim]``).

    Float storage passes through unchanged (with its gradient). Packed quantized storage is
    dequantized under ``stop_gradient``: its codes and zero points are integers, so the past it
    holds is a constant to autodiff (see "Gradients through the cache" in the module docstring;
    use ``CacheConfig(straight_through=True)`` for a gradient through quantization); the
    dequantization runs with the layer, once ``new`` exists (:func:`computed_after`).
    """
    if not formats.is_stored(stored):
        return stored
    return computed_after(jax.lax.stop_gradient(stored.dequantize(new.dtype)), new)


def _straight_through(x_work: Array, stored: formats.StorageFormat, valid_len: Array) -> Array:
    """Fake-quantized ``x_work`` as float with the identity Jacobian on valid slots.

    ``sg(dequantize(stored)) + (x - sg(x))`` with ``x`` = ``x_work`` zeroed at slots
    ``>= valid_len`` (a format's ``quantize`` ignores them).
    The added term is an exact 0.0 in the forward pass, so the value is bit-equal to
    ``dequantize(stored)``; its derivative w.r.t. ``x_work`` is 1 on valid slots, 0 elsewhere.

    Args:
      x_work: ``[B, heads, Cap, D]`` float work buffer.
      stored: the quantizer's ``quantize(x_work, valid_len, ...)``.
      valid_len: int32 scalar T.

    Returns:
      ``[B, heads, Cap, D]`` in ``x_work.dtype``.
    """
    valid = jnp.arange(x_work.shape[2], dtype=jnp.int32) < jnp.asarray(valid_len, jnp.int32)
    x = jnp.where(valid[:, None], x_work, jnp.zeros((), x_work.dtype))
    fq = jax.lax.stop_gradient(stored.dequantize(x_work.dtype))
    return fq + (x - jax.lax.stop_gradient(x))


def _write(buf: Array, new: Array, at: Array, axis: int) -> Array:
    return jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), at, axis=axis)


def _gather_parts(past: Array, new: Array, idx: Array, length: Array) -> Array:
    """The work-buffer gather ``gather_tokens(work, idx)`` read from its two parts: slot ``j``
    is ``past[j]`` for ``j < length`` and ``new[j - length]`` after it.

    Args:
      past: ``[B, heads, store, D]``; new: ``[B, heads, N, D]``; idx: ``[B, keep]`` work slots.

    Returns:
      ``[B, heads, keep, D]``.
    """
    store, n = past.shape[2], new.shape[2]
    from_past = (idx < length)[:, None, :, None]
    a = prune.gather_tokens(past, jnp.clip(idx, 0, store - 1))
    b = prune.gather_tokens(new.astype(past.dtype), jnp.clip(idx - length, 0, n - 1))
    return jnp.where(from_past, a, b)


def _gather(stored: Stored, idx: Array) -> Stored:
    if formats.is_stored(stored):
        return stored.gather(idx)
    return prune.gather_tokens(stored, idx)


@struct.dataclass
class LayerCache:
    """The KV cache of one attention layer (the layout is in the module docstring)."""

    k: Stored
    v: Stored
    ids: Optional[Array]
    length: Array
    spec: CacheSpec = struct.field(pytree_node=False)
    policy_state: Any = None

    @property
    def store(self) -> int:
        return self.spec.cap.store

    def extend(self, k_new: Array, v_new: Array) -> tuple[Array, Array, Array]:
        """Step 1: the work buffers with the current K/V written at ``[length, T)``.

        Args:
          k_new, v_new: ``[B, heads, N, D]`` of the current call (post-norm, post-RoPE keys).

        Returns:
          ``k_work, v_work`` ``[B, heads, work, D]`` and ``T`` (int32 ``[]``, valid slots).
        """
        cap = self.spec.cap
        out = []
        for stored, new in ((self.k, k_new), (self.v, v_new)):
            past = _materialize(stored, new)
            if cap.work > cap.store:
                past = jnp.pad(past, ((0, 0), (0, 0), (0, cap.work - cap.store), (0, 0)))
            out.append(_write(past, new, self.length, axis=2))
        return out[0], out[1], self.length + k_new.shape[2]

    def compress(self, q_new: Array, k_work: Array, v_work: Array, new_ids: Optional[Array] = None) -> "LayerCache":
        """Step 3: quantize (optionally), select ``store`` slots and gather them.

        Gradients (see "Gradients through the cache" in the module docstring): the selection
        (scores, ``top_k``, indices) is non-differentiable, the gather passes each kept token's
        gradient back to its work-buffer slot; packed quantized K/V pass none, straight-through
        quantized K/V pass it as if quantization were the identity.

        Args:
          q_new: ``[B, heads, N, D]`` the current queries (post-norm, post-RoPE), for the scores.
          k_work, v_work: from :meth:`extend`.
          new_ids: ``[B, N]`` identities of the current tokens (when ids are recorded).

        Returns:
          The layer's cache after this step (length ``min(T, store)``).
        """
        spec = self.spec
        n = q_new.shape[2]
        total = self.length + n
        qz = spec.quantizer
        if qz is not None:  # scores read the stored keys' values
            k_s, k_score = qz.quantize(k_work, total, "k", return_values=True)
            v_s = qz.quantize(v_work, total, "v")
            if spec.straight_through:
                k_s, v_s = _straight_through(k_work, k_s, total), _straight_through(v_work, v_s, total)
        else:
            k_s, v_s, k_score = k_work, v_work, k_work

        ids = self._work_ids(new_ids)

        step = SelectionStep(
            total=total,
            n=n,
            store=spec.cap.store,
            batch=k_work.shape[0],
            scores=lambda pool: prune.xstream_scores(q_new, k_score, total, n, pool),
            queries=q_new,
            keys=lambda: k_score,
        )
        idx = None if spec.holds_every_call else spec.policy.select(step)
        if idx is not None:
            k_s, v_s = _gather(k_s, idx), _gather(v_s, idx)
            ids = None if ids is None else jnp.take_along_axis(ids, idx, axis=1)
        new_length = jnp.minimum(total, spec.cap.store).astype(jnp.int32)
        return LayerCache(k_s, v_s, ids, new_length, spec)

    def _work_ids(self, new_ids: Optional[Array]) -> Optional[Array]:
        """The ids of the work buffer's slots (``-1`` past the stored ones), or None."""
        ids, cap = self.ids, self.spec.cap
        if ids is None:
            return None
        axis = ids.ndim - 1  # [B, store], or [B, heads, store] (per-head ids)
        if cap.work > cap.store:
            ids = jnp.pad(ids, [(0, 0)] * axis + [(0, cap.work - cap.store)], constant_values=-1)
        if axis == 2:
            new_ids = jnp.broadcast_to(new_ids[:, None], (*ids.shape[:2], new_ids.shape[-1]))
        return _write(ids, new_ids, self.length, axis=axis)

    @property
    def attends_in_parts(self) -> bool:
        """Whether a step keeps the past and the current K/V apart (float storage with room for
        a call beyond ``store``: no work buffer is materialised; see the module docstring)."""
        spec = self.spec
        return spec.quantizer is None and spec.cap.work > spec.cap.store

    def attend(
        self, q: Array, k_new: Array, v_new: Array, new_ids: Optional[Array] = None
    ) -> tuple[Array, "LayerCache"]:
        """One cached attention step: the current queries attend over the stored past and the
        current K/V, then the cache takes in the current K/V and compresses itself.

        Args:
          q, k_new, v_new: ``[B, heads, N, D]`` of the current call (post-norm, post-RoPE).
          new_ids: ``[B, N]`` identities of the current tokens (when ids are recorded).

        Returns:
          ``(out [B, heads, N, D], the layer's cache after this step)``.
        """
        if self.spec.policy.selects_after_block:
            return self._attend_then_defer(q, k_new, v_new, new_ids)
        if self.spec.policy.evicts_before_attention:
            return self._evict_and_attend(q, k_new, v_new, new_ids)
        if self.attends_in_parts:
            out = prefix_attention(q, self.k, self.v, self.length, current=(k_new, v_new))
            return out, self._compress_parts(q, k_new, v_new, new_ids)
        k_work, v_work, total = self.extend(k_new, v_new)
        out = prefix_attention(q, k_work, v_work, total)
        return out, self.compress(q, k_work, v_work, new_ids)

    def _compress_parts(self, q_new: Array, k_new: Array, v_new: Array, new_ids: Optional[Array]) -> "LayerCache":
        """:meth:`compress` of the work buffer ``extend`` would build, without building it."""
        spec = self.spec
        n = q_new.shape[2]
        total = self.length + n
        ids = self._work_ids(new_ids)

        def scores(pool):
            # the head mean is per slot, so the work buffer's is the parts' means put in place
            k_mean = prune.head_mean(self.k)
            k_mean = jnp.pad(k_mean, ((0, 0), (0, spec.cap.work - spec.cap.store), (0, 0)))
            k_mean = _write(k_mean, prune.head_mean(k_new), self.length, axis=1)
            return prune.xstream_scores_from_mean(q_new, k_mean, total, n, pool)

        def keys():
            past = jnp.pad(self.k, ((0, 0), (0, 0), (0, spec.cap.work - spec.cap.store), (0, 0)))
            return _write(past, k_new, self.length, axis=2)

        step = SelectionStep(
            total=total, n=n, store=spec.cap.store, batch=k_new.shape[0], scores=scores, queries=q_new, keys=keys
        )
        idx = spec.policy.select(step)
        k_s = _gather_parts(self.k, k_new, idx, self.length)
        v_s = _gather_parts(self.v, v_new, idx, self.length)
        ids = None if ids is None else jnp.take_along_axis(ids, idx, axis=1)
        new_length = jnp.minimum(total, spec.cap.store).astype(jnp.int32)
        return LayerCache(k_s, v_s, ids, new_length, spec)

    def _evict_and_attend(
        self, q: Array, k_new: Array, v_new: Array, new_ids: Optional[Array]
    ) -> tuple[Array, "LayerCache"]:
        """:meth:`attend` for a policy that evicts before attention (see the module docstring):
        the work buffer, the policy's per-head kept slots, attention over them, then the kept
        K/V stored (quantized over their new valid length when the cache quantizes)."""
        spec = self.spec
        cap = spec.cap
        k_work, v_work, total = self.extend(k_new, v_new)
        step = EvictionStep(k=k_work, total=total, n=q.shape[2], store=cap.store, state=self.policy_state)
        idx, new_length, policy_state = spec.policy.evict(step)
        idx = jax.lax.stop_gradient(idx)
        k_kept, v_kept = prune.gather_per_head(k_work, idx), prune.gather_per_head(v_work, idx)
        out = prefix_attention(q, k_kept, v_kept, new_length)
        return out, self._kept(k_kept, v_kept, idx, new_length, policy_state, self._work_ids(new_ids))

    def _kept(
        self, k_kept: Array, v_kept: Array, idx: Array, length: Array, policy_state: Any, work_ids: Optional[Array]
    ) -> "LayerCache":
        """The cache after an eviction: the kept K/V ``[B, heads, store, D]`` of the per-head
        work slots ``idx`` (valid ``[0, length)``) stored, their ids, the policy's new state."""
        ids = None if work_ids is None else jnp.take_along_axis(work_ids, idx, axis=2)
        k_s, v_s = self._store_kept(k_kept, length, "k"), self._store_kept(v_kept, length, "v")
        return LayerCache(k_s, v_s, ids, length, self.spec, policy_state)

    def _attend_then_defer(
        self, q: Array, k_new: Array, v_new: Array, new_ids: Optional[Array]
    ) -> tuple[Array, "PendingCache"]:
        """:meth:`attend` for a policy that selects after its block (``selects_after_block``):
        the current queries attend over the whole work buffer (the past and every current
        token); the selection waits for the block's FFN (:meth:`PendingCache.observe`)."""
        k_work, v_work, total = self.extend(k_new, v_new)
        out = prefix_attention(q, k_work, v_work, total)
        return out, PendingCache(self, k_work, v_work, total, self._work_ids(new_ids), q.shape[2])

    def _store_kept(self, kept: Array, length: Array, which: str) -> Stored:
        """``kept [B, heads, store, D]`` (valid ``[0, length)``) in the stored form: as it is, or
        quantized over a work-sized buffer and cut to ``store`` slots (the layout of every
        quantized cache, so the state keeps its structure)."""
        spec = self.spec
        qz = spec.quantizer
        if qz is None:
            return kept
        cap = spec.cap
        work = jnp.pad(kept, ((0, 0), (0, 0), (0, cap.work - cap.store), (0, 0)))
        stored = qz.quantize(work, length, which)
        if spec.straight_through:
            stored = _straight_through(work, stored, length)
        first = jnp.broadcast_to(jnp.arange(cap.store, dtype=jnp.int32), (kept.shape[0], cap.store))
        return _gather(stored, first)

    def observe(self, ffn_residual: Array) -> "LayerCache":
        """This cache after its block's FFN: a policy that ranks by the block's FFN residual
        (``"ffn_residual"`` in its ``signals``) takes it into its state; unchanged otherwise.

        ``ffn_residual``: ``[B, N, C]`` what the FFN added to the current call's tokens."""
        policy = self.spec.policy
        if "ffn_residual" not in policy.signals:
            return self
        return self.replace(policy_state=policy.observe(BlockSignals(ffn_residual), self.policy_state))

    def follow(self, previous: "LayerCache") -> "LayerCache":
        """This cache before its step, given the layer before it in the family after its block
        in the same frame (the policy's :meth:`~xsv_jax.kvcache.policies.CachePolicy.follow`)."""
        return self.replace(policy_state=self.spec.policy.follow(previous.policy_state, self.policy_state))

    def rearranged(self, slots: Array) -> "LayerCache":
        """This cache with its slots reordered: new slot ``j`` holds old slot ``slots[j]``
        (``slots`` ``[store]`` int32, the same for every stream and head)."""
        idx = jnp.broadcast_to(slots, (formats.logical_shape(self.k)[0], self.store))
        ids = self.ids
        if ids is not None:
            ids = jnp.take_along_axis(ids, jnp.broadcast_to(slots, ids.shape), axis=-1)
        return self.replace(k=_gather(self.k, idx), v=_gather(self.v, idx), ids=ids)

    def keep_if(self, keep: Array, old: "LayerCache") -> "LayerCache":
        """This cache where ``keep`` (bool ``[]``), else ``old`` (a skipped call leaves it as it was)."""

        def select(a, b):
            return jax.tree.map(lambda x, y: jnp.where(keep, x, y), a, b)

        if not self.spec.holds_every_call or self.spec.quantizer is not None:
            # (a quantized call re-quantizes the whole buffer: its groups' scales saw the call's
            # tokens, so the stored past changed too and only the old buffers undo it)
            return select(self, old)
        # a float call into a cache that holds every call only wrote past the old valid prefix:
        # keeping the old length undoes it without touching (or copying) the buffers
        return self.replace(length=jnp.where(keep, self.length, old.length), ids=select(self.ids, old.ids))


@struct.dataclass
class PendingCache:
    """A layer's cache between its step's attention and the end of its block, under a policy
    that selects after the block (``selects_after_block``: OVGGT's two-stage pruning).

    The step attended over the whole work buffer; :meth:`observe` (the block, after its FFN)
    hands the FFN residual to the policy (:meth:`LayerCache.observe`), lets it choose the kept
    per-head slots of the work buffer (:meth:`~xsv_jax.kvcache.policies.CachePolicy.evict`,
    with the state that left) and stores them: a :class:`LayerCache` again.

    Attributes:
      before: the layer's cache before the step.
      k_work, v_work: ``[B, heads, work, D]`` the step's work buffer (valid ``[0, total)``).
      total: int32 ``[]`` its valid slots.
      work_ids: the work buffer's ids ``[B, heads, work]``, or None.
      n: static tokens of the current call.
    """

    before: LayerCache
    k_work: Array
    v_work: Array
    total: Array
    work_ids: Optional[Array]
    n: int = struct.field(pytree_node=False)

    @property
    def spec(self) -> CacheSpec:
        return self.before.spec

    def observe(self, ffn_residual: Array) -> LayerCache:
        """The layer's cache after its block: the policy's selection stored."""
        layer = self.before.observe(ffn_residual)
        cap = self.spec.cap
        step = EvictionStep(k=self.k_work, total=self.total, n=self.n, store=cap.store, state=layer.policy_state)
        idx, new_length, policy_state = self.spec.policy.evict(step)
        idx = jax.lax.stop_gradient(idx)
        k_kept, v_kept = prune.gather_per_head(self.k_work, idx), prune.gather_per_head(self.v_work, idx)
        return layer._kept(k_kept, v_kept, idx, new_length, policy_state, self.work_ids)


#: A family of cached layers (the aggregator's global blocks, or the camera trunk).
KVCache = tuple[LayerCache, ...]


@struct.dataclass
class FrameChunk:
    """One layer's cache, taken through a chunk of ``c`` frames one frame at a time.

    A layer whose queries and keys arrive for ``c`` frames at once (``[B, heads, c * N, D]``:
    the blocks' GEMMs batched over the chunk) still attends frame after frame: frame ``i``'s
    queries see the cache as frames ``0 .. i-1`` of the chunk left it, exactly as ``c`` calls of
    :meth:`LayerCache.attend` would, in a ``lax.scan`` over the chunk. A frame with ``keep``
    False attends but is not stored. A chunk of one frame is the layer's own step: its block
    signals are that frame's, so :meth:`observe` and :meth:`follow` hand them to the layer's
    policy as :class:`LayerCache` does (a longer chunk refuses a policy that reads them). Same
    interface as :class:`LayerCache` for :class:`xsv_jax.model.layers.Attention`.

    Attributes:
      layer: the layer's cache (before the chunk; after it, in what :meth:`attend` returns).
      keep: bool ``[c]``, which frames the cache takes in.
      lengths: int32 ``[c]`` valid slots after each frame (set by :meth:`attend`).
    """

    layer: LayerCache
    keep: Array
    lengths: Optional[Array] = None

    def attend(
        self, q: Array, k_new: Array, v_new: Array, new_ids: Optional[Array] = None
    ) -> tuple[Array, "FrameChunk"]:
        """``q, k_new, v_new`` ``[B, heads, c * N, D]``, ``new_ids`` ``[B, c * N]`` (frame-major) ->
        ``(out [B, heads, c * N, D], the chunk with the layer's cache after its last frame)``."""
        b, h, cn, d = q.shape
        c = self.keep.shape[0]
        n = cn // c
        if c == 1:  # the layer's own step: no loop to carry the cache through (XLA updates it in place)
            out, new = self.layer.attend(q, k_new, v_new, new_ids)
            if isinstance(new, PendingCache):  # selects after the block: kept or not in observe
                return out, FrameChunk(new, self.keep)
            new = new.keep_if(self.keep[0], self.layer)
            return out, FrameChunk(new, self.keep, new.length[None])
        if self.layer.spec.policy.selects_after_block:
            raise ValueError(
                f"policy {self.layer.spec.policy.name!r} selects after each frame's block: "
                f"it streams one frame at a time"
            )

        def per_frame(x):  # -> [c, B, heads, N, D]
            return jnp.moveaxis(x.reshape(b, h, c, n, d), 2, 0)

        ids = None if new_ids is None else jnp.moveaxis(new_ids.reshape(b, c, n), 1, 0)

        def frame(layer, xs):
            q_f, k_f, v_f, ids_f, keep = xs
            out, new = layer.attend(q_f, k_f, v_f, ids_f)
            new = new.keep_if(keep, layer)
            return new, (out, new.length)

        layer, (out, lengths) = jax.lax.scan(
            frame, self.layer, (per_frame(q), per_frame(k_new), per_frame(v_new), ids, self.keep)
        )
        return jnp.moveaxis(out, 0, 2).reshape(b, h, cn, d), FrameChunk(layer, self.keep, lengths)

    @property
    def frames(self) -> int:
        """``c``, the frames of the chunk."""
        return self.keep.shape[0]

    def observe(self, ffn_residual: Array) -> "FrameChunk":
        """:meth:`LayerCache.observe` of a chunk of one frame; a longer chunk's block signals mix
        its frames, so a policy that reads them streams one frame at a time."""
        if self.frames == 1:
            new = self.layer.observe(ffn_residual)
            if isinstance(self.layer, PendingCache):
                new = new.keep_if(self.keep[0], self.layer.before)
                return FrameChunk(new, self.keep, new.length[None])
            return self.replace(layer=new)
        if "ffn_residual" in self.layer.spec.policy.signals:
            raise ValueError(
                f"policy {self.layer.spec.policy.name!r} reads each frame's block signals: "
                f"it streams one frame at a time"
            )
        return self

    def follow(self, previous: "FrameChunk") -> "FrameChunk":
        """:meth:`LayerCache.follow` of a chunk of one frame (see :meth:`observe`)."""
        if self.frames == 1:
            return self.replace(layer=self.layer.follow(previous.layer))
        return self.observe(None)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _empty_stored(spec: CacheSpec, batch: int, heads: int, head_dim: int, dtype) -> tuple[Stored, Stored]:
    """Zero-filled K, V in the stored form (new buffers at each call). Jitted: op by op, the
    quantizer would compile dozens of small programs at every ``init_state``."""
    cap = spec.cap
    if not spec.packed:
        # straight-through storage is float: the zeros equal dequantize(quantize(zeros)).
        # K and V are separate buffers (a step donates and updates them in place).
        return tuple(jnp.zeros((batch, heads, cap.store, head_dim), dtype) for _ in "kv")
    # each format's empty form (quantized at run time, here and inside any program that builds
    # a state: stream_scan, training)
    return tuple(spec.quantizer.empty(which, batch, heads, cap.work, cap.store, head_dim, dtype) for which in "kv")


def init_kv_cache(
    cache: CacheConfig,
    *,
    layers: int,
    batch: int,
    heads: int,
    head_dim: int,
    tokens_per_call: int,
    max_calls: Optional[int] = None,
    dtype=jnp.float32,
    shared_budget: bool = False,
    frame_layout: Optional[tuple[int, tuple[int, int], tuple[int, int]]] = None,
    trunk_iterations: Optional[int] = None,
) -> KVCache:
    """Empty caches for ``layers`` attentions of ``heads x head_dim`` with ``tokens_per_call``.

    ``max_calls``: the calls the stream will make at most, or None when unknown (required for
    ``policy="unbounded"``, its capacity; a policy that keeps its prefix until full holds
    ``min(store, max_calls * tokens_per_call)`` slots, see "Capacities" in the module docstring).
    ``shared_budget``: the layers share one budget when the policy can (``shares_budget``, see
    :func:`begin_frame`); otherwise each layer is a family of one. ``frame_layout``: ``(special,
    (gh, gw), (H, W))`` when each call is a frame of ``H x W`` pixels, ``special`` tokens and a
    ``gh x gw`` patch grid (the policy's :meth:`~xsv_jax.kvcache.policies.CachePolicy.for_frames`).
    ``trunk_iterations``: the family is the camera head's trunk, one pose token a call and
    ``trunk_iterations`` calls a frame (the policy's :meth:`~xsv_jax.kvcache.policies.
    CachePolicy.for_trunk`; a trunk policy of its own, OVGGT's, shares its budget across the
    trunk's layers).
    """
    policy = cache.selector
    if trunk_iterations is not None:
        policy = policy.for_trunk(trunk_iterations)
        shared_budget = shared_budget or policy.follows_anchors
    policy = policy.for_family(layers if shared_budget else 1)
    if frame_layout is not None:
        policy = policy.for_frames(*frame_layout)
    cap = policy.capacity(tokens_per_call, cache.max_tokens, max_calls or 1)
    holds_every_call = not policy.bounded
    if max_calls and policy.bounded and policy.keeps_prefix_until_full and max_calls * tokens_per_call <= cap.store:
        # the stream never fills the budget: a cache sized by what it will hold, filled in place
        cap, holds_every_call = Capacity(max_calls * tokens_per_call, max_calls * tokens_per_call), True
    spec = CacheSpec(policy, cache.quantizer(head_dim), cache.straight_through, cap, tokens_per_call, holds_every_call)
    ids_shape = (batch, heads, spec.cap.store) if policy.evicts_before_attention else (batch, spec.cap.store)
    out = []
    for i in range(layers):
        k, v = _empty_stored(spec, batch, heads, head_dim, dtype)
        ids = jnp.full(ids_shape, -1, jnp.int32) if cache.record_ids else None
        state = policy.init_state(i if shared_budget else 0, batch)
        out.append(LayerCache(k, v, ids, jnp.zeros((), jnp.int32), spec, state))
    return tuple(out)


def begin_frame(kv: KVCache, registrations: Optional[Array] = None) -> KVCache:
    """A family's caches before a frame: its policy re-plans the layers' states from what they
    carried out of the previous frame (InfiniteVGGT's budgets); unchanged for the others. A
    family that follows another's anchors (``follows_anchors``: OVGGT's camera trunk) also takes
    that family's history-anchor ``registrations`` so far (int32 ``[]``, :func:`anchor_registrations`)."""
    policy = kv[0].spec.policy
    states = tuple(layer.policy_state for layer in kv)
    if policy.shares_budget and policy.layers > 1:
        states = policy.begin_frame(states)
    elif not policy.follows_anchors:
        return kv
    if policy.follows_anchors and registrations is not None:
        states = policy.with_anchors(states, registrations)
    return tuple(layer.replace(policy_state=state) for layer, state in zip(kv, states))


def anchor_registrations(kv: KVCache) -> Optional[Array]:
    """History anchors a frame family's policy has registered so far (int32 ``[]``, every
    registration counted; OVGGT's, :meth:`~xsv_jax.kvcache.policies.CachePolicy.registrations`),
    or None."""
    return kv[0].spec.policy.registrations(tuple(layer.policy_state for layer in kv))


def sync_anchors(kv: Optional[KVCache], registrations: Optional[Array]) -> Optional[KVCache]:
    """A family that follows another's anchors (``follows_anchors``: OVGGT's camera trunk) after
    that family's ``registrations`` so far: on a new one each layer rearranges its slots (the
    policy's :meth:`~xsv_jax.kvcache.policies.CachePolicy.anchor_sync`, a gather of K, V and ids
    in their stored form); unchanged otherwise."""
    if kv is None or registrations is None or not kv[0].spec.policy.follows_anchors:
        return kv
    policy = kv[0].spec.policy
    out = []
    for layer in kv:
        slots, state = policy.anchor_sync(layer.length, layer.policy_state, registrations)
        out.append(layer.rearranged(jax.lax.stop_gradient(slots)).replace(policy_state=state))
    return tuple(out)


def end_frame(kv: KVCache, depth: Optional[Array], pose_enc: Optional[Array], image_hw: tuple[int, int]) -> KVCache:
    """A family's caches after a stored frame, given what the heads predicted of it (``depth``
    ``[B, H, W]``, ``pose_enc`` ``[B, 9]``, or None): a policy that reads predictions
    (``"predictions"`` in its ``signals``: OVGGT's coverage anchors) updates the layers' states;
    unchanged for the others."""
    policy = kv[0].spec.policy
    if "predictions" not in policy.signals:
        return kv
    states = policy.end_frame(
        tuple(layer.policy_state for layer in kv), FramePredictions(depth, pose_enc, tuple(image_hw))
    )
    return tuple(layer.replace(policy_state=state) for layer, state in zip(kv, states))


def cache_length(kv: KVCache) -> Array:
    """Valid slots of a family (every layer holds the same number; under ``policy="infinite"``,
    whose layers have their own budgets, the first layer's)."""
    return kv[0].length


def stacked(kv: KVCache, field: str) -> Any:
    """One field (``"k"``, ``"v"``, ``"ids"``) of every layer, stacked: ``[layers, ...]``."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[getattr(layer, field) for layer in kv])


# ------------------------------------------------------------------------------ accounting
def tree_nbytes(tree: Any) -> int:
    """Bytes of ``tree`` (arrays or ``jax.ShapeDtypeStruct``): each stored K/V as its format
    counts it, every other leaf's size times itemsize (:func:`xsv_jax.kvcache.formats.tree_nbytes`)."""
    return formats.tree_nbytes(tree)


def kv_elements(kv: KVCache) -> int:
    """K and V elements the caches can store (``2 * layers * B * heads * store * head_dim``)."""
    return sum(
        int(np.prod(formats.logical_shape(layer.k))) + int(np.prod(formats.logical_shape(layer.v))) for layer in kv
    )


__all__ = [
    "CacheConfig",
    "CacheSpec",
    "Capacity",
    "FrameChunk",
    "KVCache",
    "LayerCache",
    "PendingCache",
    "QUANT_HEAD_DIM",
    "anchor_registrations",
    "begin_frame",
    "cache_length",
    "end_frame",
    "init_kv_cache",
    "kv_elements",
    "policy_names",
    "stacked",
    "sync_anchors",
    "tree_nbytes",
]
