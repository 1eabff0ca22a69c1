"""The two stream options beyond the paper, for both shipped experts:

- ``silent_start``: at initialisation the action velocity is the bare expert's bit for bit
  (any number of streams), the streams still see the expert, the read gates receive
  gradients and open, a gate held closed keeps the action output the bare expert's through
  training, and a fully open gate is the paper's joint attention;
- ``stream_width``: lean streams keep heads / kv heads / head_dim / depth / block kinds, are
  smaller, train and sample; bad widths are one clear error.
"""

from __future__ import annotations

import pytest
import torch

from moss_core.builder import build_policy, example_batch
from moss_core.model import MossConfig, MossModel
from moss_core.model_files import load_model, save_model
from moss_core.read_gate import open_relu
from moss_core.recipe.runner import set_trainable

EXPERTS = ["gr00t_n15", "pi0"]
MODALITIES = {1: ("torque",), 2: ("tactile", "torque"), 3: ("tactile", "torque", "wrench")}
NARROW = 32  # below both small experts' widths (gr00t_n15 128, pi0 48)


def build(expert, modalities=("tactile", "torque"), seed=0, **kw):
    torch.manual_seed(seed)
    return build_policy("robosuite_panda", list(modalities), expert=expert, size="small",
                        backbone_kwargs={"env_dim": 6}, **kw).eval()


