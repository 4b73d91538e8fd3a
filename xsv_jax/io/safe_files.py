"""Writing into an output folder without following what someone else planted there.

The rules (see ``docs/security.md``):

* a file is never opened through a symlink: :func:`create_new` refuses a symlinked name,
  unlinks a regular file of that name (removing the name, never touching another file it may
  be hard-linked to) and creates the file with ``O_CREAT | O_EXCL | O_NOFOLLOW``;
* :func:`atomic_write` writes a temporary created the same way under a fresh random name,
  then renames it over the target (a rename replaces a name, it never writes through it);
* a sub-folder the run writes into (``frames/``, ``colmap/``) must be a real directory, not a
  symlink (:func:`ensure_dir`);
* :func:`claim_output_dir` refuses a non-empty folder that is not a previous run of ours
  unless the caller passes ``overwrite``; nothing here deletes a file it did not create, or
  that the previous run of ours it replaces did not list.
"""

from __future__ import annotations

import json
import os
import pathlib
import secrets
import stat
from typing import IO, Callable

__all__ = [
    "OutputPathError",
    "RUN_MARKER",
    "atomic_write",
    "claim_output_dir",
    "create_new",
    "ensure_dir",
    "is_previous_run",
    "printable",
]

#: A folder holding this (a chunk store's manifest) was written by a previous run.
RUN_MARKER = ("frames", "manifest.json")
_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
_MAX_MARKER_BYTES = 64 << 20


def printable(text: str) -> str:
    """``text`` with every control character (newline, escape, ...) written as ``\\xNN`` /
    ``\\uNNNN``: safe to print to a terminal or to put on one line of a text format."""
    return "".join(
        c if c.isprintable() or c == " " else (f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}")
        for c in str(text)
    )


class OutputPathError(ValueError):
    """An output path is a symlink or not what a run of ours writes; nothing was written."""


def _refuse_symlink(path: pathlib.Path) -> os.stat_result | None:
    """``lstat(path)``, or None when absent; raises for a symlink or a non-regular file."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    if stat.S_ISLNK(st.st_mode):
        raise OutputPathError(
            f"refusing to write {path}: it is a symlink (to {os.readlink(path)!r}); remove it or choose another --out"
        )
    if not stat.S_ISREG(st.st_mode):
        raise OutputPathError(f"refusing to write {path}: it exists and is not a regular file")
    return st


def create_new(path, mode: str = "w", **kwargs) -> IO:
    """``open(path, mode)`` for writing, created afresh and never through a symlink.

    A symlink at ``path`` is refused (:class:`OutputPathError`); a regular file there is
    unlinked first, so a hard link planted in the folder keeps its content.
    """
    path = pathlib.Path(path)
    if "r" in mode or "a" in mode or "+" in mode:
        raise ValueError(f"create_new writes a new file; mode {mode!r} is not a write mode")
    if _refuse_symlink(path) is not None:
        os.unlink(path)
    fd = os.open(path, _FLAGS, 0o666)
    try:
        return os.fdopen(fd, mode, **kwargs)
    except BaseException:
        os.close(fd)
        raise


def atomic_write(path, write: Callable[[IO], object], mode: str = "wb") -> None:
    """Calls ``write(file)`` on a new temporary next to ``path`` and renames it to ``path``.

    The temporary (``.<name>.<random>.tmp``) is created exclusively without following links,
    and removed on failure; a symlink at ``path`` is refused.
    """
    path = pathlib.Path(path)
    _refuse_symlink(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, _FLAGS, 0o666)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def ensure_dir(path) -> pathlib.Path:
    """``path`` created (parents too) as a real directory; a symlink or a file there is
    refused with :class:`OutputPathError`."""
    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if path.is_symlink() or not path.is_dir():
        raise OutputPathError(f"refusing to write into {path}: it is a symlink or not a directory")
    return path


def is_previous_run(path) -> bool:
    """Whether folder ``path`` holds a previous run's outputs: a chunk store's manifest in
    ``frames/`` (every run writes it first), a real file under real folders."""
    path = pathlib.Path(path)
    marker = path.joinpath(*RUN_MARKER)
    try:
        for p in (path / RUN_MARKER[0], marker):
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                return False
        if not stat.S_ISREG(st.st_mode) or st.st_size > _MAX_MARKER_BYTES:
            return False
        with open(marker, "rb") as f:
            manifest = json.loads(f.read(_MAX_MARKER_BYTES))
    except (OSError, ValueError):
        return False
    return type(manifest) is dict and "version" in manifest and "chunks" in manifest


def claim_output_dir(path, overwrite: bool = False) -> None:
    """Checks that a run may write into ``path``: absent, empty, a previous run of ours, or
    ``overwrite`` given. Raises :class:`OutputPathError` (one line) otherwise."""
    path = pathlib.Path(path)
    if path.is_symlink() and not path.is_dir():
        raise OutputPathError(f"output directory {path} is a symlink to something that is not a directory")
    if not path.is_dir():
        return
    try:
        with os.scandir(path) as it:
            empty = next(it, None) is None
    except OSError as e:
        raise OutputPathError(f"output directory {path} cannot be listed: {e}") from None
    if empty or overwrite or is_previous_run(path):
        return
    raise OutputPathError(
        f"output directory {path} is not empty and holds no previous run of "
        f"xsv-stream (no {'/'.join(RUN_MARKER)}); choose an empty or new "
        f"folder, or pass --overwrite to write there anyway (files of the "
        f"same names are replaced, no other file is removed)"
    )
