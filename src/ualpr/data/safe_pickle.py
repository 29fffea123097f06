"""Reading and writing the benchmarks' pickles without ever running code from them.

Pickles are untrusted input: `pickle.load` calls whatever the file names, and even a filtered
`pickle.Unpickler` lets the file's BUILD step call `__setstate__` on what it admitted (a numpy
dtype given a crafted state corrupts memory; BUILD on a class rewrites it for the whole process).
`safe_loads` therefore does not use `pickle.Unpickler` at all: it is a small interpreter of the
pickle opcodes (protocols 0-5) that builds only

- None, bools, ints, floats, complex numbers, str, bytes, bytearray, lists, tuples, dicts, sets
  and frozensets (`collections.OrderedDict` becomes a dict);
- numpy arrays and scalars of numeric dtypes (bool, int, uint, float, complex), which it makes
  itself from checked parts: a dtype given by its string ('<f8'), a shape, and raw bytes whose
  length must match (or a list of numbers) - numpy 1.x (`numpy.core.*`) and 2.x (`numpy._core.*`)
  names, `_reconstruct` + state, `_frombuffer` with in-band buffers (protocol 5), `scalar`;
- `TrainingTuple` records (MinkLoc3D's class, from any module, mapped onto ours, so no module
  called `datasets` is imported), from their six fields.

Everything else is refused by name before anything is built: any other global (`os.system`,
`builtins.eval`, `builtins.getattr`, ...), BUILD on anything but the arrays, dtypes and records it
is building itself, persistent ids, extension codes and out-of-band buffers. Every failure, whatever
Python raised underneath (RecursionError, MemoryError, OverflowError, ...), becomes one
`DataFormatError` naming the file.
"""

from __future__ import annotations

import codecs
import io
import pickle
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.errors import DataFormatError
from ualpr.fileio import read_regular_file, write_bytes_atomic

MAX_PICKLE_BYTES = 2 << 30  # 2 GiB: real benchmark pickles are a few MB
MAX_DEPTH = 100  # containers within containers; the benchmarks' pickles nest 4 deep
MAX_NDIM = 32


@dataclass
class TrainingTuple:
    """One training submap, as in MinkLoc3D's `datasets.oxford.TrainingTuple`.

    `positives` (within 10 m) and `non_negatives` (within 50 m) are sorted indices into the same
    training dict; `position` is (northing, easting).
    """

    id: int
    timestamp: int
    rel_scan_filepath: str
    positives: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    non_negatives: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    position: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrainingTuple):
            return NotImplemented
        return (
            self.id == other.id
            and self.timestamp == other.timestamp
            and self.rel_scan_filepath == other.rel_scan_filepath
            and np.array_equal(self.positives, other.positives)
            and np.array_equal(self.non_negatives, other.non_negatives)
            and np.allclose(self.position, other.position)
        )


TRAINING_TUPLE_FIELDS = ("id", "timestamp", "rel_scan_filepath", "positives", "non_negatives",
                         "position")


class _Refused(Exception):
    """Why the interpreter stopped; becomes the DataFormatError's message."""


# --------------------------------------------------------------------------- what may be named
class _Global:
    """A name the pickle asked for and we admit; it is a token, never a Python callable."""

    __slots__ = ("kind", "name")

    def __init__(self, kind: str, name: str) -> None:
        self.kind, self.name = kind, name

    def __repr__(self) -> str:
        return self.name


_ADMITTED: dict[tuple[str, str], str] = {}
for _m in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ADMITTED[(_m, "_reconstruct")] = "reconstruct"
    _ADMITTED[(_m, "scalar")] = "scalar"
for _m in ("numpy.core.numeric", "numpy._core.numeric"):
    _ADMITTED[(_m, "_frombuffer")] = "frombuffer"
for _m in ("builtins", "__builtin__"):
    for _n in ("set", "frozenset", "bytes", "bytearray", "object", "complex"):
        _ADMITTED[(_m, _n)] = _n
_ADMITTED.update({
    ("numpy", "ndarray"): "ndarray",
    ("numpy", "dtype"): "dtype",
    ("_codecs", "encode"): "encode",
    ("copyreg", "_reconstructor"): "reconstructor",
    ("copy_reg", "_reconstructor"): "reconstructor",
    ("collections", "OrderedDict"): "ordereddict",
})
_MODULE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def _find_global(module: Any, name: Any) -> _Global:
    if not isinstance(module, str) or not isinstance(name, str):
        raise _Refused("a global named by something other than two strings")
    kind = _ADMITTED.get((module, name))
    if kind is None and name == "TrainingTuple" and _MODULE.match(module):
        kind = "training_tuple"
    if kind is None:
        raise _Refused(f"it asks for {_clip(module, 80)}.{_clip(name, 80)}, which is not "
                       "plain data")
    return _Global(kind, f"{module}.{name}")


