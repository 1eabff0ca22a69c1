"""EpisodeRecorder: a synthetic episode written to .rrd and read back with rerun's own dataframe API."""

from __future__ import annotations

import numpy as np
import pytest
import rerun.dataframe as rdf

from moss_core.policy import PolicyOutput
from moss_core.viz import EpisodeRecorder, entities, read_series, standardise
from moss_plugins.modalities.tactile import tactile

H, A, L, N = 6, 4, 3, 2
PLAN_STEPS = (0, 5, 10)


def _episode(path, members, seed=0):
    """Random 15-step episode with re-plans at PLAN_STEPS; returns what was logged."""
    rng = np.random.default_rng(seed)
    M = len(members)
    rec = EpisodeRecorder(path, {"tactile": tactile.channel_names, "torque": 7}, members,
                          action_names=[f"j{i}" for i in range(A)], fps=20, episode_name="synthetic",
                          flush_every=4)  # several column-wise flushes within the episode
    logged = {"obs": [], "plans": []}
    for step in range(15):
        obs = {"observation.tactile": rng.normal(size=30), "observation.torque": rng.normal(size=7),
               "observation.images.wrist": rng.integers(0, 256, (8, 10, 3), dtype=np.uint8),
               "observation.state": rng.normal(size=5)}
        logged["obs"].append(obs)
        rec.log_step(step, obs, info={"reward": float(step == 14)})
        if step in PLAN_STEPS:
            logits = rng.normal(size=(L, N, M, M)) * 2
            att = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)  # rows sum to 1
            plan = dict(actions=rng.normal(size=(H, A)),
                        futures={"tactile": rng.normal(size=(H, 30)), "torque": rng.normal(size=(H, 7))},
                        attention=att)
            rec.log_prediction(step, plan["actions"], plan["futures"], plan["attention"])
            logged["plans"].append(plan)
    rec.log_event(14, "failure", "egg broken: pad force 41.2 N > 30 N")
    assert rec.close() == path
    return logged


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "ep.rrd"
    return path, _episode(path, ["action", "tactile", "torque"])


def test_attention_rows_match_head_averaged_action_queries(recorded):
    path, logged = recorded
    for j, member in ((1, "tactile"), (2, "torque")):
        ref = np.stack([[p["attention"][l, :, 0, j].mean() for l in range(L)] for p in logged["plans"]])  # [P, L]
        for l in range(L):
            steps, v = read_series(path, f"attention/{member}/layer_{l}")
            assert steps.tolist() == list(PLAN_STEPS)
            np.testing.assert_allclose(v[:, 0], ref[:, l], rtol=1e-12)
        steps, v = read_series(path, f"attention/{member}/mean")
        np.testing.assert_allclose(v[:, 0], ref.mean(axis=1), rtol=1e-12)
    assert not any(e.startswith("/attention/action") for e in entities(path))  # the query member itself


def test_attention_z_is_standardised_over_the_episode(recorded):
    path, _ = recorded
    for member in ("tactile", "torque"):
        for name in [f"layer_{l}" for l in range(L)] + ["mean"]:
            _, raw = read_series(path, f"attention/{member}/{name}")
            steps, z = read_series(path, f"attention_z/{member}/{name}")
            assert steps.tolist() == list(PLAN_STEPS)
            assert abs(z.mean()) < 1e-9 and abs(z.std() - 1) < 1e-9
            np.testing.assert_allclose(z[:, 0], (raw[:, 0] - raw[:, 0].mean()) / raw[:, 0].std(), atol=1e-12)


def test_predictions_share_the_step_axis_with_measurements(recorded):
    path, logged = recorded
    for k, (t, plan) in enumerate(zip(PLAN_STEPS, logged["plans"])):
        steps, v = read_series(path, f"physical/tactile/predicted/plan_{k:04d}")
        assert steps.tolist() == list(range(t + 1, t + 1 + H))  # m_{t+1..t+H}
        np.testing.assert_array_equal(v, plan["futures"]["tactile"])
        steps, v = read_series(path, f"physical/torque/predicted/plan_{k:04d}")
        np.testing.assert_array_equal(v, plan["futures"]["torque"])
        steps, v = read_series(path, f"physical/tactile/predicted_summary/plan_{k:04d}")
        ref = np.linalg.norm(plan["futures"]["tactile"].reshape(H, 2, 15), axis=-1)
        np.testing.assert_allclose(v, ref, rtol=1e-12)
        steps, v = read_series(path, f"action/predicted/plan_{k:04d}")
        assert steps.tolist() == list(range(t, t + H))
        np.testing.assert_array_equal(v, plan["actions"])
    # measured channel 4 of torque over the whole episode, on the same step timeline
    steps, v = read_series(path, "physical/torque/measured/4")
    assert steps.tolist() == list(range(15))
    np.testing.assert_array_equal(v[:, 0], [o["observation.torque"][4] for o in logged["obs"]])
    steps, v = read_series(path, "physical/tactile/measured_summary/pad1_norm")
    np.testing.assert_allclose(v[:, 0], [np.linalg.norm(o["observation.tactile"][15:]) for o in logged["obs"]])


