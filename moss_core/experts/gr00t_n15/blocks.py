"""DiT building blocks of GR00T N1.5's flow-matching head, as mixture blocks.

Axis alphabet (moss_core.attention): B batch, T query tokens, S key tokens, N heads,
H head dim, D width (= N * H inside the DiT), Dc width of the vision-language memory h_t.

Module and parameter names follow Isaac-GR00T / diffusers so that a released checkpoint's
keys are this module's state-dict keys (``transformer_blocks.3.attn1.to_q.weight``,
``ff.net.0.proj.weight``, ``norm1.linear.weight``, ``timestep_encoder.timestep_embedder.
linear_1.weight``, ...).

One DiT block (norm_type "ada_norm", GR00T's BasicTransformerBlock):

    h   = LN(x) * (1 + scale(temb)) + shift(temb)           norm1 = AdaLayerNorm, no affine
    x   = x + to_out(Attention(q = h W_q, k/v = c W_k, c W_v))   c = h_t (cross) or h (self)
                                                            (cross: k/v once per sample() call, MemoryKV)
    x   = x + FF(LN(x))                                     norm3 without affine, GELU-tanh MLP

With interleave_self_attention, even blocks cross-attend to h_t (local blocks) and odd
blocks self-attend; the self-attention blocks are where moss joins streams (joint blocks).
Dropout sits where diffusers puts it (to_out.1, the block's final dropout, ff.net.1/net.3)
and is the identity in eval mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.attention import MemberQKV
from moss_core.experts.base import MixtureBlock
from moss_core.experts.gr00t_n15.stacked import StackedDiTCrossBlock, StackedDiTSelfBlock


# -- conditioning ------------------------------------------------------------------------------
_KV = TypeVar("_KV")


class MemoryKV:
    """The cross-attention keys and values of h_t, one slot per cross block, for one
    ``sample()`` call.

    h_t (the cross-attention memory vl_embs) is the same at every denoising step of a call,
    and so is every cross block's K = h_t W_k + b_k, V = h_t W_v + b_v ([B, S, N, H]; a stacked
    form's [G*B, S, 2, N, H]): they are computed on the first step and reused on the others.

    Scope: one observed context.  ``GR00T_N15.sampling_context`` attaches a fresh MemoryKV to
    the context of one ``sample()`` call, so a new observation (a new h_t) never reads an old
    slot, and no weight can change in between (the call runs under no_grad, nothing updates
    weights inside it).  A slot also keeps the memory tensors it was computed from: a block
    handed another memory recomputes.  Training never sees one: ``compute_loss`` uses
    ``observe`` alone (memory_kv None: K/V computed on every pass, gradients as ever)."""

    def __init__(self) -> None:
        self._slots: dict[Hashable, tuple[tuple[Tensor, ...], Any]] = {}

    def __repr__(self) -> str:  # constant: a member's conditioning signature (moss_core.fused) reads it
        return "MemoryKV()"

    def get(self, key: Hashable, memories: tuple[Tensor, ...], project: Callable[[], _KV]) -> _KV:
        """The K/V of ``memories`` in slot ``key`` (who computes them: a block's id, a stacked
        form's blocks' ids; ids of modules, which torch.compile can trace): ``project()`` on the
        first call (and whenever the memories are other tensors than the slot's), the slot's
        value on the others."""
        slot = self._slots.get(key)
        if slot is not None and len(slot[0]) == len(memories) and all(a is b for a, b in zip(slot[0], memories)):
            return slot[1]
        value = project()
        self._slots[key] = (memories, value)
        return value


@dataclass
class DiTCond:
    """What every DiT block of one member sees besides its tokens.

    temb:          [B, D] timestep embedding of the discretised flow time
    memory:        [B, S, Dc] processed vision-language tokens vl_embs (cross-attention keys)
    memory_mask:   [B, S] bool, True = real token; None = attend to every token
    embodiment_id: [B] long (category-specific decoders)
    memory_kv:     the cross blocks' K/V of ``memory`` kept across the denoising steps of one
                   ``sample()`` call (``MemoryKV``); None = computed on every pass (training)
    """

    temb: Tensor
    memory: Tensor
    memory_mask: Tensor | None
    embodiment_id: Tensor | None = None
    memory_kv: MemoryKV | None = None


def key_bias(mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """Key mask [B, S] bool -> additive bias [B, 1, 1, S] (0 or a finite large negative, so a
    fully masked row stays finite, as moss_core.attention does)."""
    if mask is None:
        return None
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill(~mask, torch.finfo(dtype).min)[:, None, None, :]


# -- time ---------------------------------------------------------------------------------------
def timestep_sinusoid(
    t: Tensor, channels: int = 256, flip_sin_to_cos: bool = True, freq_shift: float = 1.0, max_period: float = 10000.0
) -> Tensor:
    """diffusers ``Timesteps``: t [B] (discretised flow time, 0..999) -> [B, channels].

    freq_j = exp(-ln(max_period) * j / (channels/2 - freq_shift)),  emb = [cos(t f), sin(t f)]
    (cos first when flip_sin_to_cos).
    """
    half = channels // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / (half - freq_shift)
    angles = t[:, None].float() * torch.exp(exponent)[None, :]
    emb = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
    if flip_sin_to_cos:
        emb = torch.cat([emb[:, half:], emb[:, :half]], dim=-1)
    return emb


class TimestepEmbedding(nn.Module):
    """diffusers TimestepEmbedding: linear_1 -> SiLU -> linear_2."""

    def __init__(self, in_channels: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_channels, dim)
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear_2(F.silu(self.linear_1(x)))


class TimestepEncoder(nn.Module):
    """t_discretized [B] long -> temb [B, D] (256 sinusoid channels, then the MLP)."""

    channels = 256

    def __init__(self, dim: int):
        super().__init__()
        self.timestep_embedder = TimestepEmbedding(self.channels, dim)

    def forward(self, t: Tensor) -> Tensor:
        dtype = self.timestep_embedder.linear_1.weight.dtype
        return self.timestep_embedder(timestep_sinusoid(t, self.channels).to(dtype))


class AdaLayerNorm(nn.Module):
    """LN(x) * (1 + scale) + shift with (scale, shift) = linear(silu(temb)), in that order."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)

    def forward(self, x: Tensor, temb: Tensor) -> Tensor:
        """x [B, T, D], temb [B, D] -> [B, T, D]"""
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


# -- attention and MLP --------------------------------------------------------------------------
class Attention(nn.Module):
    """diffusers Attention with separate to_q / to_k / to_v and to_out = [Linear, Dropout]."""

    def __init__(
        self, dim: int, heads: int, head_dim: int, kv_dim: int | None = None, dropout: float = 0.0, bias: bool = True
    ):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        inner = heads * head_dim
        kv_dim = dim if kv_dim is None else kv_dim
        self.to_q = nn.Linear(dim, inner, bias=bias)
        self.to_k = nn.Linear(kv_dim, inner, bias=bias)
        self.to_v = nn.Linear(kv_dim, inner, bias=bias)
        self.to_out = nn.ModuleList([nn.Linear(inner, dim, bias=True), nn.Dropout(dropout)])

    def project(self, x: Tensor, context: Tensor) -> MemberQKV:
        """x [B, T, D], context [B, S, Dk] -> q [B, T, N, H], k/v [B, S, N, H]"""
        return MemberQKV(self.query(x), *self.keys_values(context))

    def query(self, x: Tensor) -> Tensor:
        """x [B, T, D] -> q [B, T, N, H]"""
        return self.to_q(x).unflatten(-1, (self.heads, self.head_dim))

    def keys_values(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """context [B, S, Dk] -> k, v [B, S, N, H]"""
        split = lambda y: y.unflatten(-1, (self.heads, self.head_dim))  # noqa: E731
        return split(self.to_k(context)), split(self.to_v(context))

    def output(self, attn: Tensor) -> Tensor:
        """attn [B, T, N*H] -> [B, T, D]"""
        return self.to_out[1](self.to_out[0](attn))

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        """softmax(q k^T / sqrt(H) + mask) v, then to_out.  x [B, T, D] -> [B, T, D]"""
        p = self.project(x, x if context is None else context)
        q, k, v = (t.transpose(1, 2) for t in (p.q, p.k, p.v))  # [B, N, T|S, H]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias(key_mask, q.dtype))
        return self.output(out.transpose(1, 2).flatten(2))


class GELUTanh(nn.Module):
    """diffusers GELU(approximate="tanh"): gelu(proj(x))."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    """net = [GELUTanh(D -> 4D), Dropout, Linear(4D -> D), Dropout (final_dropout)]."""

    def __init__(self, dim: int, dropout: float = 0.0, mult: int = 4):
        super().__init__()
        self.net = nn.ModuleList(
            [GELUTanh(dim, mult * dim), nn.Dropout(dropout), nn.Linear(mult * dim, dim), nn.Dropout(dropout)]
        )

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.net:
            x = layer(x)
        return x


# -- blocks -------------------------------------------------------------------------------------
class TransformerBlock(nn.Module):
    """Plain pre-LN self-attention block (norm_type "layer_norm", affine LNs) used by
    GR00T's vl_self_attention over h_t."""

    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-5)
        self.attn1 = Attention(dim, heads, head_dim, dropout=dropout)
        self.final_dropout = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(dim, eps=1e-5)
        self.ff = FeedForward(dim, dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """x [B, S, Dc], key_mask [B, S] -> [B, S, Dc]"""
        x = x + self.final_dropout(self.attn1(self.norm1(x), key_mask=key_mask))
        return x + self.ff(self.norm3(x))


class SelfAttentionTransformer(nn.Module):
    """GR00T's vl_self_attention: a stack of TransformerBlocks (no positional embedding)."""

    def __init__(self, dim: int, heads: int, head_dim: int, num_layers: int, dropout: float = 0.0):
        super().__init__()
        if heads * head_dim != dim:
            raise ValueError(f"vl self-attention: heads {heads} x head_dim {head_dim} != width {dim}")
        self.transformer_blocks = nn.ModuleList([TransformerBlock(dim, heads, head_dim, dropout) for _ in range(num_layers)])

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        for block in self.transformer_blocks:
            x = block(x, key_mask)
        return x


class _DiTBlock(MixtureBlock):
    """Residual width ``dim``; the attention projects it up to heads x head_dim and back (equal
    in GR00T's DiT, narrower in a lean MoSS stream)."""

    def __init__(self, dim: int, heads: int, head_dim: int, kv_dim: int | None, dropout: float):
        super().__init__()
        self.norm1 = AdaLayerNorm(dim)
        self.attn1 = Attention(dim, heads, head_dim, kv_dim=kv_dim, dropout=dropout)
        self.final_dropout = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(dim, eps=1e-5, elementwise_affine=False)
        self.ff = FeedForward(dim, dropout)

    def _finish(self, x: Tensor, attn: Tensor) -> Tensor:
        """x [B, T, D] block input, attn [B, T, N*H] -> x + to_out(attn), then + FF(LN(.))"""
        x = x + self.final_dropout(self.attn1.output(attn))
        return x + self.ff(self.norm3(x))


class DiTCrossBlock(_DiTBlock):
    """Even block: AdaLN(temb), cross-attention to h_t (keys masked by memory_mask), FF.
    A local block: it runs on its own member."""

    joint = False

    def __init__(self, dim: int, heads: int, head_dim: int, cross_dim: int, dropout: float = 0.0):
        super().__init__(dim, heads, head_dim, cross_dim, dropout)

    @classmethod
    def stacked_form(cls, blocks) -> StackedDiTCrossBlock:
        """The fused stream path's form of G such blocks (stacked.py)."""
        return StackedDiTCrossBlock(blocks)

    def forward(self, x: Tensor, cond: DiTCond) -> Tensor:
        """x [B, T, D], cond.memory [B, S, Dc] -> [B, T, D]"""
        q = self.attn1.query(self.norm1(x, cond.temb))
        q, k, v = (t.transpose(1, 2) for t in (q, *self.memory_keys_values(cond)))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias(cond.memory_mask, q.dtype))
        return self._finish(x, out.transpose(1, 2).flatten(2))

    def memory_keys_values(self, cond: DiTCond) -> tuple[Tensor, Tensor]:
        """k, v [B, S, N, H] of h_t = cond.memory: projected once per ``sample()`` call when the
        call keeps them (cond.memory_kv), else on every pass."""
        if cond.memory_kv is None:
            return self.attn1.keys_values(cond.memory)
        return cond.memory_kv.get(id(self), (cond.memory,), lambda: self.attn1.keys_values(cond.memory))


class DiTSelfBlock(_DiTBlock):
    """Odd block: AdaLN(temb), self-attention, FF.  A joint block: moss concatenates every
    stream's q/k/v here (qkv), runs one attention, and hands back this stream's slice
    (finish)."""

    joint = True

    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float = 0.0):
        super().__init__(dim, heads, head_dim, None, dropout)

    @classmethod
    def stacked_form(cls, blocks) -> StackedDiTSelfBlock:
        """The fused stream path's form of G such blocks (stacked.py)."""
        return StackedDiTSelfBlock(blocks)

    def qkv(self, x: Tensor, cond: DiTCond, positions: Tensor) -> MemberQKV:
        """x [B, T, D] -> q, k, v [B, T, N, H] of AdaLN(x); no RoPE (positions unused)."""
        h = self.norm1(x, cond.temb)
        return self.attn1.project(h, h)

    def finish(self, x: Tensor, attn: Tensor, cond: DiTCond) -> Tensor:
        return self._finish(x, attn)

    def forward(self, x: Tensor, cond: DiTCond) -> Tensor:
        """The block alone (a single-stream pass): x [B, T, D] -> [B, T, D]"""
        p = self.qkv(x, cond, None)
        q, k, v = (t.transpose(1, 2) for t in (p.q, p.k, p.v))
        return self._finish(x, F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2))


