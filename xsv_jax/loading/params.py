"""A PyTorch state_dict -> Flax params (and back), strictly.

The key map itself is the table in :mod:`xsv_jax.loading.keymap`; this module applies it,
stacks the repeated blocks and checks every key and shape against the abstract model
*before* any tensor is read, so a checkpoint the model rejects costs no tensor memory.
Every problem is collected into one :class:`~xsv_jax.loading.errors.CheckpointMismatchError`.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterable, Mapping
from typing import Any, Callable, Optional

import numpy as np

from xsv_jax.loading.errors import CheckpointMismatchError
from xsv_jax.loading.keymap import STACKED, flax_path_to_torch, torch_key_to_flax
from xsv_jax.loading.lazy import LazyStateDict

__all__ = ["check_tree", "flatten", "is_stacked", "params_to_state_dict",
           "state_dict_to_params", "unflatten"]

Params = dict
_MAX_HOLES = 4096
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


def is_stacked(path: Path) -> bool:
    """Whether the Flax leaf at ``path`` carries a leading layer axis (see ``keymap.STACKED``)."""
    dotted = ".".join(path)
    return any(dotted.startswith(prefix + ".") for prefix in STACKED)


def _probe(shape: tuple[int, ...]) -> np.ndarray:
    """A read-only array of ``shape`` backed by one element: transforms applied to it give
    the transformed shape without allocating."""
    return np.lib.stride_tricks.as_strided(np.zeros(1, np.float32), shape, (0,) * len(shape),
                                           writeable=False)


def _raise_if(strict: bool, missing: list, unexpected: list, mismatched: list) -> None:
    if strict and (missing or unexpected or mismatched):
        raise CheckpointMismatchError(missing, unexpected, mismatched)


class _Leaf:
    """Where one Flax leaf comes from: its torch key(s) (one per layer when stacked)."""

    def __init__(self) -> None:
        self.keys: dict[Optional[int], tuple[str, tuple[int, ...], Callable]] = {}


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

    leaves: dict[Path, _Leaf] = collections.defaultdict(_Leaf)
    unexpected, mismatched, skipped = [], [], []
    for key, value in state_dict.items():
        if key.split(".", 1)[0] in skip:
            skipped.append(key)
            continue
        shape = tuple(int(n) for n in value.shape)
        target = torch_key_to_flax(key, len(shape))
        if expected_flat is not None and target.path not in expected_flat:
            unexpected.append(key)
            continue
        leaves[target.path].keys[target.layer] = (key, target.transform(_probe(shape)).shape,
                                                  target.transform)

    shapes: dict[Path, tuple[int, ...]] = {}
    missing = []
    for path, leaf in leaves.items():
        if None in leaf.keys:
            shapes[path] = leaf.keys[None][1]
            continue
        n = max(leaf.keys) + 1 if expected_flat is None else expected_flat[path].shape[0]
        if n - len(leaf.keys) > _MAX_HOLES:  # a key like "blocks.99999999.x": never loop on it
            mismatched.append(f"{'/'.join(path)}: layer indices reach {n - 1} for only "
                              f"{len(leaf.keys)} layers")
            continue
        absent = [i for i in range(n) if i not in leaf.keys]
        extra = sorted(i for i in leaf.keys if i >= n)
        ndim = len(next(iter(leaf.keys.values()))[1])
        missing.extend(flax_path_to_torch(path, i, ndim)[0] for i in absent)
        unexpected.extend(leaf.keys.pop(i)[0] for i in extra)
        if absent:
            continue
        layer_shapes = {leaf.keys[i][1] for i in range(n)}
        if len(layer_shapes) != 1:
            mismatched.append(f"{'/'.join(path)}: layers have different shapes "
                              f"{sorted(layer_shapes)}")
            continue
        shapes[path] = (n, *layer_shapes.pop())

    if expected_flat is not None:
        for path, spec in expected_flat.items():
            if path not in shapes:
                if path not in leaves:  # stacked paths with holes were reported above
                    missing.extend(_torch_keys(path, tuple(spec.shape)))
                continue
            if shapes[path] != tuple(spec.shape):
                keys = [k for k, _, _ in leaves[path].keys.values()]
                mismatched.append(
                    f"{keys[0]}{' (and its other layers)' if len(keys) > 1 else ''}: "
                    f"{shapes[path]} in Flax layout, the model expects {tuple(spec.shape)} "
                    f"at {'/'.join(path)}")
                del shapes[path]

    _raise_if(strict, missing, unexpected, mismatched)

    loaded = [leaves[path].keys[i][0] for path in shapes for i in sorted(
        leaves[path].keys, key=lambda i: -1 if i is None else i)]
    report = dict(loaded=loaded, skipped=skipped, missing=missing, unexpected=unexpected,
                  mismatched=mismatched,
                  num_params=int(sum(math.prod(s) for s in shapes.values())))
    if shapes_only:
        import jax

        return unflatten({p: jax.ShapeDtypeStruct(s, np.dtype(dtype))
                          for p, s in shapes.items()}), report

    if isinstance(state_dict, LazyStateDict):
        arrays = state_dict.load(loaded)
    else:
        arrays = {k: np.asarray(state_dict[k]) for k in loaded}
    flat = {}
    for path in shapes:
        keys = leaves[path].keys
        if None in keys:
            key, _, transform = keys[None]
            flat[path] = np.asarray(transform(arrays.pop(key)), dtype=dtype)
        else:
            layers = [keys[i][2](arrays.pop(keys[i][0])) for i in range(len(keys))]
            flat[path] = np.asarray(np.stack(layers), dtype=dtype)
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
    mismatched = [f"{'/'.join(k)}: {tuple(got[k].shape)}, the model expects "
                  f"{tuple(want[k].shape)}"
                  for k in want if k in got and tuple(got[k].shape) != tuple(want[k].shape)]
    _raise_if(strict, missing, unexpected, mismatched)
    return dict(missing=missing, unexpected=unexpected, mismatched=mismatched,
                num_params=int(sum(math.prod(v.shape) for v in got.values())))


def _torch_keys(path: Path, flax_shape: tuple) -> list[str]:
    """The torch key(s) a Flax leaf comes from (one per layer for stacked leaves)."""
    if is_stacked(path):
        return [flax_path_to_torch(path, i, len(flax_shape) - 1)[0] for i in range(flax_shape[0])]
    return [flax_path_to_torch(path, None, len(flax_shape))[0]]


def params_to_state_dict(params: Mapping) -> dict[str, np.ndarray]:
    """Inverse of :func:`state_dict_to_params`: Flax params -> torch-layout state_dict."""
    out = {}
    for path, leaf in flatten(params).items():
        leaf = np.asarray(leaf)
        if is_stacked(path):
            for i in range(leaf.shape[0]):
                key, inverse = flax_path_to_torch(path, i, leaf.ndim - 1)
                out[key] = inverse(leaf[i])
        else:
            key, inverse = flax_path_to_torch(path, None, leaf.ndim)
            out[key] = inverse(leaf)
    return out
