"""A run stopped mid-stage and resumed ends bit-identical to an uninterrupted run of the same seed."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import train
from moss_core.recipe.schema import RecipeError

OV = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "checkpoint_every=3",
      "stage1.steps=4", "stage2.steps=5", "modality_dropout=0.3", "stage1.warmup=2", "stage2.warmup=2"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("syn"), modalities=("torque", "tactile"), episodes=3, length=16)


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    return train("sim_pi0_small", data, tmp_path_factory.mktemp("ref") / "run", OV)


@pytest.mark.parametrize("stops", [[2], [6], [4, 7]], ids=["mid-stage1", "mid-stage2", "stage-end-then-mid-stage2"])
def test_resume_is_bit_identical(data, reference, tmp_path, stops):
    run = tmp_path / "run"
    train("sim_pi0_small", data, run, OV, max_steps=stops[0])
    assert not (run / "final").exists()
    for k in stops[1:] + [None]:
        train(None, None, run, resume=True, max_steps=k)
    ref = load_file(str(reference / "final" / "model.safetensors"))
    got = load_file(str(run / "final" / "model.safetensors"))
    assert ref.keys() == got.keys()
    assert all(torch.equal(ref[k], got[k]) for k in ref)
    # metrics of the resumed run are the uninterrupted run's, step for step (no duplicates)
    strip = lambda p: [{k: v for k, v in json.loads(x).items() if k not in ("time", "steps_per_s")}  # noqa: E731
                       for x in (p / "metrics.jsonl").read_text().splitlines()]
    assert strip(run) == strip(reference)


def test_a_finished_run_extended_by_resume_moves_its_final(data, tmp_path):
    """Resuming a finished run with more steps (stopped once in between) trains on from the
    step checkpoints and replaces final/; it never reloads the stale final/."""
    run = tmp_path / "run"
    train("sim_pi0_small", data, run, OV)
    short = load_file(str(run / "final" / "model.safetensors"))
    train(None, None, run, ["stage2.steps=8"], resume=True, max_steps=11)  # interrupted extension
    train(None, None, run, ["stage2.steps=8"], resume=True)
    final = load_file(str(run / "final" / "model.safetensors"))
    last = sorted((run / "checkpoints").glob("step-*"))[-1]
    assert last.name == "step-000012"
    assert all(torch.equal(final[k], v) for k, v in load_file(str(last / "model.safetensors")).items())
    assert any(not torch.equal(final[k], short[k]) for k in short)


def test_resume_needs_a_run(tmp_path):
    with pytest.raises(RecipeError, match="holds no run"):
        train(None, None, tmp_path, resume=True)
