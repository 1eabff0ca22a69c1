"""The MoSS model: a pretrained action expert V_psi plus N physical streams V_phi_i (paper §3.1).

    mixture = expert.members() + [stream_1.member, ..., stream_N.member]

Every stream mirrors the action member (same depth, heads, head_dim, block kinds) and is
randomly initialised; at each self-attention layer all members attend jointly
(moss_core.attention), everything else stays per stream.  A stream whose sensor is absent
is masked out of the joint attention as keys, so the action output equals that of the model
built without it.  With no streams the model computes exactly what the bare expert computes.

Variants (the paper's baselines and ablations):
    "moss"          decoupled streams (default)
    "single_stream" TA-VLA style: each modality's past window is encoded into tokens that
                    join the expert's own token sequence (no separate stream)
    "base"          the bare expert, no physical input
``future_prediction=False`` keeps the streams but drops the noisy future window and L_phy.
``fused_streams=True`` runs streams of equal shapes as one batched computation per block
(moss_core.fused): same weights, same state dict, the same result up to float rounding.

Options beyond the paper (both off by default, the paper-faithful model):
    ``silent_start``  each stream owns a read gate per joint layer (moss_core.read_gate),
                      initialised closed: at initialisation the action output is the bare
                      expert's exactly, while the streams already see the expert.
    ``stream_width``  the streams' residual width (and MLPs) narrowed to this width; heads,
                      kv heads, head_dim, depth and block kinds stay the expert's, so joint
                      attention is unchanged (Q/K/V project up to heads x head_dim, the output
                      projection back down).  0 = the expert's width.
A third, ``init_streams_from_expert`` (recipe ``stream_init = "expert"``), is a way to
initialise, not a shape: the streams' members start as copies of the action member.

Objective (paper §3.3): L = L_act + lambda_phy * L_phy,
    L_act = || v_psi - target(A_t, eps) ||^2,
    L_phy = sum_i || v_phi_i - target(m^i_{t+1:t+H}, eps_i) ||^2,
with one shared flow time tau by default (``shared_tau=False``: one tau per stream).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.experts.base import ActionExpert, MemberTokens, Observation, PhysicalMember
from moss_core.flow import flow_loss
from moss_core.mixture import run_mixture
from moss_core.read_gate import ReadGate
from moss_core.specs import ModalitySpec

VARIANTS = ("moss", "single_stream", "base")
ACTION = "<action>"  # the action chunk's key among the samples being denoised (no modality name has "<")


@dataclass(frozen=True)
class MossConfig:
    """Everything needed to rebuild the model (saved as config.json beside the weights)."""

    embodiment: str
    expert: str
    size: str = "small"
    modalities: tuple[str, ...] = ()
    modality_dims: tuple[int, ...] = ()  # sensor dims on this embodiment, same order
    backbone: str = "lowdim"
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)
    expert_overrides: dict[str, Any] = field(default_factory=dict)
    variant: str = "moss"
    future_prediction: bool = True
    shared_tau: bool = True
    action_dim: int = 0  # the embodiment's action width (<= the expert's padded width)
    state_dim: int = 0
    horizon: int = 16  # H, from the expert config
    # run streams of equal shapes as one batched computation per block (moss_core.fused); the
    # weights and the result are those of the per-stream path, so it can differ at load time
    fused_streams: bool = False
    silent_start: bool = False  # streams' read gates start closed (beyond the paper)
    stream_width: int = 0  # residual width of each stream, 0 = the expert's (beyond the paper)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant '{self.variant}' not in {', '.join(VARIANTS)}")
        if isinstance(self.stream_width, bool) or not isinstance(self.stream_width, int) or self.stream_width < 0:
            raise ValueError(f"stream_width must be an int >= 0 (0 = the expert's width), got {self.stream_width!r}")
        if self.variant == "single_stream":
            for name, on in (("silent_start", self.silent_start), ("stream_width", self.stream_width)):
                if on:
                    raise ValueError(f"{name} shapes the decoupled streams; variant 'single_stream' has none "
                                     f"(use variant 'moss', or {name} off)")
        if len(self.modalities) != len(self.modality_dims):
            raise ValueError("modalities and modality_dims differ in length")
        if self.variant == "base" and self.modalities:
            raise ValueError(f"variant 'base' takes no modalities, got {', '.join(self.modalities)}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["modalities"], d["modality_dims"] = list(self.modalities), list(self.modality_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MossConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown MossConfig field(s) {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        d["modalities"] = tuple(d.get("modalities", ()))
        d["modality_dims"] = tuple(d.get("modality_dims", ()))
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


class PhysicalStream(nn.Module):
    """V_phi_i: the modality's encoder (past window -> tokens), a member mirroring the
    action expert, and the modality's prediction head (tokens -> future velocity).

    width:        the stream's residual width (0 = the expert's): encoder, member and head
                  are built at it (``mirror_member``).
    silent_start: adds ``gate`` (``ReadGate``, one per joint layer, closed at init): how much
                  the expert's queries read this stream's keys."""

    def __init__(self, spec: ModalitySpec, dim: int, expert: ActionExpert, future_prediction: bool = True,
                 width: int = 0, silent_start: bool = False):
        super().__init__()
        self.name, self.dim = spec.name, dim
        self.future_prediction = future_prediction
        H, D = expert.config.horizon, width or expert.width
        self.encoder = spec.make_encoder(D, H, dim)  # built first: the paper path's seeded init order
        self.member: PhysicalMember = mirror_member(expert, dim, width)
        self.head = spec.make_head(D, H, dim) if future_prediction else None
        self.gate = ReadGate(sum(bool(b.joint) for b in self.member.blocks)) if silent_start else None

    def read_gate(self) -> Tensor | None:
        """t [J] >= 0 per joint layer (None without silent_start)."""
        return None if self.gate is None else self.gate()

    def embed(self, ctx: Any, past: Tensor, past_is_pad: Tensor | None, present: Tensor | None,
              noisy_future: Tensor | None, tau: Tensor) -> MemberTokens:
        """past [B, H, d] (m_{t-H+1:t}), noisy_future [B, H, d] or None, tau [B] -> tokens."""
        past_tokens = self.encoder(past)  # [B, Tp, D]
        tokens = self.member.embed(ctx, noisy_future if self.future_prediction else None, tau, past=past_tokens)
        Tp, Tf = past_tokens.shape[1], tokens.valid.shape[1] - past_tokens.shape[1]
        valid = token_validity(past, Tp, past_is_pad, present)
        if Tf:  # the future tokens exist whenever the sensor does
            valid = torch.cat([valid, token_validity(past, Tf, None, present)], dim=1)
        tokens.valid = valid & tokens.valid
        return tokens

    def predict(self, hidden: Tensor, tokens: MemberTokens) -> Tensor:
        """final hidden of this member -> future velocity [B, H, d]"""
        return self.head(self.member.readout(hidden, tokens))


def mirror_member(expert: ActionExpert, dim: int, width: int = 0) -> PhysicalMember:
    """``expert.mirror(dim)``, at residual width ``width`` when it is given (> 0) and differs
    from the expert's.  An expert whose ``mirror`` takes no ``width`` cannot narrow its
    streams: that is an error naming it."""
    if not width or width == expert.width:
        return expert.mirror(dim)
    if "width" not in inspect.signature(expert.mirror).parameters:
        raise ValueError(f"expert '{expert.name}' cannot build streams of width {width}: its mirror(dim) takes no "
                         f"width; use stream_width 0 (its width {expert.width})")
    member = expert.mirror(dim, width=width)
    if member.width != width:
        raise ValueError(f"expert '{expert.name}' built a stream of width {member.width} when asked for {width}")
    return member


class SingleStreamTokens(nn.Module):
    """TA-VLA-style baseline: every modality's past window becomes tokens inside the
    expert's own sequence (concatenated as ``extra`` tokens)."""

    def __init__(self, specs: dict[str, ModalitySpec], dims: dict[str, int], expert: ActionExpert):
        super().__init__()
        H, D = expert.config.horizon, expert.width
        self.encoders = nn.ModuleDict({m: specs[m].make_encoder(D, H, dims[m]) for m in specs})
        self.kind = nn.Parameter(torch.randn(len(specs), D) * 0.02)

    def forward(self, inputs: dict[str, tuple[Tensor, Tensor | None, Tensor | None]]) -> tuple[Tensor, Tensor]:
        """inputs {m: (past [B, H, d], past_is_pad [B, H] | None, present [B] | None)} ->
        extra tokens [B, sum_m T_m, D] and their validity [B, sum_m T_m] (padded steps and
        dead sensors are masked, as the decoupled streams mask them)."""
        tokens, valid = [], []
        for i, (m, enc) in enumerate(self.encoders.items()):
            past, pad, present = inputs[m]
            t = enc(past) + self.kind[i]
            v = token_validity(past, t.shape[1], pad, present)
            tokens.append(t)
            valid.append(v)
        return torch.cat(tokens, dim=1), torch.cat(valid, dim=1)


