"""The safe unpickler: real pickles of every protocol load; crafted malicious ones are refused.

Every refusal is a `DataFormatError` naming the file, never an exception of its own and never a
crash; the malicious cases below are named regression cases of issue 15.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import sys
import types

import numpy as np
import pytest

from ualpr.data.formats import read_training_pickle
from ualpr.data.safe_pickle import TRAINING_TUPLE_FIELDS, TrainingTuple, safe_load, safe_loads
from ualpr.errors import DataFormatError

ARRAYS = [
    np.arange(5), np.arange(6, dtype=">f4").reshape(2, 3), np.asfortranarray(np.ones((3, 2))),
    np.ones((4, 4))[:, ::2], np.array(3.5), np.zeros((0, 3)), np.array([True, False]),
    np.arange(4, dtype=np.uint16), np.array([1 + 2j], np.complex64), np.arange(8, dtype=np.int8),
    np.linspace(0, 1, 7, dtype=np.float16), np.arange(24, dtype="<i8").reshape(2, 3, 4),
]
SCALARS = [np.float64(2.5), np.int64(-3), np.bool_(True), np.float32(0.25), np.uint8(7)]


def _same(a, b) -> None:
    assert type(a) is type(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("protocol", range(6))
def test_every_protocol_round_trips_plain_data_and_arrays(protocol):
    obj = {"arrays": ARRAYS, "scalars": SCALARS, 1: (1, 2.5, "x", b"b", b"", None, True),
           "set": {1, 2}, "frozen": frozenset({3}), "bytes": bytearray(b"xy"), "c": 3 + 4j,
           "big": 2 ** 100, "neg": -2 ** 70, (1, "k"): [[], {}], "nan": float("nan")}
    out = safe_loads(pickle.dumps(obj, protocol=protocol))
    assert out.keys() == obj.keys()
    for a, b in zip(out["arrays"] + out["scalars"], obj["arrays"] + obj["scalars"]):
        _same(a, b)
    for a in out["arrays"]:
        assert a.flags.writeable and a.flags.owndata
    for key in (1, "set", "frozen", "bytes", "c", "big", "neg", (1, "k")):
        assert out[key] == obj[key]
    assert np.isnan(out["nan"])


def test_shared_references_stay_shared():
    inner = [1, 2]
    arr = np.arange(3)
    out = safe_loads(pickle.dumps({"a": inner, "b": inner, "x": arr, "y": arr}, protocol=4))
    assert out["a"] is out["b"] and out["x"] is out["y"]


class _Numpy1Pickler(pickle._Pickler):
    """Writes numpy's globals under numpy 1.x's module names (numpy.core.*), as files written
    with numpy 1.x name them, in whatever protocol."""

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", "") or ""
        if not module.startswith("numpy._core"):
            return super().save_global(obj, name)
        module = module.replace("numpy._core", "numpy.core")
        name = name or obj.__name__
        if self.proto >= 4:
            self.save(module)
            self.save(name)
            self.write(pickle.STACK_GLOBAL)
        else:
            self.write(pickle.GLOBAL + f"{module}\n{name}\n".encode())
        self.memoize(obj)

    dispatch = {**pickle._Pickler.dispatch, types.FunctionType: save_global}


@pytest.mark.parametrize("protocol", range(6))
def test_numpy_1x_module_names_in_every_protocol(protocol):
    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=protocol).dump({"a": ARRAYS, "s": SCALARS})
    data = buf.getvalue()
    assert b"numpy.core." in data and b"numpy._core" not in data
    out = safe_loads(data)
    for a, b in zip(out["a"] + out["s"], ARRAYS + SCALARS):
        _same(a, b)


def _minkloc_module(monkeypatch, name: str):
    """MinkLoc3D's TrainingTuple, a plain class in `datasets.<name>`."""

    class TrainingTuple:  # noqa: F811 - the original's name
        def __init__(self, id, timestamp, rel_scan_filepath, positives, non_negatives,
                     position):
            self.id, self.timestamp = id, timestamp
            self.rel_scan_filepath = rel_scan_filepath
            self.positives, self.non_negatives, self.position = (positives, non_negatives,
                                                                 position)

    module = types.ModuleType(f"datasets.{name}")
    TrainingTuple.__module__, TrainingTuple.__qualname__ = module.__name__, "TrainingTuple"
    module.TrainingTuple = TrainingTuple
    monkeypatch.setitem(sys.modules, "datasets", types.ModuleType("datasets"))
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return TrainingTuple


