"""Run time per query of every method on one machine in one run (the paper's Table III).

A query is what a robot does per scan at batch 1: embed the cloud (all members / passes) and
retrieve its top-25 from a database of `database_size` entries with the method's own matcher.
Networks are freshly initialised (time does not depend on the weights). The database is made by
embedding a few clouds with the method and tiling them (plus noise) to the wanted size, so its
shapes, variances included, are the method's. Methods are timed in interleaved rounds and
summarised by the median and the interquartile range (25th-75th percentile) of their per-query
times: each query is run by every method in turn, in a rotating order, so the load of a busy
shared machine falls on all methods alike.

Everything runs on one device (`ualpr.devices`): the networks, the database and the matching
are there, a query's cloud starts in host memory (as a scan arrives), and the device is
synchronised before every clock reading, so GPU times measure the work and not its queueing.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ualpr.devices import synchronize
from ualpr.embeddings import Embeddings
from ualpr.methods.base import Method, method_class

# (label, method name, members or passes[, model-kwarg overrides]) - the paper's Table III
DEFAULT_ROWS: tuple[tuple[str, str, int], ...] = (
    ("standard", "standard", 1),
    ("ppe", "ppe", 1),
    ("stun", "stun", 1),
    ("dropout5", "dropout", 5),
    ("ensemble5", "ensemble", 5),
)


@dataclass
class RuntimeRow:
    label: str
    method: str
    size: int
    ms_per_query: float  # the median over every query of every round
    ms_embed: float
    ms_match: float
    samples: int
    ms_per_query_p25: float = float("nan")  # the interquartile range of the per-query times
    ms_per_query_p75: float = float("nan")
    device: str = "cpu"

    @property
    def queries_per_second(self) -> float:
        return 1000.0 / self.ms_per_query


def synthetic_clouds(n: int, points: int = 4096, seed: int = 0) -> torch.Tensor:
    """Clouds (n, points, 3) of points on the faces of random boxes in [-1, 1]: surfaces, like
    ground-removed lidar submaps, so voxel neighbourhoods (hence kernel maps) are realistic."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, points, 3), np.float32)
    for c in range(n):
        pts: list[np.ndarray] = []
        total = 0
        while total < points:
            centre = rng.uniform(-0.8, 0.8, 3)
            half = rng.uniform(0.05, 0.4, 3)
            k = 256
            u = rng.uniform(-1, 1, (k, 3))
            face = rng.integers(0, 6, k)
            u[np.arange(k), face // 2] = np.where(face % 2 == 0, -1.0, 1.0)
            pts.append(centre + u * half)
            total += k
        out[c] = np.clip(np.concatenate(pts)[:points], -1, 1)
    return torch.from_numpy(out)


def network_factory(
    model: str = "minkloc3d", model_kwargs: Mapping[str, Any] | None = None,
) -> Callable[..., torch.nn.Module]:
    """`make_network(seed, **overrides)` for `Method.untrained`."""
    from ualpr.models import build_model

    def make(seed: int, **overrides: Any) -> torch.nn.Module:
        torch.manual_seed(seed)
        return build_model(model, **{**dict(model_kwargs or {}), **overrides}).eval()

    return make


def _database(method: Method, clouds: torch.Tensor, size: int, seed: int,
              device: torch.device) -> Embeddings:
    base = method.embed(clouds)
    g = torch.Generator().manual_seed(seed)
    reps = -(-size // len(base))
    mean = base.mean.repeat(1, reps, 1)[:, :size]
    mean = mean + 0.01 * mean.std() * torch.randn(mean.shape, generator=g)
    var = None
    if base.variance is not None:
        var = base.variance.repeat(1, reps, 1)[:, :size]
        var = var * torch.exp(0.01 * torch.randn(var.shape, generator=g))
    # positions on a 1 km square, for the scores that read where the retrieved places are
    positions = 1000.0 * torch.rand(size, 2, generator=g, dtype=torch.float64)
    return _on(Embeddings(mean, var, positions, place_radius_m=25.0), device)


def _on(e: Embeddings, device: torch.device) -> Embeddings:
    """`e` with its tensors on `device`."""
    var = None if e.variance is None else e.variance.to(device)
    pos = None if e.positions is None else e.positions.to(device)
    return Embeddings(e.mean.to(device), var, pos, e.place_radius_m)


def _to_device(method: Method, device: torch.device) -> Method:
    """An `untrained` method (built on the CPU) with its networks moved to `device`."""
    method.device = device
    method.members = [m.to(device).eval() for m in method.members]
    return method


def measure_runtime(
    rows: Sequence[tuple[Any, ...]] = DEFAULT_ROWS,
    *,
    model: str = "minkloc3d",
    model_kwargs: Mapping[str, Any] | None = None,
    clouds: torch.Tensor | None = None,
    database_size: int = 1000,
    queries: int = 50,
    rounds: int = 5,
    warmup: int = 2,
    k: int = 25,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> list[RuntimeRow]:
    """Median and interquartile range of the ms per query (embed + match, batch 1) for every
    row on `device` (a `ualpr.devices` spelling or a torch device), timed in interleaved
    rounds (`progress`: a bar over the queries, outside the timed calls)."""
    from ualpr.devices import resolve_device

    dev = resolve_device(device)
    make = network_factory(model, model_kwargs)

    def make_with(overrides: Mapping[str, Any]) -> Callable[..., nn.Module]:
        return lambda seed, **kw: make(seed, **{**overrides, **kw})

    if clouds is None:
        clouds = synthetic_clouds(max(queries, 8))
    methods = {row[0]: _to_device(method_class(row[1]).untrained(make_with(_overrides(row)),
                                                                 row[2]), dev)
               for row in rows}
    for m in methods.values():
        m.batch_size = 1
    dbs = {label: _database(m, clouds[:8], database_size, seed=1, device=dev)
           for label, m in methods.items()}
    samples: dict[str, list[tuple[float, float]]] = {label: [] for label in methods}

    def one(label: str, cloud: torch.Tensor) -> tuple[float, float]:
        m = methods[label]
        synchronize(dev)
        t0 = time.perf_counter()
        q = _on(m.embed(cloud[None]), dev)
        synchronize(dev)
        t1 = time.perf_counter()
        m.match(q, dbs[label], k)
        synchronize(dev)
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1

    with torch.inference_mode():
        for label in methods:
            for i in range(warmup):
                one(label, clouds[i % len(clouds)])
        labels = list(methods)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=rounds * queries, leave=False,
                       desc=f"run time of {len(labels)} methods on {dev}")
        for r in range(rounds):
            for i in range(queries):  # every method on the same query, in a rotating order
                turn = (r * queries + i) % len(labels)
                for label in labels[turn:] + labels[:turn]:
                    samples[label].append(one(label, clouds[i % len(clouds)]))
                if bar is not None:
                    bar.update()
        if bar is not None:
            bar.close()
    result = []
    for label, name, size, *_ in rows:
        s = samples[label]
        total = [a + b for a, b in s]
        p25, p75 = np.percentile(total, [25, 75])
        result.append(RuntimeRow(
            label, name, size, 1e3 * statistics.median(total),
            1e3 * statistics.median(a for a, _ in s), 1e3 * statistics.median(b for _, b in s),
            len(s), 1e3 * float(p25), 1e3 * float(p75), str(dev),
        ))
    return result


def _overrides(row: Sequence[Any]) -> Mapping[str, Any]:
    """A row's model-kwarg overrides (its optional 4th entry, `Method.network_overrides`)."""
    return row[3] if len(row) > 3 else {}


def with_baseline(rows: Sequence[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
    """`rows` with the baseline method's row first when they lack one (ratios need it)."""
    from ualpr.methods import method_class

    rows = list(rows)
    if any(method_class(r[1]).role == "baseline" for r in rows):
        return rows
    return [DEFAULT_ROWS[0], *rows]


def ratios(rows: Sequence[RuntimeRow], baseline: str = "standard") -> dict[str, float]:
    """`ratio_<label>`: ms per query relative to the baseline row."""
    base = next(r for r in rows if r.label == baseline).ms_per_query
    return {f"ratio_{r.label}": round(r.ms_per_query / base, 3)
            for r in rows if r.label != baseline}


def format_table(rows: Sequence[RuntimeRow], baseline: str = "standard") -> str:
    """The rows as text: medians, and the interquartile range of the ms per query."""
    base = next((r.ms_per_query for r in rows if r.label == baseline), None)
    lines = [f"{'method':<12} {'queries/s':>10} {'ms/query':>9} {'IQR (p25-p75)':>17} "
             f"{'embed':>8} {'match':>8} {'x std':>6}"]
    for r in rows:
        rel = f"{r.ms_per_query / base:6.2f}" if base else "     -"
        iqr = f"{r.ms_per_query_p25:.2f}-{r.ms_per_query_p75:.2f}"
        lines.append(f"{r.label:<12} {r.queries_per_second:10.1f} {r.ms_per_query:9.2f} "
                     f"{iqr:>17} {r.ms_embed:8.2f} {r.ms_match:8.2f} {rel}")
    return "\n".join(lines)
