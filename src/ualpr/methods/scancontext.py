"""Scan Context (Kim and Kim, IROS 2018): the handcrafted baseline a user would otherwise pick.

A cloud becomes a ring x sector image of the maximum point height in each polar bin (20 rings
out to `max_radius`, 60 sectors of 6 degrees). Two images are compared at the best of every
column shift (a yaw rotation of the sensor): the distance is the mean over columns of the
cosine distance between matching columns, where a column empty in one image but not the other
counts as a full mismatch (distance 1) and columns empty in both are left out. Without that
rule a narrow field of view (a Livox, about 70 degrees) would score its empty columns as
perfect matches and the best shift would degenerate. The ranking is by that distance; the
uncertainty is the top-1's distance. Ring keys (the share of occupied bins per ring, rotation
invariant) preselect `candidates` entries per query before the exact comparison, as the paper
does for large maps; `candidates: 0` compares every entry.

Benchmark submaps (`embed_paths`) are ground-removed, centred and rescaled to [-1, 1] (the
PointNetVLAD scale), so `max_radius` is 1 (points farther out fall in the outer ring) and a
bin's height is measured from the submap's lowest point, the nearest it has to the removed
ground: measured from the scale's -1 instead, every bin of a centred submap would sit near
1 +- 0.2 and the column cosines would hardly vary. Raw scans (`embed`, through
`raw_scan_recipe`: the paper's 80 m, metres, the ground kept) have their ground at z = -1, so
there the height is z + 1. Nothing is trained: `from_runs` takes no run, and
`ualpr evaluate --method scancontext` needs no `--runs`.

All shifts of all candidate pairs are computed at once by circular cross-correlation along the
sectors (FFT), so matching is not the slow part.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ualpr.embeddings import Embeddings, Matches
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.runs import NoTrainOptions


@dataclass
class ScanContextOptions:
    rings: int = 20
    sectors: int = 60
    max_radius: float = 1.0  # the benchmark submaps' scale (PointNetVLAD [-1, 1])
    candidates: int = 25  # ring-key preselection per query; 0: compare every entry
    batch_size: int = 64
    # raw scans (`ualpr loop-closure` / `localize`): the paper's 80 m reach, the sensor's height
    # above the ground, and how many points of each scan are kept
    raw_reach_m: float = 80.0
    raw_sensor_height_m: float = 1.9
    raw_points: int = 16384

    def __post_init__(self) -> None:
        if self.rings < 1 or self.sectors < 2 or not self.max_radius > 0:
            raise ValueError("rings >= 1, sectors >= 2 and max_radius > 0 are needed")
        if not (self.raw_reach_m > 0 and self.raw_sensor_height_m >= 0
                and 1 <= self.raw_points <= 1_000_000):
            raise ValueError("raw_reach_m > 0, raw_sensor_height_m >= 0 and 1 <= raw_points "
                             "<= 1000000 are needed")


Floor = Literal["scale", "lowest"]


def scan_context(clouds: torch.Tensor, rings: int = 20, sectors: int = 60,
                 max_radius: float = 1.0, floor: Floor = "scale") -> torch.Tensor:
    """The Scan Context images (N, rings, sectors) of clouds (N, P, 3): per polar bin the
    maximum height above the floor, 0 where the bin is empty. `floor`: "scale", z = -1 (the
    ground of a raw scan on the [-1, 1] scale); "lowest", each cloud's lowest finite point (a
    ground-removed, centred benchmark submap)."""
    clouds = torch.as_tensor(clouds, dtype=torch.float32)
    if clouds.ndim == 2:
        clouds = clouds[None]
    n = clouds.shape[0]
    x, y, z = clouds.unbind(-1)
    r = torch.sqrt(x * x + y * y)
    ring = (r / max_radius * rings).long().clamp(max=rings - 1)
    angle = torch.atan2(y, x) % (2 * math.pi)
    sector = (angle / (2 * math.pi) * sectors).long().clamp(max=sectors - 1)
    finite = torch.isfinite(z) & torch.isfinite(r)
    if floor == "lowest":
        lowest = torch.where(finite, z, torch.inf).amin(dim=1, keepdim=True)
        height = (z - torch.where(torch.isfinite(lowest), lowest, 0.0)).clamp(min=1e-6)
    else:
        height = (z + 1.0).clamp(min=1e-6)  # an occupied bin is never 0
    finite = finite & torch.isfinite(height)
    flat = torch.arange(n)[:, None] * (rings * sectors) + ring * sectors + sector
    image = torch.zeros(n * rings * sectors)
    image.scatter_reduce_(0, flat[finite], height[finite], reduce="amax", include_self=True)
    return image.view(n, rings, sectors)


def ring_keys(images: torch.Tensor) -> torch.Tensor:
    """The share of occupied bins per ring (N, rings): invariant to the sensor's yaw."""
    return (images > 0).float().mean(dim=-1)


def scan_context_distance(query: torch.Tensor, database: torch.Tensor) -> torch.Tensor:
    """Distance (Nq, C) between each query image (Nq, R, S) and its candidates (Nq, C, R, S),
    the minimum over the S column shifts of 1 - sum(cos of columns both occupied) / (columns
    occupied in either): a column occupied in only one image counts as a mismatch. 1 where
    both images are empty."""
    return scan_context_distance_and_shift(query, database)[0]


