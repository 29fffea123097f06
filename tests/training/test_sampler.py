"""The pair batch sampler: batches of positive pairs, seeded, expandable, sliced for DDP."""

from __future__ import annotations

import numpy as np

from ualpr.data.sets import load_training_set
from ualpr.training.mining import GeographicMasks
from ualpr.training.sampler import PairBatchSampler


def _sampler(world, **kw) -> PairBatchSampler:
    ts = load_training_set(world.root / "training_queries_tiny.pickle")
    masks = GeographicMasks(ts)
    return PairBatchSampler(masks, len(ts), **{"batch_size": 8, **kw})


def test_batches_are_pairs_of_positives(tiny_world) -> None:
    s = _sampler(tiny_world)
    s.set_epoch(1)
    batches = list(s)
    assert batches and all(len(b) == 8 for b in batches[:-1])
    assert all(len(b) % 2 == 0 and len(b) >= 4 for b in batches)
    for b in batches:
        for a, p in zip(b[::2], b[1::2]):
            assert p in s.masks.positives_of(a)
    # Elements are drawn without replacement, so nearly every element appears about once.
    flat = np.concatenate(batches)
    assert len(set(flat.tolist())) >= 0.8 * len(flat)


def test_batches_depend_on_seed_and_epoch_only(tiny_world) -> None:
    a, b, c = _sampler(tiny_world, seed=3), _sampler(tiny_world, seed=3), _sampler(tiny_world)
    a.set_epoch(2)
    b.set_epoch(2)
    c.set_epoch(2)
    assert list(a) == list(b) and list(a) != list(c)
    b.set_epoch(3)
    assert list(a) != list(b)


def test_batch_expansion_grows_by_rate_up_to_limit(tiny_world) -> None:
    s = _sampler(tiny_world, batch_size=16, batch_size_limit=30, expansion_rate=1.4)
    assert s.expand_batch() and s.batch_size == 22
    assert s.expand_batch() and s.batch_size == 30
    assert not s.expand_batch() and s.batch_size == 30
    s.set_epoch(1)
    assert max(len(b) for b in s) == 30
    fixed = _sampler(tiny_world, batch_size=16)
    assert not fixed.expand_batch() and fixed.batch_size == 16
    fresh = _sampler(tiny_world)
    fresh.load_state_dict(s.state_dict())
    assert fresh.batch_size == 30


def test_ddp_slices_concatenate_to_the_global_batch(tiny_world) -> None:
    ranks = [_sampler(tiny_world, batch_size=10, rank=r, world_size=2, seed=1) for r in (0, 1)]
    for s in ranks:
        s.set_epoch(1)
    global_batches = ranks[0].global_batches()
    assert all(len(b) % 4 == 0 for b in global_batches)
    sliced = [list(s) for s in ranks]
    assert len(sliced[0]) == len(sliced[1]) == len(global_batches)
    for g, r0, r1 in zip(global_batches, *sliced):
        assert len(r0) == len(r1) and r0 + r1 == g
