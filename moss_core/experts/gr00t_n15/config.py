"""GR00T N1.5 action-head configuration (field names map to the checkpoint's ``action_head_cfg``)."""

from __future__ import annotations

from dataclasses import dataclass

from moss_core.experts.base import ExpertConfig


@dataclass(frozen=True)
class GR00TConfig(ExpertConfig):
    """GR00T N1.5 action-head config.  Field names map to the checkpoint's config.json
    ``action_head_cfg`` (see moss_core.experts.gr00t_n15.conversion.CONFIG_FIELDS)."""

    horizon: int = 16  # action_horizon, H
    action_dim: int = 32  # A, padded (max_action_dim)
    state_dim: int = 64  # max_state_dim, padded
    cond_dim: int = 2048  # backbone_embedding_dim = DiT cross_attention_dim
    num_inference_steps: int = 4
    hidden_size: int = 1024  # state-encoder hidden, DiT output_dim, action-decoder width
    num_layers: int = 16  # DiT blocks
    num_heads: int = 32
    head_dim: int = 48  # D = num_heads * head_dim = input_embedding_dim
    vl_layers: int = 4  # vl_self_attention blocks (width cond_dim)
    vl_heads: int = 32
    vl_head_dim: int = 64
    num_embodiments: int = 32  # max_num_embodiments, E
    num_future_tokens: int = 32  # num_target_vision_tokens
    max_seq_len: int = 1024  # rows of position_embedding
    add_pos_embed: bool = True
    use_vlln: bool = True
    dropout: float = 0.2  # DiT and vl_self_attention dropout (identity in eval)
    noise_beta_alpha: float = 1.5
    noise_beta_beta: float = 1.0
    noise_s: float = 0.999
    num_timestep_buckets: int = 1000
    mask_vl_padding: bool = True

    def __post_init__(self) -> None:
        if self.vl_heads * self.vl_head_dim != self.cond_dim and self.use_vlln:
            raise ValueError(
                f"gr00t_n15: vl_heads {self.vl_heads} x vl_head_dim {self.vl_head_dim} must equal cond_dim {self.cond_dim}"
            )
        if self.num_layers < 2:
            raise ValueError(f"gr00t_n15: num_layers {self.num_layers} < 2 has no self-attention (joint) block")
        if self.horizon > self.max_seq_len:
            raise ValueError(f"gr00t_n15: horizon {self.horizon} exceeds max_seq_len {self.max_seq_len}")

    @property
    def width(self) -> int:
        """D = input_embedding_dim = DiT inner dim."""
        return self.num_heads * self.head_dim
