"""The converted-parameters directory, and loading checkpoints into a model.

A converted directory holds ``params.safetensors`` (Flax leaves under their ``/``-joined
paths; the dense kernels' layout in its metadata, :data:`LAYOUT_KEY`), ``config.json`` (the
project's :class:`~xsv_jax.model.config.ModelConfig` schema) and ``report.json`` (what was loaded,
skipped, and the source's sha256). It is written to a hidden sibling directory
``.<name>.xsv-partial-<pid>-<random>`` and renamed into place at the end; a later conversion
removes such directories whose process is gone.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import pathlib
import re
import shutil
import tempfile
from collections.abc import Iterable
from typing import Optional, Union

import numpy as np

from xsv_jax.loading.errors import CorruptCheckpointError, NotACheckpointError, describe
from xsv_jax.loading.lazy import TensorInfo
from xsv_jax.loading.params import check_tree, flatten, state_dict_to_params, unflatten
from xsv_jax.loading.read import open_checkpoint
from xsv_jax.loading.safetensors_io import open_safetensors
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.heads import registry

__all__ = [
    "CONFIG_FILE",
    "HEADS",
    "LAYOUT",
    "LAYOUT_KEY",
    "PARAMS_FILE",
    "REPORT_FILE",
    "convert_checkpoint",
    "convert_state_dict",
    "load_params",
    "load_pretrained",
    "remove_stale_partials",
    "save_params",
    "sha256_of",
    "write_model_dir",
]

PathLike = Union[str, os.PathLike]
PARAMS_FILE = "params.safetensors"
CONFIG_FILE = "config.json"
REPORT_FILE = "report.json"
#: The heads a load may leave out (``skip=``), from :data:`xsv_jax.model.heads.registry.HEADS`.
HEADS = registry.skippable()
_PARTIAL = "xsv-partial"


#: The safetensors metadata key naming the layout of a params file's dense kernels, and the
#: layout this version writes (torch's ``[out, in]``; see :class:`xsv_jax.model.layers.Dense`). Files
#: written by xsv_jax 0.1 have no such key and hold them ``[in, out]``: :func:`load_params`
#: transposes those as it reads them, so older converted directories keep working.
LAYOUT_KEY = "xsv_jax.dense_kernel_layout"
LAYOUT = "out_in"
_LEGACY_LAYOUT = "in_out"


def _is_dense_kernel(path: tuple, ndim: int) -> bool:
    return path[-1] == "kernel" and ndim == 2


def save_params(params: dict, path: PathLike) -> None:
    """Writes a params tree to one ``.safetensors`` file (keys: ``/``-joined Flax paths), with
    the dense-kernel layout in its metadata (:data:`LAYOUT_KEY`)."""
    from safetensors.numpy import save_file

    flat = {"/".join(p): np.ascontiguousarray(np.asarray(v)) for p, v in flatten(params).items()}
    save_file(flat, str(path), metadata={LAYOUT_KEY: LAYOUT})


def _file_layout(lazy, path: PathLike) -> str:
    layout = lazy.metadata.get(LAYOUT_KEY, _LEGACY_LAYOUT)
    if layout not in (LAYOUT, _LEGACY_LAYOUT):
        raise CorruptCheckpointError(
            f"{str(path)!r} holds dense kernels in layout {describe(layout)}; "
            f"this xsv_jax reads {LAYOUT!r} and {_LEGACY_LAYOUT!r}"
        )
    return layout


def load_params(
    path: PathLike, expected: Optional[dict] = None, *, strict: bool = True, skip: Iterable[str] = ()
) -> dict:
    """Inverse of :func:`save_params` (numpy leaves).

    With ``expected`` (the model's params tree) every path and shape is checked before any
    tensor is read (see :func:`~xsv_jax.loading.params.check_tree`); top-level modules in
    ``skip`` are neither read nor checked. A file of xsv_jax 0.1 (dense kernels ``[in, out]``,
    see :data:`LAYOUT_KEY`) is checked against the transposed shapes and its dense kernels are
    transposed as they are read.
    """
    lazy = open_safetensors(path)
    legacy = _file_layout(lazy, path) == _LEGACY_LAYOUT
    skip = set(skip)
    kept = {tuple(k.split("/")): info for k, info in lazy.items() if k.split("/", 1)[0] not in skip}
    if legacy:
        kept = {
            p: (TensorInfo(info.shape[::-1], info.dtype) if _is_dense_kernel(p, info.ndim) else info)
            for p, info in kept.items()
        }
    if expected is not None:
        check_tree(unflatten(kept), expected, strict=strict)
        want = set(flatten(expected))
        kept = {p: info for p, info in kept.items() if p in want}
    arrays = lazy.load(["/".join(p) for p in kept])
    out = {}
    for key in list(arrays):  # leaf by leaf: a transposed leaf's source is freed
        p, value = tuple(key.split("/")), arrays.pop(key)
        out[p] = np.ascontiguousarray(value.T) if legacy and _is_dense_kernel(p, value.ndim) else value
    return unflatten(out)


def sha256_of(path: PathLike, chunk: int = 1 << 22) -> str:
    """The hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _without(config: ModelConfig, skip: Iterable[str]) -> ModelConfig:
    """``config`` with the skipped heads removed (the model then expects none of their params)."""
    skip = tuple(skip)
    bad = [s for s in skip if s not in HEADS]
    if bad:
        raise ValueError(f"cannot skip {bad}: only heads can be skipped, one of {HEADS}")
    return config.replace(**{s: None for s in skip}) if skip else config


def convert_state_dict(
    path: PathLike,
    config: Optional[ModelConfig] = None,
    *,
    strict: bool = True,
    skip: Iterable[str] = (),
    progress: bool = False,
) -> tuple[dict, ModelConfig, dict]:
    """Reads a ``.pth`` / ``.safetensors`` checkpoint and maps it onto ``config``'s params.

    The model is only built abstractly (``jax.eval_shape``), and every key and shape is
    checked before any tensor is read. Returns ``(numpy params, config, report)``; see
    :func:`~xsv_jax.loading.params.state_dict_to_params` for the report and the checks.
    """
    from xsv_jax.model.network import abstract_params

    config = _without(config or ModelConfig(), skip)
    lazy = open_checkpoint(path)
    if progress:
        lazy = lazy.with_progress()
    params, report = state_dict_to_params(lazy, abstract_params(config), skip=skip, strict=strict)
    report["source"] = str(path)
    return params, config, report


_MAX_PID = 1 << 22  # Linux's pid_max ceiling; a larger "pid" names no process of ours


def _pid_alive(pid: int) -> bool:
    if not 0 < pid <= _MAX_PID:
        return True  # not a pid a conversion could have had: keep what it names
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    except (OSError, OverflowError) as e:
        return getattr(e, "errno", None) != errno.ESRCH
    return True


def remove_stale_partials(out_dir: PathLike) -> list[pathlib.Path]:
    """Remove the partial directories of conversions into ``out_dir`` whose process is gone
    (killed by SIGKILL or a power cut). Returns the directories removed."""
    out_dir = pathlib.Path(out_dir)
    pattern = re.compile(re.escape(f".{out_dir.name}.{_PARTIAL}-") + r"(\d{1,10})-[^/]*")
    removed = []
    if not out_dir.parent.is_dir():
        return removed
    for d in out_dir.parent.iterdir():
        m = pattern.fullmatch(d.name)
        if m and d.is_dir() and not d.is_symlink() and not _pid_alive(int(m.group(1))):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


def convert_checkpoint(
    path: PathLike,
    out_dir: PathLike,
    config: Optional[ModelConfig] = None,
    *,
    strict: bool = True,
    skip: Iterable[str] = (),
    progress: bool = False,
) -> dict:
    """Converts a checkpoint into ``out_dir`` (params.safetensors, config.json, report.json).

    Everything is written to a hidden sibling directory first and moved into place at the
    end, so an error (or an exception raised by a signal handler) never leaves a partial
    ``out_dir``; partial directories left by killed conversions into ``out_dir`` are removed
    first. Returns the report.
    """
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"output directory {out_dir} exists and is not empty")
    params, config, report = convert_state_dict(path, config, strict=strict, skip=skip, progress=progress)
    report["sha256"] = sha256_of(path)
    summary = {
        k: report[k] for k in ("source", "sha256", "num_params", "skipped", "missing", "unexpected", "mismatched")
    }
    summary["num_keys_loaded"] = len(report["loaded"])
    write_model_dir(out_dir, params, config, {REPORT_FILE: json.dumps(summary, indent=1)})
    return report


