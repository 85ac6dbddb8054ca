"""Chain of integrators x⁽ʳ⁾ = u, for relative-degree scaling tests.

State x = [x, ẋ, …, x⁽ʳ⁻¹⁾] (n = r), one control, one noise channel in the control channel:

    dxᵢ = xᵢ₊₁ dt (i < r − 1),    dx_{r−1} = u dt + (σ + ρ x₀²) dW.

ρ > 0 makes the noise state-dependent (still in the span of G). Any barrier of x₀ alone has relative degree r.
"""

from __future__ import annotations

import torch

from hdsc_torch.systems.base import ControlAffineSDE


class ChainOfIntegrators(ControlAffineSDE):
    """`x⁽ᵒʳᵈᵉʳ⁾ = u` with noise `(σ + ρ x₀²) dW` on the last state, order 1 … 8."""

    control_dim = 1
    noise_dim = 1

    def __init__(
        self,
        order: int = 2,
        *,
        sigma: float = 0.1,
        rho: float = 0.0,
        u_lo: tuple[float, ...] | None = None,
        u_hi: tuple[float, ...] | None = None,
    ):
        if not isinstance(order, int) or not 1 <= order <= 8:
            raise ValueError(f"order must be an int in 1 … 8, got {order!r}")
        self.order = order
        self.state_dim = order  # n depends on the instance: set before the base class checks it
        self.state_names = tuple(f"x_d{i}" for i in range(order))
        super().__init__(u_lo=u_lo, u_hi=u_hi)
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.sigma, self.rho = float(sigma), float(rho)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, 1:], torch.zeros_like(x[:, :1])], dim=1)

    def G(self, x: torch.Tensor) -> torch.Tensor:
        G = x.new_zeros(x.shape[0], self.order, 1)
        G[:, -1, 0] = 1.0
        return G

    def diffusion(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.sigma + self.rho * x[:, 0] ** 2
        return scale[:, None, None] * self.G(x)
