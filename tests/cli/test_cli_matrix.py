"""Every sub-command against each kind of bad input of issue 15: exit code 2 and exactly one
line on stderr naming the culprit (the file or the option), never a traceback, a crash, or a
silent success. The CLI runs in-process (`ualpr.cli.main`), so the matrix costs seconds.

CI runs as root, where chmod does not make a folder unwritable: an unwritable `--out` is a path
under a regular file.
"""

from __future__ import annotations

import json
import os
import pickle
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from ualpr.cli import main
from ualpr.data.build import build_cross_run_set, build_training_tuples, write_cross_run_set
from ualpr.data.formats import (
    Locations,
    write_locations_csv,
    write_pointnetvlad_bin,
    write_training_pickle,
)
from ualpr.data.sets import Submap

REPO = Path(__file__).resolve().parents[2]
TINY = {"seed": 7, "device": "cpu", "data": {"training_set": "tiny"},
        "model": {"name": "pointnetvlad", "kwargs": {
            "feature_size": 16, "clusters": 4, "output_dim": 8,
            "input_transform": False, "feature_transform": False, "dropout": 0.1}},
        "train": {"epochs": 1, "batch_size": 8, "lr": 1e-3},
        "keep_checkpoints": None, "tensorboard": False}

# The 70-byte pickle of issue 15 that crashed the interpreter inside the old unpickler: a
# datetime dtype whose BUILD state gives it field names.
SEGFAULT = (b"\x80\x02cnumpy\ndtype\n\x8c\x02M8\x89\x88\x87R(K\x04\x8c\x01<N(\x8c\x01a\x8c\x01b"
            b"tNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00(N(C\x01sK\x01K\x01K\x01tttb.")


class _System:
    def __reduce__(self):
        return (os.system, ("touch /tmp/ualpr-matrix-ran",))


EVIL = pickle.dumps([{0: _System()}])


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> dict[str, Path]:
    """A tiny benchmark folder (3 runs x 6 submaps), descriptors, a training config and a
    trained standard run; the files each case breaks are copies."""
    root = tmp_path_factory.mktemp("matrix")
    data = root / "data"
    rng = np.random.default_rng(0)
    runs = []
    for r in range(3):
        run = f"oxford/2015-0{r + 1}-01-00-00-00"
        ts = 1400000000000000 + r * 10 ** 10 + np.arange(6) * 2_000_000
        north = 5735700.0 + 12.0 * np.arange(6) + rng.normal(0, 2, 6)
        east = 619900.0 + rng.normal(0, 2, 6)
        for t in ts:
            write_pointnetvlad_bin(data / run / "pointcloud_20m" / f"{t}.bin",
                                   rng.uniform(-1, 1, (4096, 3)))
        write_locations_csv(data / run / "pointcloud_locations_20m.csv",
                            Locations(ts.astype(np.int64), north, east))
        runs.append([Submap(f"{run}/pointcloud_20m/{t}.bin", float(n), float(e))
                     for t, n, e in zip(ts, north, east)])
    s = build_cross_run_set("toy", data, runs)
    db, q = write_cross_run_set(s, data)
    paths = s.paths()
    np.savez(root / "D.npz", paths=np.array(paths),
             descriptors=rng.normal(size=(len(paths), 8)).astype(np.float32))
    pool = [sm for run in runs for sm in run]
    write_training_pickle(data / "training_queries_tiny.pickle",
                          build_training_tuples(pool, 10.0, 50.0))
    lonely = build_training_tuples(pool, 10.0, 50.0)
    for t in lonely.values():
        t.positives = np.zeros(0, np.int64)
    lonely_data = root / "lonely"
    lonely_data.mkdir()
    write_training_pickle(lonely_data / "training_queries_tiny.pickle", lonely)
    (lonely_data / "oxford").symlink_to(data / "oxford")
    (root / "train.yaml").write_text(yaml.safe_dump(TINY))
    run = root / "standard"
    assert main(["train", "--config", str(root / "train.yaml"), "--data", str(data),
                 "--out", str(run), "--no-progress"]) == 0
    (root / "file").write_text("a regular file")
    return {"root": root, "data": data, "db": db, "q": q, "lonely": lonely_data, "run": run,
            "config": root / "train.yaml", "file": root / "file", "descriptors": root / "D.npz"}


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def _eval_args(b, descriptors=None, db=None, out=None, *more: str) -> list[str]:
    return ["evaluate", "--database-pickle", str(db or b["db"]), "--query-pickle", str(b["q"]),
            "--descriptors", str(descriptors or b["descriptors"]),
            "--out", str(out or b["root"] / "eval"), *more]


