"""ualpr.Localizer: maps of submaps or raw scans, top-K, exclusion windows, thresholds,
P(correct), checked against brute-force cosine ranking."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ualpr
from ualpr.calibration import Calibration, fit_correctness
from ualpr.data.clouds import load_cloud
from ualpr.data.formats import write_mulran_npy
from ualpr.data.raw import read_recording
from ualpr.errors import UalprError
from ualpr.methods.scores import spread_uncertainty


@pytest.fixture(scope="module")
def world(tmp_path_factory, loc_run) -> tuple[Path, Path, list[str], np.ndarray]:
    """The smoke network's run, and a map of 6 small preprocessed submaps."""
    root = tmp_path_factory.mktemp("loc") / "data"
    rng = np.random.default_rng(0)
    paths = [f"map/{i:03d}.npy" for i in range(6)]
    for p in paths:
        (root / p).parent.mkdir(parents=True, exist_ok=True)
        write_mulran_npy(root / p, rng.normal(size=(400, 3)) * [20, 20, 2])
    positions = np.array([[0, 0], [10, 0], [50, 5], [52, 8], [200, 0], [200, 30]], float)
    return loc_run, root, paths, positions


def _cosines(loc: ualpr.Localizer, clouds: np.ndarray) -> torch.Tensor:
    q = loc.method.embed(torch.from_numpy(clouds)).mean[0]
    d = loc.database.mean[0]
    return torch.nn.functional.normalize(q, dim=1) @ torch.nn.functional.normalize(d, dim=1).T