def inputs(model: MossModel, batch_size=3, seed=1):
    batch = example_batch(model, batch_size, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(seed)
    H = model.config.horizon
    x = torch.randn(batch_size, H, model.expert.config.action_dim, generator=g)
    tau = torch.rand(batch_size, generator=g) * 0.9 + 0.05
    futs = {m: torch.randn(batch_size, H, s.dim, generator=g) for m, s in model.streams.items()}
    return batch, x, tau, futs


def velocities(model: MossModel, batch, x, tau, futs):
    """-> (MoSS action velocity, the bare expert's on the same weights, stream outputs)"""
    obs = model.observation(batch)
    bare = model.expert.velocity(obs, x, tau)
    v, phy, _ = model.velocity(batch, model.expert.observe(obs), x, tau, futs, {m: tau for m in model.streams})
    return v, bare, phy


def open_gates(model: MossModel, value: float) -> None:
    with torch.no_grad():
        for s in model.streams.values():
            s.gate.alpha.fill_(value)


# -- silent start --------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("width", [0, NARROW])
@pytest.mark.parametrize("expert", EXPERTS)
def test_silent_start_action_equals_bare_expert_at_init(expert, n, width):
    model = build(expert, MODALITIES[n], silent_start=True, stream_width=width)
    assert len(model.streams) == n
    with torch.no_grad():
        v, bare, phy = velocities(model, *inputs(model))
        assert torch.equal(v, bare)
        # the same streams with the gates open change the action output: the gate is what closes it
        open_gates(model, 1.0)
        v_open, _, _ = velocities(model, *inputs(model))
    assert (v_open - bare).abs().max() > 1e-4
    assert set(phy) == set(MODALITIES[n])


@pytest.mark.parametrize("expert", EXPERTS)
def test_silent_streams_still_see_the_expert(expert):
    """Closed gates silence the streams for the expert, not the expert for the streams."""
    model = build(expert, silent_start=True)
    batch, x, tau, futs = inputs(model)
    with torch.no_grad():
        _, _, phy = velocities(model, batch, x, tau, futs)
        _, _, phy_other = velocities(model, batch, x + 1.0, tau, futs)  # other noisy actions, same streams
    assert (phy["torque"] - phy_other["torque"]).abs().max() > 1e-5


@pytest.mark.parametrize("expert", EXPERTS)
def test_fully_open_gate_is_the_papers_joint_attention(expert):
    """t = 1 (alpha = 1) on every stream: the logit bias log t vanishes, the model is the
    paper-faithful one with the same weights."""
    silent = build(expert, silent_start=True)
    paper = build(expert, seed=5)
    paper.load_state_dict({k: v for k, v in silent.state_dict().items() if ".gate." not in k}, strict=True)
    open_gates(silent, 1.0)
    batch, x, tau, futs = inputs(silent)
    with torch.no_grad():
        v_s, _, phy_s = velocities(silent, batch, x, tau, futs)
        v_p, _, phy_p = velocities(paper, batch, x, tau, futs)
    torch.testing.assert_close(v_s, v_p, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(phy_s["tactile"], phy_p["tactile"], atol=1e-5, rtol=1e-5)
    # the attention maps agree too (capture path), and closed gates put zero mass on the streams
    s_open = silent.sample(batch, capture=True, generator=torch.Generator().manual_seed(3))
    s_paper = paper.sample(batch, capture=True, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(torch.stack(s_open.attention), torch.stack(s_paper.attention), atol=1e-5, rtol=0)
    open_gates(silent, 0.0)
    closed = torch.stack(silent.sample(batch, capture=True).attention)  # [L, B, N, M, M]
    action = silent.member_names.index("action")
    assert torch.equal(closed[..., action, -2:], torch.zeros_like(closed[..., action, -2:]))


@pytest.mark.parametrize("expert", EXPERTS)
def test_read_gates_get_gradients_and_open_in_training(expert):
    model = build(expert, silent_start=True).train()
    batch = example_batch(model, 4, generator=torch.Generator().manual_seed(0))
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(2))
    out["loss"].backward()
    grads = torch.stack([s.gate.alpha.grad for s in model.streams.values()])  # [N, J]
    assert torch.isfinite(grads).all() and (grads != 0).any(), "the loss reaches the closed gates"
    # a plain gradient step opens every gate whose gradient asks for it (descent: grad < 0)
    with torch.no_grad():
        for s in model.streams.values():
            s.gate.alpha -= 0.5 * s.gate.alpha.grad.sign()
    gates = torch.stack([s.read_gate() for s in model.streams.values()])
    assert torch.equal(gates > 0, grads < 0) and (gates > 0).any()
    with torch.no_grad():
        v, bare, _ = velocities(model.eval(), *inputs(model))
    assert (v - bare).abs().max() > 1e-6, "an open gate lets the streams into the action output"


def train_steps(model: MossModel, steps: int, train_expert: bool, lr: float = 1e-3) -> None:
    """AdamW on L (or L_phy with the expert frozen), gates held closed (requires_grad False)."""
    model.train()
    set_trainable(model, train_expert, train_backbone=False)  # the runner's own stage freezing
    for s in model.streams.values():
        s.gate.alpha.requires_grad_(False)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=1e-2)
    for step in range(steps):
        batch = example_batch(model, 4, generator=torch.Generator().manual_seed(10 + step))
        out = model.compute_loss(batch, use_action_loss=train_expert, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    model.eval()


@pytest.mark.parametrize("expert", EXPERTS)
def test_closed_gate_keeps_the_bare_expert_through_training(expert):
    model = build(expert, silent_start=True)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ins = inputs(model)
    with torch.no_grad():
        bare0 = velocities(model, *ins)[1]
    train_steps(model, 3, train_expert=False)  # stage 1: streams move, expert frozen
    moved = [k for k in before if k.startswith("streams.") and not torch.equal(before[k], model.state_dict()[k])]
    assert moved and not any(".gate." in k for k in moved)
    with torch.no_grad():
        v, bare, _ = velocities(model, *ins)
    assert torch.equal(bare, bare0) and torch.equal(v, bare)
    train_steps(model, 2, train_expert=True)  # stage 2: the expert moves too; still only its own output
    with torch.no_grad():
        v, bare, _ = velocities(model, *ins)
    assert not torch.equal(bare, bare0) and torch.equal(v, bare)


def test_open_relu_is_a_relu_that_keeps_the_opening_gradient():
    alpha = torch.tensor([-0.5, 0.0, 0.0, 0.5, 0.5], requires_grad=True)
    t = open_relu(alpha)
    assert torch.equal(t, alpha.detach().clamp_min(0))
    t.backward(torch.tensor([1.0, 1.0, -1.0, 1.0, -1.0]))
    # closed: a closing gradient (descent lowers alpha) is dropped, an opening one kept; open: all kept
    assert alpha.grad.tolist() == [0.0, 0.0, -1.0, 1.0, -1.0]


# -- lean streams --------------------------------------------------------------------------------
@pytest.mark.parametrize("expert", EXPERTS)
def test_narrow_stream_keeps_joint_attention_shapes_and_trains(expert):
    full = build(expert)
    lean = build(expert, stream_width=NARROW)
    assert lean.config.stream_width == NARROW
    for m in lean.streams:
        member, ref = lean.streams[m].member, full.streams[m].member
        assert member.width == NARROW and ref.width == full.expert.width
        assert len(member.blocks) == len(ref.blocks)
        assert [b.joint for b in member.blocks] == [b.joint for b in ref.blocks]
        assert sum(p.numel() for p in lean.streams[m].parameters()) < sum(p.numel() for p in full.streams[m].parameters())
    # the lean streams' Q/K/V have the expert's heads / kv heads / head_dim: joint attention
    # (which asserts it) runs, and their residual stream is narrow
    batch, x, tau, futs = inputs(lean)
    with torch.no_grad():
        ctx = lean.expert.observe(lean.observation(batch))
        _, _, res = lean.velocity(batch, ctx, x, tau, futs, {m: tau for m in lean.streams}, capture=True)
    assert [h.shape[-1] for h in res.hidden[-2:]] == [NARROW, NARROW]
    lean.train()
    out = lean.compute_loss(example_batch(lean, 2, generator=torch.Generator().manual_seed(0)))
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and float(out["phy"].detach()) > 0
    assert all(p.grad is not None for p in lean.stream_parameters())
    s = lean.eval().sample(batch, capture=True)
    assert s.actions.shape == (3, lean.config.horizon, 7)
    assert s.futures["tactile"].shape == (3, lean.config.horizon, 30) and torch.isfinite(s.actions).all()


@pytest.mark.parametrize("kw", [{"stream_width": NARROW}, {"silent_start": True},
                                {"stream_width": NARROW, "silent_start": True}])
@pytest.mark.parametrize("expert", EXPERTS)
def test_options_round_trip_through_save_and_load(expert, kw, tmp_path):
    model = build(expert, **kw)
    if model.config.silent_start:
        open_gates(model, 0.3)  # a trained, partly open gate must survive the round trip
    save_model(model, tmp_path)
    again = load_model(tmp_path).eval()
    assert again.config == model.config
    a, b = model.state_dict(), again.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    batch = example_batch(model, 2, generator=torch.Generator().manual_seed(0))
    s1 = model.sample(batch, generator=torch.Generator().manual_seed(3))
    s2 = again.sample(batch, generator=torch.Generator().manual_seed(3))
    assert torch.equal(s1.actions, s2.actions)


def test_config_without_the_options_reads_as_paper_faithful():
    """A config.json written before these options existed loads with both off."""
    cfg = MossConfig(embodiment="franka", expert="pi0", modalities=("torque",), modality_dims=(7,))
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("silent_start", "stream_width")}
    again = MossConfig.from_dict(old)
    assert again == cfg and not again.silent_start and again.stream_width == 0


@pytest.mark.parametrize("expert,width", [("gr00t_n15", 31), ("pi0", 7), ("gr00t_n15", -4), ("pi0", 2.5)])
def test_incompatible_width_is_one_clear_error(expert, width):
    with pytest.raises(ValueError, match=r"(?i)stream.width") as err:
        build(expert, stream_width=width)
    assert "\n" not in str(err.value) and str(width) in str(err.value)


def test_expert_that_cannot_narrow_names_itself(tiny_expert):
    assert len(build("tiny", stream_width=0).streams) == 2  # its own width is always fine
    with pytest.raises(ValueError, match="expert 'tiny' cannot build streams of width 16"):
        build("tiny", stream_width=16)


@pytest.mark.parametrize("kw", [{"silent_start": True}, {"stream_width": NARROW}])
def test_options_refuse_the_single_stream_baseline(kw):
    with pytest.raises(ValueError, match="single_stream"):
        build("pi0", variant="single_stream", **kw)
