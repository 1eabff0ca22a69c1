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

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.experts.base import ActionExpert, ExpertConfig, Member, MemberTokens, Observation, PhysicalMember
from moss_core.experts.gemma import GEMMA_2B, GEMMA_300M, GemmaConfig, RMSNorm, gemma_blocks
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


@dataclass(frozen=True)
class PI0Config(ExpertConfig):
    """pi0 sizes.  ``prefix`` is the VLM language model (its width is cond_dim, the width of
    h_t), ``expert`` the action expert; both must agree on depth, heads, kv heads, head_dim."""

    horizon: int = 50
    action_dim: int = 32
    state_dim: int = 32
    cond_dim: int = 2048
    num_inference_steps: int = 10
    prefix: GemmaConfig = GEMMA_2B
    expert: GemmaConfig = GEMMA_300M
    min_period: float = 4e-3  # posemb_sincos period range for the flow time
    max_period: float = 4.0
    time_beta: tuple[float, float] = (1.5, 1.0)  # t ~ Beta(a, b) * time_scale + time_offset
    time_scale: float = 0.999
    time_offset: float = 0.001

    def __post_init__(self) -> None:
        if self.cond_dim != self.prefix.width:
            raise ValueError(f"pi0 cond_dim ({self.cond_dim}) must equal the prefix (VLM) width ({self.prefix.width})")
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            a, b = getattr(self.prefix, name), getattr(self.expert, name)
            if a != b:
                raise ValueError(f"pi0 prefix and expert must share {name} for joint attention: prefix {a}, expert {b}")


SMALL = PI0Config(
    horizon=16,
    action_dim=32,
    state_dim=32,
    cond_dim=64,
    num_inference_steps=10,
    prefix=GemmaConfig(width=64, depth=4, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=16),
    expert=GemmaConfig(width=48, depth=4, mlp_dim=192, num_heads=2, num_kv_heads=1, head_dim=16),
)
FULL = PI0Config()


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

    def embed(self, ctx: PI0Context, noisy: Tensor | None = None, tau: Tensor | None = None, **extra: Tensor) -> MemberTokens:
        S = ctx.features.shape[1]
        ar = torch.zeros(S, dtype=torch.int64, device=ctx.features.device)
        return MemberTokens(x=ctx.features, valid=ctx.feature_mask.bool(), ar=ar)

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final prefix hidden [B, S, Dh] after the LM's final norm (pi0 does not use it)."""
        return self.norm(x)


