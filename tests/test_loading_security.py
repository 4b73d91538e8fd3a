"""Hostile checkpoints: hand-crafted pickles and archives that try to run code, read out of
bounds, change later loads or spend unbounded memory, and a fuzz test of both readers."""

from __future__ import annotations

import copyreg
import os
import struct
import subprocess
import sys
import textwrap
import threading
import zipfile

import numpy as np
import pytest

from xsv_jax.loading import (
    CheckpointLimitError,
    CheckpointMismatchError,
    CorruptCheckpointError,
    NotACheckpointError,
    NotAStateDictError,
    UnsafeCheckpointError,
    open_checkpoint,
    read_checkpoint,
    read_pth,
    read_safetensors,
    state_dict_to_params,
)
from xsv_jax.loading.pth import pickle_cap
from xsv_jax.loading.unpickler import unpickle
from xsv_jax.testing import pth_writer as pw

_CALLS: list = []


def _trap(*args):
    _CALLS.append(args)
    return {}


# ----------------------------------------------------------------------------- pickle bytes


def _s(text: str) -> bytes:
    data = text.encode()
    return b"X" + struct.pack("<I", len(data)) + data


def _i(n: int) -> bytes:
    if 0 <= n < 2**31:
        return b"J" + struct.pack("<i", n)
    data = n.to_bytes((n.bit_length() >> 3) + 1, "little", signed=True)
    return b"\x8a" + bytes([len(data)]) + data


