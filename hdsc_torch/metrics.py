"""Closed-loop statistics: safety and task figures with exact (Clopper–Pearson, Garwood) confidence intervals.

A safety claim is a statistic: k violations in N independent trajectories bound the violation rate by
the Clopper–Pearson interval, the set of rates p for which k is not in either α/2 tail of Binomial(N, p).
Zero violations in 20 runs only bound the rate by about 15 % (95 %); use N ≥ 10³ for rates. The same
holds for the goal-reached rate, which is reported next to every safety figure (`closed_loop_metrics`).

**Events.** The layer flags every period (infeasible, recovery, off the Lyapunov domain) and reports each
tower's smallest level. Two counts of one event tell mechanisms apart: the periods spent in it, and its
entries (new excursions: periods in the event whose previous period was not). A level that diffuses
around 0 spends a Δt-invariant fraction of periods below it while its entries per period fall like √Δt;
a one-period kick makes the two counts equal. A count k over an exposure E (running periods, or
trajectories) is reported as a Poisson rate k / E with Garwood's exact interval (`poisson_interval`).

**The record.** `closed_loop_metrics` returns a frozen `ClosedLoopMetrics` of typed sub-records (`Rate`,
`SampleStatistics`, `StepRates`, `Safeguards`, `Events` of `EventStatistics`); `to_dict()` is the JSON of
metrics.json, fit_metrics.json, test_metrics.json and a compare suite's metrics.json, key for key, and
`ClosedLoopMetrics.from_dict` reads such a record back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from hdsc_torch.integrators import Integrator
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


def _poisson_tail(k: int, mu: float, upper: bool) -> float:
    """P(X ≥ k) (`upper`) or P(X ≤ k) for X ~ Poisson(μ), k ≥ 0: a log-sum-exp of that tail's pmf terms.

    Each tail is summed directly, never as 1 − the other (no cancellation where it is small). The pmf
    e^{−μ} μ^i / i! is unimodal in i with its mode at ⌊μ⌋ and falls by exp(−j² / (2 max(μ, 1))) or faster
    j terms away from the tail's largest term c (min(μ, k) for i ≤ k, max(μ, k) for i ≥ k), so the terms of
    i ∈ [c − w, c + w] with w = 12 √max(μ, 1) + 30 hold the tail to a relative e^{−72}.
    P(X ≥ k | μ) = P(k, μ), the regularized lower incomplete gamma function (Gamma(k, 1) at μ).
    """
    if mu <= 0.0:
        return 1.0 if (k == 0 or not upper) else 0.0
    w = 12.0 * math.sqrt(max(mu, 1.0)) + 30.0
    if upper:
        c = max(mu, float(k))
        first, last = max(k, math.floor(c - w)), math.ceil(c + w)
    else:
        c = min(mu, float(k))
        first, last = max(0, math.floor(c - w)), min(k, math.ceil(c + w))
    i = torch.arange(first, last + 1, dtype=torch.float64)
    log_terms = i * math.log(mu) - mu - torch.lgamma(i + 1)
    return min(1.0, float(torch.logsumexp(log_terms, dim=0).exp()))


def _poisson_mean(k: int, upper: bool, target: float, z: float) -> float:
    """μ > 0 with e(μ) = 0 for an increasing e, to a relative 1e−14: the Garwood bounds' equations.

    `upper`: e(μ) = α/2 − P(X ≤ k | μ), e′(μ) = P(X = k | μ) (the upper bound, shape a = k + 1); else
    e(μ) = P(X ≥ k | μ) − α/2, e′(μ) = P(X = k − 1 | μ) (the lower bound, a = k), α/2 = `target`.
    Newton's method from the Wilson–Hilferty start μ₀ = a (1 − 1/(9a) + z/(3√a))³ (z the normal quantile
    of the bound), kept inside a bracket [lo, hi] with e(lo) < 0 < e(hi) that is halved whenever a
    Newton step leaves it. (Near the root e is known to about 1e−16 of the tail plus the rounding of
    lgamma, ~1e−16 k; the step falls below 1e−14 μ: checked against scipy up to k = 10⁷.)
    """
    a = float(k + 1 if upper else k)
    j = k if upper else k - 1

    def e(mu: float) -> float:
        return target - _poisson_tail(k, mu, False) if upper else _poisson_tail(k, mu, True) - target

    start = a * max(1 - 1 / (9 * a) + z / (3 * math.sqrt(a)), 0.1) ** 3
    lo, hi = 0.0, max(start, 1.0)
    while e(hi) < 0:
        lo, hi = hi, 2.0 * hi
    mu = min(max(start, lo), hi)
    for _ in range(100):
        value = e(mu)
        if value < 0:
            lo = mu
        else:
            hi = mu
        slope = math.exp(j * math.log(mu) - mu - math.lgamma(j + 1)) if mu > 0 else float(j == 0)
        new = mu - value / slope if slope > 0 else math.inf
        if not lo < new < hi:
            new = 0.5 * (lo + hi)
        if abs(new - mu) <= 1e-14 * new or hi - lo <= 1e-15 * hi:
            return new
        mu = new
    return mu


def poisson_interval(k: int, exposure: float = 1.0, confidence: float = 0.95) -> tuple[float, float]:
    """Garwood's exact two-sided interval (lower, upper) for a Poisson rate λ from k events in `exposure`.

    With X ~ Poisson(μ), μ = λ · exposure, the interval is the set of μ for which k is in neither α/2
    tail: P(X ≥ k | μ_lo) = α/2 and P(X ≤ k | μ_hi) = α/2, i.e. (α = 1 − confidence)

        μ_lo = ½ χ²_{2k}(α/2) = G_k⁻¹(α/2),    μ_hi = ½ χ²_{2k+2}(1 − α/2) = G_{k+1}⁻¹(1 − α/2),

    G_a the Gamma(a, 1) distribution function (μ_lo = 0 for k = 0), since P(X ≥ k | μ) = G_k(μ). Solved
    on the Poisson tails (`_poisson_tail`, `_poisson_mean`), with torch and the standard
    library only (no scipy); returns (μ_lo, μ_hi) / exposure.
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"need an integer count k >= 0, got {k!r}")
    if isinstance(exposure, bool) or not isinstance(exposure, int | float) or not 0 < exposure < math.inf:
        raise ValueError(f"exposure must be a finite number > 0, got {exposure!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    alpha = 1 - confidence
    z = NormalDist().inv_cdf(1 - alpha / 2)
    lower = 0.0 if k == 0 else _poisson_mean(k, False, alpha / 2, -z)
    upper = _poisson_mean(k, True, alpha / 2, z)
    return lower / exposure, upper / exposure


def event_masks(rollout: Rollout) -> dict[str, torch.Tensor]:
    """The per-period events of a rollout: name → (S, B) bool, True where trajectory b ran period k
    (`Rollout.alive`) and the event held there; empty without `SafetyResult` flags.

    - `infeasible`: alive ∧ ¬feasible (the hard QP had no solution; `u` is the elastic one);
    - `recovery`: alive ∧ recovery (some tower out of its domain; `u` is the recovery control);
    - `off_lyapunov_domain`: alive ∧ ¬lyapunov_in_domain;
    - `level_below_zero` (where `Rollout.margin` is recorded): alive ∧ ∃ j: min_i ψ_i^j(x_k) ≤ 0 (or not a
      number), a barrier level of some tower at or below 0. A violation (h_j ≤ 0 at a period end) freezes
      the trajectory, so no running period starts with h = ψ_0 ≤ 0: the levels ψ_i, i ≥ 1, are what
      wander across 0 while it runs.
    """
    if not rollout.flags:
        return {}
    alive, f = rollout.alive, rollout.flags
    out = {
        "infeasible": alive & ~f["feasible"],
        "recovery": alive & f["recovery"],
        "off_lyapunov_domain": alive & ~f["lyapunov_in_domain"],
    }
    if rollout.margin is not None:
        out["level_below_zero"] = alive & ~(rollout.margin.detach() > 0).all(dim=2)
    return out


def entries(event: torch.Tensor) -> torch.Tensor:
    """(S, B) bool → (S, B) bool: the entries of an event, e_k ∧ ¬e_{k−1} with e_{−1} = False (a new
    excursion starts in period k; the first period counts where the event holds)."""
    before = torch.cat([torch.zeros_like(event[:1]), event[:-1]])
    return event & ~before


# -- the records --------------------------------------------------------------------------------------------
# Each record is frozen plain data with `to_dict()` (the JSON that metrics.json, fit_metrics.json,
# test_metrics.json and the compare suites' metrics.json hold, key for key) and `from_dict()` (the inverse).


@dataclass(frozen=True)
class Rate:
    """k events in n independent trials (trajectories), with the Clopper–Pearson 95 % interval.

    Attributes:
        count: k, the trials in which the event occurred.
        trials: n ≥ 1, the trials (not written to JSON: it is the metrics' `trajectories`).
        ci95_low, ci95_high: the exact two-sided 95 % interval [p_lo, p_hi] ⊂ [0, 1] on the rate p
            (`clopper_pearson`).
    """

    count: int
    trials: int
    ci95_low: float
    ci95_high: float

    @classmethod
    def of(cls, k: int, n: int) -> Rate:
        """k events in n trials, with their interval (`clopper_pearson`)."""
        return cls(k, n, *clopper_pearson(k, n))

    @property
    def rate(self) -> float:
        """p̂ = k / n, a fraction in [0, 1]."""
        return self.count / self.trials

    @property
    def ci95(self) -> tuple[float, float]:
        """(p_lo, p_hi)."""
        return self.ci95_low, self.ci95_high

    def to_dict(self) -> dict[str, Any]:
        """`{count, rate, ci95: [lo, hi]}`."""
        return {"count": self.count, "rate": self.rate, "ci95": [self.ci95_low, self.ci95_high]}

    @classmethod
    def from_dict(cls, d: dict[str, Any], trials: int) -> Rate:
        """The inverse of `to_dict`, given n (which the JSON holds once, as `trajectories`)."""
        lo, hi = d["ci95"]
        return cls(d["count"], trials, lo, hi)


def rate(k: int, n: int) -> Rate:
    """k events in n trials with their Clopper–Pearson 95 % interval (`Rate.of`)."""
    return Rate.of(k, n)


@dataclass(frozen=True)
class PoissonRate:
    """A count k over an exposure E as a rate λ̂ = k / E, with Garwood's exact 95 % interval on λ.

    Attributes:
        rate: k / E, events per unit of exposure (per running period, or per episode).
        ci95_low, ci95_high: (μ_lo / E, μ_hi / E), μ the Poisson mean of k (`poisson_interval`).
    """

    rate: float
    ci95_low: float
    ci95_high: float

    @property
    def ci95(self) -> tuple[float, float]:
        return self.ci95_low, self.ci95_high

    def to_dict(self) -> dict[str, Any]:
        return {"rate": self.rate, "ci95": [self.ci95_low, self.ci95_high]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PoissonRate:
        lo, hi = d["ci95"]
        return cls(d["rate"], lo, hi)


@dataclass(frozen=True)
class EventCount:
    """A count k of periods (or of entries) of one event, per running period and per episode.

    Attributes:
        count: k.
        per_period: k / E over the E running periods (`Rollout.alive.sum()`).
        per_episode: k / N over the N trajectories.
    """

    count: int
    per_period: PoissonRate
    per_episode: PoissonRate

    @classmethod
    def of(cls, k: int, running: int, trajectories: int) -> EventCount:
        """k events over E = `running` periods and N = `trajectories` episodes, Garwood 95 %."""
        lo, hi = poisson_interval(k)  # on the mean count μ, then per unit of exposure
        E, N = running, trajectories
        return cls(k, PoissonRate(k / E, lo / E, hi / E), PoissonRate(k / N, lo / N, hi / N))

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "per_period": self.per_period.to_dict(),
            "per_episode": self.per_episode.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EventCount:
        return cls(
            d["count"], PoissonRate.from_dict(d["per_period"]), PoissonRate.from_dict(d["per_episode"])
        )


@dataclass(frozen=True)
class TowerEvents:
    """The barrier levels of one tower j at or below 0 (min_i ψ_i^j ≤ 0): `periods` spent there and its
    `entries` (new excursions), counts over the running periods."""

    periods: int
    entries: int

    def to_dict(self) -> dict[str, Any]:
        return {"periods": self.periods, "entries": self.entries}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TowerEvents:
        return cls(d["periods"], d["entries"])


@dataclass(frozen=True)
class EventStatistics:
    """The figures of one per-period event e_kb (`event_masks`) over N trajectories and E running periods.

    Attributes:
        periods: k_p = Σ_{k,b} e_kb, the periods spent in the event (`EventCount`).
        entries: k_e = Σ_{k,b} e_kb ∧ ¬e_{k−1,b}, the new excursions (`entries`).
        trajectories: the trajectories with at least one period in the event (Clopper–Pearson).
        mean_duration: k_p / k_e, the mean length of an excursion in periods (None without one; an
            excursion cut short by the horizon or a freeze counts as far as it ran).
        by_barrier: for `level_below_zero` only, the periods and entries of each tower j (K of them).
    """

    periods: EventCount
    entries: EventCount
    trajectories: Rate
    mean_duration: float | None
    by_barrier: tuple[TowerEvents, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {
            "periods": self.periods.to_dict(),
            "entries": self.entries.to_dict(),
            "trajectories": self.trajectories.to_dict(),
            "mean_duration": self.mean_duration,
        }
        if self.by_barrier is not None:
            out["by_barrier"] = [b.to_dict() for b in self.by_barrier]
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], trajectories: int) -> EventStatistics:
        """The inverse of `to_dict`, given N (the metrics' `trajectories`)."""
        by_barrier = d.get("by_barrier")
        return cls(
            EventCount.from_dict(d["periods"]),
            EventCount.from_dict(d["entries"]),
            Rate.from_dict(d["trajectories"], trajectories),
            d["mean_duration"],
            None if by_barrier is None else tuple(TowerEvents.from_dict(b) for b in by_barrier),
        )


def event_statistics(event: torch.Tensor, running: int | None = None) -> EventStatistics:
    """The figures of one per-period event (S, N) (`event_masks`), over the N trajectories and E running
    periods (`running`: `Rollout.alive.sum()`; default S · N): `EventStatistics`, the counts taken as
    Poisson with Garwood's exact 95 % interval on the mean (`poisson_interval`).

    A frozen trajectory's periods are not running (`Rollout.alive`), and the masks of `event_masks` are
    False there: nothing after a freeze counts, in either figure.
    """
    S, N = event.shape
    E = S * N if running is None else int(running)
    if E < 1 or N < 1:
        raise ValueError(f"need at least one running period and one trajectory, got E={E}, N={N}")
    k_p, k_e = int(event.sum()), int(entries(event).sum())
    return EventStatistics(
        periods=EventCount.of(k_p, E, N),
        entries=EventCount.of(k_e, E, N),
        trajectories=Rate.of(int(event.any(dim=0).sum()), N),
        mean_duration=k_p / k_e if k_e else None,
    )


@dataclass(frozen=True)
class Events:
    """`EventStatistics` of each kind of `event_masks` (with the controller's `SafetyResult` flags).

    Attributes:
        infeasible: periods where the hard QP had no solution (u is the elastic one).
        recovery: periods where some tower was out of its domain (u is the recovery control).
        off_lyapunov_domain: periods off the Lyapunov function's domain.
        level_below_zero: periods with a barrier level min_i ψ_i^j ≤ 0 of some tower (where the rollout
            recorded `Rollout.margin`; None otherwise), with `by_barrier`.
    """

    infeasible: EventStatistics
    recovery: EventStatistics
    off_lyapunov_domain: EventStatistics
    level_below_zero: EventStatistics | None = None

    def items(self) -> list[tuple[str, EventStatistics]]:
        """(kind, statistics) of every kind recorded, in the order above."""
        names = ("infeasible", "recovery", "off_lyapunov_domain", "level_below_zero")
        return [(n, getattr(self, n)) for n in names if getattr(self, n) is not None]

    def to_dict(self) -> dict[str, Any]:
        return {name: ev.to_dict() for name, ev in self.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], trajectories: int) -> Events:
        _check_keys("events", d, {f.name for f in fields(cls)})
        return cls(**{name: EventStatistics.from_dict(ev, trajectories) for name, ev in d.items()})


