"""The deterministic HOCBF baseline (`HOCBFTower`, docs/theory.md §3): closed forms at r = 2, the fast engine
against the reference, indifference to noise, and the tower inside a `SafetyLayer` (solve, save, load,
config)."""

import warnings

import pytest
import torch
from systems_for_tests import U_HI, U_LO, OffSpanNoise3, car_states

from hdsc_torch import BarrierTower, HOCBFTower, LyapunovTower, SafetyLayer, load_safety_layer
from hdsc_torch.classk import Cubic, Linear
from hdsc_torch.engines.fast import FastEngineFallbackWarning
from hdsc_torch.functions import Ball, QuadraticLyapunov
from hdsc_torch.sim import simulate
from hdsc_torch.systems import ChainOfIntegrators, Unicycle

D = torch.float64
ENGINES = pytest.mark.parametrize("engine", ["reference", "fast"])
CENTER, RADIUS = (3.0, 2.5), 0.6


def assert_close(ours, theirs, rtol, what=""):
    """Entrywise agreement to `rtol` of the reference's largest entry (b can be small next to a)."""
    ours, theirs = ours.detach(), theirs.detach()
    assert ours.shape == theirs.shape, f"{what}: {tuple(ours.shape)} vs {tuple(theirs.shape)}"
    scale = float(theirs.abs().max()) if theirs.numel() else 0.0
    torch.testing.assert_close(ours, theirs, rtol=rtol, atol=rtol * scale, msg=lambda m: f"{what}: {m}")


def chain_h(x):
    """Non-linear in x_0, so that every derivative of h up to order 2r is nonzero."""
    return 1.0 - x[:, 0] ** 2 - 0.5 * torch.sin(x[:, 0])


# -- closed forms at r = 2 -----------------------------------------------------------------------------


@ENGINES
def test_unicycle_ball_r2_matches_the_closed_form(engine):
    """h = ‖p − c‖² − R², f = v (sin θ, cos θ, 0, 0), G = [[0, 0], [0, 0], [v, 0], [0, 1]], α_i(s) = k_i s:

    ψ_1 = L_f h + k_0 h,    L_f h = 2v (Δx sin θ + Δy cos θ),
    a   = L_f ψ_1 + k_1 ψ_1 = 2v² + k_0 L_f h + k_1 ψ_1,
    b   = L_G ψ_1 = (2v² (Δx cos θ − Δy sin θ), 2 (Δx sin θ + Δy cos θ)).
    """
    k0, k1 = 1.5, 2.5
    tower = HOCBFTower(Unicycle(sigma=0.3), Ball(CENTER, RADIUS), 2, alpha=[k0, k1], engine=engine)
    x = car_states(200, seed=3, low=(-1.0, -1.0, -3.0, 0.1), high=(5.0, 5.0, 3.0, 2.0))
    ev = tower.evaluate(x, validate=False)
    px, py, th, v = x.unbind(1)
    dx, dy = px - CENTER[0], py - CENTER[1]
    h = dx**2 + dy**2 - RADIUS**2
    lfh = 2 * v * (dx * th.sin() + dy * th.cos())
    psi1 = lfh + k0 * h
    a = 2 * v**2 + k0 * lfh + k1 * psi1
    b = torch.stack([2 * v**2 * (dx * th.cos() - dy * th.sin()), 2 * (dx * th.sin() + dy * th.cos())], 1)
    assert_close(ev.levels, torch.stack([h, psi1], 1), 1e-12, "levels")
    assert_close(ev.a, a, 1e-12, "a")
    assert_close(ev.b, b, 1e-12, "b")
    grad_h = torch.stack([2 * dx, 2 * dy, 0 * v, 0 * v], 1)  # the relative-degree terms of ψ_0: L_G h = 0
    assert_close(ev.lie_G[:, 0], torch.zeros_like(b), 1e-12, "L_G h")
    assert_close(ev.grad_norm[:, 0], torch.linalg.vector_norm(grad_h, dim=1), 1e-12, "|grad h|")
    assert_close(ev.lie_G[:, 1], b, 1e-12, "L_G psi_1")


