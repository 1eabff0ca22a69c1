"""Every example in docs/plugins.md runs: a modality with its own encoder, head and sensor
adapter; an embodiment file; a user-defined expert; a user-defined backbone."""

from pathlib import Path

import pytest
import torch

from moss_core.builder import build_policy, example_batch
from moss_core.registry import REGISTRY

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


@pytest.fixture
def proximity():
    from proximity_plugin import proximity

    REGISTRY.register("modalities", "proximity", proximity, package="docs-example")
    yield proximity
    REGISTRY.unregister("modalities", "proximity")


def test_modality_with_own_encoder_and_head_on_own_embodiment(proximity):
    from proximity_plugin import ConvEncoder, MLPHead

    model = build_policy(EXAMPLES / "proxbot.toml", ["proximity", "torque"], expert="gr00t_n15")
    stream = model.streams["proximity"]
    assert isinstance(stream.encoder, ConvEncoder) and isinstance(stream.head, MLPHead)
    batch = example_batch(model, 2)
    out = model.compute_loss(batch)
    assert torch.isfinite(out["loss"]) and out["phy/proximity"].item() > 0
    assert model.sample(batch).futures["proximity"].shape == (2, model.config.horizon, 4)


def test_user_expert_builds_trains_and_samples(tiny_expert):
    model = build_policy("robosuite_panda", ["tactile"], expert="tiny", backbone_kwargs={"env_dim": 3})
    batch = example_batch(model, 2)
    model.compute_loss(batch)["loss"].backward()
    assert model.sample(batch).actions.shape == (2, 8, 7)


def test_user_backbone():
    from mean_backbone import StateMLPBackbone

    REGISTRY.register("backbones", "statemlp", StateMLPBackbone, package="docs-example")
    try:
        model = build_policy("franka", ["tactile", "torque"], backbone="statemlp")
        feats, mask = model.backbone(example_batch(model, 2))
        assert feats.shape == (2, 4, model.expert.config.cond_dim) and mask.all()
        assert torch.isfinite(model.compute_loss(example_batch(model, 2))["loss"])
    finally:
        REGISTRY.unregister("backbones", "statemlp")


def test_sensor_adapter_feeds_the_simulator(proximity):
    from moss_plugins.sim.env import MossSimEnv

    env = MossSimEnv("SortByWeight", modalities=["proximity"])
    try:
        obs, _ = env.reset(seed=0)
        first = obs["observation.proximity"]
        assert first.shape == (4,) and first[0] > 0.05  # the gripper starts above the table
        for _ in range(10):
            obs, *_ = env.step(env.action_space.sample() * 0 + [0, 0, -1, 0, 0, 0, -1])
        assert obs["observation.proximity"][0] < first[0]  # moving down brings the table closer
    finally:
        env.close()