def write_model_dir(out_dir: PathLike, params: dict, config: ModelConfig, extra_files: dict) -> None:
    """Writes a model directory: ``params.safetensors``, ``config.json`` and ``extra_files``
    (file name -> text), into a hidden sibling that is moved into place at the end (the
    module docstring), with the usual modes of new files (mkdtemp's are 0700). Partial
    directories of killed writers into ``out_dir`` are removed first; ``out_dir`` must be
    absent or an empty folder (the caller checks, for its own message)."""
    out_dir = pathlib.Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out_dir)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.{_PARTIAL}-{os.getpid()}-", dir=out_dir.parent))
    try:
        save_params(params, tmp / PARAMS_FILE)
        (tmp / CONFIG_FILE).write_text(config.to_json(), encoding="utf-8")
        for name, text in extra_files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        umask = os.umask(0)
        os.umask(umask)
        for path in (tmp, *tmp.iterdir()):
            os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~umask)
        if out_dir.exists():
            out_dir.rmdir()
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _directory_config(p: pathlib.Path) -> ModelConfig:
    """The converted directory's ``config.json``, validated, or the released architecture."""
    if not (p / CONFIG_FILE).exists():
        return ModelConfig()
    try:
        return ModelConfig.from_json_file(p / CONFIG_FILE)
    except FileNotFoundError:
        raise
    except (ValueError, TypeError) as e:
        raise CorruptCheckpointError(f"{str(p / CONFIG_FILE)!r} is not a valid model config: {e}") from None


