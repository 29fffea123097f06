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


class StepStore:
    """Markers of finished steps under `root/steps/`, one JSON file per step.

    With `total` (the number of steps the run will pass through), every step's line says which
    step of how many it is, the time since the run began and, once a step has run, an estimate
    of the time left: the mean time of the steps run so far, times the steps to go (rough, and
    said so: training steps take longer than evaluation steps).
    """

    def __init__(self, root: Path, total: int | None = None) -> None:
        self.root = Path(root) / "steps"
        self.total = total
        self.count = 0
        self.started = time.perf_counter()
        self.ran_seconds = 0.0
        self.ran = 0

    def _position(self) -> str:
        elapsed = time.perf_counter() - self.started
        text = f"step {self.count}" + (f" of {self.total}" if self.total else "")
        text += f", {_minutes(elapsed)} elapsed"
        if self.total and self.ran:
            left = self.ran_seconds / self.ran * max(self.total - self.count + 1, 0)
            text += f", about {_minutes(left)} left"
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
            log: Callable[[str], None] = print) -> StepRecord:
        """Run `fn` unless step `name` already finished with the same inputs."""
        key = self.key(inputs)
        rec = self.record(name)
        self.count += 1
        if rec is not None and rec.key == key:
            log(f"[skip] {name} (done, {rec.seconds:.1f} s) {self._position()}")
            return rec
        log(f"[run]  {name} {self._position()}")
        start = time.perf_counter()
        info = fn() or {}
        seconds = time.perf_counter() - start
        self.ran_seconds += seconds
        self.ran += 1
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
