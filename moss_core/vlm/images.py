"""pi0's image preprocessing (openpi ``resize_with_pad_torch``, as LeRobot's pi0 port uses it).

A frame [B, 3, h, w] with values in [0, 1] is resized, aspect ratio kept, so its longer side
fits the target (bilinear, ``align_corners=False``; the resized size is ``int(side / ratio)``),
clamped to [0, 1], padded with black (0) *centred* (the odd pixel goes to the bottom / right)
to [B, 3, 224, 224], then mapped to SigLIP's input range [-1, 1] by ``x * 2 - 1``.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

PI0_IMAGE_SIZE = 224


def resize_with_pad(images: Tensor, height: int = PI0_IMAGE_SIZE, width: int = PI0_IMAGE_SIZE) -> Tensor:
    """images [B, 3, h, w] float in [0, 1] -> [B, 3, height, width] in [0, 1], black padding centred."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [B, 3, h, w] (channels first), got {list(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be float in [0, 1], got dtype {images.dtype}")
    h, w = images.shape[-2:]
    if (h, w) == (height, width):
        resized = images
    else:
        ratio = max(w / width, h / height)
        size = (max(1, int(h / ratio)), max(1, int(w / ratio)))
        resized = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
    resized = resized.clamp(0.0, 1.0)
    pad_h, pad_w = height - resized.shape[-2], width - resized.shape[-1]
    top, left = pad_h // 2, pad_w // 2
    return F.pad(resized, (left, pad_w - left, top, pad_h - top), mode="constant", value=0.0)


def pi0_pixels(images: Tensor, size: int = PI0_IMAGE_SIZE) -> Tensor:
    """Camera frames [B, 3, h, w] in [0, 1] -> SigLIP pixel values [B, 3, size, size] in [-1, 1]."""
    return resize_with_pad(images, size, size) * 2.0 - 1.0