# --------------------------------------------------------------------------- objects we build
class _Stub:
    """Something under construction (REDUCE / NEWOBJ done, BUILD pending). It never enters a
    list, dict or set and is never returned: BUILD replaces it by the finished object."""

    __slots__ = ("memo_keys",)

    def __init__(self) -> None:
        self.memo_keys: list[Any] = []


class _DtypeStub(_Stub):
    """`numpy.dtype(spec, align, copy)`, whose BUILD state may only set the byte order."""

    __slots__ = ("dtype", "built")

    def __init__(self, dtype: np.dtype) -> None:
        super().__init__()
        self.dtype, self.built = dtype, False

    def build(self, state: Any) -> None:
        if self.built:
            raise _Refused("a numpy dtype's state is given twice")
        if not (isinstance(state, tuple) and 5 <= len(state) <= 9):
            raise _Refused(f"numpy dtype state {_short(state)} is not that of a numeric dtype")
        order = state[1] if isinstance(state[0], int) else None
        if order not in ("<", ">", "|", "="):
            raise _Refused(f"numpy dtype state {_short(state)} has no byte order")
        if any(s is not None for s in state[2:5]):  # subarray, names, fields
            raise _Refused("numpy dtype state with fields or a subarray (only numeric dtypes "
                           "are admitted)")
        if any(not (s is None or type(s) is int) for s in state[5:8]):
            raise _Refused(f"numpy dtype state {_short(state)} is not that of a numeric dtype")
        if len(state) == 9 and state[8] is not None:
            raise _Refused("numpy dtype state with metadata (only numeric dtypes are admitted)")
        if order in "<>" and self.dtype.itemsize > 1:
            self.dtype = self.dtype.newbyteorder(order)
        self.built = True


class _ArrayStub(_Stub):
    """`numpy.core.multiarray._reconstruct(ndarray, shape, typecode)`: an array whose dtype,
    shape and data come with BUILD."""

    __slots__ = ()

    def build(self, state: Any) -> np.ndarray:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _Refused(f"numpy array state of type {type(state).__name__} (expected "
                           "(version, shape, dtype, is_fortran, data))")
        if len(state) == 5:
            if type(state[0]) is not int or state[0] not in (0, 1):
                raise _Refused(f"numpy array state version {_short(state[0])}")
            state = state[1:]
        shape, dtype, fortran, raw = state
        if not isinstance(dtype, _DtypeStub):
            raise _Refused(f"numpy array dtype given as {type(dtype).__name__}")
        if fortran not in (0, 1) or type(fortran) not in (bool, int):
            raise _Refused("numpy array order flag is not a bool")
        return _make_array(raw, dtype.dtype, _shape(shape), "F" if fortran else "C")


class _RecordStub(_Stub):
    """A `TrainingTuple` created without its fields; BUILD gives them."""

    __slots__ = ()

    def build(self, state: Any) -> TrainingTuple:
        fields: dict = {}
        parts = state if isinstance(state, tuple) and len(state) == 2 else (state,)
        for part in parts:
            if part is None:
                continue
            if not isinstance(part, dict):
                raise _Refused(f"TrainingTuple state of type {type(part).__name__}, expected "
                               "a dict of its fields")
            fields.update(part)
        return _record(fields)


def _record(fields: dict) -> TrainingTuple:
    names = set(fields)
    if names != set(TRAINING_TUPLE_FIELDS) or not all(isinstance(k, str) for k in names):
        raise _Refused(f"TrainingTuple with fields {sorted(map(str, names))}, expected "
                       f"{sorted(TRAINING_TUPLE_FIELDS)}")
    return TrainingTuple(**fields)


class _ArgTuple(tuple):
    """A tuple holding names or objects under construction: only an argument or a state, never
    data (it may not enter a list, dict or set, nor be the result)."""

    __slots__ = ()


_NUMERIC_CODE = re.compile(r"^[<>|=]?([?bBhHiIlLqQpPefdgFDG]|[biufc][0-9]{1,2})$")


def _numeric_dtype(spec: Any) -> np.dtype:
    """A numeric numpy dtype from its string ('f8', '<i4', 'b1', b'b'); anything else refused."""
    if isinstance(spec, bytes):
        spec = spec.decode("latin1")
    if not isinstance(spec, str) or not _NUMERIC_CODE.match(spec):
        raise _Refused(f"numpy dtype {_short(spec)} is not a numeric dtype (bool, int, uint, "
                       "float or complex)")
    try:
        dtype = np.dtype(spec)
    except TypeError:
        raise _Refused(f"numpy dtype {_short(spec)} is not a numeric dtype") from None
    if dtype.kind not in "biufc" or dtype.hasobject or dtype.fields is not None:
        raise _Refused(f"numpy dtype {_short(spec)} is not a numeric dtype")
    return dtype


