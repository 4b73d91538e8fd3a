"""Any supported checkpoint file, its format chosen from its content, not its extension."""

from __future__ import annotations

import numpy as np

from xsv_jax.loading.files import PathLike, check_path, sniff, wrong_kind_error
from xsv_jax.loading.lazy import LazyStateDict
from xsv_jax.loading.pth import open_pth
from xsv_jax.loading.safetensors_io import open_safetensors

__all__ = ["open_checkpoint", "read_checkpoint"]


def open_checkpoint(path: PathLike) -> LazyStateDict:
    """Describe the state_dict of a torch.save zip checkpoint or a safetensors file.

    The format is chosen from the file's content (zip magic ``PK``, safetensors header).
    Raises the :class:`~xsv_jax.loading.errors.CheckpointError` subclasses of
    :func:`~xsv_jax.loading.pth.open_pth`; a directory, a non-regular file, an empty file or
    unknown content gives :class:`~xsv_jax.loading.errors.NotACheckpointError`.
    """
    p = check_path(path)
    kind, head = sniff(p)
    if kind == "zip":
        return open_pth(p)
    if kind == "safetensors":
        return open_safetensors(p)
    raise wrong_kind_error(p, kind, head, "a checkpoint")


def read_checkpoint(path: PathLike, *, progress: bool = False) -> dict[str, np.ndarray]:
    """``{name: array}`` of a checkpoint (see :func:`open_checkpoint`); ``progress`` shows a
    bar while a torch checkpoint's storages are read (needs tqdm)."""
    return open_checkpoint(path).load(progress=progress)
