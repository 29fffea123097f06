"""A localiser over a whole raw recording: online loop closure, or against a saved map.

- `loop_closure`: the robot's case. Each scan, in time order, queries every earlier scan
  recorded more than `exclude_s` before it (the in-session protocol's database,
  `ualpr.data.sets.insession_database_sizes`), then joins the map (`Localizer.add`).
- `localize_recording`: a new recording against a map of an earlier one (`ualpr map build`).

Loop closure can verify every scan's candidates geometrically (`Verifying`,
`ualpr.localize.verified`): the decision is then the verified top-1, with its relative pose.

`write_session` writes `closures.csv` (one row per scan: its top-K candidates, uncertainty,
decision and P(correct); verified: the relative pose and the evidence appended), `route.png`
and `summary.json`. When the recording has poses, the metrics come from the benchmark's own
protocol code (in-session for loop closure, cross-run for a map:
`ualpr.evaluation.pipeline`), on the same descriptors or, verified, on the verified answers,
written to `evaluation/` exactly as `ualpr evaluate` writes them, plus the precision and
recall of the accepted closures at the radius and, verified, the closures' pose errors.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ualpr.data.raw import Recording
from ualpr.data.sets import CrossRunSet, InSessionSet, Submap
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import relative_paths, write_text_atomic
from ualpr.localize.localizer import NOTHING, Localization, Localizer
from ualpr.localize.verified import VerifiedHit, Verifying, decide, propose

CLOSURES_CSV = "closures.csv"
SUMMARY_JSON = "summary.json"
ROUTE_PNG = "route.png"
RELIABILITY_PNG = "reliability.png"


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
    verified: list[VerifiedHit | None] | None = None  # per scan, where the session verified
    used_gravity: bool = False  # the poses' roll and pitch levelled the scans
    used_heading: bool = False  # the poses' heading turned the scans (a map-aligned network)
    scan_seconds: np.ndarray | None = None  # per scan: from its points to the decision
    status: list[str] | None = None  # per scan: "ok", or why the stream could not use it
    map_scans: np.ndarray | None = None  # per map entry: the scan it is (loop closure)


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


def _read(recording: Recording, i: int, timer: _Timer) -> np.ndarray:
    t = time.perf_counter()
    scan = recording.load(recording.paths[i])
    timer.add("read", t)
    return scan


def _embed_scan(loc: Localizer, scan: np.ndarray, yaw: float | None, where: str,
                timer: _Timer) -> Embeddings:
    from ualpr.devices import synchronize

    t = time.perf_counter()
    cloud = loc.prepare(scan, yaw=yaw, where=where)
    t = timer.add("preprocess", t)
    with torch.inference_mode():
        emb = loc.method.embed(torch.from_numpy(cloud)[None])
    synchronize(loc.method.device)
    timer.add("network", t)
    return emb


def _embed(loc: Localizer, recording: Recording, i: int, timer: _Timer) -> Embeddings:
    scan = _read(recording, i, timer)
    return _embed_scan(loc, scan, yaw_of(recording.poses[i]), str(recording.paths[i]), timer)


def _heading_free(loc: Localizer) -> None:
    """Verified closures use no heading from the poses: a network that needs one is refused."""
    if loc.recipe is not None and loc.recipe.frame == "map-aligned":
        raise UalprError(f"method {loc.method.name!r} was trained on map-aligned submaps and "
                         "needs each scan's heading from the poses, which verified loop "
                         "closure never reads: train a sensor-frame network "
                         "(configs/train/minkloc3d_sensor.yaml) or verify Scan Context")


MAX_SCAN_POINTS = 1_000_000  # a scan of more is a stream fault, not a scan (a 128-beam
# spinning lidar at 2048 columns gives 262,144 points)


def _checked_scan(recording: Recording, i: int, last_time: float,
                  timer: _Timer) -> tuple[str, np.ndarray | None]:
    """("ok", points) for a scan the stream can use, else (why not, None): unreadable, empty,
    too many points, or a timestamp that does not move forward. A bad scan never stops the
    stream; it gets its status and the next scan is processed."""
    t = float(recording.timestamps[i])
    if not (math.isfinite(t) and t > last_time):
        return "timestamp not after the previous scan's", None
    try:
        scan = _read(recording, i, timer)
    except (UalprError, OSError, ValueError) as exc:
        return f"unreadable: {str(exc).splitlines()[0]}", None
    if scan.ndim != 2 or len(scan) == 0:
        return "empty", None
    if len(scan) > MAX_SCAN_POINTS:
        return f"{len(scan)} points, more than {MAX_SCAN_POINTS}", None
    return "ok", scan


def loop_closure(loc: Localizer, recording: Recording, *, exclude_s: float = 30.0, k: int = 5,
                 progress: bool = True, verifying: Verifying | None = None) -> SessionResult:
    """Online loop closure over `recording` with a map that starts empty and grows;
    `verifying`: every scan's candidates are verified geometrically and the verified top-1 is
    the decision. A scan the stream cannot use (`_checked_scan`, or one the input recipe
    refuses) gets a status other than "ok" and no answer, and never joins the map."""
    if len(loc):
        raise UalprError("loop closure starts from an empty map (the recording is the map)")
    if not (math.isfinite(exclude_s) and exclude_s >= 0):
        raise UalprError(f"--exclude-seconds must be a finite number >= 0, got {exclude_s!r}")
    locs = [loc]
    if verifying is not None:
        _heading_free(loc)
        if verifying.also is not None:
            _heading_free(verifying.also)
            locs.append(verifying.also)
        if loc.threshold is not None and loc.score != "verified":
            raise UalprError("the threshold was calibrated on the method's own uncertainty, "
                             "not on verified closures: calibrate on a verified run's "
                             "evaluation/queries.csv")
    elif loc.score == "verified":
        raise UalprError("the threshold was calibrated on verified closures: run loop "
                         "closure with --verify")
    timer, hits, embs, statuses, eligible, map_scans = _Timer(), [], [], [], [], []
    if verifying is not None:
        timer.seconds["verify"] = 0.0
    verified: list[VerifiedHit | None] = []
    geometries: list = []
    positions = recording.positions()
    want = k if verifying is None else max(k, verifying.k)
    per_scan = np.zeros(len(recording))
    last_time = -math.inf
    with _progress(len(recording), "loop closure", progress) as bar:
        for i in range(len(recording)):
            before = float(recording.timestamps[i] - exclude_s)
            eligible.append(loc.eligible(before) if math.isfinite(before) else 0)
            status, scan = _checked_scan(recording, i, last_time, timer)
            start = time.perf_counter()  # the scan's points in memory: the robot's latency
            yaw = yaw_of(recording.poses[i]) if verifying is None else None
            embedded = []
            if scan is not None:
                try:
                    embedded = [_embed_scan(source, scan, yaw, str(recording.paths[i]), timer)
                                for source in locs]
                except UalprError as exc:
                    status = f"refused: {str(exc).splitlines()[0]}"
            statuses.append(status)
            if status != "ok":
                hits.append(NOTHING)
                verified.append(None)
                bar.update(1)
                continue
            found = []
            for source, e in zip(locs, embedded, strict=True):
                t = time.perf_counter()
                found.append(source.query(e, k=want, before_s=before)[0])
                timer.add("search", t)
                source.add(None, position=positions[i], time_s=float(recording.timestamps[i]),
                           yaw=yaw_of(recording.poses[i]), pose=recording.poses[i],
                           name=_scan_name(recording, i), embedding=e)
            hit = found[0]
            if verifying is not None:
                hit, check = _verify(verifying, loc, recording, i, scan, found, geometries,
                                     int(eligible[-1]), timer)
                verified.append(check)
            hits.append(_keep(hit, k))
            embs.append(embedded[0])
            map_scans.append(i)
            last_time = float(recording.timestamps[i])
            per_scan[i] = time.perf_counter() - start
            bar.update(1)
    if not embs:
        raise UalprError(f"{recording.root}: no scan of the recording could be used "
                         f"(first: {statuses[0] if statuses else 'no scans'})")
    result = SessionResult("loop-closure", recording, list(loc.names), hits,
                           np.asarray(eligible, np.int64), _stack(embs), k, exclude_s,
                           timer.seconds,
                           used_heading=verifying is None and loc.recipe is not None
                           and loc.recipe.frame == "map-aligned", scan_seconds=per_scan,
                           status=statuses, map_scans=np.asarray(map_scans, np.int64))
    if verifying is not None:
        result.verified = verified
        result.used_gravity = verifying.gravity and verifying.verifier.options.level
    return result


def _keep(hit: Localization, k: int) -> Localization:
    """The localisation with its first `k` candidates (the verified session asks for more)."""
    from dataclasses import replace

    return hit if len(hit.candidates) <= k else replace(hit, candidates=hit.candidates[:k])


def _verify(verifying: Verifying, loc: Localizer, recording: Recording, i: int,
            scan: np.ndarray, found: list[Localization], geometries: list, eligible: int,
            timer: _Timer) -> tuple[Localization, VerifiedHit | None]:
    """Scan i's geometry (kept for its later turns as a candidate), and, when it has
    candidates, their verification and the verified localisation."""
    t = time.perf_counter()
    v = verifying.verifier
    gravity = recording.poses[i][:3, :3] if verifying.gravity else None
    geometry = v.geometry(scan, gravity)
    geometries.append(geometry)
    hit = found[0]
    check = None
    if hit.found:
        o = v.options
        proposal = propose(found, verifying.k, eligible, o.neighbours_of_top, o.neighbour_span)
        results = v.verify(geometry, [geometries[j] for j in proposal.entries], proposal.yaws)
        decision, best = decide(loc, hit, proposal, results)
        check = VerifiedHit(proposal.entries, results, best, hit, time.perf_counter() - t)
        hit = decision
    geometry.forget_query_role()
    timer.add("verify", t)
    return hit, check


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
POSE_COLUMNS = tuple(f"t{r}{c}" for r in range(4) for c in range(4))
EVIDENCE_COLUMNS = ("score", "overlap_query", "overlap_candidate", "inliers", "rmse_m",
                    "translation_m", "yaw_deg", "bev_peak", "bev_sharpness")


def write_closures_csv(path: Path, result: SessionResult, loc: Localizer) -> None:
    """One row per scan; a verified session appends the method's own answer (`method_match`,
    `method_uncertainty`), the verified top-1's evidence and T_query_from_match row-major
    (`t00`..`t33`: pose_match = pose_query @ T)."""
    k = result.k
    head = ["scan", "time_s", *[f"match_{j + 1}" for j in range(k)],
            *[f"similarity_{j + 1}" for j in range(k)], "uncertainty", "accepted", "p_correct"]
    if result.verified is not None:
        head += ["method_match", "method_uncertainty", *EVIDENCE_COLUMNS, *POSE_COLUMNS]
    if result.status is not None:
        head.append("status")
    tmp = path.with_name(f".tmp-{path.name}")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for i, hit in enumerate(result.hits):
            names = [c.name for c in hit.candidates] + [""] * (k - len(hit.candidates))
            sims = [_number(c.similarity, ".6f") for c in hit.candidates] + \
                [""] * (k - len(hit.candidates))
            row = [_scan_name(result.recording, i),
                   f"{result.recording.timestamps[i]:.6f}", *names, *sims,
                   "" if not hit.found else f"{hit.uncertainty:.6g}",
                   int(hit.accepted), "" if hit.p_correct is None else f"{hit.p_correct:.4f}"]
            if result.verified is not None:
                row += _verified_columns(result.verified[i])
            if result.status is not None:
                row.append(result.status[i])
            w.writerow(row)
    tmp.replace(path)


def _number(value: float, spec: str) -> str:
    return "" if value is None or not math.isfinite(value) else format(value, spec)


def _verified_columns(check: VerifiedHit | None) -> list[str]:
    if check is None:
        return [""] * (2 + len(EVIDENCE_COLUMNS) + len(POSE_COLUMNS))
    proposed = check.proposed
    v = check.verification
    evidence = [] if v is None else [v.score, *(v.evidence[c] for c in EVIDENCE_COLUMNS[1:])]
    return [proposed.path, _number(proposed.uncertainty, ".6g"),
            *(_number(x, ".6g") for x in evidence or [math.nan] * len(EVIDENCE_COLUMNS)),
            *(_number(x, ".9g") for x in (v.transform.reshape(-1) if v is not None
                                          else [math.nan] * 16))]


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
    if result.mode == "loop-closure":  # the map: the scans the stream could use, in order
        scans = [Submap(result.names[e], float(xy[i, 0]), float(xy[i, 1]),
                        float(rec.timestamps[i]), yaw_of(rec.poses[i]))
                 for e, i in enumerate(result.map_scans)]
        s = InSessionSet(rec.name, rec.root, scans)
        protocol = ProtocolOptions(exclude_seconds=float(result.exclude_s or 0.0),
                                   revisit_m=radius_m)
        if result.verified is not None:
            return _verified_evaluation(result, s, protocol)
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


def _verified_evaluation(result: SessionResult, s: InSessionSet, protocol: Any) -> Any:
    """The protocol's table, metrics and intervals of the verified answers: U is the verified
    one; `uncertainty_similarity` is the method's own, unverified, of its own top-1 (how well
    the retrieval alone would have told the verified closures apart)."""
    from ualpr.evaluation.pipeline import evaluation_of
    from ualpr.evaluation.protocols import descriptor_l1, insession_answers_table

    kept = result.map_scans
    n = len(kept)
    width = max([len(h.candidates) for h in result.hits] + [1])
    top = np.full((n, width), -1, np.int64)
    unc, unc_sim = np.full(n, np.nan), np.full(n, np.nan)
    for e, i in enumerate(kept):
        hit, check = result.hits[i], (result.verified or [])[i]
        if not hit.found:
            continue
        top[e, : len(hit.candidates)] = [c.index for c in hit.candidates]
        unc[e] = hit.uncertainty
        unc_sim[e] = -check.proposed.similarity if check is not None else hit.uncertainty
    table = insession_answers_table(s, top, unc, unc_sim, exclude_s=protocol.exclude_seconds,
                                    revisit_m=protocol.revisit_m,
                                    descriptor_l1=descriptor_l1(result.queries))
    return evaluation_of(s, table, protocol)


def closure_metrics(table: Any) -> dict[str, Any]:
    """Loop-closure detection from the protocol's table: recall at 100% precision (and at
    99 and 95), the best F1 and the area under the closure precision-recall curve, in %."""
    from ualpr.evaluation.metrics import closure_ap, max_f1, recall_at_precision

    if not len(table):
        return {}
    args = (table.correct, table.has_true_match, table.uncertainty)
    return {"recall@100%precision": recall_at_precision(*args),
            "recall@99%precision": recall_at_precision(*args, target=99.0),
            "recall@95%precision": recall_at_precision(*args, target=95.0),
            "max_f1": max_f1(*args), "closure_ap": closure_ap(*args)}


def pose_errors(result: SessionResult, loc: Localizer, radius_m: float) -> dict[str, Any]:
    """Translation (m) and rotation (degrees) errors of the verified relative poses against the
    poses: of the accepted closures, and of every verified top-1 within the radius."""
    from ualpr.localize.verified import relative_pose_error

    poses = result.recording.poses
    map_poses = loc.poses
    xy, map_xy = result.recording.positions(), loc.positions
    groups: dict[str, list[tuple[float, float]]] = {"accepted": [], "right_top1": []}
    for i, (hit, check) in enumerate(zip(result.hits, result.verified or [], strict=True)):
        if check is None or check.verification is None or not hit.found:
            continue
        truth = np.linalg.inv(poses[i]) @ map_poses[hit.index]
        error = relative_pose_error(check.verification.transform, truth)
        if float(np.hypot(*(map_xy[hit.index] - xy[i]))) <= radius_m:
            groups["right_top1"].append(error)
        if hit.accepted:
            groups["accepted"].append(error)

    def describe(errors: list[tuple[float, float]]) -> dict[str, Any]:
        if not errors:
            return {"count": 0}
        t, r = np.array(errors).T
        return {"count": len(errors),
                "translation_m": {"median": float(np.median(t)),
                                  "p95": float(np.percentile(t, 95)), "max": float(t.max())},
                "rotation_deg": {"median": float(np.median(r)),
                                 "p95": float(np.percentile(r, 95)), "max": float(r.max())}}

    return {name: describe(errors) for name, errors in groups.items()}


def write_session(out: str | Path, result: SessionResult, loc: Localizer, *, radius_m: float,
                  arguments: dict[str, Any]) -> dict[str, Any]:
    """`closures.csv`, `route.png`, `summary.json` and, from the poses, `evaluation/`."""
    from ualpr.evaluation.pipeline import json_value, write_evaluation
    from ualpr.localize.route import route_figure

    out = Path(out)
    arguments = relative_paths(arguments, out)  # summary.json names no machine's layout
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
        "detection": {key: json_value(v)
                      for key, v in closure_metrics(evaluation.table).items()},
        **({"status": dict(sorted(Counter(
            "ok" if x == "ok" else x.split(":")[0] for x in result.status).items()))}
           if result.status is not None else {}),
        "poses_used": {"scoring": True, "heading": result.used_heading,
                       "gravity": result.used_gravity},
        "ms_per_scan": {part: 1000.0 * s / n for part, s in result.seconds.items()},
        "recipe": None if loc.recipe is None else loc.recipe.to_dict(),
        "arguments": {k: json_value(v) for k, v in arguments.items()},
    }
    if result.verified is not None:
        summary["verified"] = {"pose_errors": pose_errors(result, loc, radius_m),
                               "candidates_per_scan": float(np.mean(
                                   [len(c.entries) for c in result.verified if c] or [0]))}
    if loc.p_correct is not None and len(evaluation.table):
        summary["calibration"] = _reliability(out / RELIABILITY_PNG, evaluation, loc)
    write_text_atomic(out / SUMMARY_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


def _reliability(path: Path, evaluation: Any, loc: Localizer) -> dict[str, Any]:
    """How well this session's P(correct) (the calibration's curve) matched its closures: the
    ECE, the band a calibrated model would score, and the reliability diagram."""
    from ualpr.evaluation.metrics import calibrated_ece_band, expected_calibration_error
    from ualpr.evaluation.reliability import reliability_diagrams

    table = evaluation.table
    p = np.clip(loc.p_correct(table.uncertainty), 0.0, 1.0)
    lo, hi = calibrated_ece_band(p)
    reliability_diagrams({evaluation.set.name: {loc.method.name: (table.correct, p)}}, path,
                         title="Reliability of the closures' P(correct)")
    ece = expected_calibration_error(table.correct, p)
    return {"ece": ece, "ece_calibrated_lo": lo, "ece_calibrated_hi": hi,
            "calibrated": bool(ece <= hi), "figure": path.name}


def summary_lines(summary: dict[str, Any], out: Path) -> list[str]:
    q, m = summary["closures"], summary["metrics"]

    def pct(v: Any) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def num(v: Any) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    cal = ("not calibrated: nothing accepted (pass --threshold from `ualpr calibrate`)"
           if not summary["calibrated"] else f"accept U <= {summary['threshold']:.6g}")
    ms = summary["ms_per_scan"]
    d = summary.get("detection", {})
    verified = " (verified)" if "verified" in summary else ""
    lines = [
        f"{summary['mode']}{verified} on {summary['recording']} ({summary['scans']} scans, "
        f"{summary['method']}, map {summary['map_entries']} entries): {cal}",
        f"  accepted {q['accepted']} closures, {q['accepted_correct']} within "
        f"{q['radius_m']:g} m: precision {pct(q['precision'])}, recall {pct(q['recall'])} "
        f"({q['scans_with_true_match']} scans had a true match)",
        f"  protocol: R@1 {num(m['recall@1'])}, AuROC {num(m['auroc'])}, AuER {num(m['auer'])} "
        f"over {m['num_queries']} queries",
    ]
    if d:
        lines.append(f"  detection: recall at 100% precision {num(d.get('recall@100%precision'))}"
                     f"%, max F1 {num(d.get('max_f1'))}%, AP {num(d.get('closure_ap'))}%")
    errors = summary.get("verified", {}).get("pose_errors", {}).get("accepted", {})
    if errors.get("count"):
        t, r = errors["translation_m"], errors["rotation_deg"]
        lines.append(f"  accepted closures' pose error: median {t['median']:.2f} m / "
                     f"{r['median']:.2f} deg, 95th percentile {t['p95']:.2f} m / "
                     f"{r['p95']:.2f} deg")
    lines += ["  ms per scan: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()),
              f"  -> {out / CLOSURES_CSV}, {out / ROUTE_PNG}, {out / SUMMARY_JSON}"]
    return lines
