"""AnySkin-style tactile: 2 finger pads x 5 units x 3-axis signal = 30 channels.

Channel order: pad-major, then unit, then axis (x, y, z): index = (pad * 5 + unit) * 3 + axis.
The encoder treats the units as a set with identities: a shared per-unit MLP on
(unit signal, learned unit embedding), pooled over units, so the 10 units are not a flat
vector to a first linear layer.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from moss_core.specs import ModalitySpec, SensorRange

PADS, UNITS_PER_PAD, AXES = 2, 5, 3
# An AnySkin-like unit saturates: each axis reads at most +-SATURATION_N.  Above what one unit sees
# in a firm Panda grasp (the 20 N finger force spreads over the pad's 5 units: <= 4.7 N per unit in
# expert episodes, docs/simulation.md), so a normal grasp never clips; a hard point impact does.
SATURATION_N = 10.0


class TaxelSetEncoder(nn.Module):
    """past [B, H, U*3] -> tokens [B, H, D]: per-unit MLP over (xyz, unit id), mean+max pooled."""

    def __init__(self, dim: int, width: int, horizon: int):
        super().__init__()
        if dim % AXES:
            raise ValueError(f"tactile dim {dim} is not a multiple of {AXES} axes")
        self.units = dim // AXES
        hidden = max(32, width // 4)
        self.unit_embed = nn.Parameter(torch.randn(self.units, hidden) * 0.02)
        self.inp = nn.Linear(AXES, hidden)
        self.unit_mlp = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU())
        self.out = nn.Linear(2 * hidden, width)
        self.position = nn.Parameter(torch.randn(horizon, width) * 0.02)

    def forward(self, past: Tensor) -> Tensor:
        B, H, d = past.shape
        x = past.reshape(B, H, self.units, AXES)  # [B, H, U, 3]
        u = self.unit_mlp(self.inp(x) + self.unit_embed)  # [B, H, U, h]
        pooled = torch.cat([u.mean(dim=2), u.amax(dim=2)], dim=-1)  # [B, H, 2h]
        return self.out(pooled) + self.position[:H]


tactile = ModalitySpec(
    name="tactile",
    dim=PADS * UNITS_PER_PAD * AXES,
    encoder=TaxelSetEncoder,
    units="N",
    channel_names=tuple(
        f"pad{p}_unit{u}_{a}" for p in range(PADS) for u in range(UNITS_PER_PAD) for a in "xyz"
    ),
    sensors={"robosuite": "moss_plugins.sim.sensors.tactile:TactileSensor"},
    range=SensorRange(SATURATION_N, "N"),
    description="AnySkin-like: 2 pads x 5 units x 3-axis force",
)
