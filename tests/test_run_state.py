"""A run folder is data, never code: run state in safetensors + JSON, every read checked.

Covers: a crafted legacy ``train_state.pt`` cannot execute anything; legacy run folders still
resume exactly; damaged checkpoints are refused by name or skipped for the previous one;
diverging training stops with the last good checkpoint kept; resume refuses changes to the
run's model, recipe or data; old checkpoints are pruned.
"""

from __future__ import annotations

import os

import pytest
import torch
from safetensors.torch import load_file, save_file

from moss_core.data.synthetic import write_synthetic
from moss_core.io import CheckpointError
from moss_core.recipe import checkpoint as ckpt
from moss_core.recipe import train
from moss_core.recipe.runner import TrainingDiverged
from moss_core.recipe.schema import RecipeError

OV = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "checkpoint_every=3",
      "stage1.steps=3", "stage2.steps=3", "stage1.warmup=1", "stage2.warmup=1", "checkpoint_keep=3", "modalities=torque"]
RECIPE = "sim_pi0_small"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("syn"), modalities=("torque",), episodes=2, length=12)


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    return load_file(str(train(RECIPE, data, tmp_path_factory.mktemp("ref") / "run", OV) / "final" / "model.safetensors"))


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def final_of(run):
    return load_file(str(run / "final" / "model.safetensors"))


class _RunsShell:
    """Unpickling this calls os.system (what a crafted run folder would do)."""

    def __init__(self, cmd: str):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def _as_legacy(ck, state) -> None:
    for name in (ckpt.STATE_JSON, ckpt.STATE_TENSORS):
        (ck / name).unlink()
    torch.save(state, ck / ckpt.LEGACY_STATE)


def test_checkpoints_hold_no_pickle(data, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=3)
    ck = ckpt.latest_checkpoint(run)
    assert sorted(p.name for p in ck.iterdir()) == sorted(
        [ckpt.WEIGHTS, ckpt.CONFIG, ckpt.STATE_JSON, ckpt.STATE_TENSORS])
    assert not list(run.rglob("*.pt"))


def test_crafted_train_state_pt_cannot_run_code(data, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=3)
    marker = tmp_path / "pwned"
    _as_legacy(ckpt.latest_checkpoint(run), {"step": 3, "stage": "stage1", "x": _RunsShell(f"touch {marker}")})
    with pytest.raises(CheckpointError, match=r"train_state\.pt"):
        train(None, None, run, resume=True)
    assert not marker.exists(), "the pickle in train_state.pt was executed"


def test_legacy_train_state_pt_still_resumes_exactly(data, reference, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=3)
    ck = ckpt.latest_checkpoint(run)
    _as_legacy(ck, ckpt.read_train_state(ck))
    train(None, None, run, resume=True)
    assert same(final_of(run), reference)


def test_truncated_latest_checkpoint_falls_back_to_the_previous(data, reference, tmp_path, capsys):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=6)
    (run / "final").exists() and __import__("shutil").rmtree(run / "final")
    latest = ckpt.latest_checkpoint(run)
    w = latest / ckpt.WEIGHTS
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])
    train(None, None, run, resume=True)
    err = capsys.readouterr().err
    assert latest.name in err and "step-000003" in err
    assert same(final_of(run), reference)


def test_same_length_corruption_and_nan_weights_are_refused_by_name(data, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=3)
    ck = ckpt.latest_checkpoint(run)
    w = ck / ckpt.WEIGHTS
    raw = bytearray(w.read_bytes())
    raw[-64:] = b"\xff" * 64  # same length, the last tensor's bytes become NaN
    w.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="model.safetensors"):
        ckpt.read_checkpoint(ck)
    # without the recorded digest (a model folder from elsewhere), the NaN itself is refused
    cfg = ckpt.read_config(ck)
    cfg.pop(ckpt.DIGEST_KEY)
    (ck / ckpt.CONFIG).write_text(__import__("json").dumps(cfg))
    with pytest.raises(CheckpointError, match="NaN/inf"):
        ckpt.read_checkpoint(ck)
    from moss_core.policy import MossPolicy

    with pytest.raises(CheckpointError, match="NaN/inf"):
        MossPolicy.from_checkpoint(ck)