@pytest.mark.parametrize("protocol", range(6))
@pytest.mark.parametrize("module", ["oxford", "base_datasets"])
def test_minkloc3d_training_pickles_of_every_protocol(monkeypatch, tmp_path, protocol, module):
    cls = _minkloc_module(monkeypatch, module)
    tuples = {i: cls(i, 1400505893170765 + i, f"oxford/r/{i}.bin",
                     np.array([j for j in range(4) if j != i], np.int64),
                     np.arange(4, dtype=np.int64), np.array([5735700.0 + i, 619900.0]))
              for i in range(4)}
    path = tmp_path / "training_queries_x.pickle"
    path.write_bytes(pickle.dumps(tuples, protocol=protocol))  # MinkLoc3D: HIGHEST_PROTOCOL
    back = read_training_pickle(path)
    assert sorted(back) == [0, 1, 2, 3]
    assert back[2].positives.tolist() == [0, 1, 3] and back[3].timestamp == 1400505893170768
    np.testing.assert_array_equal(back[1].position, [5735701.0, 619900.0])


def test_namedtuple_style_records_from_their_fields(monkeypatch):
    """A record whose class pickles its six fields as constructor arguments (NEWOBJ)."""
    from collections import namedtuple

    nt = namedtuple("TrainingTuple", TRAINING_TUPLE_FIELDS)
    nt.__module__ = "datasets.oxford"
    mod = types.ModuleType("datasets.oxford")
    mod.TrainingTuple = nt
    monkeypatch.setitem(sys.modules, "datasets", types.ModuleType("datasets"))
    monkeypatch.setitem(sys.modules, "datasets.oxford", mod)
    data = pickle.dumps({0: nt(0, 5, "a.bin", np.zeros(0, np.int64), np.array([0]),
                               np.zeros(2))}, protocol=4)
    out = safe_loads(data)
    assert isinstance(out[0], TrainingTuple) and out[0].rel_scan_filepath == "a.bin"


# --------------------------------------------------------------------------- malicious pickles
class _Reduce:
    def __init__(self, *reduced):
        self.reduced = reduced

    def __reduce__(self):
        return self.reduced


def _exploits(marker: str) -> dict[str, bytes]:
    """Named malicious pickles; each would create `marker` if it ran."""
    import subprocess

    cmd = f"touch {marker}"
    getattr_chain = (pickle.GLOBAL + b"builtins\ngetattr\n" + pickle.MARK
                     + pickle.GLOBAL + b"builtins\n__import__\n" + pickle.MARK
                     + b"Vos\n" + pickle.TUPLE + pickle.REDUCE + b"Vsystem\n" + pickle.TUPLE
                     + pickle.REDUCE + pickle.MARK + f"V{cmd}\n".encode() + pickle.TUPLE
                     + pickle.REDUCE + pickle.STOP)
    return {
        "os.system": pickle.dumps({0: _Reduce(os.system, (cmd,))}),
        "eval": pickle.dumps([_Reduce(eval, (f"__import__('os').system({cmd!r})",))]),
        "exec": pickle.dumps(_Reduce(exec, (f"open({marker!r}, 'w')",)), protocol=0),
        "subprocess": pickle.dumps(_Reduce(subprocess.call, (["touch", marker],)), protocol=5),
        "getattr_chain": getattr_chain,
        "inst_opcode": b"(S'" + cmd.encode() + b"'\nios\nsystem\n.",
        "obj_opcode": b"(cos\nsystem\nS'" + cmd.encode() + b"'\no.",
        "nested_pickle_loads": pickle.dumps(_Reduce(pickle.loads, (pickle.dumps(
            _Reduce(os.system, (cmd,))),))),
        "stack_global_posix": b"\x80\x04\x8c\x05posix\x8c\x06system\x93"
                              + pickle.SHORT_BINUNICODE + bytes([len(cmd)]) + cmd.encode()
                              + b"\x85R.",
    }


@pytest.mark.parametrize("name", list(_exploits("x")))
def test_code_execution_is_refused_before_anything_runs(tmp_path, name):
    marker = tmp_path / "ran"
    data = _exploits(str(marker))[name]
    path = tmp_path / f"{name}.pickle"
    path.write_bytes(data)
    with pytest.raises(DataFormatError, match=rf"{name}\.pickle: refused to unpickle: "):
        safe_load(path)
    assert not marker.exists()


def test_the_refusal_names_the_callable(tmp_path):
    with pytest.raises(DataFormatError, match=r"it asks for posix\.system, which is not plain"):
        safe_loads(pickle.dumps({0: _Reduce(os.system, ("true",))}), "evil.pickle")
    with pytest.raises(DataFormatError, match=r"builtins\.getattr"):
        safe_loads(_exploits("x")["getattr_chain"])


