"""Sensor adapters on real robosuite episodes: dims, physical plausibility, third-party adapters."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.demonstrators import make_expert
from moss_plugins.sim.sensors.adapter import SensorAdapter


class ProximitySensor(SensorAdapter):
    """A third-party adapter: distance from the eef to the task object, and its direction."""

    dim = 4

    def read(self):
        pos, _ = self.env.task.object_pose(self.env)
        d = pos - self.env.eef_pos
        return np.r_[np.linalg.norm(d), d].astype(np.float32)


@pytest.fixture(scope="module")
def sort_env():
    env = MossSimEnv("SortByWeight")
    yield env
    env.close()


def _run_until(env, seed, phase, heavy=None, steps=80):
    """Expert episode up to (the last frame of) waypoint ``phase``; returns the list of observations."""
    obs, _ = env.reset(seed=seed)
    task = env.task
    if heavy is not None:  # pin the hidden mass, same scene otherwise
        m = task.HEAVY if heavy else task.LIGHT
        env.sim_env.sim.model.body_mass[task.object_body_id] = m
        task.hidden = {"mass": m, "heavy": float(heavy)}
    ex = make_expert(env)
    ex.reset()
    seen = [obs]
    for _ in range(steps):
        obs, *_ = env.step(ex.act(obs))
        if ex.i > phase:
            break
        seen.append(obs)
    return seen


def test_every_builtin_modality_has_declared_dim(sort_env):
    emb = REGISTRY.get("embodiments", "robosuite_panda")
    obs, _ = sort_env.reset(seed=0)
    for name in emb.sensors:
        spec = REGISTRY.get("modalities", name)
        assert obs[spec.key].shape == (spec.dim,) == (emb.sensors[name].dim,)
        assert obs[spec.key].dtype == np.float32
        assert sort_env.observation_space[spec.key].contains(obs[spec.key])


@pytest.mark.slow  # robosuite episodes
def test_tactile_zero_in_free_space_and_rises_on_grasp(sort_env):
    frames = _run_until(sort_env, seed=0, phase=3)  # approach, descend, close, lift and hold
    free = frames[3]["observation.tactile"]
    held = frames[-1]["observation.tactile"].reshape(2, 5, 3)
    assert np.abs(free).max() == 0.0
    per_pad = np.abs(held).sum(axis=(1, 2))
    assert (per_pad > 5.0).all(), per_pad  # both pads squeeze the block
    # the pads face each other: their normal forces (the largest component) have opposite signs
    axis = int(np.argmax(np.abs(held).sum(axis=(0, 1))))
    assert np.sign(held[0, :, axis].sum()) == -np.sign(held[1, :, axis].sum())


@pytest.mark.slow  # robosuite episodes
def test_torque_and_wrench_tell_mass_while_state_does_not(sort_env):
    light = _run_until(sort_env, seed=0, phase=3, heavy=False)[-1]
    heavy = _run_until(sort_env, seed=0, phase=3, heavy=True)[-1]
    d_tau = np.abs(light["observation.torque"] - heavy["observation.torque"])
    assert d_tau[1] > 1.0 and d_tau[3] > 0.5, d_tau  # shoulder (joint 2) and elbow (joint 4), N m
    d_fz = abs(light["observation.wrench"][2] - heavy["observation.wrench"][2])
    assert d_fz > 0.5 * 9.81 * (0.5 - 0.1) * 0.8, d_fz  # ~ the extra weight, N
    # the leak guard: the stiff OSC keeps the sag far below the visible randomisation (1 cm)
    assert np.abs(light["observation.state"][:3] - heavy["observation.state"][:3]).max() < 1e-3
    assert np.abs(light["observation.environment_state"][:3] - heavy["observation.environment_state"][:3]).max() < 1.5e-3


@pytest.mark.slow  # robosuite episodes
def test_wrench_sees_the_board():
    env = MossSimEnv("BoardWipe")
    try:
        frames = _run_until(env, seed=1, phase=3, steps=60)  # touch down, then sweep
        free, pressing = frames[3]["observation.wrench"], frames[-1]["observation.wrench"]
        assert np.linalg.norm(pressing[:3] - free[:3]) > 5.0
        assert env.task.peak_force > env.task.MIN_N  # control-step mean of the contact force
    finally:
        env.close()


def test_third_party_modality_with_own_adapter():
    spec = ModalitySpec(name="proximity", dim=4, sensors={"robosuite": f"{__name__}:ProximitySensor"})
    REGISTRY.register("modalities", "proximity", spec)
    try:
        env = MossSimEnv("SortByWeight", modalities=("proximity",))
        obs, _ = env.reset(seed=0)
        assert obs["observation.proximity"].shape == (4,)
        assert obs["observation.proximity"][0] == pytest.approx(np.linalg.norm(obs["observation.proximity"][1:]), rel=1e-5)
        assert "observation.tactile" in obs  # the embodiment's own sensors stay
        env.close()
    finally:
        REGISTRY.unregister("modalities", "proximity")


def test_adapter_dim_mismatch_is_named():
    class Bad(ProximitySensor):
        dim = 3

    import sys

    sys.modules[__name__].Bad = Bad
    REGISTRY.register("modalities", "badprox", ModalitySpec(name="badprox", dim=4, sensors={"robosuite": f"{__name__}:Bad"}))
    try:
        with pytest.raises(ValueError, match="badprox.*dim 3.*4"):
            MossSimEnv("SortByWeight", modalities=("badprox",))
    finally:
        REGISTRY.unregister("modalities", "badprox")
