"""A complete user-defined action expert: the smallest thing moss can wrap with streams.

One member; every block is a joint pre-norm transformer block (so every layer becomes joint
cross-modal attention); h_t enters as a pooled conditioning vector added to the tokens.
Register it from your own package:

    [project.entry-points."moss.experts"]
    tiny = "my_pkg.tiny_expert:TinyExpert"
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from moss_core.attention import MemberQKV
from moss_core.experts.base import (
    ActionExpert, ActionMember, ExpertConfig, Member, MemberTokens, MixtureBlock, PhysicalMember,
)
from moss_core.flow import CLEAN_AT_ONE


@dataclass(frozen=True)
class TinyConfig(ExpertConfig):
    width: int = 32
    depth: int = 2
    num_heads: int = 2
    head_dim: int = 16


def time_features(tau: Tensor, width: int) -> Tensor:
    """tau [B] -> sinusoidal features [B, width]"""
    half = width // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=tau.device) / half)
    ang = tau[:, None] * 1000.0 * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class Block(MixtureBlock):
    joint = True

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        d, n, h = cfg.width, cfg.num_heads, cfg.head_dim
        self.n, self.h = n, h
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv_proj = nn.Linear(d, 3 * n * h)
        self.out = nn.Linear(n * h, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def qkv(self, x, cond, positions):
        B, T, _ = x.shape
        q, k, v = self.qkv_proj(self.norm1(x)).reshape(B, T, 3, self.n, self.h).unbind(2)
        return MemberQKV(q, k, v)

    def finish(self, x, attn, cond):
        x = x + self.out(attn)
        return x + self.mlp(self.norm2(x))


class TinyStream(PhysicalMember):
    """A mirrored physical stream.  PhysicalMember.embed validates the inputs and lays out
    [past tokens, future tokens]; this class says how the noisy future becomes tokens and
    how the prediction head's hidden is read."""

    def __init__(self, cfg: TinyConfig, dim: int):
        super().__init__()
        self.cfg, self.dim, self.horizon, self.width = cfg, dim, cfg.horizon, cfg.width
        self.inp = nn.Linear(dim, cfg.width)
        self.time = nn.Linear(cfg.width, cfg.width)
        self.cond = nn.Linear(cfg.cond_dim, cfg.width)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)

    def embed_future(self, ctx, noisy, tau):
        """noisy [B, H, d], tau [B] -> [B, H, D], conditioned on the pooled h_t (ctx [B, Dh])."""
        return self.inp(noisy) + self.time(time_features(tau, self.cfg.width))[:, None] + self.cond(ctx)[:, None]

    def read_future(self, x, tokens):
        return self.norm(x)


class TinyAction(ActionMember):
    """The action member: [extra tokens (single-stream baseline), H action tokens]."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Linear(cfg.action_dim, cfg.width)
        self.time = nn.Linear(cfg.width, cfg.width)
        self.cond = nn.Linear(cfg.cond_dim, cfg.width)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, cfg.action_dim)

    def embed(self, ctx, noisy, tau, extra=None, extra_valid=None):
        """noisy [B, H, A], tau [B], extra [B, Te, D] + extra_valid [B, Te] -> tokens."""
        B = noisy.shape[0]
        actions = self.inp(noisy) + self.time(time_features(tau, self.cfg.width))[:, None]
        parts, valid = [actions], [torch.ones(B, noisy.shape[1], dtype=torch.bool)]
        if extra is not None:
            parts.insert(0, extra)
            valid.insert(0, extra_valid if extra_valid is not None else torch.ones(B, extra.shape[1], dtype=torch.bool))
        x = torch.cat(parts, dim=1) + self.cond(ctx)[:, None]
        return MemberTokens(x, torch.cat(valid, dim=1).to(x.device), torch.zeros(x.shape[1], dtype=torch.long))

    def readout(self, x, tokens):
        return self.head(self.norm(x[:, -self.cfg.horizon:]))


class TinyExpert(ActionExpert):
    name = "tiny"
    configs = {"small": TinyConfig(horizon=8, action_dim=8, state_dim=16, cond_dim=16, num_inference_steps=4)}
    flow = CLEAN_AT_ONE

    def __init__(self, config: TinyConfig):
        super().__init__(config)
        self.action = TinyAction(config)
        self.state = nn.Linear(config.state_dim, config.cond_dim)

    @property
    def width(self) -> int:
        return self.config.width

    def observe(self, obs):
        m = obs.feature_mask.to(obs.features.dtype)[..., None]
        pooled = (obs.features * m).sum(1) / m.sum(1).clamp_min(1.0)
        return pooled + self.state(obs.state)

    def members(self) -> list[Member]:
        return [self.action]

    def mirror(self, dim: int) -> PhysicalMember:
        return TinyStream(self.config, dim)

    def sample_time(self, batch_size, generator=None, device=None):
        return torch.rand(batch_size, generator=generator, device=device)