@ENGINES
def test_chain_r2_with_a_cubic_class_k_matches_the_closed_form(engine):
    """x'' = u, h(x_0), α_0(s) = k s, α_1(s) = k' s + c s³: ψ_1 = h' x_1 + k h,
    a = (h'' x_1 + k h') x_1 + α_1(ψ_1), b = h'."""
    k, k1, c = 0.7, 1.3, 0.2
    system = ChainOfIntegrators(2, sigma=0.4, rho=0.5)
    tower = HOCBFTower(system, chain_h, 2, alpha=[Linear(k), Cubic(k1, c)], engine=engine)
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(100, 2, generator=g, dtype=D) - 0.5) * torch.tensor([1.6, 4.0], dtype=D)
    ev = tower.evaluate(x, validate=False)
    x0, x1 = x.unbind(1)
    h = chain_h(x)
    dh, d2h = -2 * x0 - 0.5 * torch.cos(x0), -2 + 0.5 * torch.sin(x0)
    psi1 = dh * x1 + k * h
    a = (d2h * x1 + k * dh) * x1 + k1 * psi1 + c * psi1**3
    assert_close(ev.levels, torch.stack([h, psi1], 1), 1e-12, "levels")
    assert_close(ev.a, a, 1e-12, "a")
    assert_close(ev.b, dh[:, None], 1e-12, "b")


def test_declared_relative_degree_is_checked():
    car = Unicycle(sigma=0.1)
    x = car_states(8, seed=1)
    with pytest.raises(
        ValueError, match=r"relative_degree=1 contradicts the system: the top row must depend"
    ):
        HOCBFTower(car, Ball(CENTER, RADIUS), 1, engine="reference").evaluate(x, validate=False)
    with pytest.raises(ValueError, match=r"relative_degree=3 contradicts the system: ∇psi_1·G must vanish"):
        HOCBFTower(car, Ball(CENTER, RADIUS), 3, engine="reference").evaluate(x, validate=False)
    with pytest.raises(ValueError, match="alpha must have 2 entries"):
        HOCBFTower(car, Ball(CENTER, RADIUS), 2, alpha=[1.0, 2.0, 3.0])
    with pytest.raises(TypeError):
        HOCBFTower(car, Ball(CENTER, RADIUS), 2, gamma=1.0)  # no weights γ


# -- the fast engine against the reference -----------------------------------------------------------------


