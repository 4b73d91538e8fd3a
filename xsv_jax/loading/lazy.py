"""A state_dict whose tensors are described first and read on demand.

Readers return a :class:`LazyStateDict`: its values are :class:`TensorInfo` (shape and
dtype, known from the file's metadata), and :meth:`LazyStateDict.load` reads the arrays of
the keys asked for. Keys and shapes can thus be checked against a model before any memory
is spent on tensor data.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Optional

import numpy as np

__all__ = ["LazyStateDict", "TensorInfo"]


@dataclasses.dataclass(frozen=True)
class TensorInfo:
    """What a checkpoint says about one tensor before it is read."""

    shape: tuple[int, ...]
    dtype: np.dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)


Loader = Callable[[list[str], bool], dict[str, np.ndarray]]


class LazyStateDict(Mapping[str, TensorInfo]):
    """``{name: TensorInfo}`` in the checkpoint's order, plus :meth:`load` to read arrays."""

    def __init__(self, infos: dict[str, TensorInfo], loader: Loader, metadata: Optional[dict[str, str]] = None):
        self._infos = infos
        self._loader = loader
        #: the file's string metadata (safetensors ``__metadata__``; empty for other formats)
        self.metadata = dict(metadata or {})

    def __getitem__(self, key: str) -> TensorInfo:
        return self._infos[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._infos)

    def __len__(self) -> int:
        return len(self._infos)

    def load(self, keys: Iterable[str] | None = None, *, progress: bool = False) -> dict[str, np.ndarray]:
        """``{name: array}`` for ``keys`` (default: all) in checkpoint order.

        Each array is a fresh C-contiguous, writable copy with the tensor's dtype and shape.
        """
        if keys is None:
            return self._loader(list(self._infos), progress)
        asked = set(keys)
        unknown = asked.difference(self._infos)
        if unknown:
            raise KeyError(f"not in the checkpoint: {sorted(unknown)[:5]}")
        return self._loader([k for k in self._infos if k in asked], progress)

    def with_progress(self) -> "LazyStateDict":
        """The same state_dict, whose :meth:`load` always shows a progress bar."""
        return LazyStateDict(self._infos, lambda keys, _: self._loader(keys, True), self.metadata)
