"""The committed numbers that a change moved: two results.json files, averages side by side.

For the "Changed numbers" section of docs/benchmark.md: the text comes from the files the
benchmark wrote, the old one read from git.

    python tools/changed_numbers.py OLD_REV docs/results/demo.json [--group novel]

Prints a Markdown table (mean R@1 / AuROC / AuER over the group's sets, old -> new) and the
methods and sets that only one of the two files has.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

KEYS = ("recall@1", "auroc", "auer")


def _at_revision(rev: str, path: Path) -> dict:
    repo = Path(__file__).resolve().parents[1]
    text = subprocess.run(["git", "show", f"{rev}:{path.resolve().relative_to(repo)}"],
                          cwd=repo, check=True, capture_output=True, text=True).stdout
    return json.loads(text)


def _cell(values: dict | None, key: str) -> str:
    return "–" if values is None or key not in values else f"{values[key]:.1f}"


def changed_numbers(old: dict, new: dict, group: str) -> str:
    """The Markdown table of averages (old -> new) for every training set and method."""
    lines = ["| trained on | method | " + " | ".join(f"{k} (old → new)" for k in KEYS) + " |",
             "|---|---|" + "---:|" * len(KEYS)]
    for train, methods in new["averages"].items():
        before = old.get("averages", {}).get(train, {})
        for method, groups in methods.items():
            was = before.get(method, {}).get(group)
            now = groups.get(group)
            cells = [f"{_cell(was, k)} → {_cell(now, k)}" for k in KEYS]
            lines.append(f"| {train} | {method} | " + " | ".join(cells) + " |")
    gone = sorted({m for t in old.get("averages", {}).values() for m in t}
                  - {m for t in new["averages"].values() for m in t})
    sets_old, sets_new = set(old.get("sets", {})), set(new.get("sets", {}))
    notes = []
    if gone:
        notes.append("Only in the old file: " + ", ".join(gone) + ".")
    if sets_old != sets_new:
        notes.append(f"Sets added: {sorted(sets_new - sets_old)}; removed: "
                     f"{sorted(sets_old - sets_new)}.")
    return "\n".join(lines + ([""] + notes if notes else []))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old_rev", help="the git revision holding the old file")
    parser.add_argument("path", type=Path, help="the results file (its path in the repository)")
    parser.add_argument("--group", default="novel", help="the average: all or novel")
    args = parser.parse_args()
    new = json.loads(args.path.read_text())
    print(changed_numbers(_at_revision(args.old_rev, args.path), new, args.group))


if __name__ == "__main__":
    main()
