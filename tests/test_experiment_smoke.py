"""`moss experiment` end to end on a tiny setting: every phase runs, the files it promises are
produced and well-formed, a re-run resumes without redoing work, and the rerun recording
read back holds the attention and prediction entities.  (Numbers are not checked here.)"""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

CONFIG = Path(__file__).parent / "data" / "experiment_tiny.toml"
EPISODES = tomllib.loads(CONFIG.read_text())["eval"]["episodes"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "out"
    r = subprocess.run([sys.executable, "-m", "moss_core.cli", "experiment", str(CONFIG), "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, r


@pytest.mark.slow  # the whole experiment: robosuite episodes in process pools
def test_every_phase_writes_its_files(run):
    out, _ = run
    from moss_core.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(out / "data")
    assert len({ds.task(i) for i in range(len(ds))}) == 2  # both tasks in one consolidated dataset
    assert len(ds.episode_bounds()) == 4
    for name in ("pretrain_gr00t_n15", "pretrain_pi0", "base_s0", "base_s1", "moss_tt_s0", "pi0_moss_torque_s0"):
        assert (out / "runs" / name / "final" / "model.safetensors").is_file(), name
    results = sorted(p.name for p in (out / "results").glob("*.json"))
    assert len(results) == 2 * (2 + 1 + 1 + 1)  # tasks x (base s0,s1 + moss + moss@dead + pi0)
    for p in (out / "results").glob("*.json"):
        r = json.loads(p.read_text())
        assert r["episodes"] == EPISODES and 0 <= r["successes"] <= EPISODES and len(r["ci95"]) == 2
    summary = json.loads((out / "results.json").read_text())
    assert summary["format"] == "moss.results/1" and len(summary["rows"]) == len(results)
    md = (out / "results.md").read_text()
    assert "| base (ref) |" in md and "dead:torque" in md and "Wall time per phase" in md
    assert "## Decision accuracy on SortByWeight" in md and "| moss_tt | dead:torque |" in md
    assert "## Execution and decision failures" in md and "| base | — |" in md  # issue 9's split, per row
    for png in out.glob("tables/*/success.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    figures = sorted(out.glob("figures/*.png"))  # one insight figure per recording
    assert [f.stem for f in figures] == ["moss_tt__BoardWipe", "moss_tt__SortByWeight"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in figures) and "figures/" in md
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings) == {"collect", "budget", "pretrain", "finetune", "evaluate", "report"}


@pytest.mark.slow
def test_budget_phase_fixes_the_steps_every_run_then_trains_with(run):
    out, _ = run
    budget = json.loads((out / "budget.json").read_text())
    assert budget["format"] == "moss.budget/1" and set(budget["experts"]) == {"gr00t_n15", "pi0"}
    for name in ("pretrain_gr00t_n15", "pretrain_pi0", "base", "moss_tt", "pi0_moss_torque"):
        assert (out / "runs" / "budget" / name / "validation.jsonl").is_file(), name  # the pilots' curves
    for run_name, expert in (("base_s1", "gr00t_n15"), ("moss_tt_s0", "gr00t_n15"), ("pi0_moss_torque_s0", "pi0")):
        recipe = json.loads((out / "runs" / run_name / "run.json").read_text())["recipe"]
        steps = budget["experts"][expert]
        assert recipe["stage2"]["steps"] == steps["stage2_steps"] and recipe["validation_episodes"] == 0.5
        if not run_name.startswith("base"):
            assert recipe["stage1"]["steps"] == steps["stage1_steps"]
    pre = json.loads((out / "runs" / "pretrain_pi0" / "run.json").read_text())["recipe"]
    assert pre["stage2"]["steps"] == budget["experts"]["pi0"]["pretrain_steps"]
    meta = json.loads((out / "results.json").read_text())["meta"]
    assert meta["budget"]["gr00t_n15"]["stage2"] == budget["experts"]["gr00t_n15"]["stage2_steps"]
    probes = {(p["variant"], p["seed"]): p for p in meta["streams"]}
    assert set(probes) == {("moss_tt", 0), ("pi0_moss_torque", 0)}  # the runs with streams
    assert probes[("moss_tt", 0)]["init"]["step"] == 0 and probes[("moss_tt", 0)]["init"]["action_change"] > 0
    md = (out / "results.md").read_text()
    assert "## Training budget from validation loss" in md and "## The streams' effect on the action output" in md
    png = out / "plots" / "validation_stage2_gr00t_n15.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "plots/validation_stage2_gr00t_n15.png" in md


@pytest.mark.slow
def test_rerun_recording_has_attention_and_predictions(run):
    out, _ = run
    from moss_core.viz.rerun_recording import entities, read_series

    rrd = out / "recordings" / "moss_tt__SortByWeight.rrd"
    names = entities(rrd)
    assert "/attention/tactile/mean" in names and "/attention/torque/layer_0" in names
    assert "/attention_z/torque/mean" in names
    assert any(n.startswith("/physical/torque/predicted/plan_") for n in names)
    assert any(n.startswith("/physical/tactile/measured/") for n in names)
    steps, z = read_series(rrd, "attention_z/torque/mean")
    assert len(steps) >= 2 and np.all(np.isfinite(z))


@pytest.mark.slow
def test_rerun_resumes_without_redoing_work(run, moss_cli):
    out, _ = run
    before = {p: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}
    final = (out / "runs" / "moss_tt_s0" / "final" / "model.safetensors").stat().st_mtime_ns
    r = moss_cli("experiment", str(CONFIG), "--out", str(out))  # every phase done: nothing to fork
    assert r.returncode == 0, r.stderr[-2000:]
    assert {p: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")} == before
    assert (out / "runs" / "moss_tt_s0" / "final" / "model.safetensors").stat().st_mtime_ns == final


def test_quick_settings_override_single_keys_of_a_section(tmp_path):
    from moss_plugins.sim.experiment.runner import load_experiment

    full = load_experiment("recipes/sim_table1.toml", tmp_path / "full")
    quick = load_experiment("recipes/sim_table1.toml", tmp_path / "quick", quick=True)
    assert quick.config["eval"]["episodes"] < full.config["eval"]["episodes"]
    assert quick.config["eval"]["seed"] == full.config["eval"]["seed"]  # the rest of [eval] stays
    assert {v.name for v in quick.variants} < {v.name for v in full.variants}
    assert all(v.seeds == (0,) for v in quick.variants)
    headline = {v.name: v for v in full.variants}
    assert headline["base"].seeds == (0, 1, 2) and headline["moss_tactile_torque"].seeds == (0, 1, 2)


def test_collect_section_names_unknown_keys_and_passes_quiet_at_object_to_every_task(tmp_path, monkeypatch):
    """[collect] quiet_at_object reaches collect() for each task; a misspelt key, a non-bool, or a task
    whose expert has no grasp is refused when the config loads, before anything is collected."""
    import moss_plugins.sim.collect as collect_module
    from moss_plugins.sim.experiment.runner import ExperimentError, collect_job, load_experiment

    text = open("recipes/sim_fragile.toml").read()
    with_key = lambda line: text.replace("seed = 0\n", f"seed = 0\n{line}\n", 1)  # noqa: E731  into [collect]
    for name, config, match in (
            ("typo", with_key("quiet_at_objet = true"), r"\[collect\]: unknown key\(s\) \['quiet_at_objet'\]"),
            ("str", with_key('quiet_at_object = "yes"'), "must be true or false"),
            ("sort", with_key("quiet_at_object = true").replace('tasks = ["FragileGrasp"]', 'tasks = ["FragileGrasp", "SortByWeight"]'),
             "quiet_at_object exists for FragileGrasp, SoftGrasp, not SortByWeight")):
        bad = tmp_path / f"{name}.toml"
        bad.write_text(config)
        with pytest.raises(ExperimentError, match=match):
            load_experiment(bad, tmp_path / f"out_{name}")
    quiet = tmp_path / "quiet.toml"
    quiet.write_text(with_key("quiet_at_object = true"))
    assert load_experiment(quiet, tmp_path / "out_quiet").config["collect"]["quiet_at_object"] is True

    seen = []
    monkeypatch.setattr(collect_module, "collect", lambda task, episodes, out, **kw: seen.append((task, kw)) or {"task": task})
    collect_job(["FragileGrasp", "SoftGrasp"], 2, 5, str(tmp_path / "data"), quiet_at_object=True)
    assert [(t, kw["seed"], kw["quiet_at_object"]) for t, kw in seen] == [("FragileGrasp", 5, True), ("SoftGrasp", 10_005, True)]


def test_collect_episodes_per_task_reach_collect_and_a_table_must_name_every_task(tmp_path, monkeypatch):
    """[collect] episodes = {task = N}: each task collects its own count from its own seeds (task i
    from seed + 10000 i, whatever the counts); a table that misses or adds a task, or a count that is
    not a positive integer, is refused when the config loads."""
    import moss_plugins.sim.collect as collect_module
    from moss_plugins.sim.experiment.runner import ExperimentError, collect_job, load_experiment

    text = open("recipes/sim_three_norm.toml").read()
    table = lambda t: text.replace("episodes = 120\nseed = 0", f"episodes = {t}\nseed = 0", 1)  # noqa: E731
    good = tmp_path / "good.toml"
    good.write_text(table("{SortByWeight = 120, FragileGrasp = 240, BoardWipe = 120}"))
    assert load_experiment(good, tmp_path / "out").config["collect"]["episodes"]["FragileGrasp"] == 240
    for name, value, match in (
            ("missing", "{SortByWeight = 120, FragileGrasp = 240}", r"must name each of the config's tasks .*: missing BoardWipe$"),
            ("extra", "{SortByWeight = 1, FragileGrasp = 1, BoardWipe = 1, SoftGrasp = 1}", "not a task of this config: SoftGrasp"),
            ("zero", "{SortByWeight = 120, FragileGrasp = 0, BoardWipe = 120}", r"integer >= 1.*'FragileGrasp': 0"),
            ("float", "12.5", r"integer >= 1.*12.5")):
        bad = tmp_path / f"{name}.toml"
        bad.write_text(table(value))
        with pytest.raises(ExperimentError, match=match):
            load_experiment(bad, tmp_path / f"out_{name}")
    seen = []
    monkeypatch.setattr(collect_module, "collect", lambda task, episodes, out, **kw: seen.append((task, episodes, kw["seed"]))
                        or {"task": task})
    collect_job(["SortByWeight", "FragileGrasp", "BoardWipe"], {"SortByWeight": 3, "FragileGrasp": 6, "BoardWipe": 2},
                0, str(tmp_path / "data"))
    assert seen == [("SortByWeight", 3, 0), ("FragileGrasp", 6, 10_000), ("BoardWipe", 2, 20_000)]


def test_until_stops_after_a_phase_and_bad_phases_are_refused(tmp_path, moss_cli):
    """--until collect stops with the dataset and nothing trained, so its statistics can be set
    before a re-run without --until trains; a phase that is not one, or budget on a config without
    [budget], exits 2 and names what to use."""
    out = tmp_path / "out"
    out.mkdir()
    tasks = ["SortByWeight", "FragileGrasp", "BoardWipe"]
    (out / "data.tasks.json").write_text(json.dumps({t: {"written": 120} for t in tasks}))  # collected already
    r = moss_cli("experiment", "recipes/sim_three_wide.toml", "--out", str(out), "--until", "collect")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"stopped after collect: {out / 'data'}" in r.stdout.replace("\n", "")
    assert not (out / "runs").exists()
    bad = moss_cli("experiment", "recipes/sim_three_wide.toml", "--out", str(tmp_path / "o2"), "--until", "train")
    assert bad.returncode == 2 and "the phases are collect, budget, pretrain, finetune, evaluate" in bad.stderr
    bad = moss_cli("experiment", "recipes/sim_three_wide.toml", "--out", str(tmp_path / "o3"), "--until", "budget")
    assert bad.returncode == 2 and "has no [budget] table" in bad.stderr
