"""Render the README's result sections from the committed results file (`make readme`).

Every number the README quotes about the demo comes from `docs/results/demo.json`, which the
demo benchmark wrote (`OUT/results.json`). A section of a Markdown file between

    <!-- results:NAME -->  ...  <!-- /results:NAME -->

is replaced by `BLOCKS[NAME](doc)`. `python tools/render_docs.py` rewrites the files;
`--check` exits 1 naming every section that differs (a test runs it), so a changed results file
and a stale README cannot land together.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))  # this checkout's display names, whatever is installed
from ualpr.methods import display_name  # noqa: E402 - after the path it comes from

RESULTS = REPO / "docs" / "results" / "demo.json"
FILES = [REPO / "README.md", REPO / "docs" / "methods.md", REPO / "docs" / "benchmark.md",
         REPO / "docs" / "worlds.md", REPO / "docs" / "localization.md"]

ABLATION = REPO / "docs" / "results" / "learned_ablation.json"
PAPER = ("standard", "ppe", "stun", "dropout", "ensemble")
METRICS = (("recall@1", "R@1", +1), ("auroc", "AuROC", +1), ("auer", "AuER", -1))
MARK = {1: "▲", -1: "▼", 0: "", None: ""}  # None: too few resampling units for a verdict


def _num(v: Any, digits: int = 1) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _signed(v: Any) -> str:
    return "–" if v is None else f"{v:+.1f}"


def _train(doc: dict) -> str:
    return next(iter(doc["cells"]))


def _sets(doc: dict) -> list[str]:
    cells = doc["cells"][_train(doc)]
    return list(next(iter(cells.values())))


def _name(method: str) -> str:
    return display_name(method)  # the one name tables, figures and the console use


def demo_table(doc: dict) -> str:
    """Table I in brief: R@1 / AuROC / AuER per test set and on average, best of the paper's
    five methods in bold."""
    train = _train(doc)
    cells, averages = doc["cells"][train], doc["averages"][train]
    sets = _sets(doc)
    methods = list(cells)
    first = cells[methods[0]]
    head = []
    for s in sets:
        label = s + ("†" if first[s]["novel"] else "")
        if doc["sets"].get(s, {}).get("protocol") == "in-session":
            label += " (in-session)"
        units = doc["sets"].get(s, {}).get("bootstrap_units")
        head.append(label + (f" [{units}]" if units is not None else ""))
    lines = ["| method | " + " | ".join(head) + " | average |",
             "|---|" + "---|" * (len(sets) + 1)]
    best: dict[tuple[str, str], float] = {}
    for column in [*sets, "average"]:
        for key, _, direction in METRICS:
            values = [(averages[m]["all"] if column == "average" else cells[m][column]).get(key)
                      for m in PAPER if m in cells]
            finite = [v for v in values if v is not None]
            if finite:
                best[(column, key)] = max(v * direction for v in finite) * direction
    for m in methods:
        row = []
        for column in [*sets, "average"]:
            entry = averages[m]["all"] if column == "average" else cells[m][column]
            parts = []
            for key, _, _ in METRICS:
                text = _num(entry.get(key))
                if m in PAPER and entry.get(key) is not None and \
                        abs(entry[key] - best.get((column, key), math.inf)) < 1e-9:
                    text = f"**{text}**"
                parts.append(text)
            row.append(" / ".join(parts))
        lines.append(f"| {_name(m)} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def demo_differences(doc: dict) -> str:
    """Each method minus Standard on the average over the test sets, with the interval."""
    train = _train(doc)
    base = doc["baseline"]
    averages = doc["averages"][train]
    groups = (("all", "all test sets"), ("novel", "novel test sets"))
    head = [f"Δ{label} ({name})" for _, name in groups for _, label, _ in METRICS]
    lines = ["| method | " + " | ".join(head) + " |", "|---|" + "---:|" * len(head)]
    for m, entry in averages.items():
        if m == base:
            continue
        cells = []
        for group, _ in groups:
            e, b = entry[group], averages[base][group]
            for key, _, _ in METRICS:
                ci = e.get(f"{key}_vs_{base}_ci")
                if e.get(key) is None or b.get(key) is None:
                    cells.append("–")
                    continue
                text = _signed(e[key] - b[key])
                if ci and None not in ci:
                    text += f" [{ci[0]:+.1f}, {ci[1]:+.1f}]{MARK[e.get(f'{key}_verdict', 0)]}"
                cells.append(text)
        lines.append(f"| {_name(m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _verdict_phrase(doc: dict, method: str, key: str, group: str = "all") -> str:
    train, base = _train(doc), doc["baseline"]
    e, b = doc["averages"][train][method][group], doc["averages"][train][base][group]
    ci = e.get(f"{key}_vs_{base}_ci")
    diff = e[key] - b[key]
    if not ci or None in ci:
        return f"{diff:+.1f} (no interval)"
    word = {1: "better", -1: "worse", 0: "not separated",
            None: "no verdict (fewer than 20 resampling units)"}[e.get(f"{key}_verdict", 0)]
    return f"{diff:+.1f} [{ci[0]:+.1f}, {ci[1]:+.1f}], {word}"


def demo_verdict(doc: dict) -> str:
    """What the demo decides about the paper's claim, in one paragraph of numbers."""
    train = _train(doc)
    averages = doc["averages"][train]
    ens, std = averages["ensemble"]["all"], averages["standard"]["all"]
    flagged = [f"{_name(m)} on {ts} ({e['degeneracy']['reason']})"
               for m, by_set in doc["cells"][train].items() for ts, e in by_set.items()
               if (e.get("degeneracy") or {}).get("degenerate")]
    sets = doc["sets"]
    loops = [f"{s}: {v['queries']} queries, {v['with_true_match']} revisits"
             for s, v in sets.items() if v.get("protocol") == "in-session"]
    text = (
        f"On average over the {len(_sets(doc))} test sets, Ensembles reach R@1 "
        f"{_num(ens['recall@1'])} / AuROC {_num(ens['auroc'])} / AuER {_num(ens['auer'])} "
        f"against Standard's {_num(std['recall@1'])} / {_num(std['auroc'])} / "
        f"{_num(std['auer'])}. Ensemble minus Standard: R@1 "
        f"{_verdict_phrase(doc, 'ensemble', 'recall@1')}; AuROC "
        f"{_verdict_phrase(doc, 'ensemble', 'auroc')}; AuER "
        f"{_verdict_phrase(doc, 'ensemble', 'auer')} (95% paired-bootstrap intervals of the "
        f"difference; \"not separated\": the demo cannot tell the two apart on that metric). "
        f"In-session loops: {'; '.join(loops)}. "
    )
    text += ("Degeneracy check of the native uncertainties "
             "([what it checks](docs/benchmark.md#degenerate-uncertainties)): "
             + (f"flagged {'; '.join(flagged)}." if flagged else "no method is flagged."))
    return text


