"""Fuzzing the benchmark format readers: submaps (.bin, .npy), location CSVs, evaluation and
training pickles, descriptor files and per-query tables. Each generated file is parsed or
refused with a UalprError naming it."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from fuzzing import count, mutated, outcome, scratch, text_cell
from hypothesis import given
from hypothesis import strategies as st

from ualpr.benchmark.combine import read_csv_table
from ualpr.data.formats import (
    BIN_BYTES,
    is_insession_pickle,
    load_submap_xyz,
    read_cross_run_pickles,
    read_insession_pickle,
    read_locations_csv,
    read_training_pickle,
)
from ualpr.data.safe_pickle import TrainingTuple, safe_dumps
from ualpr.errors import UalprError
from ualpr.evaluation.descriptor_file import check_informative, read_descriptor_file
from ualpr.evaluation.table import QueryTable

pytestmark = pytest.mark.fuzz

SPECIAL = [0.0, -0.0, 1.0, -1.0, 2.0, np.nan, np.inf, -np.inf, 1e308, 5e-324]


@given(st.sampled_from([0, 1, 8, BIN_BYTES - 8, BIN_BYTES, BIN_BYTES + 1, BIN_BYTES + 24]),
       st.lists(st.tuples(st.integers(0, 4096 * 3 - 1), st.sampled_from(SPECIAL)), max_size=4),
       st.sampled_from([".bin", ".npy"]))
def test_submap_files(size, values, suffix):
    folder = scratch("submap")
    path = folder / f"1400505893170765{suffix}"
    points = np.random.default_rng(size).uniform(-1, 1, 4096 * 3)
    for i, v in values:
        points[i] = v
    if suffix == ".bin":
        raw = points.astype("<f8").tobytes()
        path.write_bytes((raw + b"\0" * 64)[:size])
    else:
        buf = io.BytesIO()
        np.save(buf, points.reshape(-1, 3)[: size // 24])
        path.write_bytes(buf.getvalue())
    result = outcome("formats.submap", lambda: load_submap_xyz(path), path)
    if not isinstance(result, UalprError):
        assert result.dtype == np.float32 and result.ndim == 2 and result.shape[1] == 3


NPY_SEEDS = []
for array in (np.ones((5, 3)), np.arange(8, dtype=">f4").reshape(2, 4), np.zeros((0, 4)),
              np.asfortranarray(np.ones((3, 4))), np.array([[1, 2, 3]], np.int16)):
    buf = io.BytesIO()
    np.save(buf, array)
    NPY_SEEDS.append(buf.getvalue())
HEADERS = st.fixed_dictionaries({
    "descr": st.sampled_from(["'<f8'", "'>f4'", "'|b1'", "'<i8'", "'O'", "'<U4'", "'|V8'",
                              "'<M8[s]'", "[('x', '<f4')]", "'<f8,'", "zz", "'<c16'"]),
    "fortran_order": st.sampled_from(["False", "True", "1", "'x'"]),
    "shape": st.sampled_from(["(5, 3)", "(10**12, 3)", "(1000000000000, 3)", "(-1, 3)", "()",
                              "(5,)", "(0, 4)", "(3, 'a')", "[5, 3]", "(" + "(" * 60 + ")"]),
})


@given(st.one_of(st.sampled_from(NPY_SEEDS).flatmap(mutated),
                 st.tuples(HEADERS, st.binary(max_size=200)).map(
                     lambda t: _npy(t[0], t[1]))))
def test_npy_headers_and_data(data):
    folder = scratch("npy")
    path = folder / "1566535000000000000.npy"
    path.write_bytes(data)
    outcome("formats.npy", lambda: load_submap_xyz(path), path)


def _npy(header: dict, body: bytes) -> bytes:
    text = "{" + ", ".join(f"'{k}': {v}" for k, v in header.items()) + ", }"
    raw = text.encode("latin1")
    raw += b" " * (-(len(raw) + 11) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(raw).to_bytes(2, "little") + raw + body


CSV_HEADERS = st.sampled_from(["timestamp,northing,easting", "timestamp,northing", "",
                               "northing,easting,timestamp,extra", "timestamp;northing;easting",
                               "\ufefftimestamp,northing,easting", "timestamp, northing, easting"])


@given(CSV_HEADERS, st.lists(st.lists(text_cell(), min_size=0, max_size=5), max_size=6),
       st.sampled_from(["\n", "\r\n"]))
def test_location_csvs(header, rows, newline):
    path = scratch("csv") / "pointcloud_locations_20m.csv"
    text = newline.join([header, *(",".join(r) for r in rows)]) + newline
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    result = outcome("formats.csv", lambda: read_locations_csv(path), path)
    if not isinstance(result, UalprError):
        assert result.timestamps.dtype == np.int64
        assert np.isfinite(result.northing).all() and np.isfinite(result.easting).all()


# --------------------------------------------------------------------------- pickles
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.integers(-2 ** 70, 2 ** 70), st.booleans(),
                    st.sampled_from([np.float64(1.5), np.int64(3), np.bool_(True)]))
PATHS = st.one_of(st.sampled_from(["oxford/r/1.bin", "a.npy", "", "a\0b", "\ud800.bin",
                                   "../x.bin", "/abs/x.bin", "x" * 5000]),
                  st.text(max_size=12))
VALUES = st.one_of(NUMBERS, PATHS, st.none(), st.lists(st.integers(-3, 5), max_size=4),
                   st.just(np.array([0, 1])), st.just(np.array([0.5])),
                   st.just(np.zeros((2, 2), np.int64)))
KEYS = st.one_of(st.integers(-1, 5), st.sampled_from(["query", "northing", "easting",
                                                      "timestamp", "positives", "negatives"]),
                 st.booleans(), st.just(np.int64(0)), st.floats(0, 3))


def entry() -> st.SearchStrategy[dict]:
    good = st.fixed_dictionaries({"query": PATHS, "northing": NUMBERS, "easting": NUMBERS,
                                  "timestamp": NUMBERS},
                                 optional={"positives": VALUES, "negatives": VALUES,
                                           0: VALUES, 1: VALUES, 2: VALUES})
    return st.one_of(good, good, st.dictionaries(KEYS, VALUES, max_size=5), VALUES)


def runs() -> st.SearchStrategy:
    return st.one_of(st.lists(st.dictionaries(st.integers(0, 3), entry(), max_size=3),
                              max_size=3),
                     st.dictionaries(KEYS, entry(), max_size=3), VALUES)


def record() -> st.SearchStrategy:
    def make(fields: dict) -> TrainingTuple:
        t = TrainingTuple(0, 0, "")
        t.__dict__.update(fields)
        return t

    return st.fixed_dictionaries({"id": VALUES, "timestamp": VALUES, "rel_scan_filepath": PATHS,
                                  "positives": VALUES, "non_negatives": VALUES,
                                  "position": VALUES}).map(make)


@given(runs(), runs())
def test_cross_run_pickles(database, queries):
    folder = scratch("cross")
    db, q = folder / "x_evaluation_database.pickle", folder / "x_evaluation_query.pickle"
    db.write_bytes(safe_dumps(database))
    q.write_bytes(safe_dumps(queries))
    count("formats.cross_run")
    try:
        read_cross_run_pickles(db, q)
    except UalprError as exc:
        assert str(db) in str(exc) or str(q) in str(exc), exc


@given(st.one_of(st.dictionaries(st.one_of(st.integers(0, 4), KEYS), entry(), max_size=4),
                 runs()))
def test_insession_pickles(obj):
    path = scratch("insession") / "s_evaluation_database.pickle"
    path.write_bytes(safe_dumps(obj))
    outcome("formats.insession", lambda: read_insession_pickle(path), path)
    outcome("formats.insession", lambda: is_insession_pickle(path), path, counted=False)


@given(st.dictionaries(st.one_of(st.integers(0, 3), KEYS),
                       st.one_of(record(), entry(), VALUES), max_size=4))
def test_training_pickles(obj):
    path = scratch("training") / "training_queries_x.pickle"
    path.write_bytes(safe_dumps(obj))
    result = outcome("formats.training", lambda: read_training_pickle(path), path)
    if not isinstance(result, UalprError):
        n = len(result)
        for t in result.values():
            assert t.positives.dtype == np.int64 and t.non_negatives.dtype == np.int64
            assert ((t.positives >= 0) & (t.positives < n)).all()
            assert isinstance(t.rel_scan_filepath, str) and t.position.shape == (2,)


# --------------------------------------------------------------------------- descriptor files
ARRAY_CHOICES = st.sampled_from([
    np.array(["a.bin", "b.bin", "c.bin"]), np.array([b"a.bin", b"b.bin", b"c.bin"]),
    np.array(["a.bin", "a.bin", "c.bin"]), np.array([1, 2, 3]), np.array("a.bin"),
    np.random.default_rng(0).normal(size=(2, 3, 4)).astype(np.float32),
    np.zeros((3, 4), np.float32), np.ones((1, 3, 4)), np.full((3, 4), np.nan),
    np.zeros((3, 0)), np.zeros((0, 3, 4)), np.arange(12).reshape(3, 4), -np.ones((3, 4)),
    np.array([[1e38, 1e38, 1e38, 1e38]] * 3, np.float32),
])


@given(st.dictionaries(st.sampled_from(["paths", "descriptors", "variance", "other"]),
                       ARRAY_CHOICES, max_size=4),
       st.booleans(), st.integers(0, 3))
def test_descriptor_files(arrays, compressed, edits):
    path = scratch("npz") / "D.npz"
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    data = buf.getvalue()
    if edits:
        data = _flip(data, edits)
    path.write_bytes(data)

    def read():
        paths, emb = read_descriptor_file(path)
        check_informative(path, emb)
        return paths

    outcome("formats.descriptors", read, path)


def _flip(data: bytes, seed: int) -> bytes:
    """A few deterministic byte flips (hypothesis drives `seed`): zip CRCs, sizes, headers."""
    rng = np.random.default_rng(seed * 7919 + len(data))
    out = bytearray(data)
    for pos in rng.integers(0, len(out), size=seed):
        out[pos] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)


def _table_text() -> str:
    cols = QueryTable.columns()
    row = {"set_name": "s", "protocol": "cross_run", "db_run": "0", "query_run": "1",
           "query_index": "0", "query_path": "a.bin", "num_database": "3", "top1_index": "1",
           "top1_path": "b.bin", "top1_distance_m": "2.5", "correct": "true",
           "has_true_match": "true", "first_correct_rank": "0", "uncertainty": "0.1",
           "uncertainty_similarity": "-0.9", "error_type": "correct"}
    return ",".join(cols) + "\n" + "\n".join(",".join(row.get(c, "0") for c in cols)
                                             for _ in range(3)) + "\n"


TABLE = _table_text().encode()


@given(mutated(TABLE, 6))
def test_per_query_tables(data):
    path = scratch("table") / "queries.csv"
    path.write_bytes(data)
    outcome("formats.table", lambda: QueryTable.from_csv(path), path)
    outcome("formats.table", lambda: read_csv_table(path), path, counted=False)


@given(st.binary(max_size=300))
def test_zip_bytes_as_descriptor_file(data):
    path = scratch("zipbytes") / "D.npz"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("paths.npy", data)
        z.writestr("descriptors.npy", data[::-1])
    path.write_bytes(buf.getvalue())
    outcome("formats.descriptors", lambda: read_descriptor_file(path), path)
