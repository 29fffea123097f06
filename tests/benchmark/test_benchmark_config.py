from pathlib import Path

import pytest

from ualpr.benchmark.config import load_benchmark_config
from ualpr.benchmark.runner import BenchmarkRunner
from ualpr.cli import main
from ualpr.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "configs" / "benchmark" / "smoke.yaml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bench.yaml"
    path.write_text(text)
    return path


BASE = f"""
name: t
data: {{worlds: {REPO}/configs/worlds/smoke.yaml}}
network: {REPO}/configs/train/minkloc3d_smoke.yaml
train_on: [smoke_town]
test_on: [smoke_town, smoke_town_01]
methods: {{standard: {{}}, ensemble: {{train: {{members: 2}}}}}}
"""


def test_shipped_configs_validate():
    for name in ("smoke", "demo", "generalist", "hku"):
        cfg = load_benchmark_config(REPO / "configs" / "benchmark" / f"{name}.yaml")
        assert "standard" in cfg.methods
    runner = BenchmarkRunner(load_benchmark_config(SMOKE), "/nonexistent")
    runner.check_sets()  # planned from the worlds config, nothing generated


@pytest.mark.parametrize("edit, message", [
    (("name: t", "name: t\nbogus: 1"), "unknown key 'bogus'"),
    (("standard: {}", "standard: {}, nonsense: {}"), "unknown method 'nonsense'"),
    (("network: ", "network: /nope/"), "does not exist"),
    (("data: {worlds:", "data: {root: /nope, worlds:"), "exactly one of data.worlds or data.root"),
    (("name: t", "name: t\ndevice: gpu"), "key 'device': unknown device 'gpu'"),
])
def test_bad_config_is_one_line_error(tmp_path, edit, message):
    path = _write(tmp_path, BASE.replace(*edit))
    with pytest.raises(ConfigError, match=message):
        load_benchmark_config(path)


def test_paper_config_names_its_missing_root():
    with pytest.raises(ConfigError, match="data.root: dataset root .*benchmark_datasets"):
        load_benchmark_config(REPO / "configs" / "benchmark" / "paper.yaml")


def test_unknown_set_and_missing_root_fail_before_work(tmp_path, capsys):
    path = _write(tmp_path, BASE.replace("test_on: [smoke_town,", "test_on: [atlantis,"))
    out = tmp_path / "out"
    runner = BenchmarkRunner(load_benchmark_config(path), out)
    with pytest.raises(ConfigError, match="unknown evaluation set 'atlantis'"):
        runner.check_sets()
    root = BASE.replace(f"worlds: {REPO}/configs/worlds/smoke.yaml", "root: /no/such/root")
    code = main(["benchmark", "--config", str(_write(tmp_path, root)), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "/no/such/root" in err and len(err.splitlines()) == 1
    assert not (out / "data").exists() and not (out / "runs").exists()


def _insession_folder(folder: Path, name: str) -> Path:
    """A folder holding one in-session set (what `ualpr prepare` writes), pickles only."""
    from ualpr.data.build import build_insession_set, write_insession_set
    from ualpr.data.sets import Submap

    scans = [Submap(f"{name}/{i:06d}.npy", float(i), 0.0, float(i)) for i in range(20)]
    folder.mkdir(parents=True, exist_ok=True)
    write_insession_set(build_insession_set(name, folder, scans), folder, exclude_s=5.0)
    return folder


def test_extra_folders_add_test_sets_with_their_own_protocol(tmp_path):
    real = _insession_folder(tmp_path / "real", "HKU_1")
    text = (BASE.replace("data: {worlds:", f"data: {{extra: [{real}], worlds:")
            .replace("test_on: [smoke_town, smoke_town_01]",
                     "test_on: [smoke_town, HKU_1]\nprotocols: {HKU_1: {exclude_seconds: 30}}"))
    cfg = load_benchmark_config(_write(tmp_path, text))
    assert cfg.protocol("HKU_1").exclude_seconds == 30.0
    assert cfg.protocol("smoke_town").exclude_seconds == 90.0  # the paper's, unless named
    runner = BenchmarkRunner(cfg, tmp_path / "out")
    runner.check_sets()  # HKU_1 is known from the extra folder
    assert runner.set_folder("HKU_1") == real and runner.extra_sets() == {"HKU_1": real}
    assert runner.environment_of("HKU_1") == "HKU_1"  # its own environment: novel


@pytest.mark.parametrize("edit, message", [
    (("data: {worlds:", "data: {extra: [/nope], worlds:"), r"data\.extra\.0: /nope is not a "
                                                             r"folder \(make one with `ualpr "
                                                             r"prepare`\)"),
    (("test_on: [smoke_town, smoke_town_01]",
      "test_on: [smoke_town]\nprotocols: {smoke_town_01: {exclude_seconds: 30}}"),
     "protocols.smoke_town_01: not a set of test_on"),
    (("test_on: [smoke_town, smoke_town_01]",
      "test_on: [smoke_town_01]\nprotocols: {smoke_town_01: {exclude_seconds: -1}}"),
     "protocols.smoke_town_01.exclude_seconds"),
])
def test_bad_extra_folders_and_protocols_are_one_line_errors(tmp_path, edit, message):
    with pytest.raises(ConfigError, match=message):
        load_benchmark_config(_write(tmp_path, BASE.replace(*edit)))
