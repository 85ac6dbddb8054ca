"""Tower engines side by side: the reference (nested autograd) against the fast (derived, generated) engine.

    python benchmarks/towers.py [--quick]

Everything is measured in this one run, float64, on the CPU, in eager mode, through the public
``tower.evaluate(x)`` (after a first call, which runs the fast engine's set-up and the tower's
relative-degree check):

- **forward**: ``tower.evaluate(x)`` with autograd recording, as in training;
- **forward+backward**: the same, then the gradient of ``Σ levels + Σ a + Σ b`` with respect to x and every
  learnable parameter of the tower;
- **set-up**: the fast engine's one-time capture (make_fx + translation), derivation and code generation,
  with the artefact cache cleared first; ``ops`` counts the torch ops of the generated rows function.

Cases: the elastic two-link pendulum, r_b = 4, h = π² − θ₁² (batch 1 and 1024), and the chain of integrators
with a non-linear barrier h = 1 − x₀² − ½ sin x₀ and state-dependent noise (ρ = 0.5), r = 1 … 6 at batch 1024
(the reference up to r = 4). A third table times the fast engine's generated backward against autograd through
the same generated forward. The last compares the coupled elastic arm (`ElasticArm`, r_b = 4, same h) written
with ``torch.linalg.solve(D(θ), rhs)``, which the fast engine translates by Cramer's rule, against the same
arm written with the closed-form 2 × 2 inverse (``--arm``: this table only). Times are medians over
repetitions (a single run where one call takes seconds).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without installing

from hdsc_torch import BarrierTower
from hdsc_torch.classk import Cubic, Linear
from hdsc_torch.engines import clear_cache
from hdsc_torch.systems import ChainOfIntegrators, ElasticArm, ElasticTwoLink

D = torch.float64


def pendulum_h(x: torch.Tensor) -> torch.Tensor:
    return math.pi**2 - x[:, 0] ** 2


def chain_h(x: torch.Tensor) -> torch.Tensor:
    return 1.0 - x[:, 0] ** 2 - 0.5 * torch.sin(x[:, 0])


def pendulum_tower(engine: str) -> BarrierTower:
    return BarrierTower(ElasticTwoLink(), pendulum_h, 4, gamma=1.0, alpha=1.0, engine=engine)


def arm_tower(engine: str, closed_form_inverse: bool) -> BarrierTower:
    arm = ElasticArm(closed_form_inverse=closed_form_inverse)
    return BarrierTower(arm, pendulum_h, 4, gamma=1.0, alpha=1.0, engine=engine)


def chain_tower(r: int, engine: str) -> BarrierTower:
    alpha = ([Linear(1.0), Cubic(1.0, 0.05)] * 3)[:r]
    return BarrierTower(
        ChainOfIntegrators(r, sigma=0.1, rho=0.5), chain_h, r, gamma=0.3, alpha=alpha, engine=engine
    )


def pendulum_states(batch: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    x = 0.1 * torch.randn(batch, 8, generator=g, dtype=D)
    x[:, 0] = 2.0 * torch.rand(batch, generator=g, dtype=D) - 1.0
    return x


def chain_states(r: int, batch: int, tower: BarrierTower) -> torch.Tensor:
    """``batch`` admissible states (every level > 0), drawn near the origin."""
    g = torch.Generator().manual_seed(r)
    keep = []
    while sum(len(k) for k in keep) < batch:
        x = 0.15 * torch.randn(4 * batch, r, generator=g, dtype=D)
        with torch.no_grad():
            levels = tower._engine.evaluate(x, with_lie=False).levels
        keep.append(x[(levels > 0).all(dim=1)])
    return torch.cat(keep)[:batch]


def timed(fn: Callable[[], object], budget_s: float = 1.0, max_reps: int = 50) -> float:
    """Median seconds of ``fn()``; one run if a single call exceeds the budget."""
    times = []
    while len(times) < max_reps and (len(times) < 3 or sum(times) < budget_s):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if times[0] > budget_s:
            break
    return statistics.median(times)


def forward(tower: BarrierTower, x: torch.Tensor) -> Callable[[], object]:
    def run() -> object:
        return tower.evaluate(x)

    return run


def forward_backward(tower: BarrierTower, x: torch.Tensor) -> Callable[[], object]:
    params = list(tower.parameters())

    def run() -> object:
        xg = x.clone().requires_grad_(True)
        ev = tower.evaluate(xg)
        total = ev.levels.sum() + ev.a.sum() + ev.b.sum()
        return torch.autograd.grad(total, [xg, *params], allow_unused=True)

    return run


def rows_forward_backward(fn: Callable, x: torch.Tensor, params: list[torch.Tensor]) -> Callable[[], object]:
    """The generated rows function alone: forward, then the gradient of Σ outputs w.r.t. x and parameters."""

    def run() -> object:
        xg = x.clone().requires_grad_(True)
        out = fn(xg, params)
        return torch.autograd.grad(sum(o.sum() for o in out), [xg, *params], allow_unused=True)

    return run


def setup(make: Callable[[], BarrierTower], x: torch.Tensor) -> tuple[BarrierTower, dict[str, float], int]:
    """A fresh fast tower after clearing the cache: its first call's set-up seconds and the op count."""
    clear_cache()
    tower = make()
    tower.evaluate(x[:1])
    engine = tower._engine
    assert engine._fallback_reason is None, engine._fallback_reason
    return tower, dict(engine._setup_seconds), engine._artefact.rows.ops


def fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    return f"{seconds * 1e3:.2f} ms" if seconds < 1 else f"{seconds:.2f} s"


def fmt_setup(seconds: dict[str, float], digits: int = 2) -> str:
    total = sum(seconds.values())
    parts = ", ".join(f"{k} {v:.{digits}f}" for k, v in seconds.items())
    return f"{total:.{digits}f} s ({parts})"


def arm_section() -> None:
    """The coupled arm written with ``torch.linalg.solve`` against the closed-form inverse, side by side.

    The two fast towers are timed alternately, three rounds, and the best median of each is reported (the
    two generated programs are nearly the same size, so round-to-round noise would otherwise decide).
    """
    x1024 = pendulum_states(1024)  # θ₁ ∈ [−1, 1], the rest small: inside the arm tower's domain too
    towers, rows = {}, {}
    for closed in (False, True):
        setup(lambda closed=closed: arm_tower("fast", closed), x1024)  # the first set-up warms make_fx
        fast, seconds, ops = setup(lambda closed=closed: arm_tower("fast", closed), x1024)
        fast.evaluate(x1024)
        ref = arm_tower("reference", closed)
        ref.evaluate(x1024[:1])  # its first call runs the relative-degree check
        towers[closed] = fast
        rows[closed] = [seconds, ops, math.inf, math.inf, timed(forward(ref, x1024[:1]))]
    for _ in range(3):
        for closed, fast in towers.items():
            rows[closed][2] = min(rows[closed][2], timed(forward(fast, x1024)))
            rows[closed][3] = min(rows[closed][3], timed(forward_backward(fast, x1024)))
    print("\n## Coupled elastic arm (ElasticArm), r_b = 4, h = π² − θ₁²: θ̈ by solve vs closed-form inverse")
    print("fast engine at batch 1024; the reference (forward, batch 1) for scale; set-up, cache cleared\n")
    head = (
        f"| {'arm written with':<23} | {'ops':>4} | {'fast fwd':>9} | {'fast fwd+bwd':>12} "
        f"| {'ref fwd (1)':>11} | set-up (s)"
    )
    print(head)
    print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|" + "-" * 52)
    for closed, (seconds, ops, t_fwd, t_fb, r_fwd) in rows.items():
        name = "closed-form 2×2 inverse" if closed else "torch.linalg.solve"
        print(
            f"| {name:<23} | {ops:>4} | {fmt_s(t_fwd):>9} | {fmt_s(t_fb):>12} | {fmt_s(r_fwd):>11} "
            f"| {fmt_setup(seconds, digits=3)}"
        )
    ratio = rows[False][3] / rows[True][3]
    print(
        f"\nfast fwd+bwd, solve / closed form: {ratio:.2f}× (before solve was translated, this arm fell "
        "back to the reference engine)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the reference at batch 1024 (minutes)")
    parser.add_argument(
        "--arm", action="store_true", help="only the coupled-arm table (solve vs closed form)"
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64, CPU, eager\n")
    if args.arm:
        arm_section()
        return

    # -- pendulum r_b = 4 -------------------------------------------------------------------------------
    x1024 = pendulum_states(1024)
    fast, seconds, ops = setup(lambda: pendulum_tower("fast"), x1024)
    _, seconds_warm, _ = setup(lambda: pendulum_tower("fast"), x1024)
    ref = pendulum_tower("reference")
    ref.evaluate(x1024[:1])  # its first call runs the relative-degree check
    print("## Elastic two-link pendulum, r_b = 4, h = π² − θ₁²")
    print(f"set-up (first in process): {fmt_setup(seconds)}")
    print(f"set-up (cache cleared, warm process): {fmt_setup(seconds_warm)}; generated rows: {ops} ops\n")
    print(f"| {'batch':>5} | {'pass':<16} | {'reference':>10} | {'fast':>10} | {'ratio':>8} |")
    print(f"|{'-' * 7}|{'-' * 18}|{'-' * 12}|{'-' * 12}|{'-' * 10}|")
    for batch in (1, 1024):
        x = x1024[:batch]
        if not (args.quick and batch > 1):
            forward_backward(ref, x)()  # untimed: the first call at a new size also pays for allocation
        for name, make_fn in (("forward", forward), ("forward+backward", forward_backward)):
            t_fast = timed(make_fn(fast, x))
            t_ref = None if (args.quick and batch > 1) else timed(make_fn(ref, x))
            ratio = f"{t_ref / t_fast:.0f}×" if t_ref else "—"
            print(f"| {batch:>5} | {name:<16} | {fmt_s(t_ref):>10} | {fmt_s(t_fast):>10} | {ratio:>8} |")

    # -- chain of integrators r = 1 … 6 --------------------------------------------------------------------
    print("\n## Chain of integrators, h = 1 − x₀² − ½ sin x₀, Σ = (0.1 + 0.5 x₀²) e_r, batch 1024")
    head = (
        f"| {'r':>2} | {'ops':>5} | {'fast fwd':>9} | {'fast fwd+bwd':>12} | {'growth':>6} | {'ref fwd':>9} "
        f"| {'ref fwd+bwd':>11} | {'ratio':>6} | set-up (s)"
    )
    print(head)
    print("|" + "|".join("-" * (len(c) + 0) for c in head.split("|")[1:-1]) + "|" + "-" * 40)
    previous = None
    for r in range(1, 7):
        fast, seconds, ops = setup(lambda r=r: chain_tower(r, "fast"), 0.05 * torch.randn(1, r, dtype=D))
        x = chain_states(r, 1024, fast)
        fast.evaluate(x)
        t_fwd = timed(forward(fast, x))
        t_fb = timed(forward_backward(fast, x))
        growth = f"{t_fb / previous:.2f}×" if previous else "—"
        previous = t_fb
        r_fwd = r_fb = None
        if r <= 4:
            ref = chain_tower(r, "reference")
            ref.evaluate(x[:1])
            r_fwd, r_fb = timed(forward(ref, x)), timed(forward_backward(ref, x))
        ratio = f"{r_fb / t_fb:.0f}×" if r_fb else "—"
        print(
            f"| {r:>2} | {ops:>5} | {fmt_s(t_fwd):>9} | {fmt_s(t_fb):>12} | {growth:>6} | {fmt_s(r_fwd):>9} "
            f"| {fmt_s(r_fb):>11} | {ratio:>6} | {fmt_setup(seconds)}"
        )
    print("\ngrowth: fast forward+backward time at r over r − 1; ratio: reference / fast, forward+backward.")

    # -- the fast engine's backward: generated adjoint against autograd through the same forward -----------
    print("\n## Fast engine, chain, batch 1024: forward+backward of the generated rows (no tower overhead)")
    print(f"| {'r':>2} | {'generated adjoint':>17} | {'autograd on the forward':>23} |")
    print(f"|{'-' * 4}|{'-' * 19}|{'-' * 25}|")
    for r in (4, 5, 6):
        tower = chain_tower(r, "fast")
        x = chain_states(r, 1024, tower)
        program, params = tower._engine._artefact.rows, tower._engine._parameters()
        times = [timed(rows_forward_backward(fn, x, params)) for fn in (program, program.forward)]
        print(f"| {r:>2} | {fmt_s(times[0]):>17} | {fmt_s(times[1]):>23} |")

    arm_section()


if __name__ == "__main__":
    main()
