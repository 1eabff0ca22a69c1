"""Stream members that share shapes, run as one batched computation per block.

The per-stream path runs each physical stream's block on its own: with G streams a layer
issues G small matmuls per projection.  The fused path groups stream members whose blocks
have the same parameter names, shapes and dtypes and whose tokens and conditioning have the
same shapes, stacks their parameters along a new leading axis G, and runs the block once
under ``torch.func.vmap`` (``functional_call`` over the stacked parameters): one batched
matmul per projection instead of G.

Who owns the parameters: the per-stream modules, unchanged.  The state dict is therefore
identical on both paths (``streams.<m>.``) and a checkpoint loads either way.  The stacked
copies are made per forward when autograd needs them (gradients flow back through
``torch.stack`` into each stream's own parameters) and cached otherwise (inference): the
cache is keyed on each tensor's identity, storage and version counter, so an optimiser step
or ``load_state_dict`` (in-place updates bump the version) invalidates it.

Generic over members: any block parameters (a gate, a bias, an extra norm) are stacked; only
shapes decide who fuses.  Members of different widths do not share shapes and form separate
groups; a group of one runs the per-stream way.

Axis alphabet (moss_core.attention) plus G: members in a fused group.
"""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap
from torch.nn.attention import SDPBackend, sdpa_kernel

# -- conditioning and tokens as flat tensor lists ---------------------------------------------


def flatten(obj: Any) -> tuple[list[Any], Callable[[list[Any]], Any]]:
    """A member's conditioning (Tensor, None, dataclass, tuple/list, dict, or a constant) ->
    (leaves, rebuild) with ``rebuild(leaves)`` giving an object of the same structure."""
    if isinstance(obj, Tensor) or obj is None or not isinstance(obj, (tuple, list, dict)) and not _is_dataclass(obj):
        return [obj], lambda leaves: leaves[0]
    if _is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj)]
        parts = [flatten(getattr(obj, n)) for n in names]
        cls = type(obj)
    elif isinstance(obj, dict):
        names = list(obj)
        parts = [flatten(obj[n]) for n in names]
    else:
        names = list(range(len(obj)))
        parts = [flatten(v) for v in obj]
    sizes = [len(p[0]) for p in parts]
    leaves = [leaf for p in parts for leaf in p[0]]

    def rebuild(flat: list[Any]) -> Any:
        values, i = [], 0
        for (_, sub), n in zip(parts, sizes):
            values.append(sub(flat[i : i + n]))
            i += n
        if _is_dataclass(obj):
            return cls(**dict(zip(names, values)))
        if isinstance(obj, dict):
            return dict(zip(names, values))
        return type(obj)(values)

    return leaves, rebuild


def _is_dataclass(obj: Any) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)


def _leaf_signature(leaf: Any) -> Any:
    if isinstance(leaf, Tensor):
        return ("tensor", tuple(leaf.shape), leaf.dtype, leaf.device)
    if leaf is None:
        return None
    return ("const", repr(leaf))


def batch_leaves(per_member: list[list[Any]]) -> tuple[list[Any], list[int | None]]:
    """Per member, the same-structure leaves -> (one leaf per position, vmap in_dims).

    A leaf every member shares (the same tensor object: GR00T's vl_embs memory) is passed
    once (in_dim None); per-member tensors are stacked to [G, ...] (in_dim 0)."""
    leaves, dims = [], []
    for column in zip(*per_member):
        first = column[0]
        if not isinstance(first, Tensor) or all(c is first for c in column):
            leaves.append(first)
            dims.append(None)
        else:
            leaves.append(torch.stack(column))
            dims.append(0)
    return leaves, dims


# -- grouping ---------------------------------------------------------------------------------
_BLOCK_SIGNATURES: weakref.WeakKeyDictionary[nn.Module, tuple] = weakref.WeakKeyDictionary()


def block_signature(block: nn.Module) -> tuple:
    """(type, parameter and buffer names/shapes/dtypes): blocks with equal signatures stack."""
    sig = _BLOCK_SIGNATURES.get(block)
    if sig is None:
        tensors = list(block.named_parameters()) + list(block.named_buffers())
        sig = (type(block), tuple((n, tuple(t.shape), t.dtype, t.device) for n, t in tensors))
        _BLOCK_SIGNATURES[block] = sig
    return sig


