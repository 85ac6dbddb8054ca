"""Admissible initial states and proposed gains (`hdsc_torch.admissibility`, docs/theory.md §3).

Every proposal is checked by building a *fresh* tower with the proposed gains and evaluating it: each level
j + 1 must be at least margin · α_j(ψ_j) at every state of x0 (α_j written out here, not taken from the
module), and ψ_0 > 0.
"""

import math

import pytest
import torch

from hdsc_torch import BarrierTower, HOCBFTower, LyapunovTower, check_admissibility, propose_gains
from hdsc_torch.classk import Cubic, Linear
from hdsc_torch.functions import Ball, QuadraticLyapunov
from hdsc_torch.systems import ChainOfIntegrators, Unicycle

D = torch.float64
ENGINES = pytest.mark.parametrize("engine", ["reference", "fast"])
CENTER, RADIUS = [3.0, 2.5], 0.6


def heading_at_obstacle(dist, speed):
    """Car states at distances `dist` from the obstacle, heading straight at it with speeds `speed`."""
    dist, speed = torch.as_tensor(dist, dtype=D), torch.as_tensor(speed, dtype=D)
    ang = torch.linspace(0.3, 5.5, len(dist), dtype=D)
    px, py = CENTER[0] + dist * torch.cos(ang), CENTER[1] + dist * torch.sin(ang)
    heading = torch.atan2(CENTER[0] - px, CENTER[1] - py)  # θ is measured from +y
    return torch.stack([px, py, heading, speed], dim=1)


def chain_states():
    return torch.tensor([[0.5, 0.8, 0.5], [-0.3, 0.2, -1.0], [0.1, -0.6, 0.9]], dtype=D)


def assert_levels_meet_floors(levels, alphas, margin):
    """ψ_0 > 0 and ψ_{j+1} ≥ margin · α_j(ψ_j) at every state; `alphas` are plain callables."""
    assert bool((levels[:, 0] > 0).all()), levels
    for j, alpha in enumerate(alphas[: levels.shape[1] - 1]):
        floor = margin * alpha(levels[:, j])
        assert bool((levels[:, j + 1] >= floor).all()), (j, levels[:, j + 1], floor)
        assert bool((levels[:, j + 1] > 0).all())


def linear(k):
    return lambda s: k * s


# -- barrier towers -------------------------------------------------------------------------------------


@ENGINES
def test_unicycle_ball_r2_gamma_puts_x0_in_every_level(engine):
    car = Unicycle(sigma=0.1)
    x0 = heading_at_obstacle([1.2, 1.5, 2.0, 0.9], [1.5, 1.0, 2.0, 0.8])

    def tower(gamma):
        return BarrierTower(car, Ball(CENTER, RADIUS), 2, gamma=gamma, alpha=[1.0, 2.0], engine=engine)

    original = tower([5.0, 3.0])
    report = check_admissibility(original, x0)
    assert not report.admissible and report.names == ("psi_0", "psi_1")
    assert "psi_1(x0)" in report.message and "propose_gains" in report.message
    proposal = propose_gains(original, x0, margin=0.1)
    assert proposal.parameter == "gamma" and proposal.gains[1] == pytest.approx(3.0)  # the top gain is kept
    assert proposal.gains[0] < 5.0
    torch.testing.assert_close(original.gamma.detach(), torch.tensor([5.0, 3.0], dtype=D))  # left unchanged
    fresh = tower(list(proposal.gains))
    levels = fresh.evaluate(x0).levels.detach()  # evaluate checks the domain: it would raise outside it
    assert_levels_meet_floors(levels, [linear(1.0)], 0.1)
    torch.testing.assert_close(levels, proposal.levels, rtol=1e-12, atol=0.0)
    assert check_admissibility(fresh, x0).admissible
    # the interval is tight: just past its end some state drops below its floor
    hi = proposal.intervals[0][1]
    past = tower([hi * 1.001, 3.0])._engine.evaluate(x0, with_lie=False).levels.detach()
    assert bool((past[:, 1] < 0.1 * past[:, 0]).any())


def test_admissible_x0_keeps_the_current_gains_and_apply_writes_them():
    car = Unicycle(sigma=0.1)
    x0 = heading_at_obstacle([2.0, 2.5], [0.5, 0.5])
    tower = BarrierTower(car, Ball(CENTER, RADIUS), 2, gamma=[0.5, 1.0], alpha=2.0, engine="reference")
    assert check_admissibility(tower, x0).admissible
    proposal = propose_gains(tower, x0, margin=0.2)
    assert proposal.gains == pytest.approx((0.5, 1.0), rel=1e-14)
    other = BarrierTower(car, Ball(CENTER, RADIUS), 2, gamma=[9.0, 9.0], alpha=2.0, engine="reference")
    proposal.apply(other)
    torch.testing.assert_close(other.gamma.detach(), torch.tensor([0.5, 1.0], dtype=D))
    with pytest.raises(ValueError, match="tower must be a tower with 2 steps of gamma"):
        proposal.apply(HOCBFTower(car, Ball(CENTER, RADIUS), 2))


