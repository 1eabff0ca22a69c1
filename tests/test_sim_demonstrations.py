"""Demonstrations an imitator can follow: releases visible in the state, per-task DART noise
as ``moss collect``'s default.  Fast: a few expert episodes, no training."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.data.lerobot import LeRobotDataset
from moss_plugins.sim.collect import collect
from moss_plugins.sim.demonstrators import run_expert
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.tasks import TASKS



@pytest.mark.parametrize("task", ["SortByWeight", "FragileGrasp"])
def test_an_expert_release_is_visible_in_the_state_within_a_few_steps(task):
    """The experts squeeze to a target and hold, so the first OPEN command lets go within 4 steps:
    the fingers move (observation.state's opening, index 6) or the object is free (the episode
    ends in success); a squeeze to the gripper's end stop would hold on for ~11 steps while
    OPEN is commanded, a release an imitator cannot see."""
    env = MossSimEnv(task)
    try:
        frames = []
        info = run_expert(env, seed=3, on_frame=lambda obs, a: frames.append((obs["observation.state"][6], a[6])))
    finally:
        env.close()
    assert info["success"]
    opening = np.array([f[0] for f in frames])
    grip = np.array([f[1] for f in frames])
    closed_once = np.flatnonzero(grip > 0.5)[0]
    release = closed_once + np.flatnonzero(grip[closed_once:] < -0.5)[0]
    let_go = len(frames) - 1 <= release + 4 or opening[release + 4] - opening[release] > 0.001
    assert let_go, (len(frames) - release, opening[release:release + 12])



def test_collect_defaults_to_each_tasks_demo_noise(tmp_path):
    """No action_noise: the task's demo_action_noise; a noise-free task records exactly the clean
    demonstration, a noisy one records other states than the clean one from the same seed."""
    for task in ("BoardWipe", "SortByWeight"):
        states = {}
        for name, noise in (("default", None), ("clean", 0.0)):
            collect(task, 1, tmp_path / f"{task}_{name}", seed=4, action_noise=noise)
            states[name] = LeRobotDataset(tmp_path / f"{task}_{name}").arrays["observation.state"]
        same = states["default"].shape == states["clean"].shape and np.array_equal(states["default"], states["clean"])
        assert same == (TASKS[task].demo_action_noise == 0.0), task