class DiT(nn.Module):
    """GR00T's DiT: timestep encoder, interleaved cross/self blocks, AdaLN output.

    output(): norm_out LN (no affine, eps 1e-6) * (1 + scale) + shift with (shift, scale) =
    proj_out_1(silu(temb)) -- note the opposite order to AdaLayerNorm -- then proj_out_2
    (absent when output_dim is None: a mirrored stream's head maps D -> d itself).

    width: the residual width D (None: heads * head_dim, GR00T's DiT).  A narrower width keeps
    the attention at heads x head_dim (what joint attention needs) and narrows the residual
    stream, AdaLN, time embedding and MLPs; cross-attention keys keep cross_dim.
    """

    def __init__(
        self,
        heads: int,
        head_dim: int,
        num_layers: int,
        cross_dim: int,
        output_dim: int | None,
        dropout: float = 0.0,
        width: int | None = None,
    ):
        super().__init__()
        dim = heads * head_dim if width is None else width
        self.inner_dim = dim
        self.timestep_encoder = TimestepEncoder(dim)
        self.transformer_blocks = nn.ModuleList(
            [
                DiTSelfBlock(dim, heads, head_dim, dropout)
                if i % 2 == 1
                else DiTCrossBlock(dim, heads, head_dim, cross_dim, dropout)
                for i in range(num_layers)
            ]
        )
        self.norm_out = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(dim, 2 * dim)
        self.proj_out_2 = nn.Linear(dim, output_dim) if output_dim is not None else None

    def output(self, x: Tensor, temb: Tensor) -> Tensor:
        """x [B, T, D], temb [B, D] -> [B, T, output_dim] (or [B, T, D] without proj_out_2)"""
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=1)
        x = self.norm_out(x) * (1 + scale[:, None]) + shift[:, None]
        return x if self.proj_out_2 is None else self.proj_out_2(x)