def test_diverging_training_stops_naming_the_step_and_keeps_good_checkpoints(data, tmp_path):
    run = tmp_path / "run"
    ov = OV + ["stage1.steps=40", "stage1.lr=1e6", "optimizer.grad_clip=0", "checkpoint_every=1", "stage1.warmup=0"]
    with pytest.raises(TrainingDiverged, match=r"diverged at step \d+") as info:
        train(RECIPE, data, run, ov)
    assert not (run / "final").exists()
    for _, ck in ckpt.list_checkpoints(run):
        ckpt.read_checkpoint(ck)  # every kept checkpoint is finite
    latest = ckpt.latest_checkpoint(run)
    assert latest is None or str(latest) in str(info.value)


def test_resume_refuses_other_data_recipe_or_model(data, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV, max_steps=3)
    other = write_synthetic(tmp_path / "other", modalities=("torque",), episodes=2, length=12, seed=1)
    with pytest.raises(RecipeError, match="trained on --data"):
        train(None, other, run, resume=True)
    with pytest.raises(RecipeError, match="not 'sim_gr00t_small'"):
        train("sim_gr00t_small", None, run, resume=True)
    with pytest.raises(RecipeError, match="'modalities'"):
        train(None, None, run, ["modalities=tactile"], resume=True)
    with pytest.raises(RecipeError, match="'stage2.lr'"):
        train(None, None, run, ["stage2.lr=0.5"], resume=True)
    train(RECIPE, data, run, ["stage2.steps=4"], resume=True)  # same recipe and data, steps extended
    assert ckpt.latest_checkpoint(run).name == "step-000007"


def test_a_finished_run_says_it_is_complete(data, tmp_path, capsys):
    run = train(RECIPE, data, tmp_path / "run", OV)
    before = final_of(run)
    train(None, None, run, resume=True, progress=True)
    assert "already complete (6 of 6 steps)" in capsys.readouterr().out
    assert same(final_of(run), before)


def test_old_checkpoints_are_pruned(data, tmp_path):
    run = train(RECIPE, data, tmp_path / "run", OV + ["checkpoint_every=1", "checkpoint_keep=2"])
    assert [p.name for _, p in ckpt.list_checkpoints(run)] == ["step-000005", "step-000006"]
    with pytest.raises(RecipeError, match="checkpoint_keep"):
        train(RECIPE, data, tmp_path / "bad", OV + ["checkpoint_keep=0"])


def test_run_state_round_trips_without_pickle(tmp_path):
    opt_state = {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.randn(4)}},
                 "param_groups": [{"lr": 0.1, "betas": (0.9, 0.95), "params": [0], "foreach": None}]}
    state = {"step": 3, "stage": "stage1", "optimizer": opt_state, "torch_rng": torch.get_rng_state()}
    ck = ckpt.write_checkpoint(tmp_path, "step-000003", {"w": torch.ones(2)}, {"model": {}}, state)
    back = ckpt.read_train_state(ck)
    assert back["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.95)
    assert torch.equal(back["optimizer"]["state"][0]["exp_avg"], opt_state["state"][0]["exp_avg"])
    assert torch.equal(back["torch_rng"], state["torch_rng"])
    save_file({"x": torch.zeros(1)}, str(ck / ckpt.STATE_TENSORS))  # a tensor the JSON refers to is gone
    with pytest.raises(CheckpointError, match="missing"):
        ckpt.read_train_state(ck)


def test_a_full_disk_while_checkpointing_names_the_checkpoint(tmp_path, monkeypatch):
    from safetensors import SafetensorError

    def full(*a, **k):
        raise SafetensorError("Error while serializing: IoError(No space left on device (os error 28))")

    monkeypatch.setattr(ckpt, "save_file", full)
    with pytest.raises(CheckpointError, match=r"cannot write .*step-000001/model.safetensors: .*No space left"):
        ckpt.write_checkpoint(tmp_path, "step-000001", {"w": torch.ones(2)}, {"model": {}}, None)
    assert not (tmp_path / "checkpoints" / "step-000001").exists()
