"""Properties of the MoSS model that the method relies on, for every expert moss ships
(plus the documented user-defined one):

- zero streams computes exactly what the bare expert computes;
- a stream masked as absent gives the same action output as the model built without it;
- with the expert frozen only the streams receive gradients;
- state-dict keys separate expert., streams.<m>. and backbone.; save/load is exact.

The first four hold with the options beyond the paper too (``silent_start`` with its gates
partly open, lean streams via ``stream_width``); the documented tiny expert's ``mirror(dim)``
cannot narrow, so it runs them without ``stream_width`` (tests/test_stream_options.py checks
that refusal).
"""

import pytest
import torch

from moss_core.builder import build_policy, example_batch
from moss_core.model import MossModel
from moss_core.model_files import load_model, save_model

EXPERTS = ["tiny", "gr00t_n15", "pi0"]
OPTIONS = {"paper": {}, "silent_start": {"silent_start": True}, "stream_width": {"stream_width": 16}}
WITH_OPTIONS = pytest.mark.parametrize(
    "expert_name,options",
    [pytest.param(e, OPTIONS[o], id=f"{e}-{o}") for e in EXPERTS for o in OPTIONS if (e, o) != ("tiny", "stream_width")],
    indirect=["expert_name"],
)


@pytest.fixture(params=EXPERTS)
def expert_name(request, tiny_expert):
    return request.param


def build(expert, modalities=("tactile", "torque"), seed=0, **kw):
    torch.manual_seed(seed)
    return build_policy("robosuite_panda", list(modalities), expert=expert, size="small",
                        backbone_kwargs={"env_dim": 6}, **kw).eval()


