"""Read ``torch.save`` zip checkpoints into numpy without importing torch.

The zip format torch.save has written since PyTorch 1.6 (``checkpoints.pth``, ``model.pt``)
holds ``<archive>/data.pkl`` (a pickle of the state_dict whose tensors refer to storages
through persistent ids), ``<archive>/data/<key>`` (raw storages), ``<archive>/byteorder``
and ``<archive>/version``.

``data.pkl`` is interpreted by :func:`xsv_jax.loading.unpickler.unpickle`, which resolves
only the globals a tensor state_dict needs (``torch._utils._rebuild_tensor_v2`` and friends,
the ``torch.*Storage`` type names, ``collections.OrderedDict``, ``torch.Size``) to local,
inert stand-ins; any other global or a code-reaching opcode fails the load with
:class:`UnsafeCheckpointError`, so nothing from the file is ever executed.

The objects the pickle can make are the machine's built-in values and containers plus the
stand-ins below, all frozen, slotted dataclasses of this module (no instance attributes, so
nothing can be set on them) and module functions; ``OrderedDict()`` gives a plain dict. Every
check on what the pickle built is ``type(x) is T``, dict methods are called through the type
(``dict.items(d)``), and a tensor view is validated from its immutable ints when it is made
and again against the bytes read, before numpy sees it.

Every size is bounded by bytes the archive holds, never by a count it declares: ``data.pkl``
by :func:`pickle_cap` (tied to the file's size), a storage's element count by its record's
size, a tensor's elements by its storage's, every record's bytes by the file's, and all the
arrays one load returns by :data:`MAX_VIEW_FACTOR` times the storage bytes it reads (plus
:data:`VIEW_SLACK_BYTES`). Tensors
are first described (:class:`~xsv_jax.loading.lazy.LazyStateDict`) and read only when asked
for, one storage at a time, each view re-checked against the bytes actually read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import pathlib
import re
import sys
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from typing import Any

import ml_dtypes
import numpy as np

from xsv_jax.loading.errors import (
    CheckpointError,
    CheckpointLimitError,
    CorruptCheckpointError,
    NotACheckpointError,
    NotAStateDictError,
    UnsafeCheckpointError,
    describe,
)
from xsv_jax.loading.files import PathLike, check_path, sniff, wrong_kind_error
from xsv_jax.loading.lazy import LazyStateDict, TensorInfo
from xsv_jax.loading.unpickler import unpickle

__all__ = [
    "MAX_PICKLE_BYTES",
    "MAX_RANK",
    "MAX_VIEW_FACTOR",
    "STORAGE_DTYPES",
    "VIEW_SLACK_BYTES",
    "open_pth",
    "pickle_cap",
    "read_pth",
]

#: ``torch.<Name>Storage`` -> element dtype (UntypedStorage holds bytes, loaded as uint8).
STORAGE_DTYPES: Mapping[str, np.dtype] = {
    "DoubleStorage": np.dtype(np.float64),
    "FloatStorage": np.dtype(np.float32),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "ComplexFloatStorage": np.dtype(np.complex64),
    "ComplexDoubleStorage": np.dtype(np.complex128),
    "UntypedStorage": np.dtype(np.uint8),
}

MAX_RANK = 32  # numpy's own limit is 64; no checkpoint tensor comes near either
#: The most bytes ``data.pkl`` may inflate to in any file (about 100 000 tensors). The pickle
#: machine's objects take up to ~70 bytes of memory per pickle byte (an empty list memoized
#: every 2 bytes), so this also bounds the memory of reading one to about 1 GiB.
MAX_PICKLE_BYTES = 16 << 20
#: The arrays one load returns hold at most this many times the bytes of the storages it
#: reads (2: a weight tied to another, both full views of one storage), plus
#: :data:`VIEW_SLACK_BYTES` (small tensors viewing one small storage in many ways).
MAX_VIEW_FACTOR = 2
VIEW_SLACK_BYTES = 16 << 20
_PICKLE_BASE = 1 << 20
_SMALL_RECORD = 64  # byteorder and the like
_MAX_EMPTY_ELEMENTS = 1 << 62  # an empty tensor's other dimensions, as numpy can hold them
_STORAGE_KEY = re.compile(r"[A-Za-z0-9_.-]{1,128}")
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, NotImplementedError, zlib.error)


def pickle_cap(file_size: int) -> int:
    """The most bytes ``data.pkl`` may inflate to in a file of ``file_size`` bytes.

    1 MiB (some 6 000 tensors) plus an eighth of the file's bytes, and never more than
    :data:`MAX_PICKLE_BYTES`. A state_dict pickle takes about 170 bytes per tensor, far less
    than its storages; the bound depends only on bytes the file holds, so neither a
    compressed ``data.pkl`` nor a central directory of many cheap records can raise it.
    """
    return min(MAX_PICKLE_BYTES, _PICKLE_BASE + max(file_size, 0) // 8)


# --------------------------------------------------------------------------- stand-ins


@dataclasses.dataclass(frozen=True, slots=True)
class _StorageType:
    """Inert stand-in for a ``torch.<Name>Storage`` class named in the pickle."""

    name: str
    dtype: np.dtype


@dataclasses.dataclass(frozen=True, slots=True)
class _StorageRef:
    """Record ``<archive>/data/<key>``: ``numel`` elements of ``dtype``."""

    key: str
    dtype: np.dtype
    numel: int

    @property
    def nbytes(self) -> int:
        return self.numel * self.dtype.itemsize


@dataclasses.dataclass(frozen=True, slots=True)
class _TensorRef:
    """A tensor still to be read: a strided view (in elements) of a storage."""

    storage: _StorageRef
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


@dataclasses.dataclass(frozen=True, slots=True)
class _TorchType:
    """Inert stand-in for ``torch.Tensor`` / ``torch.nn.Parameter`` (only used as a marker)."""

    name: str


def _is_int(x: Any) -> bool:
    return type(x) is int


def _int_tuple(value: Any, what: str) -> tuple[int, ...]:
    if (
        (type(value) is not tuple and type(value) is not list)
        or len(value) > MAX_RANK
        or not all(_is_int(v) and 0 <= v < 2**63 for v in value)
    ):
        raise CorruptCheckpointError(
            f"tensor {what} {describe(value, 100)} is not a tuple of at most {MAX_RANK} non-negative 64-bit ints"
        )
    return tuple(value)


def _check_view(
    numel: int, offset: int, size: tuple[int, ...], stride: tuple[int, ...], itemsize: int, where: str
) -> None:
    """Refuse a strided view that reads outside ``numel`` elements or copies more than them.

    Every number must be an exact non-negative ``int`` below 2**63 (so no negative stride
    can step before the storage, and none can overflow numpy's byte strides). A non-empty
    view must end inside the storage, hold no more elements than it, and have a non-zero
    stride on every dimension longer than 1 (so a stride-0 view cannot repeat a few bytes
    into gigabytes); an empty view may sit at the very end, with dimensions numpy can
    represent.
    """
    if not (
        _is_int(numel)
        and _is_int(offset)
        and _is_int(itemsize)
        and type(size) is tuple
        and type(stride) is tuple
        and len(size) == len(stride)
        and len(size) <= MAX_RANK
        and all(_is_int(v) and 0 <= v < 2**63 for v in (numel, offset, itemsize, *size, *stride))
    ):
        raise CorruptCheckpointError(
            f"tensor view of {where} is not made of non-negative 64-bit ints (offset "
            f"{describe(offset, 30)}, size {describe(size, 100)}, stride {describe(stride, 100)})"
        )
    count = math.prod(size)
    if count == 0:
        if offset > numel or math.prod(max(n, 1) for n in size) * itemsize > _MAX_EMPTY_ELEMENTS:
            raise CorruptCheckpointError(
                f"empty tensor of size {size} at offset {offset} does not fit {where}, which holds {numel} elements"
            )
        return
    zero = [i for i, (n, s) in enumerate(zip(size, stride)) if n > 1 and s == 0]
    if zero:
        raise CorruptCheckpointError(
            f"tensor of size {size} has stride 0 on dimension {zero[0]} of {where} (a view "
            f"repeating data is not accepted)"
        )
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= numel or (last + 1) * itemsize >= 2**63:
        raise CorruptCheckpointError(
            f"tensor of size {size}, stride {stride} and offset {offset} reaches element "
            f"{last} of {where}, which holds only {numel} elements"
        )
    if count > numel:
        raise CorruptCheckpointError(
            f"tensor of size {size} has {count} elements, more than the {numel} of {where} "
            f"it views (a zero stride repeating data is not accepted)"
        )


def _tensor_ref(storage: Any, offset: Any, size: Any, stride: Any) -> _TensorRef:
    if type(storage) is not _StorageRef:
        raise CorruptCheckpointError(f"tensor rebuilt from {type(storage).__name__}, not a storage")
    if not _is_int(offset) or not 0 <= offset < 2**63:
        raise CorruptCheckpointError(f"tensor storage offset {describe(offset, 50)} is not a non-negative 64-bit int")
    size, stride = _int_tuple(size, "size"), _int_tuple(stride, "stride")
    if len(size) != len(stride):
        raise CorruptCheckpointError(f"tensor size {size} and stride {stride} differ in rank")
    _check_view(storage.numel, offset, size, stride, storage.dtype.itemsize, f"storage {storage.key!r}")
    return _TensorRef(storage, offset, size, stride)


def _rebuild_tensor_v2(
    storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None
) -> _TensorRef:
    """Stand-in for ``torch._utils._rebuild_tensor_v2``."""
    return _tensor_ref(storage, storage_offset, size, stride)


def _rebuild_tensor(storage, storage_offset, size, stride) -> _TensorRef:
    """Stand-in for ``torch._utils._rebuild_tensor``."""
    return _tensor_ref(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None) -> _TensorRef:
    """Stand-in for ``torch._utils._rebuild_parameter``: the data tensor."""
    if type(data) is not _TensorRef:
        raise CorruptCheckpointError(f"parameter rebuilt from {type(data).__name__}, not a tensor")
    return data


def _rebuild_parameter_with_state(data, requires_grad=False, backward_hooks=None, state=None) -> _TensorRef:
    """Stand-in for ``torch._utils._rebuild_parameter_with_state``: the data tensor."""
    return _rebuild_parameter(data)


def _torch_size(sizes=()) -> tuple[int, ...]:
    """Stand-in for ``torch.Size``: a plain tuple of ints."""
    return _int_tuple(sizes, "size")


@dataclasses.dataclass(frozen=True, slots=True)
class _OrderedDictType:
    """Inert stand-in for ``collections.OrderedDict``: calling it with no arguments (through
    :func:`_call`) gives a plain dict."""


_ORDERED_DICT = _OrderedDictType()
_TENSOR_REBUILDERS = (_rebuild_tensor_v2, _rebuild_tensor)


def _rebuild_from_type_v2(func, new_type, args, state) -> _TensorRef:
    """Stand-in for ``torch._tensor._rebuild_from_type_v2`` (a tensor with Python state)."""
    if not any(func is f for f in _TENSOR_REBUILDERS) or type(new_type) is not _TorchType or type(args) is not tuple:
        raise CorruptCheckpointError("unexpected arguments to _rebuild_from_type_v2")
    return _call(func, args)


_GLOBALS: Mapping[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
    ("torch", "Tensor"): _TorchType("torch.Tensor"),
    ("torch.nn.parameter", "Parameter"): _TorchType("torch.nn.parameter.Parameter"),
    ("torch", "Size"): _torch_size,
    ("collections", "OrderedDict"): _ORDERED_DICT,
}
_CALLABLES = (
    _rebuild_tensor_v2,
    _rebuild_tensor,
    _rebuild_parameter,
    _rebuild_parameter_with_state,
    _rebuild_from_type_v2,
    _torch_size,
)


def _find_class(module: str, name: str) -> Any:
    found = _GLOBALS.get((module, name))
    if found is not None:
        return found
    if module == "torch" and name in STORAGE_DTYPES:
        return _StorageType(name, STORAGE_DTYPES[name])
    raise UnsafeCheckpointError(
        f"checkpoint refers to global {describe(f'{module}.{name}', 120)}, which a tensor "
        f"state_dict never needs; refusing to load (nothing from the file was executed)"
    )


def _call(func: Any, args: tuple) -> Any:
    """A call the pickle asks for: only the stand-ins, and ``OrderedDict()`` without items,
    which gives a plain (insertion-ordered) dict: no instance attributes can be set on it."""
    if func is _ORDERED_DICT:
        if args:
            raise CorruptCheckpointError(
                "OrderedDict is called with arguments; torch.save pickles it empty, then adds items"
            )
        return {}
    if not any(func is f for f in _CALLABLES):
        what = func.name if type(func) in (_StorageType, _TorchType) else type(func).__name__
        raise UnsafeCheckpointError(f"checkpoint calls {what}, which a tensor state_dict never calls; refusing to load")
    try:
        return func(*args)
    except TypeError:
        raise CorruptCheckpointError(f"{func.__name__} called with {len(args)} arguments of the wrong kind") from None


class _Storages:
    """``persistent_load`` for one archive: storage records, checked against the zip."""

    def __init__(self, records: Mapping[str, zipfile.ZipInfo], prefix: str, file_size: int):
        self.records = records
        self.prefix = prefix
        self.file_size = file_size
        self.known: dict[str, _StorageRef] = {}

    def __call__(self, pid: Any) -> _StorageRef:
        if not (type(pid) is tuple and len(pid) == 5 and type(pid[0]) is str and pid[0] == "storage"):
            raise CorruptCheckpointError(f"unexpected persistent id {describe(pid, 200)}")
        _, storage_type, key, _location, numel = pid
        if not (
            type(storage_type) is _StorageType
            and type(key) is str
            and _STORAGE_KEY.fullmatch(key)
            and _is_int(numel)
            and numel >= 0
        ):
            raise CorruptCheckpointError(f"malformed storage reference {describe(pid, 200)}")
        ref = _StorageRef(key, storage_type.dtype, numel)
        known = self.known.setdefault(key, ref)
        if known != ref:
            raise CorruptCheckpointError(f"storage {key!r} is declared twice, as {known} and as {ref}")
        info = self.records.get(f"{self.prefix}data/{key}")
        if info is not None:  # an absent record fails only if one of its tensors is read
            _check_storage_record(info, ref.nbytes, self.file_size)
        return known


# --------------------------------------------------------------------------- zip records


def _check_record(info: zipfile.ZipInfo, file_size: int) -> None:
    if info.flag_bits & 0x1:
        raise CorruptCheckpointError(f"record {info.filename!r} is encrypted; torch.save never encrypts")
    if info.header_offset + info.compress_size > file_size:
        raise CorruptCheckpointError(
            f"record {info.filename!r} claims {info.compress_size} bytes beyond the end of "
            f"the file (truncated or corrupt)"
        )


def _check_storage_record(info: zipfile.ZipInfo, nbytes: int, file_size: int) -> None:
    _check_record(info, file_size)
    if info.compress_type != zipfile.ZIP_STORED or info.compress_size != info.file_size:
        raise CorruptCheckpointError(
            f"storage record {info.filename!r} is compressed; torch.save stores storages "
            f"uncompressed, and a compressed one could inflate without bound"
        )
    if info.file_size != nbytes:
        raise CorruptCheckpointError(
            f"record {info.filename!r} holds {info.file_size} bytes but its tensors need {nbytes}"
        )


def _read(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    try:
        with zf.open(info) as f:
            data = f.read(info.file_size + 1)
    except _ZIP_ERRORS as e:
        raise CorruptCheckpointError(
            f"record {info.filename!r} cannot be read ({type(e).__name__}: "
            f"{describe(str(e), 200)}); the file is truncated or corrupt (an interrupted "
            f"download?)"
        ) from None
    if len(data) != info.file_size:
        raise CorruptCheckpointError(
            f"record {info.filename!r} holds {len(data)} bytes, not the {info.file_size} its header states"
        )
    return data


def _archive_prefix(zf: zipfile.ZipFile) -> str:
    """``'<archive>/'``: the folder holding data.pkl (the file's stem when torch wrote it)."""
    names = zf.namelist()
    pkls = [n for n in names if n.count("/") == 1 and n.endswith("/data.pkl")]
    if not pkls:
        raise NotACheckpointError(
            f"a zip archive without an '<archive>/data.pkl' record, so not a torch.save "
            f"checkpoint (first entries: {describe(names[:4], 200)})"
        )
    if len(pkls) > 1:
        raise CorruptCheckpointError(f"several data.pkl records: {describe(pkls, 200)}")
    prefix = pkls[0][: -len("data.pkl")]
    if prefix + "constants.pkl" in zf.NameToInfo or any(n.startswith(prefix + "code/") for n in names):
        raise NotAStateDictError(
            "a TorchScript archive (torch.jit.save), not a state_dict; save model.state_dict() with torch.save instead"
        )
    return prefix


def _read_byteorder(zf: zipfile.ZipFile, prefix: str, file_size: int) -> str:
    """``'little'`` or ``'big'``; archives from before the record existed are little-endian."""
    info = zf.NameToInfo.get(prefix + "byteorder")
    if info is None:
        return "little"
    _check_record(info, file_size)
    if info.file_size > _SMALL_RECORD:
        raise CorruptCheckpointError(f"record {info.filename!r} holds {info.file_size} bytes")
    value = _read(zf, info).decode("ascii", "replace").strip()
    if value not in ("little", "big"):
        raise CorruptCheckpointError(f"unknown byteorder {describe(value)}")
    return value


def _read_pickle(zf: zipfile.ZipFile, prefix: str, file_size: int) -> bytes:
    info = zf.NameToInfo[prefix + "data.pkl"]
    _check_record(info, file_size)
    cap = pickle_cap(file_size)
    if info.file_size > cap:
        raise CheckpointLimitError(
            f"data.pkl inflates to {info.file_size} bytes; a file of {file_size} bytes may hold at most {cap}"
        )
    return _read(zf, info)


# --------------------------------------------------------------------------- state_dict selection


def _is_tensor_dict(obj: Any) -> bool:
    # exact types only, and the dict's methods through its type: nothing the file built is
    # asked for an attribute
    return type(obj) is dict and all(type(k) is str and type(v) is _TensorRef for k, v in dict.items(obj))


def _select_state_dict(obj: Any) -> dict[str, _TensorRef]:
    """The dict of tensors: the top-level object, or its ``model`` / ``state_dict`` entry."""
    if type(obj) is not dict:
        raise NotAStateDictError(f"holds a {type(obj).__name__}, not a state_dict (a dict of tensors)")
    if _is_tensor_dict(obj):
        return obj
    nested = [k for k in ("model", "state_dict") if _is_tensor_dict(dict.get(obj, k))]
    if len(nested) == 1:
        return dict.__getitem__(obj, nested[0])
    if nested:
        raise NotAStateDictError(
            "has both 'model' and 'state_dict' entries holding tensors; extract the one you want and re-save it"
        )
    odd_values = [
        f"{describe(k, 60)} ({type(v).__name__})"
        for k, v in itertools.islice(((k, v) for k, v in dict.items(obj) if type(v) is not _TensorRef), 5)
    ]
    odd_keys = [
        f"{describe(k, 60)} ({type(k).__name__})"
        for k in itertools.islice((k for k in dict.keys(obj) if type(k) is not str), 5)
    ]
    problems = []
    if odd_values:
        problems.append(f"the values of {', '.join(odd_values)} are not tensors")
    if odd_keys:
        problems.append(f"the keys {', '.join(odd_keys)} are not strings")
    raise NotAStateDictError(
        f"is not a state_dict: {' and '.join(problems)}, and there is no 'model' or "
        f"'state_dict' entry holding a dict of tensors"
    )


# --------------------------------------------------------------------------- materialising


def _decode_storage(raw: bytes, dtype: np.dtype, byteorder: str) -> np.ndarray:
    """A 1-D read-only array of ``dtype`` over the raw storage bytes."""
    unit = dtype.itemsize // 2 if dtype.kind == "c" else dtype.itemsize
    if byteorder == sys.byteorder or unit == 1:
        return np.frombuffer(raw, dtype=dtype)
    return np.frombuffer(raw, dtype=np.dtype(f"u{unit}")).byteswap().view(dtype)


def _materialize_view(flat: np.ndarray, t: _TensorRef) -> np.ndarray:
    """A C-contiguous, writable copy of the view ``t`` of ``flat``, re-checked against it."""
    if type(t) is not _TensorRef:  # never a record the file could have shaped
        raise CorruptCheckpointError(f"a {type(t).__name__} is taken for a tensor")
    _check_view(flat.size, t.offset, t.size, t.stride, flat.itemsize, f"storage {t.storage.key!r} as read")
    if math.prod(t.size) == 0:
        return np.zeros(t.size, flat.dtype)
    # a size-1 dimension's stride is never used; zero keeps byte strides small
    strides = tuple(s * flat.itemsize if n > 1 else 0 for n, s in zip(t.size, t.stride))
    view = np.lib.stride_tricks.as_strided(flat[t.offset :], shape=t.size, strides=strides, writeable=False)
    return view.copy()


class _NullBar:
    def update(self, n: int) -> None:
        pass


@contextlib.contextmanager
def _progress_bar(total: int, desc: str, enabled: bool) -> Iterator[Any]:
    """A tqdm bar over ``total`` bytes when enabled and tqdm is importable; else a no-op."""
    if enabled:
        try:
            from tqdm.auto import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None:
            with tqdm(total=total, desc=desc, unit="B", unit_scale=True, unit_divisor=1024) as bar:
                yield bar
            return
    yield _NullBar()


def _materialize(
    zf: zipfile.ZipFile,
    prefix: str,
    refs: Mapping[str, _TensorRef],
    byteorder: str,
    file_size: int,
    desc: str,
    progress: bool,
) -> dict[str, np.ndarray]:
    """Read each needed storage once and copy out every tensor that views it."""
    by_storage: dict[str, list[str]] = {}
    for name, t in refs.items():
        by_storage.setdefault(t.storage.key, []).append(name)
    out: dict[str, Any] = dict.fromkeys(refs)
    total = sum(refs[names[0]].storage.nbytes for names in by_storage.values())
    returned = sum(math.prod(t.size) * t.storage.dtype.itemsize for t in refs.values())
    if returned > MAX_VIEW_FACTOR * total + VIEW_SLACK_BYTES:
        raise CheckpointLimitError(
            f"its tensors would return {returned} bytes from {total} bytes of storage; at "
            f"most {MAX_VIEW_FACTOR} times the storage bytes read (plus {VIEW_SLACK_BYTES}) "
            f"are accepted (many views of one storage)"
        )
    with _progress_bar(total, desc, progress) as bar:
        for key, names in by_storage.items():
            storage = refs[names[0]].storage
            info = zf.NameToInfo.get(f"{prefix}data/{key}")
            if info is None:
                raise CorruptCheckpointError(
                    f"record {prefix + 'data/' + key!r} is missing from the archive; the "
                    f"checkpoint is incomplete or corrupt"
                )
            _check_storage_record(info, storage.nbytes, file_size)
            flat = _decode_storage(_read(zf, info), storage.dtype, byteorder)
            for name in names:
                out[name] = _materialize_view(flat, refs[name])
            bar.update(storage.nbytes)
    return out


# --------------------------------------------------------------------------- entry points


@contextlib.contextmanager
def _reader_errors(source: pathlib.Path) -> Iterator[None]:
    """Every failure while reading ``source`` as a CheckpointError naming the file."""
    try:
        yield
    except CheckpointError as e:
        raise type(e)(f"{str(source)!r}: {e}") from None
    except MemoryError:
        raise CheckpointLimitError(f"{str(source)!r}: reading it ran out of memory") from None
    except _ZIP_ERRORS as e:
        raise CorruptCheckpointError(
            f"{str(source)!r}: the zip archive (torch.save format) cannot be read "
            f"({type(e).__name__}: {describe(str(e), 200)}); the file is truncated or corrupt "
            f"(an interrupted download?)"
        ) from None
    except Exception as e:  # arbitrary bytes from the file: report, never trust
        raise CorruptCheckpointError(
            f"{str(source)!r}: the checkpoint is truncated or corrupt ({type(e).__name__}: {describe(str(e), 200)})"
        ) from None


def open_pth(path: PathLike) -> LazyStateDict:
    """Describe the tensors of a ``torch.save`` zip checkpoint without reading them.

    Args:
      path: the ``.pth`` / ``.pt`` file (the zip format torch.save writes by default).

    Returns:
      A :class:`~xsv_jax.loading.lazy.LazyStateDict`: ``{name: TensorInfo}`` in the
      checkpoint's (module) order; ``.load(keys)`` reads arrays. A state_dict nested under a
      top-level ``"model"`` or ``"state_dict"`` key is returned when the top level is not one.

    Raises:
      CheckpointNotFoundError, NotACheckpointError, LegacyTorchFormatError,
      CorruptCheckpointError, UnsafeCheckpointError (a global or opcode a tensor state_dict
      never needs; nothing is executed), NotAStateDictError, CheckpointLimitError.
    """
    p = check_path(path)
    kind, head = sniff(p)
    if kind != "zip":
        raise wrong_kind_error(p, kind, head, "a torch.save zip checkpoint")
    with _reader_errors(p):
        file_size = p.stat().st_size
        with zipfile.ZipFile(p) as zf:
            prefix = _archive_prefix(zf)
            byteorder = _read_byteorder(zf, prefix, file_size)
            obj = unpickle(
                _read_pickle(zf, prefix, file_size),
                find_class=_find_class,
                persistent_load=_Storages(zf.NameToInfo, prefix, file_size),
                call=_call,
            )
            refs = dict(_select_state_dict(obj))
    infos = {k: TensorInfo(t.size, t.storage.dtype) for k, t in refs.items()}

    def load(keys: list[str], progress: bool) -> dict[str, np.ndarray]:
        with _reader_errors(p):
            size = p.stat().st_size
            with zipfile.ZipFile(p) as zf:
                return _materialize(zf, prefix, {k: refs[k] for k in keys}, byteorder, size, p.name, progress)

    return LazyStateDict(infos, load)


def read_pth(path: PathLike, *, progress: bool = False) -> dict[str, np.ndarray]:
    """Read a ``torch.save`` zip checkpoint holding a state_dict, without torch.

    Args:
      path: the ``.pth`` / ``.pt`` file.
      progress: show a progress bar over the storages (needs ``tqdm``; silent otherwise).

    Returns:
      ``{name: array}`` in the checkpoint's order. Each array is a fresh C-contiguous copy
      with the tensor's dtype (bf16 as ``ml_dtypes.bfloat16``), shape and values; strided
      and offset views of shared storages are honoured.

    Raises:
      The errors of :func:`open_pth`.
    """
    return open_pth(path).load(progress=progress)