def _descriptors(b, tmp: Path, values: np.ndarray | float) -> Path:
    paths = np.load(b["descriptors"])["paths"]
    desc = np.broadcast_to(np.asarray(values, np.float32), (len(paths), 8)).copy()
    np.savez(tmp / "bad.npz", paths=paths, descriptors=desc)
    return tmp / "bad.npz"


def _world_config(tmp: Path, **cross_run) -> Path:
    world = yaml.safe_load((REPO / "configs/worlds/smoke.yaml").read_text())
    world["environments"] = world["environments"][:1]
    world["environments"][0]["cross_run"].update(cross_run)
    path = tmp / "worlds.yaml"
    path.write_text(yaml.safe_dump(world))
    return path


def _mulran(tmp: Path, first_stamp: str = "1566535000000000000") -> Path:
    run = tmp / "mulran" / "R1"
    _write(run / "Ouster" / "1566535000000000000.bin", np.zeros(64, "<f4").tobytes())
    row = ",".join(["1", "0", "0", "5", "0", "1", "0", "2", "0", "0", "1", "0"])
    _write(run / "scan_poses.csv", f"{first_stamp},{row}\n1566535000100000000,{row}\n")
    return run


def _generic_ragged(tmp: Path) -> Path:
    rec = tmp / "generic" / "rec"
    for k in range(3):
        _write(rec / "scans" / f"{k}.bin", np.zeros(64, "<f4").tobytes())
    rows = [f"{k},1,0,0,{k},0,1,0,2,0,0,1,0" for k in range(3)]
    rows[1] = ",".join(rows[1].split(",")[:-3])
    _write(rec / "poses.csv", "\n".join(rows) + "\n")
    return rec


def _kitti_singular_calib(tmp: Path) -> Path:
    seq = tmp / "kitti" / "sequences" / "00"
    for k in range(2):
        _write(seq / "velodyne" / f"{k:06d}.bin", np.zeros(64, "<f4").tobytes())
    _write(seq / "poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 5 0 1 0 0 0 0 1 0\n")
    _write(seq / "times.txt", "0.0\n0.1\n")
    _write(seq / "calib.txt", "Tr: 0 0 0 0 0 0 0 0 0 0 0 0\n")
    return seq.parent.parent


def _ppe_run(b, tmp: Path, head: bytes | None = None, record: str | None = None) -> Path:
    from ualpr.methods.embedding import module_fingerprint
    from ualpr.methods.runs import load_network

    run = tmp / "ppe"
    fp = module_fingerprint(load_network(b["run"]))
    _write(run / "method.json", record if record is not None else json.dumps({
        "method": "ppe", "teacher": str(b["run"]), "teacher_fingerprint": fp, "dim": 8,
        "hidden": 16, "normalize": True}))
    _write(run / "head.safetensors", head if head is not None else b"\x10\0\0\0\0\0\0\0{}")
    return run


