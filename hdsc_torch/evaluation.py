"""Closed-loop statistics: safety and task figures with exact (Clopper–Pearson) confidence intervals.

A safety claim is a statistic: k violations in N independent trajectories bound the violation rate by
the Clopper–Pearson interval, the set of rates p for which k is not in either α/2 tail of Binomial(N, p).
Zero violations in 20 runs only bound the rate by about 15 % (95 %); use N ≥ 10³ for rates. The same
holds for the goal-reached rate, which is reported next to every safety figure (`closed_loop_metrics`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from hdsc_torch.sim import Rollout
    from hdsc_torch.task import Goal


def _binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X ≤ k) for X ~ Binomial(n, p), summed in log space."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    log_p, log_q = math.log(p), math.log1p(-p)
    terms = [
        math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * log_p + (n - i) * log_q
        for i in range(k + 1)
    ]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _bisect(fn, target: float) -> float:
    """p in [0, 1] with fn(p) = target for a decreasing fn, to 1e−12."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if fn(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided confidence interval (lower, upper) for a binomial rate from k successes in n trials."""
    if not (isinstance(n, int) and n >= 1 and isinstance(k, int) and 0 <= k <= n):
        raise ValueError(f"need integers 0 <= k <= n, n >= 1; got k={k!r}, n={n!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    alpha = 1 - confidence
    # P(X ≥ k | p_lo) = α/2 and P(X ≤ k | p_hi) = α/2; both CDFs decrease in p
    lower = 0.0 if k == 0 else _bisect(lambda p: _binomial_cdf(k - 1, n, p), 1 - alpha / 2)
    upper = 1.0 if k == n else _bisect(lambda p: _binomial_cdf(k, n, p), alpha / 2)
    return lower, upper


def rate(k: int, n: int) -> dict[str, Any]:
    """`{count, rate, ci95}` of k events in n trials (Clopper–Pearson 95 %)."""
    return {"count": k, "rate": k / n, "ci95": list(clopper_pearson(k, n))}


def closed_loop_metrics(rollout: Rollout, goal: Goal | None = None) -> dict[str, Any]:
    """Safety and task figures of a rollout, side by side (plain data, JSON-ready).

    Per trajectory (N of them): violation (some h_j ≤ 0 at a period end), divergence, the Brownian-bridge
    crossing probability, goal reached (at some period end, `Goal.reached`), at the goal at T (inside the
    goal region at the last period end, and not violated: arrived and stayed), the first time it is
    reached, the final distance, ∫‖u‖² dt and min over time of each h_j. Rates of events over
    trajectories come with 95 % Clopper–Pearson intervals. Per period, over the periods a trajectory is
    still running: the rates of recovery, infeasible, certified and off-Lyapunov-domain steps (when the
    controller returned `SafetyResult`s).
    """
    N = rollout.x.shape[1]
    if N < 1:
        raise ValueError("rollout must hold at least one trajectory, got 0")
    violations = int(rollout.violated.sum())
    metrics: dict[str, Any] = {
        "trajectories": N,
        "periods": int(rollout.u.shape[0]),
        "dt": rollout.dt,
        "T": float(rollout.t[-1]),
        "integrator": {"method": rollout.integrator.method, "substeps": rollout.integrator.substeps},
        "violations": rate(violations, N),
        "bridge_corrected_violation_rate": (
            None if rollout.bridge_probability is None else float(rollout.bridge_probability.mean())
        ),
        "diverged": int(rollout.diverged.sum()),
    }
    if rollout.h.shape[2]:
        min_h = rollout.h.min(dim=0).values  # (N, K)
        metrics["min_h"] = {"worst": min_h.min(dim=0).values.tolist(), "mean": min_h.mean(dim=0).tolist()}
    if goal is not None:
        reached = goal.reached(rollout.x)  # (S + 1, N)
        ever = reached.any(dim=0)
        first = torch.where(ever, reached.to(torch.int8).argmax(dim=0), -1)
        times = rollout.t[first[ever]]
        final = goal.distance(rollout.x[-1])
        metrics["goal_reached"] = rate(int(ever.sum()), N)
        # arrived and stayed: inside the goal region at the horizon T (a collided trajectory never counts)
        metrics["at_goal_at_T"] = rate(int((reached[-1] & ~rollout.violated).sum()), N)
        metrics["time_to_goal"] = _stats(times)
        metrics["final_distance"] = _stats(final)
        metrics["reached_and_safe"] = rate(int((ever & ~rollout.violated).sum()), N)
    effort = (rollout.u**2).sum(dim=2).sum(dim=0) * rollout.dt  # (N,) ∫‖u‖² dt
    metrics["control_effort"] = _stats(effort)
    running = int(rollout.alive.sum())
    if rollout.flags and running:
        f = rollout.flags
        metrics["step_rates"] = {
            "periods_running": running,
            "recovery": int(f["recovery"].sum()) / running,
            "infeasible": int((~f["feasible"] & rollout.alive).sum()) / running,
            "certified": int(f["certified"].sum()) / running,
            "off_lyapunov_domain": int((~f["lyapunov_in_domain"] & rollout.alive).sum()) / running,
        }
    return metrics


def _stats(values: torch.Tensor) -> dict[str, float | None]:
    """mean, σ, min, median, max of a 1-D tensor (None where empty)."""
    if values.numel() == 0:
        return {"mean": None, "std": None, "min": None, "median": None, "max": None}
    v = values.double()
    return {
        "mean": float(v.mean()),
        "std": float(v.std()) if v.numel() > 1 else 0.0,
        "min": float(v.min()),
        "median": float(v.median()),
        "max": float(v.max()),
    }
