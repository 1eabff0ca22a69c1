"""MossPolicy from a run: its own past-window buffers equal the training windows frame by frame,
outputs are the model's samples un-normalised with the checkpoint's stats, dead sensors are masked."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moss_core.data.lerobot import LeRobotDataset
from moss_core.data.synthetic import write_synthetic
from moss_core.data.windows import WindowedDataset
from moss_core.policy import MossPolicy
from moss_core.recipe import train



@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("p")
    data = write_synthetic(root / "syn", modalities=("tactile", "torque"), episodes=2, length=12)
    out = train("sim_pi0_small", data, root / "run", ["expert_overrides={horizon = 4}", "batch_size=4",
                                                         "stage1.steps=2", "stage2.steps=2", "checkpoint_every=100"])
    return data, out


def obs_at(ds, row):
    obs = {k: ds.arrays[k][row] for k in ("observation.state", "observation.tactile", "observation.torque",
                                          "observation.environment_state")}
    obs["task"] = ds.task(row)
    return obs


def test_policy_windows_match_training_windows(run):
    data, out = run
    policy = MossPolicy.from_checkpoint(out)
    assert policy.source == out / "final"
    ds = LeRobotDataset(data)
    wd = WindowedDataset(ds, horizon=policy.horizon, modalities=["tactile", "torque"], use_env=True)
    for episode in (0, 1):
        policy.reset()
        lo, hi = ds.episode_bounds()[episode]
        for row in range(lo, hi):
            got = policy.build_batch(obs_at(ds, row))
            want = policy.normalizer(wd.batch(np.array([row])))
            for m in ("tactile", "torque"):
                for key in (f"observation.{m}.past", f"observation.{m}.past_is_pad"):
                    assert torch.equal(got[key], want[key]), (key, row)
            torch.testing.assert_close(got["observation.state"], want["observation.state"])
            assert got["task"] == want["task"]


def test_predict_action_unnormalises_model_samples(run):
    _, out = run
    policy = MossPolicy.from_checkpoint(out, capture=True)
    ds = LeRobotDataset(run[0])
    obs = obs_at(ds, 3)
    res = policy.predict_action(obs)
    H = policy.horizon
    assert res.actions.shape == (H, 7) and res.actions.dtype == np.float32
    assert {m: f.shape for m, f in res.futures.items()} == {"tactile": (H, 30), "torque": (H, 7)}
    assert res.members[-2:] == ["tactile", "torque"]
    L, N, M, M2 = res.attention.shape
    assert M == M2 == len(res.members)
    # the same sample by hand: normalised batch -> model.sample -> un-normalise
    policy.reset()
    batch = policy.build_batch(obs)
    g = torch.Generator().manual_seed(policy.seed)
    s = policy.model.sample(batch, generator=g)
    want = policy.normalizer.unnormalize_key("action", s.actions)[0].numpy()
    np.testing.assert_allclose(res.actions, want, rtol=1e-5, atol=1e-5)
    # a dead sensor is masked out: its stream receives no attention mass from the action tokens
    policy.reset()
    dead = policy.predict_action({k: v for k, v in obs.items() if k != "observation.torque"}, dead=("torque",))
    assert dead.attention[:, :, res.members.index("action"), res.members.index("torque")].max() == 0
    with pytest.raises(KeyError, match="no 'observation.torque'; pass dead"):
        policy.predict_action({k: v for k, v in obs.items() if k != "observation.torque"})


def test_episode_noise_starts_every_replan_from_one_x0(run):
    """noise="episode": every predict_action of an episode starts the flow from the same x_0 (the
    generator is in one state at each sample call); noise="call" draws anew at each call; the
    episode seed given to reset() gives each episode its own x_0."""
    data, out = run
    obs = obs_at(LeRobotDataset(data), 3)

    def generator_states(policy, episode_seeds, calls=3):
        seen = []
        real = policy.model.sample

        def spy(batch, generator=None, **kw):
            seen.append(generator.get_state().clone())
            return real(batch, generator=generator, **kw)

        policy.model.sample = spy
        per_episode = []
        for s in episode_seeds:
            policy.reset(seed=s)
            seen.clear()
            for _ in range(calls):
                policy.predict_action(obs)
            per_episode.append(list(seen))
        return per_episode

    same = generator_states(MossPolicy.from_checkpoint(out, noise="episode"), [7, 8])
    assert all(torch.equal(s, ep[0]) for ep in same for s in ep)  # one x_0 per episode
    assert not torch.equal(same[0][0], same[1][0])  # another episode, another x_0
    fresh = generator_states(MossPolicy.from_checkpoint(out, noise="call"), [7])[0]
    assert not torch.equal(fresh[0], fresh[1]) and torch.equal(fresh[0], same[0][0])
    with pytest.raises(ValueError, match="noise must be one of call, episode"):
        MossPolicy.from_checkpoint(out, noise="sometimes")


def test_evaluation_num_steps_reaches_every_sample_call(run):
    """evaluate(num_steps=) sets the policy's flow integration steps for every model.sample call;
    None keeps the expert's own (pi0: 10).  The recorded setting: test_sim_cli's end-to-end test."""
    from moss_plugins.sim.evaluate import _load, integration_steps

    data, out = run
    obs = obs_at(LeRobotDataset(data), 3)
    policy = MossPolicy.from_checkpoint(out)
    assert integration_steps(_load(policy)) == policy.model.expert.config.num_inference_steps == 10
    seen, real = [], policy.model.sample
    policy.model.sample = lambda batch, **kw: seen.append(kw["num_steps"]) or real(batch, **kw)
    _load(policy, num_steps=3)
    policy.predict_action(obs)
    policy.predict_action(obs)
    assert seen == [3, 3] and integration_steps(policy) == 3
