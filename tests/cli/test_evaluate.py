"""`ualpr evaluate` end to end on tiny in-code sets, and every kind of bad input."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from ualpr import __version__
from ualpr.cli import main
from ualpr.data.build import build_insession_set, write_insession_set
from ualpr.data.safe_pickle import safe_dump
from ualpr.data.sets import Submap
from ualpr.evaluation.protocols import summarize
from ualpr.evaluation.table import QueryTable


def write_descriptors(path: Path, paths: list[str], members: int = 2, dim: int = 8,
                      seed: int = 0, **extra: np.ndarray) -> np.ndarray:
    desc = np.random.default_rng(seed).normal(size=(members, len(paths), dim)).astype(np.float32)
    np.savez(path, paths=np.array(paths), descriptors=desc, **extra)
    return desc


def cross_args(ds, descriptors: Path, out: Path, *more: str) -> list[str]:
    return ["evaluate", "--database-pickle", str(ds.database_pickle), "--query-pickle",
            str(ds.query_pickle), "--descriptors", str(descriptors), "--out", str(out), *more]


def run_error(capsys, argv: list[str]) -> str:
    """Run the CLI expecting a user error: exit 2, one line on stderr, no traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ualpr evaluate: error: ") and err.count("\n") == 1
    assert "Traceback" not in err
    return err


def test_cross_run_outputs(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    out = tmp_path / "out"
    assert main(cross_args(ds, tmp_path / "d.npz", out, "--root", str(ds.root))) == 0
    printed = capsys.readouterr().out
    assert "toy (cross-run)" in printed and "recall@1" in printed and "auroc" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("recall@1", "recall@5", "recall@1%", "auroc", "auer", "aupr", "num_queries",
                "num_pairs", "auroc_similarity", "auer_released", "fpr@95tpr"):
        assert key in metrics
    assert metrics["num_pairs"] == 6 and metrics["protocol"] == "cross_run"
    table = QueryTable.from_csv(out / "queries.csv")
    assert len(table) == metrics["num_queries"]
    # every metric comes from the table alone
    again = json.loads(json.dumps(summarize(table)).replace("NaN", "null"))
    assert {k: metrics[k] for k in again} == again
    config = json.loads((out / "config.json").read_text())
    assert config["ualpr_version"] == __version__
    assert config["arguments"]["descriptors"] == str(tmp_path / "d.npz")


def test_intervals_are_written_printed_and_reproducible_from_the_table(pnv_dataset, tmp_path,
                                                                       capsys):
    ds = pnv_dataset
    write_descriptors(tmp_path / "d.npz", ds.set.paths(), seed=3)
    out = tmp_path / "out"
    assert main(cross_args(ds, tmp_path / "d.npz", out, "--bootstrap", "400",
                           "--bootstrap-seed", "5")) == 0
    printed = capsys.readouterr().out
    assert "95% CI" in printed and "paired bootstrap, 400 resamples" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["bootstrap_resamples"] == 400 and metrics["bootstrap_units"] == 18
    for key in ("recall@1", "auroc", "auer", "auroc_similarity", "auer_similarity"):
        lo, hi = metrics[f"{key}_ci"]
        assert lo <= metrics[key] <= hi, key
    # offline: the per-query table alone gives the same intervals
    from ualpr.evaluation.bootstrap import BootstrapOptions, summary_intervals

    again = summary_intervals(QueryTable.from_csv(out / "queries.csv"),
                              BootstrapOptions(resamples=400, seed=5))
    assert again["auroc_ci"] == pytest.approx(metrics["auroc_ci"])
    assert again["recall@1_ci"] == pytest.approx(metrics["recall@1_ci"])
    assert main(cross_args(ds, tmp_path / "d.npz", tmp_path / "none", "--bootstrap", "0")) == 0
    assert "auroc_ci" not in json.loads((tmp_path / "none" / "metrics.json").read_text())
    run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "x", "--block-seconds",
                                 "-1"))


