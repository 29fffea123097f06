"""Clouds as networks see them: float32 (P, 3) on the PointNetVLAD scale ([-1, 1]).

PointNetVLAD `.bin` submaps are already on that scale and are returned as stored. MulRan-style
`.npy` submaps are in metres, so they are centred on their mean and divided by their largest
absolute coordinate, the released code's normalisation; both then feed the same networks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ualpr.data.formats import read_submap
from ualpr.data.preprocess import normalise_pointnetvlad
from ualpr.data.sets import TrainingSet
from ualpr.errors import DataFormatError


def load_cloud(root: str | Path, rel_path: str) -> np.ndarray:
    """The submap `root / rel_path` as float32 (P, 3) on the PointNetVLAD scale."""
    points = read_submap(Path(root) / rel_path)
    xyz = points.xyz if points.network_scale else normalise_pointnetvlad(points.xyz)
    return xyz.astype(np.float32)


class CloudDataset(Dataset):
    """The clouds of a `TrainingSet` by tuple index: item i is `(cloud (P, 3) tensor, i)`.

    `cache=True` keeps every cloud in memory after its first read (48 KiB per 4096-point cloud),
    which pays off for the small generated worlds read once per epoch.
    """

    def __init__(self, training_set: TrainingSet, cache: bool = False) -> None:
        self.training_set = training_set
        self.cache = cache
        self._cache: dict[int, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.training_set)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, int]:
        index = int(index)
        cloud = self._cache.get(index)
        if cloud is None:
            t = self.training_set.tuples[index]
            cloud = torch.from_numpy(load_cloud(self.training_set.root, t.rel_scan_filepath))
            if self.cache:
                self._cache[index] = cloud
        return cloud.clone(), index


def collate_clouds(items: list[tuple[torch.Tensor, int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack equally sized clouds into (B, P, 3) and their indices into (B,)."""
    sizes = {c.shape[0] for c, _ in items}
    if len(sizes) != 1:
        raise DataFormatError(
            f"clouds in one batch have different point counts {sorted(sizes)}; resample the "
            "submaps to a fixed size (4096 for the benchmarks)"
        )
    return torch.stack([c for c, _ in items]), torch.tensor([i for _, i in items], dtype=torch.long)