def both(make):
    """(fast, reference) towers from ``make(engine)``; the fast one must not fall back."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        return make("fast"), make("reference")


def compare(fast, ref, x, rtol=1e-10):
    """Levels, row, relative-degree terms and the gradients (x and every parameter) of one weighted scalar."""
    outputs = []
    for tower in (fast, ref):
        xg = x.clone().requires_grad_(True)
        ev = tower.evaluate(xg, validate=False)
        parts = [ev.levels, ev.a[:, None], ev.b]
        scalar = sum(
            (p / p.detach().abs().amax(0).clamp_min(1e-300)).sum() * (i + 1) for i, p in enumerate(parts)
        )
        grads = torch.autograd.grad(scalar, [xg, *tower.parameters()])
        outputs.append((ev, grads))
    (ev_f, g_f), (ev_r, g_r) = outputs
    for field in ("levels", "a", "b", "lie_G", "grad_norm"):
        assert_close(getattr(ev_f, field), getattr(ev_r, field), rtol, field)
    names = ["x"] + [name for name, _ in ref.named_parameters()]
    for name, gf, gr in zip(names, g_f, g_r, strict=True):
        assert_close(gf, gr, rtol, f"d/d{name}")
    assert fast._engine._fallback_reason is None


def test_fast_equals_reference_unicycle_r2_cubic():
    fast, ref = both(
        lambda e: HOCBFTower(
            Unicycle(sigma=0.2), Ball(CENTER, RADIUS), 2, alpha=[Linear(1.5), Cubic(2.0, 0.3)], engine=e
        )
    )
    compare(fast, ref, car_states(100, seed=2))


@pytest.mark.parametrize("rho", [0.0, 0.5], ids=["constant noise", "state-dependent noise"])
def test_fast_equals_reference_chain_r3(rho):
    fast, ref = both(
        lambda e: HOCBFTower(
            ChainOfIntegrators(3, sigma=0.3, rho=rho), chain_h, 3, alpha=[1.0, 2.0, 0.5], engine=e
        )
    )
    g = torch.Generator().manual_seed(7)
    compare(fast, ref, (torch.rand(64, 3, generator=g, dtype=D) - 0.5) * 2)


def test_fast_equals_reference_noise_off_the_span_of_G_r3():
    fast, ref = both(
        lambda e: HOCBFTower(
            OffSpanNoise3(), lambda x: 1.0 - x[:, 0] ** 2, 3, alpha=[1.0, 1.5, Cubic(2.0, 0.1)], engine=e
        )
    )
    g = torch.Generator().manual_seed(8)
    compare(fast, ref, (torch.rand(64, 3, generator=g, dtype=D) - 0.5) * 1.5)


# -- noise ------------------------------------------------------------------------------------------------


@ENGINES
def test_noise_level_does_not_change_the_hocbf_rows_but_changes_the_stochastic_towers(engine):
    x = car_states(50, seed=4)

    def rows(cls, sigma, **kwargs):
        tower = cls(Unicycle(sigma=sigma), Ball(CENTER, RADIUS), 2, **kwargs, engine=engine)
        ev = tower.evaluate(x, validate=False)
        return torch.cat([ev.levels, ev.a[:, None], ev.b], 1).detach()

    quiet, noisy = rows(HOCBFTower, 0.0, alpha=[2.0, 2.0]), rows(HOCBFTower, 0.5, alpha=[2.0, 2.0])
    torch.testing.assert_close(noisy, quiet, rtol=1e-14, atol=0.0)
    quiet, noisy = (rows(BarrierTower, s, gamma=[1.0, 1.0], alpha=[2.0, 2.0]) for s in (0.0, 0.5))
    assert float((noisy[:, 2] - quiet[:, 2]).abs().max()) > 1e-3 * float(quiet[:, 2].abs().max())  # a


def test_chain_with_state_dependent_noise_rows_equal_the_noiseless_chains():
    g = torch.Generator().manual_seed(9)
    x = (torch.rand(32, 3, generator=g, dtype=D) - 0.5) * 2
    quiet = HOCBFTower(ChainOfIntegrators(3, sigma=0.0), chain_h, 3, alpha=1.0).evaluate(x, validate=False)
    noisy = HOCBFTower(ChainOfIntegrators(3, sigma=0.4, rho=2.0), chain_h, 3, alpha=1.0).evaluate(
        x, validate=False
    )
    for field in ("levels", "a", "b"):
        torch.testing.assert_close(getattr(noisy, field), getattr(quiet, field), rtol=1e-14, atol=0.0)


# -- in a SafetyLayer ---------------------------------------------------------------------------------------


def hocbf_layer(lyapunov=True):
    """The two obstacles of `systems_for_tests.car_layer` as HOCBF rows, with the same Lyapunov tower."""
    car = Unicycle(sigma=0.1)
    barriers = [
        HOCBFTower(car, Ball([3.0, 2.5], 0.6), 2, alpha=[2.0, 2.0]),
        HOCBFTower(car, Ball([1.0, 1.0], 0.4), 2, alpha=[Linear(3.0), Cubic(3.0, 0.1)]),
    ]
    lyap = (
        LyapunovTower(car, QuadraticLyapunov([4.0, 4.0]), 2, upsilon=[1.0], beta=[1.0], d=1.0)
        if lyapunov
        else None
    )
    return SafetyLayer(car, barriers, lyap, Q=[1000.0, 10.0], p=1000.0, u_lo=U_LO, u_hi=U_HI)


def rows_at(res):
    return res.a + torch.einsum("bkm,bm->bk", res.b, res.u.to(D))


def test_solve_at_closed_loop_states_satisfies_the_hocbf_rows_within_the_box():
    """Cars start heading at the obstacle (3, 2.5) with a reference that accelerates them into it; after 3 s
    of closed loop (they brake in front of it) one solve at the states reached: every row holds,
    a + bᵀu ≥ −1e−9, most of them active, and u is in the box."""
    layer = hocbf_layer()
    x0 = torch.tensor([[3.0, 0.5, 0.0, 1.0]], dtype=D).repeat(8, 1)
    x0[:, 0] += torch.linspace(-0.3, 0.3, 8, dtype=D)
    u_ref = torch.tensor([[0.0, 1.0]], dtype=D)

    def controller(x):
        return layer.solve(x, u_ref.expand(x.shape[0], 2))

    roll = simulate(layer.system, controller, x0, 3.0, 0.05, generator=torch.Generator().manual_seed(0))
    res = controller(roll.x[-1])
    assert bool(res.feasible.all()) and bool(res.barrier_in_domain.all()) and bool(res.certified.all())
    rows = rows_at(res).detach()
    assert float(rows.min()) >= -1e-9
    assert int((rows[:, 0] < 1e-9).sum()) >= 4  # the obstacle's row is active: the car is held in front of it
    assert bool(((res.u >= layer.u_lo) & (res.u <= layer.u_hi)).all())


def test_active_hocbf_rows_hold_without_a_lyapunov_tower():
    """States heading at the obstacle with a reference control that drives into it: the rows are active."""
    layer = hocbf_layer(lyapunov=False)
    g = torch.Generator().manual_seed(2)
    ang = torch.rand(64, generator=g, dtype=D) * 2 * torch.pi
    dist = 1.0 + 0.5 * torch.rand(64, generator=g, dtype=D)
    px, py = 3.0 + dist * torch.cos(ang), 2.5 + dist * torch.sin(ang)
    heading = torch.atan2(3.0 - px, 2.5 - py)  # θ from +y: straight at the obstacle
    x = torch.stack([px, py, heading, torch.full_like(px, 0.6)], 1)
    u_ref = torch.tensor([[0.0, 3.0]], dtype=D).expand(64, 2)  # accelerate toward it
    res = layer.solve(x, u_ref)
    kept = res.barrier_in_domain.all(1) & res.feasible
    assert int(kept.sum()) > 48
    assert bool(((res.a + torch.einsum("bkm,bm->bk", res.b, u_ref)) < 0).any(1)[kept].any())  # u_ref violates
    assert float(rows_at(res).detach()[kept].min()) >= -1e-9
    assert bool(((res.u >= layer.u_lo) & (res.u <= layer.u_hi)).all())


def test_saved_and_loaded_layer_gives_identical_controls(tmp_path):
    layer = hocbf_layer()
    with torch.no_grad():
        layer.barriers[0].class_k[0].log_k.fill_(0.3)  # a "learned" gain, which the file must carry
    layer.save(tmp_path / "layer.pt")
    loaded = load_safety_layer(tmp_path / "layer.pt")
    assert [type(t) for t in loaded.barriers] == [HOCBFTower, HOCBFTower]
    assert [t.config()["kind"] for t in loaded.barriers] == ["hocbf", "hocbf"]
    assert "gamma" not in loaded.config()["barriers"][0]
    x = car_states(64, seed=6)
    torch.testing.assert_close(loaded(x), layer(x), rtol=0.0, atol=0.0)


def test_config_selects_the_hocbf_and_a_bad_kind_names_the_key():
    def config(**barrier):
        return {
            "system": {"class": "Unicycle", "kwargs": {"sigma": 0.1}},
            "barriers": [
                {
                    "function": {"class": "Ball", "kwargs": {"center": [3.0, 2.5], "radius": 0.6}},
                    "relative_degree": 2,
                }
                | barrier
            ],
            "u_lo": U_LO,
            "u_hi": U_HI,
        }

    layer = SafetyLayer.from_config(config(kind="hocbf", alpha=[2.0, 3.0]))
    (tower,) = layer.barriers
    assert isinstance(tower, HOCBFTower)
    assert [float(k.gains()["k"].detach()) for k in tower.class_k] == pytest.approx([2.0, 3.0])
    assert isinstance(SafetyLayer.from_config(config()).barriers[0], BarrierTower)  # the default kind
    with pytest.raises(
        ValueError, match=r"layer\.barriers\[0\]\.kind must be 'barrier' or 'hocbf', got 'hocbff'"
    ):
        SafetyLayer.from_config(config(kind="hocbff"))
    with pytest.raises(ValueError, match=r"layer\.barriers\[0\]\.kind must be .* got 'lyapunov'"):
        SafetyLayer.from_config(config(kind="lyapunov"))
    with pytest.raises(ValueError, match="hocbf tower has unknown key 'gamma'"):
        SafetyLayer.from_config(config(kind="hocbf", gamma=[1.0, 1.0]))


def test_recovery_outside_the_hocbf_domain_brakes_back_into_it():
    """h > 0 but ψ_1 < 0 (too fast toward the obstacle): the layer flags recovery, never certifies it, and
    the ascent vertex of ψ_1's rate (b = L_Gψ_1; here: brake, steer away) brings the car back into the
    domain without touching the obstacle (noiseless, as the HOCBF assumes)."""
    car = Unicycle(sigma=0.0)
    tower = HOCBFTower(car, Ball(CENTER, RADIUS), 2, alpha=[2.0, 2.0])
    layer = SafetyLayer(car, [tower], None, Q=[1.0, 1.0], u_lo=U_LO, u_hi=U_HI)
    heading = torch.atan2(torch.tensor(-0.3, dtype=D), torch.tensor(1.2, dtype=D)) + 0.05  # nearly at it
    x0 = torch.tensor([[3.3, 1.3, float(heading), 1.5]], dtype=D)  # 1.24 m from the centre
    res = layer.solve(x0)
    assert float(res.barrier_margin.detach()) < 0 < float(tower.function(x0))
    assert bool(res.recovery.all()) and not bool(res.certified.any())
    b = res.b[0, 0].detach()
    expected = torch.where(b > 0, layer.u_hi, layer.u_lo)
    torch.testing.assert_close(res.u[0].detach(), expected, rtol=0.0, atol=1e-9)
    roll = simulate(car, layer.solve, x0, 1.5, 0.02)
    assert not bool(roll.violated.any())
    assert bool(roll.flags["recovery"][0]) and not bool(roll.flags["recovery"][-1])
    assert bool(layer.solve(roll.x[-1]).certified.all())
