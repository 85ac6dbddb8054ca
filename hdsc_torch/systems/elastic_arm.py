"""A coupled two-link arm with series-elastic actuators (Nguyen & Sreenath 2016; `docs/theory.md` §9.3).

The paper's pendulum (`ElasticTwoLink`) has two decoupled links. This is the arm it stands for, written
the way robot dynamics usually are: a planar two-link arm in the vertical plane whose joints are driven by
motors through springs of stiffness k,

    D(θ) θ̈ + C(θ, θ̇) θ̇ + g(θ) = −k (θ − θᵐ) − ξ θ̇,        Jₘ θ̈ᵐ = k (θ − θᵐ) + τ,

with noise through the control channels, Σ(x) = σ G(x). State x = [θ₁, θ₂, θ₁ᵐ, θ₂ᵐ, θ̇₁, θ̇₂, θ̇₁ᵐ, θ̇₂ᵐ] (the
ordering of `ElasticTwoLink`), control u = [τ₁, τ₂] (motor torques). θ₁ is the angle of link 1 from the
downward vertical, θ₂ the angle of link 2 relative to link 1 (joint coordinates: each spring acts on its own
joint); θ = 0 is the arm hanging at rest.

**Model.** The links are uniform rods of masses m₁, m₂ and lengths l₁, l₂: centres of mass at
l_cᵢ = lᵢ/2 from their joints and inertias Iᵢ = mᵢlᵢ²/12 about them. With c₂ = cos θ₂, s₂ = sin θ₂,

    D(θ)  = [[I₁ + I₂ + m₁l_c1² + m₂(l₁² + l_c2² + 2l₁l_c2 c₂),  I₂ + m₂(l_c2² + l₁l_c2 c₂)],
             [I₂ + m₂(l_c2² + l₁l_c2 c₂),                       I₂ + m₂l_c2²             ]],
    C(θ, θ̇) = η [[−θ̇₂, −(θ̇₁ + θ̇₂)], [θ̇₁, 0]],        η = m₂l₁l_c2 s₂,
    g(θ)  = g₀ [(m₁l_c1 + m₂l₁) sin θ₁ + m₂l_c2 sin(θ₁ + θ₂),  m₂l_c2 sin(θ₁ + θ₂)],

the standard planar two-link D, C (Christoffel symbols, so Ḋ − 2C is skew) and gravity torque g = ∂P/∂θ of
P = −g₀[(m₁l_c1 + m₂l₁) cos θ₁ + m₂l_c2 cos(θ₁ + θ₂)]. The link accelerations are
θ̈ = `torch.linalg.solve(D(θ), rhs)` with rhs = −k(θ − θᵐ) − ξθ̇ − Cθ̇ − g(θ); with
`closed_form_inverse=True` they are written out with the 2 × 2 inverse instead,
θ̈ = [[d₂₂, −d₁₂], [−d₁₂, d₁₁]] rhs / det D: the same function, for the benchmark of the fast engine's
translation of `solve` (`benchmarks/towers.py`).

**Constants** (defaults; none is published for this example). Links: m₁ = 1.0 kg, m₂ = 0.5 kg,
l₁ = l₂ = 1.0 m (so l_c1 = l_c2 = 0.5 m, I₁ = 1/12 kg m², I₂ = 1/24 kg m²); gravity g₀ = 9.81 m/s²; actuators
as in `ElasticTwoLink`: Jₘ = 0.1 kg m², k = 100 N m/rad, joint damping ξ = 1 N m s/rad; σ = 0.05, the
paper's noise level.

**Barrier.** h = π² − θ₁² has relative degree 4 as for the decoupled pendulum: θ₁ → θ̇₁ → θ̈₁ (which sees θᵐ
through the springs and D⁻¹) → θ̇ᵐ → θ̈ᵐ ∋ τ, so ∇ψᵢ·G ≡ 0 for i < 3 and the noise, which enters only the
motor rates, reaches no level below the top.
"""

from __future__ import annotations

import math