def scan_context_distance_and_shift(query: torch.Tensor, database: torch.Tensor,
                                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """`scan_context_distance` and the column shift t (Nq, C) that attains it: query column j
    meets candidate column j + t, so the candidate sees the query's view turned by t sectors
    and T_query_from_candidate turns by -t sectors."""
    s = query.shape[-1]

    def unit_columns(x: torch.Tensor) -> torch.Tensor:
        norm = x.norm(dim=-2, keepdim=True)
        return torch.where(norm > 0, x / norm.clamp(min=1e-12), torch.zeros_like(x))

    q = unit_columns(query.double())[:, None]  # (Nq, 1, R, S)
    d = unit_columns(database.double())  # (Nq, C, R, S)
    fq, fd = torch.fft.rfft(q, dim=-1), torch.fft.rfft(d, dim=-1)
    # corr[.., t] = sum_j q[.., j] d[.., j + t]: column j of the query against j + t
    cos = torch.fft.irfft(fq.conj() * fd, n=s, dim=-1).sum(dim=-2)  # (Nq, C, S)
    oq = (query.abs().sum(dim=-2) > 0).double()[:, None]  # (Nq, 1, S) occupied columns
    od = (database.abs().sum(dim=-2) > 0).double()
    both = torch.fft.irfft(torch.fft.rfft(oq, dim=-1).conj() * torch.fft.rfft(od, dim=-1),
                           n=s, dim=-1)
    either = oq.sum(-1, keepdim=True) + od.sum(-1, keepdim=True) - both.round()
    dist = torch.where(either > 0, 1.0 - cos / either.clamp(min=1), torch.ones_like(cos))
    best = dist.min(dim=-1)
    return best.values.clamp(0.0, 2.0), best.indices


class ScanContext(Method):
    """Scan Context images, ranked by the best-shift column distance; U = that distance.

    Not `block_safe`: the ring-key preselection picks its candidates among the entries it is
    shown, so a larger database can change a query's top-1."""

    name = "scancontext"
    title = "Scan Context"
    Options = ScanContextOptions
    TrainOptions = NoTrainOptions
    needs_runs = False
    ranks_by_cosine = False

    def __init__(self, options: ScanContextOptions | None = None) -> None:
        super().__init__([], matching_only=True)
        self.options = options or ScanContextOptions()
        self.batch_size = self.options.batch_size

    def raw_scan_recipe(self) -> Any:
        """Raw scans as the paper takes them: every point within `raw_reach_m` (80 m), the
        ground kept, the sensor at the polar grid's centre and z + 1 the height above the
        ground, on the scale of the benchmark's submaps (so one set of options serves both)."""
        from ualpr.data.preprocess import SubmapConfig
        from ualpr.data.recipe import InputRecipe

        o = self.options
        submap = SubmapConfig(min_range_m=0.1, max_range_m=o.raw_reach_m, crop_m=o.raw_reach_m,
                              ground="none", sensor_height_m=o.raw_sensor_height_m,
                              points=o.raw_points)
        return InputRecipe(submap, "sensor", normalisation="sensor-origin",
                           source="Scan Context on raw scans (Kim and Kim, 2018)")

    def embed(self, clouds: torch.Tensor, floor: Floor = "scale") -> Embeddings:
        """Images of clouds in memory: raw scans through `raw_scan_recipe` (their ground at
        z = -1); `floor="lowest"` for ground-removed submaps (what `embed_paths` reads)."""
        o = self.options
        images = scan_context(clouds, o.rings, o.sectors, o.max_radius, floor)
        return Embeddings(images.reshape(len(images), -1))

    def embed_paths(self, root: str | Path, paths: Sequence[str],
                    cache_dir: str | Path | None = None, desc: str | None = None) -> Embeddings:
        from ualpr.data.clouds import load_cloud

        starts: Any = range(0, len(paths), self.batch_size)
        if desc is not None:
            from tqdm import tqdm

            starts = tqdm(starts, desc=desc, leave=False)
        parts = [self.embed(torch.from_numpy(np.stack(
                     [load_cloud(root, p) for p in paths[s:s + self.batch_size]])),
                     floor="lowest").mean[0]
                 for s in starts]
        dim = self.options.rings * self.options.sectors
        return Embeddings(torch.cat(parts) if parts else torch.zeros(0, dim))

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        o = self.options
        q = query.mean[0].float().view(-1, o.rings, o.sectors)
        d = database.mean[0].float().view(-1, o.rings, o.sectors)
        nd = len(d)
        take = nd if o.candidates == 0 else min(max(o.candidates, k), nd)
        indices, dists, shifts = [], [], []
        for begin in range(0, len(q), 256):
            qb = q[begin:begin + 256]
            if take < nd:
                key_dist = torch.cdist(ring_keys(qb), ring_keys(d))
                cand = _stable_smallest(key_dist, take)
            else:
                cand = torch.arange(nd).expand(len(qb), nd)
            dist, shift = scan_context_distance_and_shift(qb, d[cand])
            order = _stable_smallest(dist, min(k, take))
            indices.append(cand.gather(1, order))
            dists.append(dist.gather(1, order))
            shifts.append(shift.gather(1, order))
        idx = torch.cat(indices)
        dist = torch.cat(dists).float()
        yaw = -torch.cat(shifts).double() * (2 * math.pi / o.sectors)
        return Matches(indices=idx, scores=-dist, uncertainty=dist[:, 0].clone(),
                       similarity_uncertainty=dist[:, 0].clone(), yaw=yaw)

    @classmethod
    def from_runs(cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
                  device: str | torch.device = "cpu") -> ScanContext:
        return cls(parse_options(ScanContextOptions, options, f"method {cls.name!r} options"))

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> ScanContext:
        return cls.from_runs([], options)

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        parse_options(NoTrainOptions, request.method_train, f"method {cls.name!r} train")
        return []  # handcrafted: nothing to train

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> ScanContext:
        return cls()


def _stable_smallest(values: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k smallest values per row, ties by the lowest index (deterministic)."""
    return torch.sort(values, dim=1, stable=True).indices[:, :k]
