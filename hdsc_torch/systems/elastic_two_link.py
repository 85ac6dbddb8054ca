"""The paper's two-link pendulum with elastic actuators (paper §VI; `docs/theory.md` §9.3 fixes its typo).

State x = [θ₁, θ₂, θ₁ᵐ, θ₂ᵐ, θ̇₁, θ̇₂, θ̇₁ᵐ, θ̇₂ᵐ] (link angles, motor angles, their rates), control u = [τ₁, τ₂]
(motor torques). Each link is driven by its motor through a spring of stiffness k:

    Jₘ θ̈ᵢᵐ = k (θᵢ − θᵢᵐ) + τᵢ,      Jᵢ θ̈ᵢ = −k (θᵢ − θᵢᵐ) − ξ θ̇ᵢ,      i = 1, 2,

with noise through the control channels, Σ(x) = σ G(x). The barrier h = π² − θ₁² has relative degree 4.

Neither the paper nor its source (Nguyen & Sreenath 2016) publishes the constants. The defaults here are
J₁ = 1.0, J₂ = 0.5 (J₁ > J₂), and, as in a public reproduction of the latter, Jₘ = 0.1, k = 100, ξ = 1;
σ = 0.05 is the paper's noise level.
"""

from __future__ import annotations

import math

import torch

from hdsc_torch.systems.base import ControlAffineSDE


class ElasticTwoLink(ControlAffineSDE):
    """Two decoupled links, each driven through a series-elastic actuator; noise `Σ = σ G`."""

    state_dim = 8
    control_dim = 2
    noise_dim = 2
    state_names = ("theta1", "theta2", "theta1m", "theta2m", "dtheta1", "dtheta2", "dtheta1m", "dtheta2m")
    control_names = ("tau1", "tau2")
    THETA1, THETA2, THETA1M, THETA2M, DTHETA1, DTHETA2, DTHETA1M, DTHETA2M = range(8)

    def __init__(
        self,
        *,
        J1: float = 1.0,
        J2: float = 0.5,
        Jm: float = 0.1,
        k: float = 100.0,
        xi: float = 1.0,
        sigma: float = 0.05,
        u_lo: tuple[float, ...] | None = None,
        u_hi: tuple[float, ...] | None = None,
    ):
        super().__init__(u_lo=u_lo, u_hi=u_hi)
        for name, value in (("J1", J1), ("J2", J2), ("Jm", Jm), ("k", k)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        for name, value in (("xi", xi), ("sigma", sigma)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        self.J1, self.J2, self.Jm, self.k, self.xi, self.sigma = (
            float(v) for v in (J1, J2, Jm, k, xi, sigma)
        )

    def f(self, x: torch.Tensor) -> torch.Tensor:
        th1, th2, th1m, th2m, dth1, dth2, dth1m, dth2m = x.unbind(dim=1)
        k, xi = self.k, self.xi
        ddth1 = (-k * (th1 - th1m) - xi * dth1) / self.J1
        ddth2 = (-k * (th2 - th2m) - xi * dth2) / self.J2
        ddth1m = k * (th1 - th1m) / self.Jm
        ddth2m = k * (th2 - th2m) / self.Jm
        return torch.stack([dth1, dth2, dth1m, dth2m, ddth1, ddth2, ddth1m, ddth2m], dim=1)

    def max_step(self) -> float:
        """0.1 / ω_max, ω_max = √(k (1/Jm + 1/min(J1, J2))) the fastest spring–motor mode.

        That mode is lightly damped (ω ≈ 35 rad/s with the defaults; explicit Euler at Δt = 0.01, ωΔt = 0.35,
        diverges). At ωh = 0.1 classical RK4 loses about 1e−7 of the mode's phase per step.
        """
        stiffest = 1.0 / self.Jm + 1.0 / min(self.J1, self.J2)
        return 0.1 / math.sqrt(self.k * stiffest)

    def G(self, x: torch.Tensor) -> torch.Tensor:
        G = x.new_zeros(x.shape[0], 8, 2)
        G[:, self.DTHETA1M, 0] = 1.0 / self.Jm
        G[:, self.DTHETA2M, 1] = 1.0 / self.Jm
        return G

    def diffusion(self, x: torch.Tensor) -> torch.Tensor:
        return self.sigma * self.G(x)
