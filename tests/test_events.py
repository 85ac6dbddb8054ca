"""Event statistics: periods spent in an event and its entries (new excursions), counted exactly on a
hand-built rollout (nothing after a freeze), Garwood's exact Poisson interval against scipy's χ²
quantiles, and the new figures in the metrics, the summary, the fit's before/after table and a real
closed loop."""

import math
from pathlib import Path

import pytest
import torch

from hdsc_torch.experiment import Experiment, load_config, summary
from hdsc_torch.integrators import Integrator
from hdsc_torch.metrics import (
    ClosedLoopMetrics,
    Rate,
    SampleStatistics,
    TowerEvents,
    closed_loop_metrics,
    entries,
    event_masks,
    poisson_interval,
)
from hdsc_torch.reporting import before_after_table
from hdsc_torch.sim import Rollout

CONFIGS = Path(__file__).parent.parent / "configs"
S, B, K = 6, 3, 2

# trajectory 1 violates at the end of period 2 and is frozen from period 3 on (alive False)
ALIVE = torch.tensor([[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 1], [1, 0, 1], [1, 0, 1]], dtype=torch.bool)


def _col(*columns) -> torch.Tensor:
    """(S, B) bool from B per-trajectory lists of S values."""
    return torch.tensor(columns, dtype=torch.bool).T


def hand_rollout() -> Rollout:
    """S = 6 periods, B = 3 trajectories, K = 2 towers, flags as `simulate` records them (flag ∧ alive),
    so that ¬feasible and ¬lyapunov_in_domain are True on frozen periods and must not count."""
    raw_feasible = _col([0, 0, 1, 0, 1, 1], [1, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1])
    raw_recovery = _col([0, 0, 0, 0, 0, 0], [0, 0, 1, 1, 1, 1], [1, 0, 1, 0, 1, 1])
    raw_lyapunov = _col([1, 0, 0, 0, 0, 1], [1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1])
    margin = torch.ones(S, B, K, dtype=torch.float64)
    margin[1, 0, 0] = -0.1  # trajectory 0: tower 0 below 0 in period 1, tower 1 in periods 0 and 1
    margin[0:2, 0, 1] = -0.2
    margin[2, 1, 0] = 0.0  # trajectory 1: tower 0 at 0 in period 2 (counts: not > 0) …
    margin[3:, 1, :] = -5.0  # … and below 0 after its freeze (does not count)
    margin[5, 2, 1] = math.nan  # trajectory 2: a level that is not a number (counts)
    flags = {
        "feasible": raw_feasible & ALIVE,
        "recovery": raw_recovery & ALIVE,
        "certified": ALIVE.clone(),
        "lyapunov_in_domain": raw_lyapunov & ALIVE,
    }
    h = torch.ones(S + 1, B, K, dtype=torch.float64)
    h[3:, 1, 0] = -0.01  # the violation of trajectory 1 (h ≤ 0 at the end of period 2, then frozen)
    violated = torch.tensor([False, True, False])
    return Rollout(
        t=torch.arange(S + 1, dtype=torch.float64) * 0.01,
        x=torch.zeros(S + 1, B, 4, dtype=torch.float64),
        u=torch.zeros(S, B, 2, dtype=torch.float64),
        h=h,
        alive=ALIVE,
        violated=violated,
        diverged=torch.zeros(B, dtype=torch.bool),
        dt=0.01,
        integrator=Integrator(),
        flags=flags,
        margin=margin,
        bridge_probability=violated.double(),
    )


#: kind → (periods, entries, trajectories with one at least), counted by hand from `hand_rollout`
EXPECTED = {
    # traj 0: 1 1 0 1 0 0 (3 periods, 2 entries); traj 1: 0 1 1 | frozen (2, 1); traj 2: none
    "infeasible": (5, 3, 2),
    # traj 1: 0 0 1 | frozen (1, 1); traj 2: 1 0 1 0 1 1 (4, 3: the first period is an entry)
    "recovery": (5, 4, 2),
    # traj 0: 0 1 1 1 1 0 (4, 1)
    "off_lyapunov_domain": (4, 1, 1),
    # traj 0: 1 1 0 0 0 0 (2, 1); traj 1: 0 0 1 | frozen (1, 1); traj 2: 0 0 0 0 0 1 (1, 1)
    "level_below_zero": (4, 3, 3),
}


