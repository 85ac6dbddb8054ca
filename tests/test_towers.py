"""Barrier and Lyapunov towers (reference engine) against independent derivations."""

import numpy as np
import pytest
import sympy as sp
import torch
from _sympy_towers import barrier_rows, lambdify, lyapunov_rows
from systems_for_tests import NoisySingleIntegrator2, OffSpanNoise3, car_h, car_V, pendulum_h
from systems_for_tests import car_states as shared_car_states
from torch.func import functional_call

from hdsc_torch import BarrierTower, LyapunovTower
from hdsc_torch.classk import Cubic, Linear
from hdsc_torch.functions import BacksteppingLyapunov
from hdsc_torch.systems import ChainOfIntegrators, ElasticTwoLink, Unicycle
from hdsc_torch.systems.base import ControlAffineSDE

D = torch.float64
# Both engines are checked against the independent derivations; the fast one is also checked against the
# reference engine in test_fast_engine.py.
ENGINES = pytest.mark.parametrize("engine", ["reference", "fast"])


def assert_rows_close(ours, theirs, rtol=1e-9):
    """Entrywise relative agreement; entries that vanish in the reference are judged on the row's scale."""
    ours = np.asarray(ours, dtype=float)
    theirs = np.asarray(theirs, dtype=float)
    scale = np.max(np.abs(theirs))
    np.testing.assert_allclose(ours, theirs, rtol=rtol, atol=rtol * scale * 1e-3)


# -- sympy models of the systems, written independently of hdsc_torch --------------------------------


def sympy_car(sigma):
    xs = sp.symbols("x0:4")
    _, _, th, v = xs
    f = sp.Matrix([v * sp.sin(th), v * sp.cos(th), 0, 0])
    G = sp.Matrix([[0, 0], [0, 0], [v, 0], [0, 1]])
    return xs, f, G, sigma * G


def sympy_pendulum(J1, J2, Jm, k, xi, sigma):
    xs = sp.symbols("x0:8")
    t1, t2, t1m, t2m, d1, d2, d1m, d2m = xs
    f = sp.Matrix(
        [
            d1,
            d2,
            d1m,
            d2m,
            (-k * (t1 - t1m) - xi * d1) / J1,
            (-k * (t2 - t2m) - xi * d2) / J2,
            *[k * (t1 - t1m) / Jm, k * (t2 - t2m) / Jm],
        ]
    )
    G = sp.zeros(8, 2)
    G[6, 0] = 1 / Jm
    G[7, 1] = 1 / Jm
    return xs, f, G, sigma * G


def sympy_offspan():
    xs = sp.symbols("x0:3")
    x0, x1, x2 = xs
    f = sp.Matrix([x1, x2 + sp.Rational(1, 5) * sp.sin(x0), -x1])
    G = sp.Matrix([0, 0, 1])
    S = sp.Matrix(
        [[sp.Rational(1, 10) * sp.cos(x1), 0], [x0 / 20, sp.Rational(1, 10)], [0, sp.Rational(1, 5)]]
    )
    return xs, f, G, S


def evaluate_sympy(xs, levels, a, b, states):
    fn = lambdify(xs, [*levels, a, *list(b)])
    out = np.array([fn(list(s)) for s in states.tolist()], dtype=float)
    L = len(levels)
    return out[:, :L], out[:, L], out[:, L + 1 :]


def car_states(n):
    """Car states near the start, (x, y) ∈ [0, 2]², |θ| ≤ 1, v ∈ [0.3, 1.3]."""
    return shared_car_states(n, low=(0.0, 0.0, -1.0, 0.3), high=(2.0, 2.0, 1.0, 1.3))


# -- relative degree 1: Clark's stochastic reciprocal CBF, by hand --------------------------------------


