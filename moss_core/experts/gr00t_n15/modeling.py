"""GR00T N1.5's flow-matching action head (FlowmatchingActionHead) as a moss action expert.

Axis alphabet (moss_core.attention): B batch, T tokens, S vision-language tokens, E
embodiments, H action horizon (here H is the horizon, not a head dim), A action width,
D DiT width (= input_embedding_dim = heads * head_dim), Dc width of h_t (cond_dim).

What the head computes, in GR00T's own time convention (clean at tau = 1):

    vl_embs  = vl_self_attention(vlln(h_t))                          once per observation
    s_emb    = state_encoder(s_t; e)                    [B, 1, D]    CategorySpecificMLP
    a_emb    = action_encoder(A^tau, t_disc; e) + P[:H]  [B, H, D]    W3 swish(W2 [W1 A^tau, sin(t_disc)])
    sa_embs  = [s_emb, future_tokens, a_emb]            [B, 1 + 32 + H, D]
    out      = DiT(sa_embs, h = vl_embs, temb = TimestepEncoder(t_disc))
    v_psi    = action_decoder(out; e)[:, -H:]            [B, H, A]

with t_disc = floor(tau * 1000).  Training: s ~ Beta(1.5, 1), tau = (0.999 - s) / 0.999,
A^tau = tau A + (1 - tau) eps, target A - eps.  Sampling: 4 Euler steps at tau_k = k / 4.

Parameter names equal the released checkpoint's keys with ``action_head.`` removed
(``conversion`` reads and writes them).  In moss the DiT is the action member of a
mixture: its even (cross-attention) blocks are local, its odd (self-attention) blocks are
joint, so mirrored physical streams (``mirror``) attend jointly with the action tokens there.

Differences from Isaac-GR00T, all off or equal by default for a released checkpoint:
  * ``mask_vl_padding`` (default True): padded h_t tokens (feature_mask False) are masked as
    keys in vl_self_attention and in the cross-attention blocks.  GR00T N1.5 ignores
    backbone_attention_mask there; with no padding both agree, set False to copy GR00T
    exactly on padded batches.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moss_core.experts.base import ActionExpert, ActionMember, Member, MemberTokens, Observation, PhysicalMember
from moss_core.experts.gr00t_n15 import conversion
from moss_core.experts.gr00t_n15.blocks import DiT, DiTCond, MemoryKV, SelfAttentionTransformer
from moss_core.experts.gr00t_n15.config import GR00TConfig
from moss_core.flow import CLEAN_AT_ONE, flow_loss, sample_beta


# -- encoders -----------------------------------------------------------------------------------
class CategorySpecificLinear(nn.Module):
    """y = x W[e] + b[e] with one weight per embodiment e.  W [E, in, out], b [E, out]."""

    def __init__(self, num_categories: int, in_dim: int, out_dim: int):
        super().__init__()
        self.W = nn.Parameter(0.02 * torch.randn(num_categories, in_dim, out_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, out_dim))

    def forward(self, x: Tensor, ids: Tensor) -> Tensor:
        """x [B, T, in], ids [B] -> [B, T, out]"""
        return torch.bmm(x, self.W[ids]) + self.b[ids][:, None]


class CategorySpecificMLP(nn.Module):
    """layer2(relu(layer1(x; e)); e)."""

    def __init__(self, num_categories: int, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, in_dim, hidden_dim)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, out_dim)

    def forward(self, x: Tensor, ids: Tensor) -> Tensor:
        return self.layer2(F.relu(self.layer1(x, ids)), ids)


def sinusoidal_encoding(t: Tensor, dim: int) -> Tensor:
    """GR00T's SinusoidalPositionalEncoding of the discretised time.  t [B, T] -> [B, T, dim]
    = [sin(t w_j), cos(t w_j)], w_j = 10000^(-j / (dim/2))."""
    half = dim // 2
    freqs = torch.exp(-torch.arange(half, dtype=torch.float32, device=t.device) * (torch.log(torch.tensor(10000.0)) / half))
    angles = t.float()[..., None] * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class MultiEmbodimentActionEncoder(nn.Module):
    """a_emb = W3(swish(W2([W1(A^tau), sin(t_disc)]))), every W category-specific."""

    def __init__(self, action_dim: int, width: int, num_embodiments: int):
        super().__init__()
        self.width = width
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, width)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * width, width)
        self.W3 = CategorySpecificLinear(num_embodiments, width, width)

    def forward(self, actions: Tensor, t_disc: Tensor, ids: Tensor) -> Tensor:
        """actions [B, H, A], t_disc [B] long, ids [B] -> [B, H, D]"""
        a = self.W1(actions, ids)
        tau_emb = sinusoidal_encoding(t_disc[:, None].expand(-1, actions.shape[1]), self.width).to(a.dtype)
        return self.W3(F.silu(self.W2(torch.cat([a, tau_emb], dim=-1), ids)), ids)


class FutureEncoder(nn.Module):
    """The physical stream's MultiEmbodimentActionEncoder, not category-specific (GR00T's
    plain ActionEncoder): m^tau [B, H, d] -> W3(swish(W2([W1 m^tau, sin(t_disc)]))) [B, H, D]."""

    def __init__(self, dim: int, width: int):
        super().__init__()
        self.width = width
        self.W1 = nn.Linear(dim, width)
        self.W2 = nn.Linear(2 * width, width)
        self.W3 = nn.Linear(width, width)

    def forward(self, x: Tensor, t_disc: Tensor) -> Tensor:
        a = self.W1(x)
        tau_emb = sinusoidal_encoding(t_disc[:, None].expand(-1, x.shape[1]), self.width).to(a.dtype)
        return self.W3(F.silu(self.W2(torch.cat([a, tau_emb], dim=-1))))


# -- context and members ------------------------------------------------------------------------
@dataclass
class GR00TContext:
    """observe() output, shared by every member and every denoising step.

    vl_embs [B, S, Dc], vl_mask [B, S] bool (None: no masking), state_features [B, 1, D],
    embodiment_id [B] long.  memory_kv: the cross blocks' K/V of vl_embs kept across the
    denoising steps of one sample() call (``GR00T_N15.sampling_context``); None from observe().
    """

    vl_embs: Tensor
    vl_mask: Tensor | None
    state_features: Tensor
    embodiment_id: Tensor
    memory_kv: MemoryKV | None = None


def discretise(tau: Tensor, buckets: int) -> Tensor:
    """t_disc = floor(tau * buckets) as GR00T computes it ((tau * 1000).long())."""
    return (tau * buckets).long()


class GR00TActionMember(ActionMember):
    """The action stream V_psi: the DiT with its state/action encoders, future tokens,
    position embedding and action decoder.  It owns these modules; the expert registers it
    as ``action`` and keeps the released checkpoint's key layout (``model.*``,
    ``state_encoder.*``, ... without the ``action.`` prefix, see ``GR00T_N15``)."""

    def __init__(self, config: GR00TConfig):
        super().__init__()
        c = self.config = config
        D = c.width
        self.model = DiT(c.num_heads, c.head_dim, c.num_layers, c.cond_dim, c.hidden_size, c.dropout)
        self.state_encoder = CategorySpecificMLP(c.num_embodiments, c.state_dim, c.hidden_size, D)
        self.action_encoder = MultiEmbodimentActionEncoder(c.action_dim, D, c.num_embodiments)
        self.action_decoder = CategorySpecificMLP(c.num_embodiments, c.hidden_size, c.hidden_size, c.action_dim)
        self.future_tokens = nn.Embedding(c.num_future_tokens, D)
        nn.init.normal_(self.future_tokens.weight, std=0.02)
        self.position_embedding: nn.Embedding | None = None  # init_position_embedding()

    def init_position_embedding(self) -> None:
        """P [max_seq_len, D] (when add_pos_embed).  A separate step so the expert draws it
        after its vl modules: the seeded initialisation order of the released head."""
        c = self.config
        if c.add_pos_embed:
            self.position_embedding = nn.Embedding(c.max_seq_len, c.width)
            nn.init.normal_(self.position_embedding.weight, std=0.02)

    @property
    def blocks(self) -> nn.ModuleList:  # type: ignore[override]
        return self.model.transformer_blocks

    def embed(self, ctx: GR00TContext, noisy: Tensor | None, tau: Tensor | None, extra: Tensor | None = None,
              extra_valid: Tensor | None = None) -> MemberTokens:
        """noisy actions A^tau [B, H, A], tau [B] -> sa_embs [B, 1 + F (+ Te) + H, D].

        extra [B, Te, D]: tokens inserted between the future tokens and the action tokens
        (single-stream TA-VLA baseline: physical tokens inside the expert); extra_valid [B, Te]
        masks padded / dead-sensor ones out of the self-attention."""
        cfg = self.config
        if noisy is None or tau is None:
            raise ValueError("gr00t_n15 action member needs noisy actions [B, H, A] and tau [B]")
        if noisy.shape[-1] != cfg.action_dim:
            raise ValueError(f"gr00t_n15: noisy actions have width {noisy.shape[-1]}, expert action_dim is {cfg.action_dim}")
        B, H = noisy.shape[:2]
        t_disc = discretise(tau.expand(B) if tau.dim() == 0 else tau, cfg.num_timestep_buckets)
        a_emb = self.action_encoder(noisy, t_disc, ctx.embodiment_id)
        if self.position_embedding is not None:
            a_emb = a_emb + self.position_embedding.weight[:H][None]
        future = self.future_tokens.weight[None].expand(B, -1, -1)
        parts = [ctx.state_features, future] + ([extra] if extra is not None else []) + [a_emb]
        x = torch.cat(parts, dim=1)
        cond = DiTCond(self.model.timestep_encoder(t_disc), ctx.vl_embs, ctx.vl_mask, ctx.embodiment_id, ctx.memory_kv)
        T = x.shape[1]
        valid = torch.ones(B, T, dtype=torch.bool, device=x.device)
        if extra is not None and extra_valid is not None:
            k = 1 + future.shape[1]
            valid[:, k:k + extra.shape[1]] = extra_valid.bool()
        return MemberTokens(x=x, valid=valid, ar=torch.zeros(T, dtype=torch.long, device=x.device), cond=cond,
                            readout_len=H)

    def readout(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """Final hidden [B, T, D] -> velocity v_psi [B, H, A] of the last H tokens."""
        c: DiTCond = tokens.cond
        out = self.model.output(x[:, -tokens.readout_len:], c.temb)  # per token, so slicing first is exact
        return self.action_decoder(out, c.embodiment_id)


class GR00TPhysicalMember(PhysicalMember):
    """A physical stream V_phi mirroring the DiT: same depth, heads, head_dim and block kinds,
    its own timestep encoder, AdaLN blocks, cross-attention to the same vl_embs (own
    weights) and joint self-attention blocks; randomly initialised.  ``width`` (default the
    DiT's) narrows its residual width and MLPs; the attention keeps heads x head_dim and the
    cross-attention keys keep h_t's width cond_dim.  The token bookkeeping is
    ``PhysicalMember.embed``; this class embeds the future and conditions the blocks."""

    #: tau at which a sample is clean (GR00T: 1), the AdaLN time of a past-only pass
    flow_clean_time = CLEAN_AT_ONE.clean_time

    def __init__(self, config: GR00TConfig, dim: int, width: int | None = None):
        super().__init__()
        D = config.width if width is None else width
        if D < 2 or D % 2:
            raise ValueError(f"gr00t_n15: stream width {D} must be an even number >= 2 (its sin-cos time "
                             f"embedding splits it in halves)")
        self.config, self.dim, self.horizon, self.width = config, dim, config.horizon, D
        self.model = DiT(config.num_heads, config.head_dim, config.num_layers, config.cond_dim, None, config.dropout,
                         width=D)
        self.future_encoder = FutureEncoder(dim, D)
        self.position_embedding = nn.Embedding(config.horizon, D)
        nn.init.normal_(self.position_embedding.weight, std=0.02)

    @property
    def blocks(self) -> nn.ModuleList:  # type: ignore[override]
        return self.model.transformer_blocks

    def _t_disc(self, tau: Tensor, batch_size: int) -> Tensor:
        return discretise(tau.expand(batch_size) if tau.dim() == 0 else tau, self.config.num_timestep_buckets)

    def embed_future(self, ctx: GR00TContext, noisy: Tensor, tau: Tensor) -> Tensor:
        """m^tau [B, H, d], tau [B] -> future_encoder(m^tau, t_disc) + P[:H]  [B, H, D]."""
        H = noisy.shape[1]
        return self.future_encoder(noisy, self._t_disc(tau, noisy.shape[0])) + self.position_embedding.weight[:H][None]

    def condition(self, ctx: GR00TContext, tau: Tensor | None, batch_size: int, num_future: int) -> DiTCond:
        """AdaLN time embedding of tau (the clean time tau = 1 on a past-only pass without tau)
        and the cross-attention memory vl_embs."""
        if tau is None:
            tau = torch.full((batch_size,), self.flow_clean_time, device=ctx.vl_embs.device)
        temb = self.model.timestep_encoder(self._t_disc(tau, batch_size))
        return DiTCond(temb, ctx.vl_embs, ctx.vl_mask, ctx.embodiment_id, ctx.memory_kv)

    def read_future(self, x: Tensor, tokens: MemberTokens) -> Tensor:
        """The future tokens' final hidden [B, H, D] -> after the output AdaLN [B, H, D]."""
        return self.model.output(x, tokens.cond.temb)


# -- the expert ---------------------------------------------------------------------------------
ACTION_PREFIX = "action."  # the action member's key prefix, absent from the checkpoint layout


#: the released head's module order (its state-dict and initialisation order)
CHECKPOINT_ORDER = ("model", "state_encoder", "action_encoder", "action_decoder", "future_tokens", "vlln",
                    "vl_self_attention", "position_embedding")


def _drop_action_prefix(module: nn.Module, state_dict: dict, prefix: str, local_metadata: Any) -> None:
    """state_dict post-hook: ``<prefix>action.model.x`` -> ``<prefix>model.x``, in the released
    checkpoint's key order.  This expert's keys are the last ones in ``state_dict`` here."""
    ours = [k for k in state_dict if k.startswith(prefix)]
    entries = [(k[len(prefix):].removeprefix(ACTION_PREFIX), state_dict.pop(k)) for k in ours]
    rank = {name: i for i, name in enumerate(CHECKPOINT_ORDER)}
    entries.sort(key=lambda e: rank.get(e[0].split(".")[0], len(rank)))  # stable: keeps order inside a module
    for name, value in entries:
        state_dict[prefix + name] = value


def _add_action_prefix(module: nn.Module, state_dict: dict, prefix: str, *args: Any) -> None:
    """load_state_dict pre-hook: the checkpoint layout's ``<prefix>model.x`` -> ``<prefix>action.model.x``."""
    owned = tuple(prefix + name + "." for name in module.action._modules)
    for key in [k for k in state_dict if k.startswith(owned)]:
        state_dict[prefix + ACTION_PREFIX + key[len(prefix):]] = state_dict.pop(key)


class GR00T_N15(ActionExpert):
    """GR00T N1.5 flow-matching DiT head.  configs: "small" (CPU tests) and "full" (released).

    Members: [action] (``GR00TActionMember``, registered as ``self.action``).  The state dict
    keeps the released checkpoint's layout: the action member's keys appear without their
    ``action.`` prefix (a pair of state-dict hooks), beside ``vlln`` and ``vl_self_attention``."""

    name: ClassVar[str] = "gr00t_n15"
    flow = CLEAN_AT_ONE
    configs: ClassVar[dict[str, GR00TConfig]] = {
        # The released GR00T-N1.5-3B action head.
        "full": GR00TConfig(),
        # Same structure, CPU-trainable: 4 DiT layers of 4 heads x 32 (D = 128), one vl
        # self-attention layer over 64-d h_t, 2 embodiments, padded 32-d actions / 64-d state.
        "small": GR00TConfig(
            cond_dim=64, hidden_size=128, num_layers=4, num_heads=4, head_dim=32, vl_layers=1, vl_heads=2,
            vl_head_dim=32, num_embodiments=2, max_seq_len=64, dropout=0.0,
            num_future_tokens=8,  # 32 in the release; 8 keeps CPU training affordable
        ),
    }
    action_index = 0

    def __init__(self, config: GR00TConfig):
        super().__init__(config)
        c = config
        self.action = GR00TActionMember(c)
        self.vlln = nn.LayerNorm(c.cond_dim) if c.use_vlln else None
        self.vl_self_attention = (
            SelfAttentionTransformer(c.cond_dim, c.vl_heads, c.vl_head_dim, c.vl_layers, c.dropout) if c.use_vlln else None
        )
        self.action.init_position_embedding()
        self.register_state_dict_post_hook(_drop_action_prefix)
        self.register_load_state_dict_pre_hook(_add_action_prefix)

    # the action member's modules under their checkpoint names
    model = property(lambda self: self.action.model)
    state_encoder = property(lambda self: self.action.state_encoder)
    action_encoder = property(lambda self: self.action.action_encoder)
    action_decoder = property(lambda self: self.action.action_decoder)
    future_tokens = property(lambda self: self.action.future_tokens)
    position_embedding = property(lambda self: self.action.position_embedding)

    @property
    def width(self) -> int:
        return self.config.width

    # -- interface --------------------------------------------------------------------------
    def observe(self, obs: Observation) -> GR00TContext:
        """h_t [B, S, Dc] -> vl_embs = vl_self_attention(vlln(h_t)); s_t [B, Ds] (or
        [B, 1, Ds]) -> state token [B, 1, D]."""
        c = self.config
        h = obs.features
        if h.shape[-1] != c.cond_dim:
            raise ValueError(f"gr00t_n15: features have width {h.shape[-1]}, expert cond_dim is {c.cond_dim}")
        state = obs.state if obs.state.dim() == 3 else obs.state[:, None]
        if state.shape[-1] != c.state_dim:
            raise ValueError(f"gr00t_n15: state has width {state.shape[-1]}, expert state_dim is {c.state_dim} (pad it)")
        ids = obs.embodiment_id.long()
        if not ids.is_meta and (ids.min() < 0 or ids.max() >= c.num_embodiments):  # meta: sizing only
            raise ValueError(f"gr00t_n15: embodiment_id {ids.tolist()} outside 0..{c.num_embodiments - 1}")
        mask = obs.feature_mask.to(torch.bool) if (c.mask_vl_padding and obs.feature_mask is not None) else None
        if self.vlln is not None:
            h = self.vl_self_attention(self.vlln(h), mask)
        return GR00TContext(h, mask, self.state_encoder(state, ids), ids)

    def sampling_context(self, ctx: GR00TContext) -> GR00TContext:
        """ctx with a fresh ``MemoryKV``: every cross block (the action member's and each
        stream's, loop or fused path) projects h_t to K/V on the call's first denoising step and
        reuses them on the others."""
        return dataclasses.replace(ctx, memory_kv=MemoryKV())

    def members(self) -> list[Member]:
        return [self.action]

    @classmethod
    def state_shapes(cls, config: GR00TConfig) -> dict[str, tuple[int, ...]]:
        """Every state-dict key of GR00T_N15(config) and its shape (built on the meta device)."""
        with torch.device("meta"):
            expert = cls(config)
        return {k: tuple(v.shape) for k, v in expert.state_dict().items()}

    @classmethod
    def read_checkpoint(cls, path, **kwargs: Any) -> tuple[GR00TConfig, dict[str, Tensor], conversion.LoadReport]:
        """An Isaac-GR00T / LeRobot N1.5 checkpoint's action head -> (config, state dict, report);
        ``conversion.read_action_head`` documents the keyword arguments."""
        return conversion.read_action_head(path, cls.state_shapes, **kwargs)

    @classmethod
    def from_checkpoint(cls, path, dtype: torch.dtype | None = torch.float32,
                        **kwargs: Any) -> tuple["GR00T_N15", conversion.LoadReport]:
        """Build from an Isaac-GR00T / LeRobot N1.5 checkpoint (file, shard index or folder),
        in ``dtype`` (None: the checkpoint's dtype), in eval mode (dropout off: ready for
        inference; training calls ``.train()``).  ``kwargs``: ``read_action_head``'s (config,
        head_dim, vl_head_dim, GR00TConfig field overrides such as mask_vl_padding=False)."""
        cfg, state, report = cls.read_checkpoint(path, **kwargs)
        with torch.device("meta"):
            expert = cls(cfg)
        expert = expert.to_empty(device="cpu").to(dtype or next(iter(state.values())).dtype)
        conversion.load_into(expert, state)
        return expert.eval(), report

    def save_checkpoint(self, folder, max_shard_bytes: int | None = None, prefix: str = conversion.HEAD) -> list:
        """Write the released layout (``conversion.save_action_head``) -> the written paths."""
        return conversion.save_action_head(self.state_dict(), self.config, folder, max_shard_bytes, prefix)

    def mirror(self, dim: int, width: int | None = None) -> GR00TPhysicalMember:
        """A stream for ``dim`` channels; ``width`` narrows its residual width (lean stream)."""
        return GR00TPhysicalMember(self.config, dim, width)

    def sample_time(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> Tensor:
        """tau = (s_noise - s) / s_noise with s ~ Beta(alpha, beta) (1.5, 1): [B], clean at 1."""
        c = self.config
        s = sample_beta(c.noise_beta_alpha, c.noise_beta_beta, batch_size, generator, device)
        return (c.noise_s - s) / c.noise_s

    # -- bare-expert conveniences -----------------------------------------------------------
    def loss(
        self, obs: Observation, actions: Tensor, noise: Tensor, tau: Tensor, action_mask: Tensor | None = None
    ) -> Tensor:
        """L_act = masked MSE(v_psi(A^tau), A - eps), as GR00T's forward.  actions/noise [B, H, A]."""
        noisy = self.flow.interpolate(actions, noise, tau)
        return flow_loss(self.velocity(obs, noisy, tau), self.flow.target(actions, noise), action_mask)

    # Sampling is ActionExpert.sample: Euler from A^0 = noise, A += v_psi(A, tau_k) / n at
    # tau_k = k / n.
