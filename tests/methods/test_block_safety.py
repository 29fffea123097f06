"""Block matching must not change an answer: every method, on a loop, block against exact.

The in-session protocol matches blocks of queries against the longest database of the block
and drops the too-recent entries. That is exact only for a method whose top-1 and uncertainty
read the query and its top-1 alone (`Method.block_safe`). Scan Context preselects candidates
by ring key among the entries it is shown, so its answers depended on where a query sat in its
block; methods not declared block-safe are matched query by query.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ualpr.data.sets import InSessionSet, Submap
from ualpr.evaluation.protocols import ProtocolOptions, evaluate_insession
from ualpr.methods import method_class, method_names
from ualpr.methods.runtime import network_factory

pytest.importorskip("ualpr.models.minkloc3d")

TINY = {"quantization_step": 0.05, "planes": [8, 8, 8], "output_dim": 16}
PLACES, LAPS, EXCLUDE_S = 30, 2.5, 8.0


def _loop() -> tuple[InSessionSet, torch.Tensor]:
    """A drive of 2.5 laps of a 30-place loop, one scan a second: each scan is its place's
    shape seen from a slightly different pose, so revisits look alike but not identical, and
    the places resemble each other (one street), so that preselection matters."""
    rng = np.random.default_rng(0)
    street = rng.uniform(-1, 1, (128, 3)) * [1.0, 1.0, 0.3]
    shapes = [street + rng.normal(0, 0.15, street.shape) for _ in range(PLACES)]
    scans, clouds = [], []
    for i in range(int(PLACES * LAPS)):
        place = i % PLACES
        angle = 2 * math.pi * place / PLACES
        yaw = rng.normal(0, 0.2)
        c, s = math.cos(yaw), math.sin(yaw)
        cloud = shapes[place] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        clouds.append(cloud + rng.normal(0, 0.05, cloud.shape))
        scans.append(Submap(f"loop/{i:04d}.npy", 60 * math.cos(angle), 60 * math.sin(angle),
                            float(i), angle + yaw))
    s = InSessionSet("loop", Path("."), scans, place_radius_m=10.0)
    return s, torch.tensor(np.stack(clouds), dtype=torch.float32)


@pytest.fixture(scope="module")
def loop():
    return _loop()


def _untrained(name: str):
    return method_class(name).untrained(network_factory("minkloc3d", TINY), 2)


@pytest.mark.parametrize("name", method_names())
def test_the_protocols_answers_equal_exact_per_query_matching(loop, name: str) -> None:
    s, clouds = loop
    method = _untrained(name)
    with torch.inference_mode():
        emb = method.embed(clouds)
    paths = s.paths()
    protocol = ProtocolOptions(exclude_seconds=EXCLUDE_S)
    got = protocol.run(s, emb, paths, method.match, exact_database=not method.block_safe)
    exact = evaluate_insession(s, emb, paths, method.match, exclude_s=EXCLUDE_S, block=1)
    assert len(got) == len(exact) > 50
    np.testing.assert_array_equal(got.top1_index, exact.top1_index)
    np.testing.assert_allclose(got.uncertainty, exact.uncertainty, rtol=1e-5, atol=1e-7)


def test_the_loop_exposes_a_method_that_is_not_block_safe(loop) -> None:
    """Scan Context matched in blocks of 32 gets other answers than query by query: the test
    above would catch a method that claimed block safety without having it."""
    s, clouds = loop
    method = _untrained("scancontext")
    assert not method.block_safe
    emb = method.embed(clouds)
    paths = s.paths()
    blocks = evaluate_insession(s, emb, paths, method.match, exclude_s=EXCLUDE_S, block=32)
    exact = evaluate_insession(s, emb, paths, method.match, exclude_s=EXCLUDE_S, block=1)
    differ = (blocks.top1_index != exact.top1_index) | (blocks.uncertainty != exact.uncertainty)
    assert differ.sum() >= 2