@ENGINES
def test_relative_degree_one_is_clarks_condition(engine):
    """ψ_1 = k h − 𝓛_u(γ/h) with 𝓛_u(γ/h) = −γ 𝓛_u h/h² + γ‖∇hᵀΣ‖²/h³, h = 1 − ‖x‖², ∇h = −2x, ∇²h = −2I."""
    system = NoisySingleIntegrator2()
    gamma, k = 0.7, 1.9
    tower = BarrierTower(system, lambda x: 1 - (x**2).sum(1), 1, gamma=[gamma], alpha=[k], engine=engine)
    x = 0.5 * (torch.rand(16, 2, dtype=D) - 0.5)
    a, b = tower.constraint(x)

    h = 1 - (x**2).sum(1)
    f = torch.stack([-x[:, 1], torch.sin(x[:, 0])], dim=1)
    S = system.diffusion(x)
    L0h = (-2 * x * f).sum(1) - (S**2).sum((1, 2))  # ∇h·f + ½ tr(−2I ΣΣᵀ)
    grad_h_sigma = torch.einsum("bn,bnw->bw", -2 * x, S)
    a_hand = k * h + gamma * L0h / h**2 - gamma * (grad_h_sigma**2).sum(1) / h**3
    b_hand = gamma * (-2 * x) / h[:, None] ** 2  # γ ∇hᵀG / h², G = I
    torch.testing.assert_close(a, a_hand, rtol=1e-12, atol=0)
    torch.testing.assert_close(b, b_hand, rtol=1e-12, atol=0)
    torch.testing.assert_close(tower.levels(x)[:, 0], h, rtol=0, atol=0)


# -- top rows against sympy -----------------------------------------------------------------------------


@ENGINES
def test_car_barrier_r2_matches_sympy(engine):
    car = Unicycle(sigma=0.2)
    gammas, ks = [0.8, 1.3], [2.0, 0.7]
    tower = BarrierTower(car, car_h, 2, gamma=gammas, alpha=ks, engine=engine)
    x = car_states(12)
    levels = tower.levels(x)
    a, b = tower.constraint(x)

    xs, f, G, S = sympy_car(0.2)
    h = (xs[0] - 3) ** 2 + (xs[1] - sp.Rational(5, 2)) ** 2 - sp.Rational(36, 100)
    lv, sa, sb = barrier_rows(h, xs, f, G, S, gammas, [lambda s, k=k: k * s for k in ks])
    ref_levels, ref_a, ref_b = evaluate_sympy(xs, lv, sa, sb, x)
    assert_rows_close(levels.detach(), ref_levels)
    assert_rows_close(a.detach(), ref_a)
    assert_rows_close(b.detach(), ref_b)
    assert np.abs(ref_b).max() > 1e-6  # the row has control authority: the comparison is not vacuous


@ENGINES
def test_car_lyapunov_r2_matches_sympy_with_cubic_beta_and_decay(engine):
    car = Unicycle(sigma=0.1)
    tower = LyapunovTower(
        car, car_V, 2, upsilon=[0.6], beta=[Cubic(1.5, 0.2)], d=8.0, decay=0.3, engine=engine
    )
    x = car_states(10)
    levels = tower.levels(x)
    c, e = tower.constraint(x)

    xs, f, G, S = sympy_car(0.1)
    V = ((xs[0] - 4) ** 2 + (xs[1] - 4) ** 2) / 2
    lv, sc, se = lyapunov_rows(
        V, xs, f, G, S, 8, [0.6], [lambda s: 1.5 * s + 0.2 * s**3], decay=sp.Rational(3, 10)
    )
    ref_levels, ref_c, ref_e = evaluate_sympy(xs, lv, sc, se, x)
    assert_rows_close(levels.detach(), ref_levels)
    assert_rows_close(c.detach(), ref_c)
    assert_rows_close(e.detach(), ref_e)


@ENGINES
def test_lyapunov_r1_is_margin_minus_generator(engine):
    car = Unicycle(sigma=0.1)
    tower = LyapunovTower(car, lambda x: 0.5 * x[:, 3] ** 2, 1, d=0.5, engine=engine)
    x = car_states(6)
    c, e = tower.constraint(x)
    v = x[:, 3]
    # V = v²/2: 𝓛_u V = v u_v + ½ σ² (the Σ row of v is [0, σ])
    torch.testing.assert_close(c, 0.5 - 0.5 * 0.1**2 * torch.ones_like(v), rtol=1e-13, atol=0)
    torch.testing.assert_close(e, torch.stack([torch.zeros_like(v), -v], dim=1), rtol=1e-13, atol=0)
    assert tower.levels(x).shape == (6, 0)


