"""A second pair of eyes on the pickle reader: every opcode that acts on an object, tried on
every kind of object the reader can create, plus the masquerades that fooled earlier rounds.

The hostile files are built opcode by opcode (``pth_writer.ops``). Each case must either load
a genuine state_dict or fail with a documented :class:`CheckpointError`; and in every case the
objects the machine made are of the reader's exact types, none carries an attribute the file
set, and the reader's own stand-ins are unchanged afterwards.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from convert.cli import main as convert_main
from xsv_jax.loading import (
    CheckpointError,
    CheckpointLimitError,
    CorruptCheckpointError,
    UnsafeCheckpointError,
    pth,
    read_pth,
)
from xsv_jax.loading.unpickler import MAX_DICT_ENTRIES, unpickle
from xsv_jax.testing import pth_writer as pw

o = pw.ops
_GOOD = o.tensor((2, 3), (3, 1))
_STANDINS = [v for v in pth._GLOBALS.values() if isinstance(v, types.FunctionType)]

#: every kind of object the reader can create, as the opcodes that push one
KINDS: dict[str, bytes] = {
    "none": o.NONE,
    "bool": o.TRUE,
    "int": o.int(7),
    "long": o.int(2**40),
    "float": o.float(1.5),
    "str": o.str("items"),
    "bytes": b"C\x03abc",
    "empty tuple": o.EMPTY_TUPLE,
    "tuple": o.tuple(o.int(1), o.str("x")),
    "list": o.EMPTY_LIST,
    "dict": o.EMPTY_DICT,
    "OrderedDict()": o.ordered_dict(),
    "tensor": o.tensor(),
    "parameter": (
        o.glob("torch._utils", "_rebuild_parameter") + o.tuple(o.tensor(), o.FALSE, o.ordered_dict()) + o.REDUCE
    ),
    "storage": o.storage(),
    "Size()": o.glob("torch", "Size") + o.tuple(o.tuple(o.int(2), o.int(3))) + o.REDUCE,
    "storage type": o.glob("torch", "FloatStorage"),
    "Tensor type": o.glob("torch", "Tensor"),
    "Parameter type": o.glob("torch.nn.parameter", "Parameter"),
    "OrderedDict type": o.glob("collections", "OrderedDict"),
    "rebuild function": o.glob("torch._utils", "_rebuild_tensor_v2"),
    "Size function": o.glob("torch", "Size"),
}

_MASQUERADE_STATE = (
    o.EMPTY_DICT
    + o.MARK
    + o.str("storage")
    + o.storage(numel=128)
    + o.str("offset")
    + o.int(0)
    + o.str("size")
    + o.tuple(o.int(128))
    + o.str("stride")
    + o.tuple(o.int(-1))
    + o.SETITEMS
)

#: every opcode that acts on the object on top of the stack (or takes it as an argument),
#: as a template around the object's opcodes ``{}``; each leaves one value on the stack
OPCODES: dict[str, bytes] = {
    "BUILD items": b"{}" + o.EMPTY_DICT + o.str("items") + o.glob("torch", "Size") + b"sb",
    "BUILD tensor attributes": b"{}" + _MASQUERADE_STATE + b"b",
    "BUILD _metadata": b"{}" + o.EMPTY_DICT + o.str("_metadata") + o.EMPTY_DICT + b"sb",
    "BUILD None": b"{}Nb",
    "BUILD slot state": b"{}" + o.tuple(o.NONE, o.EMPTY_DICT + o.str("offset") + o.int(1) + b"s") + b"b",
    "BUILD dunder": b"{}" + o.EMPTY_DICT + o.str("__class__") + o.int(1) + b"sb",
    "APPEND": b"{}" + o.str("v") + b"a",
    "APPENDS": b"{}(" + o.str("v") + b"e",
    "SETITEM": b"{}" + o.str("k") + o.str("v") + b"s",
    "SETITEM int key": b"{}" + o.int(3) + o.str("v") + b"s",
    "SETITEMS": b"{}(" + o.str("k") + o.str("v") + b"u",
    "SETITEM as key": o.EMPTY_DICT + b"{}" + o.str("v") + b"s",
    "DICT as key": b"({}" + o.str("v") + b"d",
    "REDUCE": b"{})R",
    "REDUCE with it": o.glob("torch", "Size") + o.tuple(b"{}") + b"R",
    "NEWOBJ": b"{})\x81",
    "NEWOBJ_EX": b"{})}\x92",
    "OBJ": b"({}o",
    "INST": b"({}itorch\nSize\n",
    "INST OrderedDict": b"({}icollections\nOrderedDict\n",
    "BINPERSID": b"{}Q",
    "STACK_GLOBAL": b"{}{}\x93",
    "MEMOIZE BINGET": b"{}\x940h\x00",
    "PUT GET": b"{}q\x050h\x05",
    "DUP POP": b"{}20",
    "LIST": b"({}l",
    "TUPLE1": b"{}\x85",
    "TUPLE3": b"{}{}{}\x87",
    "EMPTY_SET ADDITEMS": b"\x8f({}\x90",
    "FROZENSET": b"({}\x91",
    "POP_MARK": b"({}1N",
    "EXT1": b"{}0\x82\x01",
    "PERSID": b"{}0P0\n",
}


def _expr(template: bytes, kind: str) -> bytes:
    return template.replace(b"{}", KINDS[kind])


def _placements(expr: bytes) -> dict[str, bytes]:
    """The expression as the whole pickle, and as an entry next to a genuine tensor."""
    return {
        "top": o.PROTO2 + expr + o.STOP,
        "entry": o.state_dict(w=_GOOD, evil=expr),
        "model": o.PROTO2
        + o.EMPTY_DICT
        + o.str("model")
        + o.ordered_dict()
        + o.MARK
        + o.str("w")
        + _GOOD
        + o.str("evil")
        + expr
        + o.SETITEMS
        + o.SETITEM
        + o.STOP,
    }


_ALLOWED = (
    type(None),
    bool,
    int,
    float,
    str,
    bytes,
    tuple,
    list,
    dict,
    pth._StorageRef,
    pth._TensorRef,
    pth._StorageType,
    pth._TorchType,
    pth._OrderedDictType,
)


def assert_only_reader_objects(obj) -> None:
    """Every object reachable from ``obj`` is of an exact allowed type (or a stand-in
    function) and carries no attribute: what the reader's invariants promise."""
    seen: set[int] = set()
    todo = [obj]
    while todo:
        x = todo.pop()
        if id(x) in seen:
            continue
        seen.add(id(x))
        if any(x is f for f in _STANDINS) or any(x is d for d in pth.STORAGE_DTYPES.values()):
            continue  # the reader's own functions and dtype constants
        assert type(x) in _ALLOWED, f"the reader made a {type(x).__name__}"
        assert not hasattr(x, "__dict__"), f"a {type(x).__name__} with instance attributes"
        if type(x) in (tuple, list):
            todo.extend(x)
        elif type(x) is dict:
            todo.extend(dict.keys(x))
            todo.extend(dict.values(x))
        elif dataclasses.is_dataclass(x):
            todo.extend(getattr(x, f.name) for f in dataclasses.fields(x))


