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


def _noisy_demonstration(task: str, **kw):
    """One expert episode (seed 0) with the task's DART noise -> (info, [(last grip command in the
    state, expert action)] per frame, [whether the executed translation differed from the expert's])."""
    from moss_plugins.sim.demonstrators import run_expert
    from moss_plugins.sim.env import MossSimEnv

    env = MossSimEnv(task)
    frames, executed = [], []
    step = env.step

    def recording_step(action):  # what the env executed, noise included
        executed.append(np.asarray(action, np.float32).copy())
        return step(action)

    env.step = recording_step
    try:
        info = run_expert(env, seed=0, on_frame=lambda obs, a: frames.append((obs["observation.state"][9], a.copy())),
                          action_noise=TASKS[task].demo_action_noise, **kw)
    finally:
        env.close()
    return info, frames, [not np.allclose(e[:3], a[:3]) for e, (_, a) in zip(executed, frames)]


@pytest.mark.slow  # a robosuite episode
def test_soft_grasp_demonstrations_are_quiet_at_the_cup_and_lift_once_hold_shows():
    """SoftGrasp's noisy demonstration: no DART noise while the expert descends to the cup and
    closes on it, noise before and after; the expert lifts the step its HOLD shows in the state."""
    from moss_plugins.sim.demonstrators import HOLD

    info, frames, noisy = _noisy_demonstration("SoftGrasp")
    assert info["success"]
    quiet = [i for i, n in enumerate(noisy) if not n]
    assert noisy[0] and quiet and noisy[quiet[-1] + 1]  # noise, then one quiet stretch, then noise again
    assert quiet == list(range(quiet[0], quiet[-1] + 1)) and len(quiet) > 20  # the descent and the whole close
    grips = [a[6] for _, a in frames]
    hold = next(i for i in range(quiet[0], len(frames)) if grips[i] == HOLD and grips[i - 1] != HOLD)
    assert frames[hold + 1][0] == HOLD and frames[hold + 1][1][2] > 0  # HOLD observed: the next action lifts


@pytest.mark.slow  # three robosuite episodes
def test_quiet_at_object_overrides_the_tasks_own_for_one_expert_only():
    """FragileGrasp's demonstrations are noisy at the egg by default; quiet_at_object=True gives them
    SoftGrasp's quiet descent and close, False takes it from SoftGrasp's, and the expert classes
    keep their defaults."""
    from moss_plugins.sim.demonstrators import FragileExpert, SoftGraspExpert

    def quiet_frames(task, **kw):
        info, _, noisy = _noisy_demonstration(task, **kw)
        return info["success"], [i for i, n in enumerate(noisy) if not n]

    assert quiet_frames("FragileGrasp") == (True, [])
    ok, quiet = quiet_frames("FragileGrasp", quiet_at_object=True)
    assert ok and quiet == list(range(quiet[0], quiet[-1] + 1)) and len(quiet) >= FragileExpert.CLOSE_WAIT  # descent + close
    assert quiet_frames("SoftGrasp", quiet_at_object=False)[1] == []  # (the noise at the cup may break it: why it is quiet)
    assert FragileExpert.QUIET_AT_THE_OBJECT is False and SoftGraspExpert.QUIET_AT_THE_OBJECT is True


def test_quiet_at_object_is_refused_where_the_expert_has_no_grasp(tmp_path):
    with pytest.raises(ValueError, match="quiet_at_object exists for FragileGrasp, SoftGrasp, not 'SortByWeight'"):
        collect("SortByWeight", 1, tmp_path / "d", quiet_at_object=True)
    assert not (tmp_path / "d").exists()  # refused before anything is written