def token_validity(past: Tensor, n_tokens: int, past_is_pad: Tensor | None, present: Tensor | None) -> Tensor:
    """[B, n_tokens] bool for an encoder's past tokens: a padded step masks its token when the
    encoder keeps one token per step; a dead sensor (present False) masks them all."""
    B = past.shape[0]
    valid = torch.ones(B, n_tokens, dtype=torch.bool, device=past.device)
    if past_is_pad is not None and past_is_pad.shape[1] == n_tokens:
        valid &= ~past_is_pad.bool()
    if present is not None:
        valid &= present.bool()[:, None]
    return valid


@dataclass
class SampleOutput:
    actions: Tensor  # [B, H, A] in the (normalised) space the model was trained in
    futures: dict[str, Tensor]  # {m: [B, H, d]}
    attention: list[Tensor] | None = None  # per joint layer [B, N, M, M], mean over denoising steps
    members: list[str] = field(default_factory=list)


@dataclass
class NoisyInputs:
    """One training draw of the flow: the clean targets, their noise, tau and the noisy samples.

    Every tensor is in the expert's padded action space or the stream's own dim."""

    ctx: Any  # the expert's context of the observation (h_t and what its members read)
    obs: Observation
    actions: Tensor  # A_t padded to the expert's action dim [B, H, A_e]
    eps: Tensor  # [B, H, A_e]
    tau: Tensor  # [B]
    noisy_actions: Tensor  # A_t^tau [B, H, A_e]
    stream_tau: dict[str, Tensor]  # {m: [B]}, tau itself with shared_tau
    noisy_futures: dict[str, Tensor] = field(default_factory=dict)  # {m: m_{t+1:t+H}^tau [B, H, d]}
    future_targets: dict[str, Tensor] = field(default_factory=dict)  # {m: flow target [B, H, d]}


