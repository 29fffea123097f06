"""The benchmark's console: step k of N with an estimate, a log file of what it showed, and the
headline numbers at the end."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from ualpr.benchmark.console import headline, logged_console
from ualpr.benchmark.steps import StepStore


def test_steps_say_which_of_how_many_and_estimate_the_rest(tmp_path: Path) -> None:
    lines: list[str] = []
    store = StepStore(tmp_path, total=3)
    store.run("a", {"x": 1}, lambda: None, lines.append)
    store.run("b", {"x": 2}, lambda: None, lines.append)
    again = StepStore(tmp_path, total=3)
    again.run("a", {"x": 1}, lambda: None, lines.append)  # done: skipped, still counted
    assert lines[0].startswith("[run]  a (step 1 of 3, ") and "left" not in lines[0]
    assert lines[1].startswith("[run]  b (step 2 of 3, ")
    assert lines[2].startswith("[skip] a (done, ") and "(step 1 of 3, " in lines[2]


def test_the_time_left_comes_from_the_kinds_of_steps_left(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 29: a demo-like run said 78 min at step 2 (one minute of world generation times
    the steps left) for a 19-min run. Each kind of step is now timed by its own units (a
    training by its network-epochs), a kind not run yet at the demo's ratios, and the estimate
    says it is rough until a step of every kind left has run."""
    from ualpr.benchmark import steps

    now = [0.0]
    monkeypatch.setattr(steps.time, "perf_counter", lambda: now[0])

    def taking(seconds: float):
        def fn() -> None:
            now[0] += seconds
        return fn

    lines: list[str] = []
    plan = {"generate": 1.0, "train": 180.0, "eval": 40.0}
    store = StepStore(tmp_path, total=5, plan=plan)
    store.run("generate", {}, taking(60.0), lines.append)
    store.run("train/t/standard", {}, taking(16 * 3.0), lines.append, weight=16.0)
    store.run("eval/t/standard", {}, taking(2.0), lines.append, weight=1.0)
    store.run("train/t/ensemble", {}, taking(64 * 3.0), lines.append, weight=64.0)
    store.run("eval/t/ensemble", {}, taking(10.0), lines.append, weight=5.0)
    assert "left" not in lines[0]
    # at step 2 only generation has run, as long as the demo's (58 s): the demo's rates
    s = steps.PRIOR_SECONDS
    demo_like = (180 * s["train"] + 40 * s["eval"]) * 60.0 / s["generate"]
    assert f"about {demo_like / 60:.1f} min left (rough: no train or eval step" in lines[1]
    assert "(rough: no eval step has run yet)" in lines[2]
    # trainings at their 3 s per network-epoch, evaluations at their 2 s per network
    left = (180 - 16) * 3.0 + (40 - 1) * 2.0
    assert f"about {left / 60:.1f} min left)" in lines[3] and "rough" not in lines[3]


def test_the_log_keeps_what_the_console_showed(tmp_path: Path, capsys) -> None:
    log = tmp_path / "out" / "benchmark.log"
    with logged_console(log):  # refused before any work: no folder, no log
        print("bad config")
    assert not log.parent.exists()
    with logged_console(log):
        print("[run]  train/x")  # before the run made its folder: kept
        log.parent.mkdir()
        sys.stderr.write("epoch 1/2:  50%\repoch 1/2: 100%\n")
        sys.stderr.write("unfinished\rlast state")
    with logged_console(log):  # a resumed run appends
        print("report: r.md")
    assert log.read_text().splitlines() == ["[run]  train/x", "epoch 1/2: 100%", "last state",
                                            "report: r.md"]
    shown = capsys.readouterr()
    assert "[run]  train/x" in shown.out and "epoch 1/2:  50%\r" in shown.err


def test_headline_lists_every_method_over_all_and_novel_sets() -> None:
    doc = {"averages": {"town": {
        "standard": {"all": {"recall@1": 50.0, "auroc": 70.25, "auer": 30.0},
                     "novel": {"recall@1": 40.0, "auroc": 65.0, "auer": None}},
        "ensemble": {"all": {"recall@1": 55.0, "auroc": 72.0, "auer": 25.0}, "novel": {}},
    }}}
    lines = headline(doc).splitlines()
    assert lines[0].startswith("trained on town")
    assert lines[2].split() == ["Standard", "50.0", "(40.0)", "70.2", "(65.0)", "30.0", "(–)"]
    assert lines[3].split()[:3] == ["Ensemble", "55.0", "(–)"]  # the display names


def test_tensorboard_asked_for_without_it_installed_is_an_error(tmp_path: Path,
                                                                monkeypatch) -> None:
    import importlib.util

    from ualpr.errors import ConfigError
    from ualpr.training import trainer

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "tensorboard" else real(name, *a))
    assert trainer._tensorboard(tmp_path, False) is None
    with pytest.raises(ConfigError, match="tensorboard: true"):
        trainer._tensorboard(tmp_path, True)
