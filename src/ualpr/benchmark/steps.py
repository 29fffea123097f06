"""Resumable steps: each step's outputs are valid only for the inputs that made them.

A step is keyed by a hash of its inputs (config, data) and of ualpr's source code
(`ualpr.provenance.code_hash`), so a re-run after a code change redoes the work instead of
skipping it over results the new code might not give. Its outputs are written
under temporary names and renamed; a marker holding the key is written last, so a run killed at
any point either finds a step done with the same key (and skips it) or redoes it from scratch.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ualpr.fileio import write_text_atomic
from ualpr.provenance import code_hash


def stable_hash(obj: Any) -> str:
    """A short hash of JSON-able `obj`, independent of dict order."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_digest(*paths: Path) -> str:
    """Hash of the bytes of small files (pickles, configs) that define a step's data."""
    h = hashlib.sha256()
    for p in sorted(Path(p) for p in paths):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@dataclass
class StepRecord:
    name: str
    key: str
    seconds: float
    info: dict


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


# Seconds per unit of work of each kind of step (a step's kind is its name up to the first
# "/"): generate and runtime count 1 a step, a training its network-epochs
# (`Method.train_cost`), an evaluation the networks it runs per query. They are the demo's
# (docs/results/demo.json's step_seconds over its plan, 2 CPU cores): an estimate takes their
# ratios until a step of each kind has run here.
PRIOR_SECONDS = {"generate": 58.0, "train": 2.8, "eval": 2.4, "runtime": 9.6}


def kind_of(step: str) -> str:
    return step.split("/", 1)[0]


class StepStore:
    """Markers of finished steps under `root/steps/`, one JSON file per step.

    With `total` (the number of steps the run will pass through), every step's line says which
    step of how many it is and the time since the run began. With `plan` too ({kind: the units
    of work of the run's steps of that kind}, see PRIOR_SECONDS) and once a step has run, it
    estimates the time left from the kinds of steps left: each kind's units left at the seconds
    per unit its steps took here, a kind not run yet at the demo's ratio to the kinds that were
    (rough, and said so, until a step of every kind left has run).
    """

    def __init__(self, root: Path, total: int | None = None,
                 plan: dict[str, float] | None = None) -> None:
        self.root = Path(root) / "steps"
        self.total = total
        self.plan = dict(plan or {})
        self.count = 0
        self.started = time.perf_counter()
        self.passed: dict[str, float] = {}  # units of the steps passed (run or skipped)
        self.ran: dict[str, tuple[float, float]] = {}  # kind: (seconds, units) of steps run

    def estimate_left(self) -> tuple[float, list[str]]:
        """Seconds left (the step about to run included), and the kinds left that have not
        run yet (their share is rough)."""
        timed = {k: s / u for k, (s, u) in self.ran.items() if u > 0 and s > 0}
        measured = [(s, u * PRIOR_SECONDS.get(k, 1.0)) for k, (s, u) in self.ran.items()
                    if u > 0 and s > 0]
        speed = sum(s for s, _ in measured) / max(sum(p for _, p in measured), 1e-9)
        left, untimed = 0.0, []
        for kind, units in self.plan.items():
            todo = max(units - self.passed.get(kind, 0.0), 0.0)
            if todo <= 0:
                continue
            if kind not in timed:
                untimed.append(kind)
            left += todo * timed.get(kind, PRIOR_SECONDS.get(kind, 1.0) * speed)
        return left, untimed

    def _position(self) -> str:
        elapsed = time.perf_counter() - self.started
        text = f"step {self.count}" + (f" of {self.total}" if self.total else "")
        text += f", {_minutes(elapsed)} elapsed"
        if self.plan and self.ran:
            left, untimed = self.estimate_left()
            text += f", about {_minutes(left)} left"
            if untimed:
                text += f" (rough: no {' or '.join(untimed)} step has run yet)"
        return f"({text})"

    def _marker(self, name: str) -> Path:
        return self.root / (name.replace("/", "__") + ".json")

    def key(self, inputs: dict) -> str:
        return stable_hash({"inputs": inputs, "code": code_hash()})

    def record(self, name: str) -> StepRecord | None:
        path = self._marker(name)
        if not path.exists():
            return None
        data = json.loads(path.read_text())
        return StepRecord(name, data["key"], data["seconds"], data.get("info", {}))

    def is_done(self, name: str, key: str) -> bool:
        rec = self.record(name)
        return rec is not None and rec.key == key

    def run(self, name: str, inputs: dict, fn: Callable[[], dict | None],
            log: Callable[[str], None] = print, weight: float = 1.0) -> StepRecord:
        """Run `fn` unless step `name` already finished with the same inputs; `weight`: its
        units of work (see PRIOR_SECONDS), for the estimate of the time left."""
        key = self.key(inputs)
        rec = self.record(name)
        self.count += 1
        kind = kind_of(name)
        if rec is not None and rec.key == key:
            log(f"[skip] {name} (done, {rec.seconds:.1f} s) {self._position()}")
            self.passed[kind] = self.passed.get(kind, 0.0) + weight
            return rec
        log(f"[run]  {name} {self._position()}")
        start = time.perf_counter()
        info = fn() or {}
        seconds = time.perf_counter() - start
        self.passed[kind] = self.passed.get(kind, 0.0) + weight
        s, u = self.ran.get(kind, (0.0, 0.0))
        self.ran[kind] = (s + seconds, u + weight)
        write_text_atomic(self._marker(name), json.dumps(
            {"key": key, "code": code_hash(), "seconds": seconds, "inputs": inputs, "info": info},
            indent=2, default=str))
        return StepRecord(name, key, seconds, info)

    def all_records(self) -> list[StepRecord]:
        out = []
        for path in sorted(self.root.glob("*.json")):
            data = json.loads(path.read_text())
            out.append(StepRecord(path.stem.replace("__", "/"), data["key"], data["seconds"],
                                  data.get("info", {})))
        return out
