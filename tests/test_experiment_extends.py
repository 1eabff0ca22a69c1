"""Experiment configs that extend another: each shipped one resolves to exactly the config its run
used (the copy kept beside its results), and the merge, the names and bad bases behave as documented."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from moss_plugins.sim.experiment.runner import ExperimentError, load_experiment, read_config

ROOT = Path(__file__).resolve().parents[1]
RUNS = {  # shipped config -> the copy of it its run kept (written before the config extended another)
    "sim_two_tasks": "two_tasks", "sim_three_long": "three_long", "sim_three_wide": "three_wide",
    "sim_three_wide_pooled": "three_wide_pooled", "sim_three_grip": "three_grip",
    "sim_fragile_quiet": "fragile_quiet", "sim_softgrasp_long": "softgrasp_long",
    "sim_softgrasp_act1": "softgrasp_act1", "sim_softgrasp_init": "softgrasp_init",
    "sim_softgrasp_swap": "softgrasp_swap", "sim_three_more": "three_more",
}
NOT_RUN_YET: set[str] = set()  # a pre-registered config, until its run's copy is committed and pinned above


@pytest.mark.parametrize("name", sorted(RUNS))
def test_a_shipped_config_that_extends_another_resolves_to_the_config_its_run_used(name):
    path = ROOT / "recipes" / f"{name}.toml"
    assert "extends" in tomllib.loads(path.read_text())
    run = ROOT / "docs" / "results" / RUNS[name]
    ran = tomllib.loads((run / "experiment.toml").read_text())
    if "extends" in ran:  # a run that extended already: the config it resolved to then
        ran = json.loads((run / "experiment.resolved.json").read_text())["config"]
    assert read_config(path) == ran


def test_every_shipped_config_that_extends_is_pinned_to_its_run():
    extending = {p.stem for p in (ROOT / "recipes").glob("*.toml") if "extends" in tomllib.loads(p.read_text())}
    assert extending == set(RUNS) | NOT_RUN_YET


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_tables_update_key_by_key_lists_and_experts_are_replaced_and_the_name_is_the_childs(tmp_path):
    write(tmp_path / "base.toml", '''name = "base"
description = "the base's own"
tasks = ["SortByWeight", "BoardWipe"]
[collect]
episodes = 120
seed = 0
[pretrain]
steps = 10
[finetune]
stage1_steps = 1
stage2_steps = 2
[eval]
episodes = 100
seed = 400000
record = ["moss"]
[experts.gr00t_n15]
recipe = "sim_gr00t_small"
overrides = { backbone_kwargs = { hidden = 256 } }
[[variants]]
name = "base"
expert = "gr00t_n15"
variant = "base"
''')
    child = write(tmp_path / "child.toml", '''extends = "base.toml"
tasks = ["SortByWeight"]
[eval]
record = []
[experts.gr00t_n15]
recipe = "sim_gr00t_small"
[[variants]]
name = "moss"
expert = "gr00t_n15"
modalities = ["torque"]
''')
    cfg = read_config(child)
    assert cfg["name"] == "child" and "description" not in cfg  # the stem; the base's text describes the base
    assert cfg["tasks"] == ["SortByWeight"]
    assert cfg["collect"] == {"episodes": 120, "seed": 0}
    assert cfg["eval"] == {"episodes": 100, "seed": 400000, "record": []}
    assert cfg["experts"] == {"gr00t_n15": {"recipe": "sim_gr00t_small"}}  # no overrides left from the base
    assert [v["name"] for v in cfg["variants"]] == ["moss"]
    exp = load_experiment(child, tmp_path / "out")
    assert [v.name for v in exp.variants] == ["moss"]
    assert (tmp_path / "out" / "experiment.toml").read_text() == child.read_text()
    assert json.loads((tmp_path / "out" / "experiment.resolved.json").read_text())["config"]["eval"]["record"] == []


def test_a_chain_of_extends_resolves_in_order_and_a_shipped_base_is_found_by_name(tmp_path):
    mid = write(tmp_path / "mid.toml", 'extends = "sim_three_wide"\n[pretrain]\nsteps = 7\n')
    top = write(tmp_path / "top.toml", 'name = "top"\nextends = "mid.toml"\n[finetune]\nstage2_steps = 9\n')
    cfg, wide = read_config(top), read_config(ROOT / "recipes" / "sim_three_wide.toml")
    assert cfg["name"] == "top" and cfg["pretrain"] == {**wide["pretrain"], "steps": 7}
    assert cfg["finetune"] == {**wide["finetune"], "stage2_steps": 9} and cfg["experts"] == wide["experts"]
    assert read_config(mid)["name"] == "mid"


def test_a_cycle_an_unknown_base_and_unknown_keys_are_refused_with_what_to_fix(tmp_path):
    write(tmp_path / "a.toml", 'extends = "b.toml"\n')
    write(tmp_path / "b.toml", 'extends = "a.toml"\n')
    with pytest.raises(ExperimentError, match=r"cycle: .*a\.toml -> .*b\.toml -> .*a\.toml"):
        read_config(tmp_path / "a.toml")
    with pytest.raises(ExperimentError, match=r"no recipe 'sim_three_wid'; shipped recipes: .*sim_three_wide"):
        read_config(write(tmp_path / "typo.toml", 'extends = "sim_three_wid"\n'))
    with pytest.raises(ExperimentError, match=r"extends must be a config's name or path"):
        read_config(write(tmp_path / "num.toml", "extends = 3\n"))
    with pytest.raises(ExperimentError, match=r"unknown key\(s\) \['extend'\]; known: .*extends"):
        read_config(write(tmp_path / "key.toml", 'extend = "sim_three_wide"\n'))
    with pytest.raises(ExperimentError, match=r"not valid TOML"):
        read_config(write(tmp_path / "bad.toml", "extends = \n"))