@ENGINES
@pytest.mark.parametrize("max_speed", [None, 2.0])
def test_backstepping_lyapunov_r1_matches_sympy(engine, max_speed):
    """V_0 = ½‖e‖² + ½k‖f_I − v_d(e)‖² on the car (f_I = v (sin θ, cos θ)), v_d = −λe, or speed-bounded
    −λe/√(1 + ‖λe‖²/s²): the r_l = 1 row against sympy, with the drift read from the tower's system
    (`StateFunction.bind`) and the Itô term of Σ = σG."""
    car = Unicycle(sigma=0.1)
    V0 = BacksteppingLyapunov(goal=[4.0, 4.0], dims=[0, 1], gain=0.7, weight=1.3, max_speed=max_speed)
    tower = LyapunovTower(car, V0, 1, d=0.02, decay=1.5, engine=engine)
    x = car_states(8)
    c, e = tower.constraint(x)

    xs, f, G, S = sympy_car(0.1)
    lam, k = sp.Rational(7, 10), sp.Rational(13, 10)
    ex, ey = xs[0] - 4, xs[1] - 4
    scale = 1 if max_speed is None else sp.sqrt(1 + lam**2 * (ex**2 + ey**2) / sp.Integer(2) ** 2)
    vx, vy = -lam * ex / scale, -lam * ey / scale
    V = (ex**2 + ey**2) / 2 + k / 2 * ((f[0] - vx) ** 2 + (f[1] - vy) ** 2)
    _, sc, se = lyapunov_rows(V, xs, f, G, S, sp.Rational(1, 50), [], [], decay=sp.Rational(3, 2))
    _, ref_c, ref_e = evaluate_sympy(xs, [], sc, se, x)
    assert_rows_close(c.detach(), ref_c)
    assert_rows_close(e.detach(), ref_e)
    if max_speed is not None:  # ‖v_d‖ < s everywhere, and v_d → −λe at the goal
        errors = torch.tensor([[1e-6, -2e-6], [3.0, 4.0], [300.0, -400.0]], dtype=D)
        v_d = V0.virtual_control(errors)
        assert (v_d.norm(dim=1) < max_speed).all()
        torch.testing.assert_close(v_d[0], -0.7 * errors[0], rtol=1e-10, atol=0)
    # V_0 = 0 exactly at rest at the goal, > 0 elsewhere (moving at the goal, or at rest off it)
    rest = torch.tensor([[4.0, 4.0, 0.3, 0.0], [4.0, 4.0, 0.3, 0.5], [3.9, 4.0, 0.3, 0.0]], dtype=D)
    values = V0(rest)
    assert values[0] == 0 and (values[1:] > 0).all()


def test_backstepping_lyapunov_needs_a_system_and_valid_gains():
    V0 = BacksteppingLyapunov(goal=[4.0, 4.0])
    with pytest.raises(RuntimeError, match="bind"):
        V0(torch.zeros(2, 4, dtype=D))
    for bad in (0.0, -1.0, float("inf"), float("nan"), True):
        with pytest.raises(ValueError, match="gain"):
            BacksteppingLyapunov(goal=[4.0, 4.0], gain=bad)
        with pytest.raises(ValueError, match="weight"):
            BacksteppingLyapunov(goal=[4.0, 4.0], weight=bad)
        with pytest.raises(ValueError, match="max_speed"):
            BacksteppingLyapunov(goal=[4.0, 4.0], max_speed=bad)
    with pytest.raises(ValueError, match="goal"):
        BacksteppingLyapunov(goal=[4.0, 4.0, 1.0], dims=[0, 1])


class _Cart(ControlAffineSDE):
    """A user's cart outside the package, in SI units: x = [position (m), velocity (m/s)], u = force (N),
    ẍ = F/m with m = 1650 kg, and σ dW on the velocity."""

    state_dim, control_dim, noise_dim = 2, 1, 1

    def __init__(self, *, m: float = 1650.0, sigma: float = 0.3):
        super().__init__()
        self.m, self.sigma = float(m), float(sigma)

    def f(self, x):
        return torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], dim=1)

    def G(self, x):
        return torch.stack([torch.zeros_like(x[:, :1]), torch.ones_like(x[:, :1]) / self.m], dim=1)

    def diffusion(self, x):
        return torch.stack([torch.zeros_like(x[:, :1]), torch.full_like(x[:, :1], self.sigma)], dim=1)


