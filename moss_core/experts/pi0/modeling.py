"""pi0 (Black et al. 2024) as a moss mixture: [VLM prefix, action expert] (+ MoSS streams).

Axis alphabet: B batch, S prefix tokens, H action horizon (chunk length), A action width,
Ds state width, D width of a member, Dh width of h_t (= the VLM width).

pi0 is already a mixture of transformers: PaliGemma's Gemma-2B language model runs the
prefix h_t (image + language token embeddings) and a Gemma-300M "action expert" runs the
suffix [state token, H action tokens]; at every layer both do their own norms and
projections and ONE attention runs over [prefix, suffix] with pi0's block-causal mask
(ar flags [0]*S + [1] + [1, 0, ..., 0]):

    prefix  sees the valid prefix only (bidirectional; never the suffix),
    state   sees prefix + itself,
    actions see prefix + state + all actions.

RoPE positions are cumsum(valid) - 1 over [prefix, suffix].  Suffix embedding:

    state token  = state_proj(s_t)
    action token = action_time_mlp_out(swish(action_time_mlp_in([action_in_proj(x_t), phi(t)])))
    phi(t)       = [sin(2 pi t / p), cos(2 pi t / p)],  p = 4e-3 * (4.0 / 4e-3)^linspace(0, 1, D/2)
    velocity     = action_out_proj(RMSNorm_final(h)[last H tokens])

Flow convention: noise at t = 1 (flow.NOISE_AT_ONE): x_t = t eps + (1 - t) A, target
u = eps - A, t ~ Beta(1.5, 1) * 0.999 + 0.001; sampling: 10 Euler steps from t = 1 with
dt = -1/10, the prefix K/V computed once and reused (the prefix member is ``static``).

The backbone's side of the line: h_t arrives already embedded at the VLM width.  pi0 (openpi
``Embedder.encode``, LeRobot ``lang_emb * sqrt(lang_emb_dim)``) multiplies the *language*
token embeddings by sqrt(2048) while embedding them, before the LM; SigLIP image tokens are
not scaled.  That scaling is part of embedding language tokens and stays in the backbone;
the prefix member uses h_t exactly as given.

MoSS appends one ``PI0Stream`` per physical modality (``PI0.mirror``): the expert's Gemma
config with its own weights; its tokens (past window, then noisy future window) carry ar
flags 0, so they join the action block.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.experts.base import ActionExpert, ActionMember, Member, MemberTokens, Observation, PhysicalMember
from moss_core.experts.pi0 import conversion
from moss_core.experts.pi0.blocks import RMSNorm, gemma_blocks
from moss_core.experts.pi0.config import FULL, SMALL, GemmaConfig, PI0Config
from moss_core.flow import NOISE_AT_ONE, sample_beta


def posemb_sincos(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """Sine-cosine embedding of scalar flow times, t [B] -> [B, dim] (float64 math, as the
    LeRobot port computes it; returned in t's dtype).  Periods span [min_period, max_period]
    geometrically: [sin(2 pi t / p_j), cos(2 pi t / p_j)], j < dim / 2."""
    if dim % 2:
        raise ValueError(f"time embedding width must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.to(torch.float64)[:, None] * (2 * math.pi / period)[None, :]  # [B, dim/2]
    return torch.cat([angle.sin(), angle.cos()], dim=-1).to(t.dtype)


@dataclass
class PI0Context:
    """What every member sees of one observation: h_t [B, S, Dh], its mask [B, S], s_t [B, Ds]."""

    features: Tensor
    feature_mask: Tensor
    state: Tensor


def _time_mixed_tokens(in_proj: nn.Linear, mlp_in: nn.Linear, mlp_out: nn.Linear, x: Tensor, t: Tensor,
                       min_period: float, max_period: float) -> Tensor:
    """pi0's action-time fusion: x [B, H, d], t [B] ->
    mlp_out(swish(mlp_in([in_proj(x), phi(t)]))) [B, H, D]."""
    tokens = in_proj(x)  # [B, H, D]
    phi = posemb_sincos(t, in_proj.out_features, min_period, max_period).to(tokens.dtype)  # [B, D]
    mixed = torch.cat([tokens, phi[:, None, :].expand_as(tokens)], dim=-1)  # [B, H, 2D]
    return mlp_out(F.silu(mlp_in(mixed)))


class PI0Prefix(Member):
    """The VLM language model as a member: tokens = h_t, bidirectional over its valid tokens."""

    static = True  # h_t does not depend on x_t or t: K/V computed once per observation

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.cfg = cfg
        self.blocks = gemma_blocks(cfg)
        self.norm = RMSNorm(cfg.width)

    def embed(self, ctx: PI0Context, noisy: Tensor | None = None, tau: Tensor | None = None) -> MemberTokens:
        S = ctx.features.shape[1]
        ar = torch.zeros(S, dtype=torch.int64, device=ctx.features.device)
        return MemberTokens(x=ctx.features, valid=ctx.feature_mask.bool(), ar=ar)

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final prefix hidden [B, S, Dh] after the LM's final norm (pi0 does not use it)."""
        return self.norm(x)


class PI0Action(ActionMember):
    """pi0's action expert: suffix [state token, (extra tokens), H action tokens] -> velocity."""

    def __init__(self, cfg: PI0Config):
        super().__init__()
        D = cfg.expert.width
        self.cfg = cfg
        self.blocks = gemma_blocks(cfg.expert)
        self.norm = RMSNorm(D)
        self.state_proj = nn.Linear(cfg.state_dim, D)
        self.action_in_proj = nn.Linear(cfg.action_dim, D)
        self.action_time_mlp_in = nn.Linear(2 * D, D)
        self.action_time_mlp_out = nn.Linear(D, D)
        self.action_out_proj = nn.Linear(D, cfg.action_dim)

    def embed(self, ctx: PI0Context, noisy: Tensor | None, tau: Tensor | None, extra: Tensor | None = None,
              extra_valid: Tensor | None = None) -> MemberTokens:
        """noisy x_t [B, H, A], tau t [B], extra [B, Te, D] or None -> suffix tokens.

        ar flags: state [1], extra [0]*Te (they join the state's block: the single-stream
        TA-VLA baseline), actions [1, 0, ..., 0].  extra_valid [B, Te] masks padded or
        dead-sensor extra tokens.
        """
        cfg = self.cfg
        B = ctx.state.shape[0]
        if noisy is None or tau is None:
            raise ValueError("pi0 action member needs noisy actions [B, H, A] and flow time tau [B]")
        if tuple(noisy.shape[1:]) != (cfg.horizon, cfg.action_dim):
            raise ValueError(f"pi0 noisy actions must be [B, {cfg.horizon}, {cfg.action_dim}], got {list(noisy.shape)}")
        state = self.state_proj(ctx.state.to(self.state_proj.weight.dtype))[:, None, :]  # [B, 1, D]
        actions = _time_mixed_tokens(
            self.action_in_proj, self.action_time_mlp_in, self.action_time_mlp_out,
            noisy.to(self.action_in_proj.weight.dtype), tau.reshape(B), cfg.min_period, cfg.max_period,
        )  # [B, H, D]
        parts, ar = [state], [1]
        if extra is not None:
            if extra.shape[0] != B or extra.shape[-1] != state.shape[-1]:
                raise ValueError(f"pi0 extra tokens must be [B={B}, Te, D={state.shape[-1]}], got {list(extra.shape)}")
            parts.append(extra.to(state.dtype))
            ar += [0] * extra.shape[1]
        parts.append(actions)
        ar += [1] + [0] * (cfg.horizon - 1)
        x = torch.cat(parts, dim=1)
        valid = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
        if extra is not None and extra_valid is not None:
            valid[:, 1:1 + extra.shape[1]] = extra_valid.bool()
        return MemberTokens(x=x, valid=valid, ar=torch.tensor(ar, dtype=torch.int64, device=x.device))

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final suffix hidden [B, T, D] -> velocity u [B, H, A] of the last H tokens."""
        return self.action_out_proj(self.norm(x)[:, -self.cfg.horizon :])


def stream_gemma(expert: GemmaConfig, width: int) -> GemmaConfig:
    """The action expert's Gemma config at residual width ``width``: the MLP keeps its ratio
    (mlp_dim * width / D), attention keeps N x H and K x H (Q/K/V project up to them, o_proj back)."""
    if isinstance(width, bool) or not isinstance(width, int) or width < 2 or width % 2:
        raise ValueError(f"pi0: stream width {width!r} must be an even number >= 2 (its sin-cos time embedding "
                         f"splits it in halves)")
    return dataclasses.replace(expert, width=width, mlp_dim=max(1, round(expert.mlp_dim * width / expert.width)))


class PI0Stream(PhysicalMember):
    """A MoSS physical stream mirroring pi0's action expert (same Gemma config, own weights).

    Tokens: past window [B, Tp, D] (already encoded, no noise) then the noisy future window
    m_{t+1:t+H} [B, H, d] through its own in_proj + time MLP (mirroring action_in_proj /
    action_time_mlp).  All ar flags are 0: appended after the action tokens they join the
    action block (they see prefix, state, actions and each other; actions see them; prefix
    and state do not).
    """

    def __init__(self, cfg: GemmaConfig, dim: int, horizon: int, min_period: float = 4e-3, max_period: float = 4.0):
        super().__init__()
        D = cfg.width
        self.cfg, self.dim, self.horizon, self.width = cfg, dim, horizon, cfg.width
        self.min_period, self.max_period = min_period, max_period
        self.blocks = gemma_blocks(cfg)
        self.norm = RMSNorm(D)
        self.in_proj = nn.Linear(dim, D)
        self.time_mlp_in = nn.Linear(2 * D, D)
        self.time_mlp_out = nn.Linear(D, D)

    def embed_future(self, ctx: PI0Context, noisy: Tensor, tau: Tensor) -> Tensor:
        """m^t [B, H, d], t [B] -> time_mlp_out(swish(time_mlp_in([in_proj(m^t), phi(t)]))) [B, H, D]."""
        return _time_mixed_tokens(self.in_proj, self.time_mlp_in, self.time_mlp_out,
                                  noisy.to(self.in_proj.weight.dtype), tau.reshape(noisy.shape[0]),
                                  self.min_period, self.max_period)

    def read_future(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """The future tokens' final hidden [B, H, D] -> after RMSNorm [B, H, D] (Gemma blocks
        take no conditioning: ``condition`` stays None)."""
        return self.norm(x)


class PI0(ActionExpert):
    """pi0: members [VLM prefix (static), action expert]; action_index = 1."""

    name = "pi0"
    configs = {"small": SMALL, "full": FULL}
    flow = NOISE_AT_ONE
    action_index = 1

    def __init__(self, config: PI0Config):
        if not isinstance(config, PI0Config):
            raise TypeError(f"PI0 needs a PI0Config, got {type(config).__name__}")
        super().__init__(config)
        self.prefix = PI0Prefix(config.prefix)
        self.action = PI0Action(config)

    @property
    def width(self) -> int:
        return self.config.expert.width

    def observe(self, obs: Observation) -> PI0Context:
        cfg = self.config
        if obs.features.dim() != 3 or obs.features.shape[-1] != cfg.cond_dim:
            raise ValueError(f"pi0 needs h_t [B, S, {cfg.cond_dim}] (the VLM width), got {list(obs.features.shape)}")
        if tuple(obs.feature_mask.shape) != tuple(obs.features.shape[:2]):
            raise ValueError(f"feature_mask must be [B, S] = {list(obs.features.shape[:2])}, got {list(obs.feature_mask.shape)}")
        if obs.state.dim() != 2 or obs.state.shape[-1] != cfg.state_dim:
            raise ValueError(f"pi0 needs state [B, {cfg.state_dim}] (padded), got {list(obs.state.shape)}")
        return PI0Context(obs.features, obs.feature_mask.bool(), obs.state)

    def members(self) -> list[Member]:
        return [self.prefix, self.action]

    @classmethod
    def parameter_shapes(cls, config: PI0Config) -> dict[str, tuple[int, ...]]:
        """Every parameter name of PI0(config) and its shape (built on the meta device)."""
        with torch.device("meta"):
            expert = cls(config)
        return {name: tuple(p.shape) for name, p in expert.named_parameters()}

    @classmethod
    def from_checkpoint(cls, path, *, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                        head_dim: int | None = None, **overrides: Any) -> tuple["PI0", conversion.LoadReport]:
        """Build from a LeRobot pi0 checkpoint (file, shard index or folder) -> (expert, report).
        ``overrides`` are PI0Config fields (horizon=, num_inference_steps=, ...).  Returned in
        eval mode (ready for inference; training calls ``.train()``)."""
        config, tensors, report = conversion.read_pi0(path, cls.parameter_shapes, head_dim=head_dim, **overrides)
        with torch.device("meta"):
            expert = cls(config)
        expert = expert.to_empty(device=device).to(dtype)
        with torch.no_grad():
            for name, param in expert.named_parameters():
                param.copy_(tensors[name])
        return expert.eval(), report

    def save_checkpoint(self, folder, *, layout: str = conversion.DEFAULT_LAYOUT,
                        max_shard_bytes: int | None = None, extra: dict[str, Tensor] | None = None):
        """Write the LeRobot layout (``conversion.save_pi0``; ``extra``: more tensors under their
        LeRobot keys in the same files, e.g. the PaliGemma backbone's) -> the folder."""
        parameters = dict(self.named_parameters())
        return conversion.save_pi0(parameters, self.config, folder, layout=layout, max_shard_bytes=max_shard_bytes,
                                   extra=extra)

    def mirror(self, dim: int, width: int | None = None) -> PI0Stream:
        """A stream for ``dim`` channels with the action expert's Gemma config; ``width`` narrows
        its residual width and, in proportion, its MLP (heads, kv heads, head_dim, depth kept)."""
        cfg = self.config
        gemma = cfg.expert if width is None else stream_gemma(cfg.expert, width)
        return PI0Stream(gemma, dim, cfg.horizon, cfg.min_period, cfg.max_period).to(
            device=self.action.action_in_proj.weight.device, dtype=self.action.action_in_proj.weight.dtype
        )

    def sample_time(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> Tensor:
        """t ~ Beta(a, b) * 0.999 + 0.001, [B] float32 (pi0: Beta(1.5, 1))."""
        a, b = self.config.time_beta
        return sample_beta(a, b, batch_size, generator, device) * self.config.time_scale + self.config.time_offset

    def num_params(self) -> dict[str, int]:
        """Parameter counts: prefix (VLM LM layers + final norm), expert (Gemma action expert
        layers + final norm), projections (state/action/time/out), total."""
        count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
        proj = sum(count(getattr(self.action, n)) for n in
                   ("state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "action_out_proj"))
        expert = count(self.action.blocks) + count(self.action.norm)
        prefix = count(self.prefix)
        return {"prefix": prefix, "expert": expert, "projections": proj, "total": prefix + expert + proj}
