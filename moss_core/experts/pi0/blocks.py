"""Gemma decoder blocks as mixture members (the transformer under pi0).

Axis alphabet (as in moss_core.attention): B batch, T query tokens, S key tokens,
N query heads, K kv heads, H head dim, D width, F MLP hidden width.

One Gemma layer, per member, with x [B, T, D]:

    y   = RMSNorm_in(x)                         RMSNorm(x) = x * rsqrt(mean(x^2) + 1e-6) * (1 + w),
    q   = RoPE(y W_q), k = RoPE(y W_k), v = y W_v           computed in float32
    a   = joint attention over all members' (q, k, v)      (moss_core.attention)
    x   = x + a W_o
    x   = x + W_down(gelu_tanh(W_gate RMSNorm_post(x)) * W_up RMSNorm_post(x))

Module names follow the HuggingFace Gemma layout (``self_attn.q_proj``, ``mlp.gate_proj``,
``input_layernorm``, ...), so a LeRobot checkpoint maps onto a member by a key prefix only.
No projection has a bias (Gemma's attention_bias = False).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.attention import MemberQKV
from moss_core.experts.base import MixtureBlock
from moss_core.experts.pi0.config import GemmaConfig
from moss_core.experts.pi0.stacked import StackedGemmaBlock

RMS_EPS = 1e-6  # Gemma's rms_norm_eps (openpi RMSNorm, HF GemmaConfig)
ROPE_MAX_WAVELENGTH = 10_000.0  # Gemma's rope_theta


class RMSNorm(nn.Module):
    """Gemma RMSNorm: x * rsqrt(mean(x^2) + eps) * (1 + weight), in float32, cast back.

    The weight is stored as an offset from 1 (zeros = identity), as in Gemma checkpoints.
    """

    def __init__(self, dim: int, eps: float = RMS_EPS):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        """x [..., D] -> [..., D] (same dtype)."""
        x32 = x.float()
        normed = x32 * torch.rsqrt(x32.square().mean(-1, keepdim=True) + self.eps)
        return (normed * (1.0 + self.weight.float())).to(x.dtype)


def apply_rope(x: Tensor, positions: Tensor, max_wavelength: float = ROPE_MAX_WAVELENGTH) -> Tensor:
    """Rotary position embedding, Gemma's split-half form (openpi ``_apply_rope``).

    x [B, T, N, H], positions [B, T] int -> [B, T, N, H].  With x = [x1, x2] split along H
    and angle theta_j = pos / max_wavelength^(2j / H):
        [x1 cos - x2 sin, x2 cos + x1 sin]
    Angles and the rotation are computed in float32, the result is cast back to x.dtype.
    """
    half = x.shape[-1] // 2
    exponents = torch.arange(half, dtype=torch.float32, device=x.device) * (2.0 / x.shape[-1])
    timescale = max_wavelength**exponents  # [H/2]
    radians = positions.to(torch.float32)[..., None] / timescale  # [B, T, H/2]
    sin, cos = radians.sin()[:, :, None], radians.cos()[:, :, None]  # [B, T, 1, H/2]
    x1, x2 = x.float().split(half, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


class GemmaAttention(nn.Module):
    """The per-member projections of one attention layer (the attention itself is joint)."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        D, N, K, H = cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.num_heads, self.num_kv_heads, self.head_dim = N, K, H
        self.q_proj = nn.Linear(D, N * H, bias=False)
        self.k_proj = nn.Linear(D, K * H, bias=False)
        self.v_proj = nn.Linear(D, K * H, bias=False)
        self.o_proj = nn.Linear(N * H, D, bias=False)


class GemmaMLP(nn.Module):
    """Gated GELU (tanh approximation) MLP: W_down(gelu(W_gate x) * W_up x)."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.up_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.down_proj = nn.Linear(cfg.mlp_dim, cfg.width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, T, D] -> [B, T, D]"""
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaBlock(MixtureBlock):
    """One Gemma decoder layer of one member; its attention runs jointly with the others."""

    joint = True

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.cfg = cfg
        self.input_layernorm = RMSNorm(cfg.width)
        self.self_attn = GemmaAttention(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.width)
        self.mlp = GemmaMLP(cfg)

    @classmethod
    def stacked_form(cls, blocks) -> StackedGemmaBlock:
        """The fused stream path's form of G such blocks (stacked.py)."""
        return StackedGemmaBlock(blocks, ROPE_MAX_WAVELENGTH)

    def qkv(self, x: Tensor, cond: Any, positions: Tensor) -> MemberQKV:
        """x [B, T, D], positions [B, T] -> q [B, T, N, H], k/v [B, T, K, H] (RoPE on q, k).

        The 1/sqrt(H) attention scale is applied by the joint attention (as openpi scales q).
        """
        B, T, _ = x.shape
        attn = self.self_attn
        y = self.input_layernorm(x)
        q = attn.q_proj(y).view(B, T, attn.num_heads, attn.head_dim)
        k = attn.k_proj(y).view(B, T, attn.num_kv_heads, attn.head_dim)
        v = attn.v_proj(y).view(B, T, attn.num_kv_heads, attn.head_dim)
        return MemberQKV(apply_rope(q, positions), apply_rope(k, positions), v)

    def finish(self, x: Tensor, attn: Tensor, cond: Any) -> Tensor:
        """x [B, T, D] block input, attn [B, T, N*H] -> [B, T, D]: o_proj + residual, MLP + residual."""
        x = x + self.self_attn.o_proj(attn.to(self.self_attn.o_proj.weight.dtype))
        return x + self.mlp(self.post_attention_layernorm(x))


def gemma_blocks(cfg: GemmaConfig) -> nn.ModuleList:
    """cfg.depth fresh GemmaBlocks."""
    return nn.ModuleList(GemmaBlock(cfg) for _ in range(cfg.depth))