def noisy_inputs(model: MossModel, batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    B, H = batch["action"].shape[:2]
    x = torch.randn(B, H, model.expert.config.action_dim, generator=g)
    tau = torch.rand(B, generator=g) * 0.9 + 0.05
    futs = {m: torch.randn(B, H, s.dim, generator=g) for m, s in model.streams.items()}
    return x, tau, futs


def half_open(model: MossModel) -> MossModel:
    """silent_start: open every read gate half way, so the streams reach the action output."""
    with torch.no_grad():
        for s in model.streams.values():
            if s.gate is not None:
                s.gate.alpha.fill_(0.5)
    return model


@WITH_OPTIONS
def test_zero_streams_equals_bare_expert(expert_name, options):
    model = build(expert_name, modalities=(), **options)
    assert model.config.variant == "base" and len(model.streams) == 0
    batch = example_batch(model, 3, generator=torch.Generator().manual_seed(0))
    x, tau, _ = noisy_inputs(model, batch)
    with torch.no_grad():
        obs = model.observation(batch)
        bare = model.expert.velocity(obs, x, tau)
        v, phy, _ = model.velocity(batch, model.expert.observe(obs), x, tau, {}, {})
    assert phy == {}
    assert torch.equal(v, bare)


@WITH_OPTIONS
def test_masked_stream_equals_its_absence(expert_name, options):
    both = half_open(build(expert_name, ("tactile", "torque"), **options))
    only = build(expert_name, ("tactile",), seed=1, **options)
    state = {k: v for k, v in both.state_dict().items() if not k.startswith("streams.torque.")}
    only.load_state_dict(state, strict=True)  # same shared weights
    batch = example_batch(both, 3, generator=torch.Generator().manual_seed(0))
    batch["observation.torque.present"] = torch.zeros(3, dtype=torch.bool)
    x, tau, futs = noisy_inputs(both, batch)
    with torch.no_grad():
        ctx_a = both.expert.observe(both.observation(batch))
        va, pa, _ = both.velocity(batch, ctx_a, x, tau, futs, {m: tau for m in both.streams})
        ctx_b = only.expert.observe(only.observation(batch))
        vb, pb, _ = only.velocity(batch, ctx_b, x, tau, {"tactile": futs["tactile"]}, {"tactile": tau})
    torch.testing.assert_close(va, vb, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pa["tactile"], pb["tactile"], atol=1e-5, rtol=1e-5)
    # and the mask matters: with torque present the action output changes
    batch["observation.torque.present"] = torch.ones(3, dtype=torch.bool)
    with torch.no_grad():
        vc, _, _ = both.velocity(batch, ctx_a, x, tau, futs, {m: tau for m in both.streams})
    assert (vc - va).abs().max() > 1e-6


@WITH_OPTIONS
def test_frozen_expert_only_streams_get_gradients(expert_name, options):
    model = build(expert_name, **options).train()
    for p in list(model.expert_parameters()) + list(model.backbone_parameters()):
        p.requires_grad_(False)
    batch = example_batch(model, 4, generator=torch.Generator().manual_seed(0))
    out = model.compute_loss(batch, use_action_loss=False, generator=torch.Generator().manual_seed(2))
    out["loss"].backward()
    assert all(p.grad is None for p in model.expert.parameters())
    assert all(p.grad is None for p in model.backbone.parameters())
    stream_grads = [p.grad for p in model.stream_parameters()]
    assert all(g is not None for g in stream_grads), "every stream tensor takes part in L_phy"
    assert sum(float(g.abs().sum()) for g in stream_grads) > 0


@WITH_OPTIONS
def test_state_dict_keys_separate_parts_and_round_trip(expert_name, options, tmp_path):
    model = half_open(build(expert_name, **options))
    prefixes = {k.split(".")[0] for k in model.state_dict()}
    assert prefixes == {"expert", "streams", "backbone"}
    assert {k.split(".")[1] for k in model.state_dict() if k.startswith("streams.")} == {"tactile", "torque"}
    save_model(model, tmp_path)
    again = load_model(tmp_path)
    a, b = model.state_dict(), again.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    s1 = model.sample(batch, generator=torch.Generator().manual_seed(3))
    s2 = again.eval().sample(batch, generator=torch.Generator().manual_seed(3))
    assert torch.equal(s1.actions, s2.actions)


@pytest.mark.parametrize("kw", [dict(shared_tau=False), dict(future_prediction=False), dict(variant="single_stream")])
def test_variants_train_and_sample(expert_name, kw):
    model = build(expert_name, **kw).train()
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    out = model.compute_loss(batch)
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    if kw.get("future_prediction") is False or kw.get("variant") == "single_stream":
        assert not model.predicts_futures and float(out["phy"]) == 0.0
    s = model.eval().sample(batch, capture=True)
    assert s.actions.shape == batch["action"].shape
    members = len(model.member_names)
    assert all(a.shape[-2:] == (members, members) for a in s.attention)


def test_sample_shapes_and_attention_capture(expert_name):
    model = build(expert_name)
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    s = model.sample(batch, capture=True)
    H = model.config.horizon
    assert s.actions.shape == (2, H, 7)
    assert s.futures["tactile"].shape == (2, H, 30) and s.futures["torque"].shape == (2, H, 7)
    assert s.members[-2:] == ["tactile", "torque"]
    mass = torch.stack(s.attention)  # [L, B, N, M, M]
    rows = [i for i, n in enumerate(s.members) if n != "vlm_prefix"]
    torch.testing.assert_close(mass[..., rows, :].sum(-1), torch.ones_like(mass[..., rows, 0]), atol=1e-4, rtol=0)


def test_single_stream_dead_sensor_equals_its_absence(expert_name):
    """The TA-VLA baseline masks a dead sensor's tokens inside the expert's sequence, so it
    computes what the baseline built without that modality computes."""
    both = build(expert_name, ("tactile", "torque"), variant="single_stream")
    only = build(expert_name, ("tactile",), seed=1, variant="single_stream")
    state = {k: v for k, v in both.state_dict().items() if not k.startswith("single.encoders.torque.")}
    state["single.kind"] = state["single.kind"][:1]
    only.load_state_dict(state, strict=True)
    batch = example_batch(both, 3, generator=torch.Generator().manual_seed(0))
    batch["observation.torque.present"] = torch.zeros(3, dtype=torch.bool)
    batch["observation.tactile.past_is_pad"][:, :5] = True  # episode start: padded past steps
    x, tau, _ = noisy_inputs(both, batch)
    with torch.no_grad():
        va, _, _ = both.velocity(batch, both.expert.observe(both.observation(batch)), x, tau, {}, {})
        vb, _, _ = only.velocity(batch, only.expert.observe(only.observation(batch)), x, tau, {}, {})
    torch.testing.assert_close(va, vb, atol=1e-5, rtol=1e-5)


def test_independent_tau_draws_a_stream_time_apart_from_the_action_time(expert_name):
    model = build(expert_name, shared_tau=False)
    seen = {}

    def spy(batch, ctx, noisy_a, tau, noisy_f, stream_tau, *a, **k):
        seen["tau"], seen["stream"] = tau, stream_tau
        return MossModel.velocity(model, batch, ctx, noisy_a, tau, noisy_f, stream_tau, *a, **k)

    model.velocity = spy
    model.compute_loss(example_batch(model, 4), generator=torch.Generator().manual_seed(0))
    assert not torch.equal(seen["stream"]["tactile"], seen["tau"])
    assert not torch.equal(seen["stream"]["tactile"], seen["stream"]["torque"])
