"""A complete backbone: turns the batch into h_t tokens [B, S, Dh] and their mask [B, S].

    [project.entry-points."moss.backbones"]
    statemlp = "my_pkg.mean_backbone:StateMLPBackbone"
"""

from __future__ import annotations

import torch
from torch import nn

from moss_core.backbones import Backbone


class StateMLPBackbone(Backbone):
    """h_t = 4 tokens computed from the proprioceptive state alone."""

    name = "statemlp"
    input_keys = ("observation.state",)

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, tokens: int = 4):
        super().__init__(out_dim, state_dim, embodiment)
        self.tokens = tokens
        self.mlp = nn.Sequential(nn.Linear(state_dim, 64), nn.GELU(), nn.Linear(64, tokens * out_dim))

    def forward(self, batch):
        state = batch["observation.state"]
        h = self.mlp(state).view(state.shape[0], self.tokens, self.out_dim)
        return h, torch.ones(h.shape[:2], dtype=torch.bool, device=h.device)