def _machine(pkl: bytes):
    return unpickle(
        pkl, find_class=pth._find_class, persistent_load=pth._Storages({}, "evil/", 1 << 40), call=pth._call
    )


def _archive(tmp_path, pkl: bytes, name: str = "evil.pth", numel: int = 128):
    storages = {"0": np.arange(numel, dtype=np.float32)}
    return pw.write_archive(tmp_path / name, pw.torch_records(pkl, storages), "evil")


def _check_load(path) -> None:
    """A documented error, or a genuine state_dict (the crafted tensor read as written)."""
    try:
        got = read_pth(path)
    except CheckpointError:
        return
    assert type(got) is dict
    for key, value in got.items():
        assert type(value) is np.ndarray, key
    np.testing.assert_array_equal(got["w"], np.arange(6, dtype=np.float32).reshape(2, 3))


@pytest.mark.parametrize("opcode", list(OPCODES))
def test_each_opcode_on_each_object_kind(tmp_path, opcode):
    before = [dict(vars(f)) for f in _STANDINS]
    for kind in KINDS:
        for where, pkl in _placements(_expr(OPCODES[opcode], kind)).items():
            try:
                obj = _machine(pkl)
            except CheckpointError:
                pass
            else:
                assert_only_reader_objects(obj)
            if where != "top":
                _check_load(_archive(tmp_path, pkl, f"{kind}-{where}.pth".replace(" ", "_")))
    assert [dict(vars(f)) for f in _STANDINS] == before
    assert all(f.__defaults__ == g for f, g in zip(_STANDINS, _DEFAULTS))


_DEFAULTS = [f.__defaults__ for f in _STANDINS]


def test_build_is_refused_on_everything_but_the_state_dict_case():
    for kind in KINDS:
        for state in (
            o.EMPTY_DICT + o.str("items") + o.glob("torch", "Size") + o.SETITEM,
            o.tuple(o.NONE, o.EMPTY_DICT),
            o.int(1),
        ):
            with pytest.raises(UnsafeCheckpointError, match="BUILD|state other than"):
                _machine(o.PROTO2 + KINDS[kind] + state + o.BUILD + o.STOP)
    metadata = o.EMPTY_DICT + o.str("_metadata") + o.ordered_dict() + o.SETITEM
    assert _machine(o.PROTO2 + o.ordered_dict() + metadata + o.BUILD + o.STOP) == {}
    for kind in set(KINDS) - {"OrderedDict()"}:
        with pytest.raises(UnsafeCheckpointError, match=r"sets state \(BUILD\) on a"):
            _machine(o.PROTO2 + KINDS[kind] + metadata + o.BUILD + o.STOP)


