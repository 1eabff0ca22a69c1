"""The budget rule (steps from validation loss), its use by the experiment, and the new
variant keys: properties of the rule on synthetic curves, one step count per expert for
every row, the refusal to train or evaluate without budget.json, and silent_start /
stream_width rows reaching the training runs."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from moss_plugins.sim.experiment import budget as budget_
from moss_plugins.sim.experiment.runner import (
    ExperimentError,
    _budget_config,
    finetune_overrides,
    load_experiment,
    pretrain_overrides,
    training_steps,
)

STEPS = list(range(0, 2001, 50))


def plateau(scale=1.0, rate=300.0, floor=1.0):
    return [scale * (floor + 9 * np.exp(-s / rate)) for s in STEPS]


def test_stop_step_is_where_the_smoothed_curve_stops_improving():
    w, x = 3, 0.02
    losses = plateau()
    step, more = budget_.stop_step(STEPS, losses, w, x)
    assert not more and 0 < step < STEPS[-1]
    s = budget_.smoothed(losses, w)
    i = STEPS.index(step)
    assert s[i + 1:].min() > (1 - x) * s[i]  # no later point is > x better
    for j in range(1, i):  # and every earlier point still had a > x improvement ahead
        assert s[j + 1:].min() <= (1 - x) * s[j]
    # scale-free (a relative threshold), later for a slower curve, earlier for a looser threshold
    assert budget_.stop_step(STEPS, plateau(scale=7.0), w, x) == (step, False)
    assert budget_.stop_step(STEPS, plateau(rate=600.0), w, x)[0] > step
    assert budget_.stop_step(STEPS, losses, w, 0.1)[0] < step


def test_a_plateau_before_a_fall_is_not_a_stop():
    """Flat for the first 6 evaluations (warmup, say), then falling by half: the stop is after the fall."""
    losses = [1.0 if s <= 250 else 0.5 + 0.5 * np.exp(-(s - 250) / 100) for s in STEPS]
    step, more = budget_.stop_step(STEPS, losses, 3, 0.02)
    assert not more and step > 250 and budget_.smoothed(losses, 3)[STEPS.index(step)] < 0.6


def test_stop_step_flags_a_curve_that_never_flattens_and_never_returns_zero():
    falling = [10.0 - 0.004 * s for s in STEPS]  # > 2 % better every window to the end
    assert budget_.stop_step(STEPS, falling, 3, 0.02) == (STEPS[-1], True)
    flat = [1.0] * len(STEPS)
    assert budget_.stop_step(STEPS, flat, 3, 0.02) == (STEPS[1], False)  # one interval, never 0 steps
    with pytest.raises(ValueError, match="as many steps as losses"):
        budget_.stop_step(STEPS, flat[:-1], 3, 0.02)


def test_overtake_is_where_moss_stays_below_the_base():
    base = (STEPS, [1.0] * len(STEPS))
    moss = (STEPS, [2.0 - 0.001 * s for s in STEPS])  # starts worse, crosses 1.0 at step 1000
    at = budget_.overtake_step(base, moss, 1)
    assert at == 1050
    assert budget_.overtake_step(base, (STEPS, [1.5] * len(STEPS)), 1) is None
    dip = (STEPS, [0.5 if s == 100 else 1.5 for s in STEPS])  # below once, not for good
    assert budget_.overtake_step(base, dip, 1) is None


def records(stages):
    """[(stage, key, steps, values)] -> validation records as the runner writes them: a stage
    after the first starts at the record that closed the stage before (its step 0)."""
    out, origin = [], 0
    for stage, key, steps, values in stages:
        if out:
            out[-1][key] = values[0]  # the closing record is the next stage's first point
        for s, v in zip(steps, values):
            if out and s == 0:
                continue
            out.append({"step": origin + s, "stage": stage, "act": 5.0, "phy": 0.0, key: v})
        origin += steps[-1]
    return out


def test_choose_gives_every_row_of_an_expert_the_largest_pilot_step():
    short, long_ = plateau(rate=100.0), plateau(rate=500.0)
    pilots = {"base": {"expert": "e", "variant": "base", "curve": records([("stage2", "act", STEPS, short)])},
              "moss": {"expert": "e", "variant": "moss",
                       "curve": records([("stage1", "phy", STEPS[:9], plateau(rate=60.0)[:9]),
                                         ("stage2", "act", STEPS, long_)])}}
    doc = budget_.choose({"e": records([("stage2", "act", STEPS, plateau())])}, pilots, 3, 0.02)
    e = doc["experts"]["e"]
    assert e["stage2_steps"] == max(budget_.stop_step(STEPS, c, 3, 0.02)[0] for c in (short, long_))
    assert e["stage2_steps"] == e["pilots"]["moss"]["stage2"]["steps"] > e["pilots"]["base"]["stage2"]["steps"]
    assert e["stage1_steps"] == budget_.stop_step(STEPS[:9], plateau(rate=60.0)[:9], 3, 0.02)[0]
    assert e["pretrain_steps"] == budget_.stop_step(STEPS, plateau(), 3, 0.02)[0]
    assert e["overtake"]["reference"] == "base" and "moss" in e["overtake"]["stage2_step"]
    with pytest.raises(ValueError, match="no MoSS pilot with a stage 1"):
        budget_.choose({"e": records([("stage2", "act", STEPS, plateau())])}, {"base": pilots["base"]}, 3, 0.02)


def test_table1_sets_its_steps_by_the_budget_and_refuses_without_budget_json(tmp_path):
    exp = load_experiment("recipes/sim_table1.toml", tmp_path / "out")
    assert {p.name for p in exp.pilots} >= {"base", "moss_tactile_torque", "pi0_base", "pi0_moss_tactile_torque"}
    with pytest.raises(ExperimentError, match="budget.json is missing"):
        training_steps(exp)
    steps = {"pretrain_steps": 900, "stage1_steps": 150, "stage2_steps": 450}
    from moss_plugins.sim.experiment.runner import _budget_config

    doc = {"format": budget_.FORMAT, "experts": {"gr00t_n15": steps, "pi0": dict(steps, stage2_steps=600)},
           "config": _budget_config(exp.config)}
    (exp.out / "budget.json").write_text(json.dumps(doc))
    got = training_steps(exp)
    assert got["gr00t_n15"] == {"pretrain": 900, "stage1": 150, "stage2": 450} and got["pi0"]["stage2"] == 600
    other = load_experiment("recipes/sim_table1.toml", tmp_path / "out", quick=True)  # other [budget] settings
    with pytest.raises(ExperimentError, match="chosen under other settings"):
        training_steps(other)


def test_steps_are_fixed_in_one_place(tmp_path):
    text = open("recipes/sim_table1.toml").read()
    both = tmp_path / "both.toml"
    both.write_text(text.replace("[finetune]", "[finetune]\nstage2_steps = 600", 1))
    with pytest.raises(ExperimentError, match="must not be set too"):
        load_experiment(both, tmp_path / "o1")
    bad = tmp_path / "pilot.toml"
    bad.write_text(text.replace('pilots = ["base"', 'pilots = ["nope", "base"', 1))
    with pytest.raises(ExperimentError, match="pilot 'nope' is no variant"):
        load_experiment(bad, tmp_path / "o2")


def test_new_stream_options_are_variant_keys_and_reach_the_runs(tmp_path):
    from moss_core.recipe.schema import load_recipe

    exp = load_experiment("recipes/sim_table1.toml", tmp_path / "out")
    rows = {v.name: v for v in exp.variants}
    for name, key, value in (("moss_tactile_torque_silent", "silent_start", True),
                             ("moss_tactile_torque_lean", "stream_width", 32),
                             ("pi0_moss_tactile_torque_silent", "silent_start", True)):
        v = rows[name]
        over = finetune_overrides(exp.config, v, v.seeds[0], tmp_path / "init", 10, 20)
        recipe = load_recipe(exp.config["experts"][v.expert]["recipe"], {k: val for k, val in over.items()})
        assert getattr(recipe, key) == value and recipe.validation_episodes == exp.config["budget"]["validation_episodes"]
    for name in ("base", "moss_tactile_torque", "pi0_base", "pi0_moss_tactile_torque"):
        assert len(rows[name].seeds) == 3, name  # headline rows: 3 training seeds on both experts
    assert exp.config["eval"]["episodes"] >= 50


def test_expert_overrides_reach_pretraining_and_every_fine_tune_and_bad_ones_are_refused_at_load(tmp_path):
    """[experts.X] overrides (a wider expert, say) are set on the pretraining and on every fine-tune
    of that expert, so init_from loads into the same model; a typo, a key the phases set, or a value
    the recipe refuses is an error when the config loads."""
    from moss_core.recipe.schema import load_recipe

    text = open("recipes/sim_three_norm.toml").read()
    wide = 'recipe = "sim_gr00t_small"\noverrides = {expert_overrides = {cond_dim = 128, vl_heads = 4}, backbone_kwargs = {hidden = 256}}'
    good = tmp_path / "wide.toml"
    good.write_text(text.replace('recipe = "sim_gr00t_small"', wide))
    exp = load_experiment(good, tmp_path / "out")
    v = exp.variants[0]
    for over in (pretrain_overrides(exp.config, "gr00t_n15", 30),
                 finetune_overrides(exp.config, v, 1, tmp_path / "init", 10, 20)):
        recipe = load_recipe("sim_gr00t_small", dict(over))
        assert recipe.expert_overrides == {"cond_dim": 128, "vl_heads": 4} and recipe.backbone_kwargs == {"hidden": 256}
    assert load_recipe("sim_gr00t_small", dict(pretrain_overrides(exp.config, "gr00t_n15", 30))).variant == "base"
    # without overrides the runs are what they were (and budget.json files chosen then still match)
    plain = load_experiment("recipes/sim_three_norm.toml", tmp_path / "plain")
    assert "expert_overrides" not in pretrain_overrides(plain.config, "gr00t_n15", 30)
    budgeted = load_experiment("recipes/sim_table1.toml", tmp_path / "table1").config
    assert _budget_config(budgeted)["experts"] == {"gr00t_n15": "sim_gr00t_small", "pi0": "sim_pi0_small"}
    wide_budget = {**budgeted, "experts": {"gr00t_n15": exp.config["experts"]["gr00t_n15"]}}
    assert _budget_config(wide_budget)["experts"]["gr00t_n15"]["overrides"]["backbone_kwargs"] == {"hidden": 256}
    for name, replacement, match in (
            ("typo", 'recipe = "sim_gr00t_small"\noverides = {}', r"\[experts.gr00t_n15\]: unknown key\(s\) \['overides'\]"),
            ("phase", 'recipe = "sim_gr00t_small"\noverrides = {seed = 3}', "overrides set seed, which the experiment sets"),
            ("recipe", 'recipe = "sim_gr00t_small"\noverrides = {batch_sise = 8}', r"\[experts.gr00t_n15\]: .*batch_sise"),
            ("norecipe", 'overrides = {}', "needs recipe =")):
        bad = tmp_path / f"{name}.toml"
        bad.write_text(text.replace('recipe = "sim_gr00t_small"', replacement))
        with pytest.raises(ExperimentError, match=match):
            load_experiment(bad, tmp_path / f"out_{name}")


RECIPES = Path(__file__).resolve().parents[1] / "recipes"
SHIPPED_EXPERIMENTS = sorted(p.stem for p in RECIPES.glob("*.toml")  # experiments, not training recipes
                             if {"variants", "extends"} & set(tomllib.loads(p.read_text())))


@pytest.mark.parametrize("name", SHIPPED_EXPERIMENTS)
def test_every_shipped_experiment_loads_and_its_variants_make_valid_recipes(tmp_path, name):
    from moss_core.recipe.schema import load_recipe

    exp = load_experiment(RECIPES / f"{name}.toml", tmp_path / "out")
    for v in exp.variants:
        over = finetune_overrides(exp.config, v, v.seeds[0], tmp_path / "init", 10, 20)
        recipe = load_recipe(exp.config["experts"][v.expert]["recipe"], dict(over))
        assert all(getattr(recipe, k) == val for k, val in v.overrides.items()), v.name
    if name == "sim_softgrasp_act1":
        act1 = load_recipe("sim_gr00t_small", dict(finetune_overrides(
            exp.config, {v.name: v for v in exp.variants}["moss_tactile_act1"], 0, tmp_path / "init", 10, 20)))
        assert [use_act for *_, use_act in act1.stages()] == [True, True]  # stage 1 on L, the expert frozen


def test_a_run_folder_from_before_the_validation_keys_is_still_recognised(tmp_path):
    """An explicit-steps experiment resumed over run folders written before validation_* existed."""
    from moss_core.recipe.schema import load_recipe
    from moss_plugins.sim.experiment.runner import train_job

    overrides = {"variant": "base", "modalities": [], "stage2.steps": 20, "seed": 0}
    args = [f"{k}={json.dumps(v)}" for k, v in overrides.items()]
    old = load_recipe("sim_gr00t_small", args).to_dict()
    for key in ("validation_episodes", "validation_every", "validation_frames"):
        del old[key]
    run = tmp_path / "run"
    (run / "final").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"recipe": old}))
    assert train_job("sim_gr00t_small", str(tmp_path / "data"), str(run), overrides) == str(run)
    with pytest.raises(ExperimentError, match=r"other settings \(validation_episodes"):
        train_job("sim_gr00t_small", str(tmp_path / "data"), str(run), {**overrides, "validation_episodes": 0.1})


def test_fine_tunes_copied_with_their_pretraining_are_reused_and_other_weights_are_not(tmp_path):
    """A copied experiment directory: run.json names the pretraining under the old path."""
    from moss_core.recipe.schema import load_recipe
    from moss_plugins.sim.experiment.runner import train_job

    for where, content in (("old", b"w0"), ("new", b"w0"), ("other", b"w1")):
        (tmp_path / where / "final").mkdir(parents=True)
        (tmp_path / where / "final" / "model.safetensors").write_bytes(content)
    overrides = {"modalities": ["tactile"], "stage2.steps": 20, "seed": 0}
    run = tmp_path / "run"
    (run / "final").mkdir(parents=True)
    args = [f"{k}={json.dumps(v)}" for k, v in {**overrides, "init_from": str(tmp_path / "old" / "final")}.items()]
    (run / "run.json").write_text(json.dumps({"recipe": load_recipe("sim_gr00t_small", args).to_dict()}))
    moved = {**overrides, "init_from": str(tmp_path / "new" / "final")}
    assert train_job("sim_gr00t_small", str(tmp_path / "data"), str(run), moved) == str(run)
    with pytest.raises(ExperimentError, match=r"other settings \(init_from\)"):
        train_job("sim_gr00t_small", str(tmp_path / "data"), str(run), {**overrides, "init_from": str(tmp_path / "other" / "final")})