def _t(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def _global(module: str, name: str) -> bytes:
    return b"c" + f"{module}\n{name}\n".encode()


def _storage(key: str = "0", numel: int = 6, kind: str = "FloatStorage") -> bytes:
    return _t(_s("storage"), _global("torch", kind), _s(key), _s("cpu"), _i(numel)) + b"Q"


def _tensor(size=(6,), stride=(1,), offset=0, key="0", numel=6) -> bytes:
    """``_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())``."""
    return (
        _global("torch._utils", "_rebuild_tensor_v2")
        + _t(
            _storage(key, numel),
            _i(offset),
            _t(*map(_i, size)),
            _t(*map(_i, stride)),
            b"\x89",
            _global("collections", "OrderedDict") + b")R",
        )
        + b"R"
    )


def _sd(**entries: bytes) -> bytes:
    """A protocol-2 pickle of ``{name: <value ops>}``."""
    return b"\x80\x02}(" + b"".join(_s(k) + v for k, v in entries.items()) + b"u."


def _archive(tmp_path, pkl: bytes, storages=None, name="evil.pth"):
    storages = {"0": np.arange(6, dtype=np.float32)} if storages is None else storages
    return pw.write_archive(tmp_path / name, pw.torch_records(pkl, storages))


def test_the_crafting_helpers_build_a_valid_checkpoint(tmp_path):
    got = read_pth(_archive(tmp_path, _sd(w=_tensor((2, 3), (3, 1)))))
    np.testing.assert_array_equal(got["w"], np.arange(6, dtype=np.float32).reshape(2, 3))


# ----------------------------------------------------------------------------- BUILD


def test_build_cannot_move_a_tensor_after_its_bounds_check(tmp_path):
    # a slots dataclass's __setstate__ takes the field values: (storage, offset, size, stride)
    shifted = _tensor((4,), (1,), 0) + _t(_storage(), _i(4), _t(_i(4)), _t(_i(1))) + b"b"
    with pytest.raises(UnsafeCheckpointError, match=r"sets state \(BUILD\) on a _TensorRef"):
        read_pth(_archive(tmp_path, _sd(w=shifted)))


def test_build_cannot_touch_the_allowed_functions(tmp_path):
    fn = _global("torch._utils", "_rebuild_tensor_v2")
    pkl = b"\x80\x02" + fn + b"}" + _s("tag") + _s("x") + b"sb0}."
    with pytest.raises(UnsafeCheckpointError, match=r"sets state \(BUILD\) on a function"):
        read_pth(_archive(tmp_path, pkl))
    slot = b"\x80\x02" + fn + _t(b"N", b"}" + _s("__defaults__") + _t(_i(1)) + b"s") + b"b0}."
    with pytest.raises(UnsafeCheckpointError, match=r"BUILD"):
        read_pth(_archive(tmp_path, slot, name="slot.pth"))


def test_a_file_cannot_change_the_objects_of_later_loads():
    def target(a=0):
        return a

    for state in (b"}" + _s("tag") + _i(1) + b"s", _t(b"N", b"}" + _s("__defaults__") + _t(_i(7)) + b"s")):
        pkl = b"\x80\x02cm\nf\n" + state + b"b."
        with pytest.raises(UnsafeCheckpointError, match="BUILD"):
            unpickle(pkl, find_class=lambda m, n: target, persistent_load=None, call=lambda f, a: f(*a))
    assert vars(target) == {} and target() == 0


def test_build_accepts_only_a_state_dicts_metadata(tmp_path):
    od = _global("collections", "OrderedDict") + b")R"
    ok = _sd(model=od + _s("w") + _tensor() + b"s" + b"}" + _s("_metadata") + b"}sb")
    assert list(read_pth(_archive(tmp_path, ok))) == ["w"]
    for i, state in enumerate(
        [b"}" + _s("__class__") + _i(1) + b"s", b"}" + _s("tag") + _i(1) + b"s", b"}" + _s("_metadata") + _i(1) + b"s"]
    ):
        bad = _sd(model=od + state + b"b")
        with pytest.raises(UnsafeCheckpointError, match="state other than a state_dict's"):
            read_pth(_archive(tmp_path, bad, name=f"state{i}.pth"))
    plain = _sd(model=b"}" + b"}" + _s("_metadata") + b"}sb")  # a dict the file made itself
    with pytest.raises(UnsafeCheckpointError, match=r"sets state \(BUILD\) on a dict"):
        read_pth(_archive(tmp_path, plain, name="plain.pth"))


# ----------------------------------------------------------------------------- EXT opcodes


def test_extension_codes_never_reach_the_copyreg_cache(tmp_path):
    code = 0x7FFF1234 % 0x7FFFFFFF or 1
    copyreg.add_extension(__name__, "_trap", code)
    try:
        payload = b"\x80\x02\x84" + struct.pack("<i", code) + _t(_s("pwned")) + b"R."
        _CALLS.clear()
        import pickle

        pickle.loads(payload)  # live, and now in copyreg's process-wide cache
        assert _CALLS
        _CALLS.clear()
        with pytest.raises(UnsafeCheckpointError, match="opcode EXT4"):
            read_pth(_archive(tmp_path, payload))
        assert _CALLS == []
    finally:
        copyreg.remove_extension(__name__, "_trap", code)


# ----------------------------------------------------------------------------- sizes


def test_a_compressed_pickle_may_not_inflate_past_the_cap(tmp_path):
    big = b"\x80\x02" + b"N0" * pickle_cap(1 << 20) + b"}."
    path = tmp_path / "bomb.pth"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("bomb/data.pkl", big)
        zf.writestr("bomb/byteorder", b"little")
    assert path.stat().st_size < len(big) // 100
    with pytest.raises(
        CheckpointLimitError,
        match=r"data.pkl inflates to \d+ bytes; a file "
        r"of \d+ bytes may hold at most",
    ):
        read_pth(path)


def test_a_zero_stride_view_cannot_copy_more_than_its_storage(tmp_path):
    path = _archive(tmp_path, _sd(w=_tensor((1000,), (0,), numel=1)), {"0": np.ones(1, np.float32)})
    with pytest.raises(CorruptCheckpointError, match="stride 0 on dimension 0"):
        read_pth(path)
    overlapping = _archive(
        tmp_path, _sd(w=_tensor((4, 4), (1, 1), numel=7)), {"0": np.ones(7, np.float32)}, name="o.pth"
    )
    with pytest.raises(CorruptCheckpointError, match="has 16 elements, more than the 7"):
        read_pth(overlapping)


def test_storage_size_is_bounded_by_its_record(tmp_path):
    path = _archive(tmp_path, _sd(w=_tensor((2,), (1,), numel=2**40)))
    with pytest.raises(CorruptCheckpointError, match="holds 24 bytes but its tensors need"):
        read_pth(path)


def test_keys_and_shapes_are_checked_before_any_tensor_is_read(tmp_path):
    # 'extra' and 'w' (mis-shaped) view a storage whose record is absent: reading it fails
    pkl = _sd(
        **{
            "w.weight": _tensor((2, 3), (3, 1)),
            "b.bias": _tensor((5,), (1,), 0, "1", 5),
            "extra.weight": _tensor((5,), (1,), 0, "1", 5),
        }
    )
    path = _archive(tmp_path, pkl)
    import jax

    expected = {
        "w": {"kernel": jax.ShapeDtypeStruct((2, 3), np.float32)},  # Linear: [out, in] kept
        "b": {"bias": jax.ShapeDtypeStruct((4,), np.float32)},
    }
    with pytest.raises(CheckpointMismatchError, match="0 missing, 1 unexpected, 1 mis-shaped"):
        state_dict_to_params(open_checkpoint(path), expected)
    params, report = state_dict_to_params(open_checkpoint(path), expected, strict=False)
    assert report["loaded"] == ["w.weight"] and params["w"]["kernel"].shape == (2, 3)
    with pytest.raises(CorruptCheckpointError, match=r"'evil/data/1' is missing"):
        read_pth(path)  # what reading every tensor first would have hit


def _shared_tuples(depth: int) -> bytes:
    """A tuple of 2**depth leaves in O(depth) bytes, through the memo."""
    ops = _t(_i(1)) + b"q\x000"
    for level in range(depth):
        ops += b"h" + bytes([level]) + b"h" + bytes([level]) + b"\x86q" + bytes([level + 1]) + b"0"
    return ops + b"h" + bytes([depth])


def test_memo_shared_tuples_are_neither_hashed_nor_printed(tmp_path):
    huge = _shared_tuples(64)
    with pytest.raises(CorruptCheckpointError, match="unexpected persistent id"):
        read_pth(_archive(tmp_path, b"\x80\x02" + huge + b"Q."))
    with pytest.raises(CorruptCheckpointError, match="as a dict key; only strings"):
        read_pth(_archive(tmp_path, b"\x80\x02}" + huge + b"Ns.", name="key.pth"))
    with pytest.raises(CorruptCheckpointError, match="is not a tuple of at most 32"):
        read_pth(_archive(tmp_path, _sd(w=_global("torch", "Size") + _t(huge) + b"R"), name="size.pth"))


@pytest.mark.parametrize(
    "pkl,error,match",
    [
        (_sd(w=_tensor((1,), (1,), 2**64)), CorruptCheckpointError, "integer of 9 bytes"),
        (b"\x80\x02\x8b\x04\0\0\0\xff\xff\xff\x7f.", UnsafeCheckpointError, "opcode LONG4"),
        (
            _sd(w=_tensor((0, 2**40, 2**40), (1, 1, 1))),
            CorruptCheckpointError,
            r"empty tensor of size \(0, 1099511627776, 1099511627776\)",
        ),
        (_sd(w=_tensor((1,) * 70, (1,) * 70)), CorruptCheckpointError, "at most 32"),
        (
            b"\x80\x02}(" + _s("w") + _tensor() + _i(3) + _tensor() + b"u.",
            NotAStateDictError,
            r"the keys 3 \(int\) are not strings",
        ),
        (
            b"\x80\x02}(" + _s("w") + _tensor() + b"G" + struct.pack(">d", 0.5) + _tensor() + b"u.",
            CorruptCheckpointError,
            r"uses a float 0.5 as a dict key; only strings",
        ),
        (b"\x80\x02" + _s("x" * 10**6) + b".", NotAStateDictError, "holds a str"),
        (b"\x80\x02" + _global("os" + "x" * 300, "system"), CorruptCheckpointError, "longer than 256 bytes"),
        (b"\x80\x02" + _global("builtins", "eval") + _t(_s("1")) + b"R.", UnsafeCheckpointError, "'builtins.eval'"),
        (b"\x80\x02" + _global("torch", "FloatStorage") + b")R.", UnsafeCheckpointError, "calls FloatStorage"),
        (
            b"\x80\x02" + _global("collections", "OrderedDict") + _t(b"]") + b"R.",
            CorruptCheckpointError,
            "called with arguments",
        ),
        (b"\x80\x02]" + _global("torch", "Size") + b"e.", CorruptCheckpointError, "closes a MARK it never opened"),
        (b"\x80\x02" + _global("torch", "Size") + b"(Ne.", CorruptCheckpointError, "applies APPENDS to a function"),
    ],
)
def test_hostile_pickles_give_documented_errors(tmp_path, pkl, error, match):
    with pytest.raises(error, match=match):
        read_pth(_archive(tmp_path, pkl))


# ----------------------------------------------------------------------------- archives


def _set_flag(raw: bytearray, name: bytes, bit: int) -> None:
    """Set a general-purpose flag bit of ``name`` in its local and central headers."""
    for sig, flag_at, name_at in ((b"PK\x03\x04", 6, 30), (b"PK\x01\x02", 8, 46)):
        start = 0
        while (start := raw.find(sig, start)) >= 0:
            if raw[start + name_at : start + name_at + len(name)] == name:
                raw[start + flag_at] |= bit
            start += 4


def test_encrypted_records_are_reported(tmp_path):
    path = pw.write_state_dict_pth({"w": np.ones(3, np.float32)}, tmp_path / "enc.pth")
    raw = bytearray(path.read_bytes())
    _set_flag(raw, b"enc/data.pkl", 0x1)
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptCheckpointError, match="'enc/data.pkl' is encrypted"):
        read_pth(path)


