"""A localiser over a whole raw recording: online loop closure, or against a saved map.

- `loop_closure`: the robot's case. Each scan, in time order, queries every earlier scan
  recorded more than `exclude_s` before it (the in-session protocol's database,
  `ualpr.data.sets.insession_database_sizes`), then joins the map (`Localizer.add`).
- `localize_recording`: a new recording against a map of an earlier one (`ualpr map build`).

`write_session` writes `closures.csv` (one row per scan: its top-K candidates, uncertainty,
decision and P(correct)), `route.png` and `summary.json`. When the recording has poses, the
metrics come from the benchmark's own protocol code on the same descriptors (in-session for
loop closure, cross-run for a map: `ualpr.evaluation.pipeline.evaluate`), written to
`evaluation/` exactly as `ualpr evaluate` writes them, plus the precision and recall of the
accepted closures at the radius.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ualpr.data.raw import Recording
from ualpr.data.sets import CrossRunSet, InSessionSet, Submap, insession_database_sizes
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import write_text_atomic
from ualpr.localize.localizer import Localization, Localizer

CLOSURES_CSV = "closures.csv"
SUMMARY_JSON = "summary.json"
ROUTE_PNG = "route.png"


def yaw_of(pose: np.ndarray) -> float:
    """The heading (rad) of a (4, 4) sensor-to-world pose: the rotation about the world z."""
    return float(math.atan2(pose[1, 0], pose[0, 0]))


@dataclass
class SessionResult:
    """What a localiser said about every scan of a recording."""

    mode: str  # "loop-closure" or "localize"
    recording: Recording
    names: list[str]
    hits: list[Localization]
    eligible: np.ndarray  # map entries each scan could match
    queries: Embeddings  # the scans' descriptors, in recording order
    k: int
    exclude_s: float | None = None
    seconds: dict[str, float] = field(default_factory=dict)


def _scan_name(recording: Recording, i: int) -> str:
    return recording.paths[i].stem


def _progress(total: int, what: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit="scan", disable=not enabled, leave=False)


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {"read": 0.0, "preprocess": 0.0, "network": 0.0,
                                          "search": 0.0}

    def add(self, part: str, since: float) -> float:
        now = time.perf_counter()
        self.seconds[part] += now - since
        return now


def _embed(loc: Localizer, recording: Recording, i: int, timer: _Timer) -> Embeddings:
    from ualpr.devices import synchronize

    t = time.perf_counter()
    scan = recording.load(recording.paths[i])
    t = timer.add("read", t)
    cloud = loc.prepare(scan, yaw=yaw_of(recording.poses[i]), where=str(recording.paths[i]))
    t = timer.add("preprocess", t)
    with torch.inference_mode():
        emb = loc.method.embed(torch.from_numpy(cloud)[None])
    synchronize(loc.method.device)
    timer.add("network", t)
    return emb


def loop_closure(loc: Localizer, recording: Recording, *, exclude_s: float = 30.0, k: int = 5,
                 progress: bool = True) -> SessionResult:
    """Online loop closure over `recording` with a map that starts empty and grows."""
    if len(loc):
        raise UalprError("loop closure starts from an empty map (the recording is the map)")
    if not (math.isfinite(exclude_s) and exclude_s >= 0):
        raise UalprError(f"--exclude-seconds must be a finite number >= 0, got {exclude_s!r}")
    sizes = insession_database_sizes(recording.timestamps, exclude_s)
    timer, hits, embs = _Timer(), [], []
    positions = recording.positions()
    with _progress(len(recording), "loop closure", progress) as bar:
        for i in range(len(recording)):
            emb = _embed(loc, recording, i, timer)
            t = time.perf_counter()
            before = float(recording.timestamps[i] - exclude_s)
            hit = loc.query(emb, k=k, before_s=before)[0]  # eligible: exactly sizes[i]
            timer.add("search", t)
            loc.add(None, position=positions[i], time_s=float(recording.timestamps[i]),
                    yaw=yaw_of(recording.poses[i]), pose=recording.poses[i],
                    name=_scan_name(recording, i), embedding=emb)
            hits.append(hit)
            embs.append(emb)
            bar.update(1)
    return SessionResult("loop-closure", recording, list(loc.names), hits, sizes,
                         _stack(embs), k, exclude_s, timer.seconds)


def add_recording(loc: Localizer, recording: Recording, *, progress: bool = True) -> None:
    """Every scan of `recording` into the map (`ualpr map build`), with its pose and time."""
    timer, positions = _Timer(), recording.positions()
    with _progress(len(recording), "map build", progress) as bar:
        for i in range(len(recording)):
            emb = _embed(loc, recording, i, timer)
            loc.add(None, position=positions[i], time_s=float(recording.timestamps[i]),
                    yaw=yaw_of(recording.poses[i]), pose=recording.poses[i],
                    name=_scan_name(recording, i), embedding=emb)
            bar.update(1)


def localize_recording(loc: Localizer, recording: Recording, *, k: int = 5,
                       progress: bool = True) -> SessionResult:
    """Every scan of `recording` against the map `loc` holds (the map does not change)."""
    if len(loc) == 0:
        raise UalprError("the map is empty")
    timer, hits, embs = _Timer(), [], []
    with _progress(len(recording), "localize", progress) as bar:
        for i in range(len(recording)):
            emb = _embed(loc, recording, i, timer)
            t = time.perf_counter()
            hits.append(loc.query(emb, k=k)[0])
            timer.add("search", t)
            embs.append(emb)
            bar.update(1)
    names = [_scan_name(recording, i) for i in range(len(recording))]
    return SessionResult("localize", recording, names, hits, np.full(len(recording), len(loc)),
                         _stack(embs), k, None, timer.seconds)


def _stack(embs: list[Embeddings]) -> Embeddings:
    mean = torch.cat([e.mean for e in embs], dim=1)
    var = None if embs[0].variance is None else torch.cat([e.variance for e in embs], dim=1)
    return Embeddings(mean.cpu(), None if var is None else var.cpu())


# --------------------------------------------------------------------------- outputs
def write_closures_csv(path: Path, result: SessionResult, loc: Localizer) -> None:
    k = result.k
    head = ["scan", "time_s", *[f"match_{j + 1}" for j in range(k)],
            *[f"similarity_{j + 1}" for j in range(k)], "uncertainty", "accepted", "p_correct"]
    tmp = path.with_name(f".tmp-{path.name}")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for i, hit in enumerate(result.hits):
            names = [c.name for c in hit.candidates] + [""] * (k - len(hit.candidates))
            sims = [f"{c.similarity:.6f}" for c in hit.candidates] + \
                [""] * (k - len(hit.candidates))
            w.writerow([result.names[i] if result.mode == "loop-closure" else
                        _scan_name(result.recording, i),
                        f"{result.recording.timestamps[i]:.6f}", *names, *sims,
                        "" if not hit.found else f"{hit.uncertainty:.6g}",
                        int(hit.accepted), "" if hit.p_correct is None else
                        f"{hit.p_correct:.4f}"])
    tmp.replace(path)


def closure_quality(result: SessionResult, loc: Localizer, radius_m: float) -> dict[str, Any]:
    """Precision and recall of the accepted closures at `radius_m`, against the poses: a
    closure is right when its top-1 lies within the radius; recall counts the scans that had a
    map entry within the radius among the eligible ones."""
    xy = result.recording.positions()
    map_xy = loc.positions
    right, has_match = [], []
    for i, hit in enumerate(result.hits):
        n = int(result.eligible[i])
        pool = map_xy[:n]
        d = np.hypot(*(pool - xy[i]).T) if n else np.zeros(0)
        has_match.append(bool(n) and bool((d <= radius_m).any()))
        right.append(hit.found and float(np.hypot(*(map_xy[hit.index] - xy[i]))) <= radius_m)
    right_a, match_a = np.array(right, bool), np.array(has_match, bool)
    accepted = np.array([h.accepted for h in result.hits], bool)
    n_acc = int(accepted.sum())
    return {
        "radius_m": radius_m, "scans": len(result.hits),
        "scans_with_candidates": int(sum(h.found for h in result.hits)),
        "scans_with_true_match": int(match_a.sum()),
        "top1_correct": int(right_a.sum()),
        "accepted": n_acc, "accepted_correct": int((accepted & right_a).sum()),
        "precision": (float((accepted & right_a).sum() / n_acc) if n_acc else None),
        "recall": (float((accepted & right_a).sum() / match_a.sum()) if match_a.sum() else None),
    }


def protocol_evaluation(result: SessionResult, loc: Localizer, radius_m: float) -> Any:
    """The benchmark's metrics (R@1, AuROC, AuER, intervals) of this session, from the
    protocol code `ualpr evaluate` runs, on the session's own descriptors."""
    from ualpr.evaluation.pipeline import evaluate
    from ualpr.evaluation.protocols import ProtocolOptions

    rec = result.recording
    xy = rec.positions()
    if result.mode == "loop-closure":
        scans = [Submap(result.names[i], float(xy[i, 0]), float(xy[i, 1]),
                        float(rec.timestamps[i]), yaw_of(rec.poses[i])) for i in range(len(rec))]
        s = InSessionSet(rec.name, rec.root, scans)
        protocol = ProtocolOptions(exclude_seconds=float(result.exclude_s or 0.0),
                                   revisit_m=radius_m)
        return evaluate(s, result.queries, result.names, loc.method.match, protocol,
                        exact_database=not loc.method.block_safe)
    map_xy = loc.positions
    database = [Submap(f"map/{n}", float(p[0]), float(p[1])) for n, p in
                zip(loc.names, map_xy, strict=True)]
    queries = [Submap(f"scan/{result.names[i]}", float(xy[i, 0]), float(xy[i, 1]),
                      float(rec.timestamps[i])) for i in range(len(rec))]
    s = CrossRunSet(rec.name, rec.root, [database, queries], [[], queries], [[], []])
    db = loc.database
    both = Embeddings(torch.cat([db.mean, result.queries.mean], dim=1),
                      None if db.variance is None else
                      torch.cat([db.variance, result.queries.variance], dim=1))
    paths = [e.path for e in database] + [e.path for e in queries]
    return evaluate(s, both, paths, loc.method.match, ProtocolOptions(positive_m=radius_m))


