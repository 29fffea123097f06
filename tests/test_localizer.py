"""ualpr.Localizer: a map from a run folder, localising scans, thresholds, save / load."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ualpr
from ualpr.calibration import Calibration
from ualpr.data.clouds import load_cloud
from ualpr.data.formats import write_mulran_npy
from ualpr.errors import UalprError
from ualpr.methods import method_class
from ualpr.methods.base import Method
from ualpr.methods.scores import spread_uncertainty

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, Path, list[str], np.ndarray]:
    """A run folder with an untrained smoke MinkLoc3D, and a map of 6 small submaps."""
    from ualpr.models import build_model
    from ualpr.training import load_config
    from ualpr.training.checkpoints import CONFIG_NAME, MODEL_NAME, save_weights

    base = tmp_path_factory.mktemp("loc")
    run = base / "run"
    run.mkdir()
    cfg = load_config(CONFIGS / "train" / "minkloc3d_smoke.yaml")
    (run / CONFIG_NAME).write_text(cfg.to_yaml())
    torch.manual_seed(0)
    save_weights(run / MODEL_NAME, build_model(cfg.model.name, **cfg.model.kwargs))
    root = base / "data"
    rng = np.random.default_rng(0)
    paths = [f"map/{i:03d}.npy" for i in range(6)]
    for p in paths:
        (root / p).parent.mkdir(parents=True, exist_ok=True)
        write_mulran_npy(root / p, rng.normal(size=(400, 3)) * [20, 20, 2])
    positions = np.array([[0, 0], [10, 0], [50, 5], [52, 8], [200, 0], [200, 30]], float)
    return run, root, paths, positions


def test_localizes_a_map_scan_to_itself(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    cloud = load_cloud(root, paths[2])
    hit = loc.localize(cloud)
    assert isinstance(hit, ualpr.Localization)
    assert (hit.index, hit.path) == (2, paths[2])
    assert (hit.northing, hit.easting) == (50.0, 5.0)
    assert hit.similarity == pytest.approx(1.0, abs=1e-5)
    assert hit.uncertainty == pytest.approx(-hit.similarity)  # Standard: U = -cosine
    assert not hit.accepted and hit.threshold is None  # uncalibrated: accept nothing
    assert loc.localize(torch.from_numpy(cloud)).index == 2
    many = loc.localize_many(np.stack([load_cloud(root, p) for p in paths]))
    assert [h.index for h in many] == list(range(6))
    with pytest.raises(UalprError, match=r"\(P, 3\)"):
        loc.localize(cloud[:, :2])


def test_thresholds_accept_and_reject(world, tmp_path) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard", [run], root, paths, positions)
    cloud = load_cloud(root, paths[1])
    u = loc.localize(cloud).uncertainty
    loc.set_threshold(u + 1e-3)
    assert loc.localize(cloud).accepted
    loc.set_threshold(u - 1e-3)
    assert not loc.localize(cloud).accepted
    loc.set_threshold(Calibration(None, 0.99, 0.1, 10, 0, float("nan"), 0.0, 1.0))
    assert not loc.localize(cloud).accepted  # infeasible calibration: nothing accepted
    record = {"threshold": u + 1e-3, "score": "similarity", "method": "standard"}
    (tmp_path / "threshold.json").write_text(json.dumps(record))
    loc.set_threshold(tmp_path / "threshold.json")
    assert loc.score == "similarity" and loc.localize(cloud).accepted
    (tmp_path / "other.json").write_text(json.dumps({**record, "method": "ppe"}))
    with pytest.raises(UalprError, match="calibrated for method 'ppe'"):
        loc.set_threshold(tmp_path / "other.json")


def test_training_free_score_in_the_localizer(world) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("configs/methods/standard+spread.yaml", [run], root, paths,
                                    positions, options={"k": 3})
    assert loc.method.name == "standard+spread" and loc.method.k == 3
    cloud = load_cloud(root, paths[4])
    hit = loc.localize(cloud)
    q = loc.method.embed(torch.from_numpy(cloud)[None]).mean[0, 0]
    d = loc.database.mean[0]
    sims = torch.nn.functional.cosine_similarity(q[None], d, dim=1).double()
    top = torch.argsort(sims, descending=True, stable=True)[:3]
    want = spread_uncertainty(sims[top][None], torch.from_numpy(positions)[top][None])
    assert hit.index == 4 and hit.uncertainty == pytest.approx(float(want), rel=1e-4)


def test_save_and_load_keep_the_map_without_embedding_again(world, tmp_path, monkeypatch,
                                                             ) -> None:
    run, root, paths, positions = world
    loc = ualpr.Localizer.from_runs("standard+margin", [run], root, paths, positions,
                                    place_radius_m=20.0)
    loc.set_threshold(0.0)
    clouds = np.stack([load_cloud(root, p) for p in paths])
    before = loc.localize_many(clouds)
    loc.save(tmp_path / "map")

    def no_embedding(*args, **kwargs):
        raise AssertionError("the map was embedded again")

    monkeypatch.setattr(Method, "embed_paths", no_embedding)
    again = ualpr.Localizer.load(tmp_path / "map")
    assert again.method.name == "standard+margin" and again.place_radius_m == 20.0
    after = again.localize_many(clouds)
    assert [(a.index, a.accepted, a.threshold) for a in after] == \
        [(b.index, b.accepted, b.threshold) for b in before]
    np.testing.assert_allclose([a.uncertainty for a in after], [b.uncertainty for b in before],
                               atol=1e-6)
    with pytest.raises(UalprError, match="built with"):
        ualpr.Localizer.load(tmp_path / "map", method=method_class("standard").from_runs([run]))
    with pytest.raises(UalprError, match="cannot read the map"):
        ualpr.Localizer.load(tmp_path / "nowhere")


def test_import_ualpr_stays_cheap() -> None:
    code = ("import sys, ualpr; assert 'torch' not in sys.modules; "
            "assert ualpr.Localizer.__name__ == 'Localizer'; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
