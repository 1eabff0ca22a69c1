"""Stream members that share shapes, run as one computation per block on stacked parameters.

The per-stream path (the paper's, the reference) runs each physical stream's block on its
own: with G streams a layer issues G small matmuls per projection, and at small sizes the
cost is the number of ops, not their arithmetic.  The fused path groups the stream members
whose blocks have the same kinds, parameter shapes and dtypes and whose tokens and
conditioning have the same shapes, keeps the group's tokens stacked as x [G, B*T, D] from
layer to layer, and runs each layer once for the whole group through the block kind's
*stacked form* (``MixtureBlock.stacked_form``): the G blocks' weights stacked to [G, in, out]
(Q/K/V concatenated to one), used directly with ``torch.baddbmm``/``bmm`` -- one kernel for G
linears, a norm over the stacked [G, B*T, D] at once.  The group's queries, keys and values
enter the joint attention as one run of G*T tokens (the members are adjacent in the
mixture), and its output comes back as one slice.  No vmap, no functional_call.

Who owns the parameters: the per-stream modules, unchanged.  The state dict is therefore
identical on both paths (``streams.<m>.``) and a checkpoint loads either way.  The stacks
(``StackedParameters``) are built with ``torch.stack`` on every pass when autograd records
(training: gradients flow back into each stream's own parameters) and cached otherwise
(inference): the cache is keyed on every source tensor's identity, storage and version
counter, checked once per pass, so an optimiser step, ``load_state_dict``, ``.to()`` or any
in-place update rebuilds it.  Under ``torch.compile`` the stacks are built inside the graph.

Generic over members: only shapes decide who fuses; members of different widths
(``stream_width``) form separate groups, a group of one runs per member, and a block kind
without a stacked form (a user's own expert) runs per member on the fused path too.  A block
kind opts in by returning a ``StackedForm`` from ``stacked_form``; its contract is below.

Axis alphabet (moss_core.attention) plus G: members in a fused group, R = B*T rows.
"""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

# -- stacked parameters -----------------------------------------------------------------------


class StackedParameters:
    """[G, ...] stacks of G blocks' tensors, built by name from a per-block function.

    ``begin_pass`` (once per mixture pass) checks whether the blocks' tensors changed since
    the cached stacks were built (identity, storage, version counter) and whether autograd
    needs fresh stacks; ``get`` then returns a cached stack (inference) or a fresh
    ``torch.stack`` that gradients flow through (training, compiled graphs).  The blocks are
    held weakly: the cache never keeps a model alive."""

    def __init__(self, blocks: Sequence[nn.Module]):
        self._refs = [weakref.ref(b) for b in blocks]
        # where each block keeps its tensors (a module's _parameters / _buffers dict and the
        # name): read on every pass, so a replaced tensor is seen, without walking the modules
        self._slots = [(d, n) for b in blocks for m in b.modules() for d in (m._parameters, m._buffers) for n in d]
        self._cache: dict[str, Tensor] = {}
        self._signature: tuple | None = None
        self._fresh = True

    @property
    def blocks(self) -> list[nn.Module]:
        return [r() for r in self._refs]

    def begin_pass(self) -> None:
        tensors = [t for t in (d[n] for d, n in self._slots) if t is not None]
        if torch.compiler.is_compiling():
            self._fresh = True
            return
        self._fresh = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
        signature = tuple((id(t), t.data_ptr(), t._version) for t in tensors)
        if signature != self._signature:
            self._cache.clear()
            self._signature = signature

    def get(self, name: str, build: Callable[[nn.Module], Tensor]) -> Tensor:
        """stack([build(block) for each block]) -> [G, ...]; cached under ``name`` at inference."""
        if self._fresh:
            return torch.stack([build(b) for b in self.blocks])
        hit = self._cache.get(name)
        if hit is None:
            with torch.no_grad():
                hit = torch.stack([build(b) for b in self.blocks])
            self._cache[name] = hit
        return hit

    def weight(self, name: str, build: Callable[[nn.Module], Tensor]) -> Tensor:
        """A linear weight in ``nn.Linear`` layout [out, in] per block -> [G, in, out], contiguous
        (the layout ``torch.baddbmm(bias, x, W)`` reads fastest)."""
        return self.get(name, lambda b: build(b).t().contiguous())

    def bias(self, name: str, build: Callable[[nn.Module], Tensor]) -> Tensor:
        """A bias [out] per block -> [G, 1, out] (broadcast over the rows of ``baddbmm``)."""
        return self.get(name, lambda b: build(b)[None])