def member_signature(member: nn.Module, x: Tensor, cond: Any) -> tuple:
    """Everything that must agree for two members to run as one batched computation."""
    leaves, _ = flatten(cond)
    return (type(member), tuple(block_signature(b) for b in member.blocks), tuple(x.shape), x.dtype,
            tuple(_leaf_signature(leaf) for leaf in leaves))


def fusable_groups(members: Sequence[nn.Module], xs: Sequence[Tensor | None], conds: Sequence[Any],
                   candidates: Sequence[int]) -> list[list[int]]:
    """Indices (among ``candidates``) that share a ``member_signature``, as groups of two or
    more in mixture order; members with x None (served from a K/V cache) never fuse."""
    by_sig: dict[tuple, list[int]] = {}
    for i in candidates:
        if xs[i] is None:
            continue
        by_sig.setdefault(member_signature(members[i], xs[i], conds[i]), []).append(i)
    return [g for g in by_sig.values() if len(g) > 1]


# -- stacked parameters -----------------------------------------------------------------------
class _Method(nn.Module):
    """Exposes one method of a block as ``forward`` so ``functional_call`` can run it."""

    def __init__(self, block: nn.Module, method: str):
        super().__init__()
        self.block = block
        self.method = method

        self.rebuild_output: Callable[[list[Any]], Any] | None = None

    def forward(self, *args: Any) -> tuple:
        """The method's output as a tuple of leaves (vmap returns tensors, not dataclasses)."""
        leaves, self.rebuild_output = flatten(getattr(self.block, self.method)(*args))
        return tuple(leaves)


_STACK_CACHE: weakref.WeakKeyDictionary[nn.Module, dict] = weakref.WeakKeyDictionary()


def stacked_state(blocks: Sequence[nn.Module]) -> dict[str, Tensor]:
    """{name: [G, ...]} of the blocks' parameters and buffers, in ``blocks`` order.

    With autograd recording (training) they are stacked afresh so gradients reach each
    block's own parameters; otherwise the stack is cached per block group and rebuilt only
    when a tensor was replaced or updated in place (version counter)."""
    names = [n for n, _ in blocks[0].named_parameters()] + [n for n, _ in blocks[0].named_buffers()]
    per_block = [dict(b.named_parameters()) | dict(b.named_buffers()) for b in blocks]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for d in per_block for t in d.values())
    if needs_grad:
        return {n: torch.stack([d[n] for d in per_block]) for n in names}
    key_ids = tuple(id(b) for b in blocks)
    versions = tuple((id(d[n]), d[n].data_ptr(), d[n]._version) for d in per_block for n in names)
    slot = _STACK_CACHE.setdefault(blocks[0], {})
    hit = slot.get(key_ids)
    if hit is not None and hit[0] == versions:
        return hit[1]
    with torch.no_grad():
        stacked = {n: torch.stack([d[n] for d in per_block]) for n in names}
    slot[key_ids] = (versions, stacked)
    return stacked


def run_batched(blocks: Sequence[nn.Module], method: str, args: Sequence[Any], in_dims: Sequence[int | None],
                rebuild_args: Callable[[list[Any]], tuple]) -> Any:
    """One call of ``block.<method>`` for all G blocks at once.

    args: the flat leaves (stacked [G, ...] where in_dims is 0, shared where None);
    rebuild_args(leaves) -> the method's positional arguments.  Returns the method's output
    with a leading G axis on every tensor."""
    wrapper = _Method(blocks[0], method)
    params = {f"block.{n}": t for n, t in stacked_state(blocks).items()}

    def one(p: dict[str, Tensor], *leaves: Any) -> Any:
        return functional_call(wrapper, p, tuple(rebuild_args(list(leaves))), strict=True)

    batched = vmap(one, in_dims=(0, *in_dims), randomness="different")
    if next(iter(params.values())).device.type == "cpu":
        # the CPU flash kernel has no vmap batching rule (it would loop over G); the math
        # kernel is matmuls and a softmax, which batch
        with sdpa_kernel(SDPBackend.MATH):
            leaves = batched(params, *args)
    else:
        leaves = batched(params, *args)
    return wrapper.rebuild_output(list(leaves))