def _shape(shape: Any) -> tuple[int, ...]:
    if not isinstance(shape, tuple) or len(shape) > MAX_NDIM:
        raise _Refused(f"numpy array shape {_short(shape)} is not a tuple of at most "
                       f"{MAX_NDIM} sizes")
    if not all(type(d) is int and 0 <= d < 1 << 62 for d in shape):
        raise _Refused(f"numpy array shape {_short(shape)} holds a size that is not an "
                       "integer >= 0")
    return shape


def _make_array(raw: Any, dtype: np.dtype, shape: tuple[int, ...], order: str) -> np.ndarray:
    """An array built from checked parts: its size must be exactly what the data holds."""
    count = 1
    bound = dtype.itemsize
    for d in shape:
        count *= d
        bound *= max(d, 1)
    if bound > 1 << 62:
        raise _Refused(f"numpy array shape {shape} is too large")
    if isinstance(raw, str):  # protocols 0-2 as written by Python 2
        raw = raw.encode("latin1")
    if isinstance(raw, (bytes, bytearray)):
        if len(raw) != count * dtype.itemsize:
            raise _Refused(f"numpy array of shape {shape} and dtype {dtype} needs "
                           f"{count * dtype.itemsize} bytes, the pickle holds {len(raw)}")
        flat = np.frombuffer(raw, dtype=dtype)
    elif isinstance(raw, list):
        if len(raw) != count:
            raise _Refused(f"numpy array of shape {shape} from {len(raw)} values")
        if not all(type(v) in (bool, int, float, complex) for v in raw):
            raise _Refused("numpy array data list holds values that are not numbers")
        flat = np.array(raw, dtype=dtype)
    else:
        raise _Refused(f"numpy array data of type {type(raw).__name__}")
    return flat.reshape(shape, order=order).copy(order="K")  # writable, owning its memory


# --------------------------------------------------------------------------- applying a name
def _call(func: Any, args: Any) -> Any:
    """REDUCE: the only calls a pickle may make, each with its arguments checked."""
    if not isinstance(func, _Global):
        raise _Refused(f"REDUCE applies a {type(func).__name__}, not an admitted name")
    if not isinstance(args, tuple):
        raise _Refused(f"REDUCE arguments of type {type(args).__name__}")
    kind = func.kind
    if kind == "reconstruct":
        if len(args) != 3 or not (isinstance(args[0], _Global) and args[0].kind == "ndarray"):
            raise _Refused("numpy _reconstruct of something other than numpy.ndarray")
        _shape(args[1])
        _numeric_dtype(args[2])  # the typecode of the empty array numpy would start from
        return _ArrayStub()
    if kind == "dtype":
        if not 1 <= len(args) <= 3 or any(type(a) not in (bool, int) for a in args[1:]):
            raise _Refused(f"numpy dtype arguments {_short(args)}")
        return _DtypeStub(_numeric_dtype(args[0]))
    if kind == "scalar":
        if len(args) != 2 or not isinstance(args[0], _DtypeStub):
            raise _Refused("numpy scalar without a dtype")
        dtype, data = args[0].dtype, args[1]
        if isinstance(data, str):
            data = data.encode("latin1")
        if not isinstance(data, (bytes, bytearray)) or len(data) != dtype.itemsize:
            raise _Refused(f"numpy scalar of dtype {dtype} from {_short(data)}")
        return np.frombuffer(data, dtype=dtype)[0]
    if kind == "frombuffer":
        if len(args) != 4 or not isinstance(args[1], _DtypeStub) or args[3] not in ("C", "F"):
            raise _Refused("numpy _frombuffer arguments are not (buffer, dtype, shape, order)")
        return _make_array(args[0] if isinstance(args[0], (bytes, bytearray)) else None,
                           args[1].dtype, _shape(args[2]), args[3])
    if kind == "encode":
        if (len(args) != 2 or not isinstance(args[0], str)
                or args[1] not in ("latin1", "latin-1")):
            raise _Refused(f"_codecs.encode arguments {_short(args)}")
        return args[0].encode("latin1")
    if kind in ("set", "frozenset"):
        if len(args) > 1:
            raise _Refused(f"{kind} of {len(args)} arguments")
        items = list(_plain_items(args[0], kind)) if args else []
        for item in items:
            _check_key(item, f"{kind} item")
        return set(items) if kind == "set" else frozenset(items)
    if kind == "bytes":  # protocols 0-2 write b"" as bytes()
        if args:
            raise _Refused(f"bytes arguments {_short(args)}")
        return b""
    if kind == "bytearray":
        if not args:
            return bytearray()
        if len(args) == 1 and isinstance(args[0], bytes):
            return bytearray(args[0])
        if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
            return bytearray(args[0].encode("latin1"))
        raise _Refused(f"bytearray arguments {_short(args)}")
    if kind == "complex":
        if len(args) <= 2 and all(type(a) in (int, float) for a in args):
            return complex(*args)
        raise _Refused(f"complex arguments {_short(args)}")
    if kind == "ordereddict":
        if args:
            raise _Refused("OrderedDict with arguments")
        return {}
    if kind == "reconstructor":  # protocols 0 and 1: copyreg._reconstructor(cls, base, state)
        if len(args) == 3 and _is(args[0], "training_tuple") and _is(args[1], "object") \
                and args[2] is None:
            return _RecordStub()
        raise _Refused("copyreg._reconstructor of anything but a TrainingTuple")
    if kind == "training_tuple":
        return _new(func, args)
    raise _Refused(f"it calls {func.name}, which is not admitted as a call")


