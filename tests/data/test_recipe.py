"""Input recipes: read from the training data's metadata, applied with the submap code, and
refusing what is not a raw scan in metres."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ualpr.data import preprocess as pp
from ualpr.data.prepare import PrepareOptions
from ualpr.data.recipe import InputRecipe, read_recipe, recipe_of_training_data
from ualpr.errors import DataFormatError, UalprError


def _scan(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-30, 30, (n, 2)), np.full(n, -1.9)])
    walls = np.column_stack([rng.uniform(-20, 20, n), np.full(n, 8.0), rng.uniform(-1.9, 3, n)])
    return np.concatenate([ground, walls]).astype(np.float32)


def test_benchmark_json_gives_map_aligned_cross_run_and_sensor_insession(tmp_path) -> None:
    summary = {"config": {"submap": {"crop_m": 20.0, "min_range_m": 0.5, "max_range_m": 70.0,
                                     "ground": "height", "ground_threshold_m": 0.3},
                          "sensor": {"mount_height_m": 2.1}},
               "sets": [{"name": "town", "protocol": "training",
                         "file": "training_queries_town.pickle"},
                        {"name": "town_insession", "protocol": "training",
                         "file": "training_queries_town_insession.pickle"}]}
    (tmp_path / "benchmark.json").write_text(json.dumps(summary))
    cross = recipe_of_training_data(tmp_path / "training_queries_town.pickle")
    assert cross.known and cross.frame == "map-aligned"
    assert cross.submap == pp.SubmapConfig(0.5, 70.0, 20.0, "height", 0.3, 2.1)
    ins = recipe_of_training_data(tmp_path / "training_queries_town_insession.pickle")
    assert ins.frame == "sensor" and ins.submap == cross.submap
    other = recipe_of_training_data(tmp_path / "training_queries_elsewhere.pickle")
    assert not other.known and "does not say" in other.source


def test_prepare_summary_gives_its_options_in_the_sensor_frame(tmp_path) -> None:
    options = PrepareOptions(crop_m=30.0, ground="none", accumulate_m=5.0).resolved()
    (tmp_path / "prepare_summary.json").write_text(json.dumps({"options": options.__dict__}))
    recipe = recipe_of_training_data(tmp_path / "training_queries_x.pickle")
    assert recipe.known and recipe.frame == "sensor"
    assert recipe.submap == options.submap_config() and recipe.submap.crop_m == 30.0
    assert any("accumulated" in n for n in recipe.notes)


def test_pickles_without_metadata_are_unknown_and_refuse_raw_scans(tmp_path) -> None:
    recipe = recipe_of_training_data(tmp_path / "training_queries_x.pickle")
    assert not recipe.known
    with pytest.raises(UalprError, match="input recipe is unknown"):
        recipe.apply(_scan(), np.random.default_rng(0))


def test_apply_is_make_submap_then_frame_then_normalisation() -> None:
    scan = _scan()
    sensor = InputRecipe()
    got = sensor.apply(scan, np.random.default_rng(3))
    want = pp.normalise_pointnetvlad(pp.make_submap(scan, np.random.default_rng(3))[:, :3])
    np.testing.assert_allclose(got, want.astype(np.float32))
    assert got.shape == (4096, 3) and got.dtype == np.float32
    aligned = InputRecipe(frame="map-aligned")
    yaw = 0.7
    rotated = aligned.apply(scan, np.random.default_rng(3), yaw=yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    sub = pp.make_submap(scan, np.random.default_rng(3))[:, :3]
    turned = sub @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # x east, y north
    np.testing.assert_allclose(rotated, pp.normalise_pointnetvlad(turned), atol=1e-6)
    with pytest.raises(UalprError, match="map-aligned"):
        aligned.apply(scan, np.random.default_rng(0))


@pytest.mark.parametrize("cloud, why", [
    (np.zeros((0, 3)), "no finite points"),
    (np.full((5, 4), np.inf), "no finite points"),
    (np.ones((5, 2)), r"\(N, 3\)"),
    (np.array([["a", "b", "c"]]), r"\(N, 3\)"),
    (np.random.default_rng(0).uniform(-1, 1, (4096, 3)), "already normalised"),
    (_scan() * 1000.0, "within 25 m"),
])
def test_what_is_not_a_raw_scan_is_refused(cloud, why) -> None:
    with pytest.raises(UalprError, match=why) as err:
        InputRecipe().apply(cloud, np.random.default_rng(0))
    assert "\n" not in str(err.value)


def test_recipe_files_round_trip_and_broken_ones_are_refused(tmp_path) -> None:
    assert read_recipe(tmp_path) is None
    recipe = InputRecipe(pp.SubmapConfig(crop_m=12.0), "map-aligned", source="x", notes=("n",))
    recipe.write(tmp_path)
    assert read_recipe(tmp_path) == recipe
    for bad in ({"frame": "upside-down"}, {"submap": {"crop_m": -1}}, {"submap": {"bogus": 1}},
                {"submap": {"points": 0}}, [1, 2]):
        (tmp_path / "recipe.json").write_text(json.dumps(bad))
        with pytest.raises(DataFormatError, match="recipe"):
            read_recipe(tmp_path)