def test_cross_run_without_submaps_on_disk(pnv_dataset, tmp_path):
    """Descriptors from another framework need no submaps: without --root nothing is read."""
    ds = pnv_dataset
    write_descriptors(tmp_path / "d.npz", ds.set.paths(), members=1)
    for rel in ds.set.paths():
        (ds.root / rel).unlink()
    assert main(cross_args(ds, tmp_path / "d.npz", tmp_path / "out")) == 0


def test_descriptor_order_does_not_matter(pnv_dataset, tmp_path):
    ds = pnv_dataset
    paths = ds.set.paths()
    desc = write_descriptors(tmp_path / "a.npz", paths)
    perm = np.random.default_rng(1).permutation(len(paths))
    np.savez(tmp_path / "b.npz", paths=np.array(paths)[perm], descriptors=desc[:, perm])
    assert main(cross_args(ds, tmp_path / "a.npz", tmp_path / "oa")) == 0
    assert main(cross_args(ds, tmp_path / "b.npz", tmp_path / "ob")) == 0
    a = json.loads((tmp_path / "oa" / "metrics.json").read_text())
    b = json.loads((tmp_path / "ob" / "metrics.json").read_text())
    assert a == b


def dcc_like(root: Path) -> Path:
    xy = [(0, 0), (100, 0), (200, 0), (300, 0), (400, 0), (500, 0), (400, 3), (300, 3),
          (200, 3), (0, 400), (0, 500), (0, 600)]
    scans = [Submap(f"DCC_03/Ouster/{1566535000 + 20 * k}000000000.npy", float(n), float(e),
                    1566535000.0 + 20 * k) for k, (n, e) in enumerate(xy)]
    return write_insession_set(build_insession_set("DCC_03", root, scans), root)


@pytest.mark.parametrize("boundary,revisits", [("paper", 1), ("released", 2)])
def test_insession_outputs(tmp_path, capsys, boundary, revisits):
    pickle_path = dcc_like(tmp_path)
    paths = [f"DCC_03/Ouster/{1566535000 + 20 * k}000000000.npy" for k in range(12)]
    rng = np.random.default_rng(0)
    write_descriptors(tmp_path / "s.npz", paths, members=1,
                      variance=rng.random((12, 8)).astype(np.float32))
    out = tmp_path / boundary
    assert main(["evaluate", "--insession-pickle", str(pickle_path), "--descriptors",
                 str(tmp_path / "s.npz"), "--method", "stun", "--out", str(out),
                 "--boundary", boundary]) == 0
    assert "DCC_03 (in-session)" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_queries"] == 7 and metrics["num_pairs"] == 1
    assert metrics["num_no_match"] == 7 - revisits
    table = QueryTable.from_csv(out / "queries.csv")
    assert (table.query_run == -1).all()
    # with a variance, the native uncertainty is the query's mean variance
    stored = np.load(tmp_path / "s.npz")["variance"].mean(axis=1)
    np.testing.assert_allclose(table.uncertainty, stored[table.query_index], rtol=1e-6)
    assert metrics["auroc"] is None or isinstance(metrics["auroc"], float)


def test_fixture_sets_evaluate(fixtures_dir, tmp_path):
    tiny = fixtures_dir / "pointnetvlad_tiny"
    from ualpr.data.sets import load_cross_run_set, load_insession_set

    s = load_cross_run_set(tiny / "tiny_evaluation_database.pickle",
                           tiny / "tiny_evaluation_query.pickle")
    write_descriptors(tmp_path / "d.npz", s.paths())
    assert main(["evaluate", "--database-pickle", str(tiny / "tiny_evaluation_database.pickle"),
                 "--query-pickle", str(tiny / "tiny_evaluation_query.pickle"), "--descriptors",
                 str(tmp_path / "d.npz"), "--out", str(tmp_path / "c"), "--root",
                 str(tiny)]) == 0
    assert json.loads((tmp_path / "c" / "metrics.json").read_text())["num_queries"] == 24
    ins = load_insession_set(tiny / "DCC_03_evaluation_database.pickle")
    write_descriptors(tmp_path / "s.npz", ins.paths())
    assert main(["evaluate", "--insession-pickle", str(tiny / "DCC_03_evaluation_database.pickle"),
                 "--descriptors", str(tmp_path / "s.npz"), "--out", str(tmp_path / "i"),
                 "--boundary", "released"]) == 0
    metrics = json.loads((tmp_path / "i" / "metrics.json").read_text())
    assert metrics["num_queries"] == 7 and metrics["num_no_match"] == 5  # the fixture's README