def _is(value: Any, kind: str) -> bool:
    return isinstance(value, _Global) and value.kind == kind


def _new(cls: Any, args: Any) -> Any:
    """NEWOBJ / INST / OBJ: only a TrainingTuple, empty (BUILD follows) or from its fields."""
    if not _is(cls, "training_tuple"):
        raise _Refused(f"it creates an instance of {_short(cls)}; only TrainingTuple records "
                       "are admitted")
    if not isinstance(args, tuple):
        raise _Refused(f"TrainingTuple arguments of type {type(args).__name__}")
    if not args:
        return _RecordStub()
    if len(args) != len(TRAINING_TUPLE_FIELDS):
        raise _Refused(f"TrainingTuple of {len(args)} values, expected "
                       f"{len(TRAINING_TUPLE_FIELDS)}")
    return _record(dict(zip(TRAINING_TUPLE_FIELDS, (_plain(a, "TrainingTuple") for a in args))))


# --------------------------------------------------------------------------- checks on data
_SIMPLE_KEYS = (str, int, float, bool, type(None), bytes, complex)


def _plain(value: Any, where: str) -> Any:
    if type(value) in _SIMPLE_KEYS:
        return value
    if isinstance(value, (_Stub, _Global, _ArgTuple)):
        what = ("an object still under construction" if isinstance(value, _Stub) else
                f"the name {value!r}" if isinstance(value, _Global) else
                "a tuple of names or objects under construction")
        raise _Refused(f"{where} holds {what}")
    return value


def _plain_items(container: Any, where: str) -> Any:
    if not isinstance(container, (list, tuple, set, frozenset)) or isinstance(container,
                                                                                 _ArgTuple):
        raise _Refused(f"{where} of a {type(container).__name__}")
    return container


def _check_key(key: Any, where: str) -> None:
    """A dict key or set item must be hashable plain data, shallow enough to hash safely
    (CPython hashes nested tuples recursively in C, without a depth guard)."""
    if type(key) in _SIMPLE_KEYS:
        return
    todo = [(key, 0)]
    while todo:
        item, depth = todo.pop()
        if type(item) in _SIMPLE_KEYS or (isinstance(item, np.generic)
                                           and item.dtype.kind in "biufc"):
            continue
        if type(item) in (tuple, frozenset):
            if depth >= MAX_DEPTH:
                raise _Refused(f"{where} nested more than {MAX_DEPTH} deep")
            todo.extend((x, depth + 1) for x in item)
            continue
        raise _Refused(f"{where} of type {type(item).__name__} (not hashable plain data)")


def _check_depth(obj: Any) -> None:
    """Containers may nest at most MAX_DEPTH deep (code that walks data recursively would
    otherwise fail on it); shared and cyclic references are walked once."""
    seen: set[int] = set()
    containers = (list, tuple, dict, set, frozenset, TrainingTuple)
    todo = [(obj, 0)] if isinstance(obj, containers) else []
    while todo:
        item, depth = todo.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if depth > MAX_DEPTH:
            raise _Refused(f"data nested more than {MAX_DEPTH} deep")
        if isinstance(item, dict):
            children: Any = [*item.keys(), *item.values()]
        elif isinstance(item, TrainingTuple):
            children = [getattr(item, f) for f in TRAINING_TUPLE_FIELDS]
        else:
            children = item
        todo.extend((c, depth + 1) for c in children if isinstance(c, containers))


def _clip(text: str, limit: int = 300) -> str:
    """Text for an error message: printable ASCII on one line, at most about `limit` long."""
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    text = "".join(c if c.isprintable() else " " for c in text)
    return text if len(text) <= limit else text[:limit] + "..."


