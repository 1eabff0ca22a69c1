"""Held-out validation in the runner: the split is by episode and the same for every seed,
training never draws a held-out frame, the curve is recorded every K steps and at stage ends
and is the same after a resume, and the streams' action change against the bare expert is 0
at init with silent_start (gates 0) and > 0 on the paper-faithful path."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import train
from moss_core.recipe import validation as val_
from moss_core.recipe.distributed import DistContext
from moss_core.recipe.runner import batch_of_rows, make_batch, prepare
from moss_core.recipe.schema import RecipeError, load_recipe

TINY = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "checkpoint_every=100",
        "validation_episodes=0.34", "validation_frames=12"]
CTX = DistContext()  # one process on the CPU


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("syn"), modalities=("tactile", "torque"), episodes=6, length=16)


def curve(run):
    return [json.loads(x) for x in (run / val_.VALIDATION).read_text().splitlines()]


def test_split_is_by_episode_and_does_not_follow_the_training_seed(data):
    a = prepare(load_recipe("sim_gr00t_small", TINY + ["seed=0"]), data)
    b = prepare(load_recipe("sim_gr00t_small", TINY + ["seed=7"]), data)
    assert np.array_equal(a.validation_rows, b.validation_rows) and len(a.validation_rows)
    n = a.dataset.num_frames
    assert np.array_equal(np.sort(np.concatenate([a.train_rows, a.validation_rows])), np.arange(n))
    ep = a.dataset.episode_index
    held, trained = set(ep[a.validation_rows]), set(ep[a.train_rows])
    assert held and trained and not held & trained  # whole episodes, on one side only
    assert len(held) == round(0.34 * 6)
    # the training batches never draw a held-out frame
    drawn = []
    batch = a.windows.batch
    a.windows.batch = lambda t: drawn.append(np.asarray(t)) or batch(t)
    for step in range(40):
        make_batch(a, step, CTX)
    drawn = np.concatenate(drawn)
    assert not set(drawn) & set(a.validation_rows) and set(drawn) == set(a.train_rows)
    off = prepare(load_recipe("sim_gr00t_small", [t for t in TINY if not t.startswith("validation")]), data)
    assert len(off.train_rows) == n and not len(off.validation_rows)  # off: every frame trains, as before


@pytest.mark.slow  # three training runs, one resumed
def test_curve_every_k_steps_and_at_stage_ends_same_after_resume(data, tmp_path):
    args = TINY + ["validation_every=2", "stage1.steps=3", "stage2.steps=4"]
    run = train("sim_gr00t_small", data, tmp_path / "run", args)
    recs = curve(run)
    assert [(r["step"], r["stage"]) for r in recs] == [(0, "stage1"), (2, "stage1"), (3, "stage1"), (4, "stage2"),
                                                      (6, "stage2"), (7, "stage2")]
    assert all(np.isfinite(r["act"]) and np.isfinite(r["phy"]) and r["frames"] == 12 for r in recs)
    assert recs[-1]["phy"] < recs[0]["phy"]  # stage 1 learns future prediction
    assert recs[0]["action_change"] > 0 and recs[0]["read_gates"] is None  # paper-faithful
    stopped = train("sim_gr00t_small", data, tmp_path / "stopped", args, max_steps=5)
    assert [r["step"] for r in curve(stopped)] == [0, 2, 3, 4]
    train(None, None, stopped, resume=True)
    assert curve(stopped) == recs  # the same numbers as the uninterrupted run


def test_action_change_is_zero_at_a_silent_start_and_positive_on_the_paper_path(data, tmp_path):
    for expert in ("sim_gr00t_small", "sim_pi0_small"):
        silent = prepare(load_recipe(expert, TINY + ["silent_start=true"]), data)
        paper = prepare(load_recipe(expert, TINY), data)
        frames = val_.validation_frames(silent.validation_rows, 12)
        rec_s = val_.evaluate(silent, frames, lambda rows: batch_of_rows(silent, rows, CTX), 0.1)
        rec_p = val_.evaluate(paper, frames, lambda rows: batch_of_rows(paper, rows, CTX), 0.1)
        assert rec_s["action_change"] == 0.0, expert
        assert set(rec_s["read_gates"]) == {"tactile", "torque"}
        assert all(t == 0.0 for ts in rec_s["read_gates"].values() for t in ts) and rec_s["read_gates"]["torque"]
        assert rec_p["action_change"] > 0 and rec_p["read_gates"] is None, expert
        assert rec_s == val_.evaluate(silent, frames, lambda rows: batch_of_rows(silent, rows, CTX), 0.1)
    base = train("sim_gr00t_small", data, tmp_path / "base", TINY + ["variant=base", "stage2.steps=2",
                                                                      "validation_every=1"])
    assert [r["action_change"] for r in curve(base)] == [None] * 3 and all(r["phy"] == 0 for r in curve(base))


def test_validation_keys_are_checked():
    with pytest.raises(RecipeError, match="validation_every needs held-out episodes"):
        load_recipe("sim_gr00t_small", ["validation_every=10"])
    with pytest.raises(RecipeError, match=r"validation_episodes must be in \[0, 1\)"):
        load_recipe("sim_gr00t_small", ["validation_episodes=1.5"])