def test_periods_and_entries_are_counted_exactly_and_nothing_after_a_freeze():
    roll = hand_rollout()
    metrics = closed_loop_metrics(roll)
    running = int(ALIVE.sum())
    assert running == 15
    events = dict(metrics.events.items())
    assert set(events) == set(EXPECTED)
    for kind, (periods, new, trajectories) in EXPECTED.items():
        ev = events[kind]
        assert ev.periods.count == periods, kind
        assert ev.entries.count == new, kind
        assert ev.trajectories.count == trajectories, kind
        assert ev.mean_duration == pytest.approx(periods / new)
        for c, k in ((ev.periods, periods), (ev.entries, new)):
            lo, hi = poisson_interval(k)
            assert c.per_period.rate == k / running
            assert c.per_period.ci95 == pytest.approx((lo / running, hi / running), rel=1e-14)
            assert c.per_episode.rate == k / B
            assert c.per_episode.ci95 == pytest.approx((lo / B, hi / B), rel=1e-14)
    # the existing figures are unchanged: step rates over the running periods
    assert metrics.step_rates.periods_running == running
    assert metrics.step_rates.infeasible == pytest.approx(5 / 15)
    assert metrics.violations.count == 1
    # the barrier levels, tower by tower (trajectory 1's levels after its freeze do not count)
    assert metrics.events.level_below_zero.by_barrier == (
        TowerEvents(periods=2, entries=2),  # traj 0 period 1, traj 1 period 2
        TowerEvents(periods=3, entries=2),  # traj 0 periods 0–1, traj 2 period 5 (not a number)
    )


def test_entries_start_an_excursion_and_the_first_period_counts():
    e = _col([1, 1, 0, 1], [0, 0, 0, 0], [0, 1, 1, 1])
    assert entries(e).T.tolist() == [[True, False, False, True], [False] * 4, [False, True, False, False]]
    assert entries(e[:0]).shape == (0, 3)  # no periods: no entries


def test_no_safety_flags_no_events():
    roll = hand_rollout()
    roll.flags, roll.margin = {}, None
    assert event_masks(roll) == {}
    metrics = closed_loop_metrics(roll)
    assert metrics.events is None and "events" not in metrics.to_dict()


@pytest.mark.parametrize("k", [0, 1, 5, 100, 10_000])
@pytest.mark.parametrize("confidence", [0.95, 0.9, 0.99])
def test_poisson_interval_is_garwoods(k, confidence):
    """μ_lo = ½ χ²_{2k}(α/2), μ_hi = ½ χ²_{2k+2}(1 − α/2), to 1e−10 relative (scipy is a dev extra only)."""
    chi2 = pytest.importorskip("scipy.stats").chi2
    alpha = 1 - confidence
    lo, hi = poisson_interval(k, confidence=confidence)
    want_lo = 0.0 if k == 0 else chi2.ppf(alpha / 2, 2 * k) / 2
    want_hi = chi2.ppf(1 - alpha / 2, 2 * k + 2) / 2
    assert hi == pytest.approx(want_hi, rel=1e-10, abs=0)
    assert lo == pytest.approx(want_lo, rel=1e-10, abs=0)
    assert 0 <= lo < k + 1e-12 and hi > k  # the interval holds the estimate
    # the exposure only scales it
    lo2, hi2 = poisson_interval(k, exposure=800_000.0, confidence=confidence)
    assert (lo2, hi2) == pytest.approx((lo / 800_000, hi / 800_000), rel=1e-15)


def test_poisson_interval_refuses_bad_input():
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="count"):
            poisson_interval(bad)
    with pytest.raises(ValueError, match="exposure"):
        poisson_interval(3, exposure=0.0)
    with pytest.raises(ValueError, match="confidence"):
        poisson_interval(3, confidence=1.0)


