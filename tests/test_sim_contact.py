"""Closed-loop contact: the observability probes (scripted grips decided from what a learned
policy observes) and SoftGrasp, the FragileGrasp variant whose contact the fingers do not show.

Probes never read the hidden width (a booby-trapped ``task.hidden`` proves it), their contact
signals read only their own observation key, and bad options are named.  On SoftGrasp the fingers
keep moving through the contact and the cup survives a whole chunk after the pads first feel it,
where on FragileGrasp the fingers stall and the egg breaks within the chunk; on SoftGrasp the width
changes no observation at all until the pads touch."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.registry import REGISTRY
from moss_plugins.sim.demonstrators import (CONTACT_SIGNALS, CONTROL_HZ, STALL_FRACTION,
                                            TOUCH_N, FingerStall, FragileExpert, make_expert, run_expert)
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.scene import FINGER_HALF_RANGE

CHUNK = 8  # actions the default evaluation executes open loop per chunk


class UnreadableHidden(dict):
    """task.hidden whose values cannot be read by key: the env's info still copies it (dict(h)
    takes the C fast path), an expert's ``hidden["half_width"]`` raises."""

    def __getitem__(self, key):
        raise AssertionError(f"read task.hidden[{key!r}]")

    def get(self, key, default=None):
        raise AssertionError(f"read task.hidden.get({key!r})")


@pytest.fixture(scope="module", params=["FragileGrasp", "SoftGrasp"])
def fragile_env(request):
    env = MossSimEnv(request.param)
    reset_scene = env.task.reset_scene

    def trapped_reset(sim_env):
        reset_scene(sim_env)
        env.task.hidden = UnreadableHidden(env.task.hidden)

    env.task.reset_scene = trapped_reset
    yield env
    env.close()


@pytest.mark.slow  # robosuite episode
def test_the_trap_catches_the_privileged_expert(fragile_env):
    """The privileged expert reads the width at its first action: the trap fires (so the probe
    test below can fail)."""
    with pytest.raises(AssertionError, match="half_width"):
        run_expert(fragile_env, seed=0)


@pytest.mark.slow  # robosuite episodes
@pytest.mark.parametrize("reactive, decide_every", [("proprio", 1), ("tactile", 1), ("tactile", 8)])
def test_probes_never_read_the_hidden_width(fragile_env, reactive, decide_every):
    info = run_expert(fragile_env, seed=0, reactive=reactive, decide_every=decide_every)
    assert info["failure"] != "timeout" and info["steps"] > 20  # a whole episode ran, to its end


def _obs(state=None, tactile=None):
    return {"observation.state": np.zeros(10, np.float32) if state is None else np.asarray(state, np.float32),
            "observation.tactile": np.zeros(30, np.float32) if tactile is None else np.asarray(tactile, np.float32)}


def test_contact_signals_read_their_own_observation_only():
    speeds = FingerStall()  # FragileGrasp's finger step: its thresholds in m/s
    moving = np.zeros(10)
    moving[9] = 1.0  # last executed command: CLOSE
    moving[7:9] = [-2 * speeds.moving_speed, 2 * speeds.moving_speed]  # both fingers closing fast
    starting = moving.copy()
    starting[7:9] = 0.0  # the first CLOSE step: the overdamped fingers have not started
    stalled = moving.copy()
    stalled[7] = 0.5 * speeds.stall_speed
    held = stalled.copy()
    held[9] = 0.0  # holding: slow fingers are no news
    loud = np.full(30, 100.0)  # tactile must not matter to the proprioceptive signal
    stall = CONTACT_SIGNALS["proprio"]()
    assert [stall(_obs(s, loud)) for s in (starting, moving, moving, stalled)] == [False, False, False, True]
    assert not stall(_obs(held)) and not stall(_obs(stalled))  # a new close starts over: not yet moved
    pressed = np.zeros((2, 5, 3))
    pressed[1, :, 1] = 1.5 * TOUCH_N / 5  # one pad, its units' normal axis
    touch = CONTACT_SIGNALS["tactile"]()
    assert not touch(_obs()) and touch(_obs(tactile=pressed.reshape(-1)))
    assert not touch(_obs(stalled, tactile=0.5 * pressed.reshape(-1)))


@pytest.mark.slow  # robosuite episodes
def test_chunked_probe_decides_only_at_chunk_starts(fragile_env):
    """With decide_every=8 the grip command changes from CLOSE to HOLD only on a step t = 8k."""
    switches = []
    for seed in range(4):
        obs, _ = fragile_env.reset(seed=seed)
        probe = make_expert(fragile_env, reactive="tactile", decide_every=8)
        probe.reset()
        commands = []
        for _ in range(fragile_env.horizon):
            action = probe.act(obs)
            commands.append(float(action[6]))
            obs, _, term, trunc, _ = fragile_env.step(action)
            if term or trunc:
                break
        switches += [t for t in range(1, len(commands)) if commands[t - 1] == 1.0 and commands[t] == 0.0]
    assert switches and all(t % 8 == 0 for t in switches), switches


