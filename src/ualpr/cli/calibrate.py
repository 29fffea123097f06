"""`ualpr calibrate`: a rejection threshold with a precision guarantee, from per-query tables.

    ualpr calibrate RESULTS/<set>/queries.csv [more ...] --target 0.99 --delta 0.1 --out DIR
                    [--score native|similarity] [--holdout 0.3 --seed 0]

Reads the `queries.csv` of `ualpr evaluate` (or folders holding one), pools their rows as
calibration data and writes `DIR/threshold.json`: accept a match when its uncertainty <= the
threshold, so that with probability >= 1 - delta at least `target` of the accepted matches are
right on data like the calibration's (`ualpr.calibration`, docs/localization.md), and the
isotonic P(correct | U) of the same queries (`p_correct`, read by `ualpr.Localizer`). `--holdout`
keeps a random share of the distinct queries out of the calibration to report the precision and
coverage the threshold gets on them.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ualpr.calibration import (
    Calibration,
    calibrate_threshold,
    evaluate_threshold,
    fit_correctness,
    min_accepted,
)
from ualpr.cli.options import (
    HelpFormatter,
    add_out_option,
    add_quiet_option,
    examples,
    non_negative,
    probability,
    seed,
)
from ualpr.errors import DataFormatError, UalprError
from ualpr.evaluation.table import QueryTable
from ualpr.fileio import (
    check_output_dir,
    read_json,
    relative_paths,
    remove_stale_temps,
    write_text_atomic,
)

THRESHOLD_JSON = "threshold.json"
QUERIES_CSV = "queries.csv"
COLUMNS = {"native": "uncertainty", "similarity": "uncertainty_similarity"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate", help="calibrate a rejection threshold for a target precision",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr calibrate runs/demo/results/oldtown/ensemble/oldtown/queries.csv \\\n"
            "      --target 0.99 --delta 0.1 --out cal/",
            "ualpr calibrate eval/a eval/b --score similarity --holdout 0.3 --seed 1"),
    )
    p.add_argument("tables", nargs="+", type=Path, metavar="QUERIES",
                   help="queries.csv files written by `ualpr evaluate`, or folders holding one")
    p.add_argument("--target", type=probability, default=0.99,
                   help="precision to guarantee among accepted matches")
    p.add_argument("--delta", type=probability, default=0.1,
                   help="the guarantee fails with probability at most delta")
    p.add_argument("--score", choices=tuple(COLUMNS), default="native",
                   help="native: the method's own uncertainty (column `uncertainty`); "
                        "similarity: -cosine of the top-1 (`uncertainty_similarity`)")
    p.add_argument("--holdout", type=non_negative, default=0.0,
                   help="share of distinct queries kept out of calibration to check it (0..0.9)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the --holdout split")
    p.add_argument("--method", default=None,
                   help="method name to record (default: from config.json beside the table)")
    add_out_option(p, "where threshold.json goes (default: the first table's folder)",
                   required=False)
    add_quiet_option(p, "summary: only the path of threshold.json")
    p.set_defaults(func=handler)


def _csv(path: Path) -> Path:
    """The per-query table a path names (a folder: its queries.csv); a metrics file or another
    file is refused, naming the table calibration reads."""
    csv = path / QUERIES_CSV if path.is_dir() else path
    if csv.suffix.lower() != ".csv":
        beside = csv.parent / QUERIES_CSV
        raise UalprError(f"{path}: not a per-query table; calibrate reads the {QUERIES_CSV} "
                         "`ualpr evaluate` writes"
                         + (f" (here: {beside})" if beside.is_file() else ""))
    return csv


def _distinct(csvs: list[Path]) -> None:
    """One table given twice (or a copy of it) would count each of its queries twice: a
    guarantee over twice the queries, for the same data."""
    import hashlib

    seen: dict[Any, Path] = {}
    for csv in csvs:
        try:
            key = hashlib.sha256(csv.read_bytes()).hexdigest() if csv.is_file() else csv
        except OSError:
            key = csv  # unreadable: its reader says why
        if key in seen:
            raise UalprError(f"{csv}: the same table as {seen[key]}; each query would count "
                             "twice (give every table once)")
        seen[key] = csv


def _one_method(csvs: list[Path], given: str | None) -> str | None:
    """The method the tables are of (config.json beside each), which must be one: a threshold
    is a property of one method's uncertainty."""
    methods = {csv: m for csv in csvs if (m := _method_of(csv)) is not None}
    named = set(methods.values())
    if len(named) > 1:
        first, *rest = sorted(methods.items(), key=lambda kv: str(kv[0]))
        other = next(kv for kv in rest if kv[1] != first[1])
        raise UalprError(f"{other[0]}: a table of method {other[1]!r}, but {first[0]} is of "
                         f"{first[1]!r}; calibrate each method on its own tables")
    if given is not None and named and given not in named:
        raise UalprError(f"--method {given}: the tables are of method {named.pop()!r}")
    return given or (named.pop() if named else None)


def _method_of(csv: Path) -> str | None:
    config = csv.parent / "config.json"
    if not config.is_file():
        return None
    try:
        args = read_json(config, "evaluation config").get("arguments", {})
    except DataFormatError:
        return None
    method = args.get("method") if isinstance(args, dict) else None
    return None if method is None else str(method)


