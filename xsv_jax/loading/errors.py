"""The errors raised while loading a checkpoint, and bounded descriptions for their messages.

Every reader raises a :class:`CheckpointError` subclass (all of them are ``ValueError``\\ s);
nothing that a file can trigger escapes as another exception type.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "CheckpointError",
    "CheckpointLimitError",
    "CheckpointMismatchError",
    "CheckpointNotFoundError",
    "CorruptCheckpointError",
    "LegacyTorchFormatError",
    "NotACheckpointError",
    "NotAStateDictError",
    "UnsafeCheckpointError",
    "describe",
]


class CheckpointError(ValueError):
    """Base class of every error raised while reading a checkpoint."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint path does not exist."""


class NotACheckpointError(CheckpointError):
    """The path is not a checkpoint in any supported format (or not a regular file)."""


class LegacyTorchFormatError(CheckpointError):
    """The file uses PyTorch's legacy (pre-1.6, non-zip) serialization format."""


class CorruptCheckpointError(CheckpointError):
    """The file has a supported format but is truncated or internally inconsistent."""


class UnsafeCheckpointError(CheckpointError):
    """The pickle uses a global or an opcode that a tensor state_dict never needs."""


class NotAStateDictError(CheckpointError):
    """The checkpoint loads, but holds no dict of tensors (e.g. a TorchScript archive)."""


class CheckpointLimitError(CheckpointError):
    """The file exceeds a size bound of the reader, or reading it ran out of memory."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint does not fit the model: lists every missing, unexpected and mis-shaped key."""

    def __init__(self, missing=(), unexpected=(), mismatched=()):
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mismatched = list(mismatched)
        super().__init__(self.report())

    def report(self, limit: int = 20) -> str:
        """A summary line plus at most ``limit`` entries of each kind."""
        lines = [
            f"checkpoint does not match the model: {len(self.missing)} missing, "
            f"{len(self.unexpected)} unexpected, {len(self.mismatched)} mis-shaped keys"
        ]
        for title, items in (
            ("missing", self.missing),
            ("unexpected", self.unexpected),
            ("mis-shaped", self.mismatched),
        ):
            for item in items[:limit]:
                lines.append(f"  {title}: {describe(item, 300)}")
            if len(items) > limit:
                lines.append(f"  ... and {len(items) - limit} more {title}")
        return "\n".join(lines)


def describe(obj: Any, limit: int = 80) -> str:
    """A repr of ``obj`` of at most about ``limit`` characters, in time bounded by ``limit``.

    Unlike ``repr(obj)[:limit]`` it never walks more of a container than it prints, so a
    pickle's memo-shared, exponentially large tuples (or a huge integer) cost nothing.
    """
    out: list[str] = []
    budget = [max(limit, 8)]

    def emit(s: str) -> bool:
        if budget[0] <= 0:
            return False
        out.append(s[: budget[0]])
        budget[0] -= len(s)
        return budget[0] > 0

    def walk(x: Any, depth: int) -> None:
        # exact built-in types only (a subclass could override __repr__ or __iter__), and
        # their methods called through the type
        kind = type(x)
        if kind is bool or x is None or kind is float:
            emit(repr(x))
        elif kind is int:
            emit(repr(x) if x.bit_length() <= 64 else f"<int of {x.bit_length()} bits>")
        elif kind is str or kind is bytes:
            emit(repr(x[:limit]) + ("..." if len(x) > limit else ""))
        elif kind in (tuple, list, dict, set, frozenset):
            open_, close = {tuple: "()", list: "[]", dict: "{}"}.get(kind, "{}")
            if depth >= 3:
                emit(f"<{kind.__name__} of {len(x)}>")
                return
            emit(open_)
            items = dict.items(x) if kind is dict else x
            for i, item in enumerate(items):
                if i and not emit(", "):
                    return
                if budget[0] <= 0:
                    return
                if kind is dict:
                    walk(item[0], depth + 1)
                    emit(": ")
                    walk(item[1], depth + 1)
                else:
                    walk(item, depth + 1)
            emit(close)
        else:
            emit(f"<{kind.__name__}>")

    walk(obj, 0)
    text = "".join(out)
    return text if budget[0] > 0 else text + "..."
