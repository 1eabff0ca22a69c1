"""moss_plugins.sim.testing.check_sensor_adapter in real robosuite demonstrator episodes: the
built-in adapters pass; throwaway plugins with a broken adapter each fail with one
AssertionError that says what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec
from moss_plugins.sim.sensors.adapter import SensorAdapter
from moss_plugins.sim.testing import check_sensor_adapter, run_demonstration, sim_env


class EefHeight(SensorAdapter):
    """A sound throwaway adapter: the end effector's height above the table, on 4 channels (m)."""

    dim = 4

    def read(self):
        return np.full(self.dim, self.env.eef_pos[2] - self.env.table_offset[2], dtype=np.float32)


class WrongDim(EefHeight):
    dim = 3

    def read(self):
        return super().read()[:3]


class ShortReading(EefHeight):
    """Declares dim 4 but reads 3 channels."""

    def read(self):
        return super().read()[:3]


class PadForceOnWrongGeoms(SensorAdapter):
    """A pad force sensor looking at the robot's base link instead of the finger pads: zeros, always."""

    dim = 4

    def reset(self):
        super().reset()
        self.geoms = {self.env.sim.model.geom_name2id("robot0_link0_collision")}

    def read(self):
        return np.r_[self.env.contact_force(self.geoms), 0.0].astype(np.float32)


class Constant(EefHeight):
    def read(self):
        return np.ones(self.dim, dtype=np.float32)


class Float64(EefHeight):
    def read(self):
        return super().read().astype(np.float64)


class LowestSoFar(EefHeight):
    """A running minimum whose reset() forgets to clear it."""

    def __init__(self, env):
        super().__init__(env)
        self.lowest = None

    def read(self):
        now = super().read()
        self.lowest = now if self.lowest is None else np.minimum(self.lowest, now)
        return self.lowest


class SubstepNeverCalled(EefHeight):
    """Overrides substep() but leaves average_substeps False: the env never calls it."""

    def substep(self):
        pass


def _spec(adapter: type, name: str = "probe", **kwargs) -> ModalitySpec:
    return ModalitySpec(name=name, dim=4, sensors={"robosuite": f"{__name__}:{adapter.__name__}"}, **kwargs)


def _message(spec, **kwargs) -> str:
    with pytest.raises(AssertionError) as caught:
        check_sensor_adapter(spec, **kwargs)
    return str(caught.value)


@pytest.mark.slow  # robosuite episodes of the kit's check
@pytest.mark.parametrize("name", ["tactile", "torque", "wrench"])
def test_builtin_adapters_pass(name):
    check_sensor_adapter(REGISTRY.get("modalities", name), task="SortByWeight", seed=0)


def test_force_has_no_robosuite_adapter_and_says_so():
    msg = _message("force")
    assert msg == "modality 'force' has no sensor adapter for 'robosuite'; it has: (none)"


@pytest.mark.slow  # robosuite episodes of the kit's check
def test_a_sound_throwaway_adapter_passes():
    check_sensor_adapter(_spec(EefHeight), task="BoardWipe", seed=1)


def test_wrong_dim_is_named():
    msg = _message(_spec(WrongDim))
    assert msg == "modality 'probe': adapter WrongDim has dim 3, the modality spec declares dim 4"


def test_reading_of_the_wrong_size_is_named():
    msg = _message(_spec(ShortReading))
    assert "modality 'probe': adapter ShortReading: read() returned shape (3,) at frame 0, expected (4,) (dim)" == msg


@pytest.mark.slow  # a demonstrator episode (the instant failures above and the sound adapter stay fast)
def test_zeros_on_contact_are_named():
    msg = _message(_spec(PadForceOnWrongGeoms))
    assert msg.startswith("modality 'probe': adapter PadForceOnWrongGeoms reads all zeros on contact")
    assert "SortByWeight demonstrator episode (seed 0)" in msg


@pytest.mark.slow  # a demonstrator episode (the instant failures above and the sound adapter stay fast)
def test_a_reading_that_never_changes_is_named():
    msg = _message(_spec(Constant))
    assert "adapter Constant does not react to contact or approach" in msg


def test_float64_is_named():
    msg = _message(_spec(Float64))
    assert "read() returned dtype float64 at frame 0, expected float32" in msg


@pytest.mark.slow  # a demonstrator episode (the instant failures above and the sound adapter stay fast)
def test_reset_that_keeps_state_is_named():
    msg = _message(_spec(LowestSoFar))
    assert "adapter LowestSoFar: reset() does not restore a fresh adapter's state" in msg


def test_substep_the_env_never_calls_is_named():
    msg = _message(_spec(SubstepNeverCalled))
    assert "overrides substep() but average_substeps is False" in msg


class Saturation:
    """Stands in for moss_core.specs.SensorRange: each channel clips at +-saturation."""

    def __init__(self, saturation, units=""):
        self.saturation, self.units = saturation, units


def _ranged(spec: ModalitySpec, saturation: float) -> ModalitySpec:
    object.__setattr__(spec, "range", Saturation(saturation, spec.units))  # with or without a range field
    return spec


@pytest.mark.slow  # a demonstrator episode (the instant failures above and the sound adapter stay fast)
def test_a_reading_mostly_beyond_its_range_is_named():
    spec = _ranged(_spec(EefHeight, units="m", channel_names=("a", "b", "c", "d")), 0.01)  # the eef stays > 1 cm up
    msg = _message(spec)
    assert "adapter EefHeight: channel 0 (a) is beyond spec.range [-0.01, 0.01] in 100% of the frames" in msg
    assert "check the reading's units or the range" in msg


@pytest.mark.slow  # a demonstrator episode; the pass path stays fast in test_a_sound_throwaway_adapter_passes
def test_a_range_the_readings_fit_passes():
    check_sensor_adapter(_ranged(_spec(EefHeight, units="m"), 0.5))


@pytest.mark.slow  # robosuite episode
def test_demonstration_flags_contact_and_sim_env_takes_an_uninstalled_spec():
    spec = _spec(EefHeight, name="eef_height")
    with sim_env("SortByWeight", [spec]) as env:
        episode = run_demonstration(env, seed=0)
        assert "eef_height" in REGISTRY.names("modalities")
    assert "eef_height" not in REGISTRY.names("modalities")  # registered for the env's lifetime only
    assert len(episode.observations) == len(episode.actions) + 1 == len(episode.contact)
    assert episode.info["success"] and episode.contact.any() and not episode.contact[0]
    height = episode.readings("eef_height")[:, 0]
    tactile = np.abs(episode.readings("tactile")).sum(axis=1)
    assert (tactile[episode.contact] > 0).mean() > 0.8 and (tactile[~episode.contact] == 0).mean() > 0.8
    assert height[episode.contact].max() < height[0]  # contact happens below where the episode starts
