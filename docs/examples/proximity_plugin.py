"""A complete third-party modality plugin: a 4-beam proximity sensor.

The minimal spec is one line (``ModalitySpec(name="proximity", dim=4)``); this one also
brings its own encoder, prediction head and a robosuite sensor adapter.  In your package:

    [project.entry-points."moss.modalities"]
    proximity = "my_pkg.proximity_plugin:proximity"
"""

from __future__ import annotations

import numpy as np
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


class ProximitySensor:
    """robosuite adapter: distance from the end effector to the table along 4 beams (m)."""

    dim = 4

    def __init__(self, env):
        self.env = env

    def reset(self) -> None:
        pass

    def read(self) -> np.ndarray:
        robot = self.env.robots[0]
        eef = self.env.sim.data.site_xpos[robot.eef_site_id["right"]]
        height = float(eef[2] - self.env.table_offset[2])
        return np.full(4, height, dtype=np.float32)


proximity = ModalitySpec(
    name="proximity",
    dim=4,
    encoder=ConvEncoder,
    head=MLPHead,
    units="m",
    sensors={"robosuite": "proximity_plugin:ProximitySensor"},
    description="4 time-of-flight beams",
)
