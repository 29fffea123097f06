"""The registry finds every method by name; configs are validated, typos fail early."""

from __future__ import annotations

from pathlib import Path

import pytest

from ualpr.errors import ConfigError
from ualpr.methods import Method, load_method_config, method_class, method_names
from ualpr.methods.base import parse_options

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "methods"


def test_the_five_methods_are_registered() -> None:
    assert {"standard", "ppe", "stun", "dropout", "ensemble"} <= set(method_names())
    for name in method_names():
        cls = method_class(name)
        assert issubclass(cls, Method) and cls.name == name


def test_every_method_has_a_config_and_every_config_parses() -> None:
    files = sorted(CONFIGS.glob("*.yaml"))
    shipped = {n for n in method_names() if method_class(n).__module__.startswith("ualpr.")}
    assert {f.stem for f in files} == shipped  # (a test may have registered one of its own)
    for f in files:
        config = load_method_config(f)
        assert config.name == f.stem
        parse_options(config.cls.Options, config.options, str(f))
        parse_options(config.cls.TrainOptions, config.train, str(f))


def test_paper_settings_in_the_configs() -> None:
    assert load_method_config(CONFIGS / "ppe.yaml").train["lr"] == 0.01
    stun = load_method_config(CONFIGS / "stun.yaml").train
    assert (stun["lr"], stun["epochs"]) == (1e-5, 60)
    assert load_method_config(CONFIGS / "dropout.yaml").train["p"] == 0.5
    assert load_method_config(CONFIGS / "dropout.yaml").options["passes"] == 5
    assert load_method_config(CONFIGS / "ensemble.yaml").train["members"] == 5


def test_a_bare_name_means_the_defaults() -> None:
    config = load_method_config("ensemble")
    assert config.options == {} and config.train == {}


def test_unknown_names_and_options_are_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown method 'bayes'"):
        load_method_config("bayes")
    bad = tmp_path / "m.yaml"
    bad.write_text("method: dropout\noptions: {pases: 5}\n")
    with pytest.raises(ConfigError, match="pases"):
        load_method_config(bad)
    bad.write_text("method: ensemble\noptions: {uncertainty: entropy}\n")
    with pytest.raises(ConfigError, match="uncertainty"):
        load_method_config(bad)
    bad.write_text("method: ppe\ntrian: {lr: 1}\n")
    with pytest.raises(ConfigError, match="trian"):
        load_method_config(bad)