@ENGINES
@pytest.mark.parametrize("margin", [0.1, 0.5])
def test_chain_r3_with_state_dependent_noise(engine, margin):
    system = ChainOfIntegrators(3, sigma=0.2, rho=0.3)
    h = Ball([0.0], 1.0, dims=[0], safe="inside")  # h = 1 − x_0²
    alphas = [Linear(1.0), Cubic(1.0, 0.5), Linear(2.0)]

    def tower(gamma):
        return BarrierTower(system, h, 3, gamma=gamma, alpha=alphas, engine=engine)

    x0 = chain_states()
    original = tower(1.0)
    assert not check_admissibility(original, x0).admissible
    proposal = propose_gains(original, x0, margin=margin)
    assert len(proposal.intervals) == 2 and proposal.gains[2] == pytest.approx(1.0)
    levels = tower(list(proposal.gains)).evaluate(x0).levels.detach()
    assert_levels_meet_floors(levels, [linear(1.0), lambda s: s + 0.5 * s**3], margin)


def test_h_at_or_below_zero_is_reported_and_raises():
    system = ChainOfIntegrators(3, sigma=0.2)
    tower = BarrierTower(system, Ball([0.0], 1.0, dims=[0], safe="inside"), 3, engine="reference")
    x0 = torch.tensor([[0.2, 0.0, 0.0], [1.2, 0.0, 0.0]], dtype=D)  # h = −0.44 at the second
    report = check_admissibility(tower, x0)
    assert report.in_domain.tolist() == [True, False]
    assert "psi_0(x0) = -0.44" in report.message and "no gains can change that" in report.message
    with pytest.raises(ValueError, match=r"no gains make x0 admissible: .*h\(x0\) = psi_0\(x0\) ≤ 0"):
        propose_gains(tower, x0)
    with pytest.raises(ValueError, match="no gains make x0 admissible"):
        propose_gains(tower, torch.tensor([1.0, 0.0, 0.0], dtype=D))  # h = 0 exactly: not > 0


def test_bad_arguments():
    tower = BarrierTower(ChainOfIntegrators(2), lambda x: 1 - x[:, 0] ** 2, 2, engine="reference")
    x0 = torch.zeros(1, 2, dtype=D)
    for margin in (0.0, 1.0, -0.1, True):
        with pytest.raises(ValueError, match="margin must be a float in"):
            propose_gains(tower, x0, margin=margin)
    with pytest.raises(ValueError, match="tower must be a BarrierTower, HOCBFTower or LyapunovTower"):
        check_admissibility(lambda x: x, x0)
    with pytest.raises(ValueError):
        check_admissibility(tower, torch.zeros(1, 3, dtype=D))  # wrong state size


# -- HOCBF towers: the gains k of α_j ---------------------------------------------------------------------


@ENGINES
def test_hocbf_unicycle_r2_raises_k0(engine):
    car = Unicycle(sigma=0.3)
    x0 = heading_at_obstacle([1.2, 1.5, 2.0, 0.9], [1.5, 1.0, 2.0, 0.8])
    tower = HOCBFTower(car, Ball(CENTER, RADIUS), 2, alpha=[0.2, 1.0], engine=engine)
    assert not check_admissibility(tower, x0).admissible
    proposal = propose_gains(tower, x0, margin=0.1)
    assert (
        proposal.parameter == "alpha.k"
        and proposal.gains[0] > 0.2
        and proposal.gains[1] == pytest.approx(1.0)
    )
    assert math.isinf(proposal.intervals[0][1])
    k0 = proposal.gains[0]
    fresh = HOCBFTower(car, Ball(CENTER, RADIUS), 2, alpha=list(proposal.gains), engine=engine)
    assert_levels_meet_floors(fresh.evaluate(x0).levels.detach(), [linear(k0)], 0.1)
    # closed form: ψ_1 = L_f h + k_0 h ≥ 0.1 k_0 h  ⇔  k_0 ≥ −L_f h / (0.9 h), L_f h = −2 v dist
    dist, v = torch.tensor([1.2, 1.5, 2.0, 0.9], dtype=D), torch.tensor([1.5, 1.0, 2.0, 0.8], dtype=D)
    k_min = float((2 * v * dist / (0.9 * (dist**2 - RADIUS**2))).max())
    assert proposal.intervals[0][0] == pytest.approx(k_min, rel=1e-10)


