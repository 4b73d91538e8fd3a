"""Cache policies: how many slots a cached attention keeps, and which.

A policy is a small frozen object with two jobs (the cache's layout and update live in
:mod:`xsv_jax.kvcache.cache`, which calls them):

* :meth:`CachePolicy.capacity` -- the static slot counts for ``n`` tokens per call;
* :meth:`CachePolicy.select` -- after a step has written its ``n`` tokens at ``[T - n, T)`` of
  the work buffer, the ``store`` slots to keep (``[B, store]`` ascending indices whose first
  ``min(T, store)`` entries are valid), or ``None`` to keep the buffer as it is.

A policy that evicts *before* the step's attention (``evicts_before_attention``, InfiniteVGGT)
implements :meth:`CachePolicy.evict` instead of ``select``: per-head kept slots
(``[B, heads, store]``) and the new valid length, from the work buffer's keys and the layer's
own carried state (:meth:`CachePolicy.init_state`, a pytree held in
:attr:`xsv_jax.kvcache.cache.LayerCache.policy_state`). A policy whose layers share one budget
(``shares_budget``) is bound to its family's layer count (:meth:`CachePolicy.for_family`) and
re-plans every layer's state once a frame, before the frame's first layer
(:meth:`CachePolicy.begin_frame`, called by :func:`xsv_jax.kvcache.cache.begin_frame`).

A policy declares the signals it ranks by (:attr:`CachePolicy.signals`, names from
:data:`SIGNALS`) and receives them through its hooks: the current queries and the work
buffer's keys come in the step (:class:`SelectionStep`, :class:`EvictionStep`), its own carried
state in ``EvictionStep.state``; a policy that declares ``"ffn_residual"`` is also handed, after
each cached block's FFN, the block's FFN residual (:meth:`CachePolicy.observe`, a
:class:`BlockSignals`), and each layer of a family may read what the layer before it left in
its state in the same frame (:meth:`CachePolicy.follow`, called before the layer's step). A
policy that works on frames (patch grid, anchors by frame) is bound to the frame layout of
its family (:meth:`CachePolicy.for_frames`).

Policies are registered by name, so ``CacheConfig(policy="sink_window")`` and the command
lines find them. Adding one is one class::

    @register_policy
    @dataclasses.dataclass(frozen=True)
    class MyPolicy(CachePolicy):
        name: ClassVar[str] = "my_policy"
        def capacity(self, n, max_tokens, max_calls): ...
        def select(self, step): ...
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, Callable, ClassVar, NamedTuple, Optional

import jax
import jax.numpy as jnp

from xsv_jax.kvcache import diversity, prune, selective

__all__ = [
    "CachePolicy",
    "Capacity",
    "EvictionStep",
    "InfiniteVGGT",
    "POLICIES",
    "RollingState",
    "SelectionStep",
    "SinkWindow",
    "SlidingWindow",
    "TrunkState",
    "OVGGTTrunk",
    "Unbounded",
    "XStream",
    "get_policy",
    "policy_names",
    "register_policy",
]

Array = jax.Array


class Capacity(NamedTuple):
    """Static slot counts of one cached attention."""

    store: int  # slots kept between steps
    work: int  # slots of the buffer one step attends over (the stored past + the current call)


class SelectionStep(NamedTuple):
    """What a policy may look at to choose the kept slots of one step.

    Attributes:
      total: int32 ``[]`` valid slots of the work buffer (``T``; the current call at ``[T-n, T)``).
      n: static tokens of the current call.
      store: static number of slots to keep.
      batch: static batch size.
      scores: ``scores(pool_size) -> [B, work]`` XStreamVGGT scores of the work buffer (computed
        only if called).
      queries: ``[B, heads, n, D]`` the current call's queries (post-norm, post-RoPE).
      keys: ``keys() -> [B, heads, work, D]`` the work buffer's keys as the cache stores them
        (dequantized when it quantizes; built only if called); slots ``>= total`` hold anything.
    """

    total: Array
    n: int
    store: int
    batch: int
    scores: Callable[[int], Array]
    queries: Optional[Array] = None
    keys: Optional[Callable[[], Array]] = None


class EvictionStep(NamedTuple):
    """What a policy that evicts before attention sees of one step.

    Attributes:
      k: ``[B, heads, work, D]`` keys of the work buffer (the stored past, dequantized, at
        ``[0, T - n)``, the current call's keys at ``[T - n, T)``; later slots hold anything).
      total: int32 ``[]`` valid slots ``T``.
      n: static tokens of the current call (also the anchor: the first call's tokens).
      store: static slots the result indexes.
      state: the layer's policy state (:meth:`CachePolicy.init_state`).
    """

    k: Array
    total: Array
    n: int
    store: int
    state: Any


#: The signals a policy may rank by (:attr:`CachePolicy.signals`): the current call's queries
#: and the work buffer's keys (in the step), the block's FFN residual (:meth:`CachePolicy.observe`)
#: and the policy's own carried state (:meth:`CachePolicy.init_state`), and the heads' predictions
#: of a frame after it (:meth:`CachePolicy.end_frame`).
SIGNALS = ("queries", "keys", "ffn_residual", "state", "predictions")


class BlockSignals(NamedTuple):
    """What a cached block hands its policy after its FFN (:meth:`CachePolicy.observe`).

    Attributes:
      ffn_residual: ``[B, N, C]`` the FFN residual added to the current call's tokens
        (``ls2(mlp(norm2(x)))``).
    """

    ffn_residual: Array


class FramePredictions(NamedTuple):
    """What the heads predicted of the frame a stream just took in (:meth:`CachePolicy.end_frame`).

    Attributes:
      depth: ``[B, H, W]`` the depth head's depth, or None without a depth head.
      pose_enc: ``[B, 9]`` the camera head's pose encoding, or None without a camera head.
      image_hw: static ``(H, W)``.
    """

    depth: Optional[Array]
    pose_enc: Optional[Array]
    image_hw: tuple[int, int]


class CachePolicy(abc.ABC):
    """A cache policy (see the module docstring)."""

    name: ClassVar[str]
    #: Whether ``capacity`` is bounded by ``max_tokens`` (False: it grows with ``max_calls``).
    bounded: ClassVar[bool] = True
    #: The quantization mode ``CacheConfig(quant="auto")`` resolves to for this policy.
    default_quant: ClassVar[Optional[str]] = None
    #: Whether the kept slots are chosen before the step's attention (:meth:`evict`, per head)
    #: instead of after it (:meth:`select`, the same slots for every head).
    evicts_before_attention: ClassVar[bool] = False
    #: Whether the layers of a family share one budget (:meth:`for_family`, :meth:`begin_frame`);
    #: such a family streams one frame at a time (the next frame's budgets need every layer).
    shares_budget: ClassVar[bool] = False
    #: The signals the policy ranks by (a subset of :data:`SIGNALS`); the cache hands over only
    #: what is declared (``"ffn_residual"``: :meth:`observe` is called).
    signals: ClassVar[tuple[str, ...]] = ()
    #: Whether a policy that evicts (:meth:`evict`) chooses the kept slots after its block instead
    #: of before the step's attention: the step's queries attend over the whole work buffer, and
    #: :meth:`evict` runs after the block's FFN, with the state :meth:`observe` left (the layer's
    #: own FFN residual).
    selects_after_block: ClassVar[bool] = False
    #: Whether the family follows another family's history anchors (:meth:`with_anchors`,
    #: :meth:`anchor_sync`; OVGGT's camera trunk follows the global layers').
    follows_anchors: ClassVar[bool] = False
    #: Whether :meth:`select` keeps the valid slots ``[0, T)`` as they are while they fit
    #: (``T <= store``): nothing is dropped before the cache is full. Such a cache, when the
    #: stream's length is known, is sized by it where it would never fill (``max_calls * n``
    #: slots, filled in place; "Capacities" in :mod:`xsv_jax.kvcache.cache`).
    keeps_prefix_until_full: ClassVar[bool] = False

    def for_family(self, layers: int) -> "CachePolicy":
        """This policy for a family of ``layers`` cached layers that share its budget."""
        return self

    def for_frames(self, special: int, grid: tuple[int, int], image_hw: tuple[int, int]) -> "CachePolicy":
        """This policy for a family whose calls are frames of ``image_hw`` pixels, ``special``
        tokens (camera and registers) followed by a ``grid = (gh, gw)`` of patches (the
        aggregator's global layers)."""
        return self

    def without_frames(self) -> "CachePolicy":
        """This policy as :meth:`for_frames` found it (what a ``CacheConfig`` describes)."""
        return self

    def for_trunk(self, iterations: int) -> "CachePolicy":
        """The policy of the camera head's trunk family (one pose token a call, ``iterations``
        calls a frame) under this policy: this one, or a policy of its own (OVGGT's
        :class:`OVGGTTrunk`)."""
        return self

    def registrations(self, states: tuple) -> Optional[Array]:
        """History anchors a frame family has registered so far, counted by every registration
        (int32 ``[]``; first in, first out demotions included), from its layers' states after a
        frame; None when the policy registers none."""
        return None

    def with_anchors(self, states: tuple, registrations: Array) -> tuple:
        """Every layer's state before a frame, given another family's :meth:`registrations`
        (for a policy whose ``follows_anchors``)."""
        return states

    def anchor_sync(self, length: Array, state: Any, registrations: Array) -> tuple[Array, Any]:
        """``(slots [store] int32, state)``: how a layer of ``length`` valid slots rearranges its
        cache (new slot ``j`` = old ``slots[j]``) once another family has made ``registrations``
        (for a policy whose ``follows_anchors``)."""
        raise NotImplementedError(f"policy {self.name!r} follows no anchors")

    def init_state(self, layer: int, batch: int = 1) -> Any:
        """The policy's carried state of layer ``layer`` of its family for ``batch`` streams,
        before the first call (a pytree of arrays; None: nothing carried)."""
        return None

    def observe(self, block: BlockSignals, state: Any) -> Any:
        """The layer's state after its block's FFN (called when ``"ffn_residual"`` is in
        :attr:`signals`), from what the block hands over."""
        return state

    def follow(self, previous: Any, state: Any) -> Any:
        """A layer's state before its step in a frame, given the state the layer before it in
        the same family left after its block (``previous``); the first layer is not called."""
        return state

    def end_frame(self, states: tuple, predictions: FramePredictions) -> tuple:
        """Every layer's state after a stored frame, given the heads' predictions of it (called
        when ``"predictions"`` is in :attr:`signals`)."""
        return states

    def begin_frame(self, states: tuple) -> tuple:
        """Every layer's state before a frame, from their states after the previous one."""
        return states

    def evict(self, step: EvictionStep) -> tuple[Array, Array, Any]:
        """``(idx [B, heads, store] int32, new_length int32 [], new_state)`` for a policy with
        ``evicts_before_attention``: each head's first ``new_length`` entries are its kept work
        slots, ascending."""
        raise NotImplementedError(f"policy {self.name!r} selects after attention (select)")

    @classmethod
    def from_config(cls, cache) -> "CachePolicy":
        """The policy a :class:`~xsv_jax.CacheConfig` describes (override to read its fields)."""
        return cls()

    def check(self, n: int, max_tokens: int, what: str) -> None:
        """Raises ``ValueError`` for a budget that cannot hold one call of ``n`` tokens."""
        if self.bounded and max_tokens < n:
            raise ValueError(
                f"max_tokens={max_tokens} is below one frame of the {what} "
                f"({n} tokens); the budget must hold at least one frame"
            )

    @abc.abstractmethod
    def capacity(self, n: int, max_tokens: int, max_calls: int) -> Capacity:
        """Static slots for ``n`` tokens per call (``max_calls`` calls for an unbounded cache)."""

    @abc.abstractmethod
    def select(self, step: SelectionStep) -> Optional[Array]:
        """``[B, store]`` int32 kept slots (ascending), or None to keep the work buffer as is."""


POLICIES: dict[str, type[CachePolicy]] = {}


def register_policy(cls: type[CachePolicy]) -> type[CachePolicy]:
    """Class decorator: makes ``cls`` available as ``CacheConfig(policy=cls.name)``."""
    POLICIES[cls.name] = cls
    return cls


def policy_names() -> tuple[str, ...]:
    """Registered policy names (for command-line choices)."""
    return tuple(POLICIES)


def get_policy(name: str) -> type[CachePolicy]:
    if name not in POLICIES:
        raise ValueError(f"unknown cache policy {name!r}; expected one of {policy_names()}")
    return POLICIES[name]


def _bounded_capacity(store: int, n: int) -> Capacity:
    return Capacity(store, store + n)


@register_policy
@dataclasses.dataclass(frozen=True)
class XStream(CachePolicy):
    """XStreamVGGT: keep the first and the current frame, and the top-scoring middle tokens.

    Scores are pooled query-key products (:func:`xsv_jax.kvcache.prune.xstream_scores`); the kept set is
    ``top_k`` of ``store = max(max_tokens, 2n)`` slots (:func:`xsv_jax.kvcache.prune.keep_indices`).
    """

    name: ClassVar[str] = "xstream"
    keeps_prefix_until_full: ClassVar[bool] = True
    default_quant: ClassVar[Optional[str]] = "KCVT"
    signals: ClassVar[tuple[str, ...]] = ("queries", "keys")
    pool_size: int = 16

    @classmethod
    def from_config(cls, cache) -> "XStream":
        return cls(pool_size=cache.pool_size)

    def capacity(self, n, max_tokens, max_calls):
        return _bounded_capacity(max(max_tokens, 2 * n), n)

    def select(self, step):
        return prune.keep_indices(step.scores(self.pool_size), step.store)


@register_policy
@dataclasses.dataclass(frozen=True)
class SlidingWindow(CachePolicy):
    """The last ``max_tokens`` positions (the reference's ``SlidingWindow`` mode)."""

    name: ClassVar[str] = "sliding_window"
    keeps_prefix_until_full: ClassVar[bool] = True

    def capacity(self, n, max_tokens, max_calls):
        return _bounded_capacity(max_tokens, n)

    def select(self, step):
        return prune.sliding_window_indices(step.total, step.store, step.batch)


@register_policy
@dataclasses.dataclass(frozen=True)
class Unbounded(CachePolicy):
    """StreamVGGT: keep everything; the capacity is ``max_calls`` calls."""

    name: ClassVar[str] = "unbounded"
    bounded: ClassVar[bool] = False

    def capacity(self, n, max_tokens, max_calls):
        return Capacity(n * max_calls, n * max_calls)

    def select(self, step):
        return None


@register_policy
@dataclasses.dataclass(frozen=True)
class SinkWindow(CachePolicy):
    """StreamingLLM-style baseline: the first frame as an attention sink plus the most recent
    tokens, ``store = max(max_tokens, 2n)`` in all (so the sink and the current frame fit)."""

    name: ClassVar[str] = "sink_window"
    keeps_prefix_until_full: ClassVar[bool] = True

    def capacity(self, n, max_tokens, max_calls):
        return _bounded_capacity(max(max_tokens, 2 * n), n)

    def select(self, step):
        window = step.store - step.n
        j = jnp.arange(step.store, dtype=jnp.int32)
        start = jnp.maximum(step.total - window, step.n)  # first slot of the recent window
        recent = start + (j - step.n)
        idx = jnp.where(step.total <= step.store, j, jnp.where(j < step.n, j, recent))
        return jnp.broadcast_to(idx, (step.batch, step.store))


class RollingState(NamedTuple):
    """InfiniteVGGT's carried state of one layer."""

    score: Array  # float32 []: mean similarity score at the layer's last eviction (0 before)
    budget: Array  # int32 []: the layer's budget for the current frame


@register_policy
@dataclasses.dataclass(frozen=True)
class InfiniteVGGT(CachePolicy):
    """InfiniteVGGT's rolling memory (AutoLab-SAI-SJTU/InfiniteVGGT).

    The first call's tokens (the first frame) are an anchor that is never evicted; when a
    layer's past plus current tokens exceed its budget, each head keeps the anchor and its
    ``budget - N`` candidates whose normalised keys are least similar to the candidates' mean
    normalised key (:func:`xsv_jax.kvcache.diversity.evict`), before the frame's attention, so the frame
    attends only to what is kept. The layers of a family share ``total = max_tokens * layers``:
    layer ``i``'s budget for a frame is ``floor(softmax((1 - s) / temperature)_i * total)`` with
    ``s`` each layer's mean score at its last eviction (:func:`xsv_jax.kvcache.diversity.layer_budgets`).

    Capacity: every layer's ``store`` is the largest budget it can be given
    (:func:`xsv_jax.kvcache.diversity.max_budget`), or ``ceil(budget_cap * max_tokens)`` when that is
    smaller (a larger budget is then cut to it), ``work = store + N``.
    """

    name: ClassVar[str] = "infinite"
    evicts_before_attention: ClassVar[bool] = True
    shares_budget: ClassVar[bool] = True
    signals: ClassVar[tuple[str, ...]] = ("keys", "state")
    max_tokens: int = 2048
    temperature: float = 0.5
    layers: int = 1
    budget_cap: Optional[float] = None

    @classmethod
    def from_config(cls, cache) -> "InfiniteVGGT":
        return cls(max_tokens=cache.max_tokens, budget_cap=cache.budget_cap)

    def __post_init__(self):
        if not self.temperature > 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        if self.layers < 1:
            raise ValueError(f"layers must be >= 1, got {self.layers}")

    def for_family(self, layers):
        return dataclasses.replace(self, layers=int(layers))

    @property
    def total_budget(self) -> int:
        """The budget the family's layers share (the reference's ``total_budget``)."""
        return self.max_tokens * self.layers

    def capacity(self, n, max_tokens, max_calls):
        store = diversity.max_budget(self.total_budget, self.layers, self.temperature)
        if self.budget_cap is not None:  # budgets above the cap are cut to it
            store = min(store, math.ceil(self.budget_cap * self.max_tokens))
        return _bounded_capacity(max(store, n), n)

    def _budgets(self, scores: Array) -> Array:
        return diversity.layer_budgets(scores, self.total_budget, self.temperature)

    def init_state(self, layer, batch=1):
        budgets = self._budgets(jnp.zeros((self.layers,), jnp.float32))
        return RollingState(jnp.zeros((), jnp.float32), budgets[layer])

    def begin_frame(self, states):
        if len(states) != self.layers:
            raise ValueError(f"policy bound to {self.layers} layers got a family of {len(states)}")
        budgets = self._budgets(jnp.stack([s.score for s in states]))
        return tuple(s._replace(budget=budgets[i]) for i, s in enumerate(states))

    def evict(self, step):
        idx, length, evicted, score = diversity.evict(step.k, step.total, step.n, step.state.budget, step.store)
        return idx, length, step.state._replace(score=jnp.where(evicted, score, step.state.score))

    def select(self, step):
        raise NotImplementedError("policy 'infinite' evicts before attention (evict)")


class SelectiveState(NamedTuple):
    """OVGGT's carried state of one layer."""

    score: Array  # float32 []: the ranking's mean score at the layer's last eviction (0 before)
    budget: Array  # int32 []: the layer's budget for the current frame
    calls: Array  # int32 []: calls (frames) the layer has taken in
    importance: Array  # float32 [B, N]: the current frame's importance (see OVGGT.follow / observe)
    has_importance: Array  # bool []: whether ``importance`` came from the layer before, this frame
    anchors: Array  # int32 []: history anchor registrations so far (coverage anchors; FIFO ones included)
    anchor_depth: Array  # float32 [B, H, W]: the latest anchor's depth (coverage, layer 0; else [B, 0, 0])
    anchor_pose: Array  # float32 [B, 9]: the latest anchor's pose encoding (coverage, layer 0; else [B, 0])


#: OVGGT's token scorers: the FFN residual's norm, raw or smoothed over the patch grid, or the
#: diversity of the layer's kept keys (``baseline``).
OVGGT_SCORERS = ("repr_shift", "repr_shift_spatial", "baseline")
#: OVGGT's history-anchor strategies (``coverage`` needs the heads' depth and poses fed back).
OVGGT_ANCHORS = ("none", "fixed_interval", "coverage")


@register_policy
@dataclasses.dataclass(frozen=True)
class OVGGT(InfiniteVGGT):
    """OVGGT's self-selective caching with dynamic anchor protection (VAISR/OVGGT).

    Each global layer protects a prefix of its cache: the first frame plus ``floor(h * N *
    anchor_keep_ratio)`` slots for ``h`` history anchors (one more every ``anchor_interval``
    frames up to ``max_anchors``, then first in, first out: the count stays). When the layer's
    past plus current tokens exceed its budget, it keeps the prefix and its best candidates
    before the frame's attention (:func:`xsv_jax.kvcache.selective.evict`): ranked by the weighted mix
    of the old tokens' key diversity and the current tokens' importance -- the norm of the
    previous global layer's FFN residual for the same tokens (:meth:`observe`,
    :meth:`follow`; ``scorer="repr_shift_spatial"`` smooths it over the patch grid), or with
    ``scorer="baseline"`` the head-averaged diversity of the previous layer's last ``N`` kept
    keys after its eviction (:func:`xsv_jax.kvcache.selective.kept_key_diversity`, computed in
    :meth:`evict`; the keys its attention read: under a storage format the dequantized past
    and the current frame's keys as computed) -- or, in the first global layer of a frame,
    each head by key diversity alone. The per-layer
    budgets are InfiniteVGGT's (:class:`InfiniteVGGT`: shares of ``max_tokens * layers`` from
    the layers' last mean scores, here the scores the ranking used).

    History anchors: ``anchors="fixed_interval"`` (default) or ``"coverage"`` (a new anchor
    when less than ``coverage_threshold`` of the latest anchor's predicted depth points fall in
    the current predicted camera, :meth:`end_frame`) or ``"none"``. The defaults are the
    reference's (``OVGGT.__init__`` and ``OVGGT.inference``), except the anchor strategy:
    the reference's default is ``coverage``, which needs the stream's depth and camera heads.
    The camera head's trunk family follows the reference's own camera-trunk rule
    (:meth:`for_trunk`, :class:`OVGGTTrunk`): its layers share ``camera_budget`` (the reference's
    ``camera_budget=384``) and their anchor zone follows this family's anchors
    (:meth:`registrations`).
    """

    name: ClassVar[str] = "ovggt"
    importance_weight: float = 0.5
    scorer: str = "repr_shift_spatial"
    spatial_alpha: float = 0.5
    anchors: str = "fixed_interval"
    anchor_interval: int = 250
    max_anchors: int = 3
    anchor_keep_ratio: float = 0.05
    coverage_threshold: float = 0.2
    intra_frame_keep_ratio: float = 1.0
    camera_budget: int = 384
    special: Optional[int] = None
    grid: Optional[tuple[int, int]] = None
    image_hw: Optional[tuple[int, int]] = None

    def __post_init__(self):
        super().__post_init__()
        if self.scorer not in OVGGT_SCORERS:
            raise ValueError(f"unknown OVGGT scorer {self.scorer!r} (option 'scorer'); expected one of {OVGGT_SCORERS}")
        if self.anchors not in OVGGT_ANCHORS:
            raise ValueError(f"unknown OVGGT anchor strategy {self.anchors!r}; expected one of {OVGGT_ANCHORS}")
        if not 0.0 <= self.importance_weight <= 1.0:
            raise ValueError(f"importance_weight must be in [0, 1], got {self.importance_weight}")
        if self.anchor_interval < 1 or self.max_anchors < 0 or not 0.0 <= self.anchor_keep_ratio <= 1.0:
            raise ValueError("need anchor_interval >= 1, max_anchors >= 0 and anchor_keep_ratio in [0, 1]")
        if isinstance(self.camera_budget, bool) or not isinstance(self.camera_budget, int) or self.camera_budget < 0:
            raise ValueError(f"camera_budget must be an int >= 0, got {self.camera_budget!r}")
        ratio = self.intra_frame_keep_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 <= ratio <= 1.0:
            raise ValueError(f"intra_frame_keep_ratio must be a number in [0, 1], got {ratio!r}")

    @property
    def selects_after_block(self) -> bool:
        """Two-stage pruning (``intra_frame_keep_ratio < 1`` on a family with a frame layout):
        the layer selects after its block, from its own importance (:meth:`evict`)."""
        return self.intra_frame_keep_ratio < 1.0 and self.grid is not None

    def capacity(self, n, max_tokens, max_calls):
        """:meth:`InfiniteVGGT.capacity`, and at least the largest protected prefix: the first
        frame plus ``max_anchors`` history anchors' share, which the reference keeps whole
        whatever the budget (a budget under it keeps the prefix alone)."""
        cap = super().capacity(n, max_tokens, max_calls)
        anchors = self.max_anchors if self.grid is not None and self.anchors != "none" else 0
        prefix = n + int(anchors * n * self.anchor_keep_ratio)
        return cap if prefix <= cap.store else _bounded_capacity(prefix, n)

    def intra_frame_keep(self, n: int) -> int:
        """Stage 1's static count of a frame's ``n`` tokens a layer keeps (the reference's
        ``max(int(N * intra_frame_keep_ratio), 1)``)."""
        return max(int(n * self.intra_frame_keep_ratio), 1)

    @property
    def signals(self) -> tuple[str, ...]:
        """The FFN residual but with the ``baseline`` scorer; the heads' predictions with coverage anchors."""
        ffn = () if self.scorer == "baseline" else ("ffn_residual",)
        return ("keys", *ffn, "state") + (("predictions",) if self.anchors == "coverage" else ())

    def for_frames(self, special, grid, image_hw):
        return dataclasses.replace(
            self, special=int(special), grid=(int(grid[0]), int(grid[1])), image_hw=(int(image_hw[0]), int(image_hw[1]))
        )

    def without_frames(self):
        return dataclasses.replace(self, special=None, grid=None, image_hw=None)

    def for_trunk(self, iterations):
        """The camera trunk's own rule (:class:`OVGGTTrunk`): ``camera_budget`` shared by its
        layers, the anchor zone following this family's anchors."""
        max_anchors = 0 if self.anchors == "none" else self.max_anchors
        return OVGGTTrunk(total_budget=self.camera_budget, iterations=int(iterations), max_anchors=max_anchors)

    def registrations(self, states):
        """History anchor registrations so far, after a frame (counted in layer 0's state): fixed
        interval, one at every positive multiple of ``anchor_interval`` frames (made before that
        frame: counted once it is taken in); coverage, as :meth:`end_frame` counts them."""
        if self.grid is None or self.anchors == "none":
            return None
        first = states[0]
        if self.anchors == "coverage":
            return first.anchors
        return jnp.maximum(first.calls - 1, 0) // self.anchor_interval

    @property
    def tokens(self) -> int:
        """Tokens of one frame (0 without a frame layout)."""
        return 0 if self.grid is None else self.special + self.grid[0] * self.grid[1]

    def _covers(self, layer: int) -> bool:
        """Whether layer ``layer`` holds the latest coverage anchor (the first of a frame family)."""
        return self.anchors == "coverage" and self.grid is not None and layer == 0

    def init_state(self, layer, batch=1):
        rolling = super().init_state(layer)
        hw = self.image_hw if self._covers(layer) else (0, 0)
        return SelectiveState(
            rolling.score,
            rolling.budget,
            jnp.zeros((), jnp.int32),
            jnp.zeros((batch, self.tokens), jnp.float32),
            jnp.zeros((), bool),
            jnp.zeros((), jnp.int32),
            jnp.zeros((batch, *hw), jnp.float32),
            jnp.zeros((batch, 9 if self._covers(layer) else 0), jnp.float32),
        )

    def end_frame(self, states, predictions):
        """Coverage anchors (the reference's ``should_become_anchor_coverage`` after each frame):
        the first frame becomes the latest anchor; a later frame registers a history anchor
        (and becomes the latest) when the share of the latest anchor's depth points its camera
        sees (:func:`xsv_jax.kvcache.selective.coverage`) is below ``coverage_threshold`` -- for a
        batch, when it is in any of its streams."""
        if not self._covers(0):
            return states
        if predictions.depth is None or predictions.pose_enc is None:
            raise ValueError("OVGGT's coverage anchors need the depth and camera heads' predictions")
        first = states[0]
        depth = predictions.depth.astype(jnp.float32)
        pose = predictions.pose_enc.astype(jnp.float32)
        seen = selective.coverage(first.anchor_depth, first.anchor_pose, pose, predictions.image_hw)
        frame = first.calls - 1  # the frame just taken in
        register = (frame > 0) & jnp.any(seen < self.coverage_threshold)
        renew = (frame == 0) | register
        anchors = jnp.where(register, first.anchors + 1, first.anchors)  # (history_anchors clips)
        first = first._replace(
            anchor_depth=jnp.where(renew, depth, first.anchor_depth),
            anchor_pose=jnp.where(renew, pose, first.anchor_pose),
        )
        return tuple(s._replace(anchors=anchors) for s in (first, *states[1:]))

    def observe(self, block, state):
        if self.grid is None or self.scorer == "baseline":  # (baseline: set in evict)
            return state
        alpha = self.spatial_alpha if self.scorer == "repr_shift_spatial" else None
        return state._replace(importance=selective.ffn_importance(block.ffn_residual, self.special, self.grid, alpha))

    def follow(self, previous, state):
        if self.grid is None:
            return state
        return state._replace(importance=previous.importance, has_importance=jnp.ones((), bool))

    def history_anchors(self, state: SelectiveState) -> Array:
        """History anchors registered before the layer's next frame (int32 ``[]``): fixed
        interval, one at each multiple of ``anchor_interval`` frames; coverage, as counted by
        :meth:`end_frame`; at most ``max_anchors``."""
        if self.grid is None or self.anchors == "none":
            return jnp.zeros((), jnp.int32)
        if self.anchors == "coverage":
            return jnp.minimum(state.anchors, self.max_anchors)
        return jnp.minimum(state.calls // self.anchor_interval, self.max_anchors)

    def protected(self, n: int, state: SelectiveState) -> Array:
        """The protected prefix of a layer before its next frame (int32 ``[]``)."""
        return selective.protected_count(n, self.history_anchors(state), self.anchor_keep_ratio, self.max_anchors)

    def evict(self, step):
        if self.selects_after_block:
            return self.two_stage(step)[:3]
        st = step.state
        anchor = self.protected(step.n, st)
        importance = st.importance if self.grid is not None else None
        idx, length, scored, mean, _ = selective.evict(
            step.k,
            step.total,
            step.n,
            anchor,
            st.budget,
            step.store,
            importance,
            st.has_importance,
            self.importance_weight,
        )
        new = st._replace(score=jnp.where(scored, mean, st.score), calls=st.calls + 1)
        if self.scorer == "baseline" and self.grid is not None:  # the importance handed to the next layer
            new = new._replace(importance=selective.kept_key_diversity(step.k, idx, length, step.n))
        return idx, length, new

    def two_stage(self, step):
        """The reference's two-stage path (``Block.forward`` with ``intra_frame_keep_ratio < 1``),
        after the block: the current frame's importance is this layer's (:meth:`observe`'s FFN
        residual norm, or with ``scorer="baseline"`` the key diversity of its ``N`` current
        keys); stage 1 keeps the :meth:`intra_frame_keep` most important current tokens (in
        stream order), stage 2 ranks the stored past plus those as :func:`xsv_jax.kvcache.
        selective.evict` does (hybrid, with their importance and ``kept`` new tokens) when they
        exceed the budget. The first frame (``calls == 0``) is kept whole, as the reference's
        ratio of 1.0 for frame 0 (its tokens are the protected prefix: nothing is evicted).

        Returns:
          :meth:`evict`'s ``(idx, length, state)`` and stage 2's ranking scores ``[B, heads,
          work]`` over the past followed by the stage-1 tokens (their slots in that order)."""
        st = step.state
        n, kept = step.n, self.intra_frame_keep(step.n)
        past = step.total - n
        if self.scorer == "baseline":
            current = jax.lax.dynamic_slice_in_dim(step.k, past, n, axis=2)
            importance = selective.key_diversity(current)
        else:
            importance = st.importance
        order = selective.intra_frame_order(importance, kept)  # [B, kept] ascending
        work = step.k.shape[2]
        j = jnp.arange(work, dtype=jnp.int32)
        pick = jnp.take_along_axis(order, jnp.clip(j - past, 0, kept - 1)[None], axis=1)
        slots = jnp.where(j < past, j, jnp.where(j < past + kept, past + pick, j))  # [B, work]
        k_pruned = jnp.take_along_axis(step.k, slots[:, None, :, None], axis=2)
        idx, length, scored, mean, scores = selective.evict(
            k_pruned,
            past + kept,
            kept,
            self.protected(n, st),
            st.budget,
            step.store,
            jnp.take_along_axis(importance, order, axis=1),
            True,
            self.importance_weight,
        )
        idx = jnp.take_along_axis(jnp.broadcast_to(slots[:, None], (*idx.shape[:2], work)), idx, axis=2)
        first = st.calls == 0
        whole = jnp.broadcast_to(jnp.arange(step.store, dtype=jnp.int32), idx.shape)
        idx = jnp.where(first, whole, idx)
        length = jnp.where(first, step.total, length).astype(jnp.int32)
        scored = scored & ~first
        new = st._replace(score=jnp.where(scored, mean, st.score), calls=st.calls + 1, importance=importance)
        return idx, length, new, scores

    def select(self, step):
        raise NotImplementedError("policy 'ovggt' evicts before attention (evict)")


class TrunkState(NamedTuple):
    """OVGGT's carried state of one camera trunk layer (:class:`OVGGTTrunk`)."""

    score: Array  # float32 []: the layer's ``last_scores`` (its last iteration's eviction score; 0 before)
    budget: Array  # int32 []: the layer's budget for the current frame
    calls: Array  # int32 []: calls taken in (``iterations`` a frame)
    importance: Array  # float32 [B, 1]: the norm of the layer's FFN residual for the current token
    has_importance: Array  # bool []: whether ``importance`` came from the layer before, this iteration
    registrations: Array  # int32 []: the global layers' anchor registrations the cache is arranged for
    pending: Array  # int32 []: the global layers' anchor registrations in force for the current frame


@dataclasses.dataclass(frozen=True)
class OVGGTTrunk(CachePolicy):
    """OVGGT's camera-trunk cache (the reference's ``CameraHead`` with ``total_budget``): what
    ``policy="ovggt"`` keeps in the camera head's trunk (:meth:`OVGGT.for_trunk`).

    Each call is one pose token (one refinement iteration of a frame). The trunk layers share
    ``total_budget``: before each frame, layer ``i``'s budget is ``floor(softmax((1 - s) / 0.5)_i
    * total_budget)`` (:func:`xsv_jax.kvcache.diversity.layer_budgets`), ``s`` each layer's score
    at the *last* iteration of the frames before (kept when that iteration did not evict); the
    first frame has no budget. When a layer's past plus current token exceed its budget it keeps
    a protected prefix of ``A = iterations * (1 + h)`` slots (the first frame's tokens and one
    frame's worth for each of the ``h`` history anchors the global layers registered) and its
    best candidates before the call's attention (:func:`xsv_jax.kvcache.selective.evict`, one
    new token): hybrid when the layer before it handed on the current token's importance (the
    norm of its FFN residual, :meth:`observe` / :meth:`follow`, in the same iteration) and an
    old candidate exists -- the single new token's importance normalises to 0 --, else each
    head by key diversity (the first trunk layer). After a history anchor registration
    (:meth:`anchor_sync`) each layer's cache moves its last ``iterations`` slots into the anchor
    zone (first in, first out: the oldest history anchor's slots leave it, to the end).
    """

    name: ClassVar[str] = "ovggt"
    evicts_before_attention: ClassVar[bool] = True
    shares_budget: ClassVar[bool] = True
    signals: ClassVar[tuple[str, ...]] = ("keys", "ffn_residual", "state")
    follows_anchors: ClassVar[bool] = True
    #: The trunk blocks' temperature and importance weight (the reference's constants).
    temperature: ClassVar[float] = 0.5
    importance_weight: ClassVar[float] = 0.5
    total_budget: int = 384
    iterations: int = 4
    max_anchors: int = 3
    layers: int = 1

    def __post_init__(self):
        if self.total_budget < 0 or self.iterations < 1 or self.max_anchors < 0 or self.layers < 1:
            raise ValueError("need total_budget >= 0, iterations >= 1, max_anchors >= 0 and layers >= 1")

    def for_family(self, layers):
        return dataclasses.replace(self, layers=int(layers))

    def capacity(self, n, max_tokens, max_calls):
        if n != 1:
            raise ValueError(f"the camera trunk's cache takes one token a call, not {n}")
        store = diversity.max_budget(self.total_budget, self.layers, self.temperature)
        return _bounded_capacity(max(store, self.iterations * (1 + self.max_anchors)), n)

    def _budgets(self, scores: Array) -> Array:
        return diversity.layer_budgets(scores, self.total_budget, self.temperature)

    def init_state(self, layer, batch=1):
        budget = self._budgets(jnp.zeros((self.layers,), jnp.float32))[layer]
        count = [jnp.zeros((), jnp.int32) for _ in range(3)]  # (separate buffers: a step donates them)
        return TrunkState(
            jnp.zeros((), jnp.float32),
            budget,
            count[0],
            jnp.zeros((batch, 1), jnp.float32),
            jnp.zeros((), bool),
            *count[1:],
        )

    def begin_frame(self, states):
        if len(states) != self.layers:
            raise ValueError(f"policy bound to {self.layers} layers got a family of {len(states)}")
        budgets = self._budgets(jnp.stack([layer.score for layer in states]))  # last_scores
        return tuple(layer._replace(budget=budgets[i]) for i, layer in enumerate(states))

    def with_anchors(self, states: tuple, registrations: Array) -> tuple:
        """Every layer's state before a frame given the global layers' history-anchor
        registrations so far (int32 ``[]``, :meth:`OVGGT.registrations`)."""
        pending = jnp.asarray(registrations, jnp.int32)
        return tuple(s._replace(pending=pending) for s in states)

    def protected(self, registrations: Array) -> Array:
        """The anchor zone for ``registrations`` history anchor registrations (int32 ``[]``)."""
        return self.iterations * (1 + jnp.minimum(jnp.asarray(registrations, jnp.int32), self.max_anchors))

    def observe(self, block, state):
        return state._replace(importance=selective.ffn_importance(block.ffn_residual, 0, None, None))

    def follow(self, previous, state):
        return state._replace(has_importance=jnp.ones((), bool), importance=previous.importance)

    def evict(self, step):
        st = step.state
        first = st.calls < self.iterations  # the first frame: no budget
        budget = jnp.where(first, step.store, st.budget)
        idx, length, scored, mean, _ = selective.evict(
            step.k,
            step.total,
            step.n,
            self.protected(st.pending),
            budget,
            step.store,
            st.importance,
            st.has_importance,
            self.importance_weight,
        )
        last = st.calls % self.iterations == self.iterations - 1  # only the last iteration's score is kept
        return idx, length, st._replace(score=jnp.where(scored & last, mean, st.score), calls=st.calls + 1)

    def anchor_sync(self, length: Array, state: TrunkState, registrations: Array) -> tuple[Array, TrunkState]:
        """The reference's ``CameraHead.sync_anchor_change`` for one layer of ``length`` valid
        slots, once the global layers have made ``registrations`` (int32 ``[]``) history anchor
        registrations: ``(slots [store] int32, state)``, the cache's new slot ``j`` being its
        old ``slots[j]``.

        On a new registration, with ``A`` the anchor zone after it and ``I = iterations``: the
        last ``I`` slots move to ``[A - I, A)`` and the slots they displace follow them
        (``[0, A - I)`` stay); when the registration demoted the oldest history anchor (first
        in, first out), the zone's slots ``[I, 2I)`` go to the end instead and ``[2I, A)`` move
        up. Nothing moves when ``length <= A``, nor, on a demotion, when ``length < A + I`` or
        ``max_anchors == 0`` (there the reference's concatenation is no permutation: it repeats
        slots)."""
        store = self.capacity(1, 0, 1).store
        registrations = jnp.asarray(registrations, jnp.int32)
        event = registrations > state.registrations
        fifo = state.registrations >= self.max_anchors
        it, a, n = self.iterations, self.protected(registrations), jnp.asarray(length, jnp.int32)
        j = jnp.arange(store, dtype=jnp.int32)
        new = n - it + (j - (a - it))  # the last I slots, into [A - I, A)
        promote = jnp.where(j < a - it, j, jnp.where(j < a, new, j - it))
        demote = jnp.where(
            j < it, j, jnp.where(j < a - it, j + it, jnp.where(j < a, new, jnp.where(j < n - it, j, j - (n - it) + it)))
        )
        can = jnp.where(fifo, (n >= a + it) & (self.max_anchors > 0), n > a)
        slots = jnp.where(event & can & (j < n), jnp.where(fifo, demote, promote), j)
        return slots, state._replace(registrations=jnp.maximum(registrations, state.registrations))

    def select(self, step):
        raise NotImplementedError("the camera trunk's OVGGT cache evicts before attention (evict)")
