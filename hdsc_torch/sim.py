"""Batched closed-loop rollouts: one control per period (zero-order hold), a stable integrator, flags.

For k = 0 … S − 1, with Δt the control period:

    u_k = π(x_k)                                   (a tensor, or a `SafetyResult` and its flags)
    x_{k+1} = Integrator.step(x_k, u_k, Δt, ΔW_k)   (sub-stepped within the period, `hdsc_torch.integrators`)

A trajectory whose state reaches h_j(x) ≤ 0 for a barrier h_j has violated safety: it is frozen there and
counted. A trajectory whose state stops being finite has diverged: it is frozen at its last finite state
and counted (a diverging integration is reported, never raised mid-batch). The controller runs on the whole
batch every period, frozen trajectories included (no host synchronisation to compact the batch); their
controls are recorded as 0.

Euler-type schemes miss crossings between period ends. For each period with h_k, h_{k+1} > 0 the
Brownian-bridge estimate of the probability that h crossed zero in between is
exp(−2 h_k h_{k+1} / (s_k² Δt)), s_k² = ‖∇h(x_k)ᵀ Σ(x_k)‖² the diffusion coefficient of h; `Rollout`
combines them into a per-trajectory crossing probability (`docs/theory.md` §8).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyResult
from hdsc_torch.systems.base import ControlAffineSDE

Controller = Callable[[torch.Tensor], "torch.Tensor | SafetyResult"]

#: the per-period flags recorded from a controller that returns a `SafetyResult`
FLAGS = ("certified", "recovery", "feasible", "lyapunov_in_domain")

__all__ = ["FLAGS", "Controller", "Rollout", "simulate"]


@dataclass
class Rollout:
    """A batch of B closed-loop trajectories of S control periods, K barriers.

    Attributes:
        t: (S + 1,) times.  x: (S + 1, B, n) states.  u: (S, B, m) controls (0 once frozen).
        h: (S + 1, B, K) barrier values h_j(x).
        alive: (S, B) True where the trajectory was still running in period k (neither violated nor
            diverged at its start): the periods that count in per-step rates.
        violated: (B,) True where some h_j(x_k) ≤ 0 at a period end.
        diverged: (B,) True where the integration stopped being finite.
        bridge_probability: (B,) probability that the trajectory crossed some h_j = 0 between period ends
            or at one (1 for violated trajectories), from the Brownian-bridge correction.
        flags: `FLAGS` name → (S, B) bool, when the controller returned `SafetyResult`s; else empty.
        delta: (S, B) the Lyapunov slack, when the controller returned `SafetyResult`s; else None.
        dt: the control period.  integrator: the scheme used.
    """

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    h: torch.Tensor
    alive: torch.Tensor
    violated: torch.Tensor
    diverged: torch.Tensor
    bridge_probability: torch.Tensor
    dt: float
    integrator: Integrator
    flags: dict[str, torch.Tensor] = field(default_factory=dict)
    delta: torch.Tensor | None = None


@torch.no_grad()
def simulate(
    system: ControlAffineSDE,
    controller: Controller,
    x0: torch.Tensor,
    T: float,
    dt: float,
    barriers: Sequence[Callable[[torch.Tensor], torch.Tensor]] = (),
    generator: torch.Generator | None = None,
    *,
    integrator: Integrator | None = None,
    progress: bool | None = None,
) -> Rollout:
    """Roll out `controller` from `x0` (B, n) for `T` seconds with control period `dt`.

    Args:
        system: the SDE.
        controller: maps states (B, n) to controls (B, m), or to a `SafetyResult` (a `SafetyLayer.solve`),
            whose flags are then recorded. It runs with autograd enabled (the towers need it).
        x0: (B, n) initial states.
        T, dt: horizon and control period (s); S = round(T / dt) periods.
        barriers: functions h_j (B, n) → (B,) whose sign defines safety (h_j > 0 is safe).
        generator: the source of the Brownian increments (a seed reproduces the rollout exactly).
        integrator: the scheme; default `Integrator.for_system(system, dt)`.
        progress: a progress bar (tqdm, on standard error): None shows one for rollouts that take longer
            than 2 s when standard error is a terminal; True / False force it on / off.
    """
    system.check_state(x0, "x0")
    if not (isinstance(T, float | int) and isinstance(dt, float | int) and dt > 0 and T > 0):
        raise ValueError(f"T and dt must be floats > 0, got T={T!r}, dt={dt!r}")
    integrator = Integrator.for_system(system, dt) if integrator is None else integrator
    steps = round(T / dt)
    B = x0.shape[0]
    x = x0.clone()
    record = _Record(x, _barrier_values(barriers, x), system.control_dim)
    bar = tqdm(range(steps), desc="rollout", unit="step", delay=2.0, leave=False, disable=_disable(progress))
    for _ in bar:
        alive = record.alive
        with torch.enable_grad():
            out = controller(x)
        u = out.u if isinstance(out, SafetyResult) else out
        u = torch.where(alive[:, None], u.detach().to(x.dtype), torch.zeros_like(u, dtype=x.dtype))
        dW = integrator.noise(B, system, dt, generator, dtype=x.dtype, device=x.device)
        x_next = integrator.step(system, x, u, dt, dW)
        finite = torch.isfinite(x_next).all(dim=1)
        x_next = torch.where((alive & finite)[:, None], x_next, x)
        h_next = _barrier_values(barriers, x_next)
        crossing = _bridge_probability(barriers, system, x, record.h[-1], h_next, dt) if barriers else None
        record.period(out, u, x_next, h_next, finite, crossing)
        x = x_next
    bar.close()
    return record.rollout(dt, integrator)


@dataclass
class _Record:
    """What `simulate` keeps, period by period."""

    x0: torch.Tensor
    h0: torch.Tensor
    control_dim: int

    def __post_init__(self) -> None:
        B = self.x0.shape[0]
        self.xs, self.us, self.h, self.alive_steps, self.deltas = [self.x0], [], [self.h0], [], []
        self.flags: dict[str, list[torch.Tensor]] = {name: [] for name in FLAGS}
        self.alive = (self.h0 > 0).all(dim=1)
        self.diverged = torch.zeros(B, dtype=torch.bool, device=self.x0.device)
        self.log_no_cross = torch.zeros(B, dtype=self.x0.dtype, device=self.x0.device)

    def period(self, out, u, x_next, h_next, finite, crossing) -> None:
        """Record one period: the controller's answer, the next state, and who is still running."""
        alive = self.alive
        if isinstance(out, SafetyResult):
            for name in FLAGS:
                self.flags[name].append(getattr(out, name) & alive)
            self.deltas.append(out.delta.detach().to(x_next.dtype))
        if crossing is not None:  # the Brownian-bridge probability of a crossing within the period
            p = torch.where(
                (self.h[-1] > 0) & (h_next > 0) & alive[:, None], crossing, torch.zeros_like(crossing)
            )
            self.log_no_cross = self.log_no_cross + torch.log1p(-p.clamp(max=1 - 1e-16)).sum(dim=1)
        self.diverged = self.diverged | (alive & ~finite)
        self.alive_steps.append(alive)
        self.us.append(u)
        self.xs.append(x_next)
        self.h.append(h_next)
        self.alive = alive & finite & (h_next > 0).all(dim=1)

    def rollout(self, dt: float, integrator: Integrator) -> Rollout:
        x0 = self.x0
        B, steps = x0.shape[0], len(self.us)
        h_all = torch.stack(self.h)
        violated = (h_all <= 0).any(dim=2).any(dim=0)
        bridge = torch.where(violated, torch.ones_like(self.log_no_cross), -torch.expm1(self.log_no_cross))
        empty = torch.zeros(0, B, dtype=torch.bool, device=x0.device)
        return Rollout(
            t=torch.arange(steps + 1, dtype=x0.dtype, device=x0.device) * dt,
            x=torch.stack(self.xs),
            u=torch.stack(self.us) if self.us else x0.new_zeros(0, B, self.control_dim),
            h=h_all,
            alive=torch.stack(self.alive_steps) if self.alive_steps else empty,
            violated=violated,
            diverged=self.diverged,
            bridge_probability=bridge,
            dt=float(dt),
            integrator=integrator,
            flags={name: torch.stack(v) for name, v in self.flags.items() if v},
            delta=torch.stack(self.deltas) if self.deltas else None,
        )


def _bridge_probability(barriers, system, x, h_now, h_next, dt) -> torch.Tensor:
    """exp(−2 h_k h_{k+1} / (s_k² Δt)) per barrier (B, K), s_k² = ‖∇h(x_k)ᵀΣ(x_k)‖²."""
    s2 = torch.stack([_diffusion_of(h, system, x) for h in barriers], dim=1)
    return torch.exp(-2 * h_now * h_next / (s2.clamp_min(1e-300) * dt))


def _disable(progress: bool | None) -> bool | None:
    return None if progress is None else not progress  # tqdm: None = off unless a terminal


def _barrier_values(
    barriers: Sequence[Callable[[torch.Tensor], torch.Tensor]], x: torch.Tensor
) -> torch.Tensor:
    if not barriers:
        return x.new_zeros(x.shape[0], 0)
    return torch.stack([h(x) for h in barriers], dim=1)


def _diffusion_of(h: Callable, system: ControlAffineSDE, x: torch.Tensor) -> torch.Tensor:
    """s² = ‖∇h(x)ᵀ Σ(x)‖² (B,), without graph."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(h(xg).sum(), xg)
    return (torch.einsum("bn,bnw->bw", g, system.diffusion(x)) ** 2).sum(dim=1)
