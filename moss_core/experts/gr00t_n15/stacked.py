"""The DiT blocks' stacked forms: G streams' blocks as one computation (moss_core.fused).

Axis alphabet (moss_core.attention) plus G members in the group, R = B*T rows.  Per block,
with the group's tokens x [G, R, D] and each member's time embedding temb [B, D]:

    (1 + scale, shift) = baddbmm(b1, silu(temb) [G, B, D], W [G, D, 2D])    AdaLN, the 1 folded into b1
    h   = addcmul(shift, LN(x), 1 + scale)
    self block  (joint): q|k|v = baddbmm(b, h, W_qkv [G, D, 3NH])          one kernel for 3G projections
    cross block (local): q = baddbmm(b_q, h, W_q); k|v = baddbmm(b, h_t, W_kv) with h_t [B*S, Dc]
                         shared by every member (GR00T's vl_embs), one SDPA over G*B batches;
                         k|v once per sample() call when it keeps them (blocks.MemoryKV)
    x   = x + to_out(attn);  x = x + FF(LN(x))                               baddbmm, GELU-tanh, baddbmm

which is ``DiTSelfBlock``/``DiTCrossBlock`` (blocks.py) member by member, up to float
rounding.  The stacked weights are the blocks' own (``StackedParameters``: cached at
inference, stacked afresh when autograd records)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.fused import FusedGroup, StackedForm, stacked_linear


def _dropout(x: Tensor, module: nn.Module) -> Tensor:
    """``module`` (an nn.Dropout) applied to x, as the per-member block would."""
    return F.dropout(x, module.p, module.training) if module.p and module.training else x


def _one_plus_scale(bias: Tensor) -> Tensor:
    """AdaLN's bias [2D] = [scale | shift] -> [1 + scale | shift]: the 1 of (1 + scale) folded in."""
    D = bias.shape[0] // 2
    return torch.cat([bias[:D] + 1, bias[D:]])


class _StackedDiT(StackedForm):
    """What the self and the cross block share: AdaLN, the output projection and the FF."""

    def __init__(self, blocks: Sequence[nn.Module]):
        super().__init__(blocks)
        attn = blocks[0].attn1
        self.n_heads = self.kv_heads = attn.heads
        self.head_dim = attn.head_dim

    def adaln(self, x: Tensor, group: FusedGroup) -> Tensor:
        """norm1: LN(x) * (1 + scale(temb)) + shift(temb)  [G, R, D]."""
        p, D = self.params, group.D
        silu_temb = group.memo.get("silu_temb")
        if silu_temb is None:  # once per pass: every layer's AdaLN reads the same time embedding
            silu_temb = group.memo["silu_temb"] = F.silu(torch.stack([c.temb for c in group.conds]))  # [G, B, D]
        emb = stacked_linear(silu_temb, p.weight("norm1.W", lambda b: b.norm1.linear.weight),
                             p.bias("norm1.b+1", lambda b: _one_plus_scale(b.norm1.linear.bias)))
        scale1, shift = emb[:, :, None].chunk(2, dim=-1)  # [G, B, 1, D]: 1 + scale, shift
        eps = self.block.norm1.norm.eps
        normed = F.layer_norm(x.view(group.G, group.B, group.T, D), (D,), eps=eps)
        return torch.addcmul(shift, normed, scale1).view_as(x)

    def finish(self, x: Tensor, attn: Tensor, group: FusedGroup) -> Tensor:
        """x + to_out(attn), then + FF(LN(x)): x [G, R, D], attn [G, R, N*H] -> [G, R, D]."""
        p, blk = self.params, self.block
        out = stacked_linear(attn, p.weight("to_out.W", lambda b: b.attn1.to_out[0].weight),
                             p.bias("to_out.b", lambda b: b.attn1.to_out[0].bias))
        x = x + _dropout(_dropout(out, blk.attn1.to_out[1]), blk.final_dropout)
        y = F.layer_norm(x, (group.D,), eps=blk.norm3.eps)
        net = blk.ff.net
        y = F.gelu(stacked_linear(y, p.weight("ff0.W", lambda b: b.ff.net[0].proj.weight),
                                  p.bias("ff0.b", lambda b: b.ff.net[0].proj.bias)), approximate="tanh")
        y = stacked_linear(_dropout(y, net[1]), p.weight("ff2.W", lambda b: b.ff.net[2].weight),
                           p.bias("ff2.b", lambda b: b.ff.net[2].bias))
        return x + _dropout(y, net[3])


