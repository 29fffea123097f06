"""Loop closure on raw recordings, with and without geometric verification, side by side.

For each recording (KITTI layout) and each configuration, `ualpr loop-closure`'s own code runs
the in-session protocol (30 s exclusion, 10 m revisit radius, as a robot would): Scan Context
alone and verified; with `--runs`, a network alone, verified, and verified together with Scan
Context's candidates; with `--peers`, MapClosures on its own odometry with its shipped
configuration (`benchmarks/peers/map_closures.py`: the `peers` extra, and how its closures
between local maps become answers per scan). Per configuration it reports R@1 of the ranking
that decides, recall at 100% precision (the share of revisits a robot's map gains before the
first wrong closure), max F1, the closure AP, the AuROC of the uncertainty, the relative-pose
errors of the closures accepted at 100% precision (against the recording's poses) and ms per
scan (median and mean); MapClosures also in its own unit, closures between local maps.
Development recordings were used to choose the verification's configuration; say which are
which.

    python benchmarks/compare_loop_closure.py REC [REC ...] [--runs RUN] [--peers] \
        --write OUT.json [--update]

Prints a table per recording and, as its last line, the JSON it writes.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ualpr.data.raw import read_recording
from ualpr.evaluation.metrics import auroc
from ualpr.localize import Localizer
from ualpr.localize.session import closure_metrics, loop_closure, protocol_evaluation
from ualpr.localize.verified import Verifying, relative_pose_error
from ualpr.verification import Verifier, load_verify_options

EXCLUDE_S, RADIUS_M = 30.0, 10.0
PEER = Path(__file__).resolve().parent / "peers" / "map_closures.py"


@functools.cache
def peer() -> ModuleType:
    """The MapClosures adapter, loaded from beside this script (benchmarks/ is no package)."""
    spec = importlib.util.spec_from_file_location("ualpr_peer_map_closures", PEER)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def recording_name(path: str) -> str:
    """A recording's name in the results: its folder's, or for a KITTI sequence
    (`DATASET/sequences/NN`) the dataset's, with `/NN` unless it is sequence 00."""
    p = Path(path).resolve()
    if p.parent.name != "sequences":
        return p.name
    return p.parent.parent.name + ("" if p.name == "00" else f"/{p.name}")


def _accepted_at_full_precision(table: Any) -> np.ndarray:
    """The rows a threshold at the recall-at-100%-precision point accepts (ties together)."""
    order = np.argsort(table.uncertainty, kind="stable")
    u = table.uncertainty[order]
    wrong = np.cumsum(~table.correct[order])
    ok = np.flatnonzero(wrong == 0)
    accepted = np.zeros(len(u), bool)
    if len(ok):
        last = ok[-1]
        while last >= 0 and last + 1 < len(u) and u[last + 1] == u[last]:
            last -= 1  # a tie with the first wrong closure is not accepted
        accepted[order[: last + 1]] = True
    return accepted


def evaluate_configuration(path: str, fmt: str, name: str, method: str, runs: list[str],
                           verify: str | None, also: str | None, gravity: bool,
                           device: str = "cpu") -> dict:
    rec = read_recording(fmt, path)
    loc = Localizer.from_runs(method, runs, device=device)
    loc.place_radius_m = RADIUS_M
    verifying = None
    if verify is not None:
        extra = Localizer.from_runs(also, [], device=device) if also else None
        verifying = Verifying(Verifier(load_verify_options(verify), radius_m=RADIUS_M), k=10,
                              also=extra, gravity=gravity)
    start = time.perf_counter()
    result = loop_closure(loc, rec, exclude_s=EXCLUDE_S, k=5, progress=False,
                          verifying=verifying)
    seconds = time.perf_counter() - start
    evaluation = protocol_evaluation(result, loc, RADIUS_M)
    table = evaluation.table
    row = {"configuration": name, "queries": len(table),
           "revisits": int(table.has_true_match.sum()),
           "recall@1": evaluation.summary["recall@1"],
           "auroc": auroc(table.correct, table.uncertainty) if len(table) else math.nan,
           **closure_metrics(table),
           "ms_per_scan": 1000 * float(np.median(result.scan_seconds)),
           "ms_per_scan_mean": 1000 * float(np.mean(result.scan_seconds)),
           "seconds": seconds}
    if result.verified is not None:
        accepted = _accepted_at_full_precision(table)
        index = {n: i for i, n in enumerate(result.names)}
        errors = []
        for r in np.flatnonzero(accepted):
            i, j = index[str(table.query_path[r])], index[str(table.top1_path[r])]
            check = result.verified[i]
            truth = np.linalg.inv(rec.poses[i]) @ rec.poses[j]
            errors.append(relative_pose_error(check.verification.transform, truth))
        if errors:
            t, rot = np.array(errors).T
            row.update(accepted=len(errors), translation_median_m=float(np.median(t)),
                       translation_p95_m=float(np.percentile(t, 95)),
                       rotation_median_deg=float(np.median(rot)),
                       rotation_p95_deg=float(np.percentile(rot, 95)))
    return row


