"""Batches made of positive pairs, as MinkLoc3D's `BatchSampler`, with batch-size expansion.

Each batch is a list of pairs (anchor, one of its positives), drawn without replacement while
unused elements remain, so every batch holds positives for its anchors and, the world being larger
than 50 m, plenty of negatives. Batches are regenerated each epoch from a Generator seeded with
(seed, epoch): the same seed gives the same batches, in any process and after a resume.

Under DDP every process generates the same global batches and iterates its own contiguous slice;
the trainer gathers the slices back in rank order, so mining sees the whole batch.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler

from ualpr.training.mining import GeographicMasks


class PairBatchSampler(Sampler[list[int]]):
    """Yields lists of training-tuple indices; `len(batch)` is a multiple of `2 * world_size`."""

    def __init__(
        self,
        masks: GeographicMasks,
        num_elements: int,
        batch_size: int,
        batch_size_limit: int | None = None,
        expansion_rate: float = 1.4,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if batch_size < 4:
            raise ValueError(f"batch_size must be at least 4 (two pairs), got {batch_size}")
        self.masks = masks
        self.num_elements = num_elements
        self.batch_size = batch_size
        self.batch_size_limit = batch_size_limit
        self.expansion_rate = expansion_rate
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        self._batches: list[list[int]] | None = None

    @property
    def multiple(self) -> int:
        return 2 * self.world_size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self._batches = None

    def expand_batch(self) -> bool:
        """Grow the batch size by the expansion rate up to the limit; True if it grew."""
        if self.batch_size_limit is None or self.batch_size >= self.batch_size_limit:
            return False
        self.batch_size = min(int(self.batch_size * self.expansion_rate), self.batch_size_limit)
        self._batches = None
        return True

    def global_batches(self) -> list[list[int]]:
        """This epoch's batches over all processes."""
        if self._batches is None:
            self._batches = self._generate()
        return self._batches

    def _generate(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        size = max(self.multiple, self.batch_size - self.batch_size % self.multiple)
        used = np.zeros(self.num_elements, bool)
        batches: list[list[int]] = []
        current: list[int] = []
        for anchor in rng.permutation(self.num_elements):
            if used[anchor]:
                continue
            used[anchor] = True
            positives = self.masks.positives_of(int(anchor))
            positives = positives[positives != anchor]
            if len(positives) == 0:
                continue
            unused = positives[~used[positives]]
            partner = int(rng.choice(unused if len(unused) else positives))
            used[partner] = True
            current += [int(anchor), partner]
            if len(current) >= size:
                batches.append(current)
                current = []
        current = current[: len(current) - len(current) % self.multiple]
        if len(current) >= max(4, self.multiple):
            batches.append(current)
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        for batch in self.global_batches():
            share = len(batch) // self.world_size
            yield batch[self.rank * share:(self.rank + 1) * share]

    def __len__(self) -> int:
        return len(self.global_batches())

    def state_dict(self) -> dict[str, int]:
        return {"batch_size": self.batch_size}

    def load_state_dict(self, state: dict[str, int]) -> None:
        size = state["batch_size"]
        if type(size) is not int or size < 4:
            raise ValueError(f"batch_size {size!r} is not a batch size")
        self.batch_size = size
        self._batches = None
