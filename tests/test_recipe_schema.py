"""Recipes: shipped files carry the paper's table, overrides are typed, unknown keys are named."""

from __future__ import annotations

import pytest

from moss_core.recipe.schema import RecipeError, load_recipe, parse_override, recipe_names


def test_paper_recipes_match_the_table():
    g, p = load_recipe("gr00t_n15_two_stage"), load_recipe("pi0_two_stage")
    assert (g.expert, g.size, p.expert, p.size) == ("gr00t_n15", "full", "pi0", "full")
    assert g.optimizer.betas == (0.95, 0.999) and g.optimizer.weight_decay == 1e-5
    assert (g.stage1.lr, g.stage1.warmup, g.stage1.steps, g.stage2.steps) == (1e-4, 3000, 20000, 40000)
    assert g.stage1.freeze_backbone and g.stage2.freeze_backbone  # GR00T keeps the VLM frozen
    assert p.optimizer.betas == (0.9, 0.95) and p.optimizer.weight_decay == 1e-10
    assert (p.stage1.lr, p.stage1.warmup, p.stage1.steps, p.stage2.steps) == (2.5e-5, 1000, 10000, 20000)
    assert p.stage1.freeze_backbone and not p.stage2.freeze_backbone  # pi0 fine-tunes all
    for r in (g, p):
        assert r.batch_size == 32 and r.lambda_phy == 0.1 and r.optimizer.schedule == "cosine"
    assert {"sim_gr00t_small", "sim_pi0_small"} <= set(recipe_names())


def test_overrides_are_typed_and_dotted():
    r = load_recipe("sim_pi0_small", ["stage2.steps=500", "lambda_phy=0.2", "modalities=[\"torque\"]",
                                      "one_stage=true", "expert=gr00t_n15", "optimizer.betas=[0.8, 0.9]"])
    assert (r.stage2.steps, r.lambda_phy, r.modalities, r.one_stage, r.expert) == (500, 0.2, ["torque"], True, "gr00t_n15")
    assert r.optimizer.betas == (0.8, 0.9)
    assert load_recipe("sim_pi0_small").stage2.steps != 500  # the shipped recipe is untouched
    assert parse_override("expert_overrides={horizon = 4}") == ("expert_overrides", {"horizon": 4})
    assert parse_override('expert_overrides={"horizon": 4}') == ("expert_overrides", {"horizon": 4})  # JSON too
    assert parse_override("expert=pi0") == ("expert", "pi0")


@pytest.mark.parametrize("override, match", [
    ("lambda_phyy=0.2", r"unknown recipe key 'lambda_phyy' \(did you mean 'lambda_phy'\?\); known keys: .*stage2.steps"),
    ("stage3.steps=1", r"unknown recipe key 'stage3.steps' \(did you mean 'stage[12].steps'\?\)"),
    ("stage2.step=1", r"unknown recipe key 'stage2.step' \(did you mean 'stage2.steps'\?\)"),
    ("stage2.steps=many", r"'stage2.steps' must be an integer"),
    ("one_stage=1", r"'one_stage' must be true or false"),
    ("variant=dual", r"variant 'dual' not in moss, single_stream, base"),
    ("distributed.strategy=zero", r"strategy 'zero' not in ddp, fsdp"),
    ("batch_size", r"not KEY=VALUE"),
])
def test_bad_overrides_are_named(override, match):
    with pytest.raises(RecipeError, match=match):
        load_recipe("sim_gr00t_small", [override])


def test_stage_plan_switches():
    names = lambda r, phy=True: [(n, s.steps, e, a) for n, s, e, a in r.stages(has_phy=phy)]  # noqa: E731
    two = load_recipe("sim_pi0_small", ["stage1.steps=3", "stage2.steps=5"])
    assert names(two) == [("stage1", 3, False, False), ("stage2", 5, True, True)]
    one = load_recipe("sim_pi0_small", ["stage1.steps=3", "stage2.steps=5", "one_stage=true"])
    assert names(one) == [("joint", 8, True, True)]
    base = load_recipe("sim_pi0_small", ["stage1.steps=3", "stage2.steps=5", "variant=base"])
    assert names(base) == [("stage2", 5, True, True)] and base.modalities == []
    # no future prediction: stage 1 still trains only the streams (expert frozen), on L_act
    assert names(two, phy=False) == [("stage1", 3, False, True), ("stage2", 5, True, True)]
    act1 = load_recipe("sim_pi0_small", ["stage1.steps=3", "stage2.steps=5", "stage1_action_loss=true"])
    assert names(act1) == [("stage1", 3, False, True), ("stage2", 5, True, True)]  # expert frozen, on L
    for other in ("one_stage=true", "variant=base"):
        with pytest.raises(RecipeError, match="stage1_action_loss changes stage 1's loss"):
            load_recipe("sim_pi0_small", ["stage1_action_loss=true", other])
    with pytest.raises(RecipeError, match="unknown recipe 'sim_gr00t_smal' \\(did you mean 'sim_gr00t_small'"):
        load_recipe("sim_gr00t_smal")
