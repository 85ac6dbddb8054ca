"""The closed loop: hard rows are never dropped, recovery outside a barrier tower's domain, the Lyapunov
fallback, a layer that never raises, and the shipped safety-filter config end to end."""

import math
from pathlib import Path

import pytest
import torch
from systems_for_tests import car_states

from hdsc_torch import SafetyLayer
from hdsc_torch.experiment import Experiment, load_config
from hdsc_torch.integrators import Integrator
from hdsc_torch.sim import simulate

D = torch.float64
CONFIGS = Path(__file__).parent.parent / "configs"


def config_layer(name, **changes):
    layer = load_config(CONFIGS / f"{name}.yaml")["model"]["layer"]
    layer.update(changes)
    return SafetyLayer.from_config(layer)


def row_values(res):
    """(a_k + b_kᵀu) / ‖(a_k, b_k)‖ (B, K): the normalised barrier rows at the returned control."""
    value = res.a + torch.einsum("bkm,bm->bk", res.b, res.u.to(D))
    return value / torch.linalg.vector_norm(torch.cat([res.a[..., None], res.b], -1), dim=-1)


@pytest.mark.parametrize("reference", [False, True], ids=["u_ref=0", "random u_ref"])
def test_hard_rows_hold_wherever_their_towers_are_in_domain(reference):
    """20,000 random car states of the default config: every state whose barrier tower is in its domain and
    whose QP is feasible gets a control satisfying the barrier row, whether or not the Lyapunov tower is in
    its domain — including states where the row is active at u = 0 and the Lyapunov tower is out."""
    layer = config_layer("car_single_obstacle")
    x = car_states(20_000, seed=3, low=(-1.0, -1.0, -math.pi, 0.2), high=(5.0, 5.0, math.pi, 2.2))
    g = torch.Generator().manual_seed(4)
    u_ref = (torch.rand(x.shape[0], 2, generator=g, dtype=D) * 2 - 1) * torch.tensor([12.0, 4.0], dtype=D)
    res = layer.solve(x, u_ref if reference else None)
    kept = res.barrier_in_domain.all(dim=1) & res.feasible
    lyapunov_out = ~res.lyapunov_in_domain
    active_at_zero = (res.a < 0).any(dim=1)
    assert int((kept & lyapunov_out).sum()) > 5000
    assert int((kept & lyapunov_out & active_at_zero).sum()) > 50
    rows = row_values(res).detach()[kept]
    # The exact QP backend accepts a row as held within rtol·(…) + 1000ε‖λ̂‖₁ (hdsc_torch.qp._rowspace): where
    # the Lyapunov slack's weight is at its cap (layer._MAX_SLACK_WEIGHT) that is ~1e−9 of the normalised row.
    assert float(rows.min()) >= -1e-8
    assert float((rows < -1e-10).double().mean()) < 1e-3
    assert bool(res.certified[kept].all()) and not bool(res.recovery[kept].any())
    assert bool(torch.isfinite(res.u).all())
    within = (res.u >= layer.u_lo - 1e-8) & (res.u <= layer.u_hi + 1e-8)  # the same solver tolerance
    assert bool(within.all())


def test_lyapunov_fallback_turns_a_car_that_heads_away_back_toward_the_goal():
    """Out of the Lyapunov domain (the car heads away from the goal), the control raises χ_1, i.e. turns
    toward the goal and slows down — not u = 0."""
    layer = config_layer("car_single_obstacle")
    x = torch.tensor([[4.0, 5.0, 0.3, 1.0], [5.0, 3.5, 2.0, 1.0]], dtype=D)  # past the goal, moving away
    res = layer.solve(x)
    assert not bool(res.lyapunov_in_domain.any()) and bool(res.barrier_in_domain.all())
    bearing = torch.atan2(4.0 - x[:, 0], 4.0 - x[:, 1])
    turn_toward = torch.sign(torch.remainder(bearing - x[:, 2] + math.pi, 2 * math.pi) - math.pi)
    assert bool((torch.sign(res.u[:, 0]) == turn_toward).all()) and bool((res.u[:, 1] < 0).all())
    ref = config_layer("car_single_obstacle", lyapunov_fallback="reference").solve(x)
    torch.testing.assert_close(ref.u, torch.zeros_like(ref.u), atol=1e-12, rtol=0)


def broken_car_states(layer, n=2000, seed=5):
    """Car states with h > 0 but ψ_1 ≤ 0: near the obstacle of `layer`, heading at it fast."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(n, generator=g, dtype=D) * 2 * math.pi
    dist = 0.65 + 0.8 * torch.rand(n, generator=g, dtype=D)
    px, py = 3.0 + dist * torch.cos(ang), 2.5 + dist * torch.sin(ang)
    heading = torch.atan2(3.0 - px, 2.5 - py) + 0.6 * (torch.rand(n, generator=g, dtype=D) - 0.5)
    x = torch.stack([px, py, heading, 0.5 + 2.5 * torch.rand(n, generator=g, dtype=D)], dim=1)
    ev = layer.barriers[0].evaluate(x, validate=False)
    broken = (ev.levels[:, 0] > 0) & (ev.levels[:, 1:] <= 0).any(dim=1)
    return x[broken]


def broken_pendulum_states(layer, n=4000, seed=6):
    """Pendulum states with h = π² − θ₁² > 0 but some ψ_i ≤ 0 (i ≥ 1): θ₁ moving toward ±π."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 8, generator=g, dtype=D)
    x[:, 0] = (torch.rand(n, generator=g, dtype=D) * 2 - 1) * 3.0
    x[:, 4] = torch.sign(x[:, 0]) * 3 * torch.rand(n, generator=g, dtype=D)  # rate outward
    ev = layer.barriers[0].evaluate(x, validate=False)
    broken = (ev.levels[:, 0] > 0) & (ev.levels[:, 1:] <= 0).any(dim=1)
    return x[broken]


