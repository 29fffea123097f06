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
    for name in ("smoke", "demo"):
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