def test_entity_layout_and_events(recorded):
    path, _ = recorded
    ents = set(entities(path))
    measured = {e for e in ents if e.startswith("/physical/tactile/measured/")}
    assert measured == {f"/physical/tactile/measured/{c}" for c in tactile.channel_names}
    assert {"/camera/wrist", "/state", "/info/reward", "/events"} <= ents
    assert len(ents) < 100  # 30 + 7 channels, 3 plans, 2 x 4 attention series: stays small
    table = rdf.load_recording(str(path)).view(index="step", contents="/events").select("step", "/events:Text").read_all()
    texts = dict(zip(table.column("step").to_pylist(), table.column("/events:Text").to_pylist()))
    assert texts[14] == ["failure: egg broken: pad force 41.2 N > 30 N"]
    assert [texts[t] for t in PLAN_STEPS] == [["re-plan 0"], ["re-plan 1"], ["re-plan 2"]]
    img = rdf.load_recording(str(path)).view(index="step", contents="/camera/wrist").select("step").read_all()
    assert img.num_rows == 15


def test_pi0_layout_and_policy_output(tmp_path):
    """["vlm_prefix", "action", ...]: the action row is index 1; prediction via log_step(prediction=...)."""
    members = ["vlm_prefix", "action", "torque"]
    rec = EpisodeRecorder(tmp_path / "pi0.rrd", {"torque": 7}, members)
    att = np.zeros((2, N, 3, 3))
    att[:, :, 1] = [0.5, 0.2, 0.3]  # action row
    att[:, :, 0] = [1.0, 0.0, 0.0]  # prefix never sees suffix
    out = PolicyOutput(actions=np.zeros((H, A), np.float32), futures={"torque": np.ones((H, 7), np.float32)},
                       attention=att.astype(np.float32), members=members)
    rec.log_step(0, {"observation.torque": np.zeros(7)}, prediction=out)
    rec.close()
    _, v = read_series(tmp_path / "pi0.rrd", "attention/torque/mean")
    np.testing.assert_allclose(v[:, 0], [0.3], rtol=1e-6)
    _, v = read_series(tmp_path / "pi0.rrd", "attention/vlm_prefix/layer_1")
    np.testing.assert_allclose(v[:, 0], [0.5], rtol=1e-6)
    _, z = read_series(tmp_path / "pi0.rrd", "attention_z/torque/mean")
    assert z.tolist() == [[0.0]]  # one plan: a constant series standardises to zero


def test_standardise():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 7.0, size=50)
    z = standardise(x)
    assert abs(z.mean()) < 1e-12 and abs(z.std() - 1) < 1e-12
    np.testing.assert_allclose(standardise(2 * x + 5), z, atol=1e-12)  # affine invariant
    assert standardise(np.full(9, 0.37)).tolist() == [0.0] * 9
    assert standardise([]).shape == (0,)
    with pytest.raises(ValueError, match="1-D"):
        standardise(np.zeros((2, 3)))


def test_bad_input_names_the_problem(tmp_path):
    rec = EpisodeRecorder(tmp_path / "bad.rrd", {"torque": 7}, ["action", "torque"])
    with pytest.raises(ValueError, match=r"M = 2 members \(action, torque\)"):
        rec.log_prediction(0, np.zeros((H, A)), {}, np.zeros((L, N, 3, 3)))
    with pytest.raises(ValueError, match="unknown modality 'force'.*torque"):
        rec.log_prediction(0, np.zeros((H, A)), {"force": np.zeros((H, 6))})
    with pytest.raises(ValueError, match="observation.torque.*expected last dim 7"):
        rec.log_step(0, {"observation.torque": np.zeros(6)})
    with pytest.raises(ValueError, match="event kind 'win' not in success, failure"):
        rec.log_event(0, "win")
    with pytest.raises(ValueError, match="uint8"):
        rec.log_step(0, {"observation.images.front": np.zeros((4, 4, 3), np.float32)})
    rec.close()
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_event(1, "success")
    with pytest.raises(ValueError, match="must contain 'action'"):
        EpisodeRecorder(tmp_path / "x.rrd", {"torque": 7}, ["expert", "torque"])
    with pytest.raises(KeyError, match="no entity '/nope'"):
        read_series(tmp_path / "bad.rrd", "nope")


@pytest.mark.parametrize("expert", ["gr00t_n15", "pi0"])
def test_real_model_capture_records(tmp_path, expert):
    """A small model's captured attention and futures go in unchanged, in its own member order."""
    import torch

    from moss_core.builder import build_policy, example_batch

    model = build_policy("franka", ("tactile", "torque"), expert=expert).eval()
    s = model.sample(example_batch(model, 1, 8), generator=torch.Generator().manual_seed(0), capture=True)
    att = torch.stack([a[0] for a in s.attention]).numpy()  # [L, N, M, M], as MossPolicy returns it
    rec = EpisodeRecorder(tmp_path / "m.rrd", {"tactile": tactile.channel_names, "torque": 7}, s.members)
    rec.log_prediction(3, s.actions[0].numpy(), {m: f[0].numpy() for m, f in s.futures.items()}, att)
    rec.close()
    a = s.members.index("action")
    for m in ("tactile", "torque"):
        steps, v = read_series(tmp_path / "m.rrd", f"attention/{m}/mean")
        assert steps.tolist() == [3]
        np.testing.assert_allclose(v[0, 0], att[:, :, a, s.members.index(m)].mean(), rtol=1e-5)
        _, f = read_series(tmp_path / "m.rrd", f"physical/{m}/predicted/plan_0000")
        np.testing.assert_allclose(f, s.futures[m][0].numpy(), rtol=1e-6)
