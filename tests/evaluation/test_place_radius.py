"""A set's place radius belongs to the set: its folder states it, and every matcher gets it.

The bug these tests pin: a cross-run set made with positives within 5 m (two real recordings
of a 15 x 15 m area) was evaluated with positives from its pickle, but every matcher that looks
at "other places" (margin, ratio, spread, the learned model's density) was handed the default
25 m, so every entry was the top-1's own place and margin ranked exactly like Standard.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ualpr.data.build import build_cross_run_set, write_cross_run_set
from ualpr.data.sets import PAPER_POSITIVE_M, Submap, find_evaluation_sets, stated_radius
from ualpr.embeddings import Embeddings
from ualpr.errors import DataFormatError
from ualpr.evaluation.protocols import ProtocolOptions, summarize
from ualpr.evaluation.retrieval import mean_cosine_match
from ualpr.methods.scores import second_place_similarity
from ualpr.methods.training_free import StandardMargin

RADIUS_M = 5.0


def _small_area(root: Path) -> tuple[list[str], Embeddings]:
    """Three runs over a 15 x 15 m area (every entry within 25 m of every other), positives
    within 5 m, written as a benchmark folder whose prepare summary states the radius; and
    descriptors that resemble their place with noise, so that some top-1s are wrong."""
    rng = np.random.default_rng(0)
    grid = [(x, y) for x in (0.0, 7.5, 15.0) for y in (0.0, 7.5, 15.0)]
    runs = [[Submap(f"area/run{r}/{i:03d}.bin", x + rng.normal(0, 0.5), y + rng.normal(0, 0.5))
             for i, (x, y) in enumerate(grid)] for r in range(3)]
    s = build_cross_run_set("area", root, runs, positive_m=RADIUS_M)
    write_cross_run_set(s, root)
    for path in s.paths():  # the loader finds the set's root by its first submap
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        (root / path).touch()
    (root / "prepare_summary.json").write_text(json.dumps({
        "name": "area", "protocol": "cross-run",
        "sets": {"area": {"protocol": "cross-run", "place_radius_m": RADIUS_M}}}))
    place = rng.normal(size=(len(grid), 8))
    paths = s.paths()
    mean = torch.tensor(np.stack([place[int(Path(p).stem)] + rng.normal(0, 0.9, 8)
                                  for p in paths]), dtype=torch.float32)
    return paths, Embeddings(mean[None])


def test_the_set_states_its_radius_and_every_matcher_gets_it(tmp_path: Path) -> None:
    paths, emb = _small_area(tmp_path)
    s = find_evaluation_sets(tmp_path, ["area"])[0]
    assert s.place_radius_m == RADIUS_M
    seen: list[float | None] = []

    def spy(query: Embeddings, database: Embeddings, k: int):
        seen.append(database.place_radius_m)
        return mean_cosine_match(query, database, k)

    ProtocolOptions().run(s, emb, paths, spy)
    assert seen and set(seen) == {RADIUS_M}
    # an explicit radius still wins (and recomputes the positives)
    seen.clear()
    ProtocolOptions(positive_m=2.0).run(s, emb, paths, spy)
    assert set(seen) == {2.0}


def test_margin_sees_other_places_within_the_sets_radius(tmp_path: Path) -> None:
    """With the set's 5 m, margin's second place is a real other place and margin ranks
    unlike Standard; with the 25 m default every entry is the top-1's place, margin is -s1
    plus a constant and its AuROC equals Standard's to the last digit (the audit's symptom)."""
    paths, emb = _small_area(tmp_path)
    s = find_evaluation_sets(tmp_path, ["area"])[0]
    margin = StandardMargin([], matching_only=True)
    standard = summarize(ProtocolOptions().run(s, emb, paths))["auroc"]
    own = ProtocolOptions().run(s, emb, paths, margin.match, exact_database=True)
    assert summarize(own)["auroc"] != standard
    # the margin of every row against a brute-force second place within the set's radius
    rows = {p: i for i, p in enumerate(paths)}
    for r in range(0, len(own), 5):
        q = emb.select([rows[str(own.query_path[r])]])
        db_paths = [e.path for e in s.database[int(own.db_run[r])]]
        db = emb.select([rows[p] for p in db_paths])
        xy = torch.tensor([[e.northing, e.easting] for e in s.database[int(own.db_run[r])]],
                          dtype=torch.float64)
        top1 = torch.tensor([int(own.top1_index[r])])
        cos = torch.nn.functional.cosine_similarity(q.mean[0], db.mean[0]).double()
        far = (xy - xy[top1]).norm(dim=1) > RADIUS_M
        want = -(cos[top1] - cos[far].max())
        assert float(own.uncertainty[r]) == pytest.approx(float(want), abs=1e-6)
        got = second_place_similarity(q, db.with_positions(xy, RADIUS_M), top1, RADIUS_M)
        assert float(got[0]) == pytest.approx(float(cos[far].max()), abs=1e-6)
    # the default radius takes every entry of this small area for one place
    wide = ProtocolOptions(positive_m=PAPER_POSITIVE_M).run(s, emb, paths, margin.match,
                                                             exact_database=True)
    assert float(np.ptp(wide.uncertainty - wide.uncertainty_similarity)) < 1e-6


def test_generated_and_prepared_folders_state_each_sets_radius(tmp_path: Path) -> None:
    (tmp_path / "benchmark.json").write_text(json.dumps({"sets": [
        {"name": "town", "protocol": "cross-run", "positive_m": 25.0},
        {"name": "town", "protocol": "training", "positive_m": 10.0},
        {"name": "town_02", "protocol": "in-session", "revisit_m": 10.0,
         "place_radius_m": 8.0}]}))
    assert stated_radius(tmp_path, "town") == 25.0  # the test set's, not the training tuples'
    assert stated_radius(tmp_path, "town_02") == 8.0
    assert stated_radius(tmp_path, "elsewhere") is None
    other = tmp_path / "other"
    other.mkdir()
    # a prepare summary from before `sets` existed states its one set's options
    (other / "prepare_summary.json").write_text(json.dumps(
        {"name": "lab", "protocol": "in-session", "options": {"revisit_m": 6.0}}))
    assert stated_radius(other, "lab") == 6.0
    (other / "prepare_summary.json").write_text(json.dumps(
        {"sets": {"lab": {"protocol": "in-session", "place_radius_m": "far"}}}))
    with pytest.raises(DataFormatError, match="place_radius_m"):
        stated_radius(other, "lab")
