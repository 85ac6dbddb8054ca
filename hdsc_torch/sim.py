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
from torch.utils.checkpoint import checkpoint
from tqdm.auto import tqdm

from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyResult
from hdsc_torch.systems.base import ControlAffineSDE

Controller = Callable[[torch.Tensor], "torch.Tensor | SafetyResult"]

#: the per-period flags recorded from a controller that returns a `SafetyResult`
FLAGS = ("certified", "recovery", "feasible", "lyapunov_in_domain")

__all__ = ["FLAGS", "Controller", "Rollout", "Trajectory", "rollout", "simulate"]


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
    noise: torch.Tensor | None = None,
    progress: bool | None = None,
) -> Rollout:
    """Roll out `controller` from `x0` (B, n) for `T` seconds with control period `dt` (no gradients).

    Args:
        system: the SDE.
        controller: maps states (B, n) to controls (B, m), or to a `SafetyResult` (a `SafetyLayer.solve`),
            whose flags are then recorded. It runs with autograd enabled (the towers need it).
        x0: (B, n) initial states.
        T, dt: horizon and control period (s); S = round(T / dt) periods.
        barriers: functions h_j (B, n) → (B,) whose sign defines safety (h_j > 0 is safe).
        generator: the source of the Brownian increments, drawn period by period (a seed reproduces the
            rollout exactly).
        integrator: the scheme; default `Integrator.for_system(system, dt)`.
        noise: the increments drawn beforehand, (S, B, substeps, w), instead of `generator` (per-episode
            noise, as training draws it).
        progress: a progress bar (tqdm, on standard error): None shows one for rollouts that take longer
            than 2 s when standard error is a terminal; True / False force it on / off.
    """
    if not (isinstance(T, float | int) and T > 0):
        raise ValueError(f"T must be a float > 0, got {T!r}")
    integrator, steps = _check_rollout(system, x0, round(T / dt) if dt > 0 else 0, dt, integrator, noise)
    B = x0.shape[0]
    x = x0.clone()
    record = _Record(x, _barrier_values(barriers, x), system.control_dim)
    bar = tqdm(range(steps), desc="rollout", unit="step", delay=2.0, leave=False, disable=_disable(progress))
    for k in bar:
        dW = (
            integrator.noise(B, system, dt, generator, dtype=x.dtype, device=x.device)
            if noise is None
            else noise[k]
        )
        with torch.enable_grad():
            out, u, x_next, finite = _period(controller, system, integrator, dt, x, record.alive, dW)
        u, x_next = u.detach(), x_next.detach()
        if isinstance(out, SafetyResult):
            out = _detached(out)
        h_next = _barrier_values(barriers, x_next)
        crossing = _bridge_probability(barriers, system, x, record.h[-1], h_next, dt) if barriers else None
        record.period(out, u, x_next, h_next, finite, crossing)
        x = x_next
    bar.close()
    return record.rollout(dt, integrator)


def _period(controller, system, integrator, dt, x, alive, dW):
    """One control period of every trajectory: the control at x, the state after the period (frozen where
    not alive or not finite). Returns `(controller output, u, x_next, finite)`; differentiable."""
    out = controller(x)
    u = out.u if isinstance(out, SafetyResult) else out
    u = torch.where(alive[:, None], u.to(x.dtype), torch.zeros((), dtype=x.dtype, device=x.device))
    x_next = integrator.step(system, x, u, dt, dW)
    finite = torch.isfinite(x_next).all(dim=1)
    x_next = torch.where((alive & finite)[:, None], x_next, x)
    return out, u, x_next, finite


def _detached(out: SafetyResult) -> SafetyResult:
    return SafetyResult(**{k: v.detach() if isinstance(v, torch.Tensor) else v for k, v in vars(out).items()})


def _check_rollout(system, x0, steps, dt, integrator, noise) -> tuple[Integrator, int]:
    system.check_state(x0, "x0")
    if not (isinstance(dt, float | int) and dt > 0):
        raise ValueError(f"dt must be a float > 0, got {dt!r}")
    integrator = Integrator.for_system(system, dt) if integrator is None else integrator
    shape = (steps, x0.shape[0], integrator.substeps, system.noise_dim)
    if noise is not None and tuple(noise.shape) != shape:
        raise ValueError(f"noise must have shape {shape} (periods, B, substeps, w), got {tuple(noise.shape)}")
    return integrator, steps


@dataclass
class Trajectory:
    """A differentiable batch of B closed-loop trajectories of S periods, K barriers (`rollout`).

    Attributes:
        x: (S + 1, B, n) states.  u: (S, B, m) controls (0 once frozen).  h: (S + 1, B, K) barrier values.
        alive: (S, B) the trajectory was running at the start of period k.
        delta: (S, B) the Lyapunov slack.
        elastic: (S, B, K) max(0, −(a_k + b_kᵀu)) / ‖(a_k, b_k)‖, the normalised violation of each in-domain
            hard row (non-zero only where the QP was infeasible).
        margin: (S, B, K) min_i ψ_i of each barrier tower (`SafetyResult.barrier_margin`).
        flags: `FLAGS` name → (S, B) bool (masked by `alive`).
    """

    x: torch.Tensor
    u: torch.Tensor
    h: torch.Tensor
    alive: torch.Tensor
    delta: torch.Tensor
    elastic: torch.Tensor
    margin: torch.Tensor
    flags: dict[str, torch.Tensor]


