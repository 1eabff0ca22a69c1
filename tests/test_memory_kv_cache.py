"""The cross-attention K/V of h_t kept across the denoising steps of one ``sample()`` call
(gr00t_n15.blocks.MemoryKV, attached by ``ActionExpert.sampling_context``):

- cached and uncached ``sample()`` (``cache_static=False``) give the same actions and
  physical futures, with 0, 1 and 2 streams, on the per-stream and the fused path, with and
  without an inpainted prefix (and pi0's prefix cache still agrees with its absence);
- every cross block projects h_t to K and V once per call when cached and once per denoising
  step when not (counted at the projections themselves: the Linear modules on the per-stream
  path, the stacked kernel on the fused path);
- a second call with another observation gives that observation's uncached result;
- training (``compute_loss``) never reads it: every pass projects, gradients reach W_k, W_v
  and are those of a model that never sampled;
- the FLOPs it saves are exactly the K/V projections of the later steps;
- torch.compile of the per-step velocity (what benchmarks/latency.py compiles) traces it as
  one graph, loop and fused (slow; the cheap aot_eager backend).
"""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from moss_core.builder import build_policy, example_batch
from moss_core.experts.gr00t_n15 import stacked
from moss_core.experts.gr00t_n15.blocks import DiTCrossBlock

STREAMS = ("tactile", "torque")


def build(n_streams: int, fused: bool = False, expert: str = "gr00t_n15", seed: int = 0, **kw):
    torch.manual_seed(seed)
    return build_policy("robosuite_panda", list(STREAMS[:n_streams]), expert=expert, size="small",
                        backbone_kwargs={"env_dim": 6}, fused_streams=fused, **kw).eval()


def batch_for(model, seed: int = 0, batch_size: int = 2):
    return example_batch(model, batch_size, generator=torch.Generator().manual_seed(seed))


def sample(model, batch, cached: bool, seed: int = 1, **kw):
    return model.sample(batch, generator=torch.Generator().manual_seed(seed), cache_static=cached, **kw)


def assert_same_sample(a, b):
    torch.testing.assert_close(a.actions, b.actions, atol=1e-6, rtol=0)
    assert set(a.futures) == set(b.futures)
    for m in a.futures:
        torch.testing.assert_close(a.futures[m], b.futures[m], atol=1e-6, rtol=0)


def cross_blocks(model) -> dict[str, DiTCrossBlock]:
    """Every cross block of the model (the action member's and each stream's), by module path."""
    return {n: b for n, b in model.named_modules() if isinstance(b, DiTCrossBlock)}


class ProjectionCounter:
    """Counts the K/V projections of h_t: calls of each cross block's to_k / to_v (per-stream
    path) and stacked kernels fed the memory [G, B*S, Dc] (fused path)."""

    def __init__(self, model, monkeypatch):
        self.to_k = {n: 0 for n in cross_blocks(model)}
        self.to_v = dict(self.to_k)
        self.stacked = 0
        self.handles = []
        for name, block in cross_blocks(model).items():
            for counts, linear in ((self.to_k, block.attn1.to_k), (self.to_v, block.attn1.to_v)):
                self.handles.append(linear.register_forward_hook(self._hook(counts, name)))
        cond_dim = model.expert.config.cond_dim
        original = stacked.stacked_linear

        def counting(x, weight, bias=None):
            if weight.shape[1] == cond_dim:  # the only stacked linear whose input is h_t
                self.stacked += 1
            return original(x, weight, bias)

        monkeypatch.setattr(stacked, "stacked_linear", counting)

    @staticmethod
    def _hook(counts, name):
        def hook(module, args, out):
            counts[name] += 1
        return hook

    def remove(self):
        for h in self.handles:
            h.remove()


@pytest.mark.parametrize("n_streams", [0, 1, 2])
@pytest.mark.parametrize("fused", [False, True], ids=["loop", "fused"])
@pytest.mark.parametrize("prefix", [0, 5], ids=["plain", "inpainted"])
def test_cached_sample_equals_uncached(n_streams, fused, prefix):
    model = build(n_streams, fused)
    batch = batch_for(model)
    kw = {}
    if prefix:
        kw["prefix_actions"] = torch.randn(2, prefix, model.config.action_dim, generator=torch.Generator().manual_seed(9))
    cached, uncached = sample(model, batch, True, **kw), sample(model, batch, False, **kw)
    assert_same_sample(cached, uncached)
    assert set(cached.futures) == set(STREAMS[:n_streams])
    if prefix:
        torch.testing.assert_close(cached.actions[:, :prefix], kw["prefix_actions"])


def test_pi0_prefix_cache_still_equals_recomputing():
    model = build(2, expert="pi0")
    batch = batch_for(model)
    assert_same_sample(sample(model, batch, True), sample(model, batch, False))


@pytest.mark.parametrize("n_streams,fused", [(0, False), (1, False), (2, False), (2, True)],
                         ids=["bare", "1-loop", "2-loop", "2-fused"])
