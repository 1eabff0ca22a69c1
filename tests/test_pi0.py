"""pi0 expert + LeRobot checkpoint loader against an independent reference (tests/reference)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from moss_core.experts.base import Observation
from moss_core.experts.pi0.modeling import PI0, PI0Config
from moss_core.flow import NOISE_AT_ONE
from moss_core.io import CheckpointError
from moss_core.mixture import run_mixture
from tests.reference import pi0_reference as ref

DIMS = {
    "prefix": dict(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
    "expert": dict(width=24, depth=2, mlp_dim=48, num_heads=2, num_kv_heads=1, head_dim=8),
    "state_dim": 6,
    "action_dim": 5,
    "horizon": 4,
}
LEROBOT_CONFIG = {"type": "pi0", "chunk_size": 4, "n_action_steps": 4, "max_state_dim": 6, "max_action_dim": 5,
                  "num_inference_steps": 10}


def write_sharded(weights: dict, folder, config=LEROBOT_CONFIG, shards: int = 2, drop_model_prefix=False):
    """Save ``weights`` as ``shards`` safetensors files + model.safetensors.index.json (+ config.json)."""
    folder.mkdir(parents=True, exist_ok=True)
    keys = sorted(weights)
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {}
        for k in keys[i::shards]:
            key = k[len("model."):] if drop_model_prefix else k
            part[key] = weights[k].contiguous()
            weight_map[key] = name
        save_file(part, str(folder / name))
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    if config is not None:
        (folder / "config.json").write_text(json.dumps(config))
    return folder


def inputs(seed=1, B=2, S=7):
    """h_t with prefix padding: sample 0 padded at the end, sample 1 has a masked block inside."""
    g = torch.Generator().manual_seed(seed)
    prefix = torch.randn(B, S, DIMS["prefix"]["width"], generator=g)
    mask = torch.ones(B, S, dtype=torch.bool)
    mask[0, 5:] = False
    mask[1, 1:3] = False
    state = torch.randn(B, DIMS["state_dim"], generator=g)
    x_t = torch.randn(B, DIMS["horizon"], DIMS["action_dim"], generator=g)
    t = torch.tensor([0.3, 0.85])
    return prefix, mask, state, x_t, t


def obs_of(prefix, mask, state):
    return Observation(prefix, mask, state, torch.zeros(prefix.shape[0], dtype=torch.long))


@pytest.fixture(scope="module")
def weights():
    return ref.random_weights(DIMS, "model_language_model", seed=0)


@pytest.fixture(scope="module")
def loaded(weights, tmp_path_factory):
    folder = write_sharded(weights, tmp_path_factory.mktemp("ckpt"))
    return PI0.from_checkpoint(folder / "model.safetensors.index.json")


def test_loaded_config_and_report(loaded):
    expert, report = loaded
    cfg = expert.config
    assert (cfg.horizon, cfg.state_dim, cfg.action_dim, cfg.cond_dim) == (4, 6, 5, 32)
    for member in ("prefix", "expert"):
        got = getattr(cfg, member)
        assert {k: getattr(got, k) for k in DIMS[member]} == DIMS[member]
    assert report.layout == "model_language_model" and report.config_source == "config.json"
    assert set(report.unused) == {"vision_tower", "multi_modal_projector", "embed_tokens", "lm_head"}
    assert len(report.unused["lm_head"]) == 2  # PaliGemma's and the expert's
    assert report.loaded == sum(1 for _ in expert.parameters())


def test_velocity_matches_reference_with_padding(weights, loaded):
    expert, _ = loaded
    prefix, mask, state, x_t, t = inputs()
    ours = expert.velocity(obs_of(prefix, mask, state), x_t, t)
    theirs = ref.velocity(weights, DIMS, "model_language_model", prefix, mask, state, x_t, t)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # the padded prefix tokens' content must not matter
    prefix2 = prefix.clone()
    prefix2[~mask] = 1e3
    torch.testing.assert_close(expert.velocity(obs_of(prefix2, mask, state), x_t, t), ours, atol=1e-6, rtol=0)


def test_ten_step_sample_matches_reference(weights, loaded):
    expert, _ = loaded
    prefix, mask, state, _, _ = inputs(seed=2)
    noise = torch.randn(2, DIMS["horizon"], DIMS["action_dim"], generator=torch.Generator().manual_seed(3))
    ours = expert.sample(obs_of(prefix, mask, state), noise=noise)
    theirs = ref.sample(weights, DIMS, "model_language_model", prefix, mask, state, noise, num_steps=10)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(ours, noise, atol=1e-2)  # it did integrate


def test_both_lm_layouts_and_unprefixed_keys_load_the_same(weights, loaded, tmp_path):
    expert, _ = loaded
    new, old = ref.LM["model_language_model"], ref.LM["language_model_model"]
    renamed = {k.replace(new, old): v for k, v in weights.items()}
    other, report = PI0.from_checkpoint(write_sharded(renamed, tmp_path / "old", shards=3))
    assert report.layout == "language_model_model"
    bare, _ = PI0.from_checkpoint(write_sharded(weights, tmp_path / "bare", drop_model_prefix=True))
    reference = expert.state_dict()
    for model in (other, bare):
        assert all(torch.equal(reference[k], v) for k, v in model.state_dict().items())


def test_round_trip_is_bit_identical(weights, loaded, tmp_path):
    expert, _ = loaded
    sharded = expert.save_checkpoint(tmp_path / "a", max_shard_bytes=20_000)
    assert len(list(sharded.glob("model-*.safetensors"))) > 1 and (sharded / "model.safetensors.index.json").exists()
    again, report = PI0.from_checkpoint(sharded)
    assert report.unused == {}
    for k, v in expert.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k
    assert again.config == expert.config
    # and the saved tensors are the checkpoint's own bytes under the same keys
    single = again.save_checkpoint(tmp_path / "b", layout="model_language_model")
    from safetensors.torch import load_file

    saved = load_file(single / "model.safetensors")
    assert set(saved) <= set(weights)
    assert all(torch.equal(saved[k], weights[k]) for k in saved)
    from_file, _ = PI0.from_checkpoint(single / "model.safetensors")  # a single file path works too
    assert all(torch.equal(v, from_file.state_dict()[k]) for k, v in expert.state_dict().items())


def test_missing_tensors_are_listed(weights, tmp_path):
    broken = {k: v for k, v in weights.items() if ".layers.1.mlp.up_proj" not in k and "action_out_proj.bias" not in k}
    with pytest.raises(CheckpointError) as err:
        PI0.from_checkpoint(write_sharded(broken, tmp_path / "m"))
    msg = str(err.value)
    assert "missing 3 tensor" in msg and "gemma_expert.model.layers.1.mlp.up_proj.weight" in msg
    assert "language_model.layers.1.mlp.up_proj.weight" in msg and "model.action_out_proj.bias" in msg


def test_shape_mismatch_names_tensor_and_shapes(weights, tmp_path):
    bad = dict(weights)
    key = "model.paligemma_with_expert.gemma_expert.model.layers.1.self_attn.v_proj.weight"
    bad[key] = torch.zeros(16, 24)
    with pytest.raises(CheckpointError, match=r"v_proj\.weight has shape \[16, 24\], the config needs \[8, 24\]"):
        PI0.from_checkpoint(write_sharded(bad, tmp_path / "s"))
    with pytest.raises(CheckpointError, match=r"state_proj\.weight has shape \[24, 6\].*needs \[24, 7\]"):
        PI0.from_checkpoint(write_sharded(weights, tmp_path / "c", config={**LEROBOT_CONFIG, "max_state_dim": 7}))


def test_config_inferred_from_shapes_without_config_json(weights, tmp_path):
    expert, report = PI0.from_checkpoint(write_sharded(weights, tmp_path / "n", config=None), horizon=4)
    assert report.config_source == "shapes"
    assert expert.config.prefix.num_heads == 2 and expert.config.expert.num_kv_heads == 1
    assert expert.config.expert.head_dim == 8 and expert.config.expert.depth == 2


def _expert_and_tokens(seed=0):
    torch.manual_seed(seed)
    expert = PI0.from_size("small")
    cfg = expert.config
    B, S = 2, 5
    obs = Observation(torch.randn(B, S, cfg.cond_dim), torch.ones(B, S, dtype=torch.bool),
                      torch.randn(B, cfg.state_dim), torch.zeros(B, dtype=torch.long))
    x_t = torch.randn(B, cfg.horizon, cfg.action_dim)
    return expert, obs, x_t, torch.rand(B)


def test_block_causal_mask_prefix_and_state_never_see_actions():
    expert, obs, x_t, t = _expert_and_tokens()
    ctx = expert.observe(obs)
    members = expert.members()

    def hidden(x):
        tokens = [expert.prefix.embed(ctx), expert.action.embed(ctx, x, t)]
        return run_mixture(members, tokens).hidden

    a, b = hidden(x_t), hidden(x_t + 1.0)
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)  # prefix
    torch.testing.assert_close(a[1][:, 0], b[1][:, 0], rtol=0, atol=1e-6)  # state token
    assert not torch.allclose(a[1][:, 1:], b[1][:, 1:])  # actions do change


def test_extra_tokens_join_the_state_block():
    expert, obs, x_t, t = _expert_and_tokens()
    ctx = expert.observe(obs)
    extra = torch.randn(2, 3, expert.width)
    tok = expert.action.embed(ctx, x_t, t, extra=extra)
    assert tok.x.shape[1] == 1 + 3 + expert.config.horizon
    assert tok.ar.tolist() == [1, 0, 0, 0, 1] + [0] * (expert.config.horizon - 1)
    plain = run_mixture(expert.members(), [expert.prefix.embed(ctx), expert.action.embed(ctx, x_t, t)]).hidden
    with_extra = run_mixture(expert.members(), [expert.prefix.embed(ctx), tok]).hidden
    torch.testing.assert_close(plain[0], with_extra[0], rtol=0, atol=0)  # prefix unaffected


def test_mirror_shapes_config_and_gradients():
    expert, obs, x_t, t = _expert_and_tokens()
    stream = expert.mirror(7)
    assert stream.cfg == expert.config.expert and len(stream.blocks) == len(expert.action.blocks)
    ctx = expert.observe(obs)
    H, D = expert.config.horizon, expert.width
    past, future = torch.randn(2, 3, D), torch.randn(2, H, 7)
    members = expert.members() + [stream]
    tokens = [expert.prefix.embed(ctx), expert.action.embed(ctx, x_t, t), stream.embed(ctx, future, t, past=past)]
    assert tokens[2].ar.tolist() == [0] * (3 + H)
    result = run_mixture(members, tokens)
    out = stream.readout(result.hidden[2], tokens[2])
    velocity = expert.action.readout(result.hidden[1], tokens[1])
    assert out.shape == (2, H, D) and velocity.shape == (2, H, expert.config.action_dim)
    (out.square().mean() + velocity.square().mean()).backward()
    for name, p in stream.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert expert.action.action_in_proj.weight.grad.abs().sum() > 0
    # appending the stream leaves prefix and state untouched; actions now see the stream
    bare = run_mixture(expert.members(), tokens[:2]).hidden
    torch.testing.assert_close(result.hidden[0], bare[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(result.hidden[1][:, 0], bare[1][:, 0], rtol=0, atol=1e-6)
    assert not torch.allclose(result.hidden[1][:, 1:], bare[1][:, 1:])
    # an absent sensor is masked out (PhysicalStream.embed ands present [B] into the
    # validity, as here): the actions are pi0's again
    absent = stream.embed(ctx, future, t, past=past)
    absent.valid = absent.valid & torch.tensor([False, True])[:, None]
    masked = run_mixture(members, tokens[:2] + [absent]).hidden
    torch.testing.assert_close(masked[1][0], bare[1][0], rtol=0, atol=1e-6)
    assert not torch.allclose(masked[1][1], bare[1][1])
    # no future prediction: past tokens only, nothing to read out
    past_only = stream.embed(ctx, None, None, past=past)
    assert past_only.x.shape[1] == 3
    with pytest.raises(ValueError, match="no future tokens"):
        stream.readout(past_only.x, past_only)


def test_sample_time_is_pi0_beta():
    expert, *_ = _expert_and_tokens()
    assert PI0.flow is NOISE_AT_ONE and PI0.action_index == 1 and expert.prefix.static
    g = torch.Generator().manual_seed(0)
    t = expert.sample_time(40_000, generator=g)
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(x < 0.5) = 0.5^1.5; after * 0.999 + 0.001
    assert abs(t.mean().item() - (0.6 * 0.999 + 0.001)) < 0.01
    assert abs((t < 0.5 * 0.999 + 0.001).float().mean().item() - 0.5**1.5) < 0.01
    torch.testing.assert_close(expert.sample_time(5, generator=torch.Generator().manual_seed(1)),
                               expert.sample_time(5, generator=torch.Generator().manual_seed(1)))


def test_config_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="cond_dim"):
        PI0.from_size("small", cond_dim=65)
    with pytest.raises(ValueError, match="size 'huge'"):
        PI0.from_size("huge")
    expert, obs, x_t, t = _expert_and_tokens()
    with pytest.raises(ValueError, match=r"noisy actions must be \[B, 16, 32\]"):
        expert.velocity(obs, x_t[:, :3], t)


def test_full_size_parameter_counts_on_meta():
    with torch.device("meta"):
        expert = PI0.from_size("full")
    counts = expert.num_params()
    print("pi0 full parameter counts:", counts)
    # Gemma layer: q (D x 8*256) + k, v (D x 256) + o (8*256 x D) + 3 MLP (D x F) + 2 norms; + final norm
    layer = lambda D, F: D * 2048 + 2 * D * 256 + 2048 * D + 3 * D * F + 2 * D  # noqa: E731
    assert counts["expert"] == 18 * layer(1024, 4096) + 1024 == 311_464_960
    assert counts["prefix"] == 18 * layer(2048, 16_384) + 2048 == 1_981_884_416
    # state_proj 32->1024, action_in 32->1024, time MLP 2048->1024->1024, out 1024->32 (with biases)
    assert counts["projections"] == (32 * 1024 + 1024) * 2 + (2048 * 1024 + 1024) + (1024 * 1024 + 1024) + (1024 * 32 + 32)
    small = PI0.from_size("small").num_params()["total"]
    assert small < 5_000_000
    assert isinstance(expert.config, PI0Config) and expert.config.horizon == 50 and expert.config.num_inference_steps == 10