def demo_runtime(doc: dict) -> str:
    ms = doc.get("runtime_ms", {})
    if "standard" not in ms:
        return "Run times were not measured."
    base = ms["standard"]
    parts = [f"{_name(m)} {v:.1f}" + ("" if m == "standard" else f" ({v / base:.1f}×)")
             for m, v in ms.items()]
    return (f"Run time per query at batch 1 on {doc.get('machine') or 'the demo machine'} (ms): "
            + ", ".join(parts) + ".")


def demo_time(doc: dict) -> str:
    steps = doc.get("step_seconds", {})
    total = sum(steps.values())
    parts = ", ".join(f"{v / 60:.1f} min {k}" for k, v in steps.items() if v >= 1)
    return (f"On {doc.get('machine') or 'the demo machine'} (no GPU) the committed demo run "
            f"took {total / 60:.1f} minutes: {parts} (`step_seconds` of docs/results/demo.json; "
            "wall-clock time, which other work on the same cores stretches).")


def demo_one_pass(doc: dict) -> str:
    """The one-pass ensembles against Standard and Ensembles: mean native AuROC, cost."""
    train = _train(doc)
    averages, ms = doc["averages"][train], doc.get("runtime_ms", {})
    parts = []
    for m in ("standard", "ensemble", "distilled", "packed"):
        if m not in averages:
            continue
        text = f"{_name(m)} {_num(averages[m]['all']['auroc'])}"
        if m != "standard":
            text += f" ({_verdict_phrase(doc, m, 'auroc')})"
        if m in ms and "standard" in ms:
            text += f", {ms[m] / ms['standard']:.1f}× Standard's time per query"
        parts.append(text)
    return "mean native AuROC over the test sets: " + "; ".join(parts) + "."


