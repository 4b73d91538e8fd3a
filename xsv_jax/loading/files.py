"""Which format a checkpoint file holds, judged from its content, never its extension."""

from __future__ import annotations

import io
import os
import pathlib
import pickletools
import stat
import struct
from typing import Any

from xsv_jax.loading.errors import CheckpointError, CheckpointNotFoundError, LegacyTorchFormatError, NotACheckpointError

__all__ = ["PathLike", "SAFETENSORS_MAX_HEADER", "check_path", "sniff", "wrong_kind_error"]

PathLike = str | os.PathLike

ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # first local header / empty archive
LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization.MAGIC_NUMBER
SAFETENSORS_MAX_HEADER = 100_000_000  # the safetensors format's own limit
_SNIFF_BYTES = 64


def check_path(path: PathLike) -> pathlib.Path:
    """``path`` as a Path to an existing regular file, or raise a CheckpointError.

    Directories, FIFOs, sockets and devices are refused before anything opens them (opening
    a FIFO would block until a writer appears).
    """
    p = pathlib.Path(os.fspath(path))
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        raise CheckpointNotFoundError(f"checkpoint {str(p)!r} does not exist") from None
    except OSError as e:
        raise NotACheckpointError(f"checkpoint {str(p)!r} cannot be examined ({type(e).__name__}: {e})") from None
    if stat.S_ISDIR(mode):
        found = [c.name for c in sorted(p.iterdir()) if c.suffix in (".pth", ".pt", ".bin", ".ckpt", ".safetensors")]
        hint = f" (it contains {', '.join(found[:5])})" if found else ""
        raise NotACheckpointError(
            f"{str(p)!r} is a directory, not a checkpoint file; pass the checkpoint file inside it{hint}"
        )
    if not stat.S_ISREG(mode):
        raise NotACheckpointError(
            f"{str(p)!r} is not a regular file (a FIFO, socket or device); checkpoints are read from regular files only"
        )
    return p


def _first_pickle_value(head: bytes) -> Any:
    """The argument of the first value opcode of a pickle prefix, or None (never executes)."""
    try:
        for opcode, arg, _pos in pickletools.genops(io.BytesIO(head)):
            if opcode.name not in ("PROTO", "FRAME"):
                return arg
    except Exception:  # a prefix of arbitrary bytes: anything may go wrong, nothing runs
        return None
    return None


def _looks_like_safetensors(head: bytes) -> bool:
    if len(head) < 9 or head[8:9] != b"{":
        return False
    (header_len,) = struct.unpack("<Q", head[:8])
    return 2 <= header_len <= SAFETENSORS_MAX_HEADER


def sniff(p: pathlib.Path) -> tuple[str, bytes]:
    """``(kind, first bytes)``; kind is zip, safetensors, legacy, pickle, empty or unknown."""
    try:
        with open(p, "rb") as f:
            head = f.read(_SNIFF_BYTES)
    except OSError as e:
        raise NotACheckpointError(f"{str(p)!r} cannot be read ({type(e).__name__}: {e})") from None
    if not head:
        return "empty", head
    if head[:4] in ZIP_MAGICS:
        return "zip", head
    if _looks_like_safetensors(head):
        return "safetensors", head
    if _first_pickle_value(head) == LEGACY_MAGIC:
        return "legacy", head
    if head[:1] == b"\x80":
        return "pickle", head
    return "unknown", head


def wrong_kind_error(p: pathlib.Path, kind: str, head: bytes, wanted: str) -> CheckpointError:
    """The error to raise when a file of ``kind`` was given where ``wanted`` was expected."""
    name = str(p)
    if kind == "legacy":
        return LegacyTorchFormatError(
            f"{name!r} uses PyTorch's legacy (pre-1.6, non-zip) serialization format, which "
            f"is not supported. Re-save it in the zip format with a recent PyTorch: "
            f"torch.save(torch.load(path, map_location='cpu', weights_only=True), 'new.pth') "
            f"(the zip format is torch.save's default since PyTorch 1.6)."
        )
    if kind == "pickle":
        return NotACheckpointError(
            f"{name!r} is a bare pickle, not a torch.save zip checkpoint nor safetensors; "
            f"re-save the state_dict with torch.save (default zip format) or safetensors"
        )
    if kind == "empty":
        return NotACheckpointError(f"{name!r} is empty, not a checkpoint")
    if kind == "zip":
        return NotACheckpointError(
            f"{name!r} is a torch.save zip checkpoint, not {wanted}; use read_pth or read_checkpoint"
        )
    if kind == "safetensors":
        return NotACheckpointError(
            f"{name!r} is a safetensors file, not {wanted}; use read_safetensors or read_checkpoint"
        )
    # the file's bytes are never echoed: a wrong path (a symlink to a key file) must not
    # print what it holds
    return NotACheckpointError(
        f"{name!r} is not a checkpoint: its content matches neither torch.save's zip format "
        f"nor safetensors ({'text' if _looks_like_text(head) else 'binary'} data)"
    )


def _looks_like_text(head: bytes) -> bool:
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True
