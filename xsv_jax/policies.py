"""Cache policies: how many slots a cached attention keeps, and which.

A policy is a small frozen object with two jobs (the cache's layout and update live in
:mod:`xsv_jax.cache`, which calls them):

* :meth:`CachePolicy.capacity` -- the static slot counts for ``n`` tokens per call;
* :meth:`CachePolicy.select` -- after a step has written its ``n`` tokens at ``[T - n, T)`` of
  the work buffer, the ``store`` slots to keep (``[B, store]`` ascending indices whose first
  ``min(T, store)`` entries are valid), or ``None`` to keep the buffer as it is.

A policy that evicts *before* the step's attention (``evicts_before_attention``, InfiniteVGGT)
implements :meth:`CachePolicy.evict` instead of ``select``: per-head kept slots
(``[B, heads, store]``) and the new valid length, from the work buffer's keys and the layer's
own carried state (:meth:`CachePolicy.init_state`, a pytree held in
:attr:`xsv_jax.cache.LayerCache.policy_state`). A policy whose layers share one budget
(``shares_budget``) is bound to its family's layer count (:meth:`CachePolicy.for_family`) and
re-plans every layer's state once a frame, before the frame's first layer
(:meth:`CachePolicy.begin_frame`, called by :func:`xsv_jax.cache.begin_frame`).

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

from xsv_jax import diversity, prune

__all__ = ["CachePolicy", "Capacity", "EvictionStep", "InfiniteVGGT", "POLICIES", "RollingState", "SelectionStep",
           "SinkWindow", "SlidingWindow", "Unbounded", "XStream", "get_policy", "policy_names", "register_policy"]

Array = jax.Array


class Capacity(NamedTuple):
    """Static slot counts of one cached attention."""

    store: int    # slots kept between steps
    work: int     # slots of the buffer one step attends over (the stored past + the current call)


class SelectionStep(NamedTuple):
    """What a policy may look at to choose the kept slots of one step.

    Attributes:
      total: int32 ``[]`` valid slots of the work buffer (``T``; the current call at ``[T-n, T)``).
      n: static tokens of the current call.
      store: static number of slots to keep.
      batch: static batch size.
      scores: ``scores(pool_size) -> [B, work]`` XStreamVGGT scores of the work buffer (computed
        only if called).
    """

    total: Array
    n: int
    store: int
    batch: int
    scores: Callable[[int], Array]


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

    def for_family(self, layers: int) -> "CachePolicy":
        """This policy for a family of ``layers`` cached layers that share its budget."""
        return self

    def init_state(self, layer: int) -> Any:
        """The policy's carried state of layer ``layer`` of its family, before the first call
        (a pytree of arrays; None: nothing carried)."""
        return None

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
            raise ValueError(f"max_tokens={max_tokens} is below one frame of the {what} "
                             f"({n} tokens); the budget must hold at least one frame")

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

    Scores are pooled query-key products (:func:`xsv_jax.prune.xstream_scores`); the kept set is
    ``top_k`` of ``store = max(max_tokens, 2n)`` slots (:func:`xsv_jax.prune.keep_indices`).
    """

    name: ClassVar[str] = "xstream"
    default_quant: ClassVar[Optional[str]] = "KCVT"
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

    def capacity(self, n, max_tokens, max_calls):
        return _bounded_capacity(max(max_tokens, 2 * n), n)

    def select(self, step):
        window = step.store - step.n
        j = jnp.arange(step.store, dtype=jnp.int32)
        start = jnp.maximum(step.total - window, step.n)          # first slot of the recent window
        recent = start + (j - step.n)
        idx = jnp.where(step.total <= step.store, j, jnp.where(j < step.n, j, recent))
        return jnp.broadcast_to(idx, (step.batch, step.store))


class RollingState(NamedTuple):
    """InfiniteVGGT's carried state of one layer."""

    score: Array     # float32 []: mean similarity score at the layer's last eviction (0 before)
    budget: Array    # int32 []: the layer's budget for the current frame


@register_policy
@dataclasses.dataclass(frozen=True)
class InfiniteVGGT(CachePolicy):
    """InfiniteVGGT's rolling memory (AutoLab-SAI-SJTU/InfiniteVGGT).

    The first call's tokens (the first frame) are an anchor that is never evicted; when a
    layer's past plus current tokens exceed its budget, each head keeps the anchor and its
    ``budget - N`` candidates whose normalised keys are least similar to the candidates' mean
    normalised key (:func:`xsv_jax.diversity.evict`), before the frame's attention, so the frame
    attends only to what is kept. The layers of a family share ``total = max_tokens * layers``:
    layer ``i``'s budget for a frame is ``floor(softmax((1 - s) / temperature)_i * total)`` with
    ``s`` each layer's mean score at its last eviction (:func:`xsv_jax.diversity.layer_budgets`).

    Capacity: every layer's ``store`` is the largest budget it can be given
    (:func:`xsv_jax.diversity.max_budget`), or ``ceil(budget_cap * max_tokens)`` when that is
    smaller (a larger budget is then cut to it), ``work = store + N``.
    """

    name: ClassVar[str] = "infinite"
    evicts_before_attention: ClassVar[bool] = True
    shares_budget: ClassVar[bool] = True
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
        if self.budget_cap is not None:            # budgets above the cap are cut to it
            store = min(store, math.ceil(self.budget_cap * self.max_tokens))
        return _bounded_capacity(max(store, n), n)

    def _budgets(self, scores: Array) -> Array:
        return diversity.layer_budgets(scores, self.total_budget, self.temperature)

    def init_state(self, layer):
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
