"""Windows never cross episodes, pads are flagged; order is a function of (seed, step); normaliser inverts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moss_core.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter
from moss_core.data.normalize import Normalizer
from moss_core.data.order import batch_indices
from moss_core.data.validate import validate
from moss_core.specs import ActionSpec, EmbodimentSpec, SensorSpec, StateSpec
from moss_core.data.windows import WindowedDataset

FEATS = {
    "observation.state": {"dtype": "float32", "shape": [2]},
    "action": {"dtype": "float32", "shape": [1]},
    "observation.torque": {"dtype": "float32", "shape": [3]},
}
EMB = EmbodimentSpec(name="toy", action=ActionSpec(1), state=StateSpec(2), sensors={"torque": SensorSpec("torque", 3)})


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """Two episodes (lengths 5, 4); every value encodes (episode, frame) as 100 * e + f."""
    root = tmp_path_factory.mktemp("ds")
    w = LeRobotWriter.create(root, fps=10, robot_type="toy", features=FEATS)
    for e, n in enumerate((5, 4)):
        for f in range(n):
            v = 100.0 * e + f
            w.add_frame({"observation.state": [v, -v], "action": [v], "observation.torque": [v, v, v]}, task=f"e{e}")
        w.save_episode()
    w.close()
    return LeRobotDataset(root)


def test_windows_stay_inside_episode_and_mark_pads(ds):
    H = 3
    wd = WindowedDataset(ds, horizon=H, modalities=["torque"])
    b = wd.batch(np.arange(len(ds)))
    act, past, fut = b["action"][..., 0], b["observation.torque.past"][..., 0], b["observation.torque.future"][..., 0]
    for row in range(len(ds)):
        e, f = int(ds.episode_index[row]), int(ds.frame_index[row])
        n = 5 if e == 0 else 4
        for k in range(H):
            # chunk a_{t+k}, past m_{t-H+1+k}, future m_{t+1+k}, clamped into the episode
            for got, pad, frame in ((act, b["action_is_pad"], f + k),
                                    (past, b["observation.torque.past_is_pad"], f - H + 1 + k),
                                    (fut, b["observation.torque.future_is_pad"], f + 1 + k)):
                assert bool(pad[row, k]) == (frame < 0 or frame >= n)
                assert got[row, k].item() == 100 * e + min(max(frame, 0), n - 1)
    np.testing.assert_array_equal(b["observation.torque.past"][:, -1, 0].numpy(), ds.arrays["observation.torque"][:, 0])
    assert b["task"][6] == "e1"


def test_order_is_function_of_seed_and_step_and_shards_partition():
    full = [batch_indices(7, s, 10, 4) for s in range(6)]
    assert all(np.array_equal(full[s], batch_indices(7, s, 10, 4)) for s in range(6))
    # the first 10 positions are one permutation of the dataset (epoch 0)
    np.testing.assert_array_equal(np.sort(np.concatenate(full)[:10]), np.arange(10))
    for s in range(6):  # two ranks split the global batch exactly
        parts = np.concatenate([batch_indices(7, s, 10, 4, rank=r, world=2) for r in range(2)])
        np.testing.assert_array_equal(parts, full[s])
    assert not np.array_equal(batch_indices(8, 0, 10, 4), full[0])


@pytest.mark.parametrize("mode", ["mean_std", "min_max", "identity"])
def test_normalizer_inverts_and_standardises(ds, mode):
    norm = Normalizer.from_dataset(ds, {"observation.torque": mode, "action": mode})
    x = torch.from_numpy(ds.arrays["observation.torque"])
    y = norm.normalize_key("observation.torque", x)
    torch.testing.assert_close(norm.unnormalize_key("observation.torque", y), x, rtol=1e-5, atol=1e-4)
    if mode == "mean_std":
        torch.testing.assert_close(y.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
        torch.testing.assert_close(y.std(0, unbiased=False), torch.ones(3), atol=1e-4, rtol=0)
    if mode == "min_max":
        assert y.min().item() == pytest.approx(-1) and y.max().item() == pytest.approx(1)
    again = Normalizer.from_dict(norm.to_dict())
    torch.testing.assert_close(again.normalize_key("observation.torque", x), y)


def test_validate_names_missing_key_shape_and_nan(ds, tmp_path):
    with pytest.raises(DatasetError, match="no feature 'observation.tactile'"):
        validate(ds, EmbodimentSpec("toy", ActionSpec(1), StateSpec(2), sensors={"tactile": SensorSpec("tactile", 3)}),
                 ["tactile"], use_env=False, images=[])
    with pytest.raises(DatasetError, match=r"'observation.torque' has shape \[3\].*expects \[7\]"):
        validate(ds, EmbodimentSpec("toy", ActionSpec(1), StateSpec(2), sensors={"torque": SensorSpec("torque", 7)}),
                 ["torque"], use_env=False, images=[])
    validate(ds, EMB, ["torque"], use_env=False, images=[])
    w = LeRobotWriter.create(tmp_path, fps=10, robot_type="toy", features=FEATS, check_finite=False)
    for f in range(4):
        t = [np.inf if f == 2 else 0.0, 0.0, 0.0]
        w.add_frame({"observation.state": [0, 0], "action": [0], "observation.torque": t}, task="x")
    w.save_episode()
    w.close()
    with pytest.raises(DatasetError, match=r"'observation.torque' at episode 0, frame 2"):
        validate(LeRobotDataset(tmp_path), EMB, ["torque"], use_env=False, images=[])
