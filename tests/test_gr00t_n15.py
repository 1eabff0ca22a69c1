"""gr00t_n15 against an independent re-statement of GR00T N1.5 (tests/reference), through
the checkpoint loader: random weights in the real key layout, written as a sharded
safetensors checkpoint, loaded, and compared output for output."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from safetensors.torch import save_file

from moss_core.experts.base import Observation
from moss_core.experts.gr00t_n15.modeling import GR00T_N15, discretise
from moss_core.io import CheckpointError
from moss_core.mixture import run_mixture
from tests.reference import gr00t_reference as ref

# Reduced size, same structure; deliberately unlike the "small" config.
CFG = {
    "action_dim": 7,
    "action_horizon": 16,
    "add_pos_embed": True,
    "backbone_embedding_dim": 24,
    "hidden_size": 40,
    "input_embedding_dim": 32,
    "max_num_embodiments": 3,
    "max_seq_len": 20,
    "max_state_dim": 10,
    "num_inference_timesteps": 4,
    "num_target_vision_tokens": 32,
    "num_timestep_buckets": 1000,
    "noise_beta_alpha": 1.5,
    "noise_beta_beta": 1.0,
    "noise_s": 0.999,
    "use_vlln": True,
    "diffusion_model_cfg": {
        "attention_head_dim": 8, "cross_attention_dim": 24, "dropout": 0.2, "final_dropout": True,
        "interleave_self_attention": True, "norm_type": "ada_norm", "num_attention_heads": 4,
        "num_layers": 4, "output_dim": 40, "positional_embeddings": None,
    },
    "vl_self_attention_cfg": {
        "attention_head_dim": 12, "dropout": 0.2, "final_dropout": True, "num_attention_heads": 2,
        "num_layers": 2, "positional_embeddings": None,
    },
}
B, S = 3, 11


def write_sharded(folder, tensors, config=True, n_shards=3):
    """Write ``tensors`` as Isaac-GR00T does: shards + model.safetensors.index.json (+ config.json)."""
    folder.mkdir(parents=True, exist_ok=True)
    keys = sorted(tensors)
    weight_map = {}
    for i in range(n_shards):
        name = f"model-{i + 1:05d}-of-{n_shards:05d}.safetensors"
        part = {k: tensors[k].contiguous() for k in keys[i::n_shards]}
        save_file(part, str(folder / name), metadata={"format": "pt"})
        weight_map.update({k: name for k in part})
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    if config:
        (folder / "config.json").write_text(json.dumps({"model_type": "gr00t_n1_5", "action_head_cfg": CFG}))
    return folder


@pytest.fixture(scope="module")
def weights():
    return ref.random_weights(CFG, seed=1)


@pytest.fixture(scope="module")
def loaded(weights, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    backbone = {"backbone.eagle_model.vision_model.w": torch.zeros(3, 2), "backbone.eagle_linear.weight": torch.zeros(2)}
    write_sharded(folder, {**weights, **backbone})
    expert, report = GR00T_N15.from_checkpoint(folder, dtype=None)
    return expert.eval(), report, folder


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    vl = torch.randn(B, S, CFG["backbone_embedding_dim"], generator=g)
    state = torch.randn(B, CFG["max_state_dim"], generator=g)
    emb = torch.tensor([2, 0, 1])
    obs = Observation(vl, torch.ones(B, S, dtype=torch.bool), state, emb)
    return obs, vl, state[:, None], emb, g


def test_state_dict_is_the_checkpoint_layout(weights, loaded):
    expert, report, _ = loaded
    own = {k: tuple(v.shape) for k, v in expert.state_dict().items()}
    assert own == {k.removeprefix("action_head."): tuple(v.shape) for k, v in weights.items()}
    assert "model.transformer_blocks.3.attn1.to_q.weight" in own and "action_encoder.W2.b" in own
    assert report.config_source == "config.json" and report.loaded == len(weights)
    assert expert.config.num_heads == 4 and expert.config.vl_heads == 2 and expert.config.hidden_size == 40


def test_skipped_tensors_are_reported(loaded):
    _, report, _ = loaded
    assert report.skipped == ["backbone.eagle_linear.weight", "backbone.eagle_model.vision_model.w"]
    assert report.skipped_groups == {"backbone.eagle_linear": 1, "backbone.eagle_model": 1}
    assert "skipped 2" in str(report)


def test_velocity_equals_reference(weights, loaded):
    expert, _, _ = loaded
    obs, vl, state, emb, g = inputs()
    noisy = torch.randn(B, 16, CFG["action_dim"], generator=g)
    tau = torch.tensor([0.0, 0.4377, 0.999])
    with torch.no_grad():
        got = expert.velocity(obs, noisy, tau)
    want = ref.velocity(weights, CFG, ref.process_backbone(weights, CFG, vl), state, emb, noisy, (tau * 1000).long())
    assert got.shape == (B, 16, CFG["action_dim"])
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_four_step_sample_equals_reference(weights, loaded):
    expert, _, _ = loaded
    obs, vl, state, emb, g = inputs(1)
    noise = torch.randn(B, 16, CFG["action_dim"], generator=g)
    got = expert.sample(obs, noise)
    want = ref.get_action(weights, CFG, vl, state, emb, noise)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(got, noise)


def test_training_pieces_and_loss_equal_reference(weights, loaded):
    expert, _, _ = loaded
    obs, vl, state, emb, g = inputs(2)
    actions = torch.randn(B, 16, CFG["action_dim"], generator=g)
    noise = torch.randn(B, 16, CFG["action_dim"], generator=g)
    tau = expert.sample_time(B, generator=g)
    noisy_ref, target_ref, t_ref = ref.training_pieces(CFG, actions, noise, tau)
    assert torch.equal(discretise(tau, 1000), t_ref)
    torch.testing.assert_close(expert.flow.interpolate(actions, noise, tau), noisy_ref, atol=1e-6, rtol=0)
    assert torch.equal(expert.flow.target(actions, noise), target_ref)
    mask = torch.rand(B, 16, CFG["action_dim"], generator=g) > 0.3
    pred = ref.velocity(weights, CFG, ref.process_backbone(weights, CFG, vl), state, emb, noisy_ref, t_ref)
    want = ((pred - target_ref) ** 2 * mask).sum() / mask.sum()
    with torch.no_grad():
        got = expert.loss(obs, actions, noise, tau, mask)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_sample_time_is_shifted_beta():
    expert = GR00T_N15.from_size("small")
    g = torch.Generator().manual_seed(0)
    tau = expert.sample_time(40000, generator=g)
    assert tau.min() >= -0.001 - 1e-6 and tau.max() <= 1.0
    # s ~ Beta(1.5, 1): E[s] = 0.6, so E[tau] = (0.999 - 0.6) / 0.999; P(s < 0.5) = 0.5^1.5
    assert abs(tau.mean().item() - (0.999 - 0.6) / 0.999) < 0.01
    assert abs((tau > (0.999 - 0.5) / 0.999).float().mean().item() - 0.5**1.5) < 0.01
    draw = lambda: expert.sample_time(5, torch.Generator().manual_seed(3))  # noqa: E731
    assert torch.equal(draw(), draw())


def test_round_trip_is_bit_identical(loaded, tmp_path):
    expert, _, folder = loaded
    expert.save_checkpoint(tmp_path / "a", max_shard_bytes=20_000)
    assert (tmp_path / "a" / "model.safetensors.index.json").exists()
    again, report = GR00T_N15.from_checkpoint(tmp_path / "a", dtype=None)
    assert report.config_source == "config.json" and report.skipped == []
    assert again.config == expert.config
    a, b = expert.state_dict(), again.state_dict()
    assert a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)
    _, original, _ = GR00T_N15.read_checkpoint(folder)
    assert all(torch.equal(original[k], b[k]) for k in original)
    again.save_checkpoint(tmp_path / "b")  # single file
    _, single, _ = GR00T_N15.read_checkpoint(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(single[k], b[k]) for k in b)


def test_missing_tensor_names_it(weights, tmp_path):
    broken = {k: v for k, v in weights.items() if k != "action_head.model.transformer_blocks.1.attn1.to_v.bias"}
    write_sharded(tmp_path, broken)
    with pytest.raises(CheckpointError, match=r"missing: action_head\.model\.transformer_blocks\.1\.attn1\.to_v\.bias"):
        GR00T_N15.read_checkpoint(tmp_path)


def test_wrong_shape_names_tensor_and_both_shapes(weights, tmp_path):
    broken = dict(weights)
    broken["action_head.action_encoder.W3.W"] = torch.zeros(3, 32, 31)
    write_sharded(tmp_path, broken)
    with pytest.raises(CheckpointError, match=r"action_head\.action_encoder\.W3\.W.*\[3, 32, 31\].*\[3, 32, 32\]"):
        GR00T_N15.read_checkpoint(tmp_path)


def test_lerobot_prefix_and_shape_inference(weights, tmp_path):
    """No config.json: layers, widths, embodiments from shapes, heads from head_dim."""
    write_sharded(tmp_path, {"_groot_model." + k: v for k, v in weights.items()}, config=False)
    cfg, state, report = GR00T_N15.read_checkpoint(tmp_path, head_dim=8, vl_head_dim=12)
    assert report.prefix == "_groot_model." and report.config_source == "shapes"
    assert (cfg.num_layers, cfg.num_heads, cfg.head_dim, cfg.vl_layers, cfg.vl_heads) == (4, 4, 8, 2, 2)
    assert (cfg.cond_dim, cfg.hidden_size, cfg.action_dim, cfg.state_dim, cfg.num_embodiments) == (24, 40, 7, 10, 3)
    assert torch.equal(state["vlln.weight"], weights["action_head.vlln.weight"])
    with pytest.raises(CheckpointError, match="not a multiple of head_dim 7"):
        GR00T_N15.read_checkpoint(tmp_path, head_dim=7)


def test_padded_features_are_masked(loaded):
    """Padding h_t with garbage under feature_mask False leaves the velocity unchanged
    (GR00T itself ignores the mask: mask_vl_padding=False reproduces that)."""
    expert, _, _ = loaded
    obs, vl, state, emb, g = inputs(3)
    noisy, tau = torch.randn(B, 16, 7, generator=g), torch.full((B,), 0.5)
    padded = torch.cat([vl, 100 * torch.randn(B, 4, vl.shape[-1], generator=g)], 1)
    mask = torch.cat([torch.ones(B, S, dtype=torch.bool), torch.zeros(B, 4, dtype=torch.bool)], 1)
    with torch.no_grad():
        base = expert.velocity(obs, noisy, tau)
        masked = expert.velocity(Observation(padded, mask, obs.state, emb), noisy, tau)
        torch.testing.assert_close(masked, base, atol=1e-5, rtol=1e-5)
        expert.config = dataclasses.replace(expert.config, mask_vl_padding=False)
        try:
            unmasked = expert.velocity(Observation(padded, mask, obs.state, emb), noisy, tau)
        finally:
            expert.config = dataclasses.replace(expert.config, mask_vl_padding=True)
    assert (unmasked - base).abs().max() > 1e-3


def test_full_config_parameter_counts():
    with torch.device("meta"):
        full = GR00T_N15.from_size("full")
    total = sum(p.numel() for p in full.parameters())
    dit = sum(p.numel() for p in full.model.parameters())
    print(f"\ngr00t_n15 full: action head {total:,} parameters, DiT {dit:,}")
    assert math.isclose(dit, 0.55e9, rel_tol=0.03)
    assert math.isclose(total, 1.07e9, rel_tol=0.03)
    small = sum(p.numel() for p in GR00T_N15.from_size("small").parameters())
    assert small < 5e6


def test_mirror_matches_architecture_and_trains():
    torch.manual_seed(0)
    expert = GR00T_N15.from_size("small")
    stream = expert.mirror(dim=30)
    action = expert.members()[0]
    assert len(stream.blocks) == len(action.blocks)
    for a, s in zip(action.blocks, stream.blocks):
        assert type(a) is type(s) and a.joint == s.joint
        assert (a.attn1.heads, a.attn1.head_dim) == (s.attn1.heads, s.attn1.head_dim)
        assert a.attn1.to_k.in_features == s.attn1.to_k.in_features
    assert not set(map(id, stream.parameters())) & set(map(id, expert.parameters()))
    obs = Observation(torch.randn(2, 5, 64), torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 64), torch.tensor([0, 1]))
    ctx = expert.observe(obs)
    tau = torch.tensor([0.3, 0.8])
    t_act = action.embed(ctx, torch.randn(2, 16, 32), tau)
    t_phy = stream.embed(ctx, torch.randn(2, 16, 30), tau, past=torch.randn(2, 16, expert.width))
    result = run_mixture([action, stream], [t_act, t_phy])
    velocity, hidden = action.readout(result.hidden[0], t_act), stream.readout(result.hidden[1], t_phy)
    assert velocity.shape == (2, 16, 32) and hidden.shape == (2, 16, expert.width)
    # gradients flow through the joint attention both ways
    hidden.square().mean().backward()
    assert stream.model.transformer_blocks[0].attn1.to_k.weight.grad.abs().sum() > 0
    assert stream.future_encoder.W1.weight.grad.abs().sum() > 0
    assert expert.model.transformer_blocks[1].attn1.to_k.weight.grad.abs().sum() > 0
    # an absent stream is masked out: the action velocity equals the bare expert's
    with torch.no_grad():
        absent = torch.zeros(2, dtype=torch.bool)
        t_off = stream.embed(ctx, torch.randn(2, 16, 30), tau, past=torch.randn(2, 16, expert.width))
        t_off.valid = t_off.valid & absent[:, None]  # what PhysicalStream.embed does for present=False
        off = run_mixture([action, stream], [t_act, t_off])
        bare = action.readout(run_mixture([action], [t_act]).hidden[0], t_act)
        torch.testing.assert_close(action.readout(off.hidden[0], t_act), bare, atol=1e-5, rtol=1e-5)
        assert (action.readout(result.hidden[0], t_act) - bare).abs().max() > 1e-4  # present: it does matter


def test_extra_tokens_sit_between_future_and_action_tokens():
    expert = GR00T_N15.from_size("small").eval()
    obs = Observation(torch.randn(2, 5, 64), torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 64), torch.tensor([0, 0]))
    ctx, (action,) = expert.observe(obs), expert.members()
    noisy, tau = torch.randn(2, 16, 32), torch.tensor([0.5, 0.5])
    extra = torch.randn(2, 7, expert.width)
    plain, with_extra = action.embed(ctx, noisy, tau), action.embed(ctx, noisy, tau, extra=extra)
    k = 1 + expert.config.num_future_tokens  # state token + future tokens
    assert with_extra.x.shape[1] == k + 7 + 16
    assert torch.equal(with_extra.x[:, k:k + 7], extra)
    assert torch.equal(with_extra.x[:, :k], plain.x[:, :k]) and torch.equal(with_extra.x[:, k + 7:], plain.x[:, k:])


def test_mirror_past_only_pass():
    """No-future-prediction ablation: past tokens only, AdaLN at the clean time tau = 1."""
    expert = GR00T_N15.from_size("small").eval()
    stream = expert.mirror(dim=6).eval()
    obs = Observation(torch.randn(2, 5, 64), torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 64), torch.tensor([0, 1]))
    ctx, past = expert.observe(obs), torch.randn(2, 16, expert.width)
    tokens = stream.embed(ctx, None, None, past=past)
    assert torch.equal(tokens.x, past) and tokens.readout_len == 0
    clean = stream.embed(ctx, None, torch.ones(2), past=past)
    assert torch.equal(tokens.cond.temb, clean.cond.temb)
    with pytest.raises(ValueError, match="no future tokens"):
        stream.readout(past, tokens)
    with pytest.raises(ValueError, match="needs its flow time"):
        stream.embed(ctx, torch.randn(2, 16, 6), None, past=past)


def test_action_member_is_a_registered_owner_and_keys_keep_the_checkpoint_layout():
    """Like pi0's members, GR00T's action member is a real child module that owns its
    parameters; the expert's state dict still has the released layout (no 'action.')."""
    expert = GR00T_N15.from_size("small")
    (action,) = expert.members()
    assert any(child is action for child in expert.children())
    assert {id(p) for p in action.parameters()} <= {id(p) for p in expert.parameters()}
    keys = list(expert.state_dict())
    assert not any(k.startswith("action.") for k in keys)
    assert {k.split(".")[0] for k in keys} == {"model", "state_encoder", "action_encoder", "action_decoder",
                                               "future_tokens", "vlln", "vl_self_attention", "position_embedding"}
    other = GR00T_N15.from_size("small")
    other.load_state_dict(expert.state_dict(), strict=True)
    assert all(torch.equal(a, b) for a, b in zip(expert.parameters(), other.parameters()))