def _short(value: Any, limit: int = 60) -> str:
    """A value for an error message: short, one line, never deep."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxstring, r.maxother, r.maxlong = 2, limit, limit, limit
    return _clip(r.repr(value), 2 * limit)


# --------------------------------------------------------------------------- the interpreter
class _Machine:
    """The pickle virtual machine restricted to plain data (see the module docstring).

    Opcode semantics follow CPython's `pickle._Unpickler`; argument decoding follows
    `pickletools`. Nothing here calls into an object the pickle chose.
    """

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0
        self.stack: list[Any] = []
        self.metastack: list[list[Any]] = []
        self.memo: dict[Any, Any] = {}
        self.proto = 0

    # -- reading
    def read(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise _Refused("the data ends in the middle of an opcode (truncated file)")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def readline(self) -> bytes:
        end = self.data.find(b"\n", self.pos)
        if end < 0:
            raise _Refused("the data ends in the middle of an opcode (truncated file)")
        out = self.data[self.pos:end]
        self.pos = end + 1
        return out

    def unpack(self, fmt: str, size: int) -> Any:
        return struct.unpack(fmt, self.read(size))[0]

    # -- the stack
    def pop(self) -> Any:
        if not self.stack:
            raise _Refused("an opcode needs a value and the stack is empty")
        return self.stack.pop()

    def top(self) -> Any:
        if not self.stack:
            raise _Refused("an opcode needs a value and the stack is empty")
        return self.stack[-1]

    def pop_mark(self) -> list[Any]:
        if not self.metastack:
            raise _Refused("an opcode needs a MARK and there is none")
        items = self.stack
        self.stack = self.metastack.pop()
        return items

    def push(self, value: Any) -> None:
        self.stack.append(value)

    def put(self, key: Any) -> None:
        value = self.top()
        self.memo[key] = value
        if isinstance(value, _Stub):
            value.memo_keys.append(key)

    def get(self, key: Any) -> None:
        try:
            self.push(self.memo[key])
        except KeyError:
            raise _Refused(f"memo entry {_short(key)} is used before it is defined") from None

    def make_tuple(self, items: list[Any]) -> tuple:
        if any(isinstance(x, (_Stub, _Global, _ArgTuple)) for x in items):
            return _ArgTuple(items)
        return tuple(items)

    def finish(self, stub: _Stub, value: Any) -> None:
        """BUILD done: the finished object replaces the stub on the stack and in the memo."""
        self.stack[-1] = value
        for key in stub.memo_keys:
            if self.memo.get(key) is stub:
                self.memo[key] = value

    # -- the loop
    def run(self) -> Any:
        dispatch = _DISPATCH
        data = self.data
        end = len(data)
        while self.pos < end:
            op = data[self.pos]
            self.pos += 1
            handler = dispatch.get(op)
            if handler is None:
                raise _Refused(f"unknown opcode {bytes([op])!r} at byte {self.pos - 1}")
            if handler is _stop:
                value = _plain(self.pop(), "the result")
                _check_depth(value)
                return value
            handler(self)
        raise _Refused("the data ends before its STOP opcode (truncated file)")


def _int_line(m: _Machine) -> int:
    line = m.readline()
    if line.endswith(b"L"):
        line = line[:-1]
    return int(line, 0)


def _text_line(m: _Machine, encoding: str = "utf-8") -> str:
    return m.readline().decode(encoding)


# Each opcode's handler; named after pickletools' opcode names.
def _op_mark(m: _Machine) -> None:
    m.metastack.append(m.stack)
    m.stack = []


def _stop(m: _Machine) -> None:  # handled in the loop
    raise AssertionError


def _op_pop(m: _Machine) -> None:
    if m.stack:
        m.stack.pop()
    else:
        m.pop_mark()


def _op_pop_mark(m: _Machine) -> None:
    m.pop_mark()


def _op_dup(m: _Machine) -> None:
    m.stack.append(m.top())


def _op_float(m: _Machine) -> None:
    m.stack.append(float(m.readline()))


def _op_int(m: _Machine) -> None:
    line = m.readline()
    if line == b"00":
        m.stack.append(False)
    elif line == b"01":
        m.stack.append(True)
    else:
        m.stack.append(int(line, 0))


def _op_long(m: _Machine) -> None:
    m.stack.append(_int_line(m))


def _op_string(m: _Machine) -> None:
    line = m.readline().rstrip(b"\r")
    if len(line) < 2 or line[0] != line[-1] or line[:1] not in (b'"', b"'"):
        raise _Refused("STRING opcode argument is not a quoted string")
    m.stack.append(codecs.escape_decode(line[1:-1])[0].decode("latin1"))


def _op_unicode(m: _Machine) -> None:
    m.stack.append(m.readline().decode("raw-unicode-escape"))


def _read_len(m: _Machine, fmt: str, size: int) -> int:
    n = m.unpack(fmt, size)
    if n < 0 or n > len(m.data) - m.pos:
        raise _Refused("a length runs past the end of the data (truncated file)")
    return n


def _op_binstring(m: _Machine) -> None:
    m.stack.append(m.read(_read_len(m, "<i", 4)).decode("latin1"))


def _op_short_binstring(m: _Machine) -> None:
    m.stack.append(m.read(_read_len(m, "<B", 1)).decode("latin1"))


def _op_binunicode(m: _Machine, fmt: str = "<I", size: int = 4) -> None:
    m.stack.append(m.read(_read_len(m, fmt, size)).decode("utf-8", "surrogatepass"))


def _op_short_binunicode(m: _Machine) -> None:
    _op_binunicode(m, "<B", 1)


def _op_binunicode8(m: _Machine) -> None:
    _op_binunicode(m, "<Q", 8)


def _op_binbytes(m: _Machine) -> None:
    m.stack.append(m.read(_read_len(m, "<I", 4)))


def _op_short_binbytes(m: _Machine) -> None:
    m.stack.append(m.read(_read_len(m, "<B", 1)))


def _op_binbytes8(m: _Machine) -> None:
    m.stack.append(m.read(_read_len(m, "<Q", 8)))


def _op_bytearray8(m: _Machine) -> None:
    m.stack.append(bytearray(m.read(_read_len(m, "<Q", 8))))


def _refuse(what: str) -> Any:
    def handler(m: _Machine) -> None:
        raise _Refused(f"it uses {what}, which plain data never needs")

    return handler


def _const(value: Any) -> Any:
    def handler(m: _Machine) -> None:
        m.stack.append(value)

    return handler


def _op_binint(m: _Machine) -> None:
    m.stack.append(m.unpack("<i", 4))


def _op_binint1(m: _Machine) -> None:
    m.stack.append(m.read(1)[0])


def _op_binint2(m: _Machine) -> None:
    m.stack.append(m.unpack("<H", 2))


def _op_long1(m: _Machine) -> None:
    m.stack.append(int.from_bytes(m.read(_read_len(m, "<B", 1)), "little", signed=True))


def _op_long4(m: _Machine) -> None:
    m.stack.append(int.from_bytes(m.read(_read_len(m, "<i", 4)), "little", signed=True))


def _op_binfloat(m: _Machine) -> None:
    m.stack.append(m.unpack(">d", 8))


def _op_proto(m: _Machine) -> None:
    proto = m.read(1)[0]
    if proto > 5:
        raise _Refused(f"unsupported pickle protocol {proto}")
    m.proto = proto


def _op_frame(m: _Machine) -> None:
    _read_len(m, "<Q", 8)  # a frame only announces how much follows


def _op_empty_list(m: _Machine) -> None:
    m.stack.append([])


def _op_empty_dict(m: _Machine) -> None:
    m.stack.append({})


def _op_empty_set(m: _Machine) -> None:
    m.stack.append(set())


def _op_empty_tuple(m: _Machine) -> None:
    m.stack.append(())


def _op_tuple(m: _Machine) -> None:
    items = m.pop_mark()  # before naming m.stack: pop_mark replaces it
    m.stack.append(m.make_tuple(items))


def _tuple_n(n: int) -> Any:
    def handler(m: _Machine) -> None:
        if len(m.stack) < n:
            raise _Refused(f"TUPLE{n} needs {n} values on the stack")
        items = m.stack[-n:]
        del m.stack[-n:]
        m.stack.append(m.make_tuple(items))

    return handler


def _op_list(m: _Machine) -> None:
    items = [_plain(x, "a list") for x in m.pop_mark()]
    m.stack.append(items)


def _setitems(m: _Machine, target: Any, items: list[Any]) -> None:
    if not isinstance(target, dict):
        raise _Refused(f"SETITEM on a {type(target).__name__}, not a dict")
    if len(items) % 2:
        raise _Refused("SETITEMS with an odd number of values")
    simple = _SIMPLE_KEYS
    for i in range(0, len(items), 2):
        key, value = items[i], items[i + 1]
        if type(key) not in simple:
            _plain(key, "a dict key")
            _check_key(key, "a dict key")
        target[key] = _plain(value, "a dict")


def _op_dict(m: _Machine) -> None:
    d: dict = {}
    _setitems(m, d, m.pop_mark())
    m.stack.append(d)


def _op_setitem(m: _Machine) -> None:
    value = m.pop()
    key = m.pop()
    _setitems(m, m.top(), [key, value])


def _op_setitems(m: _Machine) -> None:
    items = m.pop_mark()
    _setitems(m, m.top(), items)


def _op_append(m: _Machine) -> None:
    value = m.pop()
    target = m.top()
    if not isinstance(target, list):
        raise _Refused(f"APPEND to a {type(target).__name__}, not a list")
    target.append(_plain(value, "a list"))


def _op_appends(m: _Machine) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, list):
        raise _Refused(f"APPENDS to a {type(target).__name__}, not a list")
    target.extend(_plain(x, "a list") for x in items)


def _op_additems(m: _Machine) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, set):
        raise _Refused(f"ADDITEMS to a {type(target).__name__}, not a set")
    for x in items:
        _plain(x, "a set")
        _check_key(x, "a set item")
        target.add(x)


def _op_frozenset(m: _Machine) -> None:
    items = m.pop_mark()
    for x in items:
        _plain(x, "a frozenset")
        _check_key(x, "a frozenset item")
    m.stack.append(frozenset(items))


def _op_get(m: _Machine) -> None:
    m.get(_int_line(m))


def _op_binget(m: _Machine) -> None:
    if m.pos >= len(m.data):
        raise _Refused("the data ends in the middle of an opcode (truncated file)")
    m.pos += 1
    m.get(m.data[m.pos - 1])


def _op_long_binget(m: _Machine) -> None:
    m.get(m.unpack("<I", 4))


def _op_put(m: _Machine) -> None:
    key = _int_line(m)
    if key < 0:
        raise _Refused("negative PUT argument")
    m.put(key)


def _op_binput(m: _Machine) -> None:
    m.put(m.read(1)[0])


def _op_long_binput(m: _Machine) -> None:
    m.put(m.unpack("<I", 4))


def _op_memoize(m: _Machine) -> None:
    m.put(len(m.memo))


def _op_global(m: _Machine) -> None:
    module = _text_line(m)
    name = _text_line(m)
    m.stack.append(_find_global(module, name))


def _op_stack_global(m: _Machine) -> None:
    name = m.pop()
    module = m.pop()
    m.stack.append(_find_global(module, name))


def _op_reduce(m: _Machine) -> None:
    args = m.pop()
    func = m.pop()
    m.stack.append(_call(func, args))


def _op_newobj(m: _Machine) -> None:
    args = m.pop()
    cls = m.pop()
    m.stack.append(_new(cls, args))


def _op_newobj_ex(m: _Machine) -> None:
    kwargs = m.pop()
    args = m.pop()
    cls = m.pop()
    if kwargs != {} or not isinstance(kwargs, dict):
        raise _Refused("NEWOBJ_EX with keyword arguments")
    m.stack.append(_new(cls, args))


def _op_inst(m: _Machine) -> None:
    cls = _find_global(_text_line(m, "ascii"), _text_line(m, "ascii"))
    value = _new(cls, m.make_tuple(m.pop_mark()))
    m.stack.append(value)


def _op_obj(m: _Machine) -> None:
    items = m.pop_mark()
    if not items:
        raise _Refused("OBJ without a class")
    m.stack.append(_new(items[0], m.make_tuple(items[1:])))


def _op_build(m: _Machine) -> None:
    state = m.pop()
    target = m.top()
    if isinstance(target, _DtypeStub):
        target.build(state)
        return
    if isinstance(target, (_ArrayStub, _RecordStub)):
        m.finish(target, target.build(state))
        return
    what = f"the name {target!r}" if isinstance(target, _Global) else \
        f"a {type(target).__name__}"
    raise _Refused(f"BUILD (__setstate__) on {what}; only numpy arrays, numpy dtypes and "
                   "TrainingTuple records the reader builds itself take a state")


_OPS: dict[bytes, Any] = {
    pickle.MARK: _op_mark, pickle.STOP: _stop, pickle.POP: _op_pop,
    pickle.POP_MARK: _op_pop_mark, pickle.DUP: _op_dup, pickle.FLOAT: _op_float,
    pickle.INT: _op_int, pickle.BININT: _op_binint, pickle.BININT1: _op_binint1,
    pickle.LONG: _op_long, pickle.BININT2: _op_binint2, pickle.NONE: _const(None),
    pickle.PERSID: _refuse("a persistent id"), pickle.BINPERSID: _refuse("a persistent id"),
    pickle.REDUCE: _op_reduce, pickle.STRING: _op_string, pickle.BINSTRING: _op_binstring,
    pickle.SHORT_BINSTRING: _op_short_binstring, pickle.UNICODE: _op_unicode,
    pickle.BINUNICODE: _op_binunicode, pickle.APPEND: _op_append, pickle.BUILD: _op_build,
    pickle.GLOBAL: _op_global, pickle.DICT: _op_dict, pickle.EMPTY_DICT: _op_empty_dict,
    pickle.APPENDS: _op_appends, pickle.GET: _op_get, pickle.BINGET: _op_binget,
    pickle.INST: _op_inst, pickle.LONG_BINGET: _op_long_binget, pickle.LIST: _op_list,
    pickle.EMPTY_LIST: _op_empty_list, pickle.OBJ: _op_obj, pickle.PUT: _op_put,
    pickle.BINPUT: _op_binput, pickle.LONG_BINPUT: _op_long_binput,
    pickle.SETITEM: _op_setitem, pickle.TUPLE: _op_tuple, pickle.EMPTY_TUPLE: _op_empty_tuple,
    pickle.SETITEMS: _op_setitems, pickle.BINFLOAT: _op_binfloat,
    pickle.PROTO: _op_proto, pickle.NEWOBJ: _op_newobj,
    pickle.EXT1: _refuse("an extension code"), pickle.EXT2: _refuse("an extension code"),
    pickle.EXT4: _refuse("an extension code"), pickle.TUPLE1: _tuple_n(1),
    pickle.TUPLE2: _tuple_n(2), pickle.TUPLE3: _tuple_n(3), pickle.NEWTRUE: _const(True),
    pickle.NEWFALSE: _const(False), pickle.LONG1: _op_long1, pickle.LONG4: _op_long4,
    pickle.BINBYTES: _op_binbytes, pickle.SHORT_BINBYTES: _op_short_binbytes,
    pickle.SHORT_BINUNICODE: _op_short_binunicode, pickle.BINUNICODE8: _op_binunicode8,
    pickle.BINBYTES8: _op_binbytes8, pickle.EMPTY_SET: _op_empty_set,
    pickle.ADDITEMS: _op_additems, pickle.FROZENSET: _op_frozenset,
    pickle.NEWOBJ_EX: _op_newobj_ex, pickle.STACK_GLOBAL: _op_stack_global,
    pickle.MEMOIZE: _op_memoize, pickle.FRAME: _op_frame, pickle.BYTEARRAY8: _op_bytearray8,
    pickle.NEXT_BUFFER: _refuse("an out-of-band buffer"),
    pickle.READONLY_BUFFER: _refuse("an out-of-band buffer"),
}
_DISPATCH: dict[int, Any] = {code[0]: handler for code, handler in _OPS.items()}


# --------------------------------------------------------------------------- entry points
_ADMITS = ("only containers, numbers, strings, numeric numpy arrays and TrainingTuple records "
           "are admitted")


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data`, admitting plain data only; `source` names the file in errors.

    Whatever goes wrong (a refused name, a truncated or corrupt stream, and whatever Python
    raises underneath, RecursionError and MemoryError included) is one DataFormatError.
    """
    try:
        if not isinstance(data, (bytes, bytearray)):
            raise _Refused(f"expected bytes, got {type(data).__name__}")
        return _Machine(bytes(data)).run()
    except _Refused as exc:
        message = str(exc)
    except Exception as exc:  # noqa: BLE001 - any failure of hostile bytes is a format error
        detail = str(exc).splitlines()[0] if str(exc) else ""
        message = f"corrupt pickle data ({type(exc).__name__}{': ' + detail if detail else ''})"
    raise DataFormatError(f"{source}: refused to unpickle: {_clip(message)} ({_ADMITS})")


