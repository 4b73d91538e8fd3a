"""A chunked on-disk store of per-frame arrays: one ``.npz`` per chunk of frames.

Layout of a store directory::

    manifest.json          {"version", "frames", "complete", "keys": {key: [shape, dtype]},
                            "chunks": [{"file", "first", "frames"}, ...], ...}
    chunk_000000.npz       arrays of frames 0 .. n-1, each with a leading frame axis
    chunk_000001.npz       ...

A chunk is written to a temporary name and renamed, and then the manifest is rewritten the
same way, so at any moment (an interrupted run included) the manifest lists only complete
chunks and every listed chunk is readable. Readers use the manifest, never the directory
listing, and hold one chunk at a time (``iter_chunks``).
"""

from __future__ import annotations

import json
import pathlib
import re
from typing import Iterable, Iterator, Optional, Sequence

import numpy as np

from xsv_jax.io.safe_files import atomic_write

__all__ = ["ChunkWriter", "read_manifest", "iter_chunks", "load_store", "read_frames", "is_chunk_name", "STORE_VERSION"]

STORE_VERSION = 1
MANIFEST = "manifest.json"


_CHUNK_NAME = re.compile(r"chunk_\d{6}\.npz")


def is_chunk_name(name) -> bool:
    """Whether ``name`` is the name of a chunk a store writes (``chunk_NNNNNN.npz``, no folder):
    the only names of a manifest a new store removes, or a resumed run moves."""
    return type(name) is str and _CHUNK_NAME.fullmatch(name) is not None


def _atomic_write(path: pathlib.Path, write) -> None:
    """Calls ``write(file)`` on a temporary file next to ``path``, then renames it to ``path``
    (the temporary is created exclusively, never through a symlink; see
    :func:`xsv_jax.io.safe_files.atomic_write`)."""
    atomic_write(path, write)


def _listed_chunks(root: pathlib.Path) -> list[pathlib.Path]:
    """The chunk files an earlier store's manifest in ``root`` lists (names checked): the only
    files of that store a new one removes."""
    path = root / MANIFEST
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 64 << 20:
            return []  # not a manifest a store of ours wrote (a FIFO would block the read)
        chunks = json.loads(path.read_text()).get("chunks", [])
        names = [c.get("file") for c in chunks]
    except (OSError, ValueError, AttributeError, TypeError):
        return []
    return [root / n for n in names if is_chunk_name(n)]


class ChunkWriter:
    """Appends frames to a store, ``chunk_frames`` frames per ``.npz``.

    Args:
        root: the store directory (created; the chunks an earlier store's manifest there lists,
            and that manifest, are removed: no other file).
        chunk_frames: frames per chunk (>= 1).
        meta: extra JSON-able entries for the manifest.
        compress: write the chunks with ``np.savez_compressed`` (read the same way).
    """

    def __init__(self, root, chunk_frames: int = 16, meta: Optional[dict] = None, compress: bool = False):
        if chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        for old in _listed_chunks(self.root) + [self.root / MANIFEST]:
            old.unlink(missing_ok=True)
        self.chunk_frames = chunk_frames
        self.compress = compress
        self.meta = dict(meta or {})
        self.chunks: list[dict] = []
        self.frames = 0
        self.keys: dict = {}
        self._rows: list[dict] = []
        self._write_manifest(complete=False)

    def append(self, row: dict) -> Optional[dict]:
        """Buffers one frame (``key -> array`` without the frame axis); returns the chunk written, if any."""
        if self.keys and set(row) != set(self.keys):
            raise ValueError(f"frame keys {sorted(row)} differ from the store's {sorted(self.keys)}")
        self._rows.append({k: np.asarray(v) for k, v in row.items()})
        if len(self._rows) >= self.chunk_frames:
            return self.flush()
        return None

    def write(self, rows: Sequence[dict]) -> Optional[dict]:
        """Writes ``rows`` (frames) as one chunk, after any buffered frames; returns its arrays."""
        self.flush()
        self._rows = [{k: np.asarray(v) for k, v in row.items()} for row in rows]
        return self.flush()

    def flush(self) -> Optional[dict]:
        """Writes the buffered frames as the next chunk; returns its arrays (None if empty)."""
        if not self._rows:
            return None
        arrays = {k: np.stack([r[k] for r in self._rows]) for k in self._rows[0]}
        if not self.keys:
            self.keys = {k: [list(v.shape[1:]), str(v.dtype)] for k, v in arrays.items()}
        name = f"chunk_{len(self.chunks):06d}.npz"
        _atomic_write(self.root / name, lambda f: (np.savez_compressed if self.compress else np.savez)(f, **arrays))
        self.chunks.append({"file": name, "first": self.frames, "frames": len(self._rows)})
        self.frames += len(self._rows)
        self._rows = []
        self._write_manifest(complete=False)
        return arrays

    def close(self, **meta) -> None:
        """Flushes, records ``meta`` and marks the store complete."""
        self.flush()
        self.meta.update(meta)
        self._write_manifest(complete=True)

    def _write_manifest(self, complete: bool) -> None:
        manifest = dict(
            self.meta,
            version=STORE_VERSION,
            frames=self.frames,
            complete=complete,
            chunk_frames=self.chunk_frames,
            keys=self.keys,
            chunks=self.chunks,
        )
        text = json.dumps(manifest, indent=1).encode()
        _atomic_write(self.root / MANIFEST, lambda f: f.write(text))


def read_manifest(root) -> dict:
    """The store's manifest (see the module docstring)."""
    path = pathlib.Path(root) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"not an output store (no {MANIFEST}): {root}")
    manifest = json.loads(path.read_text())
    if manifest.get("version") != STORE_VERSION:
        raise ValueError(f"unsupported store version {manifest.get('version')!r} in {path}")
    return manifest


def iter_chunks(root, keys: Optional[Sequence[str]] = None) -> Iterator[dict]:
    """Yields each chunk's arrays (``keys`` only, default all), in frame order, one at a time."""
    root = pathlib.Path(root)
    for chunk in read_manifest(root)["chunks"]:
        with np.load(root / chunk["file"]) as z:
            yield {k: z[k] for k in (keys if keys is not None else z.files)}


def load_store(root, keys: Optional[Sequence[str]] = None) -> dict:
    """All frames at once: ``key -> [S, ...]`` (for short runs; long ones use ``iter_chunks``)."""
    parts: dict = {}
    for arrays in iter_chunks(root, keys):
        for k, v in arrays.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def read_frames(root, positions: Iterable[int], keys: Optional[Sequence[str]] = None) -> dict:
    """Frames at store positions ``positions`` (0 = first frame written): ``key -> [n, ...]``."""
    root = pathlib.Path(root)
    wanted = sorted(set(int(p) for p in positions))
    parts: dict = {}
    for chunk in read_manifest(root)["chunks"]:
        local = [p - chunk["first"] for p in wanted if chunk["first"] <= p < chunk["first"] + chunk["frames"]]
        if not local:
            continue
        with np.load(root / chunk["file"]) as z:
            for k in keys if keys is not None else z.files:
                parts.setdefault(k, []).append(z[k][local])
    return {k: np.concatenate(v) for k, v in parts.items()}