def stacked_linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """G linears in one kernel: x [G, R, in], weight [G, in, out], bias [G, 1, out] -> [G, R, out]."""
    return torch.bmm(x, weight) if bias is None else torch.baddbmm(bias, x, weight)


# -- the contract of a block kind's stacked form ----------------------------------------------


class StackedForm:
    """G blocks of one kind with equal shapes, as one computation on [G, ...] stacked
    parameters (``self.params``).  Tokens are x [G, R, D] (R = B*T rows: member j's tokens
    [B, T, D] flattened); ``group`` is the running ``FusedGroup`` (its ``conds``, ``B``, ``T``,
    ``positions`` [G, B, T] and a per-pass ``memo`` shared by the group's layers).

    A local block implements ``forward``; a joint block ``qkv`` and ``finish`` and sets
    ``n_heads``, ``kv_heads`` and ``head_dim``.  Each must equal its blocks' own methods run
    member by member, up to float rounding (tests/test_fused_streams.py holds the built-in ones
    to < 1e-5)."""

    n_heads: int = 0
    kv_heads: int = 0
    head_dim: int = 0

    def __init__(self, blocks: Sequence[nn.Module]):
        self.params = StackedParameters(blocks)

    @property
    def block(self) -> nn.Module:
        """The group's first block: its configuration (dropout, eps, training) is every block's."""
        return self.params.blocks[0]

    def forward(self, x: Tensor, group: FusedGroup) -> Tensor:
        """A local block: x [G, R, D] -> [G, R, D]."""
        raise NotImplementedError

    def qkv(self, x: Tensor, group: FusedGroup) -> tuple[Tensor, Tensor, Tensor]:
        """A joint block, first half: x [G, R, D] -> q [G, R, N, H], k, v [G, R, K, H]."""
        raise NotImplementedError

    def finish(self, x: Tensor, attn: Tensor, group: FusedGroup) -> Tensor:
        """A joint block, second half: x [G, R, D] (block input), attn [G, R, N*H] -> [G, R, D]."""
        raise NotImplementedError


_FORMS: weakref.WeakKeyDictionary[nn.Module, dict[tuple[int, ...], StackedForm | None]] = weakref.WeakKeyDictionary()


def stacked_form(blocks: Sequence[nn.Module]) -> StackedForm | None:
    """The (cached) stacked form of these blocks, in this order, or None when their kind has none."""
    slot = _FORMS.setdefault(blocks[0], {})
    key = tuple(id(b) for b in blocks)
    if key not in slot:
        make = getattr(type(blocks[0]), "stacked_form", None)
        slot[key] = make(blocks) if make is not None else None
    return slot[key]


# -- grouping ---------------------------------------------------------------------------------