@dataclass(frozen=True)
class SampleStatistics:
    """mean, σ (the sample standard deviation, n − 1; 0 for one value), min, median and max of a
    per-trajectory quantity, in its units; all None where no trajectory has it (time to goal, never
    reached)."""

    mean: float | None
    std: float | None
    min: float | None
    median: float | None
    max: float | None

    @classmethod
    def of(cls, values: torch.Tensor) -> SampleStatistics:
        """The statistics of a 1-D tensor (None where empty)."""
        if values.numel() == 0:
            return cls(None, None, None, None, None)
        v = values.double()
        return cls(
            float(v.mean()),
            float(v.std()) if v.numel() > 1 else 0.0,
            float(v.min()),
            float(v.median()),
            float(v.max()),
        )

    def to_dict(self) -> dict[str, float | None]:
        return {"mean": self.mean, "std": self.std, "min": self.min, "median": self.median, "max": self.max}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SampleStatistics:
        return cls(d["mean"], d["std"], d["min"], d["median"], d["max"])


@dataclass(frozen=True)
class BarrierMinima:
    """min over time of each barrier function h_j along a trajectory, j = 1 … K (h > 0 is safe).

    Attributes:
        worst: min over trajectories of min_t h_j, one per barrier.
        mean: the mean over trajectories of min_t h_j, one per barrier.
    """

    worst: tuple[float, ...]
    mean: tuple[float, ...]

    def to_dict(self) -> dict[str, list[float]]:
        return {"worst": list(self.worst), "mean": list(self.mean)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BarrierMinima:
        return cls(tuple(d["worst"]), tuple(d["mean"]))


@dataclass(frozen=True)
class StepRates:
    """Fractions of the E running periods (a trajectory runs until it violates or diverges) in which the
    layer's `SafetyResult` flags held.

    Attributes:
        periods_running: E = Σ_{k,b} alive_kb.
        recovery: some tower out of its domain (the recovery control).
        infeasible: the hard QP had no solution (the elastic one).
        certified: the returned u passed the layer's certificate.
        off_lyapunov_domain: x off the Lyapunov function's domain.
    """

    periods_running: int
    recovery: float
    infeasible: float
    certified: float
    off_lyapunov_domain: float

    def count(self, kind: str) -> int:
        """The running periods of one kind, round(rate · E)."""
        return round(getattr(self, kind) * self.periods_running)

    def rates(self) -> dict[str, float]:
        """kind → fraction, for recovery, infeasible, certified, off_lyapunov_domain."""
        return {k: v for k, v in self.to_dict().items() if k != "periods_running"}

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StepRates:
        _check_keys("step_rates", d, {f.name for f in fields(cls)})
        return cls(**d)


@dataclass(frozen=True)
class Safeguards:
    """Running periods in which a safeguard of the QP changed the posed problem, or the returned u failed
    the final check (`hdsc_torch.layer`, docs/theory.md §5). None: the controller does not report it.

    Attributes:
        slack_weight_capped: the slack weight δ was capped.
        target_scaled: the target u_ref was moved toward the input box.
        check_failed: the returned u failed the final check.
        margin_capped: the noise margin was capped.
    """

    slack_weight_capped: int | None = None
    target_scaled: int | None = None
    check_failed: int | None = None
    margin_capped: int | None = None

    def to_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Safeguards:
        _check_keys("safeguards", d, {f.name for f in fields(cls)})
        return cls(**d)


@dataclass(frozen=True, kw_only=True)
class ClosedLoopMetrics:
    """Safety and task figures of N closed-loop trajectories, side by side (`closed_loop_metrics`).

    A safety claim is a statistic: every rate over trajectories comes with its Clopper–Pearson 95 %
    interval (`Rate`), every count of periods with Garwood's (`EventCount`). Times are in seconds,
    distances in the goal's coordinates (`Goal.distance`). Fields that a rollout cannot give (no goal, no
    `SafetyResult` flags) are None; `to_dict` leaves them out.

    Context, set by whoever ran the episodes (`dataclasses.replace` or `replace`):
        name: the experiment (config stem).  label: a controller's label (compare suites).
        layer: the layer file evaluated.  violations_counted_against: the barrier functions' configs
        that measured the violations.  wall_seconds: the wall time of the rollouts and their
        measurement, in s.  episodes: which held-out episodes, in words.

    Figures:
        trajectories: N.  periods: S, the control periods of the horizon.  dt: the control period Δt, s.
        T: the horizon, s.  integrator: the scheme and its sub-steps per period.
        violations: trajectories with some h_j ≤ 0 at a period end (then frozen).
        bridge_corrected_violation_rate: the mean over trajectories of the Brownian-bridge probability
            of a crossing of {h = 0} within a period (or at its end); None without the estimate.
        diverged: trajectories whose state left the finite numbers (a count).
        min_h: min over time of each h_j (with barrier functions).
        goal_reached: trajectories inside the goal region at some period end (`Goal.reached`).
        at_goal_at_T: inside it at the last period end and not violated (arrived and stayed).
        time_to_goal: the first period end at which each reaching trajectory is inside it, s.
        final_distance: the distance to the goal at T (`Goal.distance`).
        reached_and_safe: goal reached and not violated.
        control_effort: ∫‖u‖² dt = Σ_k ‖u_k‖² Δt per trajectory, in (units of u)² s.
        step_rates: fractions of the running periods flagged (with `SafetyResult` flags).
        safeguards: running periods where a QP safeguard bound (with the flags).
        events: periods and entries of each event kind (with the flags; `Events`).
    """

    name: str | None = None
    label: str | None = None
    layer: str | None = None
    violations_counted_against: tuple[dict[str, Any], ...] | None = None
    trajectories: int
    periods: int
    dt: float
    T: float
    integrator: Integrator
    violations: Rate
    bridge_corrected_violation_rate: float | None
    diverged: int
    min_h: BarrierMinima | None = None
    goal_reached: Rate | None = None
    at_goal_at_T: Rate | None = None
    time_to_goal: SampleStatistics | None = None
    final_distance: SampleStatistics | None = None
    reached_and_safe: Rate | None = None
    control_effort: SampleStatistics
    step_rates: StepRates | None = None
    safeguards: Safeguards | None = None
    events: Events | None = None
    wall_seconds: float | None = None
    episodes: str | None = None

    def replace(self, **changes: Any) -> ClosedLoopMetrics:
        """A copy with `changes` (`dataclasses.replace`), e.g. the context of a run."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The plain-data (JSON) form, in the order and with the keys that the result files hold."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.default is None:  # an optional field (default None) is left out
                continue
            if f.name == "violations_counted_against":
                value = list(value)
            elif f.name == "integrator":
                value = {"method": value.method, "substeps": value.substeps}
            elif hasattr(value, "to_dict"):
                value = value.to_dict()
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClosedLoopMetrics:
        """The inverse of `to_dict`: a record read back from metrics.json, fit_metrics.json ("before",
        "after"), test_metrics.json or a compare suite's metrics.json ("controllers")."""
        _check_keys("metrics", d, {f.name for f in fields(cls)})
        n = d["trajectories"]
        rates = ("violations", "goal_reached", "at_goal_at_T", "reached_and_safe")
        stats = ("time_to_goal", "final_distance", "control_effort")
        records = {"min_h": BarrierMinima, "step_rates": StepRates, "safeguards": Safeguards}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if value is None:
                kwargs[key] = None
            elif key in rates:
                kwargs[key] = Rate.from_dict(value, n)
            elif key in stats:
                kwargs[key] = SampleStatistics.from_dict(value)
            elif key in records:
                kwargs[key] = records[key].from_dict(value)
            elif key == "events":
                kwargs[key] = Events.from_dict(value, n)
            elif key == "integrator":
                from hdsc_torch.integrators import Integrator  # this module alone needs torch only

                kwargs[key] = Integrator(value["method"], value["substeps"])
            elif key == "violations_counted_against":
                kwargs[key] = tuple(value)
            else:
                kwargs[key] = value
        return cls(**kwargs)


def _check_keys(what: str, d: dict[str, Any], known: set[str]) -> None:
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{what}: unknown keys {unknown}; known: {sorted(known)}")


def closed_loop_metrics(rollout: Rollout, goal: Goal | None = None) -> ClosedLoopMetrics:
    """Safety and task figures of a rollout, side by side (`ClosedLoopMetrics`; `to_dict()` is JSON-ready).

    Per trajectory (N of them): violation (some h_j ≤ 0 at a period end), divergence, the Brownian-bridge
    crossing probability, goal reached (at some period end, `Goal.reached`), at the goal at T (inside the
    goal region at the last period end, and not violated: arrived and stayed), the first time it is
    reached, the final distance, ∫‖u‖² dt and min over time of each h_j. Rates of events over
    trajectories come with 95 % Clopper–Pearson intervals. Per period, over the periods a trajectory is
    still running: the rates of recovery, infeasible, certified and off-Lyapunov-domain steps (when the
    controller returned `SafetyResult`s).

    `events` (with `SafetyResult`s): for each kind of `event_masks` (infeasible, recovery,
    off_lyapunov_domain, level_below_zero), `event_statistics`: the periods spent in it and its entries
    (new excursions), each per running period and per episode with Garwood's exact Poisson 95 % interval,
    the trajectories with one at least (Clopper–Pearson) and the mean excursion length. `level_below_zero`
    also has `by_barrier`: the periods and entries of each tower j (min_i ψ_i^j ≤ 0), a tuple of K.
    """
    N = rollout.x.shape[1]
    if N < 1:
        raise ValueError("rollout must hold at least one trajectory, got 0")
    figures: dict[str, Any] = {}
    if rollout.h.shape[2]:
        min_h = rollout.h.min(dim=0).values  # (N, K)
        figures["min_h"] = BarrierMinima(
            tuple(min_h.min(dim=0).values.tolist()), tuple(min_h.mean(dim=0).tolist())
        )
    if goal is not None:
        reached = goal.reached(rollout.x)  # (S + 1, N)
        ever = reached.any(dim=0)
        first = torch.where(ever, reached.to(torch.int8).argmax(dim=0), -1)
        figures["goal_reached"] = Rate.of(int(ever.sum()), N)
        # arrived and stayed: inside the goal region at the horizon T (a collided trajectory never counts)
        figures["at_goal_at_T"] = Rate.of(int((reached[-1] & ~rollout.violated).sum()), N)
        figures["time_to_goal"] = SampleStatistics.of(rollout.t[first[ever]])
        figures["final_distance"] = SampleStatistics.of(goal.distance(rollout.x[-1]))
        figures["reached_and_safe"] = Rate.of(int((ever & ~rollout.violated).sum()), N)
    running = int(rollout.alive.sum())
    if rollout.flags and running:
        f = rollout.flags
        figures["step_rates"] = StepRates(
            periods_running=running,
            recovery=int(f["recovery"].sum()) / running,
            infeasible=int((~f["feasible"] & rollout.alive).sum()) / running,
            certified=int(f["certified"].sum()) / running,
            off_lyapunov_domain=int((~f["lyapunov_in_domain"] & rollout.alive).sum()) / running,
        )
        # where a safeguard of the QP changed the posed problem, or the returned u failed the final check
        # (`hdsc_torch.layer`, docs/theory.md §5): counts of running periods
        figures["safeguards"] = Safeguards(
            **{
                name: int(f[name].sum())
                for name in ("slack_weight_capped", "target_scaled", "check_failed", "margin_capped")
                if name in f
            }
        )
        events = {name: event_statistics(e, running) for name, e in event_masks(rollout).items()}
        if "level_below_zero" in events:
            below = rollout.alive[..., None] & ~(rollout.margin.detach() > 0)  # (S, N, K)
            by_barrier = tuple(
                TowerEvents(int(below[..., j].sum()), int(entries(below[..., j]).sum()))
                for j in range(below.shape[2])
            )
            events["level_below_zero"] = replace(events["level_below_zero"], by_barrier=by_barrier)
        figures["events"] = Events(**events)
    effort = (rollout.u**2).sum(dim=2).sum(dim=0) * rollout.dt  # (N,) ∫‖u‖² dt
    return ClosedLoopMetrics(
        trajectories=N,
        periods=int(rollout.u.shape[0]),
        dt=rollout.dt,
        T=float(rollout.t[-1]),
        integrator=rollout.integrator,
        violations=Rate.of(int(rollout.violated.sum()), N),
        bridge_corrected_violation_rate=(
            None if rollout.bridge_probability is None else float(rollout.bridge_probability.mean())
        ),
        diverged=int(rollout.diverged.sum()),
        control_effort=SampleStatistics.of(effort),
        **figures,
    )
