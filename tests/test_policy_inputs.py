"""predict_action checks every input (key, size, finiteness) before any state changes, and a
dead sensor's reading never reaches the math; normalisation stats are checked too."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moss_core.data.lerobot import DatasetError, LeRobotDataset
from moss_core.data.normalize import Normalizer
from moss_core.data.synthetic import write_synthetic
from moss_core.policy import MossPolicy, ObservationError
from moss_core.recipe import train

OV = ["expert_overrides={horizon = 4}", "batch_size=4", "stage1.steps=1", "stage2.steps=1", "checkpoint_every=100",
      "modalities=torque"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("p")
    data = write_synthetic(root / "syn", modalities=("torque",), episodes=2, length=10)
    out = train("sim_pi0_small", data, root / "run", OV)
    return LeRobotDataset(data), out


def obs_at(ds, row):
    return {k: ds.arrays[k][row].copy() for k in ("observation.state", "observation.torque",
                                                  "observation.environment_state")}


def test_wrong_sizes_name_the_key(setup):
    ds, out = setup
    policy = MossPolicy.from_checkpoint(out)
    obs = obs_at(ds, 0)
    with pytest.raises(ObservationError, match=r"'observation.torque' has 1 values.*expects 7"):
        policy.predict_action({**obs, "observation.torque": [0.5]})
    with pytest.raises(ObservationError, match=r"'observation.state' has 1 values"):
        policy.predict_action({**obs, "observation.state": 0.1})
    with pytest.raises(ObservationError, match=r"'observation.environment_state' has 5 values"):
        policy.predict_action({**obs, "observation.environment_state": np.zeros(5)})
    with pytest.raises(ObservationError, match=r"'observation.torque' is not numeric"):
        policy.predict_action({**obs, "observation.torque": "seven"})


def test_nan_inputs_are_refused_and_do_not_poison_the_window(setup):
    ds, out = setup
    clean, poisoned = MossPolicy.from_checkpoint(out), MossPolicy.from_checkpoint(out)
    for row in range(3):
        obs = obs_at(ds, row)
        bad = {**obs, "observation.torque": np.where(np.arange(7) == 2, np.nan, obs["observation.torque"])}
        with pytest.raises(ObservationError, match=r"'observation.torque' holds NaN/inf at channel\(s\) \[2\]"):
            poisoned.predict_action(bad)
        with pytest.raises(ObservationError, match="observation.state"):
            poisoned.predict_action({**obs, "observation.state": np.full_like(obs["observation.state"], np.inf)})
        a, b = clean.predict_action(obs).actions, poisoned.predict_action(obs).actions
        assert np.isfinite(b).all()
        np.testing.assert_array_equal(a, b)  # the refused frames left no trace in the past window


def test_a_dead_sensors_nan_reading_is_harmless(setup):
    ds, out = setup
    p1, p2 = MossPolicy.from_checkpoint(out), MossPolicy.from_checkpoint(out)
    obs = obs_at(ds, 0)
    nan = p1.predict_action({**obs, "observation.torque": np.full(7, np.nan)}, dead=("torque",)).actions
    absent = p2.predict_action({k: v for k, v in obs.items() if k != "observation.torque"}, dead=("torque",)).actions
    assert np.isfinite(nan).all()
    np.testing.assert_array_equal(nan, absent)


def test_nan_stats_are_refused_naming_key_and_file(tmp_path):
    data = write_synthetic(tmp_path / "syn", modalities=("torque",), episodes=2, length=10)
    stats = json.loads((data / "meta/stats.json").read_text())
    stats["observation.torque"]["std"][3] = float("nan")
    info = json.loads((data / "meta/info.json").read_text())
    info.pop("moss_stats_sha256", None)  # as if edited or written by another tool
    (data / "meta/info.json").write_text(json.dumps(info))
    (data / "meta/stats.json").write_text(json.dumps(stats))
    with pytest.raises(DatasetError, match=r"stats.json: 'observation.torque' std holds nan at channel 3"):
        train("sim_pi0_small", data, tmp_path / "run", OV)
    assert not (tmp_path / "run").exists()
    with pytest.raises(DatasetError, match="'action' std holds -1"):
        Normalizer({"action": {"mean": [0.0], "std": [-1.0], "min": [0.0], "max": [1.0]}}, {"action": "mean_std"})


def test_prefix_inpainting_keeps_committed_actions_and_an_empty_prefix_changes_nothing(setup):
    """pi0's noise_at_one flow: no prefix (or k = 0) samples exactly as before; a prefix comes back
    as the chunk's first k actions (un-normalised); a malformed prefix is one error naming it."""
    ds, out = setup
    policy = MossPolicy.from_checkpoint(out)
    obs = obs_at(ds, 3)
    policy.reset(seed=5)
    plain = policy.predict_action(obs).actions
    policy.reset(seed=5)
    assert np.array_equal(policy.predict_action(obs, prefix=np.zeros((0, plain.shape[1]), np.float32)).actions, plain)
    committed = plain[1:3] + 0.25
    policy.reset(seed=5)
    got = policy.predict_action(obs, prefix=committed).actions
    np.testing.assert_allclose(got[:2], committed, rtol=1e-5, atol=1e-5)
    assert got.shape == plain.shape
    with pytest.raises(ObservationError, match="prefix must be finite"):
        policy.predict_action(obs, prefix=np.zeros((2, plain.shape[1] + 1), np.float32))
