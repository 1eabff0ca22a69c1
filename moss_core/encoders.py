"""Default modality encoder and prediction head (used when a ModalitySpec names none).

StepEncoder: past window m_{t-H+1:t} [B, H, d] -> one token per step [B, H, D]
             (per-step MLP plus a learned position embedding over the window).
LinearHead:  stream tokens [B, H, D] -> future-window velocity [B, H, d].
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class StepEncoder(nn.Module):
    def __init__(self, dim: int, width: int, horizon: int):
        super().__init__()
        self.dim, self.width, self.horizon = dim, width, horizon
        self.mlp = nn.Sequential(nn.Linear(dim, width), nn.SiLU(), nn.Linear(width, width))
        self.position = nn.Parameter(torch.randn(horizon, width) * 0.02)

    def forward(self, past: Tensor) -> Tensor:
        """past [B, H, d] -> tokens [B, H, D]"""
        if past.shape[-1] != self.dim:
            raise ValueError(f"encoder expects {self.dim} channels, got {past.shape[-1]}")
        return self.mlp(past) + self.position[: past.shape[1]]


class LinearHead(nn.Module):
    def __init__(self, width: int, dim: int, horizon: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, dim)

    def forward(self, tokens: Tensor) -> Tensor:
        """tokens [B, H, D] -> velocity [B, H, d]"""
        return self.proj(self.norm(tokens))