import torch

from hdsc_torch.systems.base import ControlAffineSDE


class ElasticArm(ControlAffineSDE):
    """Coupled two-link arm (uniform rods, gravity) driven through series-elastic actuators; `Σ = σ G`."""

    state_dim = 8
    control_dim = 2
    noise_dim = 2
    state_names = ("theta1", "theta2", "theta1m", "theta2m", "dtheta1", "dtheta2", "dtheta1m", "dtheta2m")
    control_names = ("tau1", "tau2")
    THETA1, THETA2, THETA1M, THETA2M, DTHETA1, DTHETA2, DTHETA1M, DTHETA2M = range(8)

    def __init__(
        self,
        *,
        m1: float = 1.0,
        m2: float = 0.5,
        l1: float = 1.0,
        l2: float = 1.0,
        g: float = 9.81,
        Jm: float = 0.1,
        k: float = 100.0,
        xi: float = 1.0,
        sigma: float = 0.05,
        closed_form_inverse: bool = False,
        u_lo: tuple[float, ...] | None = None,
        u_hi: tuple[float, ...] | None = None,
    ):
        super().__init__(u_lo=u_lo, u_hi=u_hi)
        for name, value in (("m1", m1), ("m2", m2), ("l1", l1), ("l2", l2), ("Jm", Jm), ("k", k)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        for name, value in (("g", g), ("xi", xi), ("sigma", sigma)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not isinstance(closed_form_inverse, bool):
            raise ValueError(f"closed_form_inverse must be a bool, got {closed_form_inverse!r}")
        self.m1, self.m2, self.l1, self.l2, self.g, self.Jm, self.k, self.xi, self.sigma = (
            float(v) for v in (m1, m2, l1, l2, g, Jm, k, xi, sigma)
        )
        self.closed_form_inverse = closed_form_inverse

    # -- the rigid arm ------------------------------------------------------------------------------
    def _geometry(self) -> tuple[float, float, float, float]:
        """(l_c1, l_c2, I₁, I₂): centres of mass and inertias about them of uniform rods."""
        return 0.5 * self.l1, 0.5 * self.l2, self.m1 * self.l1**2 / 12.0, self.m2 * self.l2**2 / 12.0

    def _inertia_constants(self) -> tuple[float, float, float]:
        """(α, β, δ) with d₁₁ = α + 2β cos θ₂, d₁₂ = δ + β cos θ₂, d₂₂ = δ (module docstring)."""
        lc1, lc2, I1, I2 = self._geometry()
        beta = self.m2 * self.l1 * lc2
        delta = I2 + self.m2 * lc2**2
        return I1 + delta + self.m1 * lc1**2 + self.m2 * self.l1**2, beta, delta

    def _inertia_entries(self, theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(d₁₁, d₁₂, d₂₂) of D(θ), each (B,), from θ₂ (B,) (D depends on θ₂ only)."""
        alpha, beta, delta = self._inertia_constants()
        c2 = torch.cos(theta2)
        return alpha + 2.0 * beta * c2, delta + beta * c2, torch.full_like(theta2, delta)

    def inertia_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """D(θ): (B, 2) joint angles → (B, 2, 2), symmetric positive definite (module docstring)."""
        d11, d12, d22 = self._inertia_entries(theta[:, 1])
        return torch.stack([torch.stack([d11, d12], dim=1), torch.stack([d12, d22], dim=1)], dim=1)

    def coriolis_matrix(self, theta: torch.Tensor, dtheta: torch.Tensor) -> torch.Tensor:
        """C(θ, θ̇): (B, 2), (B, 2) → (B, 2, 2), the Christoffel form (Ḋ − 2C skew-symmetric)."""
        _, lc2, _, _ = self._geometry()
        eta = self.m2 * self.l1 * lc2 * torch.sin(theta[:, 1])
        dth1, dth2 = dtheta.unbind(dim=1)
        row1 = torch.stack([-eta * dth2, -eta * (dth1 + dth2)], dim=1)
        row2 = torch.stack([eta * dth1, torch.zeros_like(eta)], dim=1)
        return torch.stack([row1, row2], dim=1)

    def gravity_torque(self, theta: torch.Tensor) -> torch.Tensor:
        """g(θ) = ∂P/∂θ: (B, 2) → (B, 2), P the potential energy (θ₁ from the downward vertical)."""
        lc1, lc2, _, _ = self._geometry()
        th1, th2 = theta.unbind(dim=1)
        outer = self.g * self.m2 * lc2 * torch.sin(th1 + th2)
        return torch.stack(
            [self.g * (self.m1 * lc1 + self.m2 * self.l1) * torch.sin(th1) + outer, outer], dim=1
        )

    def link_accelerations(self, x: torch.Tensor) -> torch.Tensor:
        """θ̈ = D(θ)⁻¹ (−k(θ − θᵐ) − ξθ̇ − C(θ, θ̇)θ̇ − g(θ)): (B, 8) → (B, 2).

        By `torch.linalg.solve`, or by the closed-form 2 × 2 inverse with `closed_form_inverse=True`.
        """
        theta, theta_m, dtheta = x[:, 0:2], x[:, 2:4], x[:, 4:6]
        coriolis = (self.coriolis_matrix(theta, dtheta) @ dtheta.unsqueeze(2)).squeeze(2)
        rhs = -self.k * (theta - theta_m) - self.xi * dtheta - coriolis - self.gravity_torque(theta)
        if not self.closed_form_inverse:
            return torch.linalg.solve(self.inertia_matrix(theta), rhs)
        d11, d12, d22 = self._inertia_entries(theta[:, 1])
        det = d11 * d22 - d12 * d12
        r1, r2 = rhs.unbind(dim=1)
        return torch.stack([(d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det], dim=1)

    # -- the SDE ------------------------------------------------------------------------------------
    def f(self, x: torch.Tensor) -> torch.Tensor:
        ddtheta = self.link_accelerations(x)
        spring = self.k * (x[:, 0:2] - x[:, 2:4])
        return torch.cat([x[:, 4:8], ddtheta, spring / self.Jm], dim=1)

    def G(self, x: torch.Tensor) -> torch.Tensor:
        G = x.new_zeros(x.shape[0], 8, 2)
        G[:, self.DTHETA1M, 0] = 1.0 / self.Jm
        G[:, self.DTHETA2M, 1] = 1.0 / self.Jm
        return G

    def diffusion(self, x: torch.Tensor) -> torch.Tensor:
        return self.sigma * self.G(x)

    def max_step(self) -> float:
        """0.1 / ω_max with ω_max = √((k + κ_g)(1/Jm + 1/λ_D)), a bound on the fastest spring–motor mode.

        λ_D is the smallest eigenvalue of D(θ) over all θ₂ (D is affine in cos θ₂ and λ_min concave, so it
        is attained at θ₂ = 0 or π) and κ_g = g₀(m₁l_c1 + m₂l₁ + 2m₂l_c2) bounds the gravity stiffness
        ‖∂g/∂θ‖; with the defaults ω_max ≈ 60 rad/s (the lightly damped mode of the light outer link), so a
        0.01 s control period is integrated in 6 RK4 steps. Velocity-dependent (Coriolis) terms are not in
        the bound: at joint rates far above ω_max, choose a smaller step.
        """
        lc1, lc2, _, _ = self._geometry()
        alpha, beta, delta = self._inertia_constants()
        lam = math.inf
        for c2 in (-1.0, 1.0):
            d11, d12, d22 = alpha + 2.0 * beta * c2, delta + beta * c2, delta
            lam = min(lam, 0.5 * (d11 + d22) - math.hypot(0.5 * (d11 - d22), d12))
        kappa = self.g * (self.m1 * lc1 + self.m2 * self.l1 + 2.0 * self.m2 * lc2)
        return 0.1 / math.sqrt((self.k + kappa) * (1.0 / self.Jm + 1.0 / lam))
