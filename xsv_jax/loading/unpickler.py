"""A restricted pickle machine: reads a torch.save ``data.pkl`` without running its code.

It interprets the opcodes itself rather than subclassing ``pickle.Unpickler``, because the
standard unpickler acts on several opcodes before any hook is asked: BUILD sets state on
whatever object is on the stack (an allowed function, a record the loader made), the EXT
opcodes resolve through ``copyreg``'s process-wide registry, and APPEND / SETITEM call
methods of arbitrary objects. Here:

* globals (GLOBAL, STACK_GLOBAL, INST, OBJ) resolve only through the caller's
  ``find_class``, and calls (REDUCE, NEWOBJ, INST, OBJ) go only through its ``call``;
* the machine itself creates only ``None``, ``bool``, ``int`` (at most 8 bytes), ``float``,
  ``str``, ``bytes``, ``tuple``, ``list`` and ``dict``, all of their exact built-in types
  (none has instance attributes); everything else comes from the three callbacks, which must
  hand out immutable objects of their own exact types (or plain dicts);
* it never calls a method or reads an attribute of an object on its stack: every check is
  ``type(x) is T``, and the only mutations are ``list.append``/``extend`` and
  ``dict.__setitem__`` of built-in lists and dicts, called through the type
  (``list.append(obj, v)``), never through the object;
* BUILD is refused except in the one case ``Module.state_dict()`` needs: a dict that ``call``
  returned, with ``None`` or ``{"_metadata": <dict>}`` as state. That state is checked and
  dropped: nothing is set, so no object can be given attributes (e.g. an ``items`` that
  hides the dict's method) and no file can change the objects of a later load;
* dict keys must be ``str`` (a state_dict's are; string hashes are randomised per process)
  or ``int`` (an optimizer's per-parameter state; an int's hash is ``n mod 2**61 - 1``, so of
  the 8-byte ints the machine makes at most 8 share one), so no file can make a dict
  quadratic with keys crafted to collide (tuples, floats and the like are refused), and a
  dict holds at most :data:`MAX_DICT_ENTRIES` entries;
* integers hold at most 8 bytes (LONG1); LONG4, EXT1/2/4, PERSID, the set opcodes, the
  protocol-5 buffer opcodes and the protocol-0 text opcodes are refused: a state_dict never
  needs them.

The opcodes accepted are those of ``torch.load(weights_only=True)``'s unpickler plus the
protocol 3-4 data opcodes (bytes, short strings, frames, memoize), less the set opcodes.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from xsv_jax.loading.errors import CheckpointLimitError, CorruptCheckpointError, UnsafeCheckpointError, describe

__all__ = ["MAX_DICT_ENTRIES", "MAX_INT_BYTES", "MAX_LINE", "METADATA_STATE", "unpickle"]

MAX_INT_BYTES = 8  # LONG1 payload: |n| < 2**63, enough for every size, offset and counter
MAX_LINE = 256  # a GLOBAL / INST module or name line
#: The most entries one dict may hold (a state_dict has thousands).
MAX_DICT_ENTRIES = 1 << 20
#: The one attribute BUILD may carry: ``Module.state_dict()`` pickles ``{"_metadata": ...}``.
METADATA_STATE = "_metadata"


class _Machine:
    def __init__(
        self,
        data: bytes,
        find_class: Callable[[str, str], Any],
        persistent_load: Callable[[Any], Any],
        call: Callable[[Any, tuple], Any],
    ):
        self.data = data
        self.pos = 0
        self.stack: list = []
        self.marks: list[list] = []
        self.memo: dict[int, Any] = {}
        self.find_class = find_class
        self.persistent_load = persistent_load
        self.call = call
        # what ``call`` returned, by id (kept alive so that an id is never reused): the only
        # objects BUILD may be applied to
        self.called: dict[int, Any] = {}

    # input -------------------------------------------------------------------
    def read(self, n: int) -> bytes:
        end = self.pos + n
        if n < 0 or end > len(self.data):
            raise CorruptCheckpointError("data.pkl ends in the middle of an opcode (truncated)")
        chunk, self.pos = self.data[self.pos : end], end
        return chunk

    def unpack(self, fmt: str) -> int:
        return struct.unpack(fmt, self.read(struct.calcsize(fmt)))[0]

    def readline(self) -> str:
        end = self.data.find(b"\n", self.pos, self.pos + MAX_LINE + 1)
        if end < 0:
            raise CorruptCheckpointError(f"data.pkl has a global name line longer than {MAX_LINE} bytes or no line end")
        line, self.pos = self.data[self.pos : end], end + 1
        try:
            return line.decode("utf-8")
        except UnicodeDecodeError:
            raise CorruptCheckpointError(f"data.pkl has a global name that is not UTF-8: {describe(line)}") from None

    def text(self, n: int, encoding: str = "utf-8") -> str:
        raw = self.read(n)
        try:
            return raw.decode(encoding, "surrogatepass" if encoding == "utf-8" else "strict")
        except UnicodeDecodeError:
            raise CorruptCheckpointError(f"data.pkl holds a string that is not valid {encoding}") from None

    # stack -------------------------------------------------------------------
    def pop(self) -> Any:
        if not self.stack:
            raise CorruptCheckpointError("data.pkl pops from an empty stack")
        return self.stack.pop()

    def top(self) -> Any:
        if not self.stack:
            raise CorruptCheckpointError("data.pkl reads an empty stack")
        return self.stack[-1]

    def pop_mark(self) -> list:
        if not self.marks:
            raise CorruptCheckpointError("data.pkl closes a MARK it never opened")
        items, self.stack = self.stack, self.marks.pop()
        return items

    def target(self, kind: type, op: str) -> Any:
        obj = self.top()
        if type(obj) is not kind:
            raise CorruptCheckpointError(f"data.pkl applies {op} to a {type(obj).__name__}")
        return obj

    def set_items(self, d: dict, items: list) -> None:
        """``d[k] = v`` for the (key, value) pairs of ``items``: str keys, bounded size."""
        if len(items) % 2:
            raise CorruptCheckpointError("data.pkl's SETITEMS or DICT has an odd number of items")
        for i in range(0, len(items), 2):
            key = items[i]
            if type(key) is not str and type(key) is not int:
                raise CorruptCheckpointError(
                    f"data.pkl uses a {type(key).__name__} {describe(key, 40)} as a dict key; "
                    f"only strings (and integers) are accepted: a state_dict's keys are "
                    f"strings"
                )
            dict.__setitem__(d, key, items[i + 1])
            if len(d) > MAX_DICT_ENTRIES:
                raise CheckpointLimitError(f"data.pkl builds a dict of more than {MAX_DICT_ENTRIES} entries")

    def int_value(self, raw: bytes) -> int:
        if len(raw) > MAX_INT_BYTES:
            raise CorruptCheckpointError(
                f"data.pkl holds an integer of {len(raw)} bytes; at most {MAX_INT_BYTES} are accepted"
            )
        return int.from_bytes(raw, "little", signed=True)

    def push_call(self, func: Any, args: Any) -> None:
        if type(args) is not tuple:
            raise CorruptCheckpointError(f"data.pkl calls with {type(args).__name__} arguments instead of a tuple")
        obj = self.call(func, args)
        self.called[id(obj)] = obj
        self.stack.append(obj)

    # the loop ----------------------------------------------------------------
    def run(self) -> Any:
        dispatch = _DISPATCH
        while True:
            op = self.read(1)[0]
            handler = dispatch.get(op)
            if handler is None:
                raise UnsafeCheckpointError(_refusal(op))
            if handler(self):
                return self.pop()


def _refusal(op: int) -> str:
    name = _REFUSED.get(op)
    if name is None:
        return (
            f"data.pkl uses the unknown pickle opcode 0x{op:02x}; refusing to load (nothing from the file was executed)"
        )
    return (
        f"data.pkl uses the pickle opcode {name}, which a tensor state_dict never needs; "
        f"refusing to load (nothing from the file was executed)"
    )


_REFUSED = {
    0x82: "EXT1",
    0x83: "EXT2",
    0x84: "EXT4",
    ord("P"): "PERSID",
    0x8B: "LONG4",
    0x8F: "EMPTY_SET",
    0x90: "ADDITEMS",
    0x91: "FROZENSET",
    0x96: "BYTEARRAY8",
    0x97: "NEXT_BUFFER",
    0x98: "READONLY_BUFFER",
    ord("I"): "INT",
    ord("L"): "LONG",
    ord("F"): "FLOAT",
    ord("S"): "STRING",
    ord("V"): "UNICODE",
    ord("g"): "GET",
    ord("p"): "PUT",
}


def _op_proto(m: _Machine) -> None:
    version = m.read(1)[0]
    if version > 5:
        raise CorruptCheckpointError(f"data.pkl has pickle protocol {version}")


def _op_stop(m: _Machine) -> bool:
    return True


def _op_mark(m: _Machine) -> None:
    m.marks.append(m.stack)
    m.stack = []


def _op_pop(m: _Machine) -> None:
    if m.stack:
        m.stack.pop()
    else:
        m.pop_mark()


def _op_setitems(m: _Machine) -> None:
    items = m.pop_mark()
    m.set_items(m.target(dict, "SETITEMS"), items)


def _op_setitem(m: _Machine) -> None:
    value, key = m.pop(), m.pop()
    m.set_items(m.target(dict, "SETITEM"), [key, value])


def _op_dict(m: _Machine) -> None:
    items = m.pop_mark()
    d: dict = {}
    m.set_items(d, items)
    m.stack.append(d)


def _op_append(m: _Machine) -> None:
    value = m.pop()
    list.append(m.target(list, "APPEND"), value)


def _op_appends(m: _Machine) -> None:
    items = m.pop_mark()
    list.extend(m.target(list, "APPENDS"), items)


def _push(m: _Machine, value: object) -> None:
    m.stack.append(value)  # after pop_mark: m.stack is the restored stack


def _op_list(m: _Machine) -> None:
    _push(m, m.pop_mark())


def _op_build(m: _Machine) -> None:
    """BUILD: only ``OrderedDict`` state as ``Module.state_dict()`` pickles it; dropped."""
    state = m.pop()
    inst = m.top()
    if type(inst) is not dict or m.called.get(id(inst)) is not inst:
        raise UnsafeCheckpointError(
            f"data.pkl sets state (BUILD) on a {type(inst).__name__}; only a state_dict's "
            f"OrderedDict may carry state, refusing to load (nothing from the file was "
            f"executed)"
        )
    if state is None:
        return
    if not (
        type(state) is dict and len(state) == 1 and METADATA_STATE in state and type(state[METADATA_STATE]) is dict
    ):
        raise UnsafeCheckpointError(
            f"data.pkl sets OrderedDict state other than a state_dict's "
            f"{{{METADATA_STATE!r}: dict}} ({describe(state, 60)}); refusing to load "
            f"(nothing from the file was executed)"
        )
    # the state is dropped: the reader needs no metadata, and sets no attribute


def _op_global(m: _Machine) -> None:
    module = m.readline()
    name = m.readline()
    m.stack.append(m.find_class(module, name))


def _op_stack_global(m: _Machine) -> None:
    name, module = m.pop(), m.pop()
    if type(name) is not str or type(module) is not str:
        raise CorruptCheckpointError("data.pkl's STACK_GLOBAL names are not strings")
    m.stack.append(m.find_class(module[:MAX_LINE], name[:MAX_LINE]))


def _op_reduce(m: _Machine) -> None:
    args = m.pop()
    func = m.pop()
    m.push_call(func, args)


def _op_newobj(m: _Machine) -> None:
    args = m.pop()
    cls = m.pop()
    m.push_call(cls, args)


def _op_newobj_ex(m: _Machine) -> None:
    kwargs = m.pop()
    if type(kwargs) is not dict or kwargs:
        raise UnsafeCheckpointError("data.pkl's NEWOBJ_EX passes keyword arguments; refusing to load")
    _op_newobj(m)


def _op_inst(m: _Machine) -> None:
    module = m.readline()
    name = m.readline()
    cls = m.find_class(module, name)
    m.push_call(cls, tuple(m.pop_mark()))


def _op_obj(m: _Machine) -> None:
    items = m.pop_mark()
    if not items:
        raise CorruptCheckpointError("data.pkl's OBJ has no class")
    m.push_call(items[0], tuple(items[1:]))


def _op_binpersid(m: _Machine) -> None:
    m.stack.append(m.persistent_load(m.pop()))


def _op_get(m: _Machine, idx: int) -> None:
    try:
        m.stack.append(m.memo[idx])
    except KeyError:
        raise CorruptCheckpointError(f"data.pkl reads memo entry {idx}, never stored") from None


def _op_put(m: _Machine, idx: int) -> None:
    m.memo[idx] = m.top()


def _op_memoize(m: _Machine) -> None:
    m.memo[len(m.memo)] = m.top()


def _op_tuple_n(n: int) -> Callable[[_Machine], None]:
    def op(m: _Machine) -> None:
        if len(m.stack) < n:
            raise CorruptCheckpointError("data.pkl builds a tuple from an empty stack")
        items = tuple(m.stack[-n:]) if n else ()
        del m.stack[len(m.stack) - n :]
        m.stack.append(items)

    return op


def _op_binfloat(m: _Machine) -> None:
    m.stack.append(struct.unpack(">d", m.read(8))[0])


_DISPATCH: dict[int, Callable[[_Machine], Any]] = {
    0x80: _op_proto,
    0x95: lambda m: m.read(8) and None,  # FRAME: a length hint only
    ord("."): _op_stop,
    ord("("): _op_mark,
    ord("0"): _op_pop,
    ord("1"): lambda m: m.pop_mark() and None,
    ord("2"): lambda m: m.stack.append(m.top()),
    ord("N"): lambda m: m.stack.append(None),
    0x88: lambda m: m.stack.append(True),
    0x89: lambda m: m.stack.append(False),
    ord("J"): lambda m: m.stack.append(m.unpack("<i")),
    ord("K"): lambda m: m.stack.append(m.read(1)[0]),
    ord("M"): lambda m: m.stack.append(m.unpack("<H")),
    0x8A: lambda m: m.stack.append(m.int_value(m.read(m.read(1)[0]))),
    ord("G"): _op_binfloat,
    ord("X"): lambda m: m.stack.append(m.text(m.unpack("<I"))),
    0x8C: lambda m: m.stack.append(m.text(m.read(1)[0])),
    0x8D: lambda m: m.stack.append(m.text(m.unpack("<Q"))),
    ord("T"): lambda m: m.stack.append(m.text(m.unpack("<i"), "ascii")),
    ord("U"): lambda m: m.stack.append(m.text(m.read(1)[0], "ascii")),
    ord("B"): lambda m: m.stack.append(m.read(m.unpack("<I"))),
    ord("C"): lambda m: m.stack.append(m.read(m.read(1)[0])),
    0x8E: lambda m: m.stack.append(m.read(m.unpack("<Q"))),
    ord(")"): _op_tuple_n(0),
    0x85: _op_tuple_n(1),
    0x86: _op_tuple_n(2),
    0x87: _op_tuple_n(3),
    ord("t"): lambda m: _push(m, tuple(m.pop_mark())),
    ord("]"): lambda m: m.stack.append([]),
    ord("l"): _op_list,
    ord("a"): _op_append,
    ord("e"): _op_appends,
    ord("}"): lambda m: m.stack.append({}),
    ord("d"): _op_dict,
    ord("s"): _op_setitem,
    ord("u"): _op_setitems,
    ord("h"): lambda m: _op_get(m, m.read(1)[0]),
    ord("j"): lambda m: _op_get(m, m.unpack("<I")),
    ord("q"): lambda m: _op_put(m, m.read(1)[0]),
    ord("r"): lambda m: _op_put(m, m.unpack("<I")),
    0x94: _op_memoize,
    ord("c"): _op_global,
    0x93: _op_stack_global,
    ord("i"): _op_inst,
    ord("o"): _op_obj,
    ord("R"): _op_reduce,
    0x81: _op_newobj,
    0x92: _op_newobj_ex,
    ord("b"): _op_build,
    ord("Q"): _op_binpersid,
}


def unpickle(
    data: bytes,
    *,
    find_class: Callable[[str, str], Any],
    persistent_load: Callable[[Any], Any],
    call: Callable[[Any, tuple], Any],
) -> Any:
    """The object pickled in ``data``.

    Args:
      data: the pickle bytes.
      find_class: ``(module, name) -> object`` for every global; raises to refuse one.
      persistent_load: ``pid -> object`` for BINPERSID.
      call: ``(callable, args tuple) -> object`` for REDUCE / NEWOBJ / INST / OBJ; it must
        refuse every callable it did not hand out through ``find_class``.

    Raises:
      UnsafeCheckpointError for a refused opcode or BUILD, CorruptCheckpointError for
      malformed data (a dict key that is neither a str nor an int included), CheckpointLimitError for a dict
      of more than MAX_DICT_ENTRIES entries, and whatever the three callbacks raise.
    """
    return _Machine(data, find_class, persistent_load, call).run()