class PI0Action(Member):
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

    def embed(self, ctx: PI0Context, noisy: Tensor, tau: Tensor, extra: Tensor | None = None,
              extra_valid: Tensor | None = None, **_: Tensor) -> MemberTokens:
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
        self.cfg, self.dim, self.horizon = cfg, dim, horizon
        self.min_period, self.max_period = min_period, max_period
        self.blocks = gemma_blocks(cfg)
        self.norm = RMSNorm(D)
        self.in_proj = nn.Linear(dim, D)
        self.time_mlp_in = nn.Linear(2 * D, D)
        self.time_mlp_out = nn.Linear(D, D)

    def embed(self, ctx: Any, noisy: Tensor | None, tau: Tensor | None, past: Tensor | None = None,
              present: Tensor | None = None, **_: Tensor) -> MemberTokens:
        """noisy_future [B, H, d] or None, tau [B], past [B, Tp, D] or None, present [B] bool
        or None (False: the sensor is absent for that sample; its tokens are masked out).

        noisy None (the "no future prediction" ablation) gives the past tokens alone.
        tokens.cond is the number of future tokens (Gemma blocks ignore cond; readout uses it).
        """
        D = self.cfg.width
        parts = []
        if past is not None:
            if past.dim() != 3 or past.shape[-1] != D:
                raise ValueError(f"pi0 stream past tokens must be [B, Tp, D={D}], got {list(past.shape)}")
            parts.append(past)
        if noisy is not None:
            if tau is None:
                raise ValueError("a pi0 stream's noisy future window needs its flow time tau [B]")
            if tuple(noisy.shape[1:]) != (self.horizon, self.dim):
                raise ValueError(f"pi0 stream future window must be [B, {self.horizon}, {self.dim}], got {list(noisy.shape)}")
            future = _time_mixed_tokens(self.in_proj, self.time_mlp_in, self.time_mlp_out,
                                        noisy.to(self.in_proj.weight.dtype), tau.reshape(noisy.shape[0]),
                                        self.min_period, self.max_period)  # [B, H, D]
            parts.append(future)
        if not parts:
            raise ValueError("a pi0 stream needs past tokens [B, Tp, D], a noisy future window [B, H, d], or both")
        dtype = self.in_proj.weight.dtype
        x = torch.cat([p.to(dtype) for p in parts], dim=1)
        B = x.shape[0]
        if past is not None and past.shape[0] != B:
            raise ValueError(f"pi0 stream past tokens have batch {past.shape[0]}, the future window {B}")
        valid = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
        if present is not None:
            valid = valid & present.to(torch.bool).reshape(B, 1)
        ar = torch.zeros(x.shape[1], dtype=torch.int64, device=x.device)
        return MemberTokens(x=x, valid=valid, ar=ar, cond=0 if noisy is None else self.horizon)

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden [B, Tp + H, D] -> the future tokens' hidden after RMSNorm, [B, H, D]."""
        if not tokens.cond:
            raise ValueError("this pi0 stream pass had no future tokens to read out (embedded with noisy=None)")
        return self.norm(x)[:, -tokens.cond :]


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
    def from_checkpoint(cls, path) -> tuple["PI0", Any]:
        """A LeRobot pi0 checkpoint (file, shard index or folder)."""
        from moss_core.checkpoints.pi0 import load_pi0

        return load_pi0(path)

    def mirror(self, dim: int) -> PI0Stream:
        cfg = self.config
        return PI0Stream(cfg.expert, dim, cfg.horizon, cfg.min_period, cfg.max_period).to(
            device=self.action.action_in_proj.weight.device, dtype=self.action.action_in_proj.weight.dtype
        )

    def sample_time(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> Tensor:
        """t ~ Beta(a, b) * 0.999 + 0.001, [B] float32 (pi0: Beta(1.5, 1))."""
        a, b = self.config.time_beta
        return sample_beta(a, b, batch_size, generator, device) * self.config.time_scale + self.config.time_offset

    @torch.no_grad()
    def sample_actions(self, obs: Observation, noise: Tensor | None = None, num_steps: int | None = None,
                       generator: torch.Generator | None = None) -> Tensor:
        """The bare expert's sampler: Euler from t = 1 (noise [B, H, A]) to t = 0, dt = -1/n;
        the prefix K/V are computed on the first step and reused.  -> actions [B, H, A]."""
        from moss_core.mixture import run_mixture

        cfg = self.config
        n = num_steps or cfg.num_inference_steps
        B = obs.batch_size
        w = self.action.action_in_proj.weight
        if noise is None:
            noise = torch.randn(B, cfg.horizon, cfg.action_dim, generator=generator, device=w.device, dtype=torch.float32)
        ctx = self.observe(obs)
        members = self.members()
        x, cache = noise, None
        for t, dt in self.flow.schedule(n):
            tau = torch.full((B,), t, dtype=torch.float32, device=noise.device)
            tokens = [self.prefix.embed(ctx), self.action.embed(ctx, x, tau)]
            result = run_mixture(members, tokens, cache=cache)
            cache = result.cache
            x = x + dt * self.action.readout(result.hidden[1], tokens[1]).to(x.dtype)
        return x

    def num_params(self) -> dict[str, int]:
        """Parameter counts: prefix (VLM LM layers + final norm), expert (Gemma action expert
        layers + final norm), projections (state/action/time/out), total."""
        count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
        proj = sum(count(getattr(self.action, n)) for n in
                   ("state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "action_out_proj"))
        expert = count(self.action.blocks) + count(self.action.norm)
        prefix = count(self.prefix)
        return {"prefix": prefix, "expert": expert, "projections": proj, "total": prefix + expert + proj}
