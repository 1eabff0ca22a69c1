"""The Gemma block's stacked form: G streams' layers as one computation (moss_core.fused).

Axis alphabet (moss_core.attention) plus G members in the group, R = B*T rows.  Per layer,
with the group's tokens x [G, R, D]:

    y     = RMSNorm(x) * (1 + w_in)                     (1 + w) stacked once, [G, 1, D]
    q|k|v = bmm(y, W_qkv [G, D, (N + 2K) H])            one kernel for 3G projections
    q, k  = RoPE(q, k)                                  angles once per pass (the positions do not
                                                        change from layer to layer), q and k rotated together
    x     = baddbmm(x, attn, W_o)                       residual and output projection in one kernel
    y     = RMSNorm(x) * (1 + w_post)
    x     = baddbmm(x, gelu_tanh(y W_gate) * (y W_up), W_down)   W_gate|W_up as one bmm

which is ``GemmaBlock.qkv``/``finish`` (blocks.py) member by member, up to float rounding."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.fused import FusedGroup, StackedForm, stacked_linear


class StackedGemmaBlock(StackedForm):
    """G ``GemmaBlock``s (no biases, RMSNorm in float32 as Gemma computes it)."""

    def __init__(self, blocks: Sequence[nn.Module], max_wavelength: float):
        super().__init__(blocks)
        self.max_wavelength = max_wavelength
        attn = blocks[0].self_attn
        self.n_heads, self.kv_heads, self.head_dim = attn.num_heads, attn.num_kv_heads, attn.head_dim
        self.eps = blocks[0].input_layernorm.eps

    def _norm(self, x: Tensor, name: str, weight) -> Tensor:
        """Gemma RMSNorm over the stacked x [G, R, D] with per-member weights (1 + w) [G, 1, D]."""
        scale = self.params.get(name, lambda b: (1.0 + weight(b).float())[None])
        x32 = x.float()
        return (F.rms_norm(x32, (x.shape[-1],), eps=self.eps) * scale).to(x.dtype)

    def _rope(self, group: FusedGroup) -> tuple[Tensor, Tensor]:
        """Once per pass: sin, cos [G, R, 1, H/2] of the members' positions (``apply_rope``'s angles)."""
        hit = group.memo.get("rope")
        if hit is None:
            H = self.head_dim
            half = H // 2
            exponents = torch.arange(half, dtype=torch.float32, device=group.positions.device) * (2.0 / H)
            timescale = self.max_wavelength**exponents  # [H/2]
            radians = group.positions.reshape(group.G, -1).to(torch.float32)[..., None] / timescale  # [G, R, H/2]
            hit = group.memo["rope"] = (radians.sin()[:, :, None], radians.cos()[:, :, None])
        return hit

    def qkv(self, x: Tensor, group: FusedGroup) -> tuple[Tensor, Tensor, Tensor]:
        N, K, H = self.n_heads, self.kv_heads, self.head_dim
        p = self.params
        y = self._norm(x, "in", lambda b: b.input_layernorm.weight)
        W = p.weight("qkv", lambda b: torch.cat([b.self_attn.q_proj.weight, b.self_attn.k_proj.weight,
                                                 b.self_attn.v_proj.weight]))
        qkv = stacked_linear(y, W).unflatten(-1, (N + 2 * K, H))  # [G, R, N + 2K, H]
        sin, cos = self._rope(group)
        qk = qkv[:, :, : N + K]
        x1, x2 = qk.float().split(H // 2, dim=-1)
        rotated = torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(qkv.dtype)  # [G, R, N + K, H]
        return rotated[:, :, :N], rotated[:, :, N:], qkv[:, :, N + K:]

    def finish(self, x: Tensor, attn: Tensor, group: FusedGroup) -> Tensor:
        p = self.params
        W_o = p.weight("o", lambda b: b.self_attn.o_proj.weight)
        x = torch.baddbmm(x, attn.to(W_o.dtype), W_o)
        y = self._norm(x, "post", lambda b: b.post_attention_layernorm.weight)
        gate_up = torch.bmm(y, p.weight("gate_up", lambda b: torch.cat([b.mlp.gate_proj.weight, b.mlp.up_proj.weight])))
        gate, up = gate_up.chunk(2, dim=-1)
        return torch.baddbmm(x, F.gelu(gate, approximate="tanh") * up, p.weight("down", lambda b: b.mlp.down_proj.weight))