def _dtype_build(spec: bytes, state: bytes) -> bytes:
    """numpy.dtype(spec) followed by BUILD with a crafted state (protocol 2)."""
    return (b"\x80\x02cnumpy\ndtype\n" + pickle.SHORT_BINUNICODE + bytes([len(spec)]) + spec
            + b"\x89\x88\x87R" + state + b"b.")


def test_datetime_dtype_given_field_names_is_refused_without_a_crash():
    """Issue 15: 70 bytes that crashed the interpreter inside the old unpickler: a datetime
    dtype whose BUILD state gives it field names (numpy's __setstate__ then corrupts memory)."""
    state = (b"(K\x04X\x01\x00\x00\x00<N(X\x01\x00\x00\x00aX\x01\x00\x00\x00btNJ\xff\xff\xff"
             b"\xffJ\xff\xff\xff\xffK\x00(N(C\x01sK\x01K\x01K\x01ttt")
    data = _dtype_build(b"M8", state)
    with pytest.raises(DataFormatError, match="M8.* is not a numeric dtype"):
        safe_loads(data)
    # a numeric dtype with the same state is refused at BUILD: names are never admitted
    with pytest.raises(DataFormatError, match="fields or a subarray"):
        safe_loads(_dtype_build(b"f8", state))


def test_a_bare_dtype_or_its_state_twice_is_refused():
    state = b"(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00t"
    with pytest.raises(DataFormatError, match="the result holds an object still under"):
        safe_loads(_dtype_build(b"f8", state))
    with pytest.raises(DataFormatError, match="state is given twice"):
        safe_loads(_dtype_build(b"f8", state + b"b" + state))


@pytest.mark.parametrize("array", [
    np.array([{"a": 1}], dtype=object),
    np.array(["text"]),
    np.array([b"raw"]),
    np.zeros(2, dtype=[("x", "f4"), ("y", "i4")]),
    np.array(["2020-01-01"], dtype="datetime64[D]"),
    np.zeros(2, dtype="V4"),
])
@pytest.mark.parametrize("protocol", [2, 5])
def test_non_numeric_arrays_are_refused(array, protocol):
    with pytest.raises(DataFormatError, match="refused to unpickle"):
        safe_loads(pickle.dumps(array, protocol=protocol))


def test_object_typecode_in_reconstruct_is_refused():
    """Issue 15: `_reconstruct`'s typecode was never checked, so a pickle could build an
    object array and fill it with anything."""
    good = pickle.dumps(np.arange(3), protocol=2)
    bad = good.replace(b"X\x01\x00\x00\x00b", b"X\x01\x00\x00\x00O", 1)
    assert bad != good
    with pytest.raises(DataFormatError, match="numpy dtype 'O' is not a numeric dtype"):
        safe_loads(bad)


def test_build_on_a_class_cannot_rewrite_training_tuple():
    """Issue 15: BUILD on the class object set attributes on our TrainingTuple for the rest of
    the process (here it would replace __eq__ and the field defaults)."""
    before = dict(vars(TrainingTuple))
    data = (b"\x80\x04\x8c\x0fdatasets.oxford\x8c\rTrainingTuple\x93N}\x8c\x06__eq__"
            b"\x8c\x05owned\x73\x86b.")
    with pytest.raises(DataFormatError, match=r"BUILD \(__setstate__\) on the name "
                                              r"datasets\.oxford\.TrainingTuple"):
        safe_loads(data)
    assert dict(vars(TrainingTuple)) == before
    assert TrainingTuple(0, 0, "a") == TrainingTuple(0, 0, "a")


@pytest.mark.parametrize("target", [b"cnumpy\ndtype\n", b"c_codecs\nencode\n",
                                    b"cbuiltins\nset\n", b"ccopyreg\n_reconstructor\n"])
def test_build_on_functions_and_classes_is_refused(target):
    data = b"\x80\x02" + target + b"}X\x01\x00\x00\x00aK\x01sb."
    with pytest.raises(DataFormatError, match=r"BUILD \(__setstate__\) on the name"):
        safe_loads(data)


def test_build_on_plain_data_is_refused():
    with pytest.raises(DataFormatError, match=r"BUILD \(__setstate__\) on a dict"):
        safe_loads(b"\x80\x02}}b.")


def test_record_fields_are_exactly_training_tuple_s():
    cls = b"\x80\x04\x8c\x0fdatasets.oxford\x8c\rTrainingTuple\x93)\x81"
    state = b"}(\x8c\x02idK\x00\x8c\x09__class__K\x01ub."
    with pytest.raises(DataFormatError, match=r"TrainingTuple with fields \['__class__', 'id'\]"):
        safe_loads(cls + state)