def test_localizes_a_map_submap_to_itself_with_top_k(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    clouds = np.stack([load_cloud(root, p) for p in paths])
    hit = loc.localize_clouds(clouds[2], k=4)[0]
    assert isinstance(hit, ualpr.Localization) and hit.found
    assert (hit.index, hit.path) == (2, paths[2])
    assert (hit.northing, hit.easting) == (50.0, 5.0)
    assert hit.similarity == pytest.approx(1.0, abs=1e-5)
    assert hit.uncertainty == pytest.approx(-hit.similarity)  # Standard: U = -cosine
    assert not hit.accepted and hit.threshold is None and hit.p_correct is None
    # the top-4 are the brute-force cosine ranking, with their similarities
    sims = _cosines(loc, clouds[2:3])[0].double()
    want = torch.argsort(sims, descending=True, stable=True)[:4].tolist()
    assert [c.index for c in hit.candidates] == want
    np.testing.assert_allclose([c.similarity for c in hit.candidates], sims[want], atol=1e-5)
    assert [c.name for c in hit.candidates] == [paths[j] for j in want]
    many = loc.localize_clouds(clouds)
    assert [h.index for h in many] == list(range(6))
    with pytest.raises(UalprError, match=r"\(N, P, 3\)"):
        loc.localize_clouds(clouds[0][:, :2])


def test_a_normalised_cloud_is_not_taken_for_a_raw_scan(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    with pytest.raises(UalprError, match="already normalised"):
        loc.localize(load_cloud(root, paths[0]))


def test_thresholds_accept_reject_and_carry_p_correct(world, tmp_path) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    cloud = load_cloud(root, paths[1])
    u = loc.localize_clouds(cloud)[0].uncertainty
    loc.set_threshold(u + 1e-3)
    assert loc.localize_clouds(cloud)[0].accepted
    loc.set_threshold(u - 1e-3)
    assert not loc.localize_clouds(cloud)[0].accepted
    loc.set_threshold(Calibration(None, 0.99, 0.1, 10, 0, float("nan"), 0.0, 1.0))
    assert not loc.localize_clouds(cloud)[0].accepted  # infeasible: nothing accepted
    curve = fit_correctness(np.array([1, 1, 0, 1, 0, 0]), np.array([-1, -.9, -.8, -.7, -.5, 0]))
    record = {"threshold": u + 1e-3, "score": "similarity", "method": "standard",
              "p_correct": curve.to_dict()}
    (tmp_path / "threshold.json").write_text(json.dumps(record))
    loc.set_threshold(tmp_path / "threshold.json")
    hit = loc.localize_clouds(cloud)[0]
    assert loc.score == "similarity" and hit.accepted
    assert hit.p_correct == pytest.approx(float(curve(hit.uncertainty)))
    (tmp_path / "other.json").write_text(json.dumps({**record, "method": "ppe"}))
    with pytest.raises(UalprError, match="calibrated for method 'ppe'"):
        loc.set_threshold(tmp_path / "other.json")
    with pytest.raises(UalprError, match="finite"):
        loc.set_threshold(float("nan"))


def test_training_free_score_in_the_localizer(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("configs/methods/standard+spread.yaml", [run], root, paths,
                                    positions, options={"k": 3})
    assert loc.method.name == "standard+spread" and loc.method.k == 3
    cloud = load_cloud(root, paths[4])
    hit = loc.localize_clouds(cloud)[0]
    sims = _cosines(loc, cloud[None])[0].double()
    top = torch.argsort(sims, descending=True, stable=True)[:3]
    want = spread_uncertainty(sims[top][None], torch.from_numpy(positions)[top][None])
    assert hit.index == 4 and hit.uncertainty == pytest.approx(float(want), rel=1e-4)


def test_growing_map_and_exclusion_window_match_brute_force(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run])
    clouds = np.stack([load_cloud(root, p) for p in paths])
    emb = loc.method.embed(torch.from_numpy(clouds))
    times = np.array([0.0, 5.0, 10.0, 20.0, 40.0, 80.0])
    for i in range(6):
        loc.add_embeddings(emb.select([i]), positions[i:i + 1], [paths[i]],
                           times_s=times[i:i + 1])
    assert len(loc) == 6 and loc.times_s.tolist() == times.tolist()
    sims = _cosines(loc, clouds)
    for before in (-1.0, 0.0, 0.5, 12.0, 41.0, 1e9):
        allowed = np.flatnonzero(times < before)
        for q in range(6):
            hit = loc.query(emb.select([q]), k=3, before_s=before)[0]
            if len(allowed) == 0:
                assert not hit.found and hit.candidates == () and math.isnan(hit.uncertainty)
                continue
            order = allowed[np.argsort(-sims[q, allowed].numpy(), kind="stable")][:3]
            assert [c.index for c in hit.candidates] == order.tolist()
    with pytest.raises(UalprError, match="finite"):
        loc.query(emb.select([0]), before_s=float("nan"))


def test_raw_scans_through_the_recipe(loc_run, loop_recording) -> None:
    rec = read_recording("kitti", loop_recording)
    loc = ualpr.Localizer.from_runs("standard", [loc_run])
    assert loc.recipe is not None and loc.recipe.frame == "sensor"
    scans = [rec.load(p) for p in rec.paths[:4]]
    for i, scan in enumerate(scans):
        loc.add(scan, position=rec.positions()[i], time_s=float(rec.timestamps[i]),
                name=rec.paths[i].stem)
    hit = loc.localize(scans[2], k=2)
    assert hit.index == 2 and hit.similarity > 0.9  # its own scan, resampled afresh
    assert len(hit.candidates) == 2
    loc2 = ualpr.Localizer.from_runs("standard", [loc_run])
    loc2.seed = loc.seed
    # the recipe is the preprocessing: the same seeded clouds embed to the same descriptors
    cloud = loc2.recipe.apply(scans[0], np.random.default_rng([0, 0]))
    np.testing.assert_allclose(loc2.method.embed(torch.from_numpy(cloud)[None]).mean[0, 0],
                               loc.database.mean[0, 0], atol=1e-5)
    for bad, why in [(np.zeros((0, 3)), "no finite points"),
                     (np.full((10, 3), np.nan), "no finite points"),
                     (scans[0][:, :2], r"\(N, 3\)"),
                     (scans[0][:, :3] * 1000.0, "within 25 m"),
                     (scans[0][:, :3] / 100.0, "already normalised")]:
        with pytest.raises(UalprError, match=why):
            loc.localize(bad)


def test_exact_limit_hands_search_to_the_index(world) -> None:
    pytest.importorskip("ualpr.evaluation.index")
    run, root, paths, positions = world
    clouds = np.stack([load_cloud(root, p) for p in paths])
    exact = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    indexed = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    indexed.exact_limit = 2
    for a, b in zip(exact.localize_clouds(clouds, k=3), indexed.localize_clouds(clouds, k=3)):
        assert [c.index for c in a.candidates] == [c.index for c in b.candidates]
        assert a.uncertainty == pytest.approx(b.uncertainty, abs=1e-6)


def test_import_ualpr_stays_cheap() -> None:
    code = ("import sys, ualpr; assert 'torch' not in sys.modules; "
            "assert ualpr.Localizer.__name__ == 'Localizer'; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", ["ppe", "stun", "ensemble", "dropout"])
def test_every_kind_of_method_grows_a_map_and_scores_like_its_matcher(name) -> None:
    """Probabilistic (variance), multi-member and stochastic methods in a growing map give the
    decision their own matcher gives on the whole database at once."""
    from ualpr.data.recipe import InputRecipe
    from ualpr.methods import method_class
    from ualpr.models import build_model
    from ualpr.training import load_config

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs/train/minkloc3d_smoke.yaml")

    def make(seed: int, **overrides):
        torch.manual_seed(seed)
        return build_model(cfg.model.name, **{**cfg.model.kwargs, **overrides})

    method = method_class(name).untrained(make, 2)
    loc = ualpr.Localizer(method, InputRecipe())
    clouds = torch.rand(5, 256, 3) * 2 - 1
    emb = method.embed(clouds)
    xy = np.arange(10.0).reshape(5, 2) * 30
    for i in range(4):
        loc.add_embeddings(emb.select([i]), xy[i:i + 1], [f"s{i}"], times_s=np.array([i * 1.0]))
    assert (loc.database.variance is None) == (emb.variance is None)
    hit = loc.query(emb.select([4]), k=2, before_s=2.5)[0]
    want = method.match(emb.select([4]), emb.select([0, 1, 2]).with_positions(xy[:3], 25.0), 2)
    assert [c.index for c in hit.candidates] == want.indices[0].tolist()
    assert hit.uncertainty == pytest.approx(float(want.uncertainty[0]), rel=1e-5, abs=1e-7)
