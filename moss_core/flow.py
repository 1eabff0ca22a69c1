"""Flow matching in the two time conventions the reference experts use.

GR00T N1.5 ("clean_at_one"):  x_tau = tau * x + (1 - tau) * eps,  target v = x - eps,
                               sampling integrates tau: 0 -> 1 (tau_k = k / n).
pi0 ("noise_at_one"):          x_t = t * eps + (1 - t) * x,        target u = eps - x,
                               sampling integrates t: 1 -> 0 (t_k = 1 - k / n, dt = -1/n).

MoSS denoises the physical futures m_{t+1:t+H} with the action chunk A_t under the same
convention, by default with one shared tau (paper §3.3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class FlowConvention:
    name: str  # "clean_at_one" | "noise_at_one"

    def __post_init__(self) -> None:
        if self.name not in ("clean_at_one", "noise_at_one"):
            raise ValueError(f"flow convention '{self.name}' not in clean_at_one, noise_at_one")

    def _b(self, tau: Tensor, like: Tensor) -> Tensor:
        return tau.to(like.dtype).reshape(-1, *([1] * (like.dim() - 1)))

    def interpolate(self, x: Tensor, eps: Tensor, tau: Tensor) -> Tensor:
        """x, eps [B, ...], tau [B] -> noisy sample."""
        t = self._b(tau, x)
        return t * x + (1 - t) * eps if self.name == "clean_at_one" else t * eps + (1 - t) * x

    def target(self, x: Tensor, eps: Tensor) -> Tensor:
        """The velocity the network regresses."""
        return x - eps if self.name == "clean_at_one" else eps - x

    def schedule(self, num_steps: int) -> list[tuple[float, float]]:
        """[(tau_k, dt)] for Euler integration from noise to data."""
        if self.name == "clean_at_one":
            return [(k / num_steps, 1.0 / num_steps) for k in range(num_steps)]
        return [(1.0 - k / num_steps, -1.0 / num_steps) for k in range(num_steps)]

    def integrate(self, velocity: Callable[[float, dict[str, Tensor]], dict[str, Tensor]],
                  x: dict[str, Tensor], num_steps: int, prefix: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """The one denoising loop: Euler from noise to data over ``schedule(num_steps)``.

        x: named noisy samples at the noise end ({"action": A [B, H, A], m: [B, H, d], ...});
        velocity(tau_k, x) -> velocities for some of those names; each named sample takes
        x += dt * v (a name without a velocity is carried unchanged) -> the samples at the
        data end.

        prefix: {name: P [B, k, d]} hard inpainting (real-time chunking, Black et al. 2025): the
        first k rows and d features of x[name] are known (e.g. the committed, not yet executed
        actions A_{t:t+k}).  Before every velocity call they are set to the interpolation of P with
        the sample's own starting noise eps at tau_k, and at the end to P itself, so the free rows
        are integrated consistent with the known ones.  k = 0 (or no prefix) is plain sampling, op
        for op."""
        known = self._known_prefix(x, prefix)
        for tau_k, dt in self.schedule(num_steps):
            x = self._inpaint(x, known, tau_k)
            v = velocity(tau_k, x)
            x = {**x, **{k: x[k] + dt * v[k].to(x[k].dtype) for k in v}}
        return self._inpaint(x, known, self.clean_time)

    def _known_prefix(self, x: dict[str, Tensor], prefix: dict[str, Tensor] | None) -> dict[str, tuple[Tensor, Tensor]]:
        """{name: (P [B, k, d], eps [B, k, d])} for every non-empty prefix, checked against x."""
        known = {}
        for name, p in (prefix or {}).items():
            if name not in x:
                raise KeyError(f"prefix names '{name}', not a sample; samples: {', '.join(x)}")
            target = x[name]
            if p.dim() != 3 or p.shape[0] != target.shape[0] or p.shape[1] > target.shape[1] or p.shape[2] > target.shape[2]:
                raise ValueError(f"prefix '{name}' must be [B, k, d] with B = {target.shape[0]}, k <= {target.shape[1]}, "
                                 f"d <= {target.shape[2]}; got {list(p.shape)}")
            if p.shape[1] == 0:
                continue
            k, d = p.shape[1], p.shape[2]
            known[name] = (p.to(target.dtype), target[:, :k, :d].clone())
        return known

    def _inpaint(self, x: dict[str, Tensor], known: dict[str, tuple[Tensor, Tensor]], tau_k: float) -> dict[str, Tensor]:
        """x with the known rows set to interpolate(P, eps, tau_k) (P itself at the clean end)."""
        if not known:
            return x
        out = dict(x)
        for name, (p, eps) in known.items():
            k, d = p.shape[1], p.shape[2]
            tau = torch.full((p.shape[0],), tau_k, dtype=p.dtype, device=p.device)
            filled = out[name].clone()
            filled[:, :k, :d] = p if tau_k == self.clean_time else self.interpolate(p, eps, tau)
            out[name] = filled
        return out

    @property
    def clean_time(self) -> float:
        """The tau at which a sample is clean data (the past window lives here)."""
        return 1.0 if self.name == "clean_at_one" else 0.0


CLEAN_AT_ONE = FlowConvention("clean_at_one")
NOISE_AT_ONE = FlowConvention("noise_at_one")


def flow_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean squared error over [B, H, d], counting only mask [B, H] (or [B, H, d]) entries."""
    err = (pred - target).square()
    if mask is None:
        return err.mean()
    if mask.dim() == err.dim() - 1:
        mask = mask[..., None].expand_as(err)
    mask = mask.to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def sample_beta(a: float, b: float, n: int, generator: torch.Generator | None = None, device=None) -> Tensor:
    """n draws of Beta(a, b) [n] float32, reproducible from ``generator``.

    Beta(a, 1), the case both reference experts use (a = 1.5), is the exact inverse CDF
    s = U^(1/a).  Other shapes draw through numpy, seeded from the generator."""
    if b == 1.0:
        return torch.rand(n, generator=generator, device=device, dtype=torch.float32).pow(1.0 / a)
    import numpy as np

    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator).item()) if generator is not None else None
    draws = np.random.default_rng(seed).beta(a, b, size=n).astype(np.float32)
    return torch.from_numpy(draws).to(device)
