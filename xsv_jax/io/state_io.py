"""Saving a stream's state to a file and continuing from it later, bit for bit.

:func:`save_state` writes everything a stream carries from one frame to the next (the
:class:`~xsv_jax.StreamState`: every layer's KV cache, the frame counter, the policy's
bookkeeping, the track queries) to one ``.npz`` file, atomically (a temporary file in the same
folder, then a rename: a reader finds the previous file or the new one, never half of one),
together with what the state belongs to:

* the model: a fingerprint of its architecture (``ModelConfig``) and of its weights (every
  leaf's path, shape and dtype, and a strided sample of its values);
* the cache settings (``CacheConfig``), the frame size and the state's array layout;
* ``extra``: anything JSON-able the caller wants back (``xsv-stream`` keeps its position in
  the source and its outputs there).

:func:`load_state` gives the state back for the same model, cache settings and frame size,
and refuses any other with a one-line ``StateMismatchError`` naming what differs::

    xsv_jax.save_state("run.state.npz", state, params, config, cache)
    state = xsv_jax.load_state("run.state.npz", params, config, cache)     # later, another process
    state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)

A stream continued from a loaded state computes exactly what the uninterrupted stream would
have (the arrays are restored bit for bit).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import pathlib
from typing import Any, Optional

import numpy as np

__all__ = ["STATE_VERSION", "StateMismatchError", "load_state", "model_fingerprint", "read_state_meta", "save_state"]

STATE_VERSION = 1
_META = "__meta__"
_SAMPLE = 4096  # values per leaf in the weights' fingerprint


class StateMismatchError(ValueError):
    """A saved state that belongs to another model, cache policy or frame size (one line)."""


def model_fingerprint(params, config) -> str:
    """A sha256 of the architecture (``config``) and the weights (``params``): every leaf's path,
    shape and dtype, and an evenly strided sample of at most 4096 of its values (the whole
    leaf when smaller). Two models differ in it unless they have the same architecture and,
    as far as the sample sees, the same weights."""
    import jax

    h = hashlib.sha256(json.dumps(dataclasses.asdict(config), sort_keys=True, default=str).encode())
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.asarray(leaf)
        flat = a.reshape(-1)
        sample = flat[:: max(1, flat.size // _SAMPLE)]
        h.update(f"{jax.tree_util.keystr(path)}|{a.shape}|{a.dtype}|".encode())
        h.update(np.ascontiguousarray(sample).view(np.uint8).tobytes())
    return h.hexdigest()


def _cache_dict(cache) -> dict:
    d = dataclasses.asdict(cache)
    if not d.get("policy_options"):  # as states saved before the field existed
        d.pop("policy_options", None)
    return json.loads(json.dumps(d, default=str))


def _leaves(state):
    import jax

    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    return [(jax.tree_util.keystr(p), leaf) for p, leaf in flat], treedef


def _to_storable(a: np.ndarray) -> tuple[np.ndarray, str]:
    """``a`` as an array ``np.savez`` keeps (extension dtypes such as bfloat16 as raw bytes) and its dtype."""
    name = str(a.dtype)
    if a.dtype.kind in "biufc":
        return a, name
    return a.view(np.dtype(f"u{a.dtype.itemsize}")), name


def save_state(path, state, params, config, cache, extra: Optional[dict] = None) -> pathlib.Path:
    """Writes ``state`` (of a stream of ``params`` / ``config`` with ``cache``) to ``path``, atomically.

    Args:
        path: the ``.npz`` file to write (its folder must exist).
        state: a :class:`~xsv_jax.StreamState`.
        params, config: the model the state was streamed with.
        cache: its :class:`~xsv_jax.CacheConfig`.
        extra: JSON-able data returned by :func:`read_state_meta` (``["extra"]``).

    Returns:
        ``path`` as a ``pathlib.Path``.
    """
    import jax

    path = pathlib.Path(path)
    leaves, _ = _leaves(state)
    arrays, layout = {}, []
    for i, (key, leaf) in enumerate(leaves):
        a = np.asarray(jax.device_get(leaf))
        stored, dtype = _to_storable(a)
        arrays[f"leaf_{i:05d}"] = stored
        layout.append([key, list(a.shape), dtype])
    meta = {
        "version": STATE_VERSION,
        "model": model_fingerprint(params, config),
        "cache": _cache_dict(cache),
        "frame_hw": list(state.frame_hw),
        "frames": int(np.asarray(state.frame)),
        "layout": layout,
        "extra": extra or {},
    }
    arrays[_META] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    from xsv_jax.io.safe_files import atomic_write

    def write(f):
        f.write(buf.getbuffer())
        f.flush()
        os.fsync(f.fileno())

    atomic_write(path, write)  # a new temporary (never through a symlink), then renamed
    return path


def read_state_meta(path) -> dict:
    """The metadata of a saved state (model fingerprint, cache, frame size, frames, layout, extra)."""
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z[_META]).decode())
    except FileNotFoundError:
        raise
    except Exception as err:
        raise StateMismatchError(f"{path} is not a saved stream state ({type(err).__name__})") from err
    if meta.get("version") != STATE_VERSION:
        raise StateMismatchError(f"{path}: unsupported state version {meta.get('version')!r}")
    return meta


def load_state(
    path, params, config, cache, *, image_hw=None, max_frames: Optional[int] = None, batch: int = 1, mesh=None
):
    """The state saved by :func:`save_state` in ``path``, for ``params`` / ``config`` and ``cache``.

    ``image_hw`` (H, W), when given, must be the state's frame size; ``max_frames`` (the capacity
    of an ``unbounded`` cache, or the length a bounded one was sized by: :func:`~xsv_jax.init_state`)
    and ``batch`` must be those the state was made with; ``mesh`` places it like
    :func:`~xsv_jax.init_state`.

    Raises:
        StateMismatchError: in one line, when the state is of another model (architecture or
            weights), another cache setting, another frame size or another layout.
        FileNotFoundError: ``path`` does not exist.
    """
    import jax

    from xsv_jax.parallel import sharding
    from xsv_jax.stream import init_state

    path = pathlib.Path(path)
    meta = read_state_meta(path)
    if meta["model"] != model_fingerprint(params, config):
        raise StateMismatchError(
            f"{path} was saved by another model (its architecture or weights differ "
            f"from this one's): give the checkpoint / --config / --seed it was made with"
        )
    want = _cache_dict(cache)
    if meta["cache"] != want:
        diff = [f"{k} {meta['cache'].get(k)!r}, not {v!r}" for k, v in want.items() if meta["cache"].get(k) != v]
        raise StateMismatchError(f"{path} was saved with another cache setting: {'; '.join(diff)}")
    if image_hw is not None:
        check_frame_hw(meta, image_hw, path)
    template = init_state(config, cache, image_hw=tuple(meta["frame_hw"]), batch=batch, max_frames=max_frames)
    leaves, treedef = _leaves(template)
    layout = [[k, list(np.shape(v)), str(np.asarray(v).dtype)] for k, v in leaves]
    if layout != meta["layout"]:
        first = next(
            (i for i, (a, b) in enumerate(zip(layout, meta["layout"])) if a != b), min(len(layout), len(meta["layout"]))
        )
        got = meta["layout"][first] if first < len(meta["layout"]) else "nothing"
        raise StateMismatchError(
            f"{path} holds a state of another layout (at {got}, expected "
            f"{layout[first] if first < len(layout) else 'nothing'}): another frame size, "
            f"batch or capacity (max_frames)"
        )
    values = []
    with np.load(path, allow_pickle=False) as z:
        for i, (key, shape, dtype) in enumerate(meta["layout"]):
            a = z[f"leaf_{i:05d}"]
            values.append(jax.numpy.asarray(a.view(np.asarray(leaves[i][1]).dtype) if str(a.dtype) != dtype else a))
    state = jax.tree_util.tree_unflatten(treedef, values)
    return sharding.shard_state(state, mesh)


def check_frame_hw(meta: dict, image_hw, path: Any = "the state") -> None:
    """Raises StateMismatchError unless the state's frames are ``image_hw`` (H, W)."""
    if list(meta["frame_hw"]) != [int(x) for x in image_hw]:
        h, w = meta["frame_hw"]
        raise StateMismatchError(f"{path} was saved for frames of {h}x{w}, not {image_hw[0]}x{image_hw[1]}")
