"""`moss collect` / `moss eval` and the reusable evaluate() loop."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from moss_core.cli.app import app
from moss_core.data.lerobot import LeRobotDataset
from moss_plugins.sim.evaluate import evaluate, wilson_interval
from moss_plugins.sim.demonstrators import make_expert

runner = CliRunner()


@pytest.mark.slow  # robosuite episodes; the inner loop keeps test_sim_env's expert episodes
def test_collect_writes_a_readable_dataset(tmp_path):
    out = tmp_path / "sort"
    res = runner.invoke(app, ["collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(out), "--seed", "4"])
    assert res.exit_code == 0, res.output
    ds = LeRobotDataset(out)
    assert len(ds.episodes) == 1
    for key, dim in (("observation.state", 10), ("observation.environment_state", 10), ("action", 7),
                     ("observation.tactile", 30), ("observation.torque", 7), ("observation.wrench", 6)):
        assert ds.arrays[key].shape[1:] == (dim,), key
    assert ds.tasks == ["put the block on the left if it is light and on the right if it is heavy"]
    ep = ds.episodes[0]
    assert ep["success"] is True and ep["failure"] == "" and ep["seed"] == 4
    assert json.loads(ep["hidden"])["mass"] in (0.1, 0.5)
    n = ds.arrays["action"].shape[0]
    assert n == sum(e["length"] for e in ds.episodes)
    # append with the same schema adds episodes; without --append the folder is refused
    res = runner.invoke(app, ["collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(out), "--append"])
    assert res.exit_code == 0, res.output
    assert len(LeRobotDataset(out).episodes) == 2
    res = runner.invoke(app, ["collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(out)])
    assert res.exit_code != 0 and "already holds a dataset" in res.output and "--append" in res.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["collect", "--task", "SortByWieght", "--episodes", "1", "--out", "x"], "did you mean 'SortByWeight'"),
        (["collect", "--task", "BoardWipe", "--episodes", "0", "--out", "x"], "--episodes must be a positive int"),
        (["collect", "--task", "BoardWipe", "--episodes", "1", "--out", "x", "--quiet-at-object"],
         "--quiet-at-object/--noisy-at-object exist for FragileGrasp, SoftGrasp, not 'BoardWipe'"),
        (["eval", "nowhere", "--task", "BoardWipe"], "checkpoint nowhere does not exist"),
        (["eval", ".", "--task", "Wipe", "--episodes", "2"], "known tasks"),
        (["eval", ".", "--task", "BoardWipe", "--episodes", "-1"], "--episodes must be a positive int"),
        (["eval", ".", "--task", "BoardWipe", "--num-steps", "0"], "--num-steps must be a positive int"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code != 0
    assert message in res.output
    assert len([line for line in res.output.splitlines() if line.startswith("error:")]) == 1


class ExpertChunkPolicy:
    """Stand-in with MossPolicy's interface: the privileged expert's action, repeated over the chunk."""

    def __init__(self, env, horizon=4):
        self.env, self.horizon, self.calls, self.dead_seen, self.observed = env, horizon, 0, [], 0

    def observe(self, obs, dead=()):
        self.observed += 1

    def reset(self):
        self.expert = make_expert(self.env)
        self.expert.reset()

    def predict_action(self, obs, dead=()):
        self.calls += 1
        self.dead_seen.append(tuple(dead))
        assert isinstance(obs["task"], str) and obs["observation.state"].shape == (10,)
        if "torque" in dead:
            assert not obs["observation.torque"].any()  # a dead sensor reads zero
        a = self.expert.act(obs)
        return SimpleNamespace(actions=np.repeat(a[None], self.horizon, axis=0), futures={}, attention=None)


@pytest.mark.slow  # robosuite episodes
def test_evaluate_runs_chunks_and_reports(monkeypatch):
    import moss_plugins.sim.env as env_mod

    holder = {}
    real = env_mod.MossSimEnv

    class Capturing(real):  # let the stand-in policy see the env evaluate() builds
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            holder["env"] = self
            holder["policy"].env = self

    monkeypatch.setattr(env_mod, "MossSimEnv", Capturing)
    policy = ExpertChunkPolicy(env=None, horizon=4)
    holder["policy"] = policy
    episodes = 1  # the loop's bookkeeping holds for any count; each episode is a robosuite episode
    res = evaluate(policy, "SortByWeight", episodes=episodes, seed=1000, n_action_steps=1, dead=("torque",))
    assert res["episodes"] == episodes and res["successes"] == episodes and res["failures"] == {}
    assert policy.calls == sum(r["steps"] for r in res["per_episode"])  # n_action_steps=1: one query per step
    assert policy.observed == 0
    assert set(policy.dead_seen) == {("torque",)}
    assert res["ci95"] == pytest.approx(list(wilson_interval(episodes, episodes)))
    json.dumps(res)  # JSON-able
    # chunking: a query every 3 steps, the frames in between are observed; every frame is seen once
    policy.calls = 0
    res = evaluate(policy, "SortByWeight", episodes=1, seed=1000, n_action_steps=3)
    steps = res["per_episode"][0]["steps"]
    assert policy.calls == -(-steps // 3) and policy.calls + policy.observed == steps


def test_evaluate_rejects_bad_input():
    with pytest.raises(KeyError, match="known tasks"):
        evaluate(None, "Nope", episodes=1)
    with pytest.raises(ValueError, match="episodes must be a positive int"):
        evaluate(None, "BoardWipe", episodes=0)
    with pytest.raises(ValueError, match="num_steps must be a positive int"):
        evaluate(None, "BoardWipe", episodes=1, num_steps=0)


def test_wilson_interval_properties():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35  # known value 0.2775
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(1 - hi) and lo < 0.5 < hi
    assert wilson_interval(50, 100)[1] - wilson_interval(50, 100)[0] < hi - lo  # more data, narrower


@pytest.mark.slow  # robosuite episodes, training, a recorded evaluation
def test_collect_train_eval_end_to_end(tmp_path):
    """A real MossPolicy checkpoint (few steps, untrained) runs through `moss eval` to a results file."""
    data, run, out = tmp_path / "data", tmp_path / "run", tmp_path / "res.json"
    assert runner.invoke(app, ["collect", "--task", "BoardWipe", "--episodes", "2", "--out", str(data)]).exit_code == 0
    res = runner.invoke(app, ["train", "sim_gr00t_small", "stage1.steps=2", "stage2.steps=2", "--data", str(data),
                              "--out", str(run), "-q"])
    assert res.exit_code == 0, res.output
    rrd = tmp_path / "ep.rrd"
    res = runner.invoke(app, ["eval", str(run), "--task", "BoardWipe", "--episodes", "1", "--out", str(out),
                              "--dead", "torque", "--zero", "tactile", "--rerun", str(rrd), "--num-steps", "2"])
    assert res.exit_code == 0, res.output
    from moss_core.viz.rerun_recording import entities

    names = entities(rrd)  # read back with rerun's own dataframe reader
    assert "/attention/tactile/mean" in names and any(n.startswith("/physical/torque/predicted/") for n in names)
    assert "95% Wilson CI" in res.output
    r = json.loads(out.read_text())
    assert r["episodes"] == 1 and r["settings"]["dead"] == ["torque"] and r["settings"]["zero"] == ["tactile"]
    assert r["settings"]["num_steps"] == 2  # the flow's integration steps, not the expert's 4
    assert 0 < r["per_episode"][0]["steps"] <= 110
