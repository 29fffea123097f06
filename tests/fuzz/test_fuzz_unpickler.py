"""Fuzzing the safe unpickler: real pickles of generated data round-trip exactly; mutated
pickles, generated opcode programs and random bytes are parsed or refused as one
DataFormatError, and never run code (every program may name os.system, eval, ...)."""

from __future__ import annotations

import math
import pickle
import struct
import sys
import types

import numpy as np
import pytest
from fuzzing import UNPICKLER, WORK, count, mutated, outcome
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from ualpr.data.safe_pickle import TrainingTuple, safe_loads
from ualpr.errors import DataFormatError

pytestmark = pytest.mark.fuzz

MARKER = WORK / "code-ran"
COMMAND = f"touch {MARKER}"

NUMERIC = st.sampled_from(["b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4",
                           "f8", "c8", "c16"])
DTYPES = st.tuples(NUMERIC, st.sampled_from("<>")).map(
    lambda t: np.dtype(t[0]) if np.dtype(t[0]).itemsize == 1 else np.dtype(t[0]).newbyteorder(t[1]))
ARRAYS = DTYPES.flatmap(lambda dtype: hnp.arrays(
    dtype, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)))
LEAVES = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=8),
    st.binary(max_size=8), st.complex_numbers(allow_nan=False), ARRAYS,
    NUMERIC.map(lambda code: np.zeros(1, code)[0]),
)
HASHABLE = st.one_of(st.none(), st.booleans(), st.integers(), st.text(max_size=6),
                     st.tuples(st.integers(), st.text(max_size=3)))
DATA = st.recursive(LEAVES, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.tuples(inner, inner),
    st.dictionaries(HASHABLE, inner, max_size=4), st.frozensets(HASHABLE, max_size=3),
    st.sets(HASHABLE, max_size=3)), max_leaves=12)


def same(a, b) -> bool:
    """Deep equality where NaN equals NaN and arrays compare by dtype, shape and values."""
    if isinstance(b, np.ndarray):
        return (type(a) is np.ndarray and a.dtype == b.dtype and a.shape == b.shape
                and np.array_equal(a, b, equal_nan=b.dtype.kind in "fc"))
    if isinstance(b, np.generic):
        return type(a) is type(b) and (a == b or (np.isnan(a) and np.isnan(b)))
    if isinstance(b, float):
        return type(a) is float and (a == b or (math.isnan(a) and math.isnan(b)))
    if isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(b, dict):
        return type(a) is dict and a.keys() == b.keys() and all(same(a[k], b[k]) for k in b)
    return type(a) is type(b) and a == b


@UNPICKLER
@given(DATA, st.integers(0, 5))
def test_real_pickles_of_plain_data_round_trip(obj, protocol):
    count("unpickler.round_trip")
    assert same(safe_loads(pickle.dumps(obj, protocol=protocol)), obj)


def _seed_pickles() -> list[bytes]:
    """Real pickles to mutate: evaluation entries, arrays, MinkLoc3D records, all protocols."""
    module = types.ModuleType("datasets.oxford")

    class Record:
        def __init__(self, **fields):
            self.__dict__.update(fields)

    Record.__module__, Record.__qualname__, Record.__name__ = ("datasets.oxford",
                                                               "TrainingTuple", "TrainingTuple")
    module.TrainingTuple = Record
    sys.modules.setdefault("datasets", types.ModuleType("datasets"))
    sys.modules["datasets.oxford"] = module
    try:
        rec = Record(id=0, timestamp=5, rel_scan_filepath="a/0.bin",
                     positives=np.array([1, 2]), non_negatives=np.arange(4),
                     position=np.array([1.5, 2.5]))
        objects = [
            [{0: {"query": "a/0.bin", "northing": 1.0, "easting": np.float64(2.0), 1: [0, 3]}}],
            {0: rec, 1: rec},
            {"a": np.arange(6, dtype=">f4").reshape(2, 3), "b": np.asfortranarray(np.eye(2)),
             "s": {1, 2}, "t": (b"x", None, True, 2 ** 70)},
        ]
        return [pickle.dumps(o, protocol=p) for o in objects for p in range(6)]
    finally:
        del sys.modules["datasets.oxford"]


SEEDS = _seed_pickles()


@UNPICKLER
@given(st.sampled_from(SEEDS).flatmap(mutated))
def test_mutated_real_pickles_are_parsed_or_refused(data):
    outcome("unpickler.mutated", lambda: safe_loads(data, "fuzz.pickle"), "fuzz.pickle")


