"""Starting MoSS from a released expert checkpoint (`--weights`): the expert is reproduced
exactly, the streams are new, and save/reload keeps the expert's tensors bit-identical."""

import pytest
import torch

from moss_core.builder import build_policy, example_batch
from moss_core.model_files import load_model, save_model
from moss_core.registry import REGISTRY

SAVERS = {
    "gr00t_n15": lambda e, d: e.save_checkpoint(d, max_shard_bytes=200_000),  # sharded, with an index
    "pi0": lambda e, d: e.save_checkpoint(d, max_shard_bytes=200_000),
}


@pytest.fixture(params=sorted(SAVERS))
def checkpoint(request, tmp_path):
    """A reference-layout checkpoint of a small expert with non-default config (horizon 8)."""
    name = request.param
    torch.manual_seed(0)
    expert = REGISTRY.get("experts", name).from_size("small", horizon=8)
    SAVERS[name](expert, tmp_path / "ckpt")
    return name, expert.eval(), tmp_path / "ckpt"


def test_loaded_expert_with_zero_streams_reproduces_the_checkpoint(checkpoint):
    name, reference, path = checkpoint
    model = build_policy("robosuite_panda", [], expert=name, weights=path, backbone_kwargs={"env_dim": 6}).eval()
    assert model.config.horizon == 8 and model.config.expert_overrides["horizon"] == 8
    ref_state = reference.state_dict()
    got = model.expert.state_dict()
    assert got.keys() == ref_state.keys() and all(torch.equal(got[k], ref_state[k]) for k in got)
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    x = torch.randn(2, 8, model.expert.config.action_dim)
    tau = torch.full((2,), 0.3)
    with torch.no_grad():
        obs = model.observation(batch)
        v, _, _ = model.velocity(batch, model.expert.observe(obs), x, tau, {}, {})
        assert torch.equal(v, reference.velocity(obs, x, tau))
    assert model.weights_report is not None and str(model.weights_report)


def test_weights_with_streams_save_and_reload_bit_identical(checkpoint, tmp_path):
    name, reference, path = checkpoint
    model = build_policy("robosuite_panda", ["tactile", "torque"], expert=name, weights=path,
                         backbone_kwargs={"env_dim": 6})
    save_model(model, tmp_path / "moss")
    again = load_model(tmp_path / "moss")
    ref_state = reference.state_dict()
    got = {k[len("expert."):]: v for k, v in again.state_dict().items() if k.startswith("expert.")}
    assert got.keys() == ref_state.keys() and all(torch.equal(got[k], ref_state[k]) for k in got)


def test_cli_build_with_weights_marks_checkpoint_parameters(checkpoint, moss_cli):
    name, _, path = checkpoint
    r = moss_cli("build", "--embodiment", "robosuite_panda", "--modalities", "tactile", "--expert", name,
                 "--weights", str(path))
    assert r.returncode == 0, r.stderr
    rows = {line.split("│")[1].strip(): line for line in r.stdout.splitlines() if line.count("│") > 3}
    assert any("checkpoint" in v for k, v in rows.items() if k.startswith("expert:"))
    assert "new" in rows["stream: tactile (d=30)"]
