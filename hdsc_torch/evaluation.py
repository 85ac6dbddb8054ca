"""Safety statistics: violation rates with exact (Clopper–Pearson) confidence intervals.

A safety claim is a statistic: k violations in N independent trajectories bound the violation rate by
the Clopper–Pearson interval, the set of rates p for which k is not in either α/2 tail of Binomial(N, p).
Zero violations in 20 runs only bound the rate by about 15 % (95 %); use N ≥ 10³ for rates.
"""

from __future__ import annotations

import math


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
