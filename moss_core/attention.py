"""Joint cross-modal self-attention (paper §3.1).

Axis alphabet (fixed for all of moss):
    B batch, T query tokens, S key tokens, N query heads, K key/value heads,
    H head dim, D width, M members of the mixture (stream 0 = action expert).

Each member i computes its own Q_i, K_i, V_i with its own weights; they are concatenated
along the token axis, ONE scaled-dot-product attention runs over all of them, and each
member takes its slice of the output back through its own output projection (done by the
caller).  Information crosses streams only here.

Masks use pi0's block-causal convention so both experts share one mechanism:
    valid[b, s]  token s exists (padding, absent sensor -> False)
    ar[s]        1 starts a new causal block, 0 continues the previous block
    token q sees token s  iff  cumsum(ar)[s] <= cumsum(ar)[q]  and both are valid.
All-zero ``ar`` is full bidirectional attention (the GR00T DiT).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def block_causal_mask(valid: Tensor, ar: Tensor) -> Tensor:
    """valid [B, S] bool, ar [S] or [B, S] int -> mask [B, S, S] bool (query, key), True = attend."""
    ar = ar.to(torch.int64)
    if ar.dim() == 1:
        ar = ar.expand(valid.shape[0], -1)
    cum = torch.cumsum(ar, dim=1)
    causal = cum[:, None, :] <= cum[:, :, None]
    return causal & valid[:, None, :] & valid[:, :, None]


@dataclass
class MemberQKV:
    """One member's contribution to a joint attention layer.

    q: [B, T_i, N, H] or None for a member whose keys are cached (no queries this pass).
    k, v: [B, S_i, K, H]
    """

    q: Tensor | None
    k: Tensor
    v: Tensor


def _repeat_kv(x: Tensor, n_heads: int) -> Tensor:
    """[B, S, K, H] -> [B, S, N, H] by repeating each kv head N/K times (GQA)."""
    k = x.shape[2]
    if k == n_heads:
        return x
    if n_heads % k:
        raise ValueError(f"query heads {n_heads} not a multiple of kv heads {k}")
    return x.repeat_interleave(n_heads // k, dim=2)


def joint_attention(
    members: list[MemberQKV],
    mask: Tensor | None = None,
    capture: bool = False,
) -> tuple[list[Tensor | None], Tensor | None]:
    """One scaled-dot-product attention over the concatenation of all members.

    members: per member q [B, T_i, N, H] (or None), k/v [B, S_i, K, H]; all members share
             N, K, H (asserted: joint attention relies on it).
    mask:    [B, T, S] bool over the concatenated queries (members with q) and keys (all).
    capture: also return the attention mass each query member puts on each key member,
             [B, N, M, M] (rows: query member, cols: key member; rows of members without
             queries are zero), averaged over that member's query tokens.
    returns: per member output [B, T_i, N*H] (None where q was None), and the mass or None.
    """
    ref = next(m for m in members if m.q is not None)
    n_heads, head_dim = ref.q.shape[2], ref.q.shape[3]
    kv_heads = ref.k.shape[2]
    for i, m in enumerate(members):
        if m.k.shape[2:] != (kv_heads, head_dim) or (m.q is not None and m.q.shape[2:] != (n_heads, head_dim)):
            raise ValueError(
                f"joint attention needs equal heads/kv heads/head_dim across members; member {i} has "
                f"q {None if m.q is None else tuple(m.q.shape[2:])}, k {tuple(m.k.shape[2:])}, "
                f"member 0 has q {(n_heads, head_dim)}, k {(kv_heads, head_dim)}"
            )
    q = torch.cat([m.q for m in members if m.q is not None], dim=1).transpose(1, 2)  # [B, N, T, H]
    k = _repeat_kv(torch.cat([m.k for m in members], dim=1), n_heads).transpose(1, 2)  # [B, N, S, H]
    v = _repeat_kv(torch.cat([m.v for m in members], dim=1), n_heads).transpose(1, 2)
    bias = None
    if mask is not None:
        # Finite large negative (as pi0 does) so a fully masked row is uniform, never NaN.
        bias = torch.zeros(mask.shape, dtype=q.dtype, device=q.device)
        bias = bias.masked_fill(~mask, torch.finfo(q.dtype).min)[:, None]  # [B, 1, T, S]

    mass = None
    if capture:
        logits = (q @ k.transpose(-1, -2)) * head_dim**-0.5
        if bias is not None:
            logits = logits + bias
        probs = logits.to(torch.promote_types(q.dtype, torch.float32)).softmax(dim=-1).to(q.dtype)  # [B, N, T, S]
        out = probs @ v
        mass = _member_mass(members, probs, mask)
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    out = out.transpose(1, 2)  # [B, T, N, H]
    outs: list[Tensor | None] = []
    t0 = 0
    for m in members:
        if m.q is None:
            outs.append(None)
            continue
        t = m.q.shape[1]
        outs.append(out[:, t0 : t0 + t].flatten(2))
        t0 += t
    return outs, mass


def _member_mass(members: list[MemberQKV], probs: Tensor, mask: Tensor | None) -> Tensor:
    """probs [B, N, T, S] -> [B, N, M, M] mean over each query member's valid tokens of the
    summed probability on each key member."""
    B, N = probs.shape[:2]
    M = len(members)
    mass = probs.new_zeros(B, N, M, M)
    key_bounds, s0 = [], 0
    for m in members:
        key_bounds.append((s0, s0 + m.k.shape[1]))
        s0 += m.k.shape[1]
    t0 = 0
    for i, m in enumerate(members):
        if m.q is None:
            continue
        t = m.q.shape[1]
        rows = probs[:, :, t0 : t0 + t]  # [B, N, T_i, S]
        if mask is not None:
            w = mask[:, t0 : t0 + t].any(-1).to(probs.dtype)  # [B, T_i] query token is valid
        else:
            w = probs.new_ones(B, t)
        denom = w.sum(-1).clamp_min(1.0)[:, None]  # [B, 1]
        for j, (a, b) in enumerate(key_bounds):
            per_token = rows[..., a:b].sum(-1)  # [B, N, T_i]
            mass[:, :, i, j] = (per_token * w[:, None]).sum(-1) / denom
        t0 += t
    return mass
