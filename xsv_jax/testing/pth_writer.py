"""Write ``torch.save``-format checkpoints without torch, and craft pickles, for tests.

The layout mirrors torch.save byte for byte (protocol-2 ``data.pkl`` with
``_rebuild_tensor_v2`` and ``('storage', torch.<T>Storage, key, 'cpu', numel)`` persistent
ids, 64-byte-aligned stored ``data/<key>`` records, ``byteorder``, ``version``).
:class:`Reduce` and :class:`Global` let a test put any call or global into a pickle, and
:func:`write_archive` / :func:`torch_records` wrap any ``data.pkl`` bytes into an archive.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import pathlib
import struct
import sys
import zipfile
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import numpy as np

from xsv_jax.loading.pth import STORAGE_DTYPES

__all__ = [
    "Global",
    "Reduce",
    "StorageSpec",
    "TensorSpec",
    "dumps",
    "ops",
    "torch_records",
    "write_archive",
    "write_state_dict_pth",
]

PathLike = str | os.PathLike
_STORAGE_NAMES: dict[np.dtype, str] = {dt: name for name, dt in STORAGE_DTYPES.items() if name != "UntypedStorage"}


@dataclasses.dataclass(frozen=True, slots=True)
class StorageSpec:
    """A storage to write: record ``data/<key>``, ``numel`` elements of ``torch.<type_name>``."""

    key: str
    type_name: str
    numel: int


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class TensorSpec:
    """A tensor to write as ``_rebuild_tensor_v2(storage, offset, size, stride, ...)``."""

    storage: StorageSpec
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


@dataclasses.dataclass(frozen=True, slots=True)
class Global:
    """A bare reference to ``module.name`` (GLOBAL opcode), for crafting pickles in tests."""

    module: str
    name: str


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Reduce:
    """``module.name(*args)`` as GLOBAL + args + REDUCE (lets tests craft any pickle)."""

    module: str
    name: str
    args: tuple


class _PickleEmitter:
    """Writes protocol-2 pickles opcode by opcode, as CPython's pickler lays them out.

    torch.save pickles with ``pickle.Pickler(protocol=2)``; its globals (``torch.FloatStorage``
    and so on) cannot be pickled by reference without torch installed, so the opcodes are
    emitted here directly, with the same memo numbering, batching and tuple opcodes, so that a
    state_dict pickles to exactly the bytes torch.save writes.
    """

    _BATCH = 1000  # pickle's BATCHSIZE for SETITEMS / APPENDS

    def __init__(self) -> None:
        self._out = io.BytesIO()
        self._memo: dict[Any, int] = {}
        self._next = 0
        self._out.write(b"\x80\x02")

    def getvalue(self) -> bytes:
        return self._out.getvalue() + b"."

    # memo ------------------------------------------------------------------
    def _put(self, key: Any = None) -> None:
        idx, self._next = self._next, self._next + 1
        if key is not None:
            self._memo[key] = idx
        self._out.write(b"q" + bytes([idx]) if idx < 256 else b"r" + struct.pack("<I", idx))

    def _get(self, key: Any) -> bool:
        idx = self._memo.get(key)
        if idx is None:
            return False
        self._out.write(b"h" + bytes([idx]) if idx < 256 else b"j" + struct.pack("<I", idx))
        return True

    # scalars ---------------------------------------------------------------
    def _int(self, n: int) -> None:
        if 0 <= n <= 0xFF:
            self._out.write(b"K" + bytes([n]))
        elif 0 <= n <= 0xFFFF:
            self._out.write(b"M" + struct.pack("<H", n))
        elif -(2**31) <= n < 2**31:
            self._out.write(b"J" + struct.pack("<i", n))
        else:
            data = _encode_long(n)
            head = b"\x8a" + bytes([len(data)]) if len(data) < 256 else (b"\x8b" + struct.pack("<i", len(data)))
            self._out.write(head + data)

    def _str(self, s: str, memo_key: Any = None) -> None:
        if memo_key is not None and self._get(memo_key):
            return
        data = s.encode("utf-8", "surrogatepass")
        self._out.write(b"X" + struct.pack("<I", len(data)) + data)
        self._put(memo_key)

    def _global(self, module: str, name: str) -> None:
        if not self._get(("global", module, name)):
            self._out.write(b"c" + f"{module}\n{name}\n".encode("ascii"))
            self._put(("global", module, name))

    # containers ------------------------------------------------------------
    def _tuple(self, items: tuple, key: Any = None) -> None:
        if not items:
            self._out.write(b")")  # the empty tuple is never memoized
            return
        if len(items) > 3:
            self._out.write(b"(")
        for item in items:
            self.save(item)
        # TUPLE, or TUPLE1 / TUPLE2 / TUPLE3 (0x85..0x87) for short tuples
        self._out.write(b"t" if len(items) > 3 else bytes([0x84 + len(items)]))
        self._put(key)

    def _batched(self, items: list, empty: bytes | None, one: bytes, many: bytes, key: Any = None) -> None:
        """EMPTY_LIST / EMPTY_DICT, then one APPEND / SETITEM for a single item, else
        MARK ... APPENDS / SETITEMS in batches of 1000 (as CPython's C pickler does)."""
        if empty is not None:
            self._out.write(empty)
            self._put(key)
        if len(items) == 1:
            for part in items[0]:
                self.save(part)
            self._out.write(one)
            return
        for start in range(0, len(items), self._BATCH):
            self._out.write(b"(")
            for item in items[start : start + self._BATCH]:
                for part in item:
                    self.save(part)
            self._out.write(many)

    def _empty_ordered_dict(self, key: Any = None) -> None:
        self._global("collections", "OrderedDict")
        self._out.write(b")R")
        self._put(key)

    def _ordered_dict(self, d: OrderedDict, key: Any) -> None:
        """As ``OrderedDict.__reduce__`` pickles: ``OrderedDict()``, SETITEMS, then BUILD with
        the instance attributes (a ``Module.state_dict()`` carries ``_metadata`` there)."""
        self._empty_ordered_dict(key)
        self._batched(list(d.items()), None, b"s", b"u")
        if vars(d):
            self.save(vars(d))
            self._out.write(b"b")

    def _tensor(self, t: TensorSpec, key: Any) -> None:
        """``_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())``."""
        self._global("torch._utils", "_rebuild_tensor_v2")
        self._out.write(b"(")
        for value in (t.storage, t.offset, t.size, t.stride, False):
            self.save(value)
        self._empty_ordered_dict()  # backward_hooks: a fresh OrderedDict per tensor
        self._out.write(b"t")
        self._put()
        self._out.write(b"R")
        self._put(key)

    def _persistent_id(self, s: StorageSpec) -> None:
        self._out.write(b"(")
        self._str("storage", ("str", "storage"))
        self._global("torch", s.type_name)
        self._str(s.key, ("storage key", s.key))
        self._str("cpu", ("str", "cpu"))
        self._int(s.numel)
        self._out.write(b"t")
        self._put()
        self._out.write(b"Q")

    def save(self, obj: Any) -> None:
        """Append ``obj``: a dict, list, tuple, scalar or one of the _*Spec / Global / Reduce.

        Like CPython's pickler, containers, strings and tensors are memoized by identity: the
        same object saved twice is written once and then fetched back (BINGET).
        """
        if obj is None or isinstance(obj, bool):
            self._out.write({None: b"N", True: b"\x88", False: b"\x89"}[obj])
        elif isinstance(obj, int):
            self._int(obj)
        elif isinstance(obj, float):
            self._out.write(b"G" + struct.pack(">d", obj))
        elif isinstance(obj, StorageSpec):
            self._persistent_id(obj)
        elif isinstance(obj, Global):
            self._global(obj.module, obj.name)
        elif not self._get(("id", id(obj))):
            self._save_new(obj, ("id", id(obj)))

    def _save_new(self, obj: Any, key: tuple) -> None:
        if isinstance(obj, str):
            self._str(obj, key)
        elif isinstance(obj, tuple):
            self._tuple(obj, key)
        elif isinstance(obj, list):
            self._batched([(v,) for v in obj], b"]", b"a", b"e", key)
        elif isinstance(obj, OrderedDict):
            self._ordered_dict(obj, key)
        elif isinstance(obj, dict):
            self._batched(list(obj.items()), b"}", b"s", b"u", key)
        elif isinstance(obj, TensorSpec):
            self._tensor(obj, key)
        elif isinstance(obj, Reduce):
            self._global(obj.module, obj.name)
            self.save(obj.args)
            self._out.write(b"R")
            self._put(key)
        else:
            raise TypeError(f"cannot pickle {type(obj).__name__} into a checkpoint")


def _encode_long(x: int) -> bytes:
    """Minimal little-endian two's complement, as pickle's LONG1 wants."""
    if x == 0:
        return b""
    data = x.to_bytes((x.bit_length() >> 3) + 1, "little", signed=True)
    if x < 0 and len(data) > 1 and data[-1] == 0xFF and data[-2] & 0x80:
        data = data[:-1]
    return data


def dumps(obj: Any) -> bytes:
    """The protocol-2 pickle of ``obj`` (as torch.save writes it)."""
    emitter = _PickleEmitter()
    emitter.save(obj)
    return emitter.getvalue()


def _contiguous_strides(shape: tuple[int, ...]) -> tuple[int, ...]:
    strides, acc = [], 1
    for n in reversed(shape):
        strides.append(acc)
        acc *= max(n, 1)
    return tuple(reversed(strides))


def _storage_of(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, int, tuple]:
    """(flat storage, buffer it belongs to or None, offset, stride), all in elements.

    An array inside a contiguous buffer of its dtype (the buffer itself, or a numpy view of
    it) becomes a view of that whole buffer, so arrays sharing one buffer share one storage,
    as torch views do. Anything else is copied into a storage of its own.
    """
    root = arr
    while isinstance(root.base, np.ndarray):
        root = root.base
    item = arr.itemsize
    if arr.size and root.dtype == arr.dtype and (root.flags.c_contiguous or root.flags.f_contiguous):
        delta = arr.__array_interface__["data"][0] - root.__array_interface__["data"][0]
        if delta >= 0 and delta % item == 0 and all(s >= 0 and s % item == 0 for s in arr.strides):
            stride = _contiguous_strides(arr.shape) if arr.flags.c_contiguous else tuple(s // item for s in arr.strides)
            return root.ravel(order="K"), root, delta // item, stride
    return np.ascontiguousarray(arr).reshape(-1), None, 0, _contiguous_strides(arr.shape)


def _little_endian(arr: np.ndarray) -> np.ndarray:
    big = arr.dtype.byteorder == ">" or (arr.dtype.byteorder == "=" and sys.byteorder == "big")
    return arr.astype(arr.dtype.newbyteorder("<")) if big else arr


class _Planner:
    """Turns nested mappings of arrays into TensorSpecs plus the storages they view."""

    def __init__(self) -> None:
        self.storages: dict[str, np.ndarray] = {}
        self._by_root: dict[int, StorageSpec] = {}
        self._by_value: dict[int, TensorSpec] = {}

    def plan(self, obj: Any) -> Any:
        if isinstance(obj, OrderedDict):  # keep the type and attributes such as _metadata
            planned = OrderedDict((self._key(k), self.plan(v)) for k, v in obj.items())
            planned.__dict__.update({k: self.plan(v) for k, v in vars(obj).items()})
            return planned
        if isinstance(obj, Mapping):
            return {self._key(k): self.plan(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return type(obj)(self.plan(v) for v in obj)
        if obj is None or isinstance(obj, (bool, int, float, str)):
            return obj
        spec = self._by_value.get(id(obj))
        if spec is None:
            spec = self._by_value[id(obj)] = self._tensor(obj)
        return spec

    @staticmethod
    def _key(k: Any) -> str | int:
        if not isinstance(k, (str, int)) or isinstance(k, bool):
            raise TypeError(f"state_dict keys must be str (or int), not {type(k).__name__}")
        return k

    def _tensor(self, value: Any) -> TensorSpec:
        arr = _little_endian(np.asarray(value))
        type_name = _STORAGE_NAMES.get(arr.dtype.newbyteorder("="))
        if type_name is None:
            raise TypeError(f"dtype {arr.dtype} has no torch storage type")
        flat, root, offset, stride = _storage_of(arr)
        storage = self._by_root.get(id(root)) if root is not None else None
        if storage is None:
            storage = StorageSpec(str(len(self.storages)), type_name, flat.size)
            self.storages[storage.key] = flat
            if root is not None:
                self._by_root[id(root)] = storage
        return TensorSpec(storage, offset, tuple(arr.shape), stride)


_ALIGNMENT = 64  # torch aligns every record's data to 64 bytes (.storage_alignment)


def _write_aligned_record(zf: zipfile.ZipFile, name: str, data: Any) -> None:
    """Append a stored (uncompressed) record whose data starts on a 64-byte boundary.

    Like torch's writer, the local header carries an ``FB`` extra field of ``Z`` padding.
    """
    view = memoryview(data).cast("B")
    info = zipfile.ZipInfo(name, date_time=(1980, 0, 0, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    info.file_size = view.nbytes
    zip64 = view.nbytes * 1.05 > zipfile.ZIP64_LIMIT  # zipfile's own rule for a zip64 extra
    start = zf.fp.tell() + 30 + len(name.encode("utf-8")) + 4 + (20 if zip64 else 0)
    pad = -start % _ALIGNMENT
    info.extra = b"FB" + struct.pack("<H", pad) + b"Z" * pad
    with zf.open(info, "w", force_zip64=zip64) as dst:
        dst.write(view)


def write_archive(path: PathLike, records: list[tuple[str, Any]], archive_name: str | None = None) -> pathlib.Path:
    """Write ``records`` (name, bytes-like) under ``<archive_name>/`` as torch's writer does."""
    p = pathlib.Path(os.fspath(path))
    archive_name = archive_name or p.stem or "archive"
    tmp = p.with_name(p.name + ".partial")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, data in records:
                _write_aligned_record(zf, f"{archive_name}/{name}", data)
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return p


def torch_records(pkl: bytes, storages: Mapping[str, Any], byteorder: bytes = b"little") -> list[tuple[str, Any]]:
    """The records of a torch.save archive, in the order torch writes them."""
    digest = hashlib.sha256(pkl).digest()
    serialization_id = str(int.from_bytes(digest[:16], "big")).zfill(40).encode()
    return (
        [("data.pkl", pkl), (".format_version", b"1"), (".storage_alignment", b"64"), ("byteorder", byteorder)]
        + [(f"data/{key}", data) for key, data in storages.items()]
        + [("version", b"3\n"), (".data/serialization_id", serialization_id)]
    )


def _as_bytes(flat: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(flat).reshape(-1).view(np.uint8)


def write_state_dict_pth(state_dict: Mapping[str, Any], path: PathLike) -> pathlib.Path:
    """Write ``state_dict`` as a checkpoint in torch.save's zip format, without torch.

    The layout mirrors torch.save (protocol-2 ``data.pkl`` with ``_rebuild_tensor_v2`` and
    ``('storage', torch.<T>Storage, key, 'cpu', numel)`` persistent ids, 64-byte-aligned
    stored ``data/<key>`` records, ``byteorder``, ``version``); a flat state_dict of
    contiguous arrays pickles to the very bytes torch.save writes for it.

    Args:
      state_dict: ``{name: array-like}`` (numpy, ml_dtypes bf16, jax arrays, ...). Nested
        mappings (e.g. ``{"model": sd, "epoch": 3}``), lists, tuples and plain Python scalars
        are written as such; every other value is converted with ``np.asarray``.
        numpy views of one buffer share one storage, with their offsets and strides, as
        torch views do (the whole buffer is written); the same object twice is stored once.
      path: the file to write; the archive folder inside is named after its stem.

    Returns:
      The path written. Raises TypeError for an unsupported dtype or key.
    """
    planner = _Planner()
    obj = planner.plan(state_dict)
    storages = {key: _as_bytes(flat) for key, flat in planner.storages.items()}
    return write_archive(path, torch_records(dumps(obj), storages))


class ops:
    """Single pickle opcodes as bytes, for building hostile ``data.pkl`` files opcode by
    opcode in tests (each helper pushes exactly one value, unless it says otherwise)."""

    PROTO2 = b"\x80\x02"
    STOP = b"."
    MARK = b"("
    EMPTY_DICT = b"}"
    EMPTY_LIST = b"]"
    EMPTY_TUPLE = b")"
    NONE = b"N"
    TRUE = b"\x88"
    FALSE = b"\x89"
    BUILD = b"b"
    REDUCE = b"R"
    SETITEM = b"s"
    SETITEMS = b"u"
    APPEND = b"a"
    APPENDS = b"e"
    TUPLE = b"t"
    BINPERSID = b"Q"

    @staticmethod
    def str(text: str) -> bytes:
        """BINUNICODE ``text``."""
        data = text.encode("utf-8", "surrogatepass")
        return b"X" + struct.pack("<I", len(data)) + data

    @staticmethod
    def int(n: int) -> bytes:
        """BININT for 32-bit values, LONG1 otherwise."""
        if -(2**31) <= n < 2**31:
            return b"J" + struct.pack("<i", n)
        data = _encode_long(n)
        return b"\x8a" + bytes([len(data)]) + data

    @staticmethod
    def float(x: float) -> bytes:
        """BINFLOAT ``x``."""
        return b"G" + struct.pack(">d", x)

    @staticmethod
    def tuple(*items: bytes) -> bytes:
        """MARK items TUPLE."""
        return b"(" + b"".join(items) + b"t"

    @staticmethod
    def glob(module: str, name: str) -> bytes:
        """GLOBAL ``module.name``."""
        return b"c" + f"{module}\n{name}\n".encode()

    @classmethod
    def ordered_dict(cls) -> bytes:
        """``OrderedDict()``, as torch.save pickles it before its SETITEMS and BUILD."""
        return cls.glob("collections", "OrderedDict") + b")R"

    @classmethod
    def storage(cls, key: str = "0", numel: int = 6, kind: str = "FloatStorage") -> bytes:
        """The persistent id ``('storage', torch.<kind>, key, 'cpu', numel)`` + BINPERSID."""
        return (
            cls.tuple(cls.str("storage"), cls.glob("torch", kind), cls.str(key), cls.str("cpu"), cls.int(numel)) + b"Q"
        )

    @classmethod
    def tensor(cls, size=(6,), stride=(1,), offset=0, key="0", numel=6, kind="FloatStorage") -> bytes:
        """``_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())``."""
        return (
            cls.glob("torch._utils", "_rebuild_tensor_v2")
            + cls.tuple(
                cls.storage(key, numel, kind),
                cls.int(offset),
                cls.tuple(*map(cls.int, size)),
                cls.tuple(*map(cls.int, stride)),
                cls.FALSE,
                cls.ordered_dict(),
            )
            + b"R"
        )

    @classmethod
    def state_dict(cls, **entries: bytes) -> bytes:
        """A whole protocol-2 pickle of ``{name: <the value's opcodes>}``."""
        return cls.PROTO2 + b"}(" + b"".join(cls.str(k) + v for k, v in entries.items()) + b"u."
