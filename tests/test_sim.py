"""Rollouts, the Brownian-bridge crossing correction and Clopper–Pearson intervals."""

import math

import pytest
import torch
from scipy.stats import beta

from hdsc_torch.integrators import Integrator
from hdsc_torch.metrics import clopper_pearson
from hdsc_torch.sim import simulate
from hdsc_torch.systems import ChainOfIntegrators

D = torch.float64


def zero_control(x):
    return torch.zeros(x.shape[0], 1, dtype=x.dtype)


@pytest.mark.parametrize("method", ["euler", "rk4"])
@pytest.mark.parametrize(("dt", "substeps"), [(0.1, 1), (0.01, 1), (0.1, 7)])
def test_noise_scales_with_sqrt_dt(dt, substeps, method):
    """dx = σ dW: Var x_T = σ² T whatever the step (a dt^1.5 scaling would shrink it with dt)."""
    system = ChainOfIntegrators(1, sigma=0.7)
    N, T = 20_000, 1.0
    roll = simulate(
        system,
        zero_control,
        torch.zeros(N, 1, dtype=D),
        T,
        dt,
        generator=torch.Generator().manual_seed(3),
        integrator=Integrator(method, substeps),
    )
    var = float(roll.x[-1, :, 0].var())
    # the sample variance of N normals has relative standard deviation √(2/(N−1)) ≈ 1 %
    assert abs(var - 0.49 * T) < 4 * 0.49 * math.sqrt(2 / (N - 1))
    assert roll.x.shape == (round(T / dt) + 1, N, 1) and roll.u.shape == (round(T / dt), N, 1)


def test_brownian_bridge_corrects_missed_crossings():
    """Brownian motion from x0 = 0.5 hits 0 before T = 1 with probability 2Φ(−x0/(σ√T)) (reflection).

    With 20 coarse steps the discrete check misses many crossings; the bridge-corrected estimate does not.
    """
    sigma, x0, T, N = 1.0, 0.5, 1.0, 20_000
    exact = math.erfc(x0 / (sigma * math.sqrt(T) * math.sqrt(2)))  # 2Φ(−a) = erfc(a/√2)
    system = ChainOfIntegrators(1, sigma=sigma)
    roll = simulate(
        system,
        zero_control,
        torch.full((N, 1), x0, dtype=D),
        T,
        0.05,
        [lambda x: x[:, 0]],
        torch.Generator().manual_seed(5),
    )
    discrete = float(roll.violated.double().mean())
    corrected = roll.bridge_probability
    est, se = float(corrected.mean()), float(corrected.std() / math.sqrt(N))
    assert abs(est - exact) < 4 * se, (est, exact, se)
    _, hi = clopper_pearson(int(roll.violated.sum()), N)
    assert hi < exact  # the uncorrected rate is biased low, beyond its own confidence interval
    assert discrete < est
    # violated trajectories are frozen at their first non-positive h
    i = int(torch.nonzero(roll.violated)[0])
    k = int(torch.nonzero(roll.h[:, i, 0] <= 0)[0])
    assert bool((roll.x[k:, i] == roll.x[k, i]).all())


@pytest.mark.parametrize(("k", "n"), [(0, 20), (3, 100), (50, 1000), (999, 1000), (1000, 1000), (1, 1)])
def test_clopper_pearson_matches_beta_quantiles(k, n):
    lo, hi = clopper_pearson(k, n)
    ref_lo = 0.0 if k == 0 else beta.ppf(0.025, k, n - k + 1)
    ref_hi = 1.0 if k == n else beta.ppf(0.975, k + 1, n - k)
    assert abs(lo - ref_lo) < 1e-9 and abs(hi - ref_hi) < 1e-9


def test_clopper_pearson_rejects_bad_counts():
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson(5, 3)
    with pytest.raises(ValueError, match="confidence must be in"):
        clopper_pearson(1, 3, confidence=1.5)


def test_simulate_validates_inputs():
    system = ChainOfIntegrators(2)
    with pytest.raises(ValueError, match=r"x0 must have shape \(B, 2\)"):
        simulate(system, zero_control, torch.zeros(3, 1, dtype=D), 1.0, 0.1)
    with pytest.raises(ValueError, match="dt must be a float > 0"):
        simulate(system, zero_control, torch.zeros(3, 2, dtype=D), 1.0, 0.0)


def test_at_the_goal_at_T_counts_who_arrived_and_stayed():
    """Three noiseless first-order integrators under constant controls from 0 toward a goal at 1 (tolerance
    0.2): one stops at 1 (reached, and there at T), one passes through it and goes on to 2 (reached, not
    there at T), one stops short at 0.5 (neither)."""
    from hdsc_torch.metrics import closed_loop_metrics
    from hdsc_torch.task import Goal

    system = ChainOfIntegrators(1, sigma=0.0)
    speeds = torch.tensor([[1.0], [2.0], [0.5]], dtype=D)

    def controller(x):  # move at the given speed for the first second, then stop
        return torch.where(x.new_tensor(float(controller.t)) < 1.0 - 1e-9, speeds, torch.zeros_like(speeds))

    controller.t = 0.0

    def ticking(x):
        u = controller(x)
        controller.t += 0.1
        return u

    roll = simulate(system, ticking, torch.zeros(3, 1, dtype=D), 2.0, 0.1)
    m = closed_loop_metrics(roll, Goal(target=(1.0,), dims=(0,), tolerance=0.2))
    assert roll.x[-1, :, 0].tolist() == pytest.approx([1.0, 2.0, 0.5])
    assert m.goal_reached.count == 2
    assert m.at_goal_at_T.count == 1
    assert m.at_goal_at_T.ci95_low <= 1 / 3 <= m.at_goal_at_T.ci95_high