def write_session(out: str | Path, result: SessionResult, loc: Localizer, *, radius_m: float,
                  arguments: dict[str, Any]) -> dict[str, Any]:
    """`closures.csv`, `route.png`, `summary.json` and, from the poses, `evaluation/`."""
    from ualpr.evaluation.pipeline import json_value, write_evaluation
    from ualpr.localize.route import route_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_closures_csv(out / CLOSURES_CSV, result, loc)
    quality = closure_quality(result, loc, radius_m)
    evaluation = protocol_evaluation(result, loc, radius_m)
    metrics = write_evaluation(out / "evaluation", evaluation, arguments)
    route_figure(out / ROUTE_PNG, result, loc, radius_m)
    n = max(1, len(result.hits))
    summary = {
        "mode": result.mode, "recording": result.recording.name,
        "format": result.recording.format, "scans": len(result.hits),
        "map_entries": len(loc), "method": loc.method.name, "k": result.k,
        "exclude_s": result.exclude_s, "threshold": loc.threshold, "score": loc.score,
        "calibrated": loc.threshold is not None,
        "p_correct": loc.p_correct is not None,
        "closures": quality,
        "metrics": {key: json_value(metrics.get(key)) for key in
                    ("num_queries", "num_no_match", "recall@1", "recall@1_ci", "auroc",
                     "auroc_ci", "auer", "auer_ci")},
        "ms_per_scan": {part: 1000.0 * s / n for part, s in result.seconds.items()},
        "recipe": None if loc.recipe is None else loc.recipe.to_dict(),
        "arguments": {k: json_value(v) for k, v in arguments.items()},
    }
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


def summary_lines(summary: dict[str, Any], out: Path) -> list[str]:
    q, m = summary["closures"], summary["metrics"]

    def pct(v: Any) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def num(v: Any) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    cal = ("not calibrated: nothing accepted (pass --threshold from `ualpr calibrate`)"
           if not summary["calibrated"] else f"accept U <= {summary['threshold']:.6g}")
    ms = summary["ms_per_scan"]
    return [
        f"{summary['mode']} on {summary['recording']} ({summary['scans']} scans, "
        f"{summary['method']}, map {summary['map_entries']} entries): {cal}",
        f"  accepted {q['accepted']} closures, {q['accepted_correct']} within "
        f"{q['radius_m']:g} m: precision {pct(q['precision'])}, recall {pct(q['recall'])} "
        f"({q['scans_with_true_match']} scans had a true match)",
        f"  protocol: R@1 {num(m['recall@1'])}, AuROC {num(m['auroc'])}, AuER {num(m['auer'])} "
        f"over {m['num_queries']} queries",
        "  ms per scan: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()),
        f"  -> {out / CLOSURES_CSV}, {out / ROUTE_PNG}, {out / SUMMARY_JSON}",
    ]