def _malicious_run(b, tmp: Path, truncate: bool = False) -> Path:
    """A copy of the trained run as an earlier ualpr wrote it, whose model.pt runs code when
    unpickled; or, `truncate`, one whose model.safetensors is cut short."""
    import shutil

    run = tmp / "run"
    shutil.copytree(b["run"], run)
    if truncate:
        data = (run / "model.safetensors").read_bytes()
        (run / "model.safetensors").write_bytes(data[: len(data) // 2])
    else:
        (run / "model.safetensors").unlink()
        shutil.rmtree(run / "checkpoints", ignore_errors=True)
        torch.save({"weights": _System()}, run / "model.pt")
    return run


def _malicious_state(tmp: Path) -> Path:
    """A PPE run to resume whose last epoch's tensors are not safetensors (a pickle that runs
    code) under a state that looks complete."""
    out = tmp / "ppe_out"
    (out / "checkpoints").mkdir(parents=True)
    torch.save({"head": {"x": _System()}}, out / "checkpoints" / "epoch_001.safetensors")
    _write(out / "checkpoints" / "epoch_001.json", json.dumps({"format": 2, "epoch": 1}))
    return out


def _combine_runs(tmp: Path, seed: str = "0") -> list[str]:
    runs = []
    for s in ("1", "2"):
        run = tmp / f"seed{s}"
        _write(run / "benchmark_config.yaml", f"name: x\nseed: {seed if s == '1' else s}\n")
        runs.append(str(run))
    return runs


def _bad_table(tmp: Path, content: bytes) -> Path:
    return _write(tmp / "res" / "queries.csv", content)


# (case id, argv from (bench, tmp), text the one line must hold)
CASES = [
    # ---------------------------------------------------------------- generate
    ("generate-missing-config", lambda b, t: ["generate", "--config", str(t / "no.yaml"),
                                              "--out", str(t / "w")], "no.yaml"),
    ("generate-route-inf", lambda b, t: ["generate", "--config",
                                         str(_world_config(t, route_m=float("inf"))),
                                         "--out", str(t / "w")], "route_m"),
    ("generate-config-not-utf8", lambda b, t: ["generate", "--config",
                                               str(_write(t / "c.yaml", b"seed: \xff\n")),
                                               "--out", str(t / "w")], "c.yaml"),
    ("generate-config-deep", lambda b, t: ["generate", "--config", str(_write(
        t / "c.yaml", "a: " + "[" * 3000 + "]" * 3000)), "--out", str(t / "w")], "c.yaml"),
    ("generate-out-is-file", lambda b, t: ["generate", "--config",
                                           str(REPO / "configs/worlds/smoke.yaml"),
                                           "--out", str(b["file"])], "is a file"),
    ("generate-out-under-file", lambda b, t: ["generate", "--config",
                                              str(REPO / "configs/worlds/smoke.yaml"),
                                              "--out", str(b["file"] / "w")], "is a file"),
    ("generate-workers-0", lambda b, t: ["generate", "--config", "x.yaml", "--out", "w",
                                         "--workers", "0"], "--workers"),
    ("generate-workers-nan", lambda b, t: ["generate", "--config", "x.yaml", "--out", "w",
                                           "--workers", "nan"], "--workers"),
    # ---------------------------------------------------------------- prepare
    ("prepare-missing-input", lambda b, t: ["prepare", "mulran", "-i", str(t / "none"),
                                            "-o", str(t / "o"), "-q"], "none"),
    ("prepare-input-is-file", lambda b, t: ["prepare", "kitti", "-i", str(b["file"]),
                                            "-o", str(t / "o"), "-q"], "file"),
    ("prepare-out-is-file", lambda b, t: ["prepare", "mulran", "-i", str(_mulran(t)),
                                          "-o", str(b["file"]), "-q"], "is a file"),
    ("prepare-out-under-file", lambda b, t: ["prepare", "mulran", "-i", str(_mulran(t)),
                                             "-o", str(b["file"] / "o"), "-q"], "is a file"),
    ("prepare-exclude-negative", lambda b, t: ["prepare", "mulran", "-i", str(_mulran(t)),
                                               "-o", str(t / "o"), "-q", "--exclude-seconds",
                                               "-5"], "thresholds"),
    ("prepare-exclude-nan", lambda b, t: ["prepare", "mulran", "-i", str(_mulran(t)),
                                          "-o", str(t / "o"), "-q", "--exclude-seconds",
                                          "nan"], "--exclude-seconds"),
    ("prepare-revisit-negative", lambda b, t: ["prepare", "mulran", "-i", str(_mulran(t)),
                                               "-o", str(t / "o"), "-q", "--revisit-m", "-1"],
     "thresholds"),
    ("prepare-seed-negative", lambda b, t: ["prepare", "mulran", "-i", "x", "-o", "o",
                                            "--seed", "-1"], "--seed"),
    ("prepare-workers-0", lambda b, t: ["prepare", "mulran", "-i", "x", "-o", "o",
                                        "--workers", "0"], "--workers"),
    ("prepare-timestamp-20-digits", lambda b, t: ["prepare", "mulran", "-i",
                                                  str(_mulran(t, "1" * 20)),
                                                  "-o", str(t / "o"), "-q"], "scan_poses.csv"),
    ("prepare-timestamp-1e400", lambda b, t: ["prepare", "mulran", "-i",
                                              str(_mulran(t, "1e400")),
                                              "-o", str(t / "o"), "-q"], "scan_poses.csv"),
    ("prepare-ragged-poses", lambda b, t: ["prepare", "generic", "-i", str(_generic_ragged(t)),
                                           "-o", str(t / "o"), "-q"], "poses.csv"),
    ("prepare-singular-calibration", lambda b, t: ["prepare", "kitti", "-i",
                                                   str(_kitti_singular_calib(t)),
                                                   "-o", str(t / "o"), "-q"], "calib.txt"),
    # ---------------------------------------------------------------- train
    ("train-missing-config", lambda b, t: ["train", "--config", str(t / "no.yaml"),
                                           "--data", str(b["data"]), "--out", str(t / "r")],
     "no.yaml"),
    ("train-data-not-folder", lambda b, t: ["train", "--config", str(b["config"]),
                                            "--data", str(t / "none"), "--out", str(t / "r")],
     "--data"),
    ("train-segfault-pickle", lambda b, t: ["train", "--config", str(b["config"]), "--data",
                                            str(_write(t / "d" / "training_queries_tiny.pickle",
                                                       SEGFAULT).parent),
                                            "--out", str(t / "r")], "training_queries_tiny"),
    ("train-code-pickle", lambda b, t: ["train", "--config", str(b["config"]), "--data",
                                        str(_write(t / "d" / "training_queries_tiny.pickle",
                                                   EVIL).parent),
                                        "--out", str(t / "r")], "posix.system"),
    ("train-no-positive-pairs", lambda b, t: ["train", "--config", str(b["config"]),
                                              "--data", str(b["lonely"]), "--out",
                                              str(t / "r"), "--no-progress"],
     "nothing to train on"),
    ("train-out-is-file", lambda b, t: ["train", "--config", str(b["config"]), "--data",
                                        str(b["data"]), "--out", str(b["file"])], "is a file"),
    ("train-out-under-file", lambda b, t: ["train", "--config", str(b["config"]), "--data",
                                           str(b["data"]), "--out", str(b["file"] / "r")],
     "is a file"),
    ("train-seed-negative", lambda b, t: ["train", "--data", "d", "--out", "r", "--seed", "-1"],
     "--seed"),
    ("train-member-negative", lambda b, t: ["train", "--data", "d", "--out", "r",
                                            "--member", "-1"], "--member"),
    ("train-unknown-method", lambda b, t: ["train", "--method", "bogus", "--data",
                                           str(b["data"]), "--out", str(t / "r")], "bogus"),
    ("train-ppe-malicious-state", lambda b, t: ["train", "--method", "ppe", "--teacher",
                                                str(b["run"]), "--data", str(b["data"]),
                                                "--out", str(_malicious_state(t)), "--resume",
                                                "--no-progress"], "epoch_001.safetensors"),
    ("train-ppe-no-positive-pairs", lambda b, t: ["train", "--method", "ppe", "--teacher",
                                                  str(b["run"]), "--data", str(b["lonely"]),
                                                  "--out", str(t / "p"), "--no-progress"],
     "nothing to train on"),
    # ---------------------------------------------------------------- evaluate
    ("evaluate-segfault-pickle", lambda b, t: _eval_args(b, db=_write(t / "x.pickle",
                                                                      SEGFAULT)), "x.pickle"),
    ("evaluate-code-pickle", lambda b, t: _eval_args(b, db=_write(t / "x.pickle", EVIL)),
     "posix.system"),
    ("evaluate-object-array-pickle", lambda b, t: _eval_args(b, db=_write(
        t / "x.pickle", pickle.dumps([{0: np.array([{}], dtype=object)}]))), "x.pickle"),
    ("evaluate-build-on-class", lambda b, t: _eval_args(b, db=_write(
        t / "x.pickle", b"\x80\x04\x8c\x0fdatasets.oxford\x8c\rTrainingTuple\x93N}"
                        b"\x8c\x06__eq__\x8c\x05owneds\x86b.")), "BUILD"),
    ("evaluate-zero-descriptors", lambda b, t: _eval_args(b, _descriptors(b, t, 0.0)),
     "bad.npz"),
    ("evaluate-constant-descriptors", lambda b, t: _eval_args(b, _descriptors(b, t, 0.3)),
     "bad.npz"),
    ("evaluate-truncated-descriptors", lambda b, t: _eval_args(b, _write(
        t / "cut.npz", b["descriptors"].read_bytes()[:300])), "cut.npz"),
    ("evaluate-exclude-negative", lambda b, t: _eval_args(b, None, None, None,
                                                          "--exclude-seconds", "-5"),
     "--exclude-seconds"),
    ("evaluate-exclude-nan", lambda b, t: _eval_args(b, None, None, None,
                                                     "--exclude-seconds", "nan"),
     "--exclude-seconds"),
    ("evaluate-revisit-negative", lambda b, t: _eval_args(b, None, None, None,
                                                          "--revisit-m", "-1"), "--revisit-m"),
    ("evaluate-revisit-inf", lambda b, t: _eval_args(b, None, None, None, "--revisit-m", "inf"),
     "--revisit-m"),
    ("evaluate-k-0", lambda b, t: _eval_args(b, None, None, None, "--k", "0"), "--k"),
    ("evaluate-out-is-file", lambda b, t: _eval_args(b, out=b["file"]), "is a file"),
    ("evaluate-out-under-file", lambda b, t: _eval_args(b, out=b["file"] / "o"), "is a file"),
    ("evaluate-cache-under-file", lambda b, t: _eval_args(b, None, None, None, "--cache",
                                                          str(b["file"] / "c")), "--cache"),
    ("evaluate-method-device", lambda b, t: _eval_args(b, None, None, None, "--method", "ppe",
                                                       "--device", "bogus"),
     "--device"),
    ("evaluate-malicious-weights", lambda b, t: ["evaluate", "--method", "standard", "--runs",
                                                 str(_malicious_run(b, t)), "--data",
                                                 str(b["data"]), "--out", str(t / "e")],
     "model.pt: refused: it asks for posix.system"),
    ("evaluate-truncated-weights", lambda b, t: ["evaluate", "--method", "standard", "--runs",
                                                 str(_malicious_run(b, t, truncate=True)),
                                                 "--data", str(b["data"]), "--out",
                                                 str(t / "e")], "model.safetensors"),
    ("evaluate-ppe-corrupt-head", lambda b, t: ["evaluate", "--method", "ppe", "--runs",
                                                str(_ppe_run(b, t)), "--data", str(b["data"]),
                                                "--out", str(t / "e")], "head.safetensors"),
    ("evaluate-ppe-bad-method-json", lambda b, t: ["evaluate", "--method", "ppe", "--runs",
                                                   str(_ppe_run(b, t, record="{not json")),
                                                   "--data", str(b["data"]),
                                                   "--out", str(t / "e")], "method.json"),
    ("evaluate-ppe-method-json-types", lambda b, t: ["evaluate", "--method", "ppe", "--runs",
                                                     str(_ppe_run(b, t, record=json.dumps(
                                                         {"method": "ppe", "teacher": 5}))),
                                                     "--data", str(b["data"]),
                                                     "--out", str(t / "e")], "method.json"),
    # ---------------------------------------------------------------- benchmark
    ("benchmark-missing-config", lambda b, t: ["benchmark", "--config", str(t / "no.yaml"),
                                               "--out", str(t / "o")], "no.yaml"),
    ("benchmark-unknown-key", lambda b, t: ["benchmark", "--config", str(_write(
        t / "b.yaml", (REPO / "configs/benchmark/smoke.yaml").read_text() + "extra: 1\n")),
        "--out", str(t / "o")], "extra"),
    ("benchmark-out-is-file", lambda b, t: ["benchmark", "--config",
                                            str(REPO / "configs/benchmark/smoke.yaml"),
                                            "--out", str(b["file"])], "is a file"),
    ("benchmark-out-under-file", lambda b, t: ["benchmark", "--config",
                                               str(REPO / "configs/benchmark/smoke.yaml"),
                                               "--out", str(b["file"] / "o")], "is a file"),
    ("benchmark-seed-nan", lambda b, t: ["benchmark", "--out", "o", "--seed", "nan"],
     "--seed"),
    # ---------------------------------------------------------------- runtime
    ("runtime-device-bogus", lambda b, t: ["runtime", "--device", "bogus"], "--device"),
    ("runtime-device-missing", lambda b, t: ["runtime", "--device", "cuda:9999"], "cuda:9999"),
    ("runtime-json-under-file", lambda b, t: ["runtime", "--json", str(b["file"] / "r.json"),
                                              "--queries", "1", "--rounds", "1"], "is a file"),
    ("runtime-json-is-folder", lambda b, t: ["runtime", "--json", str(t), "--queries", "1"],
     "is a folder"),
    ("runtime-queries-0", lambda b, t: ["runtime", "--queries", "0"], "--queries"),
    ("runtime-database-negative", lambda b, t: ["runtime", "--database-size", "-1"],
     "--database-size"),
    ("runtime-threads-0", lambda b, t: ["runtime", "--threads", "0"], "--threads"),
    ("runtime-unknown-method", lambda b, t: ["runtime", "--methods", "bogus"], "bogus"),
    ("runtime-ensemble-0", lambda b, t: ["runtime", "--methods", "ensemble:0"], "--methods"),
    ("runtime-unknown-model", lambda b, t: ["runtime", "--model", "bogus"], "bogus"),
    # ---------------------------------------------------------------- calibrate
    ("calibrate-missing-table", lambda b, t: ["calibrate", str(t / "none.csv")], "none.csv"),
    ("calibrate-table-not-utf8", lambda b, t: ["calibrate", str(_bad_table(
        t, b"set_name,\xff\n"))], "queries.csv"),
    ("calibrate-table-huge-field", lambda b, t: ["calibrate", str(_bad_table(
        t, b'a,"' + b"x" * 200_000 + b'"\n'))], "queries.csv"),
    ("calibrate-target-above-1", lambda b, t: ["calibrate", "q.csv", "--target", "1.5"],
     "--target"),
    ("calibrate-delta-nan", lambda b, t: ["calibrate", "q.csv", "--delta", "nan"], "--delta"),
    ("calibrate-holdout-nan", lambda b, t: ["calibrate", "q.csv", "--holdout", "nan"],
     "--holdout"),
    ("calibrate-out-is-file", lambda b, t: ["calibrate", str(_bad_table(t, b"x\n")),
                                            "--out", str(b["file"])], "is a file"),
    ("calibrate-out-under-file", lambda b, t: ["calibrate", str(_bad_table(t, b"x\n")),
                                               "--out", str(b["file"] / "o")], "is a file"),
    ("calibrate-seed-negative", lambda b, t: ["calibrate", "q.csv", "--seed", "-3"], "--seed"),
    # ---------------------------------------------------------------- combine
    ("combine-not-benchmark-folders", lambda b, t: ["combine", str(t), str(t / "x"),
                                                    "--out", str(t / "c")],
     "not a benchmark output folder"),
    ("combine-one-run", lambda b, t: ["combine", str(t), "--out", str(t / "c")], "at least two"),
    ("combine-out-is-file", lambda b, t: ["combine", "a", "b", "--out", str(b["file"])],
     "is a file"),
    ("combine-out-under-file", lambda b, t: ["combine", "a", "b", "--out",
                                             str(b["file"] / "c")], "is a file"),
    ("combine-seed-not-int", lambda b, t: ["combine", *_combine_runs(t, "'x'"),
                                           "--out", str(t / "c")], "seed"),
]


def _kitti(tmp: Path) -> Path:
    """A raw recording of three simulated scans in the KITTI layout."""
    from ualpr.data.synthetic.lidar import LidarConfig
    from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive, write_kitti

    drive = simulate_drive(DriveConfig(laps=0.04, step_m=4.0),
                           LidarConfig(beams=8, columns=90, mount_height_m=1.9))
    return write_kitti(tmp / "kitti", "00", drive)


def _loop(b: dict, t: Path, *more: str, runs: Path | None = None) -> list[str]:
    return ["loop-closure", "--method", "standard", "--runs", str(runs or b["run"]),
            "--input", str(_kitti(t)), "--format", "kitti", "--out", str(t / "o"), *more]


def _bundle(t: Path, version: object) -> Path:
    _write(t / "map" / "bundle.json", json.dumps({"format": "ualpr-map", "version": version}))
    return t / "map"


CASES += [
    # the run was trained on hand-made pickles: its recipe is unknown, raw scans are refused
    ("deploy-loop-closure-unknown-recipe", lambda b, t: _loop(b, t), "input recipe is unknown"),
    ("deploy-loop-closure-no-run", lambda b, t: _loop(b, t, runs=t / "none"), "not found"),
    ("deploy-loop-closure-no-recording", lambda b, t: [
        "loop-closure", "--method", "standard", "--runs", str(b["run"]), "--input",
        str(t / "none"), "--format", "kitti", "--out", str(t / "o")], "none"),
    ("deploy-loop-closure-bad-device", lambda b, t: _loop(b, t, "--device", "cuda:x"),
     "unknown device"),
    ("deploy-loop-closure-nan-window", lambda b, t: _loop(b, t, "--exclude-seconds", "nan"),
     "--exclude-seconds"),
    ("deploy-loop-closure-out-is-file", lambda b, t: [
        *_loop(b, t)[:-2], "--out", str(b["file"])], "is a file"),
    ("deploy-loop-closure-bad-threshold", lambda b, t: _loop(
        b, t, "--threshold", str(_write(t / "th.json", "{"))), "not valid JSON"),
    ("deploy-loop-closure-threshold-not-utf8", lambda b, t: _loop(
        b, t, "--threshold", str(_write(t / "th.json", b"\xff\xfe{}"))), "th.json"),
    ("deploy-map-build-out-is-file", lambda b, t: [
        "map", "build", "--method", "standard", "--runs", str(b["run"]), "--input",
        str(_kitti(t)), "--format", "kitti", "--out", str(b["file"])], "a file"),
    ("deploy-localize-not-a-bundle", lambda b, t: [
        "localize", "--map", str(t), "--input", str(_kitti(t)), "--format", "kitti",
        "--out", str(t / "o")], "not a map bundle"),
    ("deploy-localize-newer-bundle", lambda b, t: [
        "localize", "--map", str(_bundle(t, 9)), "--input", str(_kitti(t)), "--format",
        "kitti", "--out", str(t / "o")], "newer ualpr"),
    ("deploy-localize-old-map", lambda b, t: [
        "localize", "--map", str(_write(t / "old" / "map.json", "{}").parent), "--input",
        str(_kitti(t)), "--format", "kitti", "--out", str(t / "o")], "ualpr map build"),
]


@pytest.mark.parametrize("argv,culprit", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(bench, tmp_path, capsys, argv, culprit):
    marker = Path("/tmp/ualpr-matrix-ran")
    marker.unlink(missing_ok=True)
    args = argv(bench, tmp_path)
    capsys.readouterr()
    start = time.perf_counter()
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("ualpr"), err
    assert culprit in err, err
    assert "weights_only" not in err and "Traceback" not in err, err  # no torch advice
    assert time.perf_counter() - start < 60  # refused before any long work
    assert not marker.exists(), "a pickle ran code"


def test_every_sub_command_is_in_the_matrix():
    from ualpr.cli import _COMMANDS

    assert {c[0].split("-")[0] for c in CASES} == set(_COMMANDS)


def test_runtime_json_is_refused_before_the_timing(bench, capsys):
    start = time.perf_counter()
    assert main(["runtime", "--json", str(bench["file"] / "r.json")]) == 2
    assert time.perf_counter() - start < 5  # the default rows would time for tens of seconds


# --------------------------------------------------------------------------- what works
def test_a_protocol_5_minkloc3d_pickle_trains(bench, tmp_path, monkeypatch):
    """MinkLoc3D writes its training tuples with pickle.HIGHEST_PROTOCOL (5: numpy arrays via
    numpy._core.numeric._frombuffer), its plain class in datasets.base_datasets."""
    import sys
    import types

    from ualpr.data.formats import read_training_pickle

    class TrainingTuple:
        def __init__(self, **fields):
            self.__dict__.update(fields)

    module = types.ModuleType("datasets.base_datasets")
    TrainingTuple.__module__, TrainingTuple.__qualname__ = module.__name__, "TrainingTuple"
    module.TrainingTuple = TrainingTuple
    monkeypatch.setitem(sys.modules, "datasets", types.ModuleType("datasets"))
    monkeypatch.setitem(sys.modules, module.__name__, module)
    ours = read_training_pickle(bench["data"] / "training_queries_tiny.pickle")
    theirs = {i: TrainingTuple(id=t.id, timestamp=t.timestamp,
                               rel_scan_filepath=t.rel_scan_filepath, positives=t.positives,
                               non_negatives=t.non_negatives, position=t.position)
              for i, t in ours.items()}
    data = pickle.dumps(theirs, protocol=pickle.HIGHEST_PROTOCOL)
    assert pickle.HIGHEST_PROTOCOL == 5 and b"_frombuffer" in data
    folder = tmp_path / "minkloc"
    folder.mkdir()
    (folder / "training_queries_tiny.pickle").write_bytes(data)
    (folder / "oxford").symlink_to(bench["data"] / "oxford")
    assert main(["train", "--config", str(bench["config"]), "--data", str(folder),
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_train_resume_after_a_kill_before_the_config_was_written(bench, tmp_path):
    """A kill while config.yaml was being written left only its temporary: --resume starts
    the run (it used to refuse: nothing to resume), and the temporary is gone."""
    run = tmp_path / "run"
    run.mkdir()
    stale = run / ".tmp-9999999-config.yaml"
    stale.write_text("seed: 7\n")
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / ".tmp-9999999-epoch_001.safetensors").write_bytes(b"partial")
    assert main(["train", "--config", str(bench["config"]), "--data", str(bench["data"]),
                 "--out", str(run), "--resume", "--no-progress"]) == 0
    assert (run / "model.safetensors").is_file() and (run / "config.yaml").is_file()
    assert not list(run.rglob(".tmp-*"))


def test_train_resume_after_a_kill_mid_checkpoint(bench, tmp_path):
    """Killed while the second epoch's checkpoint was written: --resume continues from the
    first and removes the temporary."""
    cfg = tmp_path / "two.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "train": {**TINY["train"], "epochs": 2}}))
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--data", str(bench["data"]), "--out",
                 str(run), "--no-progress"]) == 0
    (run / "model.safetensors").unlink()
    # the tensors were written, the JSON that completes the epoch was not
    (run / "checkpoints" / "epoch_002.json").rename(run / "checkpoints" /
                                                    ".tmp-9999999-epoch_002.json")
    assert main(["train", "--config", str(cfg), "--data", str(bench["data"]), "--out",
                 str(run), "--resume", "--no-progress"]) == 0
    assert (run / "checkpoints" / "epoch_002.json").is_file()
    assert (run / "model.safetensors").is_file()
    assert not list(run.rglob(".tmp-*"))
