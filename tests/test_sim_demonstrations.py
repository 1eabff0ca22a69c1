"""Demonstrations: per-task DART noise as ``moss collect``'s default.  Fast: two expert
episodes per task, no training."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.data.lerobot import LeRobotDataset
from moss_plugins.sim.collect import collect
from moss_plugins.sim.tasks import TASKS



@pytest.mark.slow  # robosuite episodes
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