# --------------------------------------------------------------------------- bad input
def test_bin_of_wrong_size(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    victim = ds.root / ds.set.paths()[3]
    victim.write_bytes(victim.read_bytes()[:-8])
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o",
                                       "--root", str(ds.root)))
    assert str(victim) in err and "98304 bytes" in err and "98296" in err


def test_missing_submap_file(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    victim = ds.root / ds.set.paths()[-1]
    victim.unlink()
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o",
                                       "--root", str(ds.root)))
    assert str(victim) in err and "not found" in err


@pytest.mark.parametrize("bad,message", [
    ({"not": "a list"}, "expected a non-empty list"),
    ([[1, 2, 3]], "run 0 is a list, not a dict"),
    ([{0: {"query": "a.bin"}}], "lacks 'query', 'northing' or 'easting'"),
    ([{0: {"query": "a.bin", "northing": "north", "easting": 1.0}}], "numbers"),
])
def test_pickle_of_wrong_shape(pnv_dataset, tmp_path, capsys, bad, message):
    ds = pnv_dataset
    safe_dump(bad, ds.database_pickle)
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert str(ds.database_pickle) in err and message in err


def test_query_pickle_positives_not_a_list(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    raw = pickle.loads(ds.query_pickle.read_bytes())
    raw[0][0][1] = 7
    safe_dump(raw, ds.query_pickle)
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert str(ds.query_pickle) in err and "not a list" in err


def test_empty_run(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    raw = pickle.loads(ds.database_pickle.read_bytes())
    raw[1] = {}
    safe_dump(raw, ds.database_pickle)
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert str(ds.database_pickle) in err and "run 1 is empty" in err


def test_pickle_that_runs_code(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    ds.query_pickle.write_bytes(pickle.dumps([Exploit()]))
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert str(ds.query_pickle) in err and "refused to unpickle" in err and "open" in err
    assert not marker.exists()


def test_descriptor_paths_do_not_match(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    paths = ds.set.paths()
    write_descriptors(tmp_path / "d.npz", paths[:-2])
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert str(tmp_path / "d.npz") in err
    assert f"2 of the set's {len(paths)} submap paths" in err
    assert f"holds {len(paths) - 2} paths" in err and repr(paths[-2]) in err


def test_nan_descriptors(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    paths = ds.set.paths()
    desc = np.ones((2, len(paths), 4), np.float32)
    desc[1, 5, 2] = np.nan
    np.savez(tmp_path / "d.npz", paths=np.array(paths), descriptors=desc)
    err = run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o"))
    assert "NaN or inf for 1 of" in err and repr(paths[5]) in err


@pytest.mark.parametrize("arrays,message", [
    ({"descriptors": np.zeros((3, 4), np.float32)}, "lacks array(s) paths"),
    ({"paths": np.array(["a", "b", "c"]), "descriptors": np.zeros((2, 4), np.float32)},
     "3 paths but 2 descriptors"),
    ({"paths": np.array(["a"]), "descriptors": np.zeros((1, 4), np.int64)}, "must be float"),
    ({"paths": np.array(["a", "a"]), "descriptors": np.zeros((2, 4), np.float32)},
     "appears 2 times"),
    ({"paths": np.array(["a"]), "descriptors": np.zeros((1, 4), np.float32),
      "variance": -np.ones((1, 4), np.float32)}, "negative"),
])
def test_malformed_descriptor_files(pnv_dataset, tmp_path, capsys, arrays, message):
    np.savez(tmp_path / "d.npz", **arrays)
    err = run_error(capsys, cross_args(pnv_dataset, tmp_path / "d.npz", tmp_path / "o"))
    assert str(tmp_path / "d.npz") in err and message in err


def test_descriptor_paths_as_objects_are_refused(pnv_dataset, tmp_path, capsys):
    paths = np.array(pnv_dataset.set.paths(), dtype=object)
    np.savez(tmp_path / "d.npz", paths=paths, descriptors=np.zeros((len(paths), 4), np.float32))
    err = run_error(capsys, cross_args(pnv_dataset, tmp_path / "d.npz", tmp_path / "o"))
    assert "Python objects" in err


def test_not_an_npz_and_missing_file(pnv_dataset, tmp_path, capsys):
    (tmp_path / "d.npz").write_text("hello")
    err = run_error(capsys, cross_args(pnv_dataset, tmp_path / "d.npz", tmp_path / "o"))
    assert "not a readable .npz" in err
    err = run_error(capsys, cross_args(pnv_dataset, tmp_path / "none.npz", tmp_path / "o"))
    assert "descriptor file not found" in err


def test_set_options_checked(pnv_dataset, tmp_path, capsys):
    ds = pnv_dataset
    write_descriptors(tmp_path / "d.npz", ds.set.paths())
    base = ["evaluate", "--descriptors", str(tmp_path / "d.npz"), "--out", str(tmp_path / "o")]
    assert "no benchmark set" in run_error(capsys, base)
    assert "needs both" in run_error(capsys, base + ["--database-pickle",
                                                     str(ds.database_pickle)])
    assert "either" in run_error(capsys, cross_args(ds, tmp_path / "d.npz", tmp_path / "o",
                                                    "--insession-pickle", "x.pickle"))


def test_a_variance_means_what_the_named_method_says(tmp_path, capsys):
    """A descriptor file's variance is STUN's mean variance or PPE's MLS input, never guessed."""
    pickle_path = dcc_like(tmp_path)
    paths = [f"DCC_03/Ouster/{1566535000 + 20 * k}000000000.npy" for k in range(12)]
    rng = np.random.default_rng(1)
    write_descriptors(tmp_path / "s.npz", paths, members=1,
                      variance=rng.random((12, 8)).astype(np.float32) + 0.1)
    base = ["evaluate", "--insession-pickle", str(pickle_path), "--descriptors",
            str(tmp_path / "s.npz"), "--bootstrap", "0"]
    err = run_error(capsys, [*base, "--out", str(tmp_path / "none")])
    assert "--method stun" in err and "--method ppe" in err
    for method in ("stun", "ppe", "standard"):
        assert main([*base, "--method", method, "--out", str(tmp_path / method)]) == 0
    t = {m: QueryTable.from_csv(tmp_path / m / "queries.csv") for m in ("stun", "ppe",
                                                                         "standard")}
    np.testing.assert_array_equal(t["standard"].uncertainty, t["standard"].uncertainty_similarity)
    assert not np.allclose(t["stun"].uncertainty, t["ppe"].uncertainty)
    assert not np.allclose(t["stun"].uncertainty, t["stun"].uncertainty_similarity)
    # a method whose matching needs its networks cannot score a file
    write_descriptors(tmp_path / "plain.npz", paths, members=1)
    err = run_error(capsys, ["evaluate", "--insession-pickle", str(pickle_path), "--descriptors",
                             str(tmp_path / "plain.npz"), "--method", "distilled", "--out",
                             str(tmp_path / "d")])
    assert "distilled" in err and "networks" in err
    err = run_error(capsys, ["evaluate", "--insession-pickle", str(pickle_path), "--descriptors",
                             str(tmp_path / "plain.npz"), "--method", "ppe", "--out",
                             str(tmp_path / "p")])
    assert "'variance'" in err
