"""Map bundles: portable (moved folders load, no absolute paths), versioned, and refusing
crafted or broken contents on one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from localize_helpers import make_run

import ualpr
from ualpr.data.clouds import load_cloud
from ualpr.data.formats import write_mulran_npy
from ualpr.errors import UalprError
from ualpr.methods.base import Method
from ualpr.methods.runs import METHOD_JSON, copy_runs, linked_run, run_recipe


@pytest.fixture(scope="module")
def saved(tmp_path_factory, loc_run) -> tuple[Path, np.ndarray, list]:
    base = tmp_path_factory.mktemp("bundle")
    rng = np.random.default_rng(1)
    paths = [f"m/{i}.npy" for i in range(5)]
    for p in paths:
        (base / "data" / p).parent.mkdir(parents=True, exist_ok=True)
        write_mulran_npy(base / "data" / p, rng.normal(size=(300, 3)) * [15, 15, 2])
    positions = rng.uniform(0, 100, (5, 2))
    loc = ualpr.Localizer.from_runs("standard+margin", [loc_run], base / "data", paths,
                                    positions, place_radius_m=20.0)
    loc.set_threshold(-0.5)
    clouds = np.stack([load_cloud(base / "data", p) for p in paths])
    before = loc.localize_clouds(clouds, k=2)
    loc.save(base / "built" / "map", source={"recording": "toy"})
    return base / "built" / "map", clouds, before


def test_a_moved_bundle_loads_and_answers_the_same(saved, tmp_path, monkeypatch) -> None:
    bundle, clouds, before = saved
    moved = tmp_path / "elsewhere" / "map"
    shutil.copytree(bundle, moved)
    text = (moved / "bundle.json").read_text()
    record = json.loads(text)
    assert record["format"] == "ualpr-map" and record["version"] == 2
    assert record["runs"] == ["runs/run_0"] and record["source"] == {"recording": "toy"}
    assert str(bundle.parent) not in text and str(tmp_path) not in text
    assert (moved / "runs" / "run_0" / "model.safetensors").is_file()
    assert not (moved / "runs" / "run_0" / "checkpoints").exists()

    def no_embedding(*args, **kwargs):
        raise AssertionError("the map was embedded again")

    monkeypatch.setattr(Method, "embed_paths", no_embedding)
    loc = ualpr.Localizer.load(moved, device="cpu")
    assert loc.method.name == "standard+margin" and loc.place_radius_m == 20.0
    assert loc.recipe is not None and loc.recipe.source == "tests"
    after = loc.localize_clouds(clouds, k=2)
    assert [(a.index, a.accepted, [c.index for c in a.candidates]) for a in after] == \
        [(b.index, b.accepted, [c.index for c in b.candidates]) for b in before]
    np.testing.assert_allclose([a.uncertainty for a in after], [b.uncertainty for b in before],
                               atol=1e-6)
    with pytest.raises(UalprError, match="already holds a map"):
        loc.save(moved)


def _edit(bundle: Path, tmp_path: Path, **changes) -> Path:
    copy = tmp_path / "edited"
    shutil.copytree(bundle, copy)
    record = json.loads((copy / "bundle.json").read_text())
    record.update(changes)
    (copy / "bundle.json").write_text(json.dumps(record))
    return copy


@pytest.mark.parametrize("changes, why", [
    ({"version": 3}, "version 3 was written by a newer ualpr"),
    ({"version": "2"}, "version '2' is not known"),
    ({"version": True}, "version True is not known"),
    ({"version": 2.0}, "version 2.0 is not known"),
    ({"version": 1.0}, "version 1.0 is not known"),
    ({"version": 1}, "version 1 holds no content hashes"),
    ({"dim": 7}, r"mean must be \(1, 5, 7\)"),
    ({"members": 2}, r"mean must be \(2, 5, \d+\)"),
    ({"dim": True}, "dim must be a positive integer"),
    ({"files": {}}, "'files' must list every file"),
    ({"format": "other"}, "not a ualpr map bundle"),
    ({"runs": ["../../etc"]}, "points outside the bundle"),
    ({"runs": ["/abs/run"]}, "points outside the bundle"),
    ({"runs": []}, "'runs' must list"),
    ({"entries": 4}, r"mean must be \(1, 4, \d+\)"),
    ({"threshold": "x"}, "threshold must be a finite number"),
    ({"recipe": {"frame": "upside-down"}}, "not a valid input recipe"),
    ({"p_correct": {"knots": [1, 0], "values": [0.5, 0.5]}}, "p_correct"),
])
def test_broken_or_crafted_bundles_are_refused_on_one_line(saved, tmp_path, changes,
                                                             why) -> None:
    with pytest.raises(UalprError, match=why) as err:
        ualpr.Localizer.load(_edit(saved[0], tmp_path, **changes), device="cpu")
    assert "\n" not in str(err.value)


def test_old_maps_and_damaged_arrays(saved, tmp_path) -> None:
    old = tmp_path / "old"
    old.mkdir()
    (old / "map.json").write_text("{}")
    with pytest.raises(UalprError, match="earlier ualpr.*ualpr map build"):
        ualpr.Localizer.load(old)
    with pytest.raises(UalprError, match="not a map bundle"):
        ualpr.Localizer.load(tmp_path / "nowhere")
    damaged = _edit(saved[0], tmp_path)
    (damaged / "entries.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(UalprError, match="entries.npz: .* bytes, the bundle recorded"):
        ualpr.Localizer.load(damaged, device="cpu")


def test_copy_runs_follows_links_and_makes_them_relative(tmp_path) -> None:
    teacher = make_run(tmp_path / "abs" / "teacher")
    head = tmp_path / "abs" / "ppe"
    head.mkdir()
    (head / METHOD_JSON).write_text(json.dumps({"method": "ppe", "teacher": str(teacher)}))
    (head / "checkpoints").mkdir()
    (head / "checkpoints" / "epoch_001.safetensors").write_bytes(b"x")
    [copy] = copy_runs([head], tmp_path / "bundle" / "runs")
    record = json.loads((copy / METHOD_JSON).read_text())
    assert not Path(record["teacher"]).is_absolute()
    assert linked_run(copy, record["teacher"]).resolve() == \
        (tmp_path / "bundle" / "runs" / "linked_1").resolve()
    assert not (copy / "checkpoints").exists()
    shutil.rmtree(tmp_path / "abs")
    # the copy stands alone: its recipe comes from the copied teacher
    assert run_recipe(copy).source == "tests" and run_recipe(copy).known
    assert not run_recipe(tmp_path).known  # nothing recorded: unknown, and said so


def test_saving_needs_runs_and_entries(loc_run, tmp_path) -> None:
    loc = ualpr.Localizer.from_runs("standard", [loc_run])
    with pytest.raises(UalprError, match="empty"):
        loc.save(tmp_path / "m")
    bare = ualpr.Localizer(loc.method)
    bare.add_embeddings(loc.method.embed(torch.rand(1, 64, 3)), np.zeros((1, 2)), ["a"])
    with pytest.raises(UalprError, match="no run folders"):
        bare.save(tmp_path / "m")
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".tmp-*"))