@ENGINES
def test_backstepping_lyapunov_on_a_users_cart_in_newtons_is_the_closed_form(engine):
    """e = p − g, V_0 = ½e² + ½k(v + λe)²: 𝓛_u V_0 = e v + k(v + λe)(F/m + λv) + ½kσ², so the r_l = 1 row is
    c = d − e v − k(v + λe)λv − ½kσ² − c_V V_0 and e_u = −k(v + λe)/m."""
    cart = _Cart()
    k, lam, d, decay = 2.0, 0.5, 0.3, 1.5
    V0 = BacksteppingLyapunov(goal=[100.0], dims=[0], gain=lam, weight=k)
    tower = LyapunovTower(cart, V0, 1, d=d, decay=decay, engine=engine)
    x = torch.tensor([[0.0, 13.9], [95.0, -2.0], [100.0, 0.0], [130.0, 4.0]], dtype=D)
    c, e_u = tower.constraint(x)
    err, v = x[:, 0] - 100.0, x[:, 1]
    s = v + lam * err
    V = 0.5 * err**2 + 0.5 * k * s**2
    expected = d - err * v - k * s * lam * v - 0.5 * k * 0.3**2 - decay * V
    torch.testing.assert_close(c, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(e_u, (-k * s / 1650.0)[:, None], rtol=1e-12, atol=0)


@ENGINES
def test_pendulum_barrier_r4_matches_sympy(engine):
    params = dict(J1=1.2, J2=0.6, Jm=0.1, k=100.0, xi=1.0, sigma=0.05)
    system = ElasticTwoLink(**params)
    gammas, ks = [1.0, 0.9, 1.1, 0.8], [3.0, 2.0, 1.5, 1.0]
    tower = BarrierTower(system, pendulum_h, 4, gamma=gammas, alpha=ks, engine=engine)
    x = torch.zeros(3, 8, dtype=D)
    x[:, 0] = torch.tensor([-1.5, -0.4, 0.9])
    x[:, 2] = x[:, 0] + torch.tensor([0.001, -0.002, 0.0005])
    x[:, 4:] = 0.01 * torch.randn(3, 4, dtype=D)
    levels = tower.levels(x)
    a, b = tower.constraint(x)

    xs, f, G, S = sympy_pendulum(**params)
    lv, sa, sb = barrier_rows(sp.pi**2 - xs[0] ** 2, xs, f, G, S, gammas, [lambda s, k=k: k * s for k in ks])
    ref_levels, ref_a, ref_b = evaluate_sympy(xs, lv, sa, sb, x)
    assert ref_levels.min() > 0
    assert_rows_close(levels.detach(), ref_levels)
    assert_rows_close(a.detach(), ref_a)
    assert_rows_close(b.detach(), ref_b)
    assert np.abs(ref_b[:, 0]).min() > 0


@ENGINES
def test_offspan_state_dependent_noise_r3_matches_sympy(engine):
    """Σ(x) depends on the state and its columns are not in span G: detaching Σ would break level 3."""
    system = OffSpanNoise3()
    gammas, alphas = [0.5, 0.7, 0.9], [2.0, Cubic(1.0, 0.3), 1.2]
    tower = BarrierTower(system, lambda x: 1 - x[:, 0] ** 2, 3, gamma=gammas, alpha=alphas, engine=engine)
    x = torch.stack([0.6 * (torch.rand(8) - 0.5), 0.2 * torch.randn(8), 0.2 * torch.randn(8)], 1).to(D)
    levels = tower.levels(x)
    a, b = tower.constraint(x)

    xs, f, G, S = sympy_offspan()
    lv, sa, sb = barrier_rows(
        1 - xs[0] ** 2, xs, f, G, S, gammas, [lambda s: 2 * s, lambda s: s + 0.3 * s**3, lambda s: 1.2 * s]
    )
    ref_levels, ref_a, ref_b = evaluate_sympy(xs, lv, sa, sb, x)
    assert_rows_close(levels.detach(), ref_levels)
    assert_rows_close(a.detach(), ref_a)
    assert_rows_close(b.detach(), ref_b)


@ENGINES
def test_detaching_sigma_would_be_detected(engine):
    """The sympy oracle is sensitive to the detach bug: a tower with Σ frozen at x gives a different row."""
    system = OffSpanNoise3()
    x = torch.tensor([[0.2, 0.1, -0.1]], dtype=D)

    class Frozen(OffSpanNoise3):
        def diffusion(self, z):
            return system.diffusion(x).expand(z.shape[0], 3, 2)  # Σ(x) constant in z: the detached version

    a_true, _ = BarrierTower(system, lambda z: 1 - z[:, 0] ** 2, 3, engine=engine).constraint(x)
    a_frozen, _ = BarrierTower(Frozen(), lambda z: 1 - z[:, 0] ** 2, 3, engine=engine).constraint(x)
    assert abs(float((a_true - a_frozen).detach())) > 1e-6 * abs(float(a_true.detach()))


@ENGINES
def test_chain_r3_matches_sympy_with_state_dependent_noise(engine):
    system = ChainOfIntegrators(3, sigma=0.1, rho=0.5)
    tower = BarrierTower(
        system, lambda x: 1 - x[:, 0] ** 2 - 0.1 * x[:, 0] ** 4, 3, gamma=0.5, alpha=2.0, engine=engine
    )
    x = torch.stack([0.4 * (torch.rand(6) - 0.5), 0.1 * torch.randn(6), 0.1 * torch.randn(6)], 1).to(D)
    a, b = tower.constraint(x)
    xs = sp.symbols("x0:3")
    f = sp.Matrix([xs[1], xs[2], 0])
    G = sp.Matrix([0, 0, 1])
    S = (sp.Rational(1, 10) + xs[0] ** 2 / 2) * G
    h = 1 - xs[0] ** 2 - xs[0] ** 4 / 10
    lv, sa, sb = barrier_rows(h, xs, f, G, S, [0.5] * 3, [lambda s: 2 * s] * 3)
    _, ref_a, ref_b = evaluate_sympy(xs, lv, sa, sb, x)
    assert_rows_close(a.detach(), ref_a)
    assert_rows_close(b.detach(), ref_b)


# -- gradients: gradcheck with respect to every parameter and x -------------------------------------------


def _gradcheck_tower(tower, x):
    names = [n for n, p in tower.named_parameters()]
    assert names, "the tower must have learnable parameters"
    params = [p.detach().clone().requires_grad_(True) for p in tower.parameters()]

    def rows(x, *params):
        a, b = functional_call(tower, dict(zip(names, params, strict=True)), (x,))
        return a, b

    x = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(rows, (x, *params), eps=1e-6, atol=1e-6, rtol=1e-5)
    return names


@ENGINES
def test_gradcheck_car_barrier_all_parameters_and_x(engine):
    tower = BarrierTower(
        Unicycle(sigma=0.2), car_h, 2, gamma=[0.8, 1.3], alpha=[Cubic(1.0, 0.1), 0.7], engine=engine
    )
    names = _gradcheck_tower(tower, car_states(2))
    assert set(names) == {"log_weights", "class_k.0.log_k", "class_k.0.log_c", "class_k.1.log_k"}


@ENGINES
def test_gradcheck_car_lyapunov_all_parameters_and_x(engine):
    tower = LyapunovTower(
        Unicycle(sigma=0.2), car_V, 2, upsilon=[0.5], beta=[Cubic(1.2, 0.3)], d=3.0, engine=engine
    )
    names = _gradcheck_tower(tower, car_states(2))
    assert set(names) == {"log_weights", "class_k.0.log_k", "class_k.0.log_c", "d"}


@ENGINES
def test_gradcheck_offspan_r3(engine):
    tower = BarrierTower(
        OffSpanNoise3(), lambda x: 1 - x[:, 0] ** 2, 3, gamma=[0.5, 0.7, 0.9], alpha=2.0, engine=engine
    )
    x = torch.tensor([[0.1, 0.05, -0.1], [-0.2, 0.0, 0.1]], dtype=D)
    _gradcheck_tower(tower, x)


def test_gradients_reach_h_module_parameters():
    class Obstacle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.radius = torch.nn.Parameter(torch.tensor(0.6, dtype=D))

        def forward(self, x):
            return (x[:, 0] - 3.0) ** 2 + (x[:, 1] - 2.5) ** 2 - self.radius**2

    tower = BarrierTower(Unicycle(), Obstacle(), 2, engine="reference")
    assert "function.radius" in dict(tower.named_parameters())
    a, _ = tower.constraint(car_states(3))
    a.sum().backward()
    assert tower.function.radius.grad is not None and tower.function.radius.grad != 0


def test_float32_option_and_default_float64():
    tower = BarrierTower(Unicycle(), car_h, 2)
    a, _ = tower.constraint(car_states(2).float())
    assert a.dtype == torch.float64
    tower32 = BarrierTower(Unicycle(), car_h, 2, dtype=torch.float32)
    assert tower32.constraint(car_states(2))[0].dtype == torch.float32


def test_linear_alpha_from_float_equals_module():
    x = car_states(4)
    a1, b1 = BarrierTower(Unicycle(), car_h, 2, alpha=[2.0, 3.0]).constraint(x)
    a2, b2 = BarrierTower(Unicycle(), car_h, 2, alpha=[Linear(2.0), Linear(3.0)]).constraint(x)
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(b1, b2, rtol=0, atol=0)


# -- the relative-degree check at construction, and which error is which ----------------------------------


@ENGINES
@pytest.mark.parametrize(
    ("kind", "declared", "found", "level"),
    [("barrier", 1, None, "psi_0"), ("barrier", 3, 2, "psi_1"), ("lyapunov", 3, 2, "chi_1")],
)
def test_a_wrong_relative_degree_is_an_error_at_construction(engine, kind, declared, found, level):
    """The car's position functions have relative degree 2. The tower is only built, never evaluated: the
    check runs on the documented probe states, so the error needs no data and names what it found."""
    from hdsc_torch.towers import RelativeDegreeError

    car = Unicycle(sigma=0.1)
    with pytest.raises(RelativeDegreeError) as caught:
        if kind == "barrier":
            BarrierTower(car, car_h, declared, engine=engine)
        else:
            LyapunovTower(car, car_V, declared, d=1.0, engine=engine)
    err = caught.value
    assert isinstance(err, ValueError)
    assert (err.kind, err.declared, err.found, err.level) == (kind, declared, found, level)
    message = str(err)
    assert message.startswith(f"relative degree: {kind} tower of ")
    assert f"relative_degree={declared} contradicts the system" in message
    if found is None:
        assert "the top row must depend on u, got b ≡ 0" in message and "at all 32 probe states" in message
    else:
        assert f"the relative degree found is {found}, not {declared}" in message


def test_the_probe_needs_no_data_and_a_state_without_authority_is_no_relative_degree_error():
    """h = 1 − x₀² on ẋ₀ = u has relative degree 1, but b = −2x₀ γ/h² vanishes at x₀ = 0. The probe states
    confirm the authority at construction, so evaluating at x₀ = 0 alone is no error (it used to be, by the
    first-call check: "b ≡ 0 at all 1 states")."""
    from hdsc_torch.towers import probe_states

    system = ChainOfIntegrators(1, sigma=0.1)
    h = lambda x: 1 - x[:, 0] ** 2  # noqa: E731
    tower = BarrierTower(system, h, 1, engine="reference")
    ev = tower.evaluate(torch.zeros(1, 1, dtype=D))
    assert float(ev.b.detach().abs().max()) == 0.0
    probe = probe_states(system)
    assert probe.shape == (32, 1) and torch.equal(probe, probe_states(system))  # the same in every call
    # a probe of the caller's choice at x₀ = 0 alone shows no authority: that is an error at construction,
    # and the message says the states may be the cause
    from hdsc_torch.towers import RelativeDegreeError

    with pytest.raises(
        RelativeDegreeError, match=r"b ≡ 0 \(∇psi_0·G = 0 at all 1 probe states\).*no control"
    ):
        BarrierTower(system, h, 1, engine="reference", probe=[[0.0]])


def test_a_chosen_probe_travels_with_the_config():
    from hdsc_torch.functions import Ball
    from hdsc_torch.towers import build_tower

    system = ChainOfIntegrators(2, sigma=0.1)
    tower = BarrierTower(
        system, Ball([0.0], 1.0, dims=[0], safe="inside"), 2, probe=[[0.3, 0.1], [0.5, -0.2]]
    )
    config = tower.config()
    assert config["probe"] == [[0.3, 0.1], [0.5, -0.2]]
    rebuilt = build_tower(config, system)
    assert torch.equal(rebuilt._probe, tower._probe)
    assert "probe" not in BarrierTower(system, Ball([0.0], 1.0, dims=[0], safe="inside"), 2).config()
    with pytest.raises(ValueError, match=r"probe must have shape \(B, 2\)"):
        BarrierTower(system, Ball([0.0], 1.0, dims=[0], safe="inside"), 2, probe=[[0.3, 0.1, 0.0]])


def test_a_state_outside_the_domain_is_a_domain_error():
    from hdsc_torch.towers import DomainError

    tower = BarrierTower(Unicycle(sigma=0.1), car_h, 2, engine="reference")
    x = torch.tensor([[0.0, 0.0, 0.0, 1.0], [3.0, 2.5, 0.0, 1.0]], dtype=D)  # the second: inside the obstacle
    with pytest.raises(DomainError) as caught:
        tower.evaluate(x)
    err = caught.value
    assert isinstance(err, ValueError) and not str(err).startswith("relative degree")
    assert (err.kind, err.level, err.sample, err.count) == ("barrier", "psi_0", 1, 1)
    assert err.value == pytest.approx(-0.36)
    assert str(err).startswith("domain: barrier tower of h (car_h): x must lie in the tower's domain")
