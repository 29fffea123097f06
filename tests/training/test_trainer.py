"""The training loop: determinism, resume equality, run-folder outputs, loading, the CLI."""

from __future__ import annotations

import csv
import json

import pytest
import torch
import yaml

from ualpr.cli import main
from ualpr.data.recipe import read_recipe
from ualpr.errors import ConfigError, DataFormatError
from ualpr.training import load_trained_model, parse_config, train
from ualpr.training.checkpoints import list_checkpoints, load_checkpoint, load_state

TINY = {"seed": 7, "device": "cpu", "data": {"training_set": "tiny"},
        "model": {"name": "pointnetvlad", "kwargs": {
            "feature_size": 16, "clusters": 4, "output_dim": 8,
            "input_transform": False, "feature_transform": False, "dropout": 0.1}},
        "train": {"epochs": 2, "batch_size": 8, "batch_size_limit": 16, "lr": 1e-3,
                  "weight_decay": 1e-4, "milestones": [1], "gamma": 0.5},
        "keep_checkpoints": None, "tensorboard": False}


class _Killed(Exception):
    pass


def _weights(path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path))


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_same_seed_same_weights_other_seed_differs(tiny_world, tmp_path) -> None:
    cfg = parse_config(TINY)
    a = train(cfg, tiny_world.root, tmp_path / "a", progress=False)
    b = train(cfg, tiny_world.root, tmp_path / "b", progress=False)
    _assert_same(_weights(a), _weights(b))
    c = train(cfg.model_copy(update={"seed": 8}), tiny_world.root, tmp_path / "c", progress=False)
    assert not torch.equal(_weights(a)["netvlad.hidden1_weights"],
                           _weights(c)["netvlad.hidden1_weights"])


