"""A complete third-party modality plugin: a 4-beam proximity sensor.

The minimal spec is one line (``ModalitySpec(name="proximity", dim=4)``); this one also
brings its own encoder and prediction head, and names its robosuite sensor adapter
(``proximity_robosuite.py``, imported only when a simulator asks for it).  In your package:

    [project.entry-points."moss.modalities"]
    proximity = "my_pkg.proximity_plugin:proximity"
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from moss_core import ModalitySpec


class ConvEncoder(nn.Module):
    """past [B, H, d] -> tokens [B, H, D]: a temporal convolution over the window."""

    def __init__(self, dim: int, width: int, horizon: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, width, kernel_size=3, padding=1)
        self.position = nn.Parameter(torch.zeros(horizon, width))

    def forward(self, past: Tensor) -> Tensor:
        return self.conv(past.transpose(1, 2)).transpose(1, 2) + self.position[: past.shape[1]]


class MLPHead(nn.Module):
    """tokens [B, H, D] -> future velocity [B, H, d]"""

    def __init__(self, width: int, dim: int, horizon: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(), nn.Linear(width, dim))

    def forward(self, tokens: Tensor) -> Tensor:
        return self.net(tokens)


proximity = ModalitySpec(
    name="proximity",
    dim=4,
    encoder=ConvEncoder,
    head=MLPHead,
    units="m",
    sensors={"robosuite": "proximity_robosuite:ProximitySensor"},
    channel_names=("beam_front", "beam_back", "beam_left", "beam_right"),
    description="4 time-of-flight beams pointing down from the gripper",
)
