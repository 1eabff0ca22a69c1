"""Backbones declare their inputs: a backbone registered at runtime, reading a dataset key no
built-in knows, trains and predicts through the unchanged data path (runner, policy, example_batch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from moss_core.backbones import Backbone, BackboneInput, feature_size
from moss_core.builder import build_policy, example_batch
from moss_core.data.lerobot import LeRobotDataset, LeRobotWriter
from moss_core.data.synthetic import write_synthetic
from moss_core.policy import MossPolicy
from moss_core.recipe import train
from moss_core.registry import REGISTRY

PROBE = "observation.probe"  # a sensor reading only this backbone knows about


class ProbeBackbone(Backbone):
    """h_t = one token from the state and `probe_dim` tokens from the probe reading."""

    name = "probe"
    input_keys = ("observation.state", PROBE)
    seen: list[dict] = []  # what forward received (class-level so the test can look after training)

    def __init__(self, out_dim, state_dim, embodiment=None, probe_dim: int = 0):
        super().__init__(out_dim, state_dim, embodiment)
        if probe_dim <= 0:
            raise ValueError("probe backbone needs probe_dim > 0 (from the dataset's features)")
        self.probe_dim = probe_dim
        self.state = nn.Linear(state_dim, out_dim)
        self.probe = nn.Linear(1, out_dim)

    @classmethod
    def configure(cls, features, embodiment, kwargs):
        out = dict(kwargs)
        if PROBE in features:
            out.setdefault("probe_dim", feature_size(features, PROBE))
        return out

    def inputs(self):
        return (BackboneInput(PROBE, "vector", (self.probe_dim,)),)

    def forward(self, batch):
        probe = batch[PROBE]  # [B, P]
        type(self).seen.append({"shape": tuple(probe.shape), "mean": float(probe.mean()), "std": float(probe.std())})
        tokens = torch.cat([self.state(batch["observation.state"])[:, None], self.probe(probe[..., None])], 1)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)


@pytest.fixture
def probe_backbone():
    REGISTRY.register("backbones", "probe", ProbeBackbone, package="test-throwaway")
    ProbeBackbone.seen = []
    yield ProbeBackbone
    REGISTRY.unregister("backbones", "probe")


def write_probe_dataset(root, probe_dim=3, episodes=2, length=12):
    """robosuite_panda state/action/torque plus a PROBE feature far from zero mean / unit std."""
    syn = LeRobotDataset(write_synthetic(root / "syn", modalities=("torque",), episodes=episodes, length=length,
                                         env_dim=0))
    features = {k: dict(v) for k, v in syn.features.items() if k in ("observation.state", "action", "observation.torque")}
    features[PROBE] = {"dtype": "float32", "shape": [probe_dim], "names": None}
    w = LeRobotWriter.create(root / "probe", fps=syn.fps, robot_type=syn.robot_type, features=features)
    rng = np.random.default_rng(0)
    for lo, hi in syn.episode_bounds():
        for row in range(lo, hi):
            frame = {k: syn.arrays[k][row] for k in ("observation.state", "action", "observation.torque")}
            frame[PROBE] = (50.0 + 10.0 * rng.normal(size=probe_dim)).astype(np.float32)
            w.add_frame(frame, task=syn.task(row))
        w.save_episode(meta={"success": True})
    w.close()
    return root / "probe"


def test_runtime_backbone_trains_and_predicts_without_core_edits(probe_backbone, tmp_path):
    data = write_probe_dataset(tmp_path, probe_dim=3)
    run = train("sim_gr00t_small", data, tmp_path / "run",
                ['backbone="probe"', 'modalities=["torque"]', "expert_overrides={horizon = 4}", "batch_size=4",
                 "stage1.steps=1", "stage2.steps=2", "checkpoint_every=100", "modality_dropout=0.0"])
    assert probe_backbone.seen, "the backbone never ran"
    first = probe_backbone.seen[0]
    assert first["shape"] == (4, 3)  # probe_dim came from the dataset's features
    assert abs(first["mean"]) < 5 and first["std"] < 5  # a vector input arrives normalised (raw: mean 50, std 10)

    policy = MossPolicy.from_checkpoint(run)
    assert policy.model.config.backbone == "probe" and policy.model.backbone.probe_dim == 3
    ds = LeRobotDataset(data)
    obs = {k: ds.arrays[k][0] for k in ("observation.state", "observation.torque", PROBE)}
    obs["task"] = ds.task(0)
    out = policy.predict_action(obs)
    assert out.actions.shape == (4, 7) and np.isfinite(out.actions).all()
    policy.reset()
    del obs[PROBE]
    with pytest.raises(KeyError, match=r"this policy's probe backbone needs 'observation.probe'"):
        policy.predict_action(obs)


def test_example_batch_and_dataset_checks_follow_declared_inputs(probe_backbone, tmp_path):
    model = build_policy("robosuite_panda", ["torque"], backbone="probe", backbone_kwargs={"probe_dim": 5})
    batch = example_batch(model, 2)
    assert batch[PROBE].shape == (2, 5)
    assert model.compute_loss(batch)["loss"].isfinite()
    # a dataset without the declared key is refused before training, naming the key
    data = write_synthetic(tmp_path / "plain", modalities=("torque",), episodes=1, length=8)
    with pytest.raises(Exception, match=r"has no feature 'observation.probe'"):
        train("sim_gr00t_small", data, tmp_path / "run", ['backbone="probe"', 'modalities=["torque"]',
                                                         "backbone_kwargs={probe_dim = 3}", "stage1.steps=1",
                                                         "stage2.steps=1"])
    assert not (tmp_path / "run").exists()