def load_pretrained(
    path: PathLike,
    config: Optional[ModelConfig] = None,
    *,
    strict: bool = True,
    skip: Iterable[str] = (),
    mesh=None,
    matmul_dtype: Optional[str] = None,
) -> tuple[dict, ModelConfig]:
    """``params, config = load_pretrained(PATH)``.

    Args:
      path: a directory written by ``xsv-convert`` / :func:`convert_checkpoint`, a
        ``.pth`` / ``.safetensors`` checkpoint (converted in memory; no torch needed, nothing
        in the file is executed), or released weights by name: ``"lch01/StreamVGGT"``,
        ``"facebook/VGGT-1B"`` or any ``"hf:OWNER/NAME/FILE"``, downloaded with
        ``huggingface_hub`` and converted once into ``$XSV_CACHE`` (see
        :mod:`xsv_jax.loading.hub`).
      config: the architecture (default: the directory's ``config.json``, validated before
        anything is built, else the released StreamVGGT).
      strict: fail on any missing, unexpected or mis-shaped key (all reported together).
      skip: top-level modules to leave out, e.g. ``("track_head",)``: their keys are neither
        loaded nor reported missing, and they are removed from the returned config.
      mesh: place each leaf on this mesh as :data:`xsv_jax.parallel.sharding.PARAM_RULES` says, as it
        is loaded (the full params never sit on one device).
      matmul_dtype: ``"bfloat16"`` stores the dense layers' weights in bfloat16 (cast leaf by
        leaf as they are moved to the device; see :mod:`xsv_jax.model.precision`); None keeps float32.
    Returns:
      ``(params, config)`` with params as jax arrays. The memory the reading took beyond them
      is handed back to the OS (:func:`xsv_jax.stream.hostmem.release_host_memory`).
    """
    from xsv_jax.loading import hub
    from xsv_jax.model.network import abstract_params
    from xsv_jax.model.precision import check_matmul_dtype
    from xsv_jax.stream.hostmem import release_host_memory

    matmul_dtype = check_matmul_dtype(matmul_dtype)
    if hub.is_hub_spec(path):
        path = hub.load_from_hub(path, config, strict=strict)
    p = pathlib.Path(path)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    if p.is_dir():
        params_file = p / PARAMS_FILE
        if not params_file.exists():
            raise NotACheckpointError(
                f"{p} is a directory without {PARAMS_FILE}; convert a checkpoint with xsv-convert"
            )
        config = _without(config if config is not None else _directory_config(p), skip)
        params = load_params(params_file, abstract_params(config), strict=strict, skip=skip)
    else:
        params, config, _ = convert_state_dict(p, config, strict=strict, skip=skip)
    params = to_device(params, mesh, matmul_dtype=matmul_dtype)
    release_host_memory()  # the reader's freed buffers, kept by the C heap otherwise
    return params, config


def to_device(tree: dict, mesh=None, prefix: str = "", *, matmul_dtype: Optional[str] = None) -> dict:
    """Moves a nested dict of numpy leaves to jax arrays *in place*, leaf by leaf: each host
    array is released as soon as its device copy exists, so loading never holds two copies of
    the params (peak: the params plus one leaf). With ``mesh`` each leaf goes straight to its
    shards (:func:`xsv_jax.parallel.sharding.param_spec`). ``matmul_dtype`` casts the dense kernels on
    the way (:func:`xsv_jax.model.precision.cast_leaf`)."""
    import jax

    from xsv_jax.model.precision import cast_leaf
    from xsv_jax.parallel import sharding

    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            to_device(value, mesh, path, matmul_dtype=matmul_dtype)
            continue
        value = cast_leaf(tuple(path.split("/")), value, matmul_dtype)
        # device_put, not jnp.asarray: the latter keeps a second host copy of a contiguous
        # array while the source lives. The copy is asynchronous and holds the host leaf until
        # it is done: waiting for each keeps one leaf in flight, not the reader's lead of GBs.
        sharded = (
            None if mesh is None else jax.sharding.NamedSharding(mesh, sharding.param_spec(path, value.shape, mesh))
        )
        tree[key] = jax.device_put(value, sharded)
        tree[key].block_until_ready()
    return tree
