"""Batched Euler–Maruyama closed-loop rollouts.

    x_{k+1} = x_k + (f(x_k) + G(x_k) u_k) Δt + Σ(x_k) √Δt ξ_k,       ξ_k ~ N(0, I_w),   u_k = π(x_k)

(noise increments scale with √Δt). A trajectory whose state reaches h_j(x) ≤ 0 for a barrier h_j has
violated safety: it is frozen there (the towers are undefined outside the safe set) and counted.

Euler–Maruyama misses crossings between steps. For each step with h_k, h_{k+1} > 0 the Brownian-bridge
estimate of the probability that h crossed zero in between is exp(−2 h_k h_{k+1} / (s_k² Δt)), with
s_k² = ‖∇h(x_k)ᵀ Σ(x_k)‖² the diffusion coefficient of h (DESIGN section 3); :class:`Rollout` combines them
into a per-trajectory crossing probability.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from hdsc_torch.systems.base import ControlAffineSDE

Controller = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Rollout:
    """A batch of B closed-loop trajectories of S steps, K barriers.

    Attributes:
        t: (S + 1,) times.  x: (S + 1, B, n) states.  u: (S, B, m) controls (0 after a violation).
        h: (S + 1, B, K) barrier values h_j(x).
        violated: (B,) True where some h_j(x_k) ≤ 0 at a simulated step.
        bridge_probability: (B,) probability that the trajectory crossed some h_j = 0 between steps or at
            one (1 for violated trajectories), from the Brownian-bridge correction.
    """

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    h: torch.Tensor
    violated: torch.Tensor
    bridge_probability: torch.Tensor


def _diffusion_of(h: Callable, system: ControlAffineSDE, x: torch.Tensor) -> torch.Tensor:
    """s² = ‖∇h(x)ᵀ Σ(x)‖² (B,), without graph."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(h(xg).sum(), xg)
    S = system.diffusion(x)
    return (torch.einsum("bn,bnw->bw", g, S) ** 2).sum(dim=1)


@torch.no_grad()
def simulate(
    system: ControlAffineSDE,
    controller: Controller,
    x0: torch.Tensor,
    T: float,
    dt: float,
    barriers: Sequence[Callable[[torch.Tensor], torch.Tensor]] = (),
    generator: torch.Generator | None = None,
) -> Rollout:
    """Roll out ``controller`` from ``x0`` (B, n) for ``T`` seconds with step ``dt``.

    ``controller`` maps the states of the still-safe trajectories (B', n) to controls (B', m); wrap it in
    ``torch.enable_grad()`` inside if it differentiates (the towers do this themselves).
    """
    system.check_state(x0, "x0")
    if not (dt > 0 and T > 0):
        raise ValueError(f"T and dt must be > 0, got T={T}, dt={dt}")
    steps = round(T / dt)
    B, m = x0.shape[0], system.control_dim
    x = x0.clone()
    xs, us, hs = [x.clone()], [], []
    alive = torch.ones(B, dtype=torch.bool, device=x0.device)
    log_no_cross = torch.zeros(B, dtype=x0.dtype, device=x0.device)

    def barrier_values(x: torch.Tensor) -> torch.Tensor:
        if not barriers:
            return x.new_zeros(x.shape[0], 0)
        return torch.stack([h(x) for h in barriers], dim=1)

    h_now = barrier_values(x)
    hs.append(h_now)
    alive &= (h_now > 0).all(dim=1)
    for _ in range(steps):
        u = x.new_zeros(B, m)
        idx = torch.nonzero(alive).flatten()
        if idx.numel():
            xa = x[idx]
            with torch.enable_grad():
                ua = controller(xa)
            u[idx] = ua.detach().to(x.dtype)
            f, G, S = system.dynamics(xa)
            noise = torch.randn(
                idx.numel(), system.noise_dim, dtype=x.dtype, device=x.device, generator=generator
            )
            drift = f + torch.einsum("bnm,bm->bn", G, u[idx])
            x_next = xa + drift * dt + torch.einsum("bnw,bw->bn", S, noise) * dt**0.5
            s2 = torch.stack([_diffusion_of(h, system, xa) for h in barriers], 1) if barriers else None
            x[idx] = x_next
        us.append(u)
        xs.append(x.clone())
        h_next = barrier_values(x)
        if barriers and idx.numel():
            h0, h1 = h_now[idx], h_next[idx]
            both = (h0 > 0) & (h1 > 0)
            p = torch.where(both, torch.exp(-2 * h0 * h1 / (s2.clamp_min(1e-300) * dt)), torch.zeros_like(h0))
            log_no_cross[idx] += torch.log1p(-p.clamp(max=1 - 1e-16)).sum(dim=1)
        hs.append(h_next)
        alive &= (h_next > 0).all(dim=1)
        h_now = h_next
    h_all = torch.stack(hs)
    violated = (h_all <= 0).any(dim=2).any(dim=0) if barriers else torch.zeros(B, dtype=torch.bool)
    bridge = torch.where(violated, torch.ones_like(log_no_cross), -torch.expm1(log_no_cross))
    t = torch.arange(steps + 1, dtype=x0.dtype, device=x0.device) * dt
    return Rollout(
        t, torch.stack(xs), torch.stack(us) if us else x.new_zeros(0, B, m), h_all, violated, bridge
    )
