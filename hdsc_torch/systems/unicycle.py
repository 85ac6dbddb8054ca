"""The paper's 2-D car (paper §VI): a unicycle steered through its heading rate.

State x = [x, y, θ, v], control u = [u_θ, u_v]:

    ẋ = v sin θ,   ẏ = v cos θ,   θ̇ = v u_θ,   v̇ = u_v,        Σ(x) = σ G(x)   (noise in the control channels)

θ is measured from the y axis (heading 0 points along +y). The u_θ column of G scales with v: at v = 0
steering has no authority, so start with v > 0.
"""

from __future__ import annotations

import torch

from hdsc_torch.systems.base import ControlAffineSDE


class Unicycle(ControlAffineSDE):
    """2-D car `[x, y, θ, v]` with controls `[u_θ, u_v]`; noise `Σ = σ G`."""

    state_dim = 4
    control_dim = 2
    noise_dim = 2
    state_names = ("x", "y", "theta", "v")
    control_names = ("u_theta", "u_v")
    X, Y, THETA, V = range(4)

    def __init__(
        self,
        *,
        sigma: float = 0.1,
        u_lo: tuple[float, ...] | None = None,
        u_hi: tuple[float, ...] | None = None,
    ):
        super().__init__(u_lo=u_lo, u_hi=u_hi)
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma = float(sigma)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        theta, v = x[:, self.THETA], x[:, self.V]
        zero = torch.zeros_like(v)
        return torch.stack([v * torch.sin(theta), v * torch.cos(theta), zero, zero], dim=1)

    def G(self, x: torch.Tensor) -> torch.Tensor:
        v = x[:, self.V]
        zero, one = torch.zeros_like(v), torch.ones_like(v)
        rows = [torch.stack(r, dim=1) for r in ((zero, zero), (zero, zero), (v, zero), (zero, one))]
        return torch.stack(rows, dim=1)

    def diffusion(self, x: torch.Tensor) -> torch.Tensor:
        return self.sigma * self.G(x)