def _masquerade() -> bytes:
    """The masquerading payload: a state_dict OrderedDict whose BUILD hides ``items`` (so the
    tensor-dict check sees nothing), holding an OrderedDict whose BUILD gives it a storage,
    offset, size and a negative stride, to be taken for a tensor reading before its storage."""
    fake = o.ordered_dict() + _MASQUERADE_STATE + o.BUILD
    return (
        o.PROTO2
        + o.ordered_dict()
        + o.MARK
        + o.str("w")
        + fake
        + o.SETITEMS
        + o.EMPTY_DICT
        + o.str("items")
        + o.glob("torch", "Size")
        + o.SETITEM
        + o.BUILD
        + o.STOP
    )


def test_the_ordered_dict_masquerade_is_refused(tmp_path, capsys):
    path = _archive(tmp_path, _masquerade())
    with pytest.raises(
        UnsafeCheckpointError,
        match=r"sets OrderedDict state other than a state_dict's "
        r"\{'_metadata': dict\}.*nothing from the file was executed",
    ):
        read_pth(path)
    for strict in ([], ["--no-strict"]):
        assert convert_main([str(path), str(tmp_path / "out"), "--quiet", *strict]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("xsv-convert: error: ")
        assert "state other than" in err
        assert not (tmp_path / "out").exists()


def test_the_stream_cli_refuses_the_masquerade_in_one_line(tmp_path, capsys):
    from PIL import Image

    from xsv_jax.cli.stream import main as stream_main

    path = _archive(tmp_path, _masquerade())
    Image.new("RGB", (16, 12)).save(tmp_path / "frame.png")
    code = stream_main([str(tmp_path / "frame.png"), "--checkpoint", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip().count("\n") == 0 and "state other than" in err


def test_a_state_dict_can_never_be_a_dict_subclass_or_carry_attributes():
    # OrderedDict() gives a plain dict: no instance attributes, its methods its type's
    obj = _machine(o.PROTO2 + o.ordered_dict() + o.str("w") + o.tensor() + o.SETITEM + o.STOP)
    assert type(obj) is dict and not hasattr(obj, "__dict__")
    assert type(obj["w"]) is pth._TensorRef
    with pytest.raises(AttributeError):
        obj["w"].offset = 3  # frozen and slotted: nothing can be set on a record
    assert not hasattr(obj["w"], "__dict__") and not hasattr(obj["w"].storage, "__dict__")


@pytest.mark.parametrize(
    "size,stride,offset,numel,match",
    [
        ((128,), (-1,), 0, 128, "non-negative 64-bit ints"),
        ((4,), (2**62,), 0, 8, "reaches element"),
        ((2, 3), (0, 1), 0, 6, "stride 0 on dimension 0"),
        ((3,), (1,), -1, 6, "offset -1"),
        ((3,), (1,), 4, 6, "reaches element 6"),
        ((2, 2**61), (2**61, 1), 0, 8, "reaches element"),
    ],
)
def test_views_are_validated_from_immutable_ints(size, stride, offset, numel, match):
    with pytest.raises(CorruptCheckpointError, match=match):
        pth._tensor_ref(pth._StorageRef("0", np.dtype(np.float32), numel), offset, size, stride)
    ref = pth._TensorRef(
        pth._StorageRef("0", np.dtype(np.float32), numel), offset, size, stride
    )  # a record that skipped the first check
    with pytest.raises(CorruptCheckpointError):
        pth._materialize_view(np.zeros(numel, np.float32), ref)


def test_a_record_that_is_not_a_tensor_is_never_materialized():
    with pytest.raises(CorruptCheckpointError, match="a dict is taken for a tensor"):
        pth._materialize_view(np.zeros(4, np.float32), {"offset": 0})


# ----------------------------------------------------------------------------- CPU and counts


def _colliding_int_tuples(n: int) -> list[tuple[int, int]]:
    """``n`` (at most 3) distinct 2-tuples of 8-byte ints that share one hash: an int's hash
    is its value mod 2**61 - 1, and a tuple's hash depends only on its elements' hashes."""
    p = 2**61 - 1
    return [(k * p + 5, (n - k) * p + 9) for k in range(n)]


def test_colliding_dict_keys_are_refused_before_they_are_hashed(tmp_path):
    keys = _colliding_int_tuples(3)
    assert len({hash(k) for k in keys}) == 1 and len(set(keys)) == 3
    entries = b"".join(o.tuple(o.int(a), o.int(b)) + o.NONE for a, b in keys)
    pkl = o.PROTO2 + o.EMPTY_DICT + o.MARK + entries + o.SETITEMS + o.STOP
    with pytest.raises(CorruptCheckpointError, match="uses a tuple .* as a dict key; only strings"):
        read_pth(_archive(tmp_path, pkl))
    floats = o.PROTO2 + o.EMPTY_DICT + o.float(2.0**-1000) + o.NONE + o.SETITEM + o.STOP
    with pytest.raises(CorruptCheckpointError, match="uses a float"):
        read_pth(_archive(tmp_path, floats, "f.pth"))


def test_int_keys_that_share_a_hash_are_few(tmp_path):
    # 64-bit ints congruent mod 2**61 - 1 share a hash; at most 8 of them exist per value
    p = 2**61 - 1
    same = [5 + k * p for k in range(4)]  # and their negatives share -hash(5)
    assert len({hash(k) for k in same}) == 1 and len(same) <= 8
    pkl = o.PROTO2 + o.EMPTY_DICT + o.MARK + b"".join(o.int(k) + o.NONE for k in same) + o.SETITEMS + o.STOP
    assert sorted(_machine(pkl)) == sorted(same)


def test_a_dict_holds_a_bounded_number_of_entries(monkeypatch):
    import xsv_jax.loading.unpickler as up

    monkeypatch.setattr(up, "MAX_DICT_ENTRIES", 100)
    entries = b"".join(o.str(f"k{i}") + o.NONE for i in range(101))
    with pytest.raises(CheckpointLimitError, match="a dict of more than 100 entries"):
        _machine(o.PROTO2 + o.EMPTY_DICT + o.MARK + entries + o.SETITEMS + o.STOP)
    assert MAX_DICT_ENTRIES >= 100_000  # far above a state_dict's thousands of keys


def test_many_cheap_records_do_not_raise_the_pickle_cap(tmp_path):
    import zipfile

    # a deflated data.pkl of 3 MiB, next to 20 000 empty records of ~100 bytes each: a bound
    # per record would have let it through (1 MiB + 4 KiB a record)
    pkl = o.PROTO2 + b"N0" * (3 << 19) + o.EMPTY_DICT + o.STOP
    path = tmp_path / "records.pth"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("records/data.pkl", pkl)
        for i in range(20_000):
            zf.writestr(f"records/r{i}", b"")
    assert path.stat().st_size < 4 << 20
    with pytest.raises(
        CheckpointLimitError,
        match=r"data.pkl inflates to \d+ bytes; a file of "
        r"\d+ bytes may hold at most",
    ):
        read_pth(path)
    assert pth.pickle_cap(path.stat().st_size) < len(pkl)
    assert pth.pickle_cap(10**12) == pth.MAX_PICKLE_BYTES


def test_many_full_views_of_one_storage_are_refused(tmp_path):
    numel = 1 << 18  # 1 MiB of float32
    views = {f"v{i}": o.tensor((numel,), (1,), numel=numel) for i in range(40)}
    path = _archive(tmp_path, o.state_dict(**views), numel=numel)
    with pytest.raises(
        CheckpointLimitError,
        match=r"would return 41943040 bytes from 1048576 "
        r"bytes of storage",
    ):
        read_pth(path)
    tied = _archive(tmp_path, o.state_dict(a=views["v0"], b=views["v1"]), "tied.pth", numel)
    got = read_pth(tied)  # a weight tied to another: two full views are fine
    np.testing.assert_array_equal(got["a"], got["b"])


def _records_bomb(path):
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("records/data.pkl", o.PROTO2 + b"N0" * (3 << 19) + o.EMPTY_DICT + o.STOP)
        for i in range(2000):
            zf.writestr(f"records/r{i}", b"")
    return path


@pytest.mark.parametrize(
    "probe,match",
    [
        ("masquerade", "state other than"),
        ("colliding keys", "as a dict key; only strings"),
        ("negative stride", "non-negative 64-bit ints"),
        ("records", "data.pkl inflates to"),
    ],
)
def test_each_probe_ends_xsv_convert_in_one_line(tmp_path, capsys, probe, match):
    p = 2**61 - 1
    if probe == "records":
        path = _records_bomb(tmp_path / "records.pth")
    else:
        pkl = {
            "masquerade": _masquerade(),
            "colliding keys": o.PROTO2
            + o.EMPTY_DICT
            + o.MARK
            + b"".join(o.tuple(o.int(k * p + 5), o.int((3 - k) * p + 9)) + o.NONE for k in range(3))
            + o.SETITEMS
            + o.STOP,
            "negative stride": o.state_dict(w=o.tensor((128,), (-1,), numel=128)),
        }[probe]
        path = _archive(tmp_path, pkl)
    assert convert_main([str(path), str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("xsv-convert: error: ") and match in err
    assert not (tmp_path / "out").exists()