def test_hocbf_chain_r3_with_a_cubic():
    system = ChainOfIntegrators(3, sigma=0.5)
    h = Ball([0.0], 1.0, dims=[0], safe="inside")
    tower = HOCBFTower(system, h, 3, alpha=[Linear(0.1), Cubic(0.1, 0.2), Linear(1.0)], engine="fast")
    x0 = chain_states()
    assert not check_admissibility(tower, x0).admissible
    proposal = propose_gains(tower, x0, margin=0.25)
    k0, k1, _ = proposal.gains
    fresh = HOCBFTower(system, h, 3, alpha=[Linear(k0), Cubic(k1, 0.2), Linear(1.0)], engine="reference")
    levels = fresh.evaluate(x0).levels.detach()
    assert_levels_meet_floors(levels, [linear(k0), lambda s: k1 * s + 0.2 * s**3], 0.25)


# -- Lyapunov towers: υ_i, with χ_1 a matter of d ---------------------------------------------------------


def test_lyapunov_chain_r3_upsilon_and_the_d_advice():
    system = ChainOfIntegrators(3, sigma=0.2)
    V = QuadraticLyapunov([0.0], dims=[0])  # V_0 = ½ x_0²

    def tower(upsilon, d):
        return LyapunovTower(system, V, 3, upsilon=upsilon, beta=[1.0, 2.0], d=d, engine="reference")

    x0 = chain_states()
    report = check_admissibility(tower(5.0, 1.0), x0)
    assert report.names == ("chi_1", "chi_2") and not report.admissible
    proposal = propose_gains(tower(5.0, 1.0), x0, margin=0.1)
    assert proposal.parameter == "upsilon" and proposal.gains[1] == pytest.approx(5.0)
    levels = tower(list(proposal.gains), 1.0).evaluate(x0).levels.detach()
    assert_levels_meet_floors(levels, [linear(1.0)], 0.1)
    # χ_1 = d − 𝓛_0V_0 = d − x_0 x_1 depends on no υ: with d = 0 it is −0.4 at the first state
    with pytest.raises(ValueError, match=r"chi_1\(x0\) = -0.4 .* for d > 0.4 \(now d = 0\)"):
        propose_gains(tower(1.0, 0.0), x0)


# -- feasibility of the QP near the boundary: a closed form ---------------------------------------------
#
# The double integrator ẍ = u, |u| ≤ ū, noise σ dW on v = ẋ (`ChainOfIntegrators(2)`), must keep |x| < R:
# h = R² − x², r_b = 2, α_i(s) = k_i s. Written out by hand (docs/theory.md §3 and the Itô rule of §2.2;
# ∇h ⊥ Σ, so the first step has no Itô term):
#
#     ψ_1 = k_0 h − 2γ_0 x v / h²,
#     ∂ψ_1/∂x = −2k_0 x − 2γ_0 v (1/h² + 4x²/h³),     ∂ψ_1/∂v = −2γ_0 x / h²,     ∂²ψ_1/∂v² = 0,
#     a = k_1 ψ_1 + γ_1 v ∂ψ_1/∂x / ψ_1² − γ_1 σ² (∂ψ_1/∂v)² / ψ_1³,     b = γ_1 ∂ψ_1/∂v / ψ_1².
#
# The top row a + b u ≥ 0 can hold with |u| ≤ ū iff a + |b| ū ≥ 0: for x > 0 (b < 0) it asks u ≤ a/|b|,
# i.e. a deceleration of at least −a/|b|, which the box gives iff −a/|b| ≤ ū.

R, U_MAX = 1.0, 1.0
BOX = ([-1.0, -2.0], [1.0, 2.0])  # x, v


def double_integrator_layer(sigma, gamma, alpha):
    from hdsc_torch import SafetyLayer

    system = ChainOfIntegrators(2, sigma=sigma)
    h = Ball([0.0], R, dims=[0], safe="inside")
    tower = BarrierTower(system, h, 2, gamma=gamma, alpha=alpha, engine="fast")
    return SafetyLayer(system, [tower], None, Q=1.0, u_lo=[-U_MAX], u_hi=[U_MAX])


def double_integrator_rows(x, sigma, gamma, alpha):
    """(h, ψ_1, a, b) at states x (N, 2), by the closed form above."""
    (g0, g1), (k0, k1) = gamma, alpha
    X, V = x.unbind(1)
    h = R**2 - X**2
    psi1 = k0 * h - 2 * g0 * X * V / h**2
    psi1_x = -2 * k0 * X - 2 * g0 * V * (1 / h**2 + 4 * X**2 / h**3)
    psi1_v = -2 * g0 * X / h**2
    a = k1 * psi1 + g1 * V * psi1_x / psi1**2 - g1 * sigma**2 * psi1_v**2 / psi1**3
    b = g1 * psi1_v / psi1**2
    return h, psi1, a, b