@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_recovery_raises_the_top_level_faster_than_the_reference(system):
    """At states with h > 0 and some ψ_i ≤ 0 the layer returns the recovery control, which raises ψ_{r_b−1}
    faster than u_ref does: finite differences of one noise-free closed-loop step (Δt = 1e−6)."""
    if system == "car":
        layer = config_layer("car_single_obstacle", lyapunov=None)
        x = broken_car_states(layer)
    else:
        layer = config_layer("elastic_pendulum", lyapunov=None)
        x = broken_pendulum_states(layer)
    assert x.shape[0] >= 50
    r = layer.barriers[0].relative_degree
    g = torch.Generator().manual_seed(7)
    span = layer.u_hi - layer.u_lo
    u_ref = layer.u_lo + span * (
        0.1 + 0.8 * torch.rand(x.shape[0], layer.system.control_dim, generator=g, dtype=D)
    )
    res = layer.solve(x, u_ref)
    assert bool(res.recovery.all()) and not bool(res.certified.any())
    step = Integrator("rk4", 1)
    dW = torch.zeros(x.shape[0], 1, layer.system.noise_dim, dtype=D)
    dt = 1e-6

    def top_level_after(u):
        x_next = step.step(layer.system, x, u, dt, dW)
        return layer.barriers[0].evaluate_checked(x_next).levels[:, r - 1]

    now = layer.barriers[0].evaluate_checked(x).levels[:, r - 1]
    rate_rec = (top_level_after(res.u) - now) / dt
    rate_ref = (top_level_after(u_ref) - now) / dt
    assert bool((rate_rec > rate_ref).all()), float((rate_rec - rate_ref).min())


def test_paths_that_start_just_outside_C1_regain_the_domain():
    """1,000 cars start 1.1 m from the centre of the obstacle (h = 0.85 > 0), driving straight at it at
    2 m/s: ψ_1 < 0. The fraction that regains the tower's domain (and the collisions) is measured."""
    layer = config_layer("car_three_obstacles_filter")
    x0 = torch.tensor([[3.0, 1.4, 0.0, 2.0]], dtype=D)
    ev = layer.barriers[2].evaluate(x0, validate=False)
    assert float(ev.levels[0, 0]) > 0 and float(ev.levels[0, 1]) < 0
    N = 1000
    roll = simulate(
        layer.system,
        layer.solve,
        x0.expand(N, 4).clone(),
        2.0,
        0.01,
        [t.function for t in layer.barriers],
        torch.Generator().manual_seed(8),
        progress=False,
    )
    regained = (~roll.flags["recovery"] & roll.alive).any(dim=0)
    fraction = float(regained.double().mean())
    collided = int(roll.violated.sum())
    print(f"regained the domain: {fraction:.3f} of {N}; collided: {collided}")
    assert bool(roll.flags["recovery"][0].all())  # every path starts in recovery
    assert fraction >= 0.99 and collided == 0


def test_closed_loop_driven_by_forward_alone_never_raises():
    """`layer(x)` as the whole controller: the three-obstacle car, 1,000 trajectories, 8 s."""
    layer = config_layer("car_three_obstacles")
    N = 1000
    x0 = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=D).expand(N, 4).clone()
    roll = simulate(
        layer.system,
        layer,
        x0,
        8.0,
        0.01,
        [t.function for t in layer.barriers],
        torch.Generator().manual_seed(9),
        progress=False,
    )
    assert bool(torch.isfinite(roll.u).all()) and bool(torch.isfinite(roll.x).all())
    assert int(roll.diverged.sum()) == 0


def test_safety_filter_config_has_no_collision_in_1000_paths():
    """configs/car_three_obstacles_filter.yaml: the barrier-only layer of the three-obstacle car filtering
    the goal-seeking nominal controller (alone it collides), 1,000 paths of 8 s."""
    config = load_config(CONFIGS / "car_three_obstacles_filter.yaml")
    experiment = Experiment.from_config(config)
    assert config["data"]["test_episodes"] == 1000 and experiment.T == 8.0
    _, metrics = experiment.held_out(1000)
    assert metrics.violations.count == 0 and metrics.violations.ci95_high < 0.004
    assert metrics.goal_reached.rate >= 0.95
    print(metrics.goal_reached, metrics.step_rates)
    # the nominal controller alone collides
    nominal = experiment.nominal
    alone = simulate(
        experiment.layer.system,
        nominal,
        experiment.x0.expand(100, 4).clone(),
        8.0,
        0.01,
        [t.function for t in experiment.layer.barriers],
        torch.Generator().manual_seed(0),
        progress=False,
    )
    assert int(alone.violated.sum()) == 100
