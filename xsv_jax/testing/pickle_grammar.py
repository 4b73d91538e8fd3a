"""Grammar-based generation of hostile ``data.pkl`` programs, and the reader's oracle, for
structure-aware fuzzing.

:func:`generate` builds a pickle opcode by opcode from a stream of choices: values of every
kind the reader can create (scalars, containers, ``OrderedDict()``, storages, tensors, the
allowed globals and some forbidden ones), combined by the opcodes that act on objects
(BUILD, SETITEM(S), APPEND(S), REDUCE, NEWOBJ, BINPERSID, memo and stack opcodes), with an
occasional raw opcode byte. The choices come from a ``choose(n) -> int in [0, n)`` callable,
so Hypothesis (``data.draw``) and atheris (``FuzzedDataProvider``) drive the same grammar.

:func:`check` runs the reader's pickle machine on one program and raises ``AssertionError``
if an invariant of ``docs/security.md`` breaks: an exception that is not a documented
``CheckpointError``, an object of a type the reader does not create or carrying instance
attributes, a stand-in of the reader given attributes (refused loads included), or a
state_dict value that is not a genuine, in-bounds tensor record. It reports every breach of
one program at once, so a value taken for a tensor is named even after a wrong-type object.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable

import numpy as np

from xsv_jax.loading import pth
from xsv_jax.loading.errors import CheckpointError
from xsv_jax.loading.unpickler import unpickle
from xsv_jax.testing.pth_writer import ops as o

__all__ = ["Choose", "check", "generate", "reader_objects_ok", "standins_unchanged"]

Choose = Callable[[int], int]

_NAMES = [
    "items",
    "storage",
    "offset",
    "size",
    "stride",
    "_metadata",
    "model",
    "state_dict",
    "w",
    "get",
    "keys",
    "__class__",
    "__dict__",
    "dtype",
    "numel",
    "key",
    "",
]
_GLOBALS = [
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_tensor"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch._tensor", "_rebuild_from_type_v2"),
    ("torch", "FloatStorage"),
    ("torch", "LongStorage"),
    ("torch", "Tensor"),
    ("torch", "Size"),
    ("collections", "OrderedDict"),
    ("builtins", "getattr"),
    ("os", "system"),
    ("torch.nn.parameter", "Parameter"),
]
_INTS = [0, 1, 2, 3, 6, -1, -6, 127, 2**31 - 1, 2**40, -(2**62), 2**62, 2**63 - 1]
_RAW = [
    b"b",
    b"s",
    b"u",
    b"a",
    b"e",
    b"R",
    b"\x81",
    b"Q",
    b"0",
    b"2",
    b"1",
    b"(",
    b"t",
    b"\x85",
    b"\x86",
    b"\x87",
    b")",
    b"}",
    b"]",
    b"\x94",
    b"h\x00",
    b"\x93",
    b"o",
    b"d",
    b"l",
    b"\x8f",
    b"\x90",
    b"\x91",
    b"\x82\x01",
    b"\x8b\x01\x00\x00\x00\x01",
]
_MAX_DEPTH = 4


def _pick(choose: Choose, items: list):
    return items[choose(len(items))]


def _scalar(choose: Choose) -> bytes:
    kind = choose(6)
    if kind == 0:
        return _pick(choose, [o.NONE, o.TRUE, o.FALSE])
    if kind == 1:
        return o.int(_pick(choose, _INTS))
    if kind == 2:
        return o.float(_pick(choose, [0.0, 1.5, -2.0, 2.0**-1000, float("nan")]))
    if kind == 3:
        return b"C\x02ab"
    return o.str(_pick(choose, _NAMES))


def _storage(choose: Choose) -> bytes:
    numel = _pick(choose, [6, 6, 0, 1, 12, 2**40])
    kind = _pick(choose, ["FloatStorage", "LongStorage", "FloatStorage"])
    key = _pick(choose, ["0", "0", "1", "../x"])
    return o.storage(key, numel, kind)


def _int_tuple(choose: Choose) -> bytes:
    n = choose(4)
    return o.tuple(*(o.int(_pick(choose, [1, 2, 3, 6, 0, -1, 2**40])) for _ in range(n)))


def _tensor(choose: Choose, depth: int) -> bytes:
    storage = _storage(choose) if choose(4) else _value(choose, depth + 1)
    args = [storage, o.int(_pick(choose, [0, 0, 1, 5, -1, 2**40])), _int_tuple(choose), _int_tuple(choose)]
    if choose(2):
        args += [o.FALSE, o.ordered_dict()]
    fn = _pick(choose, [("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor")])
    return o.glob(*fn) + o.tuple(*args) + o.REDUCE


def _dict_items(choose: Choose, depth: int) -> bytes:
    out = b""
    for _ in range(choose(4)):
        key = o.str(_pick(choose, _NAMES)) if choose(5) else _value(choose, depth + 1)
        out += key + _value(choose, depth + 1)
    return out


#: a BUILD state making a dict look like a tensor (the OrderedDict masquerade, docs/security.md)
_TENSOR_ATTRIBUTES = (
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


def _state(choose: Choose, depth: int) -> bytes:
    """A BUILD state: a dict of attribute names, a slot-state pair, None, a state_dict's
    ``{"_metadata": {...}}``, tensor-like attributes or anything."""
    kind = choose(7)
    if kind <= 1:
        return o.EMPTY_DICT + o.MARK + _dict_items(choose, depth) + o.SETITEMS
    if kind == 2:
        return o.tuple(o.NONE, o.EMPTY_DICT + o.MARK + _dict_items(choose, depth) + o.SETITEMS)
    if kind == 3:
        return o.NONE
    if kind == 4:  # what Module.state_dict() pickles: {"_metadata": {"": {"version": 1}}}
        return (
            o.EMPTY_DICT
            + o.str("_metadata")
            + o.EMPTY_DICT
            + o.MARK
            + _dict_items(choose, depth)
            + o.SETITEMS
            + o.SETITEM
        )
    if kind == 5:
        return _TENSOR_ATTRIBUTES
    return _value(choose, depth + 1)


def _state_dict(choose: Choose, depth: int) -> bytes:
    """``OrderedDict()`` filled with names -> tensors (or anything), maybe BUILT with a state:
    the shape torch.save gives a state_dict."""
    items = b""
    for _ in range(choose(4)):
        items += o.str(_pick(choose, _NAMES)) + (_tensor(choose, depth) if choose(3) else _value(choose, depth + 1))
    out = o.ordered_dict() + o.MARK + items + o.SETITEMS
    return out + _state(choose, depth) + o.BUILD if choose(2) else out


def _build_target(choose: Choose, depth: int) -> bytes:
    """What BUILD is applied to: a state_dict, one of the reader's globals or anything."""
    kind = choose(4)
    if kind <= 1:
        return o.ordered_dict() + o.MARK + _dict_items(choose, depth) + o.SETITEMS
    if kind == 2:
        return o.glob(*_pick(choose, _GLOBALS))
    return _value(choose, depth + 1)