class MossModel(nn.Module):
    """backbone -> h_t;  expert members + physical stream members -> velocities."""

    def __init__(self, config: MossConfig, expert: ActionExpert, backbone: nn.Module,
                 specs: dict[str, ModalitySpec]):
        super().__init__()
        self.config = config
        self.expert = expert
        self.backbone = backbone
        self.flow = expert.flow
        dims = dict(zip(config.modalities, config.modality_dims))
        self.streams = nn.ModuleDict()
        self.single: SingleStreamTokens | None = None
        if config.variant == "moss":
            for m in config.modalities:
                self.streams[m] = PhysicalStream(specs[m], dims[m], expert, config.future_prediction,
                                                 config.stream_width, config.silent_start)
        elif config.variant == "single_stream" and config.modalities:
            self.single = SingleStreamTokens({m: specs[m] for m in config.modalities}, dims, expert)
        ecfg = expert.config
        if config.action_dim > ecfg.action_dim or config.state_dim > ecfg.state_dim:
            raise ValueError(
                f"embodiment action/state dims ({config.action_dim}, {config.state_dim}) exceed the expert's "
                f"padded dims ({ecfg.action_dim}, {ecfg.state_dim})"
            )

    def use_fused_streams(self, on: bool = True) -> MossModel:
        """Switch between the per-stream and the fused path (the weights are the same)."""
        self.config = dataclasses.replace(self.config, fused_streams=bool(on))
        return self

    def init_streams_from_expert(self) -> dict[str, list[str]]:
        """Beyond the paper (recipe ``stream_init = "expert"``; the paper's streams start random):
        every stream's member starts as a copy of the action member, in the spirit of
        ControlNet's trainable copy.  Each member tensor whose name and shape the action member
        shares is copied (the transformer blocks, the time embedding, the output norms: so
        the stream's keys and values start in the expert's own space); the rest (the
        modality's encoder and head, the future encoder, position embeddings, read gates)
        keeps its random initialisation.  Call it once the expert's weights are loaded; the
        copies are new tensors, trained apart from the expert's.  -> {m: copied names}."""
        if self.config.variant != "moss" or not self.streams:
            raise ValueError(f"stream_init 'expert' copies the action member into the decoupled streams; this model "
                             f"(variant '{self.config.variant}', modalities {list(self.config.modalities)}) has none")
        source = self.expert.members()[self.expert.action_index].state_dict()
        copied = {}
        for m, stream in self.streams.items():
            if stream.member.width != self.expert.width:
                raise ValueError(f"stream_init 'expert' needs streams at the expert's width {self.expert.width}; "
                                 f"stream '{m}' has width {stream.member.width} (stream_width 0 keeps the expert's)")
            names = []
            with torch.no_grad():
                for name, t in stream.member.state_dict().items():
                    if name in source and source[name].shape == t.shape:
                        t.copy_(source[name])
                        names.append(name)
            if not names:
                raise ValueError(f"stream_init 'expert': stream '{m}' shares no tensor (name and shape) with the action "
                                 f"member of expert '{self.expert.name}'")
            copied[m] = names
        return copied

    # -- parameter groups (the recipe freezes by group) ---------------------------------------
    def expert_parameters(self):
        return self.expert.parameters()

    def stream_parameters(self):
        yield from self.streams.parameters()
        if self.single is not None:
            yield from self.single.parameters()

    def backbone_parameters(self):
        return self.backbone.parameters()

    @property
    def predicts_futures(self) -> bool:
        """True when the model has an L_phy term (stage 1 trains on it)."""
        return bool(self.streams) and self.config.future_prediction

    @property
    def member_names(self) -> list[str]:
        names = ["vlm_prefix" if m.static else "action" for m in self.expert.members()]
        return names + list(self.streams)

    # -- inputs ------------------------------------------------------------------------------
    def _pad(self, x: Tensor, width: int) -> Tensor:
        return F.pad(x, (0, width - x.shape[-1])) if x.shape[-1] < width else x

    def observation(self, batch: dict[str, Any]) -> Observation:
        feats, mask = self.backbone(batch)
        state = batch["observation.state"]
        B = state.shape[0]
        emb = batch.get("embodiment_id")
        if emb is None:
            emb = torch.zeros(B, dtype=torch.long, device=state.device)
        return Observation(feats, mask, self._pad(state, self.expert.config.state_dim), emb)

    def _physical_inputs(self, batch: dict[str, Any], m: str):
        key = f"observation.{m}"
        if f"{key}.past" not in batch:
            raise KeyError(f"batch has no '{key}.past' for modality '{m}' (model modalities: {', '.join(self.config.modalities)})")
        return batch[f"{key}.past"], batch.get(f"{key}.past_is_pad"), batch.get(f"{key}.present")

    # -- the velocity field ------------------------------------------------------------------
    def velocity(self, batch: dict[str, Any], ctx: Any, noisy_actions: Tensor, tau: Tensor,
                 noisy_futures: dict[str, Tensor], stream_tau: dict[str, Tensor],
                 cache=None, capture: bool = False):
        """noisy_actions [B, H, A_e], tau [B], noisy_futures {m: [B, H, d]} ->
        (v_act [B, H, A_e], {m: v_phy [B, H, d]}, MixtureResult)."""
        members = self.expert.members()
        ai = self.expert.action_index
        extra = extra_valid = None
        if self.single is not None:
            extra, extra_valid = self.single({m: self._physical_inputs(batch, m) for m in self.config.modalities})
        tokens = []
        for i, mem in enumerate(members):
            if i == ai:
                kw = {"extra": extra, "extra_valid": extra_valid} if extra is not None else {}
                tokens.append(mem.embed(ctx, noisy_actions, tau, **kw))
            else:
                tokens.append(mem.embed(ctx, None, None))
        for m, stream in self.streams.items():
            past, past_pad, present = self._physical_inputs(batch, m)
            tokens.append(stream.embed(ctx, past, past_pad, present, noisy_futures.get(m), stream_tau[m]))
        all_members = members + [s.member for s in self.streams.values()]
        fuse = range(len(members), len(all_members)) if self.config.fused_streams else ()
        read_gates = None
        if self.config.silent_start and self.streams:  # the expert's own members stay ungated
            read_gates = [None] * len(members) + [s.read_gate() for s in self.streams.values()]
        result = run_mixture(all_members, tokens, cache=cache, capture=capture, fuse=fuse, read_gates=read_gates)
        v_act = members[ai].readout(result.hidden[ai], tokens[ai])
        v_phy = {}
        if self.config.future_prediction:
            for j, (m, stream) in enumerate(self.streams.items()):
                k = len(members) + j
                v_phy[m] = stream.predict(result.hidden[k], tokens[k])
        return v_act, v_phy, result

    # -- training ----------------------------------------------------------------------------
    def noisy_inputs(self, batch: dict[str, Any], generator: torch.Generator | None = None,
                     shared_tau: bool | None = None) -> NoisyInputs:
        """Draw eps, tau (and per stream eps_m, tau_m) and build the noisy samples the velocity
        field trains on: A_t^tau = interpolate(A_t, eps, tau), m^tau likewise for each stream's
        future window m_{t+1:t+H} (with future prediction).  Draw order: eps, tau, then per stream
        tau_m (unless shared) and eps_m, so one generator gives one draw.

        shared_tau: None follows ``config.shared_tau``; True gives every stream the action's tau."""
        actions = batch["action"]
        B, H, A = actions.shape
        if H != self.config.horizon:
            raise ValueError(f"action chunk has {H} steps, model horizon is {self.config.horizon}")
        shared = self.config.shared_tau if shared_tau is None else shared_tau
        dev = actions.device
        obs = self.observation(batch)
        ctx = self.expert.observe(obs)
        a = self._pad(actions, self.expert.config.action_dim)
        eps = torch.randn(a.shape, generator=generator, device=dev, dtype=a.dtype)
        tau = self.expert.sample_time(B, generator=generator, device=dev)  # [B]
        out = NoisyInputs(ctx, obs, a, eps, tau, self.flow.interpolate(a, eps, tau), {})
        for m in self.streams:
            out.stream_tau[m] = tau if shared else self.expert.sample_time(B, generator=generator, device=dev)
            if self.config.future_prediction:
                if f"observation.{m}.future" not in batch:
                    raise KeyError(f"batch has no 'observation.{m}.future' (the future window L_phy needs for "
                                   f"modality '{m}'); batch keys: {', '.join(sorted(batch))}")
                fut = batch[f"observation.{m}.future"]  # m_{t+1:t+H}
                eps_m = torch.randn(fut.shape, generator=generator, device=dev, dtype=fut.dtype)
                out.noisy_futures[m] = self.flow.interpolate(fut, eps_m, out.stream_tau[m])
                out.future_targets[m] = self.flow.target(fut, eps_m)
        return out

    def compute_loss(self, batch: dict[str, Any], lambda_phy: float = 0.1, use_action_loss: bool = True,
                     generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """-> {"loss", "act", "phy", "phy/<m>"}; stage 1 passes use_action_loss=False."""
        actions = batch["action"]
        B, H, A = actions.shape
        x = self.noisy_inputs(batch, generator)
        a, eps, targets = x.actions, x.eps, x.future_targets
        v_act, v_phy, _ = self.velocity(batch, x.ctx, x.noisy_actions, x.tau, x.noisy_futures, x.stream_tau)
        act_mask = ~batch["action_is_pad"].bool() if "action_is_pad" in batch else None
        l_act = flow_loss(v_act[..., :A], self.flow.target(a, eps)[..., :A], act_mask)
        out: dict[str, Tensor] = {"act": l_act}
        l_phy = actions.new_zeros(())
        for m, v in v_phy.items():
            mask = ~batch[f"observation.{m}.future_is_pad"].bool() if f"observation.{m}.future_is_pad" in batch else None
            present = batch.get(f"observation.{m}.present")
            if present is not None:  # a dead sensor has no target
                keep = present.bool()[:, None].expand(B, H)
                mask = keep if mask is None else mask & keep
            out[f"phy/{m}"] = flow_loss(v, targets[m], mask)
            l_phy = l_phy + out[f"phy/{m}"]
        out["phy"] = l_phy
        out["loss"] = l_act + lambda_phy * l_phy if use_action_loss else l_phy
        return out

    # -- inference ---------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, batch: dict[str, Any], generator: torch.Generator | None = None,
               num_steps: int | None = None, capture: bool = False, cache_static: bool = True,
               prefix_actions: Tensor | None = None) -> SampleOutput:
        """Euler integration of actions and physical futures together, in the expert's time
        convention.  What every denoising step of this call would recompute identically is
        computed on the first step and reused: static members' K/V (pi0's prefix) and the
        expert's ``sampling_context`` caches (GR00T: every cross block's K/V of h_t, expert and
        streams, loop and fused path), both scoped to this call.  ``cache_static=False``
        recomputes everything on every step, for benchmarks.

        prefix_actions [B, k, A] (normalised): the chunk's first k actions are known, e.g. the
        committed actions of the previous chunk; they are inpainted at every integration step
        (``FlowConvention.integrate(prefix=)``, real-time chunking) and returned as given."""
        state = batch["observation.state"]
        B, dev, dt_ = state.shape[0], state.device, state.dtype
        H, ecfg = self.config.horizon, self.expert.config
        n = num_steps or ecfg.num_inference_steps
        ctx = self.expert.observe(self.observation(batch))
        if cache_static:
            ctx = self.expert.sampling_context(ctx)
        x = torch.randn(B, H, ecfg.action_dim, generator=generator, device=dev, dtype=dt_)
        fut = {}
        if self.config.future_prediction:
            fut = {m: torch.randn(B, H, s.dim, generator=generator, device=dev, dtype=dt_) for m, s in self.streams.items()}
        cache, attn = None, None

        def velocity(tau_k: float, x: dict[str, Tensor]) -> dict[str, Tensor]:
            nonlocal cache, attn
            tau = torch.full((B,), tau_k, device=dev, dtype=dt_)
            futures = {m: x[m] for m in fut}
            v_act, v_phy, res = self.velocity(batch, ctx, x[ACTION], tau, futures, {m: tau for m in self.streams},
                                              cache, capture)
            cache = res.cache if cache_static else None
            if capture:
                attn = res.attention if attn is None else [a + b for a, b in zip(attn, res.attention)]
            return {ACTION: v_act, **v_phy}

        prefix = None if prefix_actions is None else {ACTION: prefix_actions.to(device=dev, dtype=dt_)}
        out = self.flow.integrate(velocity, {ACTION: x, **fut}, n, prefix=prefix)
        if attn is not None:
            attn = [a / n for a in attn]
        return SampleOutput(out[ACTION][..., : self.config.action_dim], {m: out[m] for m in fut}, attn, self.member_names)
