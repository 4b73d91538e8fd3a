"""Read safetensors files into numpy (``model.safetensors``, converted ``params.safetensors``).

The header (names, dtypes, shapes, offsets) is parsed and validated by the ``safetensors``
package when the file is opened; tensors are read only when asked for. Dtypes the package's
numpy API cannot hand over (float8) are read from the raw bytes with ml_dtypes.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import struct
from collections.abc import Mapping

import ml_dtypes
import numpy as np

from xsv_jax.loading.errors import CheckpointError, CheckpointLimitError, CorruptCheckpointError, describe
from xsv_jax.loading.files import PathLike, check_path, sniff, wrong_kind_error
from xsv_jax.loading.lazy import LazyStateDict, TensorInfo

__all__ = ["SAFETENSORS_DTYPES", "open_safetensors", "read_safetensors"]

#: The safetensors dtype names -> numpy dtypes.
SAFETENSORS_DTYPES: Mapping[str, np.dtype] = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype(np.int64),
    "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16),
    "I8": np.dtype(np.int8),
    "U64": np.dtype(np.uint64),
    "U32": np.dtype(np.uint32),
    "U16": np.dtype(np.uint16),
    "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
    "C64": np.dtype(np.complex64),
}


def _raw_header(p: pathlib.Path) -> tuple[dict, int]:
    """The parsed JSON header and the offset where the data section starts."""
    with open(p, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    return header, 8 + n


def _read_raw(p: pathlib.Path, header: dict, data_start: int, name: str) -> np.ndarray:
    """One tensor read straight from the file (dtypes the package's numpy API lacks)."""
    info = header[name]
    dtype = SAFETENSORS_DTYPES[info["dtype"]]
    shape = tuple(info["shape"])
    begin, end = info["data_offsets"]
    nbytes = math.prod(shape) * dtype.itemsize
    if end - begin != nbytes or data_start + end > p.stat().st_size:
        raise CorruptCheckpointError(f"tensor {describe(name)} has inconsistent offsets")
    buf = bytearray(nbytes)
    with open(p, "rb") as f:
        f.seek(data_start + begin)
        if f.readinto(buf) != nbytes:
            raise CorruptCheckpointError(f"tensor {describe(name)} is truncated")
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _wrap(p: pathlib.Path, e: BaseException) -> CheckpointError:
    if isinstance(e, CheckpointError):
        return type(e)(f"{str(p)!r}: {e}")
    if isinstance(e, MemoryError):
        return CheckpointLimitError(f"{str(p)!r}: reading it ran out of memory")
    return CorruptCheckpointError(
        f"{str(p)!r} is not a valid safetensors file ({type(e).__name__}: "
        f"{describe(str(e), 200)}); it is truncated or corrupt"
    )


def open_safetensors(path: PathLike) -> LazyStateDict:
    """Describe the tensors of a safetensors file without reading them.

    Returns:
      A :class:`~xsv_jax.loading.lazy.LazyStateDict` in the file's order, with the file's
      ``__metadata__`` as ``.metadata``; ``.load(keys)`` returns arrays (bf16 as
      ``ml_dtypes.bfloat16``).

    Raises:
      CheckpointNotFoundError, NotACheckpointError (not a safetensors file, or not a regular
      file), CorruptCheckpointError (truncated or malformed header or data; an unsupported
      dtype), CheckpointLimitError.
    """
    from safetensors import safe_open

    p = check_path(path)
    kind, head = sniff(p)
    if kind != "safetensors":
        raise wrong_kind_error(p, kind, head, "a safetensors file")
    try:
        infos: dict[str, TensorInfo] = {}
        with safe_open(os.fspath(p), framework="np") as f:
            metadata = f.metadata()
            for name in f.keys():
                sl = f.get_slice(name)
                dtype = SAFETENSORS_DTYPES.get(sl.get_dtype())
                if dtype is None:
                    raise CorruptCheckpointError(
                        f"tensor {describe(name)} has unsupported dtype {describe(sl.get_dtype())}"
                    )
                infos[name] = TensorInfo(tuple(int(n) for n in sl.get_shape()), dtype)
    except Exception as e:  # the file's bytes decide what fails: report, never trust
        raise _wrap(p, e) from None

    def load(keys: list[str], progress: bool) -> dict[str, np.ndarray]:
        from safetensors import SafetensorError

        out: dict[str, np.ndarray] = {}
        header = None
        try:
            with safe_open(os.fspath(p), framework="np") as f:
                for name in keys:
                    try:
                        arr = f.get_tensor(name)
                    except SafetensorError:
                        raise
                    except Exception:  # e.g. a float8 dtype the installed numpy API lacks
                        if header is None:
                            header = _raw_header(p)
                        arr = _read_raw(p, header[0], header[1], name)
                    if arr.shape != infos[name].shape or arr.dtype != infos[name].dtype:
                        raise CorruptCheckpointError(f"tensor {describe(name)} changed while it was read")
                    out[name] = arr
        except Exception as e:
            raise _wrap(p, e) from None
        return out

    return LazyStateDict(infos, load, metadata)


def read_safetensors(path: PathLike) -> dict[str, np.ndarray]:
    """Read a safetensors file into ``{name: array}`` (see :func:`open_safetensors`)."""
    return open_safetensors(path).load()
