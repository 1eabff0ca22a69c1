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

Members: the action member is an ``ActionMember`` (it accepts the single-stream
baseline's ``extra`` tokens), a mirrored stream a ``PhysicalMember`` (its ``embed`` is a
template: the expert writes only ``embed_future``, ``condition`` and ``read_future``).
Sampling is one Euler loop for every expert (``FlowConvention.integrate``).

To write your own expert: subclass ``ActionExpert``, give it ``configs`` (at least
"small"), implement ``observe``, ``members``, ``mirror`` and ``sample_time``, and register
the class under ``[project.entry-points."moss.experts"]``.  docs/plugins.md ("An action
expert") has a complete example that the tests run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from moss_core.flow import FlowConvention
from moss_core.mixture import LayerKV, MemberTokens, MixtureBlock, MixtureResult, run_mixture

__all__ = [  # MemberTokens, MixtureBlock and LayerKV are the engine's (moss_core.mixture), re-exported here
    "ActionExpert", "ActionMember", "ExpertConfig", "LayerKV", "Member", "MemberTokens", "MixtureBlock",
    "MixtureResult", "Observation", "PhysicalMember", "apply_overrides", "config_overrides",
]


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


class Member(nn.Module):
    """One member of the mixture: a prefix, the action stream, or a physical stream.

    blocks: one ``MixtureBlock`` per layer (the same depth and block kinds as every other
    member)."""

    blocks: nn.ModuleList
    #: tokens independent of noise and flow time (pi0's VLM prefix): its per-layer K/V are
    #: computed once per observation and reused across denoising steps.
    static: bool = False

    def embed(self, ctx: Any, noisy: Tensor | None, tau: Tensor | None) -> MemberTokens:
        """ctx from ``ActionExpert.observe`` -> this member's tokens (a prefix member gets
        noisy = tau = None)."""
        raise NotImplementedError

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden [B, T, D] -> this member's output (velocity, or hidden for a stream head)."""
        raise NotImplementedError


class ActionMember(Member):
    """The action stream V_psi.  Besides the noisy chunk it must accept ``extra`` tokens: the
    single-stream baseline (``variant = "single_stream"``, TA-VLA style) encodes every
    modality's past window into tokens that join the action member's own sequence."""

    def embed(self, ctx: Any, noisy: Tensor | None, tau: Tensor | None, extra: Tensor | None = None,
              extra_valid: Tensor | None = None) -> MemberTokens:
        """noisy actions A^tau [B, H, A], tau [B] -> this member's tokens.

        extra       [B, Te, D] or None: tokens placed inside the member's sequence (where is
                    the expert's choice: GR00T puts them before the action tokens, pi0 in the
                    state token's block); they must see and be seen by the action tokens.
        extra_valid [B, Te] bool or None (= all valid): False masks an extra token out of the
                    attention (a padded step or a dead sensor).
        """
        raise NotImplementedError


class PhysicalMember(Member):
    """A stream V_phi that mirrors the action member, for a signal of ``dim`` channels.

    The template ``embed`` owns what every expert shares: validation, the token order (past
    window first, then the noisy future window), validity and the readout length.  An expert
    implements only what differs:

        embed_future(ctx, noisy, tau) -> [B, H, D]   the noisy future m^tau_{t+1:t+H} as tokens
        condition(ctx, tau, batch_size, num_future)  the member's per-block conditioning
                                                      (tau is None on a past-only pass)
        read_future(x, tokens) -> [B, H, D]          final hidden of the future tokens -> what
                                                      the modality's prediction head reads

    Masking a sensor that is absent or failed is the model's job (``PhysicalStream.embed``
    ands the validity of the tokens returned here).
    """

    dim: int  # d, channels of the signal
    horizon: int  # longest future window H the member embeds
    width: int  # D, token width (= the action member's)

    def embed(self, ctx: Any, noisy: Tensor | None, tau: Tensor | None, past: Tensor | None = None) -> MemberTokens:
        """noisy future m^tau [B, H, d] or None, tau [B] (needed with a future), past tokens
        [B, Tp, D] or None (already encoded, no noise) -> tokens [B, Tp + H, D].

        noisy=None (the no-future-prediction ablation) gives the past tokens alone."""
        name = type(self).__name__
        if noisy is None and past is None:
            raise ValueError(f"{name} needs past tokens [B, Tp, D], a noisy future window [B, H, d], or both")
        if past is not None and (past.dim() != 3 or past.shape[-1] != self.width):
            raise ValueError(f"{name} past tokens must be [B, Tp, D={self.width}], got {list(past.shape)}")
        parts: list[Tensor] = [] if past is None else [past]
        num_future = 0
        if noisy is not None:
            if tau is None:
                raise ValueError(f"{name}: a noisy future window needs its flow time tau [B]")
            if noisy.dim() != 3 or noisy.shape[-1] != self.dim:
                raise ValueError(f"{name} built for {self.dim} channels got a future window of shape {list(noisy.shape)}")
            num_future = noisy.shape[1]
            if num_future > self.horizon:
                raise ValueError(f"{name}: future window of {num_future} steps exceeds the stream's horizon {self.horizon}")
            if past is not None and past.shape[0] != noisy.shape[0]:
                raise ValueError(f"{name}: past tokens have batch {past.shape[0]}, the future window {noisy.shape[0]}")
            parts.append(self.embed_future(ctx, noisy, tau))
        batch_size = parts[0].shape[0]
        dtype = parts[-1].dtype
        x = torch.cat([p.to(dtype) for p in parts], dim=1)
        T = x.shape[1]
        return MemberTokens(
            x=x,
            valid=torch.ones(batch_size, T, dtype=torch.bool, device=x.device),
            ar=torch.zeros(T, dtype=torch.long, device=x.device),
            cond=self.condition(ctx, tau, batch_size, num_future),
            readout_len=num_future,
        )

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden [B, Tp + H, D] -> the future tokens' output [B, H, D]."""
        if tokens.readout_len == 0:
            raise ValueError(f"this {type(self).__name__} pass had no future tokens to read out (embedded with noisy=None)")
        return self.read_future(x[:, -tokens.readout_len:], tokens)

    # -- what each expert implements ------------------------------------------------------------
    def embed_future(self, ctx: Any, noisy: Tensor, tau: Tensor) -> Tensor:
        """noisy future [B, H, d], tau [B] -> future tokens [B, H, D]."""
        raise NotImplementedError

    def condition(self, ctx: Any, tau: Tensor | None, batch_size: int, num_future: int) -> Any:
        """The ``MemberTokens.cond`` every block of this member receives (None if unused)."""
        return None

    def read_future(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden of the future tokens [B, H, D] -> [B, H, D] for the prediction head."""
        raise NotImplementedError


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

    def sampling_context(self, ctx: Any) -> Any:
        """The context of one sampling call's denoising steps, from ``observe``'s: an expert may
        attach caches of what every step recomputes identically (GR00T N1.5: the cross blocks'
        K/V of h_t, ``gr00t_n15.blocks.MemoryKV``).  Called once per sampling call (``ActionExpert.sample``,
        ``MossModel.sample`` unless ``cache_static=False``), never in training.  Default: ctx
        unchanged."""
        return ctx

    def mirror(self, dim: int, width: int | None = None) -> PhysicalMember:
        """A freshly initialised member with the action member's architecture (same depth,
        heads, head_dim, block kinds) for a physical signal of ``dim`` channels.

        width: the stream's residual width D (None: the action member's), for lean streams
        (``MossConfig.stream_width``): Q/K/V project from it up to heads x head_dim and the
        output projection back down; norms and MLPs narrow with it.  An expert that cannot
        narrow may keep the one-argument ``mirror(dim)``: moss then refuses stream_width."""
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

    def action_velocity(self, ctx: Any, noisy_actions: Tensor, tau: Tensor,
                        cache: list[LayerKV | None] | None = None) -> tuple[Tensor, MixtureResult]:
        """The bare expert's velocity field on an observed context: noisy actions [B, H, A],
        tau [B] -> (velocity [B, H, A], the mixture result with its K/V cache)."""
        members = self.members()
        i = self.action_index
        tokens = [m.embed(ctx, noisy_actions, tau) if j == i else m.embed(ctx, None, None) for j, m in enumerate(members)]
        result = run_mixture(members, tokens, cache=cache)
        return members[i].readout(result.hidden[i], tokens[i]), result

    def velocity(self, obs: Observation, noisy_actions: Tensor, tau: Tensor) -> Tensor:
        """The bare expert: noisy actions [B, H, A], tau [B] -> velocity [B, H, A]."""
        return self.action_velocity(self.observe(obs), noisy_actions, tau)[0]

    @torch.no_grad()
    def sample(self, obs: Observation, noise: Tensor | None = None, num_steps: int | None = None,
               generator: torch.Generator | None = None) -> Tensor:
        """The bare expert's sampler: ``num_inference_steps`` Euler steps from noise [B, H, A]
        (drawn from ``generator`` when None) to actions [B, H, A], in the expert's own time
        convention (``FlowConvention.integrate``); static members' K/V and the expert's
        ``sampling_context`` caches are computed on the first step and reused."""
        cfg = self.config
        if noise is None:
            noise = torch.randn(obs.batch_size, cfg.horizon, cfg.action_dim, generator=generator,
                                device=obs.features.device, dtype=torch.float32)
        ctx = self.sampling_context(self.observe(obs))
        cache: list[LayerKV | None] | None = None

        def velocity(tau_k: float, x: dict[str, Tensor]) -> dict[str, Tensor]:
            nonlocal cache
            a = x["action"]
            tau = torch.full((a.shape[0],), tau_k, dtype=a.dtype, device=a.device)
            v, result = self.action_velocity(ctx, a, tau, cache)
            cache = result.cache
            return {"action": v}

        return self.flow.integrate(velocity, {"action": noise}, num_steps or cfg.num_inference_steps)["action"]


def apply_overrides(config: Any, overrides: dict[str, Any], what: str) -> Any:
    """dataclasses.replace with validation; a dict for a dataclass-valued field recurses."""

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