def flatten(obj: Any) -> list[Any]:
    """A member's conditioning (Tensor, None, dataclass, tuple/list, dict, or a constant) -> its leaves."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [leaf for f in dataclasses.fields(obj) for leaf in flatten(getattr(obj, f.name))]
    if isinstance(obj, dict):
        return [leaf for v in obj.values() for leaf in flatten(v)]
    if isinstance(obj, (tuple, list)):
        return [leaf for v in obj for leaf in flatten(v)]
    return [obj]


def _leaf_signature(leaf: Any) -> Any:
    if isinstance(leaf, Tensor):
        return ("tensor", tuple(leaf.shape), leaf.dtype, leaf.device)
    if leaf is None:
        return None
    return ("const", repr(leaf))


_BLOCK_SIGNATURES: weakref.WeakKeyDictionary[nn.Module, tuple] = weakref.WeakKeyDictionary()


def block_signature(block: nn.Module) -> tuple:
    """(type, parameter and buffer names/shapes/dtypes): blocks with equal signatures stack."""
    sig = _BLOCK_SIGNATURES.get(block)
    if sig is None:
        tensors = list(block.named_parameters()) + list(block.named_buffers())
        sig = (type(block), tuple((n, tuple(t.shape), t.dtype, t.device) for n, t in tensors))
        _BLOCK_SIGNATURES[block] = sig
    return sig


def member_signature(member: nn.Module, x: Tensor, cond: Any, gated: bool) -> tuple:
    """Everything that must agree for two members to run as one computation."""
    return (type(member), tuple(block_signature(b) for b in member.blocks), tuple(x.shape), x.dtype,
            tuple(_leaf_signature(leaf) for leaf in flatten(cond)), gated)


def fusable_groups(members: Sequence[nn.Module], xs: Sequence[Tensor | None], conds: Sequence[Any],
                   candidates: Sequence[int], gated: Sequence[bool] | None = None) -> list[list[int]]:
    """Indices (among ``candidates``) that share a ``member_signature``, as groups of two or
    more in mixture order; members with x None (served from a K/V cache) or ``static`` never
    fuse.  gated: per member, whether it carries a read gate (gated and ungated never mix)."""
    by_sig: dict[tuple, list[int]] = {}
    for i in candidates:
        if xs[i] is None or getattr(members[i], "static", False):
            continue
        g = bool(gated[i]) if gated is not None else False
        by_sig.setdefault(member_signature(members[i], xs[i], conds[i], g), []).append(i)
    return [g for g in by_sig.values() if len(g) > 1]


# -- a group running through the layers -------------------------------------------------------


class FusedGroup:
    """Members of equal shapes running through the layers as one computation.

    x [G, B*T, D] is kept stacked from layer to layer; ``forms[l]`` is layer l's stacked
    form.  ``memo`` holds what a pass computes once for all layers (e.g. the stacked time
    embedding, RoPE angles), filled by the forms."""

    def __init__(self, indices: list[int], members: Sequence[nn.Module], xs: Sequence[Tensor],
                 conds: Sequence[Any], positions: Tensor, bounds: Sequence[tuple[int, int]], forms: list[StackedForm]):
        self.indices = indices
        self.forms = forms
        first = xs[indices[0]]
        self.B, self.T, self.D = first.shape
        self.x = torch.stack([xs[i] for i in indices]).view(len(indices), self.B * self.T, self.D)  # [G, R, D]
        self.conds = [conds[i] for i in indices]
        self.positions = torch.stack([positions[:, bounds[i][0]:bounds[i][1]] for i in indices])  # [G, B, T]
        self.memo: dict[str, Any] = {}
        self.contiguous = indices == list(range(indices[0], indices[0] + len(indices)))
        for f in forms:
            f.params.begin_pass()

    @property
    def G(self) -> int:
        return len(self.indices)

    def to_members(self, t: Tensor) -> Tensor:
        """[G, B*T, ...] -> [B, G*T, ...]: the group's tokens as one run in the joint sequence."""
        G, B, T = self.G, self.B, self.T
        if B == 1:
            return t.view(1, G * T, *t.shape[2:])
        return t.view(G, B, T, *t.shape[2:]).transpose(0, 1).reshape(B, G * T, *t.shape[2:])

    def from_members(self, t: Tensor) -> Tensor:
        """[B, G*T, ...] -> [G, B*T, ...] (inverse of ``to_members``)."""
        G, B, T = self.G, self.B, self.T
        if B == 1:
            return t.reshape(G, T, *t.shape[2:])
        return t.reshape(B, G, T, *t.shape[2:]).transpose(0, 1).reshape(G, B * T, *t.shape[2:])

    def member(self, t: Tensor, j: int) -> Tensor:
        """[G, B*T, ...] -> member j's [B, T, ...]."""
        return t[j].view(self.B, self.T, *t.shape[2:])

    def hidden(self) -> list[Tensor]:
        """Each member's final hidden [B, T, D]."""
        return [self.member(self.x, j) for j in range(self.G)]