def rollout(
    system: ControlAffineSDE,
    controller: Callable[[torch.Tensor], SafetyResult],
    x0: torch.Tensor,
    dt: float,
    noise: torch.Tensor,
    barriers: Sequence[Callable[[torch.Tensor], torch.Tensor]] = (),
    *,
    integrator: Integrator | None = None,
    checkpoint_every: int | None = None,
    truncate_every: int | None = None,
    state_grad_clip: float | None = None,
) -> Trajectory:
    """A differentiable closed-loop rollout for training: gradients flow from every output to x0, to the
    controller's parameters and through the integrator, with the noise `noise` (S, B, substeps, w) fixed
    (pathwise gradients).

    Memory: with `checkpoint_every = W` the periods run in windows of W under activation checkpointing
    (`torch.utils.checkpoint`, non-reentrant): only the states at window boundaries and one window's graph
    are held, and the backward pass recomputes each window from its saved start with the same, pre-drawn
    increments — exact full-horizon gradients. `None` keeps the whole graph. The controller must be
    deterministic (the towers and the exact QP are) and already set up (call it once before: the towers'
    first call checks the relative degree, which the recomputation would not repeat).

    Gradient truncation: with `truncate_every = W` the state is detached every W periods, so that a
    gradient reaches back at most W periods (truncated backpropagation through time). Through a long
    closed loop the exact sensitivity of late states to early ones can grow without bound (measured on the
    three-obstacle car: gradient norms of 1e4 … 1e11 once cars pass close to the goal, where the Lyapunov
    row's reciprocal 1/χ is large); truncation trades that exactness for a usable signal. The gains still
    receive the gradient of every period's control.

    Gradient clipping through time: with `state_grad_clip = c` the gradient flowing back into each state
    x_k is clipped, per trajectory, to norm c — the explosion is bounded while the long-horizon direction
    of the sensitivity is kept. On the three-obstacle car the exact gradient norm reached 1e4 … 1e11 and
    training from d = 0 ended with 0/1000 goals; with c = 0.1 the norm stayed below 2 and 200/200 held-out
    cars reached the goal (truncation to 25 or 100 periods: 1 and 6 of 200).
    """
    integrator, steps = _check_rollout(system, x0, noise.shape[0], dt, integrator, noise)
    alive = (_barrier_values(barriers, x0) > 0).all(dim=1)
    x, parts = x0, []
    window = min(w for w in (checkpoint_every, truncate_every, steps) if w)
    for k0 in range(0, steps, window):
        if truncate_every and k0 and k0 % truncate_every == 0:
            x = x.detach()
        args = (
            controller,
            system,
            integrator,
            dt,
            tuple(barriers),
            x,
            alive,
            noise[k0 : k0 + window],
            state_grad_clip,
        )
        out = checkpoint(_window, *args, use_reentrant=False) if checkpoint_every else _window(*args)
        x, alive = out["x"][-1], out["alive_next"]
        parts.append(out)
    cat = {
        key: torch.cat([p[key] for p in parts])
        for key in ("x", "u", "h", "alive", "delta", "elastic", "margin")
    }
    flags = {name: torch.cat([p["flags"][name] for p in parts]) for name in FLAGS}
    h0 = _barrier_values(barriers, x0)
    return Trajectory(
        x=torch.cat([x0[None], cat["x"]]),
        u=cat["u"],
        h=torch.cat([h0[None], cat["h"]]),
        alive=cat["alive"],
        delta=cat["delta"],
        elastic=cat["elastic"],
        margin=cat["margin"],
        flags=flags,
    )


def _clip_rows(limit: float):
    def hook(g: torch.Tensor) -> torch.Tensor:
        norm = torch.linalg.vector_norm(g, dim=1, keepdim=True)
        return g * (limit / norm.clamp_min(limit))

    return hook


def _window(controller, system, integrator, dt, barriers, x, alive, noise, state_grad_clip=None) -> dict:
    """Periods `noise.shape[0]` of `rollout` from (x, alive): stacked per-period outputs."""
    keys = ("x", "u", "h", "alive", "delta", "elastic", "margin")
    acc: dict[str, list] = {k: [] for k in keys}
    flags: dict[str, list] = {name: [] for name in FLAGS}
    for k in range(noise.shape[0]):
        res, u, x_next, finite = _period(controller, system, integrator, dt, x, alive, noise[k])
        if state_grad_clip is not None and x_next.requires_grad:
            x_next.register_hook(_clip_rows(state_grad_clip))
        h_next = _barrier_values(barriers, x_next)
        norm = torch.linalg.vector_norm(torch.cat([res.a[..., None], res.b], dim=-1), dim=-1).clamp_min(
            1e-300
        )
        acc["x"].append(x_next)
        acc["u"].append(u)
        acc["h"].append(h_next)
        acc["alive"].append(alive)
        acc["delta"].append(torch.where(alive, res.delta, torch.zeros_like(res.delta)))
        acc["elastic"].append(
            torch.where(alive[:, None], res.barrier_violation / norm, torch.zeros_like(norm))
        )
        acc["margin"].append(res.barrier_margin)
        for name in FLAGS:
            flags[name].append(getattr(res, name) & alive)
        alive = alive & finite & (h_next > 0).all(dim=1)
        x = x_next
    out = {k: torch.stack(v) for k, v in acc.items()}
    out["flags"] = {name: torch.stack(v) for name, v in flags.items()}
    out["alive_next"] = alive
    return out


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
