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

Read gates (``silent_start``, beyond the paper).  A member may carry a read gate t_m >= 0:
the queries of the *ungated* members (the expert's own: action, pi0 prefix) then read that
member's keys through a per-member additive logit bias log t_m, inside the same attention;
queries of gated members (the streams) read every key ungated.  For a gated reader's query
with logits l_j over all keys j of all members, p = softmax(l), E the ungated members' keys
and G the gated ones:

    a_j = exp(l_j + log t_m(j)) / sum_k exp(l_k + log t_m(k)) = t_m(j) p_j / D,
          D = P_E + D_G,   P_E = sum_{j in E} p_j,   D_G = sum_{j in G} t_m(j) p_j
    out = sum_j a_j v_j = (P_E O_E + N_G) / D = O_E + (N_G - D_G O_E) / D        (*)
          O_E = sum_{j in E} p_j v_j / P_E   (= softmax over E alone: the bare expert's attention)
          N_G = sum_{j in G} t_m(j) p_j v_j

t_m = 1 for every gated member is the paper's joint attention; t_m = 0 gives the expert's
own attention exactly; d out / d t_m = P_m (O_m - out) / D stays finite at t_m = 0, so a
closed gate can open (a -inf mask or a large negative logit bias could not: its gradient
vanishes).  (*) is how it is evaluated: O_E by the very call the bare expert makes (so a
closed gate reproduces the bare expert bit for bit: N_G = D_G = 0 exactly), and N_G, D_G,
P_E by one attention over all keys with the values [t v, t, 1_E] (value scale t on the
gated keys, two extra channels for the sums), as split-K attention merges key blocks.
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
    read_gates: list[Tensor | None] | None = None,
) -> tuple[list[Tensor | None], Tensor | None]:
    """One scaled-dot-product attention over the concatenation of all members.

    members:    per member q [B, T_i, N, H] (or None), k/v [B, S_i, K, H]; all members share
                N, K, H (asserted: joint attention relies on it).
    mask:       [B, T, S] bool over the concatenated queries (members with q) and keys (all).
    capture:    also return the attention mass each query member puts on each key member,
                [B, N, M, M] (rows: query member, cols: key member; rows of members without
                queries are zero), averaged over that member's query tokens.
    read_gates: per member None (ungated) or a scalar tensor t_m >= 0: how much the ungated
                members' queries read member m's keys (module docstring).  None or all None:
                the paper's joint attention, computed exactly as without gates.
    returns:    per member output [B, T_i, N*H] (None where q was None), and the mass or None.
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
    if read_gates is not None:
        if len(read_gates) != len(members):
            raise ValueError(f"read_gates has {len(read_gates)} entries for {len(members)} members")
        if any(g is not None for g in read_gates):
            return _gated_joint_attention(members, mask, capture, read_gates, n_heads, head_dim)
    q = torch.cat([m.q for m in members if m.q is not None], dim=1).transpose(1, 2)  # [B, N, T, H]
    k = _repeat_kv(torch.cat([m.k for m in members], dim=1), n_heads).transpose(1, 2)  # [B, N, S, H]
    v = _repeat_kv(torch.cat([m.v for m in members], dim=1), n_heads).transpose(1, 2)
    bias = _mask_bias(mask, q.dtype)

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


def _mask_bias(mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """mask [B, T, S] bool -> additive bias [B, 1, T, S]: 0 where attended, else a finite large
    negative (as pi0 does) so a fully masked row is uniform, never NaN."""
    if mask is None:
        return None
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill(~mask, torch.finfo(dtype).min)[:, None]


def _gated_joint_attention(
    members: list[MemberQKV], mask: Tensor | None, capture: bool, read_gates: list[Tensor | None],
    n_heads: int, head_dim: int,
) -> tuple[list[Tensor | None], Tensor | None]:
    """``joint_attention`` with read gates: (*) of the module docstring for the queries of the
    ungated members (the readers), the ungated joint attention for the gated members' queries."""
    M = len(members)
    ref = next(m for m in members if m.q is not None)
    B, dtype, dev = ref.q.shape[0], ref.q.dtype, ref.q.device
    key_bounds, s0 = [], 0
    for m in members:
        key_bounds.append((s0, s0 + m.k.shape[1]))
        s0 += m.k.shape[1]
    row_bounds, t0 = [None] * M, 0
    for i, m in enumerate(members):
        if m.q is not None:
            row_bounds[i] = (t0, t0 + m.q.shape[1])
            t0 += m.q.shape[1]
    ungated = [i for i in range(M) if read_gates[i] is None]
    readers = [i for i in ungated if members[i].q is not None]
    others = [i for i in range(M) if members[i].q is not None and read_gates[i] is not None]

    def span(bounds: list, which: list[int]) -> Tensor:
        return torch.cat([torch.arange(*bounds[i], device=dev) for i in which])

    def heads(x: Tensor) -> Tensor:  # [B, S, K, H] -> [B, N, S, H]
        return _repeat_kv(x, n_heads).transpose(1, 2)

    k = heads(torch.cat([m.k for m in members], dim=1))  # [B, N, S, H]
    v = heads(torch.cat([m.v for m in members], dim=1))
    # per key: the value scale t_m(j) on gated keys (0 on ungated ones) and the indicator 1_E
    scale = torch.cat([
        torch.zeros(m.k.shape[1], dtype=dtype, device=dev) if g is None else g.to(dtype).expand(m.k.shape[1])
        for m, g in zip(members, read_gates)
    ])  # [S]
    own = torch.cat([torch.full((m.k.shape[1],), float(g is None), dtype=dtype, device=dev)
                     for m, g in zip(members, read_gates)])  # [S]
    outs: dict[int, Tensor] = {}
    probs_rows: list[tuple[Tensor, Tensor]] = []  # (query rows, their attention [B, N, T_rows, S])
    if readers:
        rows = span(row_bounds, readers)
        q_r = torch.cat([members[i].q for i in readers], dim=1).transpose(1, 2)  # [B, N, Tr, H]
        mask_r = None if mask is None else mask[:, rows]  # [B, Tr, S]
        if capture:
            p = _probs(q_r, k, mask_r, head_dim)  # [B, N, Tr, S] ungated joint softmax
            w = p * (own + scale)
            w = w / w.sum(-1, keepdim=True)  # a_j = t_m(j) p_j / D
            out_r = w @ v
            probs_rows.append((rows, w))
        else:
            # O_E: the readers' attention over the ungated keys alone, as the bare expert computes it
            cols = span(key_bounds, ungated)
            k_e = heads(torch.cat([members[i].k for i in ungated], dim=1))
            v_e = heads(torch.cat([members[i].v for i in ungated], dim=1))
            bias_e = _mask_bias(None if mask_r is None else mask_r[:, :, cols], dtype)
            o_e = F.scaled_dot_product_attention(q_r, k_e, v_e, attn_mask=bias_e)  # [B, N, Tr, H]
            # N_G, D_G, P_E in one attention over all keys, values [t v, t, 1_E]
            per_key = scale[None, None, :, None]  # [1, 1, S, 1]
            v_aug = torch.cat([v * per_key, per_key.expand(B, n_heads, -1, 1),
                               own[None, None, :, None].expand(B, n_heads, -1, 1)], dim=-1)  # [B, N, S, H + 2]
            agg = F.scaled_dot_product_attention(q_r, k, v_aug, attn_mask=_mask_bias(mask_r, dtype))
            n_g, d_g, p_e = agg[..., :head_dim], agg[..., head_dim:head_dim + 1], agg[..., head_dim + 1:]
            out_r = o_e + (n_g - d_g * o_e) / (p_e + d_g)
        outs.update(_split_rows(out_r, members, readers))
    if others:
        rows = span(row_bounds, others)
        q_o = torch.cat([members[i].q for i in others], dim=1).transpose(1, 2)
        mask_o = None if mask is None else mask[:, rows]
        if capture:
            p = _probs(q_o, k, mask_o, head_dim)
            out_o = p @ v
            probs_rows.append((rows, p))
        else:
            out_o = F.scaled_dot_product_attention(q_o, k, v, attn_mask=_mask_bias(mask_o, dtype))
        outs.update(_split_rows(out_o, members, others))
    mass = None
    if capture:
        probs = k.new_zeros(B, n_heads, t0, s0)  # [B, N, T, S] in query order
        for rows, p in probs_rows:
            probs[:, :, rows] = p
        mass = _member_mass(members, probs, mask)
    return [outs.get(i) for i in range(M)], mass


def _probs(q: Tensor, k: Tensor, mask: Tensor | None, head_dim: int) -> Tensor:
    """q [B, N, T, H], k [B, N, S, H], mask [B, T, S] -> softmax(q k^T / sqrt(H) + bias) [B, N, T, S]."""
    logits = (q @ k.transpose(-1, -2)) * head_dim**-0.5
    bias = _mask_bias(mask, q.dtype)
    if bias is not None:
        logits = logits + bias
    return logits.to(torch.promote_types(q.dtype, torch.float32)).softmax(dim=-1).to(q.dtype)


def _split_rows(out: Tensor, members: list[MemberQKV], which: list[int]) -> dict[int, Tensor]:
    """out [B, N, T, H] over the queries of members ``which`` (in order) -> {i: [B, T_i, N*H]}."""
    out = out.transpose(1, 2)  # [B, T, N, H]
    res, t0 = {}, 0
    for i in which:
        t = members[i].q.shape[1]
        res[i] = out[:, t0:t0 + t].flatten(2)
        t0 += t
    return res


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
