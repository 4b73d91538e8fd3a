"""Tests of the checkpoint readers: torch.save zip checkpoints and safetensors without torch."""

from __future__ import annotations

import json
import os
import pickle
import pickletools
import struct
import sys
import zipfile
from collections import OrderedDict

import ml_dtypes
import numpy as np
import pytest

from conftest import load_json, tiny_path
from xsv_jax.loading import (
    CheckpointError,
    CheckpointNotFoundError,
    CorruptCheckpointError,
    LegacyTorchFormatError,
    NotACheckpointError,
    NotAStateDictError,
    UnsafeCheckpointError,
    read_checkpoint,
    read_pth,
    read_safetensors,
)
from xsv_jax.testing import pth_writer as pw
from xsv_jax.testing.pth_writer import write_state_dict_pth

# ----------------------------------------------------------------------------- helpers

_TRAP_CALLS: list = []


def _trap(*args):
    """A global that a malicious pickle would call; records the call."""
    _TRAP_CALLS.append(args)
    return {}


class _Evil:
    def __reduce__(self):
        return (_trap, ("pwned",))


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).view(np.uint8).tobytes()


def _assert_same(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for k, w in want.items():
        w = np.asarray(w)
        assert got[k].dtype == w.dtype, k
        assert got[k].shape == w.shape, k
        assert _bits(got[k]) == _bits(w), k


def _write_raw(path, obj, storages: dict, byteorder: bytes = b"little"):
    """A torch-layout archive whose data.pkl pickles ``obj`` (specs, _Reduce, ...)."""
    return pw.write_archive(path, pw.torch_records(pw.dumps(obj), storages, byteorder))


def _spec(key="0", type_name="FloatStorage", numel=6, offset=0, size=(2, 3), stride=(3, 1)):
    return pw.TensorSpec(pw.StorageSpec(key, type_name, numel), offset, size, stride)


def _data_offset(raw: bytes, info: zipfile.ZipInfo) -> int:
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len


# ----------------------------------------------------------------------------- the fixtures


def test_fixture_pth_and_safetensors_are_bit_identical():
    pth = read_pth(tiny_path("weights.pth"))
    st = read_safetensors(tiny_path("weights.safetensors"))
    assert len(pth) == load_json("summary.json")["n_state_dict_keys"]
    assert set(pth) == set(st)
    for k, v in pth.items():
        assert v.dtype == np.float32 and st[k].dtype == np.float32, k
        assert v.shape == st[k].shape, k
        assert _bits(v) == _bits(st[k]), k
        assert v.flags.c_contiguous and v.flags.writeable


def test_fixture_pth_preserves_module_order():
    path = tiny_path("weights.pth")
    keys = list(read_pth(path))
    with zipfile.ZipFile(path) as zf:
        raw = zf.read("weights/data.pkl")
    # where each key's BINUNICODE opcode sits in the raw pickle: strictly increasing
    pos = [raw.index(b"X" + struct.pack("<I", len(k.encode())) + k.encode()) for k in keys]
    assert pos == sorted(pos)
    assert keys[0] == "aggregator.camera_token"
    assert keys != sorted(keys)


def test_writer_matches_fixture_layout(tmp_path):
    src = tiny_path("weights.pth")
    sd = read_pth(src)
    out = write_state_dict_pth(sd, tmp_path / "weights.pth")
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(out) as b:
        assert a.namelist() == b.namelist()
        for name in a.namelist():
            if not name.endswith("serialization_id"):
                assert a.read(name) == b.read(name), name  # data.pkl included: byte for byte
        assert b.read("weights/.data/serialization_id").isdigit()
        raw = out.read_bytes()
        for info in b.infolist():
            assert info.compress_type == zipfile.ZIP_STORED
            assert _data_offset(raw, info) % 64 == 0, info.filename
    _assert_same(read_pth(out), sd)


# ----------------------------------------------------------------------------- malicious pickles


def _live(payload: bytes) -> None:
    """The payload really runs under a plain pickle.loads (so refusing it means something)."""
    _TRAP_CALLS.clear()
    pickle.loads(payload)
    assert _TRAP_CALLS
    _TRAP_CALLS.clear()


_TRAP_PAYLOADS = {
    "GLOBAL+REDUCE": lambda: pw.dumps({"w": pw.Reduce(__name__, "_trap", ("pwned",))}),
    "STACK_GLOBAL": lambda: pickle.dumps({"w": _Evil()}, protocol=4),
    "INST": lambda: b"(X\x05\0\0\0pwnedi" + __name__.encode() + b"\n_trap\n.",
    "beside a model": lambda: pickle.dumps({"model": {}, "args": _Evil()}, protocol=2),
}


@pytest.mark.parametrize("kind", list(_TRAP_PAYLOADS))
def test_malicious_global_is_refused_and_never_called(tmp_path, kind):
    payload = _TRAP_PAYLOADS[kind]()
    _live(payload)
    path = pw.write_archive(tmp_path / "evil.pth", pw.torch_records(payload, {}))
    with pytest.raises(UnsafeCheckpointError, match=rf"'{__name__}\._trap'.*refusing"):
        read_pth(path)
    assert _TRAP_CALLS == []


def test_os_system_is_refused_and_never_called(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "system", lambda cmd: calls.append(cmd))
    payload = pw.dumps({"w": pw.Reduce("os", "system", ("echo pwned",))})
    pickle.loads(payload)
    assert calls == ["echo pwned"]  # the payload is live
    calls.clear()
    path = pw.write_archive(tmp_path / "evil.pth", pw.torch_records(payload, {}))
    with pytest.raises(
        UnsafeCheckpointError,
        match=r"global 'os\.system', which a tensor "
        r"state_dict never needs",
    ):
        read_checkpoint(path)
    assert calls == []


def test_unknown_torch_global_is_refused(tmp_path):
    obj = {"w": pw.Reduce("torch._utils", "_rebuild_qtensor", ())}
    with pytest.raises(
        UnsafeCheckpointError,
        match=r"global 'torch\._utils\._rebuild_qtensor', "
        r"which a tensor state_dict never needs",
    ):
        read_pth(_write_raw(tmp_path / "q.pth", obj, {}))


# ----------------------------------------------------------------------------- not checkpoints


def test_truncated_zip(tmp_path):
    raw = tiny_path("weights.pth").read_bytes()
    path = tmp_path / "cut.pth"
    path.write_bytes(raw[: len(raw) // 2])
    for reader in (read_pth, read_checkpoint):
        with pytest.raises(CorruptCheckpointError, match="truncated or corrupt"):
            reader(path)


def test_corrupt_storage_bytes_fail_the_crc(tmp_path):
    path = write_state_dict_pth({"w": np.arange(64, dtype=np.float32)}, tmp_path / "c.pth")
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        raw[_data_offset(bytes(raw), zf.getinfo("c/data/0")) + 5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptCheckpointError, match="'c/data/0'.*CRC"):
        read_pth(path)


def test_random_bytes_are_not_a_checkpoint(tmp_path):
    path = tmp_path / "noise.pth"
    path.write_bytes(b"\x00" + np.random.default_rng(0).bytes(4095))
    for reader in (read_pth, read_checkpoint, read_safetensors):
        with pytest.raises(NotACheckpointError, match="not a checkpoint"):
            reader(path)


@pytest.mark.parametrize("protocol", [0, 2])
def test_legacy_torch_format(tmp_path, protocol):
    path = tmp_path / "old.pth"
    path.write_bytes(
        b"".join(pickle.dumps(x, protocol=protocol) for x in (0x1950A86A20F9469CFC6C, 1001, {"little_endian": True}))
    )
    for reader in (read_pth, read_checkpoint):
        with pytest.raises(LegacyTorchFormatError, match=r"legacy .*non-zip.*torch\.save"):
            reader(path)


def test_bare_pickle_and_empty_file(tmp_path):
    bare = tmp_path / "bare.pkl"
    bare.write_bytes(pickle.dumps({"w": [1.0, 2.0]}, protocol=2))
    with pytest.raises(NotACheckpointError, match="is a bare pickle, not a torch.save zip"):
        read_checkpoint(bare)
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    with pytest.raises(NotACheckpointError, match="empty.pth' is empty, not a checkpoint"):
        read_pth(empty)


def test_missing_path_and_directory(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="does not exist") as info:
        read_checkpoint(tmp_path / "nope.pth")
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, ValueError)
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(NotACheckpointError, match="directory.*model.safetensors"):
        read_checkpoint(tmp_path)


def test_zip_without_data_pkl(tmp_path):
    path = pw.write_archive(tmp_path / "nopkl.pth", [("byteorder", b"little"), ("data/0", b"\0" * 8)])
    with pytest.raises(NotACheckpointError, match=r"without an '<archive>/data\.pkl' record"):
        read_pth(path)


def test_missing_storage_record(tmp_path):
    obj = {"a": _spec("0"), "b": _spec("1")}
    path = _write_raw(tmp_path / "hole.pth", obj, {"0": np.zeros(6, np.float32)})
    with pytest.raises(CorruptCheckpointError, match="'hole/data/1' is missing"):
        read_pth(path)


def test_storage_record_of_wrong_size(tmp_path):
    path = _write_raw(tmp_path / "short.pth", {"a": _spec()}, {"0": np.zeros(5, np.float32)})
    with pytest.raises(CorruptCheckpointError, match="holds 20 bytes but its tensors need 24"):
        read_pth(path)


@pytest.mark.parametrize(
    "size,stride,offset,match",
    [
        ((2, 3), (3, 2), 0, "reaches element 7"),
        ((2, 3), (3, 1), 1, "reaches element 6"),
        ((7,), (1,), 0, "reaches element 6"),
        ((2, 3), (-3, 1), 0, r"stride \(-3, 1\) is not a tuple of at most 32 non-negative"),
        ((2, 3), (3,), 0, r"size \(2, 3\) and stride \(3,\) differ in rank"),
    ],
)
def test_corrupt_stride_or_offset_cannot_read_out_of_range(tmp_path, size, stride, offset, match):
    obj = {"a": _spec(size=size, stride=stride, offset=offset)}
    path = _write_raw(tmp_path / "bad.pth", obj, {"0": np.zeros(6, np.float32)})
    with pytest.raises(CorruptCheckpointError, match=match):
        read_pth(path)


def test_torchscript_archive_is_named(tmp_path):
    records = [("data.pkl", pw.dumps({})), ("constants.pkl", pw.dumps(())), ("code/__torch__.py", b"")]
    with pytest.raises(NotAStateDictError, match=r"a TorchScript archive \(torch\.jit\.save\)"):
        read_pth(pw.write_archive(tmp_path / "scripted.pt", records))


# ----------------------------------------------------------------------------- nesting


def test_state_dict_nested_under_model_or_state_dict(tmp_path):
    sd = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(3, np.float32)}
    opt = {"lr": 0.1, "state": {0: {"step": np.array(5.0)}}, "groups": [1, 2, None, True]}
    for key in ("model", "state_dict"):
        path = write_state_dict_pth({key: sd, "epoch": 3, "optimizer": opt}, tmp_path / f"{key}.pth")
        _assert_same(read_pth(path), sd)


def test_storages_outside_the_state_dict_are_never_read(tmp_path):
    obj = {"model": {"w": _spec("0")}, "optimizer": {"m": _spec("1")}}
    w = np.arange(6, dtype=np.float32)
    path = _write_raw(tmp_path / "lazy.pth", obj, {"0": w})  # data/1 absent
    _assert_same(read_pth(path), {"w": w.reshape(2, 3)})


def test_not_a_state_dict(tmp_path):
    path = write_state_dict_pth({"epoch": 3, "w": np.ones(2, np.float32)}, tmp_path / "x.pth")
    with pytest.raises(NotAStateDictError, match="'epoch' \\(int\\)"):
        read_pth(path)
    both = {"model": {"w": np.ones(1, np.float32)}, "state_dict": {"w": np.ones(1, np.float32)}}
    with pytest.raises(NotAStateDictError, match="has both 'model' and 'state_dict' entries"):
        read_pth(write_state_dict_pth(both, tmp_path / "both.pth"))
    with pytest.raises(NotAStateDictError, match="holds a list, not a state_dict"):
        read_pth(_write_raw(tmp_path / "list.pth", [_spec()], {"0": np.zeros(6, np.float32)}))


# ----------------------------------------------------------------------------- round trips


def test_dtypes_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    f = rng.standard_normal((3, 5)).astype(np.float32)
    sd = {
        "f32": f,
        "f16": f.astype(np.float16),
        "bf16": f.astype(ml_dtypes.bfloat16),
        "f64": f.astype(np.float64),
        "i64": np.arange(-4, 4, dtype=np.int64),
        "i32": np.arange(6, dtype=np.int32).reshape(2, 3),
        "i16": np.arange(3, dtype=np.int16),
        "i8": np.array([-128, 0, 127], np.int8),
        "u8": np.array([0, 255], np.uint8),
        "bool": np.array([True, False, True]),
        "c64": (f[0] + 1j * f[1]).astype(np.complex64),
        "scalar": np.array(7, np.int64),
        "empty": np.zeros((0, 4), np.float32),
    }
    path = write_state_dict_pth(sd, tmp_path / "dtypes.pth")
    got = read_pth(path)
    _assert_same(got, sd)
    assert got["bf16"].dtype == ml_dtypes.bfloat16
    with pytest.raises(TypeError, match="dtype uint16 has no torch storage type"):
        write_state_dict_pth({"u16": np.zeros(2, np.uint16)}, tmp_path / "u16.pth")


def test_module_state_dict_with_metadata_round_trips(tmp_path):
    # Module.state_dict() is an OrderedDict carrying a _metadata attribute (set by BUILD)
    sd = OrderedDict(w=np.ones((2, 2), np.float32), b=np.zeros(2, np.float32))
    sd._metadata = OrderedDict([("", {"version": 1}), ("head", {"version": 2})])
    path = write_state_dict_pth(sd, tmp_path / "module.pth")
    with zipfile.ZipFile(path) as zf:
        ops = [op.name for op, _, _ in pickletools.genops(zf.read("module/data.pkl"))]
    assert ops[-2:] == ["BUILD", "STOP"]
    _assert_same(read_pth(path), sd)


def test_emitter_writes_what_cpython_pickle_writes():
    shared = {"x": [1, 2]}
    meta = OrderedDict([("", {"version": 1}), ("head", {"version": 2})])
    meta._extra = "attr"
    obj = {
        "ints": [0, 255, 256, 65535, 65536, -1, -(2**31), 2**31, -(2**31) - 1, 2**100, -(2**100), -(2**63), 2**64],
        "scalars": (None, True, False, 1.5, -0.0, "héllo", "", "storage"),
        "tuples": [(), (1,), (1, 2), (1, 2, 3), (1, 2, 3, 4)],
        "batches": [list(range(1001)), list(range(1000)), [7], {i: i for i in range(1001)}],
        "shared": [shared, shared, shared["x"]],
        "odicts": [OrderedDict(), OrderedDict(a=1), meta],
        "one": {"k": "v"},
    }
    assert pw.dumps(obj) == pickle.dumps(obj, protocol=2)


def test_jax_arrays_are_written(tmp_path):
    import jax.numpy as jnp

    sd = {"j": jnp.arange(6, dtype=jnp.bfloat16).reshape(2, 3)}
    _assert_same(read_pth(write_state_dict_pth(sd, tmp_path / "j.pth")), {"j": np.asarray(sd["j"])})


def test_strided_and_offset_views_share_one_storage(tmp_path):
    base = np.arange(30, dtype=np.float32)
    grid = base.reshape(5, 6)
    fortran = np.asfortranarray(np.arange(12, dtype=ml_dtypes.bfloat16).reshape(3, 4))
    sd = {
        "base": base,
        "grid": grid,
        "transposed": grid.T,
        "slice": base[7:25:3],
        "block": grid[1:4, 2:5],
        "scalar_view": grid[4, 5, ...],  # a 0-d view
        "fortran": fortran,
        "f_view": fortran[:, 1:3],
        "tied_a": grid[0],
    }
    sd["tied_b"] = sd["tied_a"]
    path = write_state_dict_pth(sd, tmp_path / "views.pth")
    with zipfile.ZipFile(path) as zf:
        storages = [n for n in zf.namelist() if "/data/" in n]
        sizes = sorted(zf.getinfo(n).file_size for n in storages)
    assert sizes == [24, 120]  # one storage per buffer, written whole
    got = read_pth(path)
    _assert_same(got, {k: v.copy() for k, v in sd.items()})
    assert got["transposed"].flags.c_contiguous
    assert not np.shares_memory(got["tied_a"], got["tied_b"])


def test_hand_built_views_parameters_and_torch_size(tmp_path):
    storage = pw.StorageSpec("0", "HalfStorage", 12)
    values = np.arange(12, dtype=np.float16)
    hooks = pw.Reduce("collections", "OrderedDict", ())
    obj = {
        "t": pw.TensorSpec(storage, 1, (3, 2), (1, 4)),
        "param": pw.Reduce(
            "torch._utils", "_rebuild_parameter", (pw.TensorSpec(storage, 0, (2, 2), (6, 1)), True, hooks)
        ),
        "sized": pw.TensorSpec(storage, 2, pw.Reduce("torch", "Size", ((5,),)), (2,)),
        "typed": pw.Reduce(
            "torch._tensor",
            "_rebuild_from_type_v2",
            (
                pw.Global("torch._utils", "_rebuild_tensor_v2"),
                pw.Global("torch", "Tensor"),
                (storage, 3, (2,), (5,), False, hooks),
                {"extra": 1},
            ),
        ),
    }
    got = read_pth(_write_raw(tmp_path / "hand.pth", obj, {"0": values}))
    strided = np.lib.stride_tricks.as_strided
    _assert_same(
        got,
        {
            "t": strided(values[1:], (3, 2), (2, 8)).copy(),
            "param": values.reshape(2, 6)[:, :2].copy(),
            "sized": values[2:11:2].copy(),
            "typed": values[[3, 8]],
        },
    )


def test_big_endian_archive(tmp_path):
    values = np.arange(6, dtype=np.float32) - 2.5
    halves = values.astype(ml_dtypes.bfloat16)
    obj = {"f": _spec(), "h": _spec("1", "BFloat16Storage", 6, 0, (6,), (1,))}
    storages = {"0": values.astype(">f4").view(np.uint8), "1": halves.view(np.uint16).byteswap().view(np.uint8)}
    got = read_pth(_write_raw(tmp_path / "be.pth", obj, storages, byteorder=b"big"))
    _assert_same(got, {"f": values.reshape(2, 3), "h": halves})


def test_progress_bar(tmp_path, capsys, monkeypatch):
    path = write_state_dict_pth({"w": np.ones(1000, np.float32)}, tmp_path / "bar.pth")
    pytest.importorskip("tqdm")
    read_pth(path, progress=True)
    assert "bar.pth" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "tqdm", None)
    monkeypatch.setitem(sys.modules, "tqdm.auto", None)
    assert read_checkpoint(path, progress=True)["w"].shape == (1000,)
    assert capsys.readouterr().err == ""


