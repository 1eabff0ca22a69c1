"""The interface every action expert implements (built-in or a user's own).

An action expert is written as a *mixture*: a list of members that run layer by layer in
lockstep.  Every member has the same depth; at layer l all members run a block of the
same kind:

    joint block : each member computes its own q, k, v ([B, T_i, N, H], [B, S_i, K, H]);
                  moss runs ONE attention over their concatenation (moss_core.attention)
                  and hands each member its slice back to finish the block
                  (output projection, residual, norms, MLP).
    local block : runs on its own member only (e.g. GR00T's cross-attention to h_t).

The bare expert is the mixture of its own members (pi0: [VLM prefix, action suffix];
GR00T N1.5: [action]).  MoSS appends one mirrored member per physical stream
(``ActionExpert.mirror``); with no stream appended the computation is the bare expert's.

To write your own expert: subclass ``ActionExpert``, give it ``configs`` (at least
"small"), implement ``observe``, ``members``, ``mirror`` and ``sample_time``, and register
the class under ``[project.entry-points."moss.experts"]``.  docs/plugins.md has a complete
example that the tests run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from moss_core.attention import MemberQKV
from moss_core.flow import FlowConvention


@dataclass
class Observation:
    """What the expert sees of one observation.

    features:      h_t, backbone tokens [B, S, Dh]
    feature_mask:  [B, S] bool, True = real token (prefix padding is False)
    state:         s_t [B, Ds] (already padded/normalised by the processor)
    embodiment_id: [B] long, for category-specific encoders (GR00T); 0 if unused
    """

    features: Tensor
    feature_mask: Tensor
    state: Tensor
    embodiment_id: Tensor

    @property
    def batch_size(self) -> int:
        return self.features.shape[0]


@dataclass
class MemberTokens:
    """A member's tokens for one pass.

    x:     [B, T, D] token embeddings (None for a member served from the K/V cache)
    valid: [B, T] bool (False: padding, or an absent sensor's stream)
    ar:    [T] int block-causal flags (see moss_core.attention); zeros = bidirectional
    cond:  per-member conditioning passed to every block (AdaLN time embedding,
           cross-attention memory, ...)
    """

    x: Tensor | None
    valid: Tensor
    ar: Tensor
    cond: Any = None


class MixtureBlock(nn.Module):
    """One layer of one member.  ``joint`` blocks implement qkv/finish, local ones forward."""

    joint: bool = True

    def qkv(self, x: Tensor, cond: Any, positions: Tensor) -> tuple[MemberQKV, Any]:
        """x [B, T, D], positions [B, T] -> (q, k, v) and a carry handed to finish()."""
        raise NotImplementedError

    def finish(self, x: Tensor, attn: Tensor, carry: Any, cond: Any) -> Tensor:
        """x [B, T, D] (block input), attn [B, T, N*H] -> block output [B, T, D]."""
        raise NotImplementedError

    def forward(self, x: Tensor, cond: Any) -> Tensor:  # local blocks
        raise NotImplementedError


class Member(nn.Module):
    """One member of the mixture: a prefix, the action stream, or a physical stream."""

    blocks: nn.ModuleList
    #: tokens independent of noise and flow time (pi0's VLM prefix): its per-layer K/V are
    #: computed once per observation and reused across denoising steps.
    static: bool = False

    def embed(self, ctx: Any, noisy: Tensor | None, tau: Tensor | None, **extra: Tensor) -> MemberTokens:
        raise NotImplementedError

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden [B, T, D] -> this member's output (velocity, or hidden for a stream head)."""
        raise NotImplementedError


class PhysicalMember(Member):
    """A stream that mirrors the action member.  embed(ctx, noisy_future [B, H, d] (already
    projected to width by the member), tau [B], past=[B, Tp, D] tokens) -> past tokens (no
    noise) followed by H noisy future tokens; readout returns the future tokens' final
    hidden [B, H, D] for the modality's prediction head."""


@dataclass(frozen=True)
class ExpertConfig:
    """Fields every expert config has; experts subclass it with their own."""

    horizon: int = 16  # H, action chunk length
    action_dim: int = 32  # padded action width the expert predicts
    state_dim: int = 64  # padded state width
    cond_dim: int = 2048  # width of h_t
    num_inference_steps: int = 4


class ActionExpert(nn.Module):
    """Base class of all action experts."""

    #: registry name, e.g. "gr00t_n15"
    name: ClassVar[str] = ""
    #: size name -> config instance, at least "small" (CPU-trainable) and ideally "full"
    configs: ClassVar[dict[str, ExpertConfig]] = {}
    #: flow-matching time convention (GR00T: clean at tau=1; pi0: noise at t=1)
    flow: ClassVar[FlowConvention]
    #: index of the action member in members()
    action_index: ClassVar[int] = 0

    def __init__(self, config: ExpertConfig):
        super().__init__()
        self.config = config

    # -- what each expert implements ---------------------------------------------------------
    def observe(self, obs: Observation) -> Any:
        """Once per observation: process h_t (and state) into the context every member sees."""
        raise NotImplementedError

    def members(self) -> list[Member]:
        """The bare expert's members in mixture order (prefix members first)."""
        raise NotImplementedError

    def mirror(self, dim: int) -> PhysicalMember:
        """A freshly initialised member with the action member's architecture (same depth,
        heads, head_dim, block kinds) for a physical signal of ``dim`` channels."""
        raise NotImplementedError

    def sample_time(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> Tensor:
        """Training flow time [B] in this expert's own convention."""
        raise NotImplementedError

    # -- provided ----------------------------------------------------------------------------
    @property
    def width(self) -> int:
        """Token width D of the action member (and of mirrored streams)."""
        raise NotImplementedError

    @classmethod
    def from_size(cls, size: str = "small", **overrides: Any) -> "ActionExpert":
        """A named config with field overrides (nested config dataclasses take dicts)."""
        if size not in cls.configs:
            raise ValueError(f"expert '{cls.name}' has no size '{size}'; sizes: {', '.join(cls.configs)}")
        return cls(apply_overrides(cls.configs[size], overrides, cls.name))

    @classmethod
    def from_checkpoint(cls, path: Any) -> tuple["ActionExpert", Any]:
        """Build from a reference checkpoint (file, shard index or folder) -> (expert, report).
        The config is read from the checkpoint (config file, else tensor shapes)."""
        raise NotImplementedError(f"expert '{cls.name}' has no checkpoint loader")

    def velocity(self, obs: Observation, noisy_actions: Tensor, tau: Tensor) -> Tensor:
        """The bare expert: noisy actions [B, H, A], tau [B] -> velocity [B, H, A]."""
        from moss_core.mixture import run_mixture

        ctx = self.observe(obs)
        members = self.members()
        tokens = [
            m.embed(ctx, noisy_actions if i == self.action_index else None, tau)
            for i, m in enumerate(members)
        ]
        result = run_mixture(members, tokens)
        i = self.action_index
        return members[i].readout(result.hidden[i], tokens[i])


@dataclass
class LayerKV:
    """Cached keys/values of one static member, per layer ([B, S, K, H] each)."""

    k: list[Tensor] = field(default_factory=list)
    v: list[Tensor] = field(default_factory=list)


def apply_overrides(config: Any, overrides: dict[str, Any], what: str) -> Any:
    """dataclasses.replace with validation; a dict for a dataclass-valued field recurses."""
    import dataclasses

    if not overrides:
        return config
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown {what} config field(s) {sorted(unknown)}; fields: {', '.join(sorted(fields))}")
    changes = {}
    for k, v in overrides.items():
        current = getattr(config, k)
        if dataclasses.is_dataclass(current) and isinstance(v, dict):
            v = apply_overrides(current, v, f"{what}.{k}")
        elif isinstance(current, tuple) and isinstance(v, list):
            v = tuple(v)
        changes[k] = v
    return dataclasses.replace(config, **changes)


def config_overrides(config: Any, base: Any) -> dict[str, Any]:
    """The JSON-able fields where ``config`` differs from ``base`` (inverse of apply_overrides)."""
    import dataclasses

    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        a, b = getattr(config, f.name), getattr(base, f.name)
        if a == b:
            continue
        if dataclasses.is_dataclass(a):
            out[f.name] = config_overrides(a, b)
        else:
            out[f.name] = list(a) if isinstance(a, tuple) else a
    return out