def test_resume_after_a_kill_reaches_the_same_weights(tiny_world, tmp_path) -> None:
    cfg = parse_config(TINY)
    full = train(cfg, tiny_world.root, tmp_path / "full", progress=False)

    def kill_after_first(epoch: int, stats: dict) -> None:
        if epoch == 1:
            raise _Killed

    with pytest.raises(_Killed):
        train(cfg, tiny_world.root, tmp_path / "cut", progress=False, on_epoch_end=kill_after_first)
    assert [e for e, _ in list_checkpoints(tmp_path / "cut")] == [1]
    assert not (tmp_path / "cut" / "model.safetensors").exists()
    with pytest.raises(ConfigError, match="--resume"):
        train(cfg, tiny_world.root, tmp_path / "cut", progress=False)
    resumed = train(cfg, tiny_world.root, tmp_path / "cut", resume=True, progress=False)
    _assert_same(_weights(full), _weights(resumed))
    s_full = load_state(tmp_path / "full" / "checkpoints" / "epoch_002")
    s_cut = load_state(tmp_path / "cut" / "checkpoints" / "epoch_002")
    assert s_full["objective"]["sampler"] == s_cut["objective"]["sampler"]
    for a, b in zip(s_full["optimizer"]["state"].values(), s_cut["optimizer"]["state"].values()):
        assert torch.equal(a["exp_avg"], b["exp_avg"])
    assert s_full["scheduler"] == s_cut["scheduler"] and s_full["history"][0]["epoch"] == 1
    with open(tmp_path / "cut" / "metrics.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [1, 2]
    sessions = json.loads((tmp_path / "cut" / "environment.json").read_text())
    assert [s["start_epoch"] for s in sessions] == [0, 1]  # the start and the resume
    assert sessions[1]["torch_threads"] == torch.get_num_threads()


def test_resume_refuses_a_changed_config(tiny_world, tmp_path) -> None:
    cfg = parse_config(TINY)
    train(cfg.model_copy(update={"train": cfg.train.model_copy(update={"epochs": 1})}),
          tiny_world.root, tmp_path / "run", progress=False)
    with pytest.raises(ConfigError, match="differs.*train"):
        train(cfg, tiny_world.root, tmp_path / "run", resume=True, progress=False)


def test_run_folder_outputs_and_load_trained_model(tiny_world, tmp_path) -> None:
    cfg = parse_config({**TINY, "keep_checkpoints": 1})
    train(cfg, tiny_world.root, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    assert [e for e, _ in list_checkpoints(run)] == [2]  # older epochs pruned
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["seed"] == 7 and saved["model"]["name"] == "pointnetvlad"
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert {"loss", "non_zero_rate", "mean_pos_dist", "mean_neg_dist", "batch_size", "lr"} <= set(
        rows[0])
    assert float(rows[1]["lr"]) == pytest.approx(0.5e-3)  # MultiStep milestone at epoch 1
    model = load_trained_model(run)
    assert not model.training
    clouds = torch.rand(3, 128, 3)
    assert model(clouds).shape == (3, 8)
    _assert_same(model.state_dict(), _weights(run / "model.safetensors"))
    from_ckpt = load_trained_model(run, checkpoint=run / "checkpoints" / "epoch_002")
    _assert_same(from_ckpt.state_dict(), model.state_dict())
    # the input recipe travels with the weights; these hand-made pickles do not say it
    recipe = read_recipe(run)
    assert recipe is not None and not recipe.known and "tiny" in recipe.source
    # nothing in a checkpoint is pickled: safetensors and JSON
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "epoch_002.json", "epoch_002.safetensors"]


def test_checkpoints_refuse_pickled_objects(tmp_path) -> None:
    import fractions

    bad = tmp_path / "bad.pt"
    torch.save({"model": fractions.Fraction(1, 3)}, bad)  # any non-tensor object
    with pytest.raises(DataFormatError, match="weights-only"):
        load_checkpoint(bad)


def test_batch_expansion_is_recorded(tiny_world, tmp_path) -> None:
    # Threshold 1.0: every epoch is "below threshold", so the batch grows 8 -> 11 -> 15 (limit 16).
    cfg = parse_config({**TINY, "train": {**TINY["train"], "batch_expansion_threshold": 1.0}})
    train(cfg, tiny_world.root, tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        sizes = [int(r["batch_size"]) for r in csv.DictReader(f)]
    assert sizes == [8, 11]  # the size each epoch trained with


def test_cli_trains_and_reports_bad_config_on_one_line(tiny_world, tmp_path, capsys) -> None:
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(yaml.safe_dump({**TINY, "train": {**TINY["train"], "epochs": 1}}))
    rc = main(["train", "--config", str(cfg_path), "--data", str(tiny_world.root),
               "--out", str(tmp_path / "run"), "--seed", "3", "--no-progress"])
    assert rc == 0 and (tmp_path / "run" / "model.safetensors").is_file()
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["seed"] == 3
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**TINY, "train": {**TINY["train"], "lrr": 1}}))
    capsys.readouterr()
    rc = main(["train", "--config", str(bad), "--data", str(tiny_world.root),
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "train.lrr" in err and str(bad) in err
    rc = main(["train", "--config", str(cfg_path), "--data", str(tmp_path / "nowhere"),
               "--out", str(tmp_path / "y")])
    assert rc == 2


def test_minkloc3d_trains_through_the_same_loop(tiny_world, tmp_path) -> None:
    cfg = parse_config({**TINY, "train": {**TINY["train"], "epochs": 1},
                        "model": {"name": "minkloc3d", "kwargs": {
                            "quantization_step": 0.05, "planes": [8, 16, 16],
                            "output_dim": 16, "dropout": 0.1}}})
    train(cfg, tiny_world.root, tmp_path / "run", progress=False)
    model = load_trained_model(tmp_path / "run")
    assert model(torch.rand(2, 128, 3) * 2 - 1).shape == (2, 16)


def test_runs_of_an_earlier_ualpr_still_evaluate_but_do_not_resume(tiny_world, tmp_path) -> None:
    """A run folder of the `.pt` format (model.pt, epoch_NNN.pt) loads for evaluation; resuming
    it is one line that says why."""
    cfg = parse_config({**TINY, "train": {**TINY["train"], "epochs": 1}})
    train(cfg, tiny_world.root, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    weights = _weights(run / "model.safetensors")
    (run / "model.safetensors").unlink()
    for f in (run / "checkpoints").iterdir():
        f.unlink()
    torch.save(weights, run / "model.pt")
    torch.save({"model": weights, "epoch": 1}, run / "checkpoints" / "epoch_001.pt")
    _assert_same(load_trained_model(run).state_dict(), weights)
    with pytest.raises(ConfigError, match="earlier ualpr"):
        train(cfg, tiny_world.root, run, resume=True, progress=False)


def test_the_state_codec_round_trips_optimiser_and_scheduler_states() -> None:
    from collections import Counter

    from ualpr.training.checkpoints import decode_state, encode_state

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [2, 5], 0.5)
    net(torch.ones(4, 3)).sum().backward()
    opt.step()
    sched.step()
    state = {"opt": opt.state_dict(), "sched": sched.state_dict(), "odd": (1, float("nan")),
             "c": Counter({3: 2})}
    tensors, skeleton = encode_state(state)
    import json

    back = decode_state(json.loads(json.dumps(skeleton)), tensors, "t")
    assert back["sched"] == sched.state_dict() and back["c"] == Counter({3: 2})
    assert back["odd"][0] == 1 and back["odd"][1] != back["odd"][1]
    assert torch.equal(back["opt"]["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    assert back["opt"]["param_groups"] == opt.state_dict()["param_groups"]
