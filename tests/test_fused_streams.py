"""The fused multi-stream path (moss_core.fused) against the per-stream path:

- same loss, gradients and sampled actions/futures (< 1e-5), for every expert moss ships
  (plus the documented user-defined one), and it really runs batched;
- the same state dict: a checkpoint saved on one path loads on the other;
- a stream masked as absent still gives the output of the model built without it;
- members of different shapes fuse only with their equals;
- the inference cache of stacked weights follows parameter updates;
- torch.compile runs both paths (slow; the cheap aot_eager backend).
"""

import pytest
import torch

from moss_core import mixture
from moss_core.builder import build_policy, example_batch
from moss_core.experts.pi0.config import GemmaConfig
from moss_core.experts.pi0.modeling import PI0Stream
from moss_core.fused import fusable_groups
from moss_core.model_files import load_model, save_model

EXPERTS = ["tiny", "gr00t_n15", "pi0"]
STREAMS = ("tactile", "torque", "wrench")


@pytest.fixture(params=EXPERTS)
def expert_name(request, tiny_expert):
    return request.param


def build(expert, modalities=STREAMS, seed=0, **kw):
    torch.manual_seed(seed)
    return build_policy("robosuite_panda", list(modalities), expert=expert, size="small",
                        backbone_kwargs={"env_dim": 6}, **kw)


def run(model, batch, fused: bool):
    """-> (loss terms, {param: grad}, sample) on the chosen path, from fixed generators."""
    model.use_fused_streams(fused).train()
    model.zero_grad(set_to_none=True)
    losses = model.compute_loss(batch, generator=torch.Generator().manual_seed(3))
    losses["loss"].backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.eval()
    sample = model.sample(batch, generator=torch.Generator().manual_seed(4))
    return {k: v.detach() for k, v in losses.items()}, grads, sample


def close(a, b):
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def spy_batched(monkeypatch) -> list[int]:
    """Record the size of every fused group the mixture runs."""
    calls: list[int] = []

    class Counting(mixture.FusedGroup):
        def __init__(self, indices, *args, **kw):
            calls.append(len(indices))
            super().__init__(indices, *args, **kw)

    monkeypatch.setattr(mixture, "FusedGroup", Counting)
    return calls


def test_fused_equals_per_stream_loss_gradients_and_sample(expert_name, monkeypatch):
    model = build(expert_name)
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    loop_loss, loop_grads, loop_sample = run(model, batch, fused=False)
    calls = spy_batched(monkeypatch)
    fused_loss, fused_grads, fused_sample = run(model, batch, fused=True)
    if expert_name == "tiny":  # its block kind has no stacked form: on the fused path it runs per member
        assert calls == []
    else:
        assert calls and set(calls) == {len(STREAMS)}, "the fused path did not batch the three streams"
    assert set(loop_loss) == set(fused_loss)
    for k in loop_loss:
        close(fused_loss[k], loop_loss[k])
    assert set(fused_grads) == set(loop_grads)
    assert any(n.startswith("streams.") for n in fused_grads)
    for n in loop_grads:
        close(fused_grads[n], loop_grads[n])
    close(fused_sample.actions, loop_sample.actions)
    for m in STREAMS:
        close(fused_sample.futures[m], loop_sample.futures[m])


def test_checkpoints_load_on_either_path(expert_name, tmp_path):
    loop = build(expert_name).eval()
    save_model(loop, tmp_path / "loop")
    fused = load_model(tmp_path / "loop", fused_streams=True).eval()
    assert fused.config.fused_streams and not loop.config.fused_streams
    assert list(fused.state_dict()) == list(loop.state_dict())
    batch = example_batch(loop, 1, generator=torch.Generator().manual_seed(0))
    def g(seed=5):
        return torch.Generator().manual_seed(seed)
    close(fused.sample(batch, generator=g()).actions, loop.sample(batch, generator=g()).actions)
    save_model(fused, tmp_path / "fused")  # and back: a fused model's checkpoint on the per-stream path
    back = load_model(tmp_path / "fused", fused_streams=False).eval()
    assert not back.config.fused_streams
    close(back.sample(batch, generator=g()).actions, loop.sample(batch, generator=g()).actions)


def test_masked_stream_on_the_fused_path_equals_its_absence(expert_name):
    full = build(expert_name, fused_streams=True).eval()
    fewer = build(expert_name, ("tactile", "torque"), seed=1, fused_streams=True).eval()
    fewer.load_state_dict({k: v for k, v in full.state_dict().items() if not k.startswith("streams.wrench.")})
    batch = example_batch(full, 3, generator=torch.Generator().manual_seed(0))
    batch["observation.wrench.present"] = torch.zeros(3, dtype=torch.bool)
    def g(seed=6):
        return torch.Generator().manual_seed(seed)
    masked, absent = full.sample(batch, generator=g()), fewer.sample(batch, generator=g())
    close(masked.actions, absent.actions)
    batch["observation.wrench.present"] = torch.ones(3, dtype=torch.bool)
    assert (full.sample(batch, generator=g()).actions - masked.actions).abs().max() > 1e-6


