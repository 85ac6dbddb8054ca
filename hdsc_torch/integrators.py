"""Integrating the SDE over one control period under a zero-order-hold control (`docs/theory.md` §7).

The closed loop solves one QP per control period Δt and holds its control u_k over the period. Within the
period the SDE `dx = (f(x) + G(x) u_k) dt + Σ(x) dW` is integrated in `substeps` steps of size
h = Δt / substeps, each from its Brownian increments ΔW_j ~ N(0, h I_w):

| method    | one step x_j → x_{j+1}                                  | strong / weak order | σ = 0 |
|-----------|---------------------------------------------------------|---------------------|-------|
| `"euler"` | x_j + F(x_j) h + Σ(x_j) ΔW_j  (Euler–Maruyama)           | ½ / 1 (additive: 1) | 1     |
| `"rk4"`   | Φ_h(x_j) + Σ(x_j) ΔW_j, Φ_h the classical RK4 step of F   | ½ / 1 (additive: 1) | 4     |

with F(x) = f(x) + G(x) u_k. Both are Itô schemes (Σ at the start of the step) and consistent for any
Σ(x), in the span of G or not, commuting or not: the general-noise setting leaves no higher strong order
without Lévy areas, which is why well-kept SDE libraries offer only Euler–Maruyama for it (torchsde's
`"euler"`). What `"rk4"` buys is the drift: on a stiff, lightly damped system such as the elastic
pendulum (ω ≈ 35 rad/s) Euler–Maruyama at Δt = 0.01 (ωΔt = 0.35) diverges, while RK4's stability region
covers |ωh| < 2.8 and its phase error per step is (ωh)⁵/120. A system states the internal step at which its
default scheme is accurate (`ControlAffineSDE.max_step`), and `Integrator.for_system` sub-steps accordingly.

Why hand-written rather than torchsde: the control changes every period and the step must run inside a
differentiable, batched closed loop of thousands of periods; `benchmarks/integrators.py` measures the
per-period cost of `torchsde.sdeint` against `Integrator.step` side by side.

Everything is out-of-place (no writes into tensors that may need grad), so the step is differentiable with
respect to x, u and the system's tensors; the noise is an explicit input, drawn by `Integrator.noise` from
a `torch.Generator`, so that a seed reproduces a path exactly (and a recomputation can reuse it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from hdsc_torch._config import check_option
from hdsc_torch.systems.base import ControlAffineSDE

Scheme = Literal["euler", "rk4"]

__all__ = ["Integrator", "Scheme"]


@dataclass(frozen=True)
class Integrator:
    """A scheme and a number of sub-steps per control period.

    Attributes:
        method: `"euler"` (Euler–Maruyama) or `"rk4"` (RK4 drift, Euler–Maruyama noise); see the module.
        substeps: steps per control period (≥ 1).
    """

    method: Scheme = "rk4"
    substeps: int = 1

    def __post_init__(self) -> None:
        check_option("method", self.method, Scheme)
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps must be an int >= 1, got {self.substeps!r}")

    @classmethod
    def for_system(
        cls, system: ControlAffineSDE, dt: float, method: Scheme | None = None, substeps: int | None = None
    ) -> Integrator:
        """The system's default scheme, sub-stepped so that no internal step exceeds `system.max_step()`.

        `method` and `substeps` override the defaults where given.
        """
        if not (isinstance(dt, float | int) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite float > 0, got {dt!r}")
        method = system.default_integrator if method is None else method
        if substeps is None:
            h = system.max_step()
            substeps = 1 if h is None else max(1, math.ceil(dt / h - 1e-9))
        return cls(method, substeps)

    def noise(
        self,
        batch: int,
        system: ControlAffineSDE,
        dt: float,
        generator: torch.Generator | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        periods: int | None = None,
    ) -> torch.Tensor:
        """Brownian increments ΔW ~ N(0, (dt / substeps) I) for one period, (B, substeps, w), or for
        `periods` periods at once, (periods, B, substeps, w): drawn up front, so that a recomputation
        (gradient checkpointing) reuses exactly the same path."""
        shape = (batch, self.substeps, system.noise_dim)
        if periods is not None:
            shape = (periods, *shape)
        xi = torch.randn(shape, generator=generator, dtype=dtype, device=device)
        return xi * math.sqrt(dt / self.substeps)

    def step(
        self, system: ControlAffineSDE, x: torch.Tensor, u: torch.Tensor, dt: float, dW: torch.Tensor
    ) -> torch.Tensor:
        """The state after one control period `dt` from `x` (B, n) under the held control `u` (B, m), driven
        by the increments `dW` (B, substeps, w) of `noise`. Differentiable, out-of-place."""
        if dW.shape != (x.shape[0], self.substeps, system.noise_dim):
            raise ValueError(
                f"dW must have shape {(x.shape[0], self.substeps, system.noise_dim)} (B, substeps, w), "
                f"got {tuple(dW.shape)}"
            )
        h = dt / self.substeps
        u = u.to(x.dtype)
        dW = dW.to(x.dtype)
        for j in range(self.substeps):
            f, G, S = system.dynamics(x)
            # batched matrix-vector products as `bmm`: the kernel `einsum` dispatches to, bit for bit, without
            # its 10–20 µs of parsing and views per call (20 calls per RK4 period; measured 2026-12-24:
            # 16.7 against 6.0 µs at B = 32, 39.6 against 20.0 µs at B = 256)
            diffusion = torch.bmm(S, dW[:, j].unsqueeze(-1)).squeeze(-1)
            k1 = f + torch.bmm(G, u.unsqueeze(-1)).squeeze(-1)
            if self.method == "euler":
                x = x + h * k1 + diffusion
                continue
            k2 = _drift(system, x + (0.5 * h) * k1, u)
            k3 = _drift(system, x + (0.5 * h) * k2, u)
            k4 = _drift(system, x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4) + diffusion
        return x


def _drift(system: ControlAffineSDE, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """F(x) = f(x) + G(x) u (B, n)."""
    return system.f(x) + torch.bmm(system.G(x), u.unsqueeze(-1)).squeeze(-1)
