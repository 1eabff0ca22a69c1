"""The gymnasium side of the sim suite: check_env, registration, experts, leaks, failures."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import moss_plugins.sim  # noqa: F401  (registers moss/<Task>-v0)
from moss_plugins.sim.env import MossSimEnv, make_task
from moss_plugins.sim.demonstrators import make_expert, run_expert
from moss_plugins.sim.tasks import FAILURES, TASKS


@pytest.fixture(scope="module", params=sorted(TASKS))
def env(request):
    e = MossSimEnv(request.param)
    yield e
    e.close()


def test_check_env_passes(env):
    check_env(env, skip_render_check=True)


@pytest.mark.slow  # robosuite episodes: two expert runs per task
def test_expert_succeeds_and_info_is_complete(env):
    for seed in (0, 1):
        info = run_expert(env, seed=seed)
        assert info["success"] and info["failure"] == "", (env.task_name, seed, info)
        assert set(env.task.hidden_names) <= set(info["hidden"])
        limit = 130 if env.task_name == "SoftGrasp" else 110  # SoftGrasp's fingers close 4x slower
        assert info["steps"] <= env.horizon <= limit  # short episodes: <= 5.5 s at 20 Hz (SoftGrasp 6.5 s)


def test_hidden_value_is_not_in_environment_state(env):
    """Two episodes from one seed that differ only in the hidden value look the same at reset."""
    def exact():  # the simulator's values, without a task's measurement noise (SoftGrasp)
        return env._state(), env.task.environment_state(env.sim_env)

    info_a = env.reset(seed=3)[1]
    state_a, env_a = exact()
    name = env.task.hidden_names[0]
    for other in range(4, 40):  # a seed whose hidden value differs
        info_b = env.reset(seed=other)[1]
        if info_b["hidden"][name] != info_a["hidden"][name]:
            break
    state_b, env_b = exact()
    # the robot starts identically; the object's height and orientation must not depend on the hidden
    # value (the egg's offset collision ellipsoid, the board's drawn pose); only xy is randomised
    assert np.abs(state_a - state_b).max() < 1e-3
    assert np.abs(env_a[2:7] - env_b[2:7]).max() < 2e-3


def test_state_tells_releasing_from_holding():
    """After a long CLOSE on the block the finger target sits past the contact, so the first OPEN
    steps leave the opening unchanged; the last gripper command in the state (channel 9, after the
    dead band) shows the release at once, and reads the command the gripper acted on."""
    env = MossSimEnv("SortByWeight")
    try:
        obs, _ = env.reset(seed=0)
        assert obs["observation.state"][9] == 0.0  # no command yet
        expert = make_expert(env, seed=0)
        expert.reset()
        while expert.i < 3:  # down to the block and through the 11-step close
            obs, *_ = env.step(expert.act(obs))
        for _ in range(15):  # keep squeezing: the finger target runs to its end stop
            obs, *_ = env.step(np.r_[np.zeros(6), 1.0])
        held = obs["observation.state"]
        assert held[9] == 1.0
        obs, *_ = env.step(np.r_[np.zeros(6), -0.8])  # an OPEN past the dead band
        assert obs["observation.state"][9] == -1.0
        assert abs(obs["observation.state"][6] - held[6]) < 1e-4  # the opening has not moved yet
        obs, *_ = env.step(np.r_[np.zeros(6), 0.3])  # inside the dead band: hold
        assert obs["observation.state"][9] == 0.0
    finally:
        env.close()


@pytest.mark.slow  # robosuite episodes
def test_blind_expert_fails_when_it_guesses_wrong():
    env = MossSimEnv("SortByWeight")
    try:
        for seed in range(6):
            obs, info = env.reset(seed=seed)
            ex = make_expert(env, blind=True, seed=[seed, 7919])
            ex.reset()
            for _ in range(env.horizon):
                obs, _, term, trunc, info = env.step(ex.act(obs))
                if term or trunc:
                    break
            guessed_heavy = ex.plan[-1].pos[1] < 0
            truly_heavy = info["hidden"]["heavy"] > 0.5
            assert info["success"] == (guessed_heavy == truly_heavy)
            assert info["failure"] in FAILURES
            if not info["success"]:
                assert info["failure"] == "wrong_side"
    finally:
        env.close()


def test_gym_make_by_id_and_by_module_path():
    e1 = gym.make("moss/BoardWipe-v0")
    e2 = gym.make("moss_plugins.sim:moss/BoardWipe-v0")
    try:
        o1, _ = e1.reset(seed=5)
        o2, _ = e2.reset(seed=5)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
    finally:
        e1.close()
        e2.close()


def test_unknown_task_names_the_known_ones():
    with pytest.raises(KeyError, match="known tasks: BoardWipe, FragileGrasp, SoftGrasp, SortByWeight.*did you mean 'SortByWeight'"):
        make_task("SortByWieght")


@pytest.mark.slow  # robosuite offscreen rendering
def test_rendered_frames_when_offscreen_gl_works():
    try:
        env = MossSimEnv("SortByWeight", render=True, camera_size=32)
    except Exception as exc:  # no EGL / OSMesa on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    try:
        obs, _ = env.reset(seed=0)
        img = obs["observation.images.agentview"]
        assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 1.0
    finally:
        env.close()