def test_members_fuse_only_with_members_of_equal_shapes():
    narrow = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16)
    wide = GemmaConfig(width=48, depth=2, mlp_dim=96, num_heads=2, num_kv_heads=1, head_dim=16)
    members = [PI0Stream(wide, 3, 4), PI0Stream(narrow, 5, 4), PI0Stream(wide, 7, 4), PI0Stream(narrow, 3, 4)]
    xs = [torch.zeros(1, 8, m.width) for m in members]
    assert fusable_groups(members, xs, [None] * 4, range(4)) == [[0, 2], [1, 3]]
    assert fusable_groups(members, xs, [None] * 4, [0, 1, 2]) == [[0, 2]]  # only candidates fuse
    xs[2] = torch.zeros(1, 6, 48)  # fewer tokens: no longer stackable
    assert fusable_groups(members, xs, [None] * 4, range(4)) == [[1, 3]]


def test_inference_cache_follows_parameter_updates(expert_name):
    model = build(expert_name, fused_streams=True).eval()
    batch = example_batch(model, 1, generator=torch.Generator().manual_seed(0))
    def g(seed=7):
        return torch.Generator().manual_seed(seed)
    before = model.sample(batch, generator=g()).actions  # fills the cache
    with torch.no_grad():
        for p in model.streams.parameters():
            p.mul_(1.5)  # in place, as an optimiser step or load_state_dict updates them
    after = model.sample(batch, generator=g()).actions
    reference = model.use_fused_streams(False).sample(batch, generator=g()).actions
    close(after, reference)
    assert (after - before).abs().max() > 1e-6


# two layers instead of the small size's four: dynamo traces every layer, and what is compiled per
# layer is the same
SHALLOW = {"gr00t_n15": {"num_layers": 2}, "pi0": {"prefix": {"depth": 2}, "expert": {"depth": 2}}}


@pytest.mark.slow
@pytest.mark.parametrize("expert", ["gr00t_n15", "pi0"])
def test_torch_compile_runs_both_paths(expert):
    torch._dynamo.reset()
    model = build(expert, ("tactile", "torque"), expert_overrides=SHALLOW[expert]).eval()
    batch = example_batch(model, 1, generator=torch.Generator().manual_seed(0))
    x = torch.randn(1, model.config.horizon, model.expert.config.action_dim, generator=torch.Generator().manual_seed(1))
    tau = torch.full((1,), 0.5)
    futs = {m: torch.randn(1, model.config.horizon, s.dim) for m, s in model.streams.items()}

    def velocity(batch, x, tau, futs):
        ctx = model.expert.observe(model.observation(batch))
        return model.velocity(batch, ctx, x, tau, futs, {m: tau for m in futs})[:2]

    with torch.no_grad():
        eager_act, eager_phy = velocity(batch, x, tau, futs)
        for fused in (False, True):
            model.use_fused_streams(fused)
            torch._dynamo.reset()
            act, phy = torch.compile(velocity, backend="aot_eager")(batch, x, tau, futs)
            close(act, eager_act)
            for m in futs:
                close(phy[m], eager_phy[m])


# -- FLOP counting (moss_core.build_table) ----------------------------------------------------------
@pytest.mark.parametrize("expert", ["gr00t_n15", pytest.param("pi0", marks=pytest.mark.slow)])
def test_flop_split_is_the_same_on_real_and_meta_tensors_and_adds_up(expert):
    from moss_core.builder import build_from_config
    from moss_core.build_table import count_flops

    real = build(expert, ("tactile", "torque"))
    with torch.device("meta"):
        meta = build_from_config(real.config)
        bare = build_from_config(build(expert, ()).config)
    on_real, on_meta = count_flops(real), count_flops(meta)
    assert on_real == on_meta  # with --out (real tensors) and without (meta): one method
    assert all(f > 0 for f in on_real.streams.values())
    bare_count = count_flops(bare)
    assert bare_count.streams == {}
    assert on_real.bare + sum(on_real.streams.values()) == on_real.total
    assert on_real.bare == bare_count.total  # the streams' shares are exactly what they add


@pytest.mark.parametrize("options", [{"silent_start": True}, {"stream_width": 16}], ids=["silent", "lean"])
def test_flop_split_adds_up_with_the_stream_options(options):
    """The counter sees the gated joint attention (silent start) and narrow streams: shares still add up."""
    from moss_core.build_table import count_flops

    count = count_flops(build("gr00t_n15", ("tactile", "torque"), **options))
    assert all(f > 0 for f in count.streams.values())
    assert count.bare + sum(count.streams.values()) == count.total