def test_feasibility_near_the_boundary_equals_the_closed_form():
    from hdsc_torch.admissibility import check_feasibility, sample_safe_states

    stats = pytest.importorskip("scipy.stats")
    sigma, gamma, alpha, band = 0.2, (0.1, 0.1), (1.0, 1.0), 0.5
    layer = double_integrator_layer(sigma, gamma, alpha)
    x = sample_safe_states(layer, *BOX, 2000, band=band, seed=3)
    assert x.shape == (2000, 2)
    h, psi1, a, b = double_integrator_rows(x, sigma, gamma, alpha)
    assert bool(((h > 0) & (h <= band) & (psi1 > 0)).all())  # in ∩C_i, near ∂C_0
    report = check_feasibility(layer, x)
    assert report.count == 2000 and report.excluded == 0
    capacity = a + b.abs() * U_MAX
    normalised = capacity / (a.abs() + b.abs() * U_MAX)
    assert float(normalised.abs().min()) > 1e-9  # no state so close to the edge that rounding could decide
    torch.testing.assert_close(report.capacity[:, 0], capacity, rtol=1e-9, atol=0.0)
    assert torch.equal(report.feasible, capacity >= 0)  # the QP's verdict is the closed form's, everywhere
    k = int((capacity >= 0).sum())
    assert 0 < k < 2000 and report.feasible_count == k and report.fraction == k / 2000
    lo = stats.beta.ppf(0.025, k, 2000 - k + 1)  # Clopper–Pearson from the beta quantiles
    hi = stats.beta.ppf(0.975, k + 1, 2000 - k)
    assert report.interval == pytest.approx((lo, hi), rel=1e-6)
    w = int(report.worst[0])  # the worst state: infeasible, and the least normalised capacity of all
    assert not bool(report.feasible[w]) and w == int(torch.argmin(normalised))
    assert f"{k} of 2000" in report.message and "Clopper–Pearson" in report.message


def test_a_gamma_0_scan_says_which_gains_make_every_sampled_state_feasible():
    from hdsc_torch.admissibility import scan_gains

    sigma, gamma, alpha, band = 0.0, (0.1, 0.1), (1.0, 1.0), 0.5
    layer = double_integrator_layer(sigma, gamma, alpha)
    factors = (1.0, 10.0, 100.0, 1000.0)
    scan = scan_gains(layer, *BOX, factors, band=band, gain="gamma_0", count=1000, draws=20_000, seed=1)
    torch.testing.assert_close(layer.barriers[0].gamma.detach(), torch.tensor(gamma, dtype=D))  # restored
    expected_holding = []
    for s, report, values in zip(factors, scan.reports, scan.values, strict=True):
        scaled = (gamma[0] * s, gamma[1])
        assert values["gamma"] == pytest.approx(list(scaled), rel=1e-12)
        h, psi1, a, b = double_integrator_rows(report.states, sigma, scaled, alpha)
        assert report.count == 1000 and bool(((h > 0) & (h <= band) & (psi1 > 0)).all())
        closed = a + b.abs() * U_MAX >= 0
        assert torch.equal(report.feasible, closed), s
        if bool(closed.all()):
            expected_holding.append(s)
    assert scan.holding == tuple(expected_holding)
    assert 0 < len(expected_holding) < len(factors)  # the scan separates gains that hold from those that fail
    assert scan.feasible_range == (min(expected_holding), max(expected_holding)) and scan.contiguous
    assert "every sampled state is feasible for s in" in scan.message


def test_no_state_near_the_boundary_and_no_admissible_gains_are_admissibility_errors():
    from hdsc_torch.admissibility import AdmissibilityError, sample_safe_states

    layer = double_integrator_layer(0.1, (0.1, 0.1), (1.0, 1.0))
    with pytest.raises(AdmissibilityError, match=r"^admissibility: none of 1000 states drawn in the box"):
        sample_safe_states(layer, [1.5, -1.0], [2.0, 1.0], 10, band=0.5, max_draws=1000)  # all |x| > R
    tower = layer.barriers[0]
    with pytest.raises(AdmissibilityError, match=r"^admissibility: no gains make x0 admissible"):
        propose_gains(tower, torch.tensor([1.2, 0.0], dtype=D))
    with pytest.raises(ValueError, match="band must be a float > 0"):
        sample_safe_states(layer, *BOX, 10, band=-1.0)
