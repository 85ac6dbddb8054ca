"""Batched closed-loop rollouts: one control per period (zero-order hold), a stable integrator, flags.

For k = 0 … S − 1, with Δt the control period:

    u_k = π(x_k)                                   (a tensor, or a `SafetyResult` and its flags)
    x_{k+1} = Integrator.step(x_k, u_k, Δt, ΔW_k)   (sub-stepped within the period, `hdsc_torch.integrators`)

One loop, `simulate`, runs every closed loop of the package, evaluation and training alike, and one
recorder keeps what it produces, a `Rollout`. How gradients flow through it is a strategy passed to it (as
diffrax passes `adjoint=`): `gradients=None` records no graph; `Backprop(...)` keeps the whole graph, or
checkpointed windows, or truncated windows, with an optional per-state gradient clip.

A trajectory whose state reaches h_j(x) ≤ 0 for a barrier h_j has violated safety: it is frozen there and
counted. A trajectory whose state stops being finite has diverged: it is frozen at its last finite state
and counted (a diverging integration is reported, never raised mid-batch). The controller runs on the whole
batch every period, frozen trajectories included (no host synchronisation to compact the batch); their
controls are recorded as 0.

**Compiled periods.** With `compile=True` one period — the controller (towers → rows → QP), the control mask,
the integrator, the barrier values at the new state and, without gradients, the Brownian-bridge crossing
estimate below — runs as a program compiled by `torch.compile` for the batch's shape, forward and backward.
Its controller must be traceable (`SafetyLayer.solve_traced`: the active sets come from a candidate list
fixed by the rows' structure, and nothing waits on the host). The eager path
stays the reference; the tests hold the two to 1e−12 in states and gradients. What is rare in a closed loop
has no Python branch on data either, and the program is compiled whole (`fullgraph`): where some sample's
active-set candidate fails to verify, the QP's full test is a `torch.cond` in the program
(`hdsc_torch.qp._exact.solve_fixed`); where some sample's hard QP is infeasible, the elastic re-solve is
one opaque operator that runs the eager re-solve of those samples (`hdsc_torch._elastic_op`), so that
inductor does not compile the elastic problem, half of the period's graph otherwise. Compilation is paid
once per batch shape and gradient mode; inductor keeps its result in its on-disk cache, which later
processes reuse (`benchmarks/rollout.py` prints the compile time next to each figure).

Euler-type schemes miss crossings between period ends. For each period with h_k, h_{k+1} > 0 the
Brownian-bridge estimate of the probability that h crossed zero in between is
exp(−2 h_k h_{k+1} / (s_k² Δt)), s_k² = ‖∇h(x_k)ᵀ Σ(x_k)‖² the diffusion coefficient of h (∇h by
`torch.func.grad`, inside the period); `Rollout` combines them into a per-trajectory crossing probability
(`docs/theory.md` §8).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch.utils.checkpoint import checkpoint
from tqdm.auto import tqdm

from hdsc_torch._compile import allow_programs_per_function, silence_torch_deprecation
from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyResult
from hdsc_torch.systems.base import ControlAffineSDE

Controller = Callable[[torch.Tensor], "torch.Tensor | SafetyResult"]

#: the per-period flags recorded from a controller that returns a `SafetyResult` (the last four say where a
#: safeguard of the QP bound, the final check failed, or the noise margin was capped: `hdsc_torch.layer`,
#: `docs/theory.md` §5 and §7)
FLAGS = (
    "certified",
    "recovery",
    "feasible",
    "lyapunov_in_domain",
    "check_failed",
    "slack_weight_capped",
    "target_scaled",
    "margin_capped",
)

__all__ = ["FLAGS", "Backprop", "Controller", "Rollout", "simulate"]


@dataclass(frozen=True)
class Backprop:
    """Gradients through the closed loop: pathwise, with the Brownian increments fixed, from every output
    to x0, to the controller's parameters and through the integrator. Without options the whole graph is
    kept and the gradients are exact.

    Attributes:
        checkpoint_every: W: the periods run in windows of W under activation checkpointing
            (`torch.utils.checkpoint`, non-reentrant): only the states at window boundaries and one window's
            graph are held, and the backward pass recomputes each window from its saved start with the
            same, pre-drawn increments — exact full-horizon gradients at a fraction of the memory. The
            controller must be deterministic (the towers and the exact QP are).
        truncate_every: W: the state is detached every W periods, so that a gradient reaches back at most
            W periods (truncated backpropagation through time). Through a long closed loop the exact
            sensitivity of late states to early ones can grow without bound (measured on the three-obstacle
            car: gradient norms of 1e4 … 1e11 once cars pass close to the goal, where the Lyapunov row's
            reciprocal 1/χ is large); truncation trades that exactness for a usable signal. The gains still
            receive the gradient of every period's control.
        state_grad_clip: c: the gradient flowing back into each state x_k^b of the B trajectories is
            clipped, per trajectory, to norm c/B — for a loss L = (1/B) Σ_b ℓ_b, a batch mean, that bounds
            ‖∂ℓ_b/∂x_k^b‖, the trajectory's own term, by c, whatever the batch size (a bound on the gradient
            of the mean itself would loosen B-fold as the batch grows). The explosion is bounded while the
            long-horizon direction of the sensitivity is kept. On the three-obstacle car (B = 32) the exact
            gradient norm reached 1e4 … 1e11 and training from d = 0 ended with 0/1000 goals; with
            c = 3.2 the norm stayed below 2 and 200/200 held-out cars reached the goal (truncation to 25 or
            100 periods: 1 and 6 of 200).
    """

    checkpoint_every: int | None = None
    truncate_every: int | None = None
    state_grad_clip: float | None = None

    def __post_init__(self) -> None:
        for name in ("checkpoint_every", "truncate_every"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be an int >= 1 or None, got {v!r}")
        c = self.state_grad_clip
        if c is not None and (
            isinstance(c, bool) or not isinstance(c, float | int) or not (math.isfinite(c) and c > 0)
        ):
            raise ValueError(f"state_grad_clip must be a finite float > 0 or None, got {c!r}")


@dataclass
class Rollout:
    """A batch of B closed-loop trajectories of S control periods, K barriers (`simulate`).

    Attributes:
        t: (S + 1,) times.  x: (S + 1, B, n) states.  u: (S, B, m) controls (0 once frozen).
        h: (S + 1, B, K) barrier values h_j(x).
        alive: (S, B) True where the trajectory was still running in period k (neither violated nor
            diverged at its start): the periods that count in per-step rates.
        violated: (B,) True where some h_j(x_k) ≤ 0 at a period end.
        diverged: (B,) True where the integration stopped being finite.
        dt: the control period.  integrator: the scheme used.
        flags: `FLAGS` name → (S, B) bool (masked by `alive`), when the controller returned `SafetyResult`s;
            else empty.
        delta: (S, B) the Lyapunov slack (0 once frozen), with `SafetyResult`s; else None.
        elastic: (S, B, K) max(0, −(a_k + b_kᵀu)) / ‖(a_k, b_k)‖, the normalised violation of each
            in-domain hard row (non-zero only where the QP was infeasible; 0 once frozen), with
            `SafetyResult`s; else None.
        margin: (S, B, K) min_i ψ_i of each barrier tower (`SafetyResult.barrier_margin`), with
            `SafetyResult`s; else None.
        bridge_probability: (B,) probability that the trajectory crossed some h_j = 0 between period ends
            or at one (1 for violated trajectories), from the Brownian-bridge correction; None for a rollout
            with gradients (`Backprop`), which does not compute it.

    With `Backprop` every tensor is differentiable (flags and masks aside).
    """

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    h: torch.Tensor
    alive: torch.Tensor
    violated: torch.Tensor
    diverged: torch.Tensor
    dt: float
    integrator: Integrator
    flags: dict[str, torch.Tensor] = field(default_factory=dict)
    delta: torch.Tensor | None = None
    elastic: torch.Tensor | None = None
    margin: torch.Tensor | None = None
    bridge_probability: torch.Tensor | None = None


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
    gradients: Backprop | None = None,
    compile: bool = False,
    progress: bool | None = None,
) -> Rollout:
    """Roll `controller` out from `x0` (B, n) for `T` seconds with control period `dt`.

    Args:
        system: the SDE.
        controller: maps states (B, n) to controls (B, m), or to a `SafetyResult` (`SafetyLayer.solve`),
            whose flags are then recorded. Without gradients it still runs with autograd enabled (the
            reference tower engine needs it); with `compile=True` it must be traceable
            (`SafetyLayer.solve_traced`, after `SafetyLayer.prepare_traced`).
        x0: (B, n) initial states.
        T, dt: horizon and control period (s); S = round(T / dt) periods.
        barriers: functions h_j (B, n) → (B,) whose sign defines safety (h_j > 0 is safe).
        generator: the source of the Brownian increments (a seed reproduces the rollout exactly): drawn
            period by period without gradients, up front with them.
        integrator: the scheme; default `Integrator.for_system(system, dt)`.
        noise: the increments drawn beforehand, (S, B, substeps, w), instead of `generator` (per-episode
            noise, as training draws it).
        gradients: None (no graph: evaluation) or a `Backprop` strategy (training).
        compile: run each period as one compiled program (module docstring); the eager path is the
            reference.
        progress: a progress bar (tqdm, on standard error): None shows one for rollouts that take longer
            than 2 s when standard error is a terminal; True / False force it on / off.
    """
    if isinstance(T, bool) or not isinstance(T, float | int) or not (math.isfinite(T) and T > 0):
        raise ValueError(f"T must be a float > 0 (finite), got {T!r}")
    if gradients is not None and not isinstance(gradients, Backprop):
        raise ValueError(f"gradients must be None or a Backprop, got {type(gradients).__name__}")
    steps = round(T / dt) if isinstance(dt, float | int) and dt > 0 else 0
    integrator = _check_rollout(system, x0, steps, dt, integrator, noise)
    B = x0.shape[0]
    if gradients is not None and noise is None:  # a recomputed window must see the same increments
        noise = integrator.noise(B, system, dt, generator, dtype=x0.dtype, device=x0.device, periods=steps)
    barriers = tuple(barriers)
    period = _compiled_period(x0.device.type) if compile else _period
    h0 = _barrier_values(barriers, x0)
    record = _Record(x0, h0, system.control_dim)
    x, alive = (x0, record.alive) if gradients is not None else (x0.detach(), record.alive)
    options = gradients or Backprop()
    window = min(w for w in (options.checkpoint_every, options.truncate_every, steps) if w) if steps else 1
    bar = tqdm(total=steps, desc="rollout", unit="step", delay=2.0, leave=False, disable=_disable(progress))
    for k0 in range(0, steps, window):
        if options.truncate_every and k0 and k0 % options.truncate_every == 0:
            x = x.detach()
        if compile and gradients is not None and torch.is_grad_enabled() and not x.requires_grad:
            # a state that requires grad, as every later one does: one compiled program, not two
            x = x.detach().requires_grad_(True)
        count = min(window, steps - k0)
        if noise is not None:
            dW = noise[k0 : k0 + count]
        else:
            dW = [
                integrator.noise(B, system, dt, generator, dtype=x.dtype, device=x.device)
                for _ in range(count)
            ]
        args = (period, controller, system, integrator, dt, barriers, x, alive, dW)
        if gradients is None:
            with torch.no_grad():
                out = _window(*args, bridge=bool(barriers), compiled=compile, bar=bar)
        elif gradients.checkpoint_every:
            out = checkpoint(_window, *args, options.state_grad_clip, use_reentrant=False)
        else:
            out = _window(*args, options.state_grad_clip)
        x, alive = out["x"][-1], out["alive_next"]
        record.append(out)
    bar.close()
    return record.rollout(dt, integrator, bridge=gradients is None)


def _period(
    controller, system, integrator, dt, barriers, x, alive, dW, h_now=None
) -> dict[str, torch.Tensor]:
    """One control period of every trajectory (differentiable): the control at x, the state after the
    period (frozen where not alive or not finite), the barrier values h_j there (B, K) and who is still
    alive after it (`alive_next`: alive, finite, and h_j > 0 for every j), with the controller's flags and
    rows when it returns a `SafetyResult`; given the barrier values `h_now` (B, K) at x, also the
    Brownian-bridge crossing probabilities of the period (`crossing`, (B, K), 0 where a trajectory was not
    alive or h_j ≤ 0 at either end). Only tensors in and out, so that `torch.compile` can take it whole,
    the barrier functions and their gradients included (nothing of a period is left to run eagerly around
    it)."""
    res = controller(x)
    u = res.u if isinstance(res, SafetyResult) else res
    u = torch.where(alive[:, None], u.to(x.dtype), torch.zeros((), dtype=x.dtype, device=x.device))
    x_next = integrator.step(system, x, u, dt, dW)
    finite = torch.isfinite(x_next).all(dim=1)
    x_next = torch.where((alive & finite)[:, None], x_next, x)
    h_next = _barrier_values(barriers, x_next)
    out = {"u": u, "x": x_next, "finite": finite, "h": h_next}
    out["alive_next"] = alive & finite & (h_next > 0).all(dim=1)
    if isinstance(res, SafetyResult):
        norm = torch.linalg.vector_norm(torch.cat([res.a[..., None], res.b], dim=-1), dim=-1)
        out["delta"] = torch.where(alive, res.delta, torch.zeros_like(res.delta))
        out["elastic"] = torch.where(
            alive[:, None], res.barrier_violation / norm.clamp_min(1e-300), torch.zeros_like(norm)
        )
        out["margin"] = res.barrier_margin
        for name in FLAGS:
            out[name] = getattr(res, name) & alive
    if h_now is not None:
        p = _bridge_probability(barriers, system, x, h_now, h_next, dt)
        out["crossing"] = torch.where((h_now > 0) & (h_next > 0) & alive[:, None], p, torch.zeros_like(p))
    return out


_COMPILED: dict[str, Callable] = {}
#: the qualified name under which inductor's caches look up torch.cond (`HigherOrderOperator.cacheable`)
_COND = "torch.ops.higher_order.cond"

#: inductor's options for the period on CPU: the program's wrapper in C++ rather than Python, and no size,
#: alignment or scalar asserts in it. The period is overhead-bound there: the pendulum's training program at
#: batch 32 spent 0.19 ms per period in its kernels and about 1 ms in the Python wrapper's 385 buffer
#: allocations, 365 reinterpretations and 145 stride asserts (profiled 2026-12-23). With these options its
#: forward + backward period took 1.38–1.48 ms against 1.96–2.25 ms, measured interleaved, for 20 % more
#: compile time (176 s against 146 s cold; docs/devnotes/closed_loop.md §15). The asserts check inductor's
#: own bookkeeping, not the user's data; tests/test_compiled.py holds the program to the eager path.
#: `cpp_wrapper_build_separate` compiles the C++ wrapper and the kernels as two units instead of one: the
#: default fit's training program (car, batch 32) compiled cold in 72.6 s against 88.0 s (C++ compilation
#: 21.8 s against 46.4 s), and its steps, read back from the cache and interleaved over 5 processes each,
#: took a median 1.634 s against 1.615 s for 800 periods (docs/devnotes/closed_loop.md §18).
_CPU_OPTIONS = {
    "cpp_wrapper": True,
    "cpp_wrapper_build_separate": True,
    "size_asserts": False,
    "alignment_asserts": False,
    "scalar_asserts": False,
}


def _compiled_period(device_type: str = "cpu") -> Callable:
    """`_period` through `torch.compile` (one program per batch shape, gradient mode and controller), with
    `_CPU_OPTIONS` on CPU and inductor's defaults elsewhere (the C++ wrapper is not measured on CUDA).

    `fullgraph`: a graph break is an error, never a silent eager stretch. The number of programs dynamo
    keeps per code object is raised to 64, since every layer (every test, every config) is a new entry.

    The period's `torch.cond` is marked cacheable for inductor's on-disk caches (FX graph and AOT
    autograd): torch 2.13 bypasses both for any graph holding a higher-order operator unless it is named
    in `torch._inductor.config.unsafe_marked_cacheable_functions`, and every process would then compile
    the period from nothing (about 2.5 minutes for the pendulum's forward and backward on the 2-core CPU,
    against 18 s read back from the cache; docs/devnotes/closed_loop.md §13). A cond is cacheable when its
    branches are (pytorch/pytorch#135877): here they are graph modules, hashed into the key with the rest
    of the graph, and the key holds torch's version. tests/test_compiled.py holds a program read back
    from the cache, in a second process, to the eager rollout."""
    key = "cpu" if device_type == "cpu" else "other"
    if key not in _COMPILED:
        allow_programs_per_function()
        from torch._inductor import config as inductor

        inductor.unsafe_marked_cacheable_functions = {
            _COND: torch.__version__,
            **inductor.unsafe_marked_cacheable_functions,
        }
        options = _CPU_OPTIONS if key == "cpu" else None
        silence_torch_deprecation()
        _COMPILED[key] = torch.compile(_period, dynamic=False, fullgraph=True, options=options)
    return _COMPILED[key]


def _window(
    period,
    controller,
    system,
    integrator,
    dt,
    barriers,
    x,
    alive,
    dW,
    state_grad_clip=None,
    *,
    bridge=False,
    compiled=False,
    bar=None,
) -> dict:
    """Periods len(dW) of `simulate` from (x, alive): the per-period outputs stacked along a first axis,
    `alive_next`, and with `bridge` the Brownian-bridge crossing probabilities (B, K) of each period."""
    acc: dict[str, list] = {}
    h_now = _barrier_values(barriers, x)
    for k in range(len(dW)):
        args = (controller, system, integrator, dt, barriers, x, alive, dW[k], h_now if bridge else None)
        if compiled and not torch.is_grad_enabled():
            out = period(*args)
        else:  # the eager towers' reference engine differentiates even without gradients asked for
            with torch.enable_grad():
                out = period(*args)
            if not torch.is_grad_enabled():
                out = {key: v.detach() for key, v in out.items()}
        x_next, h_next, alive_next = out["x"], out["h"], out.pop("alive_next")
        if state_grad_clip is not None and x_next.requires_grad:
            x_next.register_hook(_clip_rows(state_grad_clip))
        out["alive"] = alive
        for key, v in out.items():
            acc.setdefault(key, []).append(v)
        x, h_now, alive = x_next, h_next, alive_next
        if bar is not None:
            bar.update(1)
    stacked = {key: torch.stack(v) for key, v in acc.items()}
    stacked["alive_next"] = alive
    return stacked


def _clip_rows(limit: float):
    """The hook clipping each row b of ∂L/∂x (B, n) to norm limit/B (`Backprop.state_grad_clip`)."""

    def hook(g: torch.Tensor) -> torch.Tensor:
        per_row = limit / g.shape[0]
        norm = torch.linalg.vector_norm(g, dim=1, keepdim=True)
        return g * (per_row / norm.clamp_min(per_row))

    return hook


def _check_rollout(system, x0, steps, dt, integrator, noise) -> Integrator:
    system.check_state(x0, "x0")
    if isinstance(dt, bool) or not isinstance(dt, float | int) or not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a float > 0 (finite), got {dt!r}")
    integrator = Integrator.for_system(system, dt) if integrator is None else integrator
    shape = (steps, x0.shape[0], integrator.substeps, system.noise_dim)
    if noise is not None and tuple(noise.shape) != shape:
        raise ValueError(f"noise must have shape {shape} (periods, B, substeps, w), got {tuple(noise.shape)}")
    return integrator


class _Record:
    """What `simulate` keeps, window by window: the stacked outputs of `_window`."""

    def __init__(self, x0: torch.Tensor, h0: torch.Tensor, control_dim: int):
        self.x0, self.h0, self.control_dim = x0, h0, control_dim
        self.alive = (h0 > 0).all(dim=1)
        self.parts: list[dict[str, torch.Tensor]] = []

    def append(self, out: dict[str, torch.Tensor]) -> None:
        self.parts.append(out)

    def _cat(self, key: str) -> torch.Tensor | None:
        if not self.parts or key not in self.parts[0]:
            return None
        return torch.cat([p[key] for p in self.parts])

    def rollout(self, dt: float, integrator: Integrator, bridge: bool) -> Rollout:
        x0, B = self.x0, self.x0.shape[0]
        steps = sum(p["u"].shape[0] for p in self.parts)
        x = self._cat("x")
        h = self._cat("h")
        alive = self._cat("alive")
        finite = self._cat("finite")
        u = self._cat("u")
        x_all = torch.cat([x0[None], x]) if x is not None else x0[None]
        h_all = torch.cat([self.h0[None], h]) if h is not None else self.h0[None]
        if alive is None:
            alive = torch.zeros(0, B, dtype=torch.bool, device=x0.device)
            finite = alive
        diverged = (alive & ~finite).any(dim=0)
        violated = (h_all <= 0).any(dim=2).any(dim=0)
        bridge_probability = None
        if bridge:
            crossing = self._cat("crossing")
            log_no_cross = x0.new_zeros(B)
            if crossing is not None:
                log_no_cross = torch.log1p(-crossing.clamp(max=1 - 1e-16)).sum(dim=(0, 2))
            bridge_probability = torch.where(
                violated, torch.ones_like(log_no_cross), -torch.expm1(log_no_cross)
            )
        return Rollout(
            t=torch.arange(steps + 1, dtype=x0.dtype, device=x0.device) * dt,
            x=x_all,
            u=u if u is not None else x0.new_zeros(0, B, self.control_dim),
            h=h_all,
            alive=alive,
            violated=violated,
            diverged=diverged,
            dt=float(dt),
            integrator=integrator,
            flags={name: v for name in FLAGS if (v := self._cat(name)) is not None},
            delta=self._cat("delta"),
            elastic=self._cat("elastic"),
            margin=self._cat("margin"),
            bridge_probability=bridge_probability,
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
    """s² = ‖∇h(x)ᵀ Σ(x)‖² (B,), not differentiated further (x is detached). ∇h by `torch.func.grad` of
    Σ_b h(x)_b (h acts row by row), which `torch.compile` traces into the period's program: an
    `autograd.grad` would run eagerly after it, and cost as much as the compiled period itself (car,
    batch 256: 1.34 ms of the evaluation's 3.1 ms per period, measured 2026-12-24)."""
    xd = x.detach()
    g = torch.func.grad(lambda z: h(z).sum())(xd)
    return (torch.bmm(g.unsqueeze(1), system.diffusion(xd)).squeeze(1) ** 2).sum(dim=1)