def test_compressed_storage_records_are_refused(tmp_path):
    path = tmp_path / "z.pth"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("z/data.pkl", _sd(w=_tensor()))
        zf.writestr("z/data/0", np.zeros(6, np.float32).tobytes())
    with pytest.raises(CorruptCheckpointError, match="'z/data/0' is compressed"):
        read_pth(path)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "weights.pth"
    os.mkfifo(fifo)

    def unblock():  # a reader that opens the FIFO would otherwise wait for a writer forever
        with open(fifo, "wb"):
            pass

    writer = threading.Thread(target=unblock, daemon=True)
    writer.start()
    try:
        for reader in (read_pth, read_checkpoint, read_safetensors, open_checkpoint):
            with pytest.raises(NotACheckpointError, match="is not a regular file"):
                reader(fifo)
    finally:
        if writer.is_alive():
            with open(fifo, "rb"):
                pass
        writer.join(5)


# ----------------------------------------------------------------------------- fuzzing

_FUZZ = textwrap.dedent("""
    import resource, struct, sys, zipfile
    from collections import OrderedDict
    import numpy as np, ml_dtypes
    from safetensors.numpy import save_file
    from xsv_jax.loading import CheckpointError, read_pth, read_safetensors
    from xsv_jax.testing import pth_writer as pw

    tmp = sys.argv[1]
    base = np.arange(30, dtype=np.float32)
    sd = OrderedDict(w=base.reshape(5, 6), t=base.reshape(5, 6).T, s=base[3:20:4],
                     h=np.ones((2, 3), ml_dtypes.bfloat16), i=np.arange(4, dtype=np.int64))
    sd._metadata = OrderedDict([("", {"version": 1})])
    good = pw.write_state_dict_pth(sd, tmp + "/good.pth")
    with zipfile.ZipFile(good) as zf:
        pkl = zf.read("good/data.pkl")
        records = [(i.filename.split("/", 1)[1], zf.read(i)) for i in zf.infolist()]
    raw_pth = good.read_bytes()
    save_file({"a": np.arange(12, dtype=np.float32).reshape(3, 4),
               "b": np.ones(5, np.float16)}, tmp + "/good.safetensors")
    raw_st = open(tmp + "/good.safetensors", "rb").read()

    vm = int(next(l.split()[1] for l in open("/proc/self/status") if l.startswith("VmSize")))
    limit = vm * 1024 + (1 << 30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    rng = np.random.default_rng(1234)

    def mutate(data):
        data = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            kind, at = int(rng.integers(0, 5)), int(rng.integers(0, len(data)))
            if kind == 0:
                data[at] = int(rng.integers(0, 256))
            elif kind == 1:
                data[at:at + int(rng.integers(1, 16))] = b""
            elif kind == 2:
                data[at:at] = rng.bytes(int(rng.integers(1, 8)))
            elif kind == 3:
                n = int(rng.integers(1, 64))
                data[at:at] = data[at:at + n] * int(rng.integers(1, 4))
            else:
                data[at:at + 8] = struct.pack("<q", int(rng.choice([0, 1, -1, 2**31, 2**62,
                                                                   -(2**63)])))
        return bytes(data)

    bad, loaded = [], 0
    for n in range(int(sys.argv[2])):
        which = n % 4
        path = tmp + ("/f.safetensors" if which == 3 else "/f.pth")
        if which in (0, 1):
            pw.write_archive(path, [(name, mutate(pkl) if name == "data.pkl" else data)
                                    for name, data in records], "f")
        else:
            open(path, "wb").write(mutate(raw_pth if which == 2 else raw_st))
        try:
            (read_safetensors if which == 3 else read_pth)(path)
            loaded += 1
        except CheckpointError:
            pass
        except BaseException as e:
            bad.append(f"case {n}: {type(e).__name__}: {str(e)[:200]}")
    print(f"loaded {loaded}; undocumented {len(bad)}")
    print("\\n".join(bad[:20]))
    sys.exit(1 if bad else 0)
""")


def test_fuzzed_checkpoints_load_or_raise_documented_errors(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    proc = subprocess.run(
        [sys.executable, "-c", _FUZZ, str(tmp_path), "2000"], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert "undocumented 0" in proc.stdout
