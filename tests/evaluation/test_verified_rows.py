"""The benchmark's verified rows: a method's candidates on a set's own submaps, registered and
re-ranked before the protocol scores them; each pair verified once for every method."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ualpr.data.formats import write_mulran_npy
from ualpr.data.sets import InSessionSet, Submap
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive
from ualpr.embeddings import Embeddings
from ualpr.evaluation.metrics import recall_at_precision
from ualpr.evaluation.protocols import ProtocolOptions, summarize
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.evaluation.verified import VerifiedMatcher, VerifiedSet, verification_ms
from ualpr.verification import Verifier, VerifyOptions


@pytest.fixture(scope="module")
def loop(tmp_path_factory) -> tuple[InSessionSet, Embeddings]:
    """Two laps of a generated loop as MulRan-style submaps (metres / 1000), and descriptors
    that confuse places: a revisit's right match hides among the top-k, rarely on top."""
    root = tmp_path_factory.mktemp("verified_loop")
    cfg = DriveConfig(radius_m=40.0, laps=2.0, step_m=6.0)
    lidar = LidarConfig(beams=16, columns=360, mount_height_m=cfg.mount_height_m)
    scans, rows = [], []
    rng = np.random.default_rng(0)
    for i, (t, pose, pts) in enumerate(simulate_drive(cfg, lidar, seed=0)):
        path = f"loop/Ouster/{i:04d}.npy"
        write_mulran_npy(root / path, np.c_[pts[:, :3] / 1000.0, np.zeros(len(pts))])
        angle = math.atan2(pose[1, 3], pose[0, 3])
        scans.append(Submap(path, float(pose[1, 3]), float(pose[0, 3]), float(t)))
        place = np.array([math.cos(angle), math.sin(angle)])
        rows.append(np.r_[0.3 * place, rng.normal(size=6)])  # mostly noise
    s = InSessionSet("loop", root, scans, place_radius_m=10.0)
    return s, Embeddings(torch.tensor(np.stack(rows), dtype=torch.float32))


def test_verification_reranks_to_right_closures_and_scores_them(loop) -> None:
    s, emb = loop
    protocol = ProtocolOptions(exclude_seconds=20.0)
    plain = protocol.run(s, emb, s.paths(), mean_cosine_match)
    checked = VerifiedSet(s.root, s.paths(), Verifier(VerifyOptions(level=False)))
    matcher = VerifiedMatcher(mean_cosine_match, checked, k=10)
    verified = protocol.run(s, emb.with_ids(), s.paths(), matcher, exact_database=True)
    assert len(verified) == len(plain) > 20
    revisits = plain.has_true_match
    assert verified.correct[revisits].mean() > plain.correct[revisits].mean() + 0.3
    r100 = recall_at_precision(verified.correct, verified.has_true_match, verified.uncertainty)
    assert r100 > recall_at_precision(plain.correct, plain.has_true_match, plain.uncertainty)
    assert summarize(verified)["recall@100%precision"] == pytest.approx(r100)
    assert ((verified.uncertainty >= 0) & (verified.uncertainty <= 1)).all()
    # the similarity-based U is the method's of the verified top-1
    rows = {p: i for i, p in enumerate(s.paths())}
    unit = torch.nn.functional.normalize(emb.mean[0], dim=-1)
    for r in range(0, len(verified), 7):
        q, t = rows[str(verified.query_path[r])], rows[str(verified.top1_path[r])]
        assert verified.uncertainty_similarity[r] == pytest.approx(-float(unit[q] @ unit[t]),
                                                                    abs=1e-5)
    # each pair once: a second method proposing the same candidates costs no registration
    pairs = len(checked.pairs)
    protocol.run(s, emb.with_ids(), s.paths(), VerifiedMatcher(mean_cosine_match, checked),
                 exact_database=True)
    assert len(checked.pairs) == pairs and checked.ms_per_query > 0
    assert verification_ms(checked, queries=2, candidates=3) > 0


def test_verified_matching_needs_row_ids(loop) -> None:
    s, emb = loop
    checked = VerifiedSet(s.root, s.paths(), Verifier())
    with pytest.raises(Exception, match="row ids"):
        VerifiedMatcher(mean_cosine_match, checked)(emb.select([5]), emb.select([0, 1]), 1)


def test_bin_submaps_are_scaled_by_their_crop_radius(tmp_path: Path) -> None:
    from ualpr.data.formats import write_pointnetvlad_bin

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (4096, 3))
    write_pointnetvlad_bin(tmp_path / "a.bin", xyz)
    checked = VerifiedSet(tmp_path, ["a.bin"], Verifier(VerifyOptions(level=False)), crop_m=20.0)
    extent = np.abs(checked.geometry(0).fine.xyz()).max()
    assert 15.0 < extent <= 20.0 + 1e-6
