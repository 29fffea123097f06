"""One `--device` option (auto, cpu, cuda, cuda:N) on every command that runs a network, resolved
before any work: a device this machine lacks is one line and exit code 2. `ualpr runtime`
times on the device it names and reports the median and interquartile range per method."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ualpr.cli import build_parser, main

CUDA = torch.cuda.is_available()
TINY_RUNTIME = ["runtime", "--methods", "standard", "--database-size", "20", "--queries", "2",
                "--rounds", "2", "--points", "256"]


def _argv(command: str, tmp: Path) -> list[str]:
    """The least command line of each sub-command that runs networks (nothing need exist:
    the device is checked first)."""
    return {
        "train": ["train", "--config", str(tmp / "c.yaml"), "--data", str(tmp),
                  "--out", str(tmp / "run")],
        "evaluate": ["evaluate", "--method", "standard", "--runs", str(tmp / "run"),
                     "--data", str(tmp), "--out", str(tmp / "eval")],
        "benchmark": ["benchmark", "--config", str(tmp / "b.yaml"), "--out", str(tmp / "bench")],
        "runtime": list(TINY_RUNTIME),
    }[command]


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ualpr") and err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("command, default", [
    ("train", None), ("evaluate", "auto"), ("benchmark", None), ("runtime", "auto")])
def test_every_command_takes_the_one_device_option(command: str, default: str | None,
                                                   tmp_path: Path) -> None:
    parser = build_parser()
    assert parser.parse_args(_argv(command, tmp_path)).device == default  # None: the config's
    for spec in ("cpu", "auto", "cuda", "cuda:1"):
        assert parser.parse_args([*_argv(command, tmp_path), "--device", spec]).device == spec


@pytest.mark.parametrize("command", ["train", "evaluate", "benchmark", "runtime"])
def test_a_misspelt_device_is_refused_by_argparse(command: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_error(capsys, [*_argv(command, tmp_path), "--device", "bogus"])
    assert "--device" in err and "use auto, cpu, cuda or cuda:N" in err


@pytest.mark.skipif(CUDA, reason="this machine has a CUDA device")
@pytest.mark.parametrize("command", ["train", "evaluate", "benchmark", "runtime"])
@pytest.mark.parametrize("spec", ["cuda", "cuda:0"])
def test_cuda_without_a_gpu_is_one_line_before_any_work(command: str, spec: str,
                                                        tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_error(capsys, [*_argv(command, tmp_path), "--device", spec])
    assert f"device {spec!r} asked for, but no CUDA device is available" in err
    assert list(tmp_path.iterdir()) == []  # no output folder was made


def test_runtime_defaults_time_50_queries_in_5_rounds() -> None:
    args = build_parser().parse_args(["runtime"])
    assert (args.queries, args.rounds, args.device) == (50, 5, "auto")


def _tiny_runtime(device: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    out = tmp_path / "timing" / "runtime.json"
    assert main([*TINY_RUNTIME, "--device", device, "-o", str(out.parent)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "median and interquartile range of 2 x 2 queries" in lines[0]
    assert "IQR (p25-p75)" in lines[1]
    doc = json.loads(out.read_text())
    (row,) = doc["rows"]
    assert row["samples"] == 4
    assert 0 < row["ms_per_query_p25"] <= row["ms_per_query"] <= row["ms_per_query_p75"]
    assert row["device"] == doc["device"]
    return doc


def test_runtime_times_on_the_cpu(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _tiny_runtime("cpu", tmp_path, capsys)["device"] == "cpu"


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_runtime_times_on_cuda(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _tiny_runtime("cuda", tmp_path, capsys)["device"] == "cuda:0"
