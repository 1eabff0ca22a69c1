"""pi0's configuration: the Gemma member dimensions and the expert's sizes ("small", "full")."""

from __future__ import annotations

from dataclasses import dataclass

from moss_core.experts.base import ExpertConfig


@dataclass(frozen=True)
class GemmaConfig:
    """Dimensions of one Gemma member (openpi ``gemma.Config``)."""

    width: int  # D
    depth: int  # number of layers
    mlp_dim: int  # F
    num_heads: int  # N
    num_kv_heads: int  # K
    head_dim: int  # H

    def __post_init__(self) -> None:
        for name in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"GemmaConfig.{name} must be a positive int, got {value!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig.num_heads ({self.num_heads}) must be a multiple of num_kv_heads ({self.num_kv_heads})"
            )
        if self.head_dim % 2:
            raise ValueError(f"GemmaConfig.head_dim must be even for RoPE, got {self.head_dim}")

    def num_params(self) -> int:
        """Parameters of depth blocks + the final norm (no embedding table, no LM head)."""
        D, F_, N, K, H = self.width, self.mlp_dim, self.num_heads, self.num_kv_heads, self.head_dim
        per_layer = D * N * H + 2 * D * K * H + N * H * D + 3 * D * F_ + 2 * D
        return self.depth * per_layer + D


#: PaliGemma's language model (openpi "gemma_2b")
GEMMA_2B = GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
#: pi0's action expert (openpi "gemma_300m", 311M parameters)
GEMMA_300M = GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)
#: openpi's names for the variants, as LeRobot's config.json writes them
VARIANTS = {"gemma_2b": GEMMA_2B, "gemma_300m": GEMMA_300M}


@dataclass(frozen=True)
class PI0Config(ExpertConfig):
    """pi0 sizes.  ``prefix`` is the VLM language model (its width is cond_dim, the width of
    h_t), ``expert`` the action expert; both must agree on depth, heads, kv heads, head_dim."""

    horizon: int = 50
    action_dim: int = 32
    state_dim: int = 32
    cond_dim: int = 2048
    num_inference_steps: int = 10
    prefix: GemmaConfig = GEMMA_2B
    expert: GemmaConfig = GEMMA_300M
    min_period: float = 4e-3  # posemb_sincos period range for the flow time
    max_period: float = 4.0
    time_beta: tuple[float, float] = (1.5, 1.0)  # t ~ Beta(a, b) * time_scale + time_offset
    time_scale: float = 0.999
    time_offset: float = 0.001

    def __post_init__(self) -> None:
        if self.cond_dim != self.prefix.width:
            raise ValueError(f"pi0 cond_dim ({self.cond_dim}) must equal the prefix (VLM) width ({self.prefix.width})")
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            a, b = getattr(self.prefix, name), getattr(self.expert, name)
            if a != b:
                raise ValueError(f"pi0 prefix and expert must share {name} for joint attention: prefix {a}, expert {b}")


SMALL = PI0Config(
    horizon=16,
    action_dim=32,
    state_dim=32,
    cond_dim=64,
    num_inference_steps=10,
    prefix=GemmaConfig(width=64, depth=4, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=16),
    expert=GemmaConfig(width=48, depth=4, mlp_dim=192, num_heads=2, num_kv_heads=1, head_dim=16),
)
FULL = PI0Config()