class StackedDiTSelfBlock(_StackedDiT):
    """G ``DiTSelfBlock``s: AdaLN, one baddbmm for every member's q, k and v."""

    def qkv(self, x: Tensor, group: FusedGroup) -> tuple[Tensor, Tensor, Tensor]:
        p = self.params
        h = self.adaln(x, group)
        W = p.weight("qkv.W", lambda b: torch.cat([b.attn1.to_q.weight, b.attn1.to_k.weight, b.attn1.to_v.weight]))
        bias = p.bias("qkv.b", lambda b: torch.cat([b.attn1.to_q.bias, b.attn1.to_k.bias, b.attn1.to_v.bias]))
        qkv = stacked_linear(h, W, bias).unflatten(-1, (3, self.n_heads, self.head_dim))  # [G, R, 3, N, H]
        return qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]


class StackedDiTCrossBlock(_StackedDiT):
    """G ``DiTCrossBlock``s: AdaLN, q by one baddbmm, k|v of the shared memory by another (once
    per ``sample()`` call when the call keeps them, ``blocks.MemoryKV``), one SDPA over the G*B
    batches, then the shared finish."""

    def forward(self, x: Tensor, group: FusedGroup) -> Tensor:
        p, G, B, T = self.params, group.G, group.B, group.T
        N, H = self.n_heads, self.head_dim
        h = self.adaln(x, group)
        q = stacked_linear(h, p.weight("q.W", lambda b: b.attn1.to_q.weight), p.bias("q.b", lambda b: b.attn1.to_q.bias))
        kv = self.memory_keys_values(group)  # [G*B, S, 2, N, H]
        out = F.scaled_dot_product_attention(q.view(G * B, T, N, H).transpose(1, 2), kv[:, :, 0].transpose(1, 2),
                                             kv[:, :, 1].transpose(1, 2), attn_mask=self._key_bias(group))  # [G*B, N, T, H]
        return self.finish(x, out.transpose(1, 2).reshape(G, B * T, N * H), group)

    def memory_keys_values(self, group: FusedGroup) -> Tensor:
        """k|v [G*B, S, 2, N, H] of the members' memory h_t: projected once per ``sample()`` call
        when every member's conditioning carries the call's ``MemoryKV``, else on every pass."""
        cache = group.conds[0].memory_kv
        if cache is None or any(c.memory_kv is not cache for c in group.conds):
            return self._project_memory(group)
        key = ("stacked", *(id(b) for b in self.params.blocks))  # these G blocks, as one form
        return cache.get(key, tuple(c.memory for c in group.conds), lambda: self._project_memory(group))

    def _project_memory(self, group: FusedGroup) -> Tensor:
        """k|v = baddbmm(b_kv, h_t [G, B*S, Dc], W_kv [G, Dc, 2NH]) -> [G*B, S, 2, N, H]."""
        p = self.params
        memory = self._memory(group)
        kv = stacked_linear(memory, p.weight("kv.W", lambda b: torch.cat([b.attn1.to_k.weight, b.attn1.to_v.weight])),
                            p.bias("kv.b", lambda b: torch.cat([b.attn1.to_k.bias, b.attn1.to_v.bias])))
        return kv.view(group.G * group.B, kv.shape[1] // group.B, 2, self.n_heads, self.head_dim)

    @staticmethod
    def _memory(group: FusedGroup) -> Tensor:
        """Once per pass: the members' memory h_t as [G, B*S, Dc] (shared: an expanded view, no
        copy)."""
        memory = group.memo.get("memory")
        if memory is None:
            mems = [c.memory for c in group.conds]
            first = mems[0]
            B, S, Dc = first.shape
            if all(m is first for m in mems):
                memory = first.reshape(1, B * S, Dc).expand(group.G, B * S, Dc)
            else:
                memory = torch.stack(mems).view(group.G, B * S, Dc)
            group.memo["memory"] = memory
        return memory

    @staticmethod
    def _key_bias(group: FusedGroup) -> Tensor | None:
        """Once per pass: the memory's key bias [G*B, 1, 1, S] (None: attend to every token)."""
        if "key_bias" not in group.memo:
            masks = [c.memory_mask for c in group.conds]
            bias = None
            if masks[0] is not None:
                first = group.conds[0].memory
                mask = torch.stack(masks).view(group.G * group.B, -1)
                bias = torch.zeros(mask.shape, dtype=first.dtype, device=first.device)
                bias = bias.masked_fill(~mask, torch.finfo(first.dtype).min)[:, None, None, :]
            group.memo["key_bias"] = bias
        return group.memo["key_bias"]