# --------------------------------------------------------------------------- opcode programs
NAMES = [("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
         ("numpy._core.numeric", "_frombuffer"), ("numpy", "ndarray"), ("numpy", "dtype"),
         ("_codecs", "encode"), ("builtins", "set"), ("__builtin__", "frozenset"),
         ("builtins", "bytearray"), ("builtins", "object"), ("copyreg", "_reconstructor"),
         ("collections", "OrderedDict"), ("datasets.oxford", "TrainingTuple"),
         ("datasets.base_datasets", "TrainingTuple"),
         ("os", "system"), ("posix", "system"), ("builtins", "eval"), ("builtins", "exec"),
         ("builtins", "getattr"), ("builtins", "__import__"), ("subprocess", "call"),
         ("pickle", "loads"), ("numpy", "load"), ("builtins", "open"), ("io", "open"),
         ("functools", "partial"), ("operator", "attrgetter"), ("ualpr.fileio", "atomic_path")]
STRINGS = ["f8", "<i8", "b", "O", "M8", "U3", "latin1", "C", "F", "query", "id", "__eq__",
           COMMAND, f"open({str(MARKER)!r}, 'w')", "os", "system", "<", ">", "|"]


def _u(text: str) -> bytes:
    raw = text.encode("utf-8", "surrogatepass")
    return pickle.SHORT_BINUNICODE + bytes([len(raw)]) + raw


def instruction() -> st.SearchStrategy[bytes]:
    plain = st.sampled_from([
        pickle.MARK, pickle.POP, pickle.POP_MARK, pickle.DUP, pickle.NONE, pickle.NEWTRUE,
        pickle.NEWFALSE, pickle.EMPTY_LIST, pickle.EMPTY_DICT, pickle.EMPTY_TUPLE,
        pickle.EMPTY_SET, pickle.APPEND, pickle.APPENDS, pickle.SETITEM, pickle.SETITEMS,
        pickle.ADDITEMS, pickle.FROZENSET, pickle.TUPLE, pickle.TUPLE1, pickle.TUPLE2,
        pickle.TUPLE3, pickle.LIST, pickle.DICT, pickle.REDUCE, pickle.BUILD, pickle.NEWOBJ,
        pickle.NEWOBJ_EX, pickle.STACK_GLOBAL, pickle.MEMOIZE, pickle.OBJ, pickle.NEXT_BUFFER,
        pickle.READONLY_BUFFER, pickle.BINPERSID, pickle.STOP])
    return st.one_of(
        plain, plain, plain,
        st.integers(0, 255).map(lambda v: pickle.BININT1 + bytes([v])),
        st.integers(-2 ** 31, 2 ** 31 - 1).map(lambda v: pickle.BININT + struct.pack("<i", v)),
        st.integers(-2 ** 70, 2 ** 70).map(lambda v: pickle.LONG1 + bytes([9])
                                           + v.to_bytes(9, "little", signed=True)),
        st.floats().map(lambda v: pickle.BINFLOAT + struct.pack(">d", v)),
        st.sampled_from(STRINGS).map(_u),
        st.binary(max_size=16).map(lambda b: pickle.SHORT_BINBYTES + bytes([len(b)]) + b),
        st.binary(max_size=16).map(lambda b: pickle.BYTEARRAY8 + struct.pack("<Q", len(b)) + b),
        st.integers(0, 8).map(lambda k: pickle.BINGET + bytes([k])),
        st.integers(0, 8).map(lambda k: pickle.BINPUT + bytes([k])),
        st.sampled_from(NAMES).map(lambda n: pickle.GLOBAL + f"{n[0]}\n{n[1]}\n".encode()),
        st.sampled_from(NAMES).map(lambda n: _u(n[0]) + _u(n[1]) + pickle.STACK_GLOBAL),
        st.sampled_from(NAMES).map(lambda n: pickle.MARK + b"i" + f"{n[0]}\n{n[1]}\n".encode()),
        st.sampled_from([b"I01\n", b"I00\n", b"I-5\n", b"L12L\n", b"F1.5\n", b"Fnan\n",
                         b"S'abc'\n", b"S'\\x\n", b"Vx\\u00e9\n", b"g0\n", b"p3\n", b"P9\n",
                         b"\x80\x02", b"\x80\x05", b"\x80\x07", b"\x95" + b"\x05" + b"\0" * 7,
                         b"\x82\x01", b"\x8b\xff\xff\xff\xff", b"X\x03\x00\x00\x00\xed\xa0\x80"]),
        st.sampled_from(SEEDS).map(lambda s: s[2:-1]),  # a whole real pickle's body
    )


PROGRAMS = st.lists(instruction(), max_size=30).map(lambda parts: b"".join(parts) + b".")


@UNPICKLER
@given(PROGRAMS)
@example(b"cos\nsystem\n(" + _u(COMMAND) + b"tR.")
@example(b"\x80\x04" + _u("builtins") + _u("getattr") + b"\x93" + _u("builtins") + _u("eval")
         + b"\x93\x86R.")
@example(b"cnumpy\ndtype\n(" + _u("M8") + b"\x89\x88tR(K\x04" + _u("<") + b"N(" + _u("a")
         + _u("b") + b"tNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00Ntb.")
@example(b"\x80\x04" + _u("datasets.oxford") + _u("TrainingTuple") + b"\x93N}" + _u("__eq__")
         + _u("x") + b"s\x86b.")
def test_generated_opcode_programs_never_run_code(data):
    MARKER.unlink(missing_ok=True)
    result = outcome("unpickler.programs", lambda: safe_loads(data, "fuzz.pickle"),
                     "fuzz.pickle")
    assert not MARKER.exists(), "a pickle ran code"
    assert TrainingTuple(0, 0, "a") == TrainingTuple(0, 0, "a")  # the class is untouched
    if not isinstance(result, DataFormatError):
        _only_plain(result)


def _only_plain(obj) -> None:
    """A parsed result holds plain data, numeric arrays and our records, nothing else."""
    todo, seen = [obj], set()
    while todo:
        item = todo.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, dict):
            todo += [*item.keys(), *item.values()]
        elif isinstance(item, (list, tuple, set, frozenset)):
            assert type(item) in (list, tuple, set, frozenset)
            todo += list(item)
        elif isinstance(item, TrainingTuple):
            todo += list(vars(item).values())
        elif isinstance(item, (np.ndarray, np.generic)):
            assert item.dtype.kind in "biufc" and type(item).__module__ == "numpy"
        else:
            assert type(item) in (type(None), bool, int, float, complex, str, bytes,
                                  bytearray), type(item)


@UNPICKLER
@given(st.binary(max_size=64))
def test_random_bytes_are_refused_or_plain(data):
    result = outcome("unpickler.bytes", lambda: safe_loads(data, "fuzz.pickle"), "fuzz.pickle")
    if not isinstance(result, DataFormatError):
        _only_plain(result)