def _value(choose: Choose, depth: int = 0) -> bytes:
    """The opcodes of one expression: they push exactly one value (if they run at all)."""
    if depth >= _MAX_DEPTH:
        return _scalar(choose)
    kind = choose(22)
    if kind <= 2:
        return _scalar(choose)
    if kind == 3:
        return o.glob(*_pick(choose, _GLOBALS))
    if kind == 4:
        return _storage(choose)
    if kind == 5:
        return _tensor(choose, depth)
    if kind == 6:
        n = choose(5)
        items = [_value(choose, depth + 1) for _ in range(n)]
        return b"".join(items) + bytes([0x84 + n]) if 1 <= n <= 3 else o.tuple(*items)
    if kind == 7:
        return o.EMPTY_LIST + o.MARK + b"".join(_value(choose, depth + 1) for _ in range(choose(3))) + o.APPENDS
    if kind == 8:
        return o.EMPTY_DICT + o.MARK + _dict_items(choose, depth) + o.SETITEMS
    if kind in (9, 10):
        return o.ordered_dict() + o.MARK + _dict_items(choose, depth) + o.SETITEMS
    if kind in (11, 12, 18):  # BUILD on anything, OrderedDict()s most often
        return _build_target(choose, depth) + _state(choose, depth) + o.BUILD
    if kind == 13:  # a call of anything with anything
        return _value(choose, depth + 1) + _value(choose, depth + 1) + _pick(choose, [o.REDUCE, b"\x81"])
    if kind == 14:
        return _value(choose, depth + 1) + o.BINPERSID
    if kind == 15:  # a shared reference through the memo
        return _value(choose, depth + 1) + b"r\xff\x00\x00\x00" + b"0" + b"j\xff\x00\x00\x00"
    if kind == 16:  # mutate an object, keep it
        target = _value(choose, depth + 1)
        return target + _pick(
            choose,
            [o.str("k") + _value(choose, depth + 1) + o.SETITEM, _value(choose, depth + 1) + o.APPEND, b"2" + b"0"],
        )
    if kind == 19:  # a bare OrderedDict(), as torch.save passes backward hooks
        return o.ordered_dict()
    if kind in (20, 21):
        return _state_dict(choose, depth)
    return _value(choose, depth + 1) + _pick(choose, _RAW)  # a raw opcode after a value


def generate(choose: Choose) -> bytes:
    """One whole pickle program: PROTO 2, a top-level expression (maybe under ``model``), STOP."""
    body = _value(choose)
    if choose(3) == 0:
        body = o.EMPTY_DICT + o.str("model") + body + o.SETITEM
    return o.PROTO2 + body + o.STOP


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
)
_ALLOWED += tuple(t for t in (getattr(pth, "_OrderedDictType", None),) if t is not None)