@pytest.mark.parametrize("kwargs, needle", [
    (dict(reactive="force"), "reactive must be one of"),
    (dict(reactive="tactile", blind=True), "blind=True"),
    (dict(reactive="tactile", decide_every=0), "decide_every must be a positive int"),
    (dict(decide_every=8), "needs reactive="),
])
def test_bad_probe_options_are_named(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        FragileExpert(None, **kwargs)  # refused before the env is touched


@pytest.mark.slow  # a robosuite env
def test_probes_exist_only_where_the_expert_has_them():
    env = MossSimEnv("SortByWeight")
    try:
        with pytest.raises(ValueError, match="observability probes.*not 'SortByWeight'"):
            make_expert(env, reactive="tactile")
    finally:
        env.close()


# -- SoftGrasp against FragileGrasp: what the fingers show, how long the egg / cup lasts --------------
def _seed_with(env, large: bool) -> int:
    return next(s for s in range(50) if (env.reset(seed=s)[1]["hidden"]["large"] > 0.5) == large)


def squeeze_until_broken(env, seed: int, steps: int = 60) -> list[dict]:
    """The expert's approach, then CLOSE every step until the object breaks: per step the sampled
    finger speeds (exact), whether tactile feels the touch, the raw tactile, and the pad force."""
    obs, _ = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    while expert.i < 2:  # approach and descend
        obs, *_ = env.step(expert.act(obs))
    frames = []
    for _ in range(steps):
        action = expert.act(obs)
        action[6] = 1.0
        obs, *_ = env.step(action)
        frames.append({"speed": np.abs(env._state()[7:9]),  # the simulator's, without SoftGrasp's measurement noise
                       "touch": CONTACT_SIGNALS["tactile"]()(obs),
                       "raw": env.raw_readings["tactile"].copy(), "force": env.task._pad_normal(env.sim_env, env.task.item_geoms),
                       "broken": env.task.broken})
        if env.task.broken:
            break
    return frames


@pytest.mark.slow  # robosuite episodes on two tasks
@pytest.mark.parametrize("large", [False, True])
def test_soft_grasp_hides_contact_from_the_fingers_and_outlasts_a_chunk(large):
    """Closing on a SoftGrasp cup, the fingers keep their free closing speed (within 5 % of the
    fastest before the touch) until it breaks, and it breaks more than a chunk after the pads first read TOUCH_N; on FragileGrasp the
    fingers stall and the egg breaks within the chunk.  Tactile stays inside its range."""
    bound = REGISTRY.get("modalities", "tactile").range.bounds(30)
    seen = {}
    for task in ("FragileGrasp", "SoftGrasp"):
        env = MossSimEnv(task)
        try:
            frames = squeeze_until_broken(env, _seed_with(env, large))
            free = env.task.grip_speed * FINGER_HALF_RANGE * CONTROL_HZ  # the fingers' free closing speed
        finally:
            env.close()
        assert frames[-1]["broken"], task  # squeezing on breaks every egg and cup
        touch = next(i for i, f in enumerate(frames) if f["touch"])
        stalled = [f["speed"].min() < STALL_FRACTION * free for f in frames[touch:]]
        # against the fastest the fingers closed before the touch (the drive accelerates over ~0.3 s)
        fastest = max(f["speed"].min() for f in frames[:touch])
        change = max(abs(f["speed"].min() / fastest - 1.0) for f in frames[touch:])
        seen[task] = {"window": len(frames) - 1 - touch, "stalled": any(stalled), "speed_change": change}
        assert np.all(np.abs(np.stack([f["raw"] for f in frames])) <= np.asarray(bound)), task
    assert seen["FragileGrasp"]["stalled"] and seen["FragileGrasp"]["window"] < CHUNK, seen
    assert not seen["SoftGrasp"]["stalled"] and seen["SoftGrasp"]["window"] > CHUNK, seen
    assert seen["SoftGrasp"]["speed_change"] < 0.05 < 0.15 < seen["FragileGrasp"]["speed_change"], seen


def _approach(env, seed: int) -> list[np.ndarray]:
    """The expert's actions from reset through the approach and descent (the pads around the object)."""
    obs, _ = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    actions = []
    while expert.i < 2 and len(actions) < 40:
        actions.append(expert.act(obs))
        obs, *_ = env.step(actions[-1])
    return actions


def _replay(env, seed: int, large: bool, actions) -> list[tuple[dict, float]]:
    """One scene with the given class's width (the collision geometry re-sized, as reset does): per
    step the observation and the largest |force| between any gripper geom and the object over the
    step's physics substeps."""
    t, sim_env = env.task, env.sim_env
    env.reset(seed=seed)
    t.set_half_width(sim_env, float(np.mean(t.SIZES[int(large)])))
    sim_env.sim.forward()
    touch = []

    def hook():
        touch.append(float(np.linalg.norm(sim_env.contact_force(t._gripper_geoms(sim_env), t.item_geoms))))

    sim_env.substep_hooks.append(hook)
    try:
        frames = []
        for a in actions:
            touch.clear()
            frames.append((env.step(a)[0], max(touch)))
        return frames
    finally:
        sim_env.substep_hooks.remove(hook)


@pytest.mark.slow  # robosuite episodes
def test_soft_grasp_width_changes_no_observation_until_the_pads_touch():
    """SoftGrasp, one scene, both widths, the same actions (the expert's approach and descent, then
    CLOSE on and on): nothing of the gripper touches either cup before the pads close on the large
    one, and until then every observation key agrees to 1e-5 (not bitwise: once a pad comes within
    the contact margin of the large cup, the zero-force contact changes the solver's iterations,
    ~1e-7 on the arm; round 5's egg differed by 3 mm here)."""
    env = MossSimEnv("SoftGrasp")
    try:
        seed = _seed_with(env, large=False)
        approach = _approach(env, seed)
        actions = approach + [np.r_[np.zeros(6), 1.0]] * 40  # hold the arm still, close
        small, large = _replay(env, seed, False, actions), _replay(env, seed, True, actions)
    finally:
        env.close()
    touch = next(i for i, (_, f) in enumerate(large) if f > 0)
    assert touch >= len(approach), "the gripper touched the large cup before the close"
    assert all(f == 0 for _, f in small[:touch])
    for (a, _), (b, _) in zip(small[:touch], large[:touch]):
        for key in ("observation.state", "observation.environment_state", "observation.tactile"):
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-5, err_msg=key)