def test_the_interval_needs_no_scipy():
    """`hdsc_torch.metrics` loaded on its own with scipy unimportable still gives the interval: k = 0's
    exact upper bound −ln(α/2) (e^{−μ} = α/2)."""
    import subprocess
    import sys

    import hdsc_torch.metrics as evaluation

    code = (
        "import importlib.util, sys\n"
        "sys.modules['scipy'] = None\n"
        f"spec = importlib.util.spec_from_file_location('evaluation', {evaluation.__file__!r})\n"
        "module = importlib.util.module_from_spec(spec); sys.modules[spec.name] = module\n"  # its dataclasses
        "spec.loader.exec_module(module)\n"
        "assert 'scipy.stats' not in sys.modules\n"
        "print(repr(module.poisson_interval(0)[1]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout) == pytest.approx(-math.log(0.025), rel=1e-13)


def _with_task_figures(metrics: ClosedLoopMetrics) -> ClosedLoopMetrics:
    """The task figures `before_after_table` reads, for a rollout made without a goal."""
    empty = Rate(count=0, trials=metrics.trajectories, ci95_low=0.0, ci95_high=0.9)
    return metrics.replace(
        goal_reached=empty,
        at_goal_at_T=empty,
        time_to_goal=SampleStatistics(None, None, None, None, None),
        final_distance=SampleStatistics(1.0, 0.0, 1.0, 1.0, 1.0),
    )


def test_summary_and_before_after_show_periods_and_entries():
    metrics = closed_loop_metrics(hand_rollout())
    text = summary(metrics)
    lines = {line.split()[0]: line for line in text.splitlines()[1:]}
    assert "periods 5 (3.33e-01/period" in lines["infeasible"]
    assert "entries 3 (2.00e-01/period" in lines["infeasible"]
    assert "1.67/episode" in lines["infeasible"] and "1/episode" in lines["infeasible"]
    assert "in 2/3 trajectories, 1.67 periods each" in lines["infeasible"]
    assert "periods 5 " in lines["recovery"] and "entries 4 " in lines["recovery"]
    lo, hi = poisson_interval(4, 15)
    assert f"95 % CI {lo:.2e}–{hi:.2e}" in lines["recovery"]
    assert "by tower 2/2, 3/2" in lines["level"]
    assert "periods 4 " in lines["off"] and "in 1/3 trajectories, 4.00 periods each" in lines["off"]
    table = before_after_table(None, _with_task_figures(metrics))
    head, rule, before, after = table.splitlines()
    assert before.startswith("| before | — |")
    assert "infeasible periods / entries" in head and "recovery periods / entries" in head
    assert head.count("|") == rule.count("|") == after.count("|")
    assert "| 5 / 3 of 15 (3.3e-01 / 2.0e-01) | 5 / 4 of 15 (3.3e-01 / 2.7e-01) |" in after


def test_a_closed_loop_counts_events_as_a_plain_loop_does():
    """The smoke car with a tight box and more noise: infeasible, recovery and off-domain periods occur;
    the metrics agree with a per-trajectory loop over `Rollout.alive` and the flags."""
    config = load_config(CONFIGS / "smoke.yaml")
    config["model"]["layer"]["u_lo"], config["model"]["layer"]["u_hi"] = [-1.0, -0.5], [1.0, 0.5]
    config["model"]["layer"]["system"]["kwargs"]["sigma"] = 0.5
    config["model"]["T"] = 1.0
    roll, metrics = Experiment.from_config(config).held_out(4)
    flags, alive = roll.flags, roll.alive.tolist()
    masks = {
        "infeasible": (~flags["feasible"]).tolist(),
        "recovery": flags["recovery"].tolist(),
        "off_lyapunov_domain": (~flags["lyapunov_in_domain"]).tolist(),
        "level_below_zero": (~(roll.margin > 0).all(dim=2)).tolist(),
    }
    for kind, mask in masks.items():
        periods = new = 0
        for b in range(roll.alive.shape[1]):
            previous = False
            for k in range(roll.alive.shape[0]):
                now = alive[k][b] and mask[k][b]
                periods += now
                new += now and not previous
                previous = now
        ev = getattr(metrics.events, kind)
        assert (ev.periods.count, ev.entries.count) == (periods, new), kind
        assert ev.entries.count <= ev.periods.count
        step = metrics.step_rates.rates().get(kind)
        if step is not None:
            assert ev.periods.per_period.rate == pytest.approx(step, rel=1e-15)
    assert metrics.events.infeasible.periods.count > 0  # the test is exercised
    assert metrics.events.recovery.entries.count > 0
    assert "entries" in summary(metrics)
    inf, n = metrics.events.infeasible, metrics.step_rates.periods_running
    assert f"| {inf.periods.count} / {inf.entries.count} of {n} (" in before_after_table(None, metrics)


def test_the_qp_safeguards_are_counted_and_printed():
    """The periods where a safeguard of the QP bound (`slack_weight_capped`, `target_scaled`) or the final
    check failed are counted in `metrics.safeguards` and printed by `summary`; a huge u_ref moves the
    target in every running period."""
    import yaml

    from hdsc_torch.layer import SafetyLayer
    from hdsc_torch.sim import simulate

    config = yaml.safe_load((Path(__file__).parent.parent / "configs" / "smoke.yaml").read_text())
    layer = SafetyLayer.from_config(config["model"]["layer"])
    x0 = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 3, dtype=torch.float64)
    huge = torch.tensor([1e12, -1e12], dtype=torch.float64)
    roll = simulate(layer.system, lambda x: layer.solve(x, huge.expand(x.shape[0], 2)), x0, 0.05, 0.01, [])
    metrics = closed_loop_metrics(roll)
    running = metrics.step_rates.periods_running
    assert metrics.safeguards.target_scaled == running == 15
    assert metrics.safeguards.check_failed == 0
    assert f"target moved toward the box in {running}" in summary(metrics)