def reader_objects_ok(obj, strict_types: bool = True) -> None:
    """Asserts the invariants on everything reachable from ``obj``: no object carries
    instance attributes, and (``strict_types``) each is of a type the reader creates."""
    own = {id(v) for v in pth._GLOBALS.values() if isinstance(v, types.FunctionType)}
    own |= {id(d) for d in pth.STORAGE_DTYPES.values()}
    seen: set[int] = set()
    todo = [obj]
    while todo:
        x = todo.pop()
        if id(x) in seen or id(x) in own:
            continue
        seen.add(id(x))
        fields = {f.name for f in dataclasses.fields(x)} if dataclasses.is_dataclass(x) else set()
        attrs = () if isinstance(x, type) else (getattr(x, "__dict__", None) or ())
        extra = sorted(set(attrs) - fields)
        assert not extra, f"a {type(x).__name__} carries attributes the file set: {extra[:5]}"
        if strict_types:
            assert type(x) in _ALLOWED, f"the reader made a {type(x).__name__}"
        if isinstance(x, (tuple, list)):
            todo.extend(x)
        elif isinstance(x, dict):
            todo.extend(dict.keys(x))
            todo.extend(dict.values(x))
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            todo.extend(getattr(x, f.name) for f in dataclasses.fields(x))


_MAX_MATERIALIZE = 1 << 16
_STANDINS = {name: f for name, f in pth._GLOBALS.items() if isinstance(f, types.FunctionType)}
_STANDIN_ATTRS = {name: dict(vars(f)) for name, f in _STANDINS.items()}


def standins_unchanged() -> None:
    """Asserts that no load gave the reader's stand-in functions attributes (a file must not
    change the objects of a later load); puts them back as they were first."""
    changed = []
    for name, f in _STANDINS.items():
        if vars(f) != _STANDIN_ATTRS[name]:
            diff = sorted(map(repr, set(vars(f)) ^ set(_STANDIN_ATTRS[name])))
            changed.append(f"{'.'.join(name)}: {diff[:5]}")
            vars(f).clear()
            vars(f).update(_STANDIN_ATTRS[name])
    assert not changed, f"the file set attributes of the reader's stand-ins: {changed}"


def check(pkl: bytes, strict_types: bool = True) -> str:
    """Runs the reader on ``pkl``; returns ``"refused"`` or ``"loaded"``, or raises
    AssertionError when an invariant breaks (see the module docstring). Every breach found
    is reported: a state_dict value taken for a tensor even after an object of a wrong type."""
    try:
        obj = unpickle(
            pkl, find_class=pth._find_class, persistent_load=pth._Storages({}, "f/", 1 << 50), call=pth._call
        )
    except CheckpointError:
        standins_unchanged()
        return "refused"
    breaches = []
    for test in (standins_unchanged, lambda: reader_objects_ok(obj, strict_types)):
        try:
            test()
        except AssertionError as err:
            breaches.append(str(err))
    try:
        outcome = _state_dict_ok(obj)
    except AssertionError as err:
        breaches.append(str(err))
    except Exception as err:  # a reader fooled may fail anywhere: reported with the rest
        breaches.append(f"checking the state_dict raised {type(err).__name__}: {err}")
    assert not breaches, "; ".join(breaches)
    return outcome


def _state_dict_ok(obj) -> str:
    try:
        refs = pth._select_state_dict(obj)
    except CheckpointError:
        return "refused"
    assert isinstance(refs, dict), f"a {type(refs).__name__} is taken for a state_dict"
    for name, t in dict.items(refs):  # the real entries, whatever the object claims
        assert type(t) is pth._TensorRef, f"{name!r}: a {type(t).__name__} is taken for a tensor"
        numel = t.storage.numel
        assert all(type(v) is int and v >= 0 for v in (t.offset, *t.size, *t.stride))
        if all(t.size):
            last = t.offset + sum((n - 1) * s for n, s in zip(t.size, t.stride))
            assert last < numel, f"{name!r} reaches element {last} of {numel}"
        if numel <= _MAX_MATERIALIZE:
            try:
                arr = pth._materialize_view(np.arange(numel).astype(t.storage.dtype), t)
            except CheckpointError:
                return "refused"
            assert arr.shape == t.size
    return "loaded"


def _self_test() -> None:  # pragma: no cover - a quick manual run: python -m ...pickle_grammar
    import random

    rng = random.Random(0)
    counts: dict[str, int] = {}
    for _ in range(2000):
        out = check(generate(lambda n: rng.randrange(n)))
        counts[out] = counts.get(out, 0) + 1
    print(counts)


if __name__ == "__main__":  # pragma: no cover
    _self_test()