# ----------------------------------------------------------------------------- safetensors


def _write_safetensors_by_hand(path, tensors: dict[str, tuple[str, np.ndarray]]):
    header, blobs, offset = {}, [], 0
    for name, (dtype, arr) in tensors.items():
        blob = _bits(arr)
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(blobs))
    return path


def test_safetensors_bf16_and_float8(tmp_path):
    f = np.linspace(-3, 3, 12, dtype=np.float32).reshape(3, 4)
    want = {"bf16": f.astype(ml_dtypes.bfloat16), "f8": f.astype(ml_dtypes.float8_e4m3fn), "f32": f}
    path = _write_safetensors_by_hand(
        tmp_path / "m.safetensors", {"bf16": ("BF16", want["bf16"]), "f8": ("F8_E4M3", want["f8"]), "f32": ("F32", f)}
    )
    got = read_safetensors(path)
    _assert_same({k: got[k] for k in want}, want)


def test_truncated_safetensors(tmp_path):
    raw = tiny_path("weights.safetensors").read_bytes()
    path = tmp_path / "cut.safetensors"
    path.write_bytes(raw[: len(raw) // 2])
    for reader in (read_safetensors, read_checkpoint):
        with pytest.raises(CorruptCheckpointError, match="truncated or corrupt"):
            reader(path)


def test_dispatch_by_content_not_extension(tmp_path):
    from safetensors.numpy import save_file

    sd = {"a": np.arange(4, dtype=np.float32), "b": np.ones((2, 2), np.float16)}
    pth_named_st = write_state_dict_pth(sd, tmp_path / "looks.safetensors")
    st_named_pth = tmp_path / "looks.pth"
    save_file(sd, str(st_named_pth))
    _assert_same(read_checkpoint(pth_named_st), sd)
    _assert_same(read_checkpoint(st_named_pth), sd)
    with pytest.raises(NotACheckpointError, match="is a safetensors file.*read_safetensors"):
        read_pth(st_named_pth)
    with pytest.raises(NotACheckpointError, match="zip checkpoint.*read_pth"):
        read_safetensors(pth_named_st)


def test_error_hierarchy():
    for cls in (
        CheckpointNotFoundError,
        NotACheckpointError,
        LegacyTorchFormatError,
        CorruptCheckpointError,
        UnsafeCheckpointError,
        NotAStateDictError,
    ):
        assert issubclass(cls, CheckpointError) and issubclass(cls, ValueError)