def evaluate_peer(path: str, fmt: str) -> dict:
    """MapClosures' row: the same protocol's metrics of its answers per scan, its ms per scan
    (odometry, map building and queries, from reading each scan) and its own-unit figures."""
    adapter = peer()
    rec = read_recording(fmt, path)
    start = time.perf_counter()
    run = adapter.run_map_closures(rec)
    seconds = time.perf_counter() - start
    return {"configuration": "MapClosures",
            **adapter.scan_metrics(run, rec, EXCLUDE_S, RADIUS_M),
            "ms_per_scan": 1000 * float(np.median(run.scan_seconds)),
            "ms_per_scan_mean": 1000 * float(np.mean(run.scan_seconds)),
            "seconds": seconds, "own_unit": adapter.own_unit(run, rec, EXCLUDE_S, RADIUS_M),
            "shipped": run.config}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recordings", nargs="+", help="recording folders (KITTI layout)")
    parser.add_argument("--format", default="kitti")
    parser.add_argument("--runs", default=None, help="a sensor-frame Standard run (a network)")
    parser.add_argument("--verify", default="default", help="the verification config")
    parser.add_argument("--no-gravity", action="store_true", help="do not level the scans")
    parser.add_argument("--peers", action="store_true", help="also MapClosures (the `peers` "
                        "extra: map-closures, kiss-icp)")
    parser.add_argument("--write", type=Path, default=None, help="the JSON file to write")
    parser.add_argument("--update", action="store_true", help="keep the other recordings of "
                        "an existing --write file (the same protocol and verification)")
    parser.add_argument("--device", default="cpu", help="where the network runs (cpu: the "
                        "2-core figures the docs quote)")
    args = parser.parse_args(argv)
    if args.peers and not peer().available():
        parser.error(f"--peers: MapClosures is not installed: {peer().INSTALL}")
    configurations = [("Scan Context", "scancontext", [], None, None),
                      ("Scan Context, verified", "scancontext", [], args.verify, None)]
    if args.runs:
        configurations += [("network", "standard", [args.runs], None, None),
                           ("network, verified", "standard", [args.runs], args.verify, None),
                           ("network + Scan Context, verified", "standard", [args.runs],
                            args.verify, "scancontext")]
    doc: dict[str, Any] = {"protocol": {"exclude_s": EXCLUDE_S, "revisit_m": RADIUS_M},
                           "verify": args.verify, "gravity": not args.no_gravity,
                           "recordings": {}, "conditions": {}}
    if args.update and args.write is not None and args.write.is_file():
        old = json.loads(args.write.read_text())
        if {k: old.get(k) for k in ("protocol", "verify", "gravity")} != \
                {k: doc[k] for k in ("protocol", "verify", "gravity")}:
            parser.error(f"--update: {args.write} has another protocol or verification")
        doc["recordings"], doc["conditions"] = old["recordings"], old.get("conditions", {})
    for path in args.recordings:
        name = recording_name(path)
        load = os.getloadavg()[0]
        rows = [evaluate_configuration(path, args.format, label, method, runs, verify, also,
                                       not args.no_gravity, args.device)
                for label, method, runs, verify, also in configurations]
        if args.peers:
            rows.append(evaluate_peer(path, args.format))
        doc["recordings"][name] = rows
        # the machine's 1-minute load before and after: the timings are only as good as it
        doc["conditions"][name] = {"cpus": os.cpu_count(), "load_start": load,
                                   "load_end": os.getloadavg()[0]}
        if args.write is not None:  # after each recording: a long run keeps what it finished
            args.write.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"{name}:")
        print(f"  {'configuration':<36}{'R@1':>7}{'R@100P':>8}{'F1':>7}{'AP':>7}{'AuROC':>7}"
              f"{'ms/scan':>9}{'mean':>7}")
        for r in rows:
            print(f"  {r['configuration']:<36}{r['recall@1']:>7.1f}"
                  f"{r.get('recall@100%precision', math.nan):>8.1f}"
                  f"{r.get('max_f1', math.nan):>7.1f}{r.get('closure_ap', math.nan):>7.1f}"
                  f"{r['auroc']:>7.1f}{r['ms_per_scan']:>9.1f}{r['ms_per_scan_mean']:>7.1f}")
            if "own_unit" in r:
                u = r["own_unit"]
                print(f"    MapClosures' own unit: {u['local_maps']} local maps, "
                      f"{u['accepted']} closures accepted ({u['accepted_right']} right), "
                      f"{u['found_pairs']} of {u['place_pairs']} map pairs that share a place")
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
