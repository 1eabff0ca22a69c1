"""Running a mixture of members layer by layer (the engine under every expert).

Members run in lockstep: at a joint layer all members' q/k/v go through one
``joint_attention``; at a local layer each member runs alone.  RoPE positions are shared
over the concatenated sequence (cumsum of validity, as pi0 computes them), so appending a
stream after the existing members leaves their positions untouched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from moss_core.attention import MemberQKV, block_causal_mask, joint_attention
from moss_core.fused import FusedGroup, StackedForm, fusable_groups, stacked_form


@dataclass
class MemberTokens:
    """A member's tokens for one pass.

    x:           [B, T, D] token embeddings (None for a member served from the K/V cache)
    valid:       [B, T] bool (False: padding, or an absent sensor's stream)
    ar:          [T] int block-causal flags (see moss_core.attention); zeros = bidirectional
    cond:        per-member conditioning passed to every block (AdaLN time embedding,
                 cross-attention memory, ...)
    readout_len: how many trailing tokens ``readout`` reads (the future window H of a
                 physical stream; 0 when there are none)
    """

    x: Tensor | None
    valid: Tensor
    ar: Tensor
    cond: Any = None
    readout_len: int = 0


class MixtureBlock(nn.Module):
    """One layer of one member.  ``joint`` blocks implement qkv/finish, local ones forward."""

    joint: bool = True

    def qkv(self, x: Tensor, cond: Any, positions: Tensor) -> MemberQKV:
        """x [B, T, D], positions [B, T] -> q [B, T, N, H], k, v [B, T, K, H]."""
        raise NotImplementedError

    def finish(self, x: Tensor, attn: Tensor, cond: Any) -> Tensor:
        """x [B, T, D] (block input), attn [B, T, N*H] (this member's slice of the joint
        attention) -> block output [B, T, D]."""
        raise NotImplementedError

    def forward(self, x: Tensor, cond: Any) -> Tensor:  # local blocks
        raise NotImplementedError

    @classmethod
    def stacked_form(cls, blocks: Sequence[MixtureBlock]) -> StackedForm | None:
        """G blocks of this kind with equal shapes as one computation on stacked parameters
        (``moss_core.fused.StackedForm``), for the fused stream path; None (the default): on
        the fused path such members run one by one."""
        return None


@dataclass
class LayerKV:
    """Cached keys/values of one static member, per layer ([B, S, K, H] each)."""

    k: list[Tensor] = field(default_factory=list)
    v: list[Tensor] = field(default_factory=list)


@dataclass
class MixtureResult:
    hidden: list[Tensor | None]  # per member final hidden [B, T_i, D_i] (None: cached member)
    cache: list[LayerKV | None]  # per member K/V per joint layer, for members marked static
    attention: list[Tensor] = field(default_factory=list)  # per joint layer [B, N, M, M]


def run_mixture(
    members: Sequence[nn.Module],
    tokens: list[MemberTokens],
    cache: list[LayerKV | None] | None = None,
    capture: bool = False,
    fuse: Sequence[int] = (),
    read_gates: Sequence[Tensor | None] | None = None,
) -> MixtureResult:
    """Run all members through all layers.

    members: the mixture (``moss_core.experts.base.Member``: ``blocks``, ``static``), same
             depth and block kinds per layer (asserted).
    tokens:  per member, from ``member.embed``.  A member whose entry in ``cache`` is given
             contributes its cached keys/values and no queries (its x may be None).
    cache:   per member LayerKV or None.  When None, K/V of ``static`` members are recorded
             and returned so later denoising steps can pass them back.
    capture: return per joint layer the attention mass between members [B, N, M, M].
    fuse:    indices of members (MoSS: the physical streams) that may run as one batched
             computation with the others of equal shapes (moss_core.fused): their block
             kinds' stacked forms on stacked parameters; the result is the per-member one
             up to float rounding.
    read_gates: per member None or its read gates t_m [J] >= 0, one per joint layer (the
             silent start, ``moss_core.attention``): how much the ungated members' queries
             read that member's keys.  None: the paper's joint attention.
    """
    depth = len(members[0].blocks)
    for i, m in enumerate(members):
        if len(m.blocks) != depth:
            raise ValueError(f"member {i} has depth {len(m.blocks)}, member 0 has {depth}: streams must mirror the expert")
    joint_layers = sum(bool(b.joint) for b in members[0].blocks)
    if read_gates is not None:
        if len(read_gates) != len(members):
            raise ValueError(f"read_gates has {len(read_gates)} entries for {len(members)} members")
        for i, g in enumerate(read_gates):
            if g is not None and tuple(g.shape) != (joint_layers,):
                raise ValueError(f"member {i}: read gates of shape {list(g.shape)}, the mixture has {joint_layers} joint layers")
    cached = cache if cache is not None else [None] * len(members)
    record = cache is None
    new_cache: list[LayerKV | None] = [LayerKV() if (record and m.static) else None for m in members]

    valid = torch.cat([t.valid for t in tokens], dim=1)  # [B, S]
    ar = torch.cat([t.ar.to(valid.device) for t in tokens], dim=0)  # [S]
    full_mask = block_causal_mask(valid, ar)  # [B, S, S]
    positions = torch.cumsum(valid.to(torch.int64), dim=1) - 1  # [B, S]
    bounds, s0 = [], 0
    for t in tokens:
        bounds.append((s0, s0 + t.valid.shape[1]))
        s0 += t.valid.shape[1]
    query_rows = torch.cat(
        [torch.arange(a, b, device=valid.device) for (a, b), c in zip(bounds, cached) if c is None]
    )
    mask = full_mask[:, query_rows]  # [B, T, S]

    xs = [t.x for t in tokens]
    conds = [t.cond for t in tokens]
    gated = [read_gates is not None and read_gates[i] is not None for i in range(len(members))]
    groups: list[FusedGroup] = []
    for indices in fusable_groups(members, xs, conds, fuse, gated) if fuse else []:
        forms = [stacked_form([members[i].blocks[layer] for i in indices]) for layer in range(depth)]
        if all(f is not None for f in forms):  # a block kind without a stacked form runs per member
            groups.append(FusedGroup(indices, members, xs, conds, positions, bounds, forms))
    grouped = {i: g for g in groups for i in g.indices}
    # a group whose members are adjacent joins the joint attention as one run of G*T tokens
    runs = {} if capture else {g.indices[0]: g for g in groups if g.contiguous}
    run_gates = {}
    if read_gates is not None:
        run_gates = {id(g): torch.stack([read_gates[i] for i in g.indices]) for g in runs.values() if gated[g.indices[0]]}  # [G, J]
    attention = []
    joint_index = 0
    for layer in range(depth):
        blocks = [m.blocks[layer] for m in members]
        kinds = {bool(b.joint) for b in blocks}
        if len(kinds) != 1:
            raise ValueError(f"layer {layer}: members disagree on the block kind (joint vs local)")
        if kinds == {False}:
            xs = [x if (c is not None or i in grouped) else b(x, t.cond)
                  for i, (b, x, t, c) in enumerate(zip(blocks, xs, tokens, cached))]
            for g in groups:
                g.x = g.forms[layer].forward(g.x, g)
            continue
        packed = {id(g): g.forms[layer].qkv(g.x, g) for g in groups}  # q [G, R, N, H], k, v [G, R, K, H]
        parts: list[MemberQKV | None] = [None] * len(members)
        for i, (b, x, t, c) in enumerate(zip(blocks, xs, tokens, cached)):
            if c is not None:
                parts[i] = MemberQKV(None, c.k[joint_index], c.v[joint_index])
            elif i in grouped:
                g = grouped[i]
                if g.indices[0] not in runs:
                    j = g.indices.index(i)
                    parts[i] = MemberQKV(*(g.member(t_, j) for t_ in packed[id(g)]))
            else:
                a, e = bounds[i]
                parts[i] = b.qkv(x, t.cond, positions[:, a:e])
        for i, qkv in enumerate(parts):
            if new_cache[i] is not None:
                new_cache[i].k.append(qkv.k)
                new_cache[i].v.append(qkv.v)
        gates = None if read_gates is None else [None if g is None else g[joint_index] for g in read_gates]
        entries: list[MemberQKV] = []
        entry_gates: list[Tensor | None] = []
        owners: list[int | FusedGroup] = []
        for i in range(len(members)):
            if i in runs:
                g = runs[i]
                entries.append(MemberQKV(*(g.to_members(t_) for t_ in packed[id(g)])))
                gate = run_gates.get(id(g))
                entry_gates.append(None if gate is None else gate[:, joint_index].repeat_interleave(g.T))  # [G*T]
                owners.append(g)
            elif i in grouped and grouped[i].indices[0] in runs:
                continue
            else:
                entries.append(parts[i])
                entry_gates.append(None if gates is None else gates[i])
                owners.append(i)
        outs_e, mass = joint_attention(entries, mask, capture=capture, read_gates=None if gates is None else entry_gates)
        if mass is not None:
            attention.append(mass)
        outs: list[Tensor | None] = [None] * len(members)
        group_attn: dict[int, Tensor] = {}
        for owner, o in zip(owners, outs_e):
            if isinstance(owner, FusedGroup):
                group_attn[id(owner)] = owner.from_members(o)  # [G, R, N*H]
            else:
                outs[owner] = o
        xs = [x if (o is None or i in grouped) else b.finish(x, o, t.cond)
              for i, (b, x, o, t) in enumerate(zip(blocks, xs, outs, tokens))]
        for g in groups:
            attn = group_attn.get(id(g))
            if attn is None:
                attn = torch.stack([outs[i] for i in g.indices]).view(g.G, g.B * g.T, -1)
            g.x = g.forms[layer].finish(g.x, attn, g)
        joint_index += 1
    for g in groups:
        for i, h in zip(g.indices, g.hidden()):
            xs[i] = h
    return MixtureResult(hidden=xs, cache=new_cache if record else list(cached), attention=attention)
