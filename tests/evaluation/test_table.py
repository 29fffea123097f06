"""The per-query table: validation, CSV round trip, concatenation."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from ualpr.errors import DataFormatError
from ualpr.evaluation.table import QueryTable, concat, error_types


def sample_table(n: int = 7, seed: int = 0, name: str = "oxford") -> QueryTable:
    rng = np.random.default_rng(seed)
    correct = rng.random(n) < 0.6
    has = correct | (rng.random(n) < 0.7)
    return QueryTable(
        set_name=np.full(n, name), protocol=np.full(n, "cross_run"),
        db_run=rng.integers(0, 3, n), query_run=rng.integers(-1, 3, n),
        query_index=np.arange(n), query_path=[f"oxford/r,un/{i}.bin" for i in range(n)],
        num_database=rng.integers(1, 500, n), top1_index=rng.integers(0, 50, n),
        top1_path=[f'db "quoted" {i}.bin' for i in range(n)],
        top1_distance_m=rng.random(n) * 100, correct=correct, has_true_match=has,
        first_correct_rank=np.where(correct, 0, rng.integers(-1, 25, n)),
        uncertainty=rng.normal(size=n) / 3, uncertainty_similarity=-rng.random(n),
        error_type=error_types(correct, has),
    )


def assert_tables_equal(a: QueryTable, b: QueryTable) -> None:
    for name in QueryTable.columns():
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype.kind == y.dtype.kind, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_csv_round_trip_is_exact(tmp_path):
    table = sample_table()
    table.to_csv(tmp_path / "q.csv")
    back = QueryTable.from_csv(tmp_path / "q.csv")
    assert_tables_equal(table, back)
    assert back.correct.dtype == bool and back.db_run.dtype == np.int64
    assert not list(tmp_path.glob(".tmp-*"))
    header = (tmp_path / "q.csv").read_text().splitlines()[0]
    assert header.split(",") == QueryTable.columns()


def test_empty_table_round_trip(tmp_path):
    QueryTable.empty().to_csv(tmp_path / "e.csv")
    back = QueryTable.from_csv(tmp_path / "e.csv")
    assert len(back) == 0 and back.uncertainty.dtype == np.float64


def test_error_types():
    got = error_types(np.array([True, False, False]), np.array([True, True, False]))
    assert got.tolist() == ["correct", "incorrect_match", "no_match"]


def test_lengths_and_error_types_validated():
    t = sample_table()
    cols = {name: getattr(t, name) for name in QueryTable.columns()}
    with pytest.raises(ValueError, match="rows"):
        QueryTable(**{**cols, "correct": cols["correct"][:-1]})
    with pytest.raises(ValueError, match="error_type"):
        QueryTable(**{**cols, "error_type": np.full(len(t), "wrong")})


def test_from_csv_reports_missing_columns_and_bad_values(tmp_path):
    sample_table().to_csv(tmp_path / "q.csv")
    text = (tmp_path / "q.csv").read_text()
    (tmp_path / "bad.csv").write_text(text.replace("uncertainty_similarity", "other", 1))
    with pytest.raises(DataFormatError, match="bad.csv: missing column.*uncertainty_similarity"):
        QueryTable.from_csv(tmp_path / "bad.csv")
    rows = list(csv.reader(io.StringIO(text)))
    rows[1][QueryTable.columns().index("correct")] = "maybe"
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    (tmp_path / "val.csv").write_text(buf.getvalue())
    with pytest.raises(DataFormatError, match="column correct"):
        QueryTable.from_csv(tmp_path / "val.csv")


def test_concat_and_select():
    a, b = sample_table(5, 1, "a"), sample_table(3, 2, "b")
    both = concat([a, b])
    assert len(both) == 8 and both.set_name.tolist() == ["a"] * 5 + ["b"] * 3
    assert_tables_equal(both.select(np.arange(5)), a)
    assert len(concat([])) == 0


def test_pair_ids():
    t = sample_table(20, 3)
    ids = t.pair_ids()
    pairs = sorted({(int(m), int(n)) for m, n in zip(t.db_run, t.query_run, strict=True)})
    assert ids.max() + 1 == len(pairs)
    for r in range(len(t)):
        assert pairs[ids[r]] == (t.db_run[r], t.query_run[r])