def demo_loops(doc: dict) -> str:
    loops = [f"`{s}`: {v['queries']} queries, {v['with_true_match']} revisits, "
             f"{100 * v['no_match'] / max(v['queries'], 1):.0f}% without a true match"
             for s, v in doc["sets"].items() if v.get("protocol") == "in-session"]
    return "; ".join(loops) + "."


def demo_directions(doc: dict) -> str:
    """The in-session revisits split by direction: R@1 and native AuROC of those driven the
    same way and of those driven in reverse, per loop and method."""
    train = _train(doc)
    cells = doc["cells"][train]
    loops = [s for s, v in doc["sets"].items() if v.get("protocol") == "in-session"
             and any("num_reverse" in cells[m].get(s, {}) for m in cells)]
    if not loops:
        return "(no in-session set carries headings)"
    first = next(m for m in cells if "num_reverse" in cells[m].get(loops[0], {}))
    head = [f"{s} ({cells[first][s]['num_same_direction']} same / "
            f"{cells[first][s]['num_reverse']} reverse)" for s in loops]
    lines = ["| method | " + " | ".join(head) + " |", "|---|" + "---:|" * len(loops)]
    for m, by_set in cells.items():
        parts = [" / ".join(_num(by_set.get(s, {}).get(k)) for k in (
            "recall@1_same_direction", "recall@1_reverse", "auroc_same_direction",
            "auroc_reverse")) for s in loops]
        lines.append(f"| {_name(m)} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def demo_learned(doc: dict) -> str:
    """standard+learned against Standard and Ensembles on the novel sets: AuROC, AuER, cost,
    the goal's verdict, and the calibration error per test set."""
    train = _train(doc)
    averages, cells, ms = doc["averages"][train], doc["cells"][train], doc.get("runtime_ms", {})
    if "standard+learned" not in averages:
        return "The committed demo results have no `standard+learned` row."
    lines = ["| method (novel sets) | R@1 | AuROC | AuER | time per query |",
             "|---|---:|---:|---:|---:|"]
    for m in ("standard", "standard+margin", "ensemble", "standard+learned"):
        if m not in averages:
            continue
        e = averages[m]["novel"]
        row = [_num(e.get("recall@1"))]
        for key in ("auroc", "auer"):
            text = _num(e.get(key))
            if m != doc["baseline"]:
                text += f" ({_verdict_phrase(doc, m, key, 'novel')})"
            row.append(text)
        ratio = ms[m] / ms["standard"] if m in ms and "standard" in ms else None
        row.append("–" if ratio is None else f"{ratio:.2f}× Standard's")
        lines.append(f"| {_name(m)} | " + " | ".join(row) + " |")
    learned, ens = averages["standard+learned"]["novel"], averages["ensemble"]["novel"]
    ratio = (ms["standard+learned"] / ms["standard"]
             if "standard+learned" in ms and "standard" in ms else math.nan)
    parts = []
    for label, margin in (("AuROC >= Ensemble's", learned["auroc"] - ens["auroc"]),
                          ("AuER <= Ensemble's", ens["auer"] - learned["auer"])):
        parts.append(f"{label}: " + ("met" if margin >= 0 else f"missed by {-margin:.1f} points"))
    parts.append(f"cost <= 1.1× Standard's: {'met' if ratio <= 1.1 else 'missed'} "
                 f"({ratio:.2f}×)")
    by_set = cells["standard+learned"]
    ece = ", ".join(f"{name}{'†' if v['novel'] else ''} {_ece(v)}" for name, v in by_set.items())
    return ("\n".join(lines) + "\n\nThe goal (an ensemble's uncertainty at one network's "
            "cost), on these averages: " + "; ".join(parts)
            + f". Expected calibration error of P(correct) = 1 - U (%, 15 equal-mass bins; "
            "† novel), with the most a perfectly calibrated model with the same predictions "
            f"scores on that set (the upper end of its 95% band): {ece}.")


def _ece(cell: dict) -> str:
    """A cell's ECE beside the calibrated band's upper end, and the verdict."""
    ece, hi = cell.get("ece"), cell.get("ece_calibrated_hi")
    if ece is None or hi is None:
        return _num(ece)
    return f"{_num(ece)} (calibrated ≤ {_num(hi)}: {'calibrated' if ece <= hi else 'not'})"


def learned_ablation(doc: dict) -> str:
    """The feature-group ablation of `benchmarks/ablate_learned.py`, from its JSON file."""
    if not ABLATION.is_file():
        return "No ablation results committed (docs/results/learned_ablation.json)."
    ab = json.loads(ABLATION.read_text(encoding="utf-8"))
    lines = ["| variant | AuROC | AuER | ECE |", "|---|---:|---:|---:|"]
    for row in ab["variants"]:
        n = row["novel"]
        lines.append(f"| {row['variant']} | {_num(n['auroc'])} | {_num(n['auer'])} | "
                     f"{_num(n['ece'])} |")
    return "\n".join(lines) + f"\n\nNovel sets: {', '.join(ab['novel_sets'])}."


# The learned error model where nothing was tuned: `configs/benchmark/heldout.yaml` runs.
HELDOUT = {"seed 1": REPO / "docs" / "results" / "heldout_seed1.json",
           "seed 2": REPO / "docs" / "results" / "heldout_seed2.json",
           "trained on suburb": REPO / "docs" / "results" / "heldout_suburb.json"}


def _pair(entry: dict, key: str, other: str) -> str:
    ci = entry.get(f"{key}_vs_{other}_ci")
    return "–" if not ci or None in ci else f"[{ci[0]:+.1f}, {ci[1]:+.1f}]"


def learned_heldout(doc: dict) -> str:
    """standard+learned minus Standard and minus Ensembles (mean over the novel sets, paired
    95% intervals) on the demo (where its features were chosen) and on the held-out runs, and
    whether the gain over Standard is established."""
    runs = [("demo, seed 0 (features chosen here)", doc)]
    runs += [(label, json.loads(path.read_text(encoding="utf-8")))
             for label, path in HELDOUT.items() if path.is_file()]
    lines = ["| run | trained on | mean AuROC: Standard / Ensemble / learned | learned − "
             "Standard | learned − Ensemble | R@1 learned − Ensemble |",
             "|---|---|---|---:|---:|---:|"]
    held_out_lows = []
    for label, d in runs:
        train = _train(d)
        av = d["averages"][train]
        if "standard+learned" not in av:
            continue
        learned, std, ens = (av[m]["novel"] for m in ("standard+learned", "standard",
                                                        "ensemble"))
        base, ref = d["baseline"], d.get("reference") or "ensemble"
        gain = learned["auroc"] - std["auroc"]
        lines.append(
            f"| {label} | {train} | {_num(std['auroc'])} / {_num(ens['auroc'])} / "
            f"{_num(learned['auroc'])} | {_signed(gain)} {_pair(learned, 'auroc', base)} | "
            f"{_signed(learned['auroc'] - ens['auroc'])} {_pair(learned, 'auroc', ref)} | "
            f"{_signed(learned['recall@1'] - ens['recall@1'])} "
            f"{_pair(learned, 'recall@1', ref)} |")
        if d is not doc:
            ci = learned.get(f"auroc_vs_{base}_ci")
            held_out_lows.append(ci[0] if ci and None not in ci else math.nan)
    met = len(held_out_lows) == len(HELDOUT) and all(lo > 0 for lo in held_out_lows)
    return ("\n".join(lines) + "\n\nMean over each run's novel test sets; [lo, hi]: the "
            "paired 95% bootstrap interval of the difference. The gain of standard+learned "
            "over Standard in AuROC is **" + ("met" if met else "not established")
            + "** where nothing was tuned (the rule, fixed before the held-out runs: its "
            "interval excludes 0 on both other seeds and on the other training world).")


# `benchmarks/compare_loop_closure.py --write`: loop closure with and without verification,
# and MapClosures (`--peers`).
LOOP_CLOSURE = REPO / "docs" / "results" / "loop_closure.json"
DEVELOPMENT = ("HKU_1", "HKU_2")  # the recordings the verification was chosen on
PEER = "MapClosures"


def verified_loop_closure(doc: dict) -> str:
    """Per recording, each configuration's R@1, recall at 100% precision, max F1, AP, AuROC,
    the pose errors of the closures accepted at 100% precision and ms per scan; then the
    issue's goals on the development recordings, MapClosures in its own unit and, on the
    generated recordings, the goal against it, met or by how far."""
    if not LOOP_CLOSURE.is_file():
        return "No loop-closure results committed (docs/results/loop_closure.json)."
    lc = json.loads(LOOP_CLOSURE.read_text(encoding="utf-8"))
    lines = ["| recording | configuration | R@1 | recall @ 100% precision | max F1 | AP | "
             "AuROC | pose error of accepted, median / p95 | ms per scan, median / mean |",
             "|---|---|---:|---:|---:|---:|---:|---|---:|"]
    goals, own, against = [], [], []
    for name, rows in lc["recordings"].items():
        role = " (development)" if name in DEVELOPMENT else ""
        for r in rows:
            pose = "–"
            if r.get("accepted"):
                pose = (f"{r['translation_median_m']:.2f} / {r['translation_p95_m']:.2f} m, "
                        f"{r['rotation_median_deg']:.2f} / {r['rotation_p95_deg']:.2f}°")
            lines.append(f"| {name}{role} | {r['configuration']} | {_num(r['recall@1'])} | "
                         f"{_num(r.get('recall@100%precision'))} | {_num(r.get('max_f1'))} | "
                         f"{_num(r.get('closure_ap'))} | {_num(r['auroc'])} | {pose} | "
                         f"{_num(r['ms_per_scan'])} / {_num(r.get('ms_per_scan_mean'))} |")
        verified = [r for r in rows if "verified" in r["configuration"]]
        plain = [r for r in rows if "verified" not in r["configuration"]
                 and r["configuration"] != PEER]
        peer = next((r for r in rows if r["configuration"] == PEER), None)
        best = max(verified, key=lambda r: r.get("recall@100%precision") or 0, default=None)
        if name in DEVELOPMENT and best and plain:
            r100 = best.get("recall@100%precision") or 0.0
            top = max(p["recall@1"] for p in plain)
            checks = [f"recall at 100% precision {_num(r100)} "
                      + ("(goal 50: met)" if r100 >= 50 else f"(goal 50: missed by "
                                                            f"{_num(50 - r100)})"),
                      f"R@1 {_num(best['recall@1'])} against the best unverified "
                      f"{_num(top)} ({'met' if best['recall@1'] >= top else 'missed'})",
                      f"AuROC {_num(best['auroc'])} "
                      f"({'met' if best['auroc'] >= 90 else 'missed'}, goal 90)"]
            if best.get("accepted"):
                ok = (best["translation_median_m"] < 0.5 and best["rotation_median_deg"] < 2
                      and best["translation_p95_m"] < 1.5 and best["rotation_p95_deg"] < 5)
                checks.append("pose error median < 0.5 m / 2°, 95th percentile < 1.5 m / 5°: "
                              + ("met" if ok else "missed"))
            goals.append(f"{name} ({best['configuration']}): " + "; ".join(checks))
        if peer is not None:
            own.append(_peer_own_unit(name, peer["own_unit"]))
            if name not in DEVELOPMENT and best:
                against.append(_goal_against_peer(name, best, peer))
    text = "\n".join(lines)
    if goals:
        text += "\n\nThe goals on the development recordings: " + ". ".join(goals) + "."
    if own:
        text += ("\n\nMapClosures in its own unit (closures between local maps; right: the "
                 "relative pose within the revisit radius of the recording's; accepted: more "
                 "inliers than its `inliers_threshold`): " + ". ".join(own) + ".")
    if against:
        text += ("\n\nThe goal on the generated recordings (recall at 100% precision of "
                 "ualpr's verified loop closure at least MapClosures', at no more mean ms per "
                 "scan): " + ". ".join(against) + ".")
    protocol = lc.get("protocol", {})
    loads = [v for c in lc.get("conditions", {}).values() for v in (c["load_start"],
                                                                     c["load_end"])]
    shared = (f", at a 1-minute load of {min(loads):.1f}-{max(loads):.1f}, its own included"
              if loads else "")
    text += (f"\n\nIn-session, {protocol.get('exclude_s', 30):g} s exclusion, "
             f"{protocol.get('revisit_m', 10):g} m revisit radius; the verification config "
             f"`{lc.get('verify', 'default')}`; ms per scan: the wall time from reading a raw "
             "scan to its decision, median and mean over the recording "
             "(`benchmarks/compare_loop_closure.py`, 2 CPU cores shared with other work"
             f"{shared}: the timings are noisy).")
    return text


def _peer_own_unit(name: str, u: dict) -> str:
    """One recording's MapClosures figures in its own unit, as a sentence."""
    maps = u["local_maps"]
    text = (f"{name}: {maps} local map{'s' if maps != 1 else ''} "
            f"({u['scans_per_map_median']:.0f} scans{' each on the median' if maps > 1 else ''}"
            f"), {u['candidates']} candidates ({u['candidates_right']} "
            f"right), {u['accepted']} accepted ({u['accepted_right']} right), "
            f"{u['found_pairs']} of the {u['place_pairs']} pairs of maps that share a place "
            "found")
    if u.get("accepted_translation_error_median_m") is not None:
        text += (f", the right accepted ones' pose error "
                 f"{u['accepted_translation_error_median_m']:.2f} m / "
                 f"{u['accepted_rotation_error_median_deg']:.1f}° on the median")
    if u.get("odometry_error_per_map_median_percent") is not None:
        text += (f"; its odometry's error over a local map "
                 f"{u['odometry_error_per_map_median_percent']:.1f}% of the distance")
    return text


def _goal_against_peer(name: str, best: dict, peer: dict) -> str:
    """Whether ualpr's best verified row meets the goal against MapClosures on a recording."""
    ours, theirs = best.get("recall@100%precision") or 0.0, peer.get("recall@100%precision") or 0.0
    ms, peer_ms = best["ms_per_scan_mean"], peer["ms_per_scan_mean"]
    recall = ("met" if ours >= theirs else f"missed by {_num(theirs - ours)} points")
    speed = ("met" if ms <= peer_ms else f"missed by {_num(ms - peer_ms)} ms")
    return (f"{name} ({best['configuration']}): recall at 100% precision {_num(ours)} against "
            f"{_num(theirs)} ({recall}), {_num(ms)} against {_num(peer_ms)} ms per scan "
            f"({speed})")


REAL = {"generalist": REPO / "docs" / "results" / "hku.json",
        "demo": REPO / "docs" / "results" / "demo_hku.json"}
REAL_SETS = ("HKU_1", "HKU_2", "HKU_cross")
# Scan Context on a recording's raw scans: `ualpr loop-closure`'s summary.json, one per set.
REAL_RAW = {"HKU_1": REPO / "docs" / "results" / "hku1_scancontext_raw.json",
            "HKU_2": REPO / "docs" / "results" / "hku2_scancontext_raw.json"}


def _network_rows(path: Path, label: str) -> list[tuple[str, str, dict]]:
    """(network, method, {set: cell}) of a results file's real-recording cells."""
    if not path.is_file():
        return []
    doc = json.loads(path.read_text(encoding="utf-8"))
    train = _train(doc)
    return [(label if m != "scancontext" else "none (handcrafted)", m, by_set)
            for m, by_set in doc["cells"][train].items()
            if any(s in by_set for s in REAL_SETS)]


def _interval(cell: dict, key: str) -> str:
    ci = cell.get(f"{key}_ci")
    return f" [{_num(ci[0])}, {_num(ci[1])}]" if ci else ""


def _real_goal(s: str, rows: list[tuple[str, str, dict]], raw: dict | None) -> str | None:
    """One recording's verdict on the issue's two goals: the best network's R@1 against Scan
    Context's (on the same submaps and, where committed, on raw scans), and the best AuROC."""
    sc = next((r[2][s] for r in rows if r[1] == "scancontext" and s in r[2]), None)
    nets = [r for r in rows if r[1] != "scancontext" and r[2].get(s, {}).get("recall@1")
            is not None]
    scored = [r for r in rows if r[2].get(s, {}).get("auroc") is not None]
    if not nets or sc is None or not scored:
        return None
    net, bm, cells = max(nets, key=lambda r: r[2][s]["recall@1"])
    best = cells[s]["recall@1"]
    versus = [(sc["recall@1"], f"Scan Context's {_num(sc['recall@1'])}"
               f"{_interval(sc, 'recall@1')} on the same submaps")]
    if raw:
        versus.append((raw["metrics"]["recall@1"],
                       f"its {_num(raw['metrics']['recall@1'])} on raw scans"))
    against = " and ".join(
        (f"{_num(best - r)} points above" if best > r else f"{_num(r - best)} points below")
        + f" {what}" for r, what in versus)
    anet, am, acells = max(scored, key=lambda r: r[2][s]["auroc"])
    top = acells[s]["auroc"]
    return (f"{s}: the best network R@1 ({_name(bm)}, {net}, {_num(best)}"
            f"{_interval(cells[s], 'recall@1')}) is {against}; the best AuROC ({_name(am)}, "
            f"{anet}) is {_num(top)}, "
            + ("meeting 75" if top >= 75 else f"{_num(75 - top)} short of 75"))


def real_lidar(doc: dict) -> str:
    """The real development recordings: R@1 / AuROC of every method of the demo's network and
    of the generalist, and Scan Context; the issue's two goals, met or by how far; how many
    revisits each loop has per direction; Scan Context on raw scans."""
    rows = _network_rows(REAL["demo"], "demo (old town only)")
    general = _network_rows(REAL["generalist"], "generalist")
    rows += [r for r in general if r[1] != "scancontext" or not any(
        x[1] == "scancontext" for x in rows)]
    if not rows:
        return "No real-recording results committed (docs/results/hku.json, demo_hku.json)."
    sets = [s for s in REAL_SETS if any(s in r[2] for r in rows)]
    lines = ["| network | method | " + " | ".join(f"{s} R@1 / AuROC" for s in sets) + " |",
             "|---|---|" + "---:|" * len(sets)]
    for net, m, by_set in rows:
        lines.append(f"| {net} | {_name(m)} | " + " | ".join(
            f"{_num(by_set.get(s, {}).get('recall@1'))} / {_num(by_set.get(s, {}).get('auroc'))}"
            for s in sets) + " |")
    raws = {s: json.loads(p.read_text(encoding="utf-8")) for s, p in REAL_RAW.items()
            if p.is_file()}
    goals = [g for s in sets if (g := _real_goal(s, rows, raws.get(s)))]
    text = "\n".join(lines)
    if goals:
        text += ("\n\nThe goals, per recording (R@1 with its 95% block-bootstrap interval): "
                 + "; ".join(goals) + ".")
    directions = [f"{s} {c['num_same_direction']} same-direction and {c['num_reverse']} reverse"
                  for s in sets for c in [rows[0][2].get(s, {})] if "num_reverse" in c]
    if directions:
        text += ("\n\nRevisits by direction (within 90 degrees of the earlier heading or not): "
                 + "; ".join(directions) + ".")
    for s, raw in raws.items():
        m = raw["metrics"]
        text += (f"\n\nScan Context on the raw scans of {s} "
                 f"(`ualpr loop-closure --method scancontext`, {raw['exclude_s']:g} s): R@1 "
                 f"{_num(m['recall@1'])}, AuROC {_num(m['auroc'])} over {m['num_queries']} "
                 "queries.")
    return text


def generalist_vs_demo(doc: dict) -> str:
    """Standard's R@1 / AuROC per generated test set: the demo's network against the
    generalist's (the same test sets, byte for byte)."""
    if not REAL["generalist"].is_file():
        return "No generalist results committed (docs/results/hku.json)."
    gen = json.loads(REAL["generalist"].read_text(encoding="utf-8"))
    g = gen["cells"][_train(gen)]["standard"]
    d = doc["cells"][_train(doc)]["standard"]
    sets = [s for s in _sets(doc) if s in g]
    lines = ["| network (Standard) | " + " | ".join(sets) + " |", "|---|" + "---:|" * len(sets)]
    for label, cells in (("demo (old town only)", d), ("generalist", g)):
        lines.append(f"| {label} | " + " | ".join(
            f"{_num(cells[s].get('recall@1'))} / {_num(cells[s].get('auroc'))}" for s in sets)
            + " |")
    steps = gen.get("step_seconds", {})
    if "train" in steps:
        lines.append(f"\nThe generalist trained in {steps['train'] / 60:.0f} min on "
                     f"{gen.get('machine') or 'the benchmark machine'}, after "
                     f"{steps.get('generate', 0) / 60:.0f} min generating its worlds "
                     "(`step_seconds` of docs/results/hku.json).")
    return "\n".join(lines)


BLOCKS: dict[str, Callable[[dict], str]] = {
    "real-lidar": real_lidar, "generalist-vs-demo": generalist_vs_demo,
    "demo-learned": demo_learned, "learned-ablation": learned_ablation,
    "learned-heldout": learned_heldout, "verified-loop-closure": verified_loop_closure,
    "demo-loops": demo_loops, "demo-one-pass": demo_one_pass, "demo-directions": demo_directions,
    "demo-table": demo_table, "demo-differences": demo_differences,
    "demo-verdict": demo_verdict, "demo-runtime": demo_runtime, "demo-time": demo_time,
}
_BLOCK = re.compile(r"(<!-- results:([\w-]+) -->\n)(.*?)(<!-- /results:\2 -->)", re.S)


def render_text(text: str, doc: dict) -> str:
    def replace(match: re.Match) -> str:
        name = match.group(2)
        if name not in BLOCKS:
            raise KeyError(f"unknown results block {name!r}")
        return f"{match.group(1)}{BLOCKS[name](doc).rstrip()}\n{match.group(4)}"

    return _BLOCK.sub(replace, text)


def stale(files: list[Path], doc: dict) -> list[str]:
    """The files whose results blocks differ from what the results file renders."""
    return [str(p) for p in files if p.is_file()
            and render_text(p.read_text(encoding="utf-8"), doc) != p.read_text(encoding="utf-8")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--check", action="store_true", help="only report stale sections")
    args = parser.parse_args(argv)
    doc = json.loads(args.results.read_text(encoding="utf-8"))
    if args.check:
        bad = stale(FILES, doc)
        for path in bad:
            print(f"{path}: results sections differ from {args.results}; run `make readme`")
        return 1 if bad else 0
    for path in FILES:
        if path.is_file():
            text = path.read_text(encoding="utf-8")
            new = render_text(text, doc)
            if new != text:
                path.write_text(new, encoding="utf-8")
                print(f"updated {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
