"""Every sub-command against each kind of bad input of issues 15, 29 and 30: exit code 2 and
exactly one line on stderr, `ualpr COMMAND: error: ...`, naming the culprit (the file or the
option), never a traceback, a crash, or a silent success. The CLI runs in-process
(`ualpr.cli.main`), so the matrix costs seconds; signals go to a subprocess.

CI runs as root, where chmod does not make a folder unwritable: an unwritable `--out` is a path
under a regular file, or a folder whose writes raise OSError(EROFS), as on a read-only mount
(`_read_only`).
"""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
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
    evaluated = root / "evaluated"  # a result: metrics.json, queries.csv, config.json
    assert main(_eval_args({"db": db, "q": q, "descriptors": root / "D.npz"}, None, None,
                           evaluated, "--bootstrap", "0")) == 0
    recording = _kitti(root / "rec")
    bundle = root / "bundle"  # Scan Context needs no run: a map in seconds
    assert main(["map", "build", "--method", "scancontext", "-i", str(recording), "--format",
                 "kitti", "-o", str(bundle), "-q"]) == 0
    return {"root": root, "data": data, "db": db, "q": q, "lonely": lonely_data, "run": run,
            "config": root / "train.yaml", "file": root / "file", "descriptors": root / "D.npz",
            "evaluated": evaluated, "recording": recording, "bundle": bundle}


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


