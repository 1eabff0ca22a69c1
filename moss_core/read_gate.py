"""The read gate of a physical stream: how much the expert listens to it (``silent_start``).

Beyond the paper.  A stream built with ``silent_start`` owns one gate per joint layer,

    t_l = max(alpha_l, 0),   alpha [J] initialised to 0 (closed),

and the expert's queries read the stream's keys at joint layer l through the additive logit
bias log t_l inside the one joint attention (``moss_core.attention``, derivation there):
t = 0 is the bare expert exactly, t = 1 the paper's joint attention.  The stream's own
queries are never gated: a silent stream still sees the expert and learns in stage 1, like
a ControlNet branch behind its zero convolution or a Flamingo layer behind tanh(0).

The gradient of the attention with respect to t is finite at t = 0, so the gate opens when
the loss asks for it.  A gate pushed below zero stays closed (t = 0) but keeps the gradients
that would open it again, so it cannot die like a ReLU unit: ``open_relu``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class _OpenRelu(torch.autograd.Function):
    """max(alpha, 0) whose backward passes every gradient where alpha > 0 and, where
    alpha <= 0, the gradients that move alpha up (descent: grad < 0)."""

    @staticmethod
    def forward(ctx, alpha: Tensor) -> Tensor:
        ctx.save_for_backward(alpha)
        return alpha.clamp_min(0)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (alpha,) = ctx.saved_tensors
        return torch.where(alpha > 0, grad, grad.clamp_max(0))


def open_relu(alpha: Tensor) -> Tensor:
    """alpha [...] -> t = max(alpha, 0) [...], with the opening gradient kept at t = 0."""
    return _OpenRelu.apply(alpha)


class ReadGate(nn.Module):
    """alpha [J], one per joint layer of the stream, initialised closed (0)."""

    def __init__(self, joint_layers: int):
        super().__init__()
        if joint_layers < 1:
            raise ValueError(f"a read gate needs at least one joint layer, got {joint_layers}")
        self.alpha = nn.Parameter(torch.zeros(joint_layers))

    def forward(self) -> Tensor:
        """-> t [J] >= 0, the per-layer value scale / exp(logit bias) of this stream's keys."""
        return open_relu(self.alpha)
