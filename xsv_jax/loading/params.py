"""A PyTorch state_dict -> Flax params (and back), strictly.

The key map itself is the table in :mod:`xsv_jax.loading.keymap`; this module applies it
and checks every key and shape against the abstract model
*before* any tensor is read, so a checkpoint the model rejects costs no tensor memory.
Every problem is collected into one :class:`~xsv_jax.loading.errors.CheckpointMismatchError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, Optional

import numpy as np

from xsv_jax.loading.errors import CheckpointMismatchError
from xsv_jax.loading.keymap import flax_path_to_torch, torch_key_to_flax
from xsv_jax.loading.lazy import LazyStateDict

__all__ = ["check_tree", "flatten", "params_to_state_dict", "state_dict_to_params", "unflatten"]

Params = dict
Path = tuple[str, ...]


def flatten(tree: Mapping, prefix: Path = ()) -> dict[Path, Any]:
    """Nested dict -> ``{path tuple: leaf}``."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def unflatten(flat: Mapping[Path, Any]) -> dict:
    """``{path tuple: leaf}`` -> nested dict (inverse of :func:`flatten`)."""
    tree: dict = {}
    for path, v in flat.items():
        node = tree
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = v
    return tree


def _probe(shape: tuple[int, ...]) -> np.ndarray:
    """A read-only array of ``shape`` backed by one element: transforms applied to it give
    the transformed shape without allocating."""
    return np.lib.stride_tricks.as_strided(np.zeros(1, np.float32), shape, (0,) * len(shape), writeable=False)


def _raise_if(strict: bool, missing: list, unexpected: list, mismatched: list) -> None:
    if strict and (missing or unexpected or mismatched):
        raise CheckpointMismatchError(missing, unexpected, mismatched)


def state_dict_to_params(
    state_dict: Mapping[str, Any],
    expected: Optional[Mapping] = None,
    *,
    skip: Iterable[str] = (),
    strict: bool = True,
    dtype=np.float32,
    shapes_only: bool = False,
) -> tuple[Params, dict]:
    """Maps a PyTorch state_dict to a nested Flax params dict.

    Args:
      state_dict: ``{torch key: array}`` in PyTorch layout, or a
        :class:`~xsv_jax.loading.lazy.LazyStateDict` (only the keys that map are then read,
        after every check passed).
      expected: the model's params tree (arrays or ``jax.ShapeDtypeStruct``, e.g. from
        ``jax.eval_shape``); when given every shape is checked and keys missing from the
        checkpoint are reported. When omitted the mapping is purely structural.
      skip: top-level modules (``"track_head"``, ...) to leave out: their keys are neither
        loaded nor reported missing.
      strict: raise :class:`CheckpointMismatchError` listing every problem at once; with
        ``strict=False`` the problems are returned in the report and matching keys load.
      dtype: dtype of the returned arrays.
      shapes_only: check the mapping without reading arrays: ``state_dict`` values may be
        anything with ``.shape``; the result has ``jax.ShapeDtypeStruct`` leaves (how the
        1.26 B-parameter layout is verified cheaply).

    Returns:
      ``(params, report)``; report has ``loaded``, ``skipped``, ``missing``, ``unexpected``,
      ``mismatched`` (lists of keys) and ``num_params``.
    """
    skip = set(skip)
    expected_flat = None
    if expected is not None:
        expected_flat = {p: v for p, v in flatten(expected).items() if p[0] not in skip}

    sources: dict[Path, tuple] = {}  # path -> (torch key, Flax-layout shape, transform)
    unexpected, mismatched, skipped = [], [], []
    for key, value in state_dict.items():
        if key.split(".", 1)[0] in skip:
            skipped.append(key)
            continue
        shape = tuple(int(n) for n in value.shape)
        target = torch_key_to_flax(key, len(shape))
        if (expected_flat is not None and target.path not in expected_flat) or target.path in sources:
            unexpected.append(key)
            continue
        sources[target.path] = (key, target.transform(_probe(shape)).shape, target.transform)

    missing = []
    if expected_flat is not None:
        for path, spec in expected_flat.items():
            if path not in sources:
                missing.append(flax_path_to_torch(path, len(spec.shape))[0])
            elif sources[path][1] != tuple(spec.shape):
                key, shape, _ = sources.pop(path)
                mismatched.append(
                    f"{key}: {shape} in Flax layout, the model expects {tuple(spec.shape)} at {'/'.join(path)}"
                )

    _raise_if(strict, missing, unexpected, mismatched)

    loaded = [key for key, _, _ in sources.values()]
    report = dict(
        loaded=loaded,
        skipped=skipped,
        missing=missing,
        unexpected=unexpected,
        mismatched=mismatched,
        num_params=int(sum(math.prod(shape) for _, shape, _ in sources.values())),
    )
    if shapes_only:
        import jax

        return unflatten(
            {p: jax.ShapeDtypeStruct(shape, np.dtype(dtype)) for p, (_, shape, _) in sources.items()}
        ), report

    if isinstance(state_dict, LazyStateDict):
        arrays = state_dict.load(loaded)
    else:
        arrays = {k: np.asarray(state_dict[k]) for k in loaded}
    flat = {path: np.asarray(transform(arrays.pop(key)), dtype=dtype) for path, (key, _, transform) in sources.items()}
    return unflatten(flat), report


def check_tree(tree: Mapping, expected: Mapping, *, strict: bool = True) -> dict:
    """Compare a params tree (leaves with ``.shape``) with the model's, by Flax path.

    Returns the report (``missing``, ``unexpected``, ``mismatched`` as ``/``-joined paths,
    ``num_params``); with ``strict`` raises :class:`CheckpointMismatchError` instead when
    anything differs.
    """
    got, want = flatten(tree), flatten(expected)
    missing = ["/".join(k) for k in want if k not in got]
    unexpected = ["/".join(k) for k in got if k not in want]
    mismatched = [
        f"{'/'.join(k)}: {tuple(got[k].shape)}, the model expects {tuple(want[k].shape)}"
        for k in want
        if k in got and tuple(got[k].shape) != tuple(want[k].shape)
    ]
    _raise_if(strict, missing, unexpected, mismatched)
    return dict(
        missing=missing,
        unexpected=unexpected,
        mismatched=mismatched,
        num_params=int(sum(math.prod(v.shape) for v in got.values())),
    )


def params_to_state_dict(params: Mapping) -> dict[str, np.ndarray]:
    """Inverse of :func:`state_dict_to_params`: Flax params -> torch-layout state_dict."""
    out = {}
    for path, leaf in flatten(params).items():
        leaf = np.asarray(leaf)
        key, inverse = flax_path_to_torch(path, leaf.ndim)
        out[key] = inverse(leaf)
    return out
