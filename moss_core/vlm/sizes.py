"""The SigLIP vision tower's dimensions: the full So400m/14 tower pi0 uses and a reduced one for CPU tests."""

from __future__ import annotations

from dataclasses import dataclass

from moss_core.vlm.images import PI0_IMAGE_SIZE


@dataclass(frozen=True)
class SiglipSize:
    """SigLIP vision tower dimensions (V = width)."""

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = PI0_IMAGE_SIZE
    layer_norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.width % self.num_heads:
            raise ValueError(f"SigLIP width {self.width} is not a multiple of num_heads {self.num_heads}")
        if self.image_size % self.patch_size:
            raise ValueError(f"SigLIP image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")

    @property
    def tokens(self) -> int:
        """P, image tokens per camera."""
        return (self.image_size // self.patch_size) ** 2


#: PaliGemma's SigLIP So400m/14 at 224 px (pi0), and a reduced tower for CPU tests
SIGLIP_SIZES = {
    "full": SiglipSize(),
    "small": SiglipSize(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=8, image_size=32),
}