def test_kv_of_h_t_projected_once_per_cross_block_per_call(n_streams, fused, monkeypatch):
    model = build(n_streams, fused)
    batch = batch_for(model)
    steps = model.expert.config.num_inference_steps
    assert steps > 1
    blocks = cross_blocks(model)
    per_member = len(cross_blocks(model.expert))
    assert per_member > 0 and len(blocks) == per_member * (1 + n_streams)
    # on the fused path the streams' blocks run as stacked forms (one kernel per layer for the group)
    in_group = {n for n in blocks if fused and n.startswith("streams.")}
    for cached, per_call in ((True, 1), (False, steps)):
        counter = ProjectionCounter(model, monkeypatch)
        sample(model, batch, cached)
        counter.remove()
        for name in blocks:
            expected = 0 if name in in_group else per_call
            assert counter.to_k[name] == expected, (name, cached, counter.to_k[name])
            assert counter.to_v[name] == expected, (name, cached, counter.to_v[name])
        assert counter.stacked == (per_member * per_call if in_group else 0), (cached, counter.stacked)


@pytest.mark.parametrize("fused", [False, True], ids=["loop", "fused"])
def test_a_new_observation_is_not_served_the_previous_calls_kv(fused):
    model = build(2, fused)
    first, second = batch_for(model, seed=0), batch_for(model, seed=10)
    a = sample(model, first, True)
    b = sample(model, second, True)
    assert_same_sample(b, sample(model, second, False))
    assert (a.actions - b.actions).abs().max() > 1e-4  # the observations lead to different actions
    again = sample(model, first, True)  # and back: the first observation's own result
    assert_same_sample(again, a)


def loss_grads(model, batch) -> dict[str, torch.Tensor]:
    model.train()
    model.zero_grad(set_to_none=True)
    model.compute_loss(batch, generator=torch.Generator().manual_seed(3))["loss"].backward()
    model.eval()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("fused", [False, True], ids=["loop", "fused"])
def test_compute_loss_never_reads_the_sampling_cache(fused, monkeypatch):
    batch = batch_for(build(2, fused))
    fresh = loss_grads(build(2, fused), batch)  # a model that never sampled
    model = build(2, fused)
    sample(model, batch, True)  # fills a call's cache
    counter = ProjectionCounter(model, monkeypatch)
    after = loss_grads(model, batch)
    counter.remove()
    in_group = {n for n in counter.to_k if fused and n.startswith("streams.")}
    for name in counter.to_k:  # every training pass projects h_t itself
        assert counter.to_k[name] == counter.to_v[name] == (0 if name in in_group else 1), name
    assert counter.stacked == (len(cross_blocks(model.expert)) if fused else 0)
    assert set(after) == set(fresh)
    for name in (f"{n}.attn1.{p}.weight" for n in cross_blocks(model) for p in ("to_k", "to_v")):
        assert name in after and after[name].abs().max() > 0, f"no gradient reached {name}"
    for name in fresh:
        torch.testing.assert_close(after[name], fresh[name], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("fused", [False, True], ids=["loop", "fused"])
def test_flops_saved_are_the_kv_projections_of_the_later_steps(fused):
    model = build(2, fused)
    batch = example_batch(model, 1, generator=torch.Generator().manual_seed(0))
    S = model.observation(batch).features.shape[1]
    steps = model.expert.config.num_inference_steps

    def flops(cached: bool) -> int:
        counter = FlopCounterMode(display=False)
        with counter:
            sample(model, batch, cached)
        return counter.get_total_flops()

    # K and V of h_t [1, S, Dc] per cross block: 2 * S * Dc * (N*H) each (the counter counts
    # multiply-adds twice, biases not at all)
    per_step = sum(2 * S * lin.in_features * lin.out_features
                   for b in cross_blocks(model).values() for lin in (b.attn1.to_k, b.attn1.to_v))
    assert flops(False) - flops(True) == (steps - 1) * per_step


@pytest.mark.slow
@pytest.mark.parametrize("fused", [False, True], ids=["loop", "fused"])
def test_compiled_velocity_with_the_cache_equals_eager(fused):
    torch._dynamo.reset()
    # same seed: the same weights; two layers, since dynamo traces every layer alike
    model, twin = (build(2, fused, expert_overrides={"num_layers": 2}) for _ in range(2))
    first, second = batch_for(model, batch_size=1), batch_for(model, seed=10, batch_size=1)
    # compiled first, on a model that never ran: what the cache keys on is created inside the graph
    # fullgraph: a cache lookup that torch.compile cannot trace fails here, not silently in eager
    model.velocity = torch.compile(model.velocity, backend="aot_eager", fullgraph=True)
    try:
        compiled = [sample(model, b, True) for b in (first, second)]
    finally:
        del model.velocity
        torch._dynamo.reset()
    for c, b in zip(compiled, (first, second)):
        assert_same_sample(c, sample(twin, b, False))