@pytest.mark.slow  # robosuite episodes
def test_fragile_grasp_width_stays_out_of_state_through_the_approach():
    """FragileGrasp (the decisive run's task, kept as it was) only within 1e-3 / 2e-3: the palm
    strikes the top of a large egg in the descent and nudges it (docs/simulation.md, round 6)."""
    env = MossSimEnv("FragileGrasp")
    try:
        seed = _seed_with(env, large=False)
        actions = _approach(env, seed)
        small, large = _replay(env, seed, False, actions), _replay(env, seed, True, actions)
    finally:
        env.close()
    assert len(actions) > 5
    for (a, _), (b, _) in zip(small, large):
        assert np.abs(a["observation.state"] - b["observation.state"]).max() < 1e-3
        assert np.abs(a["observation.environment_state"] - b["observation.environment_state"]).max() < 2e-3
        assert np.abs(b["observation.tactile"]).max() == 0.0  # the pads have not touched either egg


@pytest.mark.slow  # robosuite episodes: 4 seeds x 4 policies
def test_soft_grasp_separates_expert_blind_and_the_probes():
    """Privileged expert succeeds; the blind twin fails exactly when it guesses the size class wrong;
    the proprioceptive probe crushes every cup; the tactile probe deciding once per chunk succeeds.
    Seeds: large / blind right, small / right, large / wrong, small / wrong."""
    env = MossSimEnv("SoftGrasp")
    try:
        for seed in (0, 1, 2, 23):
            assert run_expert(env, seed)["success"], seed
            blind = run_expert(env, seed, blind=True)
            guessed_large = bool(np.random.default_rng([seed, 7919]).integers(2))  # the blind twin's own stream
            assert blind["success"] == (guessed_large == (blind["hidden"]["large"] > 0.5)), (seed, blind)
            if not blind["success"]:
                assert blind["failure"] in env.task.decision_failures
            assert run_expert(env, seed, reactive="proprio")["failure"] == "broken", seed
            assert run_expert(env, seed, reactive="tactile", decide_every=CHUNK)["success"], seed
    finally:
        env.close()


@pytest.mark.slow  # robosuite envs
def test_soft_grasp_observes_with_measurement_noise_the_other_tasks_exactly():
    """SoftGrasp adds its STATE_NOISE / OBJECT_NOISE to what the policy sees (the same noise for the
    same seed, a unit quaternion, eef minus object consistent with the noisy object); the other
    tasks observe the simulator's state exactly."""
    env = MossSimEnv("SoftGrasp")
    try:
        first = env.reset(seed=0)[0]
        again = env.reset(seed=0)[0]
        exact_state, exact_env = env._state(), env.task.environment_state(env.sim_env)
        other = env.reset(seed=1)[0]
    finally:
        env.close()
    for key in ("observation.state", "observation.environment_state"):
        np.testing.assert_array_equal(first[key], again[key])
    s, e = first["observation.state"], first["observation.environment_state"]
    assert 0 < np.abs(s[6:9] - exact_state[6:9]).max() < 5 * 5e-4 and np.array_equal(s[:6], exact_state[:6])
    assert 0 < np.abs(e[:3] - exact_env[:3]).max() < 5 * 5e-4
    assert abs(np.linalg.norm(e[3:7]) - 1.0) < 1e-6
    np.testing.assert_allclose(e[:3] + e[7:10], exact_env[:3] + exact_env[7:10], atol=1e-6)  # the eef itself is exact
    assert not np.array_equal(other["observation.state"][6:9], s[6:9])
    env = MossSimEnv("SortByWeight")
    try:
        obs = env.reset(seed=0)[0]
        np.testing.assert_array_equal(obs["observation.state"], env._state())
        np.testing.assert_array_equal(obs["observation.environment_state"], env.task.environment_state(env.sim_env))
    finally:
        env.close()
