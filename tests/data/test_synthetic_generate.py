"""`ualpr generate` on tiny configs: formats, radii, in-session revisits, determinism, resume,
config errors, and a realism check with a handcrafted descriptor."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ualpr.cli import main
from ualpr.data.formats import read_locations_csv, read_mulran_npy, read_pointnetvlad_bin
from ualpr.data.safe_pickle import safe_load
from ualpr.data.sets import load_cross_run_set, load_insession_set, load_training_set
from ualpr.data.synthetic.config import load_config, parse_config
from ualpr.data.synthetic.generate import generate
from ualpr.errors import ConfigError

SENSOR = {"beams": 32, "columns": 512}


def _cross(route: float = 260.0, runs: int = 3, spacing: float = 12.0) -> dict:
    return {"runs": runs, "reverse_runs": 1, "route_m": route, "test_regions": 1,
            "test_region_m": 110, "train_spacing_m": spacing, "test_spacing_m": spacing}


def tiny_config(styles: tuple[str, ...] = ("oldtown", "riverside"), insession: bool = True,
                route: float = 260.0, spacing: float = 12.0) -> dict:
    envs = []
    for k, style in enumerate(styles):
        env = {"name": f"t_{style}", "style": style,
               "size_m": [700, 300] if style == "riverside" else [320, 320],
               "cross_run": _cross(route, spacing=spacing)}
        if insession and k == 0:
            env["insession"] = {"train_sequences": 1, "test_sequences": 1, "segment_m": 400,
                                "spacing_m": 12, "pattern": ["new", "new", "revisit"]}
        envs.append(env)
    return {"seed": 3, "sensor": SENSOR, "environments": envs}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("worlds")
    generate(parse_config(tiny_config()), out, workers=1, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_cross_run_layout_and_formats(small: Path) -> None:
    s = load_cross_run_set(small / "t_oldtown_evaluation_database.pickle",
                           small / "t_oldtown_evaluation_query.pickle")
    assert s.num_runs == 3
    for run in s.database:
        for sm in run:
            assert sm.path.startswith("t_oldtown/") and "/pointcloud_20m/" in sm.path
            pts = read_pointnetvlad_bin(s.root / sm.path)
            assert pts.shape == (4096, 3) and np.abs(pts).max() <= 1.0
    run_dir = small / Path(s.database[0][0].path).parents[1]
    loc = read_locations_csv(run_dir / "pointcloud_locations_20m.csv")
    assert len(loc) == len(s.database[0])
    header = (run_dir / "pointcloud_locations_20m.csv").read_text().splitlines()[0]
    assert header == "timestamp,northing,easting"
    assert (run_dir / "pointcloud_locations_20m_10overlap.csv").is_file()


def test_positives_lie_within_their_radius(small: Path) -> None:
    s = load_cross_run_set(small / "t_oldtown_evaluation_database.pickle",
                           small / "t_oldtown_evaluation_query.pickle")
    evaluated = 0
    for n, run in enumerate(s.queries):
        for i, q in enumerate(run):
            for m, pos in s.positives[n][i].items():
                db = np.array([[e.northing, e.easting] for e in s.database[m]])
                d = np.hypot(db[:, 0] - q.northing, db[:, 1] - q.easting)
                assert set(pos.tolist()) == set(np.flatnonzero(d <= 25.0).tolist())
                evaluated += len(pos) > 0
    assert evaluated > 10


def test_training_tuples_are_disjoint_from_test_regions(small: Path) -> None:
    t = load_training_set(small / "training_queries_t_oldtown.pickle")
    bench = json.loads((small / "benchmark.json").read_text())
    env = next(e for e in bench["environments"] if e["name"] == "t_oldtown")
    assert len(t) >= 6
    for tup in t.tuples.values():
        assert "pointcloud_20m_10overlap" in tup.rel_scan_filepath
        n, e = tup.position
        for x0, y0, x1, y1 in env["test_regions_easting_northing"]:
            assert not (x0 - 25 < e < x1 + 25 and y0 - 25 < n < y1 + 25)
        d = np.array([np.hypot(*(t.tuples[int(j)].position - tup.position))
                      for j in tup.positives])
        assert (d <= 10.0).all()


def test_insession_has_revisits_and_no_match_queries(small: Path) -> None:
    s = load_insession_set(small / "t_oldtown_02_evaluation_database.pickle")
    raw = safe_load(small / "t_oldtown_02_evaluation_database.pickle")
    revisit = np.array([raw[i]["revisit"] for i in sorted(raw)])
    query = np.array([raw[i]["tt"] > 0 for i in sorted(raw)])
    assert revisit.sum() >= 3 and (query & ~revisit).sum() >= 3
    pts = read_mulran_npy(s.root / s.scans[0].path)
    assert pts.shape == (4096, 4)
    assert np.abs(pts[:, :3]).max() <= 0.050  # 25 m crop in km, centred on the centroid
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
    assert s.scans[0].path.startswith("t_oldtown_02/Ouster/")
    t = load_training_set(small / "training_queries_t_oldtown_insession.pickle")
    assert all(tup.rel_scan_filepath.startswith("t_oldtown_01/") for tup in t.tuples.values())


def test_insession_scans_carry_their_headings(small: Path) -> None:
    """Each scan's `yaw` is the heading of the pose it was rendered from, and the summary's
    reverse count is the revisits that no earlier scan within the radius heads within 90
    degrees of."""
    from ualpr.data.sets import heading_changes, insession_database_sizes
    from ualpr.data.synthetic.plan import plan_environment

    cfg = parse_config(tiny_config())
    plan = plan_environment(cfg, cfg.environments[0])
    run = plan.test_sequences[0]
    s = load_insession_set(small / "t_oldtown_02_evaluation_database.pickle")
    np.testing.assert_allclose(s.yaws, [p.yaw for p in run.poses], atol=1e-12)
    summary = json.loads((small / "benchmark.json").read_text())
    entry = next(e for e in summary["sets"] if e["name"] == "t_oldtown_02")
    sizes = insession_database_sizes(s.timestamps, entry["exclude_s"], "released")
    h = heading_changes(s.positions, s.yaws, sizes, entry["revisit_m"])
    assert entry["reverse_revisits"] == int((h > 90).sum())
    assert np.isfinite(h).sum() == entry["revisits"]


def test_deterministic_across_runs_and_worker_counts(tmp_path: Path) -> None:
    cfg = parse_config(tiny_config(insession=False, route=300.0, spacing=30.0))
    generate(cfg, tmp_path / "a", workers=1, progress=False)
    generate(cfg, tmp_path / "b", workers=2, progress=False)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert len(a) > 20 and a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)


def test_resume_regenerates_only_what_is_missing(tmp_path: Path) -> None:
    cfg = parse_config(tiny_config(insession=False, route=300.0, spacing=30.0))
    out = tmp_path / "w"
    generate(cfg, out, workers=1, progress=False)
    before = _files(out)
    bins = sorted(out.rglob("*.bin"))
    for p in bins[::3]:
        p.unlink()
    (out / "t_oldtown_evaluation_query.pickle").unlink()
    dead = 9_999_999  # beyond any pid_max: a process killed mid-write
    (bins[1].parent / f".tmp-{dead}-half.bin").write_bytes(b"partial")
    (bins[1].parent.parent / f".tmp-{dead}-pointcloud_locations_20m.csv").write_text("t")
    (out / f".tmp-{dead}-t_oldtown_evaluation_query.pickle").write_bytes(b"\x80")
    kept = bins[1].stat().st_mtime_ns
    generate(cfg, out, workers=2, progress=False)
    assert _files(out) == before
    assert bins[1].stat().st_mtime_ns == kept  # complete submaps were not rewritten


def test_config_errors_are_one_line_and_name_the_key(tmp_path: Path) -> None:
    bad = tiny_config()
    bad["environments"][0]["cross_run"]["runz"] = 3
    with pytest.raises(ConfigError, match="unknown key 'environments.0.cross_run.runz'"):
        parse_config(bad, "x.yaml")
    with pytest.raises(ConfigError, match="nope.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml")
    path = tmp_path / "c.yaml"
    path.write_text("seed: 1\nenvironments:\n  - {name: a, style: castle}\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "c.yaml" in str(err.value) and "style" in str(err.value) and "\n" not in str(err.value)


def test_shipped_configs_are_valid() -> None:
    root = Path(__file__).resolve().parents[2] / "configs" / "worlds"
    for name in ("smoke.yaml", "demo.yaml"):
        cfg = load_config(root / name)
        assert len(cfg.environments) >= 2


def test_cli_generates_with_preview(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import yaml

    path = tmp_path / "w.yaml"
    path.write_text(yaml.safe_dump(tiny_config(("suburb",), insession=False, route=300.0,
                                               spacing=30.0)))
    assert main(["generate", "--config", str(path), "--out", str(tmp_path / "o"), "--preview",
                 "--workers", "1"]) == 0
    assert (tmp_path / "o" / "preview" / "t_suburb_map.png").stat().st_size > 10_000
    assert (tmp_path / "o" / "preview" / "t_suburb_submaps.png").is_file()
    assert main(["generate", "--config", str(tmp_path / "missing.yaml"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "config file not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- realism
def _descriptor(points: np.ndarray) -> np.ndarray:
    """Rotation-invariant handcrafted features: height and range histograms, the spread's
    eigenvalue shares, the share of distinct points (sparse scenes are padded) and the height."""
    z, r = points[:, 2], np.hypot(points[:, 0], points[:, 1])
    hz, _ = np.histogram(z - z.min(), bins=10, range=(0, 1))
    hr, _ = np.histogram(r, bins=10, range=(0, 1.42))
    ev = np.sort(np.linalg.eigvalsh(np.cov(points.T)))[::-1]
    distinct = len(np.unique(points, axis=0)) / len(points)
    return np.concatenate([hz / len(points), hr / len(points), ev / ev.sum(),
                           [distinct, np.ptp(z)]])


@pytest.fixture(scope="module")
def four(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("four")
    cfg = tiny_config(("oldtown", "suburb", "campus", "riverside"), insession=False,
                      route=300.0, spacing=12.0)
    generate(parse_config(cfg), out, workers=2, progress=False)
    return out


def test_environments_differ_but_places_are_not_trivial(four: Path) -> None:
    sets = {}
    for style in ("oldtown", "suburb", "campus", "riverside"):
        s = load_cross_run_set(four / f"t_{style}_evaluation_database.pickle",
                               four / f"t_{style}_evaluation_query.pickle")
        sets[style] = s
    clouds = {k: [[read_pointnetvlad_bin(s.root / e.path) for e in run] for run in s.database]
              for k, s in sets.items()}
    desc, label = [], []
    for k, runs in enumerate(clouds.values()):
        for run in runs:
            desc += [_descriptor(c) for c in run]
            label += [k] * len(run)
    desc, label = np.array(desc), np.array(label)
    mu, sd = desc.mean(axis=0), desc.std(axis=0) + 1e-9
    x = (desc - mu) / sd
    # environments are told apart: nearest centroid, fitted on half the submaps (chance: 25%)
    train = np.random.default_rng(0).random(len(label)) < 0.5
    centroids = np.array([x[train & (label == k)].mean(axis=0) for k in range(4)])
    pred = np.argmin(((x[~train, None] - centroids[None]) ** 2).sum(-1), axis=1)
    assert (pred == label[~train]).mean() > 0.6
    # within an environment, place retrieval by the same descriptor is far from perfect
    recalls = []
    for name, s in sets.items():
        d = [(np.array([_descriptor(c) for c in run]) - mu) / sd for run in clouds[name]]
        hits = total = 0
        for n in range(s.num_runs):
            for m in range(s.num_runs):
                if m == n:
                    continue
                for i in range(len(s.queries[n])):
                    pos = s.positives[n][i].get(m, np.zeros(0, int))
                    if len(pos) == 0:
                        continue
                    total += 1
                    best = int(np.argmin(((d[m] - d[n][i]) ** 2).sum(axis=1)))
                    hits += best in set(pos.tolist())
        recalls.append(hits / total)
    assert max(recalls) < 0.95 and np.mean(recalls) < 0.85, recalls


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_revisits_drive_whole_earlier_stretches_with_the_configured_reverse_share(share):
    from ualpr.data.synthetic import trajectories as traj
    from ualpr.data.synthetic.styles import build_world

    world = build_world("w", "oldtown", np.random.SeedSequence(1), (800.0, 800.0))
    # revisits apart, so that each is one run of 'revisit' edges
    pattern = ["new", "new", "revisit", "new", "revisit", "new", "revisit", "new", "revisit"]
    rng = np.random.default_rng(5)
    seq, kinds = traj.insession_route(world.roads, rng, pattern, 450.0, reverse_share=share)
    assert len(kinds) == len(seq) - 1
    # split the sequence into stretches of one kind; 'new' ones are the revisit targets
    parts, current = [], [seq[0]]
    for node, kind, prev in zip(seq[1:], kinds, [None, *kinds[:-1]]):
        if kind != prev and prev is not None:
            parts.append((prev, current))
            current = [current[-1]]
        current.append(node)
    parts.append((kinds[-1], current))
    new = [nodes for kind, nodes in parts if kind == "new"]
    revisits = [nodes for kind, nodes in parts if kind == "revisit"]
    assert len(revisits) == 4
    directions = []
    for nodes in revisits:
        edges = list(zip(nodes[:-1], nodes[1:]))
        target = next(n for n in new if set(edges) <= set(zip(n[:-1], n[1:]))
                      or set(edges) <= set(zip(n[1:], n[:-1])))
        same = set(edges) <= set(zip(target[:-1], target[1:]))
        directions.append("same" if same else "reverse")
    assert directions.count("reverse") == round(share * 4)


def test_a_preview_killed_mid_save_leaves_no_png(tmp_path: Path, monkeypatch) -> None:
    """Preview PNGs are written atomically: a save that dies half way leaves nothing that
    looks like a finished picture (it used to leave the half-written PNG)."""
    import matplotlib.figure

    from ualpr.data.synthetic.plan import plan_environment
    from ualpr.data.synthetic.preview import write_previews

    cfg = parse_config(tiny_config(("oldtown",), insession=False))
    plans = [plan_environment(cfg, spec) for spec in cfg.environments]

    def dies(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", dies)
    with pytest.raises(KeyboardInterrupt):
        write_previews(plans, tmp_path)
    assert not [p.name for p in (tmp_path / "preview").iterdir()]


def test_a_training_mix_pools_environments_without_crossing_them(tmp_path: Path) -> None:
    """`training_mixes` writes one training set of several: every tuple of a part, renumbered,
    its positives and non-negatives within its own part only; the recipe says what it mixes."""
    from ualpr.data.recipe import recipe_of_training_data

    raw = tiny_config()
    raw["environments"][1]["sensor"] = "vlp16"
    raw["training_mixes"] = {"mixed": ["t_oldtown", "t_riverside", "t_oldtown_insession"]}
    out = tmp_path / "w"
    generate(parse_config(raw), out, workers=1, progress=False)
    parts = [load_training_set(out / f"training_queries_{p}.pickle").tuples
             for p in raw["training_mixes"]["mixed"]]
    mixed = load_training_set(out / "training_queries_mixed.pickle").tuples
    assert len(mixed) == sum(map(len, parts))
    offset = 0
    for part in parts:
        for i, t in part.items():
            m = mixed[offset + i]
            assert m.rel_scan_filepath == t.rel_scan_filepath
            assert m.positives.tolist() == (t.positives + offset).tolist()
            assert m.non_negatives.tolist() == (t.non_negatives + offset).tolist()
            assert offset <= m.non_negatives.min() <= m.non_negatives.max() < offset + len(part)
        offset += len(part)
    recipe = recipe_of_training_data(out / "training_queries_mixed.pickle")
    assert recipe.frame == "sensor" and "sensor-frame and map-aligned" in recipe.notes[0]
    summary = json.loads((out / "benchmark.json").read_text())
    sensors = {e["name"]: e["sensor"]["beams"] for e in summary["environments"]}
    assert sensors == {"t_oldtown": 32, "t_riverside": 16}


@pytest.mark.parametrize("mixes, message", [
    ({"t_oldtown": ["t_riverside"]}, "'t_oldtown' must be a new name"),
    ({"mix": ["t_riverside_insession"]}, r"unknown training set\(s\) 't_riverside_insession'"),
    ({"mix": []}, r"training_mixes.mix: unknown training set\(s\) \(none given\)"),
])
def test_a_bad_training_mix_is_a_one_line_error(mixes, message) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config({**tiny_config(), "training_mixes": mixes})
