"""One vocabulary across the sub-commands (issue 19): every `--help` shows the defaults and ends
with examples, `-q/--quiet` wherever there is a progress bar (`--no-progress` kept as a hidden
alias), shipped configs by name from any folder, and `ualpr benchmark --set / --data-root`.
Nothing here trains or generates: configs are parsed and loaded only."""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from ualpr.benchmark.config import load_benchmark_config
from ualpr.cli import build_parser, main
from ualpr.cli.benchmark import overrides_of
from ualpr.configfile import SHIPPED_CONFIGS, shipped_config, shipped_names

REPO = Path(__file__).resolve().parents[2]


def _commands(parser: argparse.ArgumentParser, prefix: str = "ualpr"
              ) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """(name, parser) of every sub-command, nested ones (`ualpr map build`) too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix} {name}", sub
                yield from _commands(sub, f"{prefix} {name}")


COMMANDS = list(_commands(build_parser()))


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ualpr") and err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


def test_the_walk_finds_every_command() -> None:
    names = {name for name, _ in COMMANDS}
    assert {"ualpr benchmark", "ualpr generate", "ualpr train", "ualpr map build",
            "ualpr loop-closure", "ualpr localize", "ualpr calibrate"} <= names


@pytest.mark.parametrize("name, parser", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_every_help_shows_defaults_and_ends_with_examples(name: str,
                                                          parser: argparse.ArgumentParser
                                                          ) -> None:
    text = parser.format_help()
    assert "example" in text, name
    tail = text.rstrip().rsplit("\n\n", 1)[-1]
    assert tail.startswith("examples:") and "ualpr" in tail, name  # the examples come last
    defaulted = [a for a in parser._actions if a.option_strings and a.nargs != 0
                 and a.default is not None and a.default is not argparse.SUPPRESS]
    formatter = parser._get_formatter()
    for action in defaulted:  # the help of every option with a default says it
        assert "default" in formatter._expand_help(action), (name, action.dest)
    # all but `ualpr map` (it only lists its actions) and `ualpr combine` (its options are
    # required) have such options
    assert ("default" in text) == (name not in ("ualpr map", "ualpr combine")), name
    assert "--no-progress" not in text  # the old spelling works but is not advertised


@pytest.mark.parametrize("name, parser", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_one_spelling_of_the_shared_options_and_of_defaults(name: str,
                                                             parser: argparse.ArgumentParser
                                                             ) -> None:
    """Issue 29: `-o/-i/-q` wherever the option exists (`-o` was in four commands, `-q` missing
    from runtime, calibrate and combine), `--format` for raw recordings, and one way of printing
    a default, `(default: X)`."""
    options = {o: a for a in parser._actions for o in a.option_strings}
    pairs = [("--out", "-o"), ("--input", "-i"), ("--quiet", "-q")]
    for long, short in pairs:
        if long in options:
            assert options.get(short) is options[long], (name, long)
    if name not in ("ualpr", "ualpr map"):
        assert "-q" in options, name
    if "--input" in options and name != "ualpr evaluate":
        assert "--format" in options, name
    text = " ".join(parser.format_help().split())
    assert not re.search(r"\(default [^:]", text), (name, re.findall(r"\(default [^)]*", text))


def test_an_option_with_a_default_shows_it() -> None:
    helps = {name: parser.format_help() for name, parser in COMMANDS}
    assert "(default: demo)" in helps["ualpr benchmark"]
    assert "(default: 2)" in " ".join(helps["ualpr generate"].split())  # --workers
    assert "(default: 0.99)" in " ".join(helps["ualpr calibrate"].split())  # --target


@pytest.mark.parametrize("argv", [
    ["generate", "--config", "demo", "--out", "o"],
    ["train", "--data", "d", "--out", "r"],
    ["prepare", "kitti", "--input", "i", "--out", "o"],
    ["benchmark", "--out", "o"],
    ["map", "build", "--method", "standard", "--runs", "r", "--input", "i", "--format", "kitti",
     "--out", "m"],
    ["loop-closure", "--method", "standard", "--runs", "r", "--input", "i", "--format", "kitti",
     "--out", "o"],
    ["localize", "--map", "m", "--input", "i", "--format", "kitti", "--out", "o"],
])
def test_quiet_everywhere_there_is_a_progress_bar(argv: list[str]) -> None:
    parser = build_parser()
    assert parser.parse_args(argv).quiet is False
    for flag in ("-q", "--quiet", "--no-progress"):  # --no-progress: the deprecated alias
        assert parser.parse_args([*argv, flag]).quiet is True


def test_shipped_configs_live_in_the_package_and_the_repository_links_to_them() -> None:
    assert (REPO / "configs").resolve() == SHIPPED_CONFIGS
    assert shipped_names("benchmark") == ["demo", "generalist", "heldout", "hku", "paper",
                                          "smoke"]
    assert {"minkloc3d", "minkloc3d_smoke"} <= set(shipped_names("train"))
    assert shipped_names("worlds") == ["demo", "generalist", "smoke"]


def test_every_shipped_benchmark_config_includes_only_shipped_files() -> None:
    """What a named config names must travel with it in the package (a wheel has nothing else)."""
    for name in ("demo", "smoke", "generalist", "hku"):
        cfg = load_benchmark_config(shipped_config(name, "benchmark"))
        named = [cfg.network, cfg.data.worlds]
        named += [e.config for e in cfg.methods.values() if e.config]
        named += list(cfg.architectures.networks.values()) if cfg.architectures else []
        for value in named:
            if value is not None:
                assert cfg.path(value).is_relative_to(SHIPPED_CONFIGS), (name, value)


def test_a_path_is_a_path_and_a_bare_name_is_a_shipped_config() -> None:
    assert shipped_config("my/demo", "benchmark") == Path("my/demo")
    assert shipped_config("demo.yaml", "benchmark") == Path("demo.yaml")  # in this folder
    assert shipped_config("smoke", "benchmark") == SHIPPED_CONFIGS / "benchmark" / "smoke.yaml"


@pytest.mark.parametrize("name", ["demo", "smoke"])
def test_benchmark_config_by_name_from_another_folder(name: str, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["benchmark", "--config", name, "--out", "o"])
    cfg = load_benchmark_config(args.config, overrides_of(args))
    assert cfg.name == name
    assert cfg.path(cfg.network).is_file() and cfg.path(cfg.data.worlds).is_file()


def test_the_default_benchmark_config_is_demo(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["benchmark", "--out", "o"])
    assert load_benchmark_config(args.config).name == "demo"


def test_train_and_generate_configs_by_name(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from ualpr.data.synthetic.config import load_config as load_worlds
    from ualpr.training.config import load_config as load_train

    monkeypatch.chdir(tmp_path)
    parser = build_parser()
    train = parser.parse_args(["train", "--config", "minkloc3d_smoke", "--data", "d",
                               "--out", "r"])
    assert load_train(train.config).model.name == "minkloc3d"
    worlds = parser.parse_args(["generate", "--config", "smoke", "--out", "o"])
    assert load_worlds(worlds.config).environments


def test_an_unknown_config_name_lists_the_shipped_ones(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_error(capsys, ["benchmark", "--config", "demos", "--out", str(tmp_path)])
    assert "--config" in err and "'demos'" in err
    assert "demo, generalist, heldout, hku, paper, smoke" in err
    err = _one_line_error(capsys, ["train", "--config", "minkloc", "--data", str(tmp_path),
                                   "--out", str(tmp_path / "r")])
    assert "minkloc3d_smoke" in err


def test_paper_with_data_root_loads_without_editing_a_file(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    (tmp_path / "lpr").mkdir()
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["benchmark", "--config", "paper", "--data-root", "lpr",
                                      "--out", "o"])
    cfg = load_benchmark_config(args.config, overrides_of(args))
    assert cfg.name == "paper" and cfg.data.worlds is None
    assert cfg.data.root == str(tmp_path / "lpr")  # relative to where the command runs


class _Stop(Exception):
    """Stops a benchmark right after it saved its config, before any work."""


def test_set_changes_the_saved_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ualpr.benchmark.runner import BenchmarkRunner

    def stop(self: BenchmarkRunner) -> None:
        raise _Stop

    monkeypatch.setattr(BenchmarkRunner, "generate", stop)  # the config is saved just before
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(_Stop):
        main(["benchmark", "--config", "smoke", "--out", str(out), "-q", "--device", "cpu",
              "--set", "runtime.queries=7", "--set", "seed=3",
              "--set", "methods.ppe.train.epochs=1", "--set", "intervals.level=0.9",
              "--set", "description=edited"])
    saved = yaml.safe_load((out / "benchmark_config.yaml").read_text())
    assert saved["runtime"] == {"enabled": True, "database": 200, "queries": 7, "rounds": 1}
    assert saved["seed"] == 3 and saved["methods"]["ppe"]["train"] == {"epochs": 1}
    assert saved["intervals"]["level"] == 0.9 and saved["description"] == "edited"
    assert saved["network"] == "../train/minkloc3d_smoke.yaml"  # the rest as in the file


@pytest.mark.parametrize("setting, culprit", [
    ("runtime.querys=5", "'runtime.querys'"),        # a typo in a nested key
    ("bogus=1", "'bogus'"),                          # a top-level key the config lacks
    ("runtime.queries=many", "runtime.queries"),     # a value of the wrong type
    ("seed.x=1", "'seed' is not a mapping"),
    ("base_dir=/x", "base_dir"),
    ("runtime.queries", "KEY=VALUE"),                # no '='
    ("=3", "KEY=VALUE"),
    ("a..b=1", "KEY=VALUE"),
    ("seed=[1", "not YAML"),
])
def test_a_bad_set_is_one_line_naming_it(setting: str, culprit: str, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_error(capsys, ["benchmark", "--config", "smoke", "--set", setting,
                                   "--out", str(tmp_path / "out")])
    assert culprit in err, err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_a_missing_data_root_is_one_line(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_error(capsys, ["benchmark", "--config", "paper", "--data-root",
                                   str(tmp_path / "none"), "--out", str(tmp_path / "out")])
    assert "data.root" in err and str(tmp_path / "none") in err