def _verified(csv: Path) -> bool:
    """Whether the table holds verified closures (`ualpr loop-closure --verify`): its native
    uncertainty is then the verified one, and the threshold applies to verified closures."""
    config = csv.parent / "config.json"
    try:
        args = read_json(config, "evaluation config").get("arguments", {}) \
            if config.is_file() else {}
    except DataFormatError:
        return False
    return isinstance(args, dict) and bool(args.get("verify"))


def _query_groups(table: QueryTable, source: int) -> np.ndarray:
    """One id per distinct query: its cross-run rows (one per database run) split together."""
    keys = np.stack([np.full(len(table), source), np.unique(table.set_name,
                     return_inverse=True)[1].reshape(-1), table.query_run, table.query_index], 1)
    return keys


def split_holdout(groups: np.ndarray, share: float, seed: int) -> np.ndarray:
    """A boolean mask of held-out rows: a random `share` of the distinct query groups."""
    _, inverse = np.unique(groups, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    num = int(inverse.max()) + 1 if len(inverse) else 0
    held = np.random.default_rng(seed).permutation(num)[: int(round(share * num))]
    return np.isin(inverse, held)


def _finite(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def refusal(cal: Calibration) -> str:
    """Why no threshold reaches the target, in one line."""
    need = min_accepted(cal.target_precision, cal.delta)
    why = (f"only {cal.num_queries} calibration queries, and even with no error at least "
           f"{need} must be accepted" if cal.num_queries < need else
           f"among the {need} most certain calibration queries the errors are already too many")
    return (f"no threshold reaches precision {cal.target_precision:g} at delta {cal.delta:g}: "
            f"{why}; the rule would accept nothing (lower --target, raise --delta, or calibrate "
            "on more queries)")


def handler(args: argparse.Namespace) -> int:
    if not 0.0 <= args.holdout <= 0.9:
        raise UalprError(f"--holdout must be in [0, 0.9], got {args.holdout}")
    csvs = [_csv(p) for p in args.tables]
    _distinct(csvs)
    method = _one_method(csvs, args.method) or "unknown"
    out = args.out if args.out is not None else csvs[0].parent
    check_output_dir(out)
    remove_stale_temps(out, recursive=False, of=THRESHOLD_JSON)
    column = COLUMNS[args.score]
    correct, u, groups = [], [], []
    verified = {_verified(csv) for csv in csvs}
    if len(verified) > 1:
        raise UalprError("the tables mix verified and unverified closures: calibrate each "
                         "kind on its own")
    score = "verified" if verified == {True} and args.score == "native" else args.score
    for i, csv in enumerate(csvs):
        table = QueryTable.from_csv(csv)
        correct.append(table.correct)
        u.append(getattr(table, column))
        groups.append(_query_groups(table, i))
    c, unc, g = np.concatenate(correct), np.concatenate(u), np.concatenate(groups)
    if len(c) == 0:
        raise UalprError(f"{csvs[0]}: the per-query table(s) hold no rows")
    held = split_holdout(g, args.holdout, args.seed) if args.holdout > 0 else np.zeros(len(c), bool)
    cal = calibrate_threshold(c[~held], unc[~held], args.target, args.delta)
    if not cal.feasible:
        raise UalprError(refusal(cal))
    record: dict[str, Any] = {
        **{k: _finite(v) for k, v in cal.to_dict().items()},
        "accept": "uncertainty <= threshold", "score": score, "column": column,
        "method": method, "tables": relative_paths(csvs, out),
        # P(correct | U) on the same queries: the probability a deployed closure carries
        "p_correct": fit_correctness(c[~held], unc[~held]).to_dict(),
    }
    if held.any():
        precision, coverage, accepted = evaluate_threshold(c[held], unc[held], cal.threshold)
        record["holdout"] = {"num_queries": int(held.sum()), "num_accepted": accepted,
                             "precision": _finite(precision), "coverage": coverage,
                             "seed": args.seed, "share": args.holdout}
    write_text_atomic(out / THRESHOLD_JSON, json.dumps(record, indent=2) + "\n")
    if args.quiet:
        print(out / THRESHOLD_JSON)
        return 0
    print(f"{method} ({score} uncertainty): accept U <= {cal.threshold:.6g}")
    print(f"  calibration: {cal.num_accepted} of {cal.num_queries} queries accepted "
          f"(coverage {100 * cal.coverage:.1f}%), precision {100 * cal.precision:.2f}%; "
          f"error bound {100 * cal.error_bound:.2f}% <= {100 * (1 - cal.target_precision):.2f}% "
          f"at confidence {100 * (1 - cal.delta):.0f}%")
    if "holdout" in record:
        h = record["holdout"]
        shown = "n/a" if h["precision"] is None else f"{100 * h['precision']:.2f}%"
        print(f"  held out: {h['num_accepted']} of {h['num_queries']} accepted "
              f"(coverage {100 * h['coverage']:.1f}%), precision {shown}")
    print(f"  -> {out / THRESHOLD_JSON}")
    return 0
