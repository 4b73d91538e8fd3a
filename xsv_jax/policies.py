"""Cache policies: how many slots a cached attention keeps, and which.

A policy is a small frozen object with two jobs (the cache's layout and update live in
:mod:`xsv_jax.cache`, which calls them):

* :meth:`CachePolicy.capacity` -- the static slot counts for ``n`` tokens per call;
* :meth:`CachePolicy.select` -- after a step has written its ``n`` tokens at ``[T - n, T)`` of
  the work buffer, the ``store`` slots to keep (``[B, store]`` ascending indices whose first
  ``min(T, store)`` entries are valid), or ``None`` to keep the buffer as it is.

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
from typing import Callable, ClassVar, NamedTuple, Optional

import jax
import jax.numpy as jnp

from xsv_jax import prune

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


class CachePolicy(abc.ABC):
    """A cache policy (see the module docstring)."""

    name: ClassVar[str]
    #: Whether ``capacity`` is bounded by ``max_tokens`` (False: it grows with ``max_calls``).
    bounded: ClassVar[bool] = True
    #: The quantization mode ``CacheConfig(quant="auto")`` resolves to for this policy.
    default_quant: ClassVar[Optional[str]] = None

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