_PREP = {f: ["prepare", "--format", f] for f in ("kitti", "mulran", "generic")}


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
    ("prepare-missing-input", lambda b, t: [*_PREP["mulran"], "-i", str(t / "none"),
                                            "-o", str(t / "o"), "-q"], "none"),
    ("prepare-input-is-file", lambda b, t: ["prepare", "kitti", "-i", str(b["file"]),
                                            "-o", str(t / "o"), "-q"], "file"),  # the alias
    ("prepare-out-is-file", lambda b, t: [*_PREP["mulran"], "-i", str(_mulran(t)),
                                          "-o", str(b["file"]), "-q"], "is a file"),
    ("prepare-out-under-file", lambda b, t: [*_PREP["mulran"], "-i", str(_mulran(t)),
                                             "-o", str(b["file"] / "o"), "-q"], "is a file"),
    ("prepare-exclude-negative", lambda b, t: [*_PREP["mulran"], "-i", str(_mulran(t)),
                                               "-o", str(t / "o"), "-q", "--exclude-seconds",
                                               "-5"], "thresholds"),
    ("prepare-exclude-nan", lambda b, t: [*_PREP["mulran"], "-i", str(_mulran(t)),
                                          "-o", str(t / "o"), "-q", "--exclude-seconds",
                                          "nan"], "--exclude-seconds"),
    ("prepare-revisit-negative", lambda b, t: [*_PREP["mulran"], "-i", str(_mulran(t)),
                                               "-o", str(t / "o"), "-q", "--revisit-m", "-1"],
     "thresholds"),
    ("prepare-seed-negative", lambda b, t: [*_PREP["mulran"], "-i", "x", "-o", "o",
                                            "--seed", "-1"], "--seed"),
    ("prepare-workers-0", lambda b, t: [*_PREP["mulran"], "-i", "x", "-o", "o",
                                        "--workers", "0"], "--workers"),
    ("prepare-timestamp-20-digits", lambda b, t: [*_PREP["mulran"], "-i",
                                                  str(_mulran(t, "1" * 20)),
                                                  "-o", str(t / "o"), "-q"], "scan_poses.csv"),
    ("prepare-timestamp-1e400", lambda b, t: [*_PREP["mulran"], "-i",
                                              str(_mulran(t, "1e400")),
                                              "-o", str(t / "o"), "-q"], "scan_poses.csv"),
    ("prepare-ragged-poses", lambda b, t: [*_PREP["generic"], "-i", str(_generic_ragged(t)),
                                           "-o", str(t / "o"), "-q"], "poses.csv"),
    ("prepare-singular-calibration", lambda b, t: [*_PREP["kitti"], "-i",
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
    ("runtime-out-under-file", lambda b, t: ["runtime", "-o", str(b["file"] / "r"),
                                             "--queries", "1", "--rounds", "1"], "is a file"),
    ("runtime-out-json-is-folder", lambda b, t: [
        "runtime", "-o", str((t / "runtime.json").mkdir() or t), "--queries", "1"],
     "is a folder"),
    ("runtime-json-under-file", lambda b, t: ["runtime", "--json", str(b["file"] / "r.json"),
                                              "--queries", "1", "--rounds", "1"], "is a file"),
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


# --------------------------------------------------------------------------- issues 29 and 30
READ_ONLY: set[Path] = set()  # folders whose writes fail as on a read-only mount


def _read_only(t: Path) -> Path:
    """A folder that exists and cannot be written: every create, open for writing or mkdir
    under it raises OSError(EROFS), as a read-only mount does even for root."""
    folder = t / "read_only"
    folder.mkdir(exist_ok=True)
    READ_ONLY.add(folder)
    return folder


def _refused(path: object) -> bool:
    try:
        p = os.path.abspath(os.fsdecode(path))
    except TypeError:
        return False
    return any(p == str(f) or p.startswith(str(f) + os.sep) for f in READ_ONLY)


@pytest.fixture(autouse=True)
def _read_only_mounts(monkeypatch):
    """Installs the EROFS of `_read_only` folders; nothing changes for other paths."""
    READ_ONLY.clear()
    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir

    def erofs(path: object) -> OSError:
        return OSError(errno.EROFS, "Read-only file system", os.fsdecode(path))

    def open_(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, bytes, os.PathLike)) and any(c in mode for c in "wax+") \
                and _refused(file):
            raise erofs(file)
        return real_open(file, mode, *args, **kwargs)

    def os_open(path, flags, *args, **kwargs):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and _refused(path):
            raise erofs(path)
        return real_os_open(path, flags, *args, **kwargs)

    def mkdir(path, *args, **kwargs):
        if _refused(path):
            raise erofs(path)
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(io, "open", open_)
    monkeypatch.setattr(os, "open", os_open)
    monkeypatch.setattr(os, "mkdir", mkdir)
    yield
    READ_ONLY.clear()


def _smoke(*more: str) -> list[str]:
    return ["benchmark", "--config", "smoke", "--device", "cpu", "-q", *more]


def _table(b, t: Path, method: str | None, name: str = "res", drop: int = 0) -> Path:
    """A copy of the fixture's per-query table (less its last `drop` rows) whose config.json
    names `method`."""
    folder = t / name
    shutil.copytree(b["evaluated"], folder)
    if drop:
        rows = (folder / "queries.csv").read_text().splitlines(keepends=True)
        (folder / "queries.csv").write_text("".join(rows[:-drop]))
    config = json.loads((folder / "config.json").read_text())
    config["arguments"]["method"] = method
    (folder / "config.json").write_text(json.dumps(config))
    return folder / "queries.csv"


def _rigid(t: Path, scale: float = 1.0) -> Path:
    return _write(t / "T.txt", f"{scale} 0 0 1\n0 {scale} 0 2\n0 0 {scale} 0\n0 0 0 1\n")


def _bundle_copy(b, t: Path, **changes) -> Path:
    copy = t / "map"
    shutil.copytree(b["bundle"], copy)
    if changes:
        record = json.loads((copy / "bundle.json").read_text())
        record.update(changes)
        (copy / "bundle.json").write_text(json.dumps(record))
    return copy


def _flip_byte(path: Path, at: int = -20) -> Path:
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    return path


def _foreign_descriptors(b, t: Path) -> Path:
    """The bundle with the descriptors of another bundle (of another recording)."""
    from ualpr.data.synthetic.lidar import LidarConfig
    from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive, write_kitti

    drive = simulate_drive(DriveConfig(laps=0.06, step_m=4.0),
                           LidarConfig(beams=8, columns=90, mount_height_m=1.9))
    other = t / "other"
    assert main(["map", "build", "--method", "scancontext", "-i",
                 str(write_kitti(t / "rec2", "00", drive)), "--format", "kitti",
                 "-o", str(other), "-q"]) == 0
    copy = _bundle_copy(b, t)
    shutil.copy(other / "descriptors.npz", copy / "descriptors.npz")
    return copy


def _localize(b, t: Path, bundle: Path) -> list[str]:
    return ["localize", "--map", str(bundle), "-i", str(b["recording"]), "--format", "kitti",
            "-o", str(t / "loc"), "-q"]


def _other_config_run(t: Path, **changes) -> Path:
    """A folder holding the run of the smoke config with `changes` (dotted keys)."""
    from ualpr.benchmark.runner import config_text, resolve_config
    from ualpr.configfile import shipped_config

    cfg = resolve_config(shipped_config("smoke", "benchmark"), list(changes.items()))
    out = t / "bench_out"
    _write(out / "benchmark_config.yaml", config_text(cfg))
    return out


def _kitti_root_of_two(t: Path) -> Path:
    root = _kitti(t).parent.parent  # kitti/sequences/00
    shutil.copytree(root / "sequences" / "00", root / "sequences" / "01")
    return root


CASES += [
    # an output folder that cannot be written: one line before any work, in every command
    ("generate-out-read-only", lambda b, t: ["generate", "--config", "smoke", "-o",
                                             str(_read_only(t) / "w")], "Read-only file system"),
    ("prepare-out-read-only", lambda b, t: [*_PREP["mulran"], "-i",
                                            str(_mulran(t)), "-o", str(_read_only(t) / "o"),
                                            "-q"], "Read-only file system"),
    ("train-out-read-only", lambda b, t: ["train", "--config", str(b["config"]), "--data",
                                          str(b["data"]), "-o", str(_read_only(t) / "r")],
     "Read-only file system"),
    ("evaluate-out-read-only", lambda b, t: _eval_args(b, out=_read_only(t) / "e"),
     "Read-only file system"),
    ("benchmark-out-read-only", lambda b, t: _smoke("-o", str(_read_only(t) / "b")),
     "Read-only file system"),
    ("runtime-out-read-only", lambda b, t: ["runtime", "-o", str(_read_only(t)),
                                            "--queries", "1", "--rounds", "1"],
     "Read-only file system"),
    ("calibrate-out-read-only", lambda b, t: ["calibrate", str(b["evaluated"]), "-o",
                                              str(_read_only(t) / "c")], "Read-only file system"),
    ("combine-out-read-only", lambda b, t: ["combine", *_combine_runs(t), "-o",
                                            str(_read_only(t) / "c")], "Read-only file system"),
    ("deploy-map-build-out-read-only", lambda b, t: [
        "map", "build", "--method", "scancontext", "-i", str(b["recording"]), "--format",
        "kitti", "-o", str(_read_only(t) / "m")], "Read-only file system"),
    ("deploy-loop-closure-out-read-only", lambda b, t: [
        "loop-closure", "--method", "scancontext", "-i", str(b["recording"]), "--format",
        "kitti", "-o", str(_read_only(t) / "lc")], "Read-only file system"),
    ("deploy-localize-out-read-only", lambda b, t: [
        *_localize(b, t, b["bundle"])[:-3], "-o", str(_read_only(t) / "loc")],
     "Read-only file system"),
    # issue 29, 5: another configuration's folder
    ("benchmark-other-config", lambda b, t: _smoke(
        "-o", str(_other_config_run(t, **{"runtime.queries": 9}))), "differs in runtime.queries"),
    ("benchmark-other-seed", lambda b, t: _smoke(
        "-o", str(_other_config_run(t, seed=4))), "holds the run of seed 4, not 0"),
    # issue 29, 6: evaluate's mistakes
    ("evaluate-swapped-pickles", lambda b, t: ["evaluate", "--database-pickle", str(b["q"]),
                                               "--query-pickle", str(b["db"]), "--descriptors",
                                               str(b["descriptors"]), "-o", str(t / "e")],
     "swapped"),
    ("evaluate-ensemble-of-one-standard-run", lambda b, t: [
        "evaluate", "--method", "ensemble", "--runs", str(b["run"]), "--data", str(b["data"]),
        "-o", str(t / "e")], "one network, not an ensemble"),
    ("evaluate-standard-given-an-ensemble-folder", lambda b, t: [
        "evaluate", "--method", "standard", "--runs",
        str(_write(t / "ens" / "member_0" / "x", "").parent.parent), "--data", str(b["data"]),
        "-o", str(t / "e")], "an ensemble's folder"),
    ("evaluate-insession-given-cross-run", lambda b, t: [
        "evaluate", "--insession-pickle", str(b["db"]), "--descriptors", str(b["descriptors"]),
        "-o", str(t / "e")], "a cross-run (PointNetVLAD-style) pickle"),
    ("evaluate-unknown-set", lambda b, t: ["evaluate", "--method", "standard", "--runs",
                                           str(b["run"]), "--data", str(b["data"]), "--sets",
                                           "tyo", "-o", str(t / "e")], "(its sets: toy)"),
    ("evaluate-out-holds-a-result", lambda b, t: _eval_args(b, out=b["evaluated"]),
     "holds results"),
    ("calibrate-metrics-json", lambda b, t: ["calibrate", str(b["evaluated"] / "metrics.json")],
     "queries.csv"),
    ("benchmark-data-root-not-a-benchmark", lambda b, t: _smoke(
        "--data-root", str((t / "empty").mkdir() or t / "empty"), "-o", str(t / "b")),
     "is not a benchmark folder"),
    # issue 30, 5: wrong numbers, games, silent accepts
    ("calibrate-same-table-twice", lambda b, t: ["calibrate", str(b["evaluated"]),
                                                 str(b["evaluated"] / "queries.csv"),
                                                 "-o", str(t / "c")], "the same table"),
    ("calibrate-a-copy-of-the-table", lambda b, t: ["calibrate", str(b["evaluated"]),
                                                    str(_table(b, t, None)), "-o", str(t / "c")],
     "the same table"),
    ("calibrate-tables-of-two-methods", lambda b, t: [
        "calibrate", str(_table(b, t, "standard", "a")), str(_table(b, t, "ppe", "b", drop=1)),
        "-o", str(t / "c")], "calibrate each method on its own tables"),
    ("calibrate-method-contradicts-tables", lambda b, t: [
        "calibrate", str(_table(b, t, "standard", "a")), "--method", "ppe", "-o", str(t / "c")],
     "the tables are of method 'standard'"),
    ("deploy-map-build-transform-scales", lambda b, t: [
        "map", "build", "--method", "scancontext", "-i", str(b["recording"]), "--format",
        "kitti", "--transform", str(_rigid(t, 2.0)), "-o", str(t / "m")],
     "not a rigid transform"),
    ("evaluate-runs-to-a-method-that-needs-none", lambda b, t: [
        "evaluate", "--method", "scancontext", "--runs", str(b["run"]), "--data",
        str(b["data"]), "-o", str(t / "e")], "takes no run folders"),
    ("deploy-loop-closure-runs-to-a-method-that-needs-none", lambda b, t: [
        "loop-closure", "--method", "scancontext", "--runs", str(b["run"]), "-i",
        str(b["recording"]), "--format", "kitti", "-o", str(t / "lc")], "takes no run folders"),
    ("deploy-localize-bundle-version-true", lambda b, t: _localize(
        b, t, _bundle_copy(b, t, version=True)), "version True is not known"),
    ("deploy-localize-bundle-version-float", lambda b, t: _localize(
        b, t, _bundle_copy(b, t, version=2.0)), "version 2.0 is not known"),
    ("deploy-localize-bundle-version-1", lambda b, t: _localize(
        b, t, _bundle_copy(b, t, version=1)), "holds no content hashes"),
    ("deploy-localize-bundle-dim-disagrees", lambda b, t: _localize(
        b, t, _bundle_copy(b, t, dim=7)), "(members, entries, dim of bundle.json)"),
    ("deploy-localize-bundle-flipped-byte", lambda b, t: _localize(
        b, t, _flip_byte(_bundle_copy(b, t) / "descriptors.npz").parent),
     "descriptors.npz: its content is not the bundle's"),
    ("deploy-localize-bundle-truncated", lambda b, t: _localize(b, t, _write(
        _bundle_copy(b, t) / "entries.npz",
        (b["bundle"] / "entries.npz").read_bytes()[:-100]).parent),
     "entries.npz: "),
    ("deploy-localize-bundle-of-another-map", lambda b, t: _localize(
        b, t, _foreign_descriptors(b, t)), "descriptors.npz: "),
    ("deploy-localize-recording-root-of-two", lambda b, t: [
        *_localize(b, t, b["bundle"])[:3], "-i", str(_kitti_root_of_two(t)), "--format",
        "kitti", "-o", str(t / "loc")], "holds 2 kitti recordings (00, 01)"),
    ("combine-out-onto-an-input", lambda b, t: ["combine", *(runs := _combine_runs(t)),
                                                "-o", runs[0]], "one of the runs to combine"),
    ("benchmark-extra-data-empty", lambda b, t: _smoke(
        "--data-root", str(b["data"]), "--extra-data", str((t / "x").mkdir() or t / "x"),
        "-o", str(t / "b")), "holds no evaluation set"),
    ("benchmark-extra-data-is-the-data-root", lambda b, t: _smoke(
        "--data-root", str(b["data"]), "--extra-data", str(b["data"]), "-o", str(t / "b")),
     "is the data root itself"),
    ("benchmark-unknown-method-option", lambda b, t: _smoke(
        "--set", "methods.scancontext.options.bogus=1", "-o", str(t / "b")),
     "methods.scancontext.options: unknown option(s) bogus"),
    ("benchmark-out-missing", lambda b, t: _smoke(), "-o/--out"),
    ("prepare-format-missing", lambda b, t: ["prepare", "-i", str(_mulran(t)), "-o",
                                             str(t / "o")], "--format is required"),
    ("prepare-formats-disagree", lambda b, t: ["prepare", "kitti", "--format", "mulran", "-i",
                                               str(_mulran(t)), "-o", str(t / "o")],
     "disagree"),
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
    command = " ".join(args[:2]) if args[0] == "map" else args[0]
    assert err.startswith(f"ualpr {command}: error: "), err  # one prefix for every error
    assert culprit in err, err
    assert "weights_only" not in err and "Traceback" not in err, err  # no torch advice
    assert time.perf_counter() - start < 60  # refused before any long work
    assert not marker.exists(), "a pickle ran code"


def test_every_sub_command_is_in_the_matrix():
    from ualpr.cli import _COMMANDS

    assert {c[0].split("-")[0] for c in CASES} == set(_COMMANDS)


def test_runtime_json_is_refused_before_the_timing(bench, capsys):
    start = time.perf_counter()
    assert main(["runtime", "--out", str(bench["file"] / "r")]) == 2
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


# --------------------------------------------------------------------------- refused before work
@pytest.mark.parametrize("command", ["map", "loop-closure"])
def test_an_unwritable_out_is_refused_before_the_scans_are_embedded(bench, tmp_path, capsys,
                                                                    monkeypatch, command):
    """Issue 30: map build and loop-closure embedded every scan, then failed to write."""
    from ualpr.localize import session

    def worked(*args, **kwargs):
        raise AssertionError("the recording was processed before --out was checked")

    monkeypatch.setattr(session, "add_recording", worked)
    monkeypatch.setattr(session, "loop_closure", worked)
    argv = (["map", "build"] if command == "map" else [command]) + [
        "--method", "scancontext", "-i", str(bench["recording"]), "--format", "kitti",
        "-o", str(_read_only(tmp_path) / "out")]
    assert main(argv) == 2
    assert "Read-only file system" in capsys.readouterr().err


def test_a_full_disk_stops_with_one_line_and_keeps_what_finished(tmp_path, capsys,
                                                                 monkeypatch):
    """Issue 30: the disk fills while the 21st submap is written (an atomic writer raising
    ENOSPC mid-write): one line naming the file, the 20 finished submaps kept whole, no
    temporary left; the re-run completes the worlds."""
    import contextlib

    from ualpr import fileio

    real, written, failed = fileio.atomic_path, [], []

    @contextlib.contextmanager
    def filling(path):
        with real(path) as tmp:
            yield tmp
            if len(written) == 20:
                failed.append(Path(path))
                tmp.write_bytes(tmp.read_bytes()[:100])  # half written, then the disk is full
                raise OSError(errno.ENOSPC, "No space left on device")
        written.append(Path(path))

    for module in list(sys.modules.values()):
        if getattr(module, "atomic_path", None) is real:
            monkeypatch.setattr(module, "atomic_path", filling)
    out = tmp_path / "w"
    argv = ["generate", "--config", "smoke", "-o", str(out), "--workers", "1", "-q"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ualpr generate: error: "), err
    assert "No space left on device" in err and f"{failed[0]}: " in err, err
    assert not list(out.rglob(".tmp-*")), "a half-written file was left"
    assert not failed[0].exists()
    submaps = [p for p in written if p.suffix == ".bin"]
    assert submaps and all(p.stat().st_size == 4096 * 3 * 8 for p in submaps)
    assert all(p.is_file() for p in written if p.name != fileio.HOLDER_NAME)
    monkeypatch.undo()
    assert main(argv) == 0  # resumed: the 20 are kept, the rest written
    assert len(list(out.rglob("*.bin")) + list(out.rglob("*.npy"))) > 20
    assert (out / "benchmark.json").is_file()


# --------------------------------------------------------------------------- numbers
def test_cosine_does_not_depend_on_the_descriptors_scale(bench, tmp_path) -> None:
    """Issue 30: float32 descriptors scaled by 1e38 overflowed the norm: every uncertainty
    -0.0 and AuROC 50. Scaled up or down, the metrics are those of the descriptors as given."""
    metrics = {}
    for scale in (1.0, 1e37, 1e-30):
        file = np.load(bench["descriptors"])
        desc = (file["descriptors"] * np.float32(scale)).astype(np.float32)
        assert np.isfinite(desc).all()
        np.savez(tmp_path / "d.npz", paths=file["paths"], descriptors=desc)
        out = tmp_path / f"e{scale:g}"
        assert main(_eval_args(bench, tmp_path / "d.npz", None, out, "--bootstrap", "0")) == 0
        m = json.loads((out / "metrics.json").read_text())
        metrics[scale] = {k: m[k] for k in ("recall@1", "auroc", "auer", "num_queries")}
    # the same up to the rounding of the scaled values themselves (a last-bit change can move
    # a near-tie in the precision-recall curve)
    for scaled in (metrics[1e37], metrics[1e-30]):
        assert scaled["num_queries"] == metrics[1.0]["num_queries"]
        assert scaled["recall@1"] == metrics[1.0]["recall@1"]
        assert scaled == pytest.approx(metrics[1.0], abs=0.5), metrics
    assert metrics[1.0]["auroc"] != 50.0


def test_ordinary_descriptors_normalise_to_the_same_bits() -> None:
    """The scale fix leaves every descriptor `F.normalize` handles bit for bit as it was."""
    import torch.nn.functional as F

    from ualpr.evaluation.retrieval import unit_rows

    x = torch.from_numpy(np.random.default_rng(0).normal(size=(3, 500, 64)).astype(np.float32))
    x[0, :50] *= 1e6
    x[1, :50] *= 1e-6
    x[2, 0] = 0.0
    assert torch.equal(unit_rows(x), F.normalize(x, dim=-1))
    huge = x[0, 50:60] * 1e32
    assert torch.allclose(unit_rows(huge), F.normalize(x[0, 50:60].double(), dim=-1).float(),
                          atol=1e-6)


# --------------------------------------------------------------------------- what still works
def test_print_config_prints_the_resolved_configuration_and_writes_nothing(tmp_path, capsys,
                                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["benchmark", "--config", "smoke", "--set", "runtime.queries=7", "--seed", "2",
                 "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["seed"] == 2 and printed["runtime"]["queries"] == 7
    assert printed["name"] == "smoke" and not list(tmp_path.iterdir())


def test_a_folder_of_the_same_configuration_resumes_whatever_the_device(tmp_path) -> None:
    """Only another configuration is refused: the device is not part of what a run computes,
    and --overwrite reuses a folder on purpose (never one of another seed)."""
    from ualpr.benchmark.runner import check_same_benchmark, resolve_config
    from ualpr.configfile import shipped_config
    from ualpr.errors import ConfigError

    out = _other_config_run(tmp_path, device="cuda")
    smoke = shipped_config("smoke", "benchmark")
    check_same_benchmark(out, resolve_config(smoke, device="cpu"))
    other = resolve_config(smoke, [("runtime.queries", 9), ("intervals.resamples", 10)])
    with pytest.raises(ConfigError, match="differs in intervals.resamples, runtime.queries"):
        check_same_benchmark(out, other)
    check_same_benchmark(out, other, overwrite=True)
    with pytest.raises(ConfigError, match="seed"):
        check_same_benchmark(out, resolve_config(smoke, seed=5), overwrite=True)


def test_a_data_root_that_is_no_benchmark_leaves_nothing_behind(tmp_path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    out = tmp_path / "b"
    assert main(_smoke("--data-root", str(tmp_path / "empty"), "-o", str(out))) == 2
    assert "is not a benchmark folder" in capsys.readouterr().err
    assert not out.exists()


def test_evaluate_replaces_a_result_only_when_told(bench, tmp_path, capsys) -> None:
    out = tmp_path / "e"
    shutil.copytree(bench["evaluated"], out)
    assert main(_eval_args(bench, None, None, out, "--bootstrap", "0")) == 2
    assert main(_eval_args(bench, None, None, out, "--bootstrap", "0", "--overwrite")) == 0
    assert json.loads((out / "metrics.json").read_text())["num_queries"] > 0


def test_train_resume_with_nothing_to_resume_says_so(bench, tmp_path, capsys) -> None:
    """Issue 30: `--resume` on a folder with no run trained from scratch without a word."""
    run = tmp_path / "typo"
    assert main(["train", "--config", str(bench["config"]), "--data", str(bench["data"]),
                 "-o", str(run), "--resume", "-q"]) == 0
    err = capsys.readouterr().err
    assert "--resume: " in err and "no checkpoint to resume; training from scratch" in err
    assert (run / "model.safetensors").is_file()


def test_a_benchmark_run_is_refused_before_training_for_a_later_methods_typo(tmp_path,
                                                                             capsys) -> None:
    start = time.perf_counter()
    assert main(_smoke("--set", "methods.standard+learned.train.foldz=3", "-o",
                       str(tmp_path / "b"))) == 2
    assert "methods.standard+learned.train: unknown option(s) foldz" in capsys.readouterr().err
    assert time.perf_counter() - start < 30 and not (tmp_path / "b").exists()


def test_loop_closure_takes_a_kitti_root_holding_one_sequence(bench, tmp_path) -> None:
    root = bench["recording"].parent.parent
    assert main(["loop-closure", "--method", "scancontext", "-i", str(root), "--format",
                 "kitti", "-o", str(tmp_path / "lc"), "-q"]) == 0
    summary = json.loads((tmp_path / "lc" / "summary.json").read_text())
    # no absolute path is recorded: the options' paths are relative to the output folder
    assert summary["arguments"]["input"] == os.path.relpath(root, tmp_path / "lc")
    assert summary["arguments"]["out"] == "."
    assert str(tmp_path) not in (tmp_path / "lc" / "summary.json").read_text()
    assert str(tmp_path) not in (tmp_path / "lc" / "evaluation" / "config.json").read_text()


def test_threshold_json_names_its_tables_relative_to_itself(bench, tmp_path) -> None:
    table = _table(bench, tmp_path, "standard")
    assert main(["calibrate", str(table), "--target", "0.5", "--delta", "0.2", "-o",
                 str(tmp_path / "cal"), "-q"]) == 0
    text = (tmp_path / "cal" / "threshold.json").read_text()
    assert str(tmp_path) not in text
    assert json.loads(text)["tables"] == ["../res/queries.csv"]
    assert json.loads(text)["method"] == "standard"


# --------------------------------------------------------------------------- processes
def _ualpr(*argv: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.Popen([sys.executable, "-m", "ualpr", *argv], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)


def _children(pid: int) -> list[int]:
    """The living (not zombie) child processes of `pid`, from /proc."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for(condition, seconds: float = 120.0) -> None:
    end = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.2)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("command", ["generate", "benchmark"])
def test_sigterm_ends_the_workers_releases_the_folder_and_keeps_what_finished(tmp_path, capsys,
                                                                              command):
    """Issue 29: `kill` / `timeout` / a container stop sent SIGTERM to `ualpr generate` or
    `benchmark`, which died and left its world-rendering workers running. While the first
    process holds its folder a second is refused at once, naming it; after SIGTERM the workers
    end with it, the finished submaps are kept and the folder is free again."""
    from ualpr.fileio import HOLDER_NAME

    out = tmp_path / "out"
    argv = (["generate", "--config", "demo", "--workers", "2"] if command == "generate"
            else ["benchmark", "--config", "demo", "--device", "cpu"]) + ["-o", str(out), "-q"]
    proc = _ualpr(*argv)
    try:
        data = out if command == "generate" else out / "data"
        _wait_for(lambda: len(_children(proc.pid)) >= 2 and any(data.rglob("*.bin")))
        workers = _children(proc.pid)
        holder = json.loads((out / HOLDER_NAME).read_text())
        assert holder["pid"] == proc.pid and holder["command"] == f"ualpr {command}"
        start = time.perf_counter()
        assert main(argv) == 2  # the second process, while the first runs
        err = capsys.readouterr().err
        assert f"in use by `ualpr {command}`, process {proc.pid} on " in err, err
        assert time.perf_counter() - start < 30
        os.kill(proc.pid, signal.SIGTERM)  # the parent alone, as `kill` and `timeout` do
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 143, stderr
    assert stderr.strip().splitlines()[-1] == (f"ualpr {command}: terminated; finished outputs "
                                               "are kept, re-run to resume")
    _wait_for(lambda: not any(_alive(w) for w in workers), 30)
    assert not (out / HOLDER_NAME).exists()
    kept = list(data.rglob("*.bin"))
    assert kept and all(p.stat().st_size == 4096 * 3 * 8 for p in kept)
    from ualpr.fileio import output_lock

    with output_lock(out, "test"):  # free again
        pass


def test_a_second_train_on_a_held_run_folder_is_refused_at_once(bench, tmp_path, capsys):
    from ualpr.fileio import output_lock

    run = tmp_path / "run"
    with output_lock(run, "ualpr train"):  # as another process holding it would
        assert main(["train", "--config", str(bench["config"]), "--data", str(bench["data"]),
                     "-o", str(run), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"in use by `ualpr train`, process {os.getpid()} on " in err, err
    assert not run.exists()  # the holder made it for nothing: removed with the lock


def test_ensemble_member_jobs_share_their_out_but_not_a_member(bench, tmp_path, capsys):
    """A cluster trains an ensemble's members as separate jobs on one --out (`--member I`):
    each holds its member's folder, so they run side by side, and a second job of one member
    is refused."""
    from ualpr.fileio import output_lock

    out = tmp_path / "ens"
    argv = ["train", "--method", "ensemble", "--config", str(bench["config"]), "--data",
            str(bench["data"]), "-o", str(out), "-q", "--member"]
    with output_lock(out / "member_1", "ualpr train"):
        assert main([*argv, "1"]) == 2
        assert "in use by `ualpr train`" in capsys.readouterr().err
        assert main([*argv, "0"]) == 0
    assert (out / "member_0" / "model.safetensors").is_file()


def test_ctrl_c_releases_the_folder_and_says_what_is_kept(tmp_path, capsys, monkeypatch):
    from ualpr.data.synthetic import generate
    from ualpr.fileio import HOLDER_NAME, output_lock

    def interrupted(*args, **kwargs):
        assert (tmp_path / "w" / HOLDER_NAME).is_file()  # held while it works
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "generate", interrupted)
    assert main(["generate", "--config", "smoke", "-o", str(tmp_path / "w"), "-q"]) == 130
    assert capsys.readouterr().err == ("ualpr generate: interrupted; finished outputs are kept, "
                                       "re-run to resume\n")
    with output_lock(tmp_path / "w", "test"):  # released
        pass