def test_unfinished_objects_never_enter_containers():
    # an array from _reconstruct appended to a list before its BUILD gave it its data
    data = (b"\x80\x02]cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b"
            b"\x87Ra.")
    with pytest.raises(DataFormatError, match="a list holds an object still under construction"):
        safe_loads(data)
    with pytest.raises(DataFormatError, match="a list holds the name numpy.ndarray"):
        safe_loads(b"\x80\x02]cnumpy\nndarray\na.")


@pytest.mark.parametrize("data,message", [
    (b"\x80\x02(K\x01K\x02Q.", "persistent id"),
    (b"\x80\x02P0\n.", "persistent id"),
    (b"\x80\x02\x82\x01.", "extension code"),
    (b"\x80\x05\x97.", "out-of-band buffer"),
    (b"\x80\x05\x96\x01\x00\x00\x00\x00\x00\x00\x00a\x98.", "out-of-band buffer"),
    (b"\x80\x06K\x01.", "unsupported pickle protocol 6"),
    (b"\x80\x02K\x01", "before its STOP"),
    (b"\x80\x02X\xff\xff\x00\x00ab.", "truncated"),
    (b"\x80\x02h\x05.", "memo entry 5 is used before it is defined"),
    (b"\x80\x02e.", "needs a MARK"),
    (b"\x80\x02.", "stack is empty"),
    (b"\xff.", "unknown opcode"),
    (b"I99999999999999999999999999999999999999999999999\n.", None),  # a big int is data
    (b"I" + b"9" * 5000 + b"\n.", "corrupt pickle data"),  # past int's digit limit
    (b"S'abc\n.", "not a quoted string"),
    (b"\x80\x02}]K\x01s.", "a dict key of type list"),
])
def test_broken_streams_are_one_data_format_error(data, message):
    if message is None:
        assert safe_loads(data) == int("9" * 47)
        return
    with pytest.raises(DataFormatError, match=message):
        safe_loads(data, "f.pickle")


def _shaped_array(shape: tuple, raw: bytes, dtype: bytes = b"f8") -> bytes:
    """A protocol-2 numpy array pickle with a chosen shape and data."""
    dims = b"".join(b"J" + struct.pack("<i", d) if d < 2 ** 31 else
                    b"\x8a\x08" + struct.pack("<q", d) for d in shape)
    return (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85"
            b"C\x01b\x87R(K\x01(" + dims + b"tcnumpy\ndtype\nX" + struct.pack("<I", len(dtype))
            + dtype + b"\x89\x88\x87R(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff"
            b"\xff\xffK\x00tb\x89B" + struct.pack("<I", len(raw)) + raw + b"tb.")


def test_array_shapes_must_match_their_data():
    np.testing.assert_array_equal(safe_loads(_shaped_array((2,), b"\x00" * 16)), [0.0, 0.0])
    for shape, raw in [((3,), b"\x00" * 16), ((10 ** 12,), b""), ((2 ** 40, 2 ** 40), b"")]:
        with pytest.raises(DataFormatError, match="needs|too large"):
            safe_loads(_shaped_array(shape, raw))
    with pytest.raises(DataFormatError, match="shape"):
        safe_loads(_shaped_array((1,) * 40, b"\x00" * 8))


@pytest.mark.parametrize("make", [
    lambda n: b"\x80\x02" + b"]" * n + b"a" * (n - 1) + b".",  # lists in lists
    lambda n: b"\x80\x02K\x00" + b"\x85" * n + b".",  # tuples in tuples
    lambda n: b"\x80\x02}K\x00" + b"\x85" * n + b"K\x01s.",  # a deep tuple as a dict key
    lambda n: b"\x80\x02" + b"(" * n + b".",  # marks without end
])
def test_deep_nesting_is_refused_without_recursion(make):
    with pytest.raises(DataFormatError, match="refused to unpickle"):
        safe_loads(make(200_000))


def test_every_truncation_of_a_real_pickle_is_a_format_error():
    data = pickle.dumps({0: {"query": "a.bin", "positives": np.arange(3), "x": [1.5, None]}},
                        protocol=5)
    for n in range(len(data)):
        with pytest.raises(DataFormatError):
            safe_loads(data[:n])


def test_files_that_are_not_pickles(tmp_path):
    with pytest.raises(DataFormatError, match="not found"):
        safe_load(tmp_path / "missing.pickle")
    with pytest.raises(DataFormatError, match="is a folder"):
        safe_load(tmp_path)
    fifo = tmp_path / "fifo.pickle"
    os.mkfifo(fifo)
    with pytest.raises(DataFormatError, match="not a regular file"):
        safe_load(fifo)  # reading it would block for ever
    (tmp_path / "text.pickle").write_text("query,northing\n")
    with pytest.raises(DataFormatError, match="text.pickle: refused to unpickle"):
        safe_load(tmp_path / "text.pickle")