def safe_load(path: str | Path) -> Any:
    """`safe_loads` of a file: a regular file of at most MAX_PICKLE_BYTES, checked by stat
    before anything is read (a FIFO or /dev/zero would never end)."""
    path = Path(path)
    return safe_loads(read_regular_file(path, MAX_PICKLE_BYTES, "pickle"), str(path))


class _CompatiblePickler(pickle._Pickler):  # the pure-Python pickler lets us name globals
    """Writes globals under the names the original tools import.

    `TrainingTuple` becomes `datasets.oxford.TrainingTuple` (MinkLoc3D's class) and numpy arrays use
    `numpy.core.multiarray._reconstruct`, which numpy 1.x and 2.x both resolve.
    """

    _RENAMES = {
        TrainingTuple: ("datasets.oxford", "TrainingTuple"),
    }

    def save_global(self, obj: Any, name: str | None = None) -> None:
        target = self._RENAMES.get(obj)
        if target is None and getattr(obj, "__name__", None) in ("_reconstruct", "scalar"):
            module = getattr(obj, "__module__", "")
            if module.startswith(("numpy._core", "numpy.core")):
                target = ("numpy.core.multiarray", obj.__name__)
        if target is None:
            super().save_global(obj, name)
            return
        module, qualname = target
        self.save(module)
        self.save(qualname)
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def safe_dumps(obj: Any) -> bytes:
    buf = io.BytesIO()
    _CompatiblePickler(buf, protocol=4).dump(obj)
    return buf.getvalue()


def safe_dump(obj: Any, path: str | Path) -> None:
    """Pickle `obj` to `path` atomically, readable by the original tools."""
    write_bytes_atomic(path, safe_dumps(obj))
