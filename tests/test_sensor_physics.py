"""Simulated sensors read like devices: forces bounded by what the gripper can exert, saturation
as declared by ``ModalitySpec.range``, and adapter failures named in one line."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec, SensorRange, SpecError
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.demonstrators import make_expert
from moss_plugins.sim.sensors.adapter import SensorAdapter, SensorAdapterError


def finger_force_limit(env) -> float:
    """Largest force (N) a Panda finger actuator can exert, from the compiled model."""
    m = env.sim_env.sim.model
    ids = [m.actuator_name2id(n) for n in env.sim_env.robot.gripper["right"].actuators]
    return float(np.abs(m.actuator_forcerange[ids]).max())


@pytest.fixture(scope="module")
def sort_env():
    env = MossSimEnv("SortByWeight")
    yield env
    env.close()


@pytest.mark.slow  # robosuite episode: grasp, lift, hold
def test_held_block_never_reads_more_than_twice_the_finger_force(sort_env):
    """Every frame in which the block hangs in the grip (held still after the lift, then carried):
    no tactile unit reads more than 2x what a finger actuator can push, before saturation.
    (Sampled between mj_step1 and mj_step2, single units read 1.5 kN here.)"""
    env, limit = sort_env, finger_force_limit(sort_env)
    task = env.task
    held, frames, saturated = [], 0, 0
    bound = np.asarray(REGISTRY.get("modalities", "tactile").range.bounds(30))
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        ex = make_expert(env)
        ex.reset()
        for _ in range(env.horizon):
            obs, _, term, trunc, _ = env.step(ex.act(obs))
            frames += 1
            saturated += bool(np.any(np.abs(obs["observation.tactile"]) >= bound))
            block_z = obs["observation.environment_state"][2]
            lifted = block_z > 0.8 + task.HALF + 0.01
            gripped = np.linalg.norm(env.sim_env.contact_force(task._gripper_geoms(env.sim_env), task.block_geoms)) > 0
            if lifted and gripped:
                held.append(env.raw_readings["tactile"].reshape(10, 3))  # before saturation
            if term or trunc:
                break
    assert len(held) >= 10, f"only {len(held)} held frames"
    per_unit = np.linalg.norm(np.stack(held), axis=-1)  # [T, units] |f| per unit, N
    assert per_unit.max() <= 2 * limit, (per_unit.max(), limit)
    # the grip shows: each pad carries a force while the block hangs in it
    assert (per_unit.reshape(-1, 2, 5).sum(-1) > 1.0).all()
    assert saturated / frames < 0.05, f"{saturated}/{frames} frames at saturation"


class Loud(SensorAdapter):
    dim = 3

    def read(self):
        return np.array([100.0, -100.0, 1.0], dtype=np.float32)


class Faulty(SensorAdapter):
    dim = 2

    def read(self):
        raise RuntimeError("bus timeout")


def test_range_saturates_the_reading_and_keeps_the_raw_one():
    import sys

    sys.modules[__name__].Loud = Loud
    spec = ModalitySpec(name="loud", dim=3, units="N", sensors={"robosuite": f"{__name__}:Loud"},
                        range=SensorRange((5.0, 50.0, 2.0), "N"))
    REGISTRY.register("modalities", "loud", spec)
    try:
        env = MossSimEnv("SortByWeight", modalities=("loud",))
        obs, _ = env.reset(seed=0)
        np.testing.assert_array_equal(obs["observation.loud"], [5.0, -50.0, 1.0])
        np.testing.assert_array_equal(env.raw_readings["loud"], [100.0, -100.0, 1.0])
        env.close()
    finally:
        REGISTRY.unregister("modalities", "loud")


@pytest.mark.parametrize("bad, needle", [
    (SensorRange(1.0, "N m"), "range units 'N m' differ from units 'N'"),
    (SensorRange((1.0, 2.0), "N"), "2 saturation values for dim 3"),
    ((1.0, 2.0), "range must be a SensorRange"),
])
def test_bad_range_is_named(bad, needle):
    with pytest.raises(SpecError, match=needle):
        ModalitySpec(name="x", dim=3, units="N", range=bad)


@pytest.mark.parametrize("value", [0.0, -1.0, (), (1.0, -2.0), True, "10"])
def test_saturation_must_be_positive(value):
    with pytest.raises(SpecError, match="saturation must be a positive number"):
        SensorRange(value)


def test_raising_adapter_is_one_error_naming_modality_and_adapter():
    import sys

    sys.modules[__name__].Faulty = Faulty
    REGISTRY.register("modalities", "faulty", ModalitySpec(name="faulty", dim=2, sensors={"robosuite": f"{__name__}:Faulty"}),
                      package="moss-faulty")
    try:
        env = MossSimEnv("SortByWeight", modalities=("faulty",))
        with pytest.raises(SensorAdapterError, match=r"modality 'faulty' \(package moss-faulty.*Faulty\) raised in read\(\): "
                                                     r"RuntimeError: bus timeout"):
            env.reset(seed=0)
        env.close()
    finally:
        REGISTRY.unregister("modalities", "faulty")


def test_modality_without_robosuite_adapter_is_named():
    REGISTRY.register("modalities", "sonar", ModalitySpec(name="sonar", dim=2))
    try:
        with pytest.raises(SensorAdapterError, match="modality 'sonar'.*no 'robosuite' sensor adapter"):
            MossSimEnv("SortByWeight", modalities=("sonar",))
    finally:
        REGISTRY.unregister("modalities", "sonar")


def test_env_refuses_an_embodiment_it_cannot_simulate():
    with pytest.raises(SensorAdapterError, match="embodiment 'franka' has family 'real'"):
        MossSimEnv("SortByWeight", embodiment="franka")
