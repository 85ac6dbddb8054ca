"""The zero-order-hold integrators against exact solutions: the linear elastic pendulum's mean and covariance
(closed form), its deterministic trajectory over 60 s, and strong convergence orders on non-linear SDEs."""

import math

import pytest
import torch
from systems_for_tests import NoisySingleIntegrator2

from hdsc_torch.integrators import Integrator
from hdsc_torch.sim import simulate
from hdsc_torch.systems import ControlAffineSDE, ElasticTwoLink

D = torch.float64
DT = 0.01  # the control period of configs/elastic_pendulum.yaml
X0 = [-math.pi / 2 + 0.05, 0.1, -math.pi / 2, 0.02, 0.1, -0.2, 0.3, 0.5]  # perturbed, moving


def pendulum_matrices(p: ElasticTwoLink) -> tuple[torch.Tensor, torch.Tensor]:
    """A (f(x) = A x, checked) and Σ (constant) of the linear pendulum."""
    x = torch.randn(5, 8, dtype=D)
    A = torch.autograd.functional.jacobian(lambda z: p.f(z[None])[0], torch.zeros(8, dtype=D))
    torch.testing.assert_close(p.f(x), x @ A.T, rtol=1e-13, atol=1e-12)  # linear, no offset
    S = p.diffusion(x)
    assert bool((S[0] == S).all())  # additive noise
    return A, S[0]


def exact_moments(A: torch.Tensor, S: torch.Tensor, x0: torch.Tensor, t: float, piece: float = 0.05):
    """m(t) = e^{At} x0 and P(t) = ∫_0^t e^{As} SSᵀ e^{Aᵀs} ds, exactly: Van Loan's block exponential over one
    short piece (well conditioned), then P ← Φ P Φᵀ + P_piece with Φ = e^{A·piece}, which is the same integral
    split at the piece boundaries."""
    n = A.shape[0]
    M = torch.zeros(2 * n, 2 * n, dtype=D)
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, S @ S.T, A.T
    F = torch.linalg.matrix_exp(M * piece)
    P_piece = F[n:, n:].T @ F[:n, n:]
    Phi = torch.linalg.matrix_exp(A * piece)
    P = torch.zeros(n, n, dtype=D)
    for _ in range(round(t / piece)):
        P = Phi @ P @ Phi.T + P_piece
    return torch.linalg.matrix_exp(A * t) @ x0, 0.5 * (P + P.T)


def test_default_integrator_of_the_pendulum_substeps_the_period():
    integ = Integrator.for_system(ElasticTwoLink(), DT)
    assert (integ.method, integ.substeps) == ("rk4", 4)
    assert Integrator.for_system(ElasticTwoLink(), 0.001).substeps == 1
    assert Integrator.for_system(ElasticTwoLink(), DT, "euler", 10) == Integrator("euler", 10)


def test_pendulum_mean_and_covariance_match_the_closed_form():
    """u = 0, σ = 0.05, 2,000 paths at the config's Δt: mean and covariance at t = 1, 10, 60 s within 5
    standard errors of the exact moments, entry by entry."""
    p = ElasticTwoLink()
    A, S = pendulum_matrices(p)
    x0 = torch.tensor(X0, dtype=D)
    N = 2000
    roll = simulate(
        p,
        lambda x: torch.zeros(x.shape[0], 2, dtype=D),
        x0.expand(N, 8).clone(),
        60.0,
        DT,
        generator=torch.Generator().manual_seed(11),
        progress=False,
    )
    assert roll.integrator == Integrator("rk4", 4)
    for t in (1.0, 10.0, 60.0):
        m, P = exact_moments(A, S, x0, t)
        x = roll.x[round(t / DT)]
        m_hat = x.mean(0)
        xc = x - m_hat
        P_hat = xc.T @ xc / (N - 1)
        var = torch.diagonal(P)
        assert bool(((m_hat - m).abs() <= 5 * (var / N).sqrt() + 1e-12).all()), (t, m_hat - m)
        se = ((var[:, None] * var[None, :] + P**2) / N).sqrt()
        assert bool(((P_hat - P).abs() <= 5 * se + 1e-15).all()), (t, ((P_hat - P).abs() / se).max())
        # the test can fail: a variance off by 30 % would lie outside the interval at N = 2000
        assert bool((0.3 * var > 5 * torch.diagonal(se)).all())


def test_deterministic_pendulum_stays_on_the_exact_solution_for_60_s():
    p = ElasticTwoLink(sigma=0.0)
    A, _ = pendulum_matrices(p)
    x0 = torch.tensor([X0], dtype=D)
    integ = Integrator.for_system(p, DT)
    dW = torch.zeros(1, integ.substeps, 2, dtype=D)
    x, worst = x0, 0.0
    euler, euler_worst = x0, 0.0
    e_dW = torch.zeros(1, 1, 2, dtype=D)
    for k in range(1, 6001):
        x = integ.step(p, x, torch.zeros(1, 2, dtype=D), DT, dW)
        euler = Integrator("euler", 1).step(p, euler, torch.zeros(1, 2, dtype=D), DT, e_dW)
        if k % 100 == 0:
            exact = torch.linalg.matrix_exp(A * k * DT) @ x0[0]
            worst = max(worst, float((x[0] - exact).norm() / exact.norm()))
            euler_worst = max(euler_worst, float((euler[0] - exact).norm() / exact.norm()))
    assert worst < 1e-3, worst
    assert euler_worst > 1.0  # explicit Euler at the same Δt diverges: the reason for the scheme


class Pendulum1(ControlAffineSDE):
    """A damped non-linear pendulum, dθ = ω dt, dω = (−sin θ − 0.3 ω + u) dt + noise, with `noise`:

    * `"additive"`: 0.4 dW₁ + 0.1 dW₂ in dω;
    * `"levy"`: 0.6 dW₁ in dθ and 0.6 θ dW₂ in dω — two columns whose Lie bracket is (0, 0.36) ≠ 0, so that
      the Lévy area, which no scheme here samples, caps the strong order at ½.
    """

    state_dim, control_dim, noise_dim = 2, 1, 2

    def __init__(self, *, noise: str = "levy", sigma: float = 1.0):
        super().__init__()
        self.noise, self.sigma = noise, sigma

    def f(self, x):
        return torch.stack([x[:, 1], -torch.sin(x[:, 0]) - 0.3 * x[:, 1]], dim=1)

    def G(self, x):
        return torch.stack([torch.zeros_like(x[:, 0]), torch.ones_like(x[:, 0])], dim=1)[:, :, None]

    def diffusion(self, x):
        zero = torch.zeros_like(x[:, 0])
        if self.noise == "additive":
            rows = [torch.stack([zero, zero], 1), torch.stack([zero + 0.4, zero + 0.1], 1)]
        else:
            rows = [torch.stack([zero + 0.6, zero], 1), torch.stack([zero, 0.6 * x[:, 0]], 1)]
        return self.sigma * torch.stack(rows, dim=1)


def strong_order(system, method, x0, T=1.0, paths=400, levels=(2, 3, 4, 5, 6), fine=11, seed=0):
    """The slope of log E|X_h(T) − X_ref(T)| against log h, the reference 2^fine RK4 steps on the same
    Brownian path (the coarse increments are sums of the fine ones)."""
    g = torch.Generator().manual_seed(seed)
    M = 2**fine
    dW = torch.randn(paths, M, system.noise_dim, generator=g, dtype=D) * math.sqrt(T / M)
    x = x0.expand(paths, -1).clone()
    u = torch.full((paths, system.control_dim), 0.2, dtype=D)
    ref = Integrator("rk4", M).step(system, x, u, T, dW)
    hs, errors = [], []
    for level in levels:
        k = 2**level
        coarse = dW.reshape(paths, k, M // k, system.noise_dim).sum(dim=2)
        xk = Integrator(method, k).step(system, x, u, T, coarse)
        hs.append(T / k)
        errors.append(float((xk - ref).norm(dim=1).mean()))
    lh, le = torch.tensor(hs).log(), torch.tensor(errors).log()
    return float(((lh - lh.mean()) * (le - le.mean())).sum() / ((lh - lh.mean()) ** 2).sum()), errors


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_strong_order_one_half_with_multiplicative_noncommuting_noise(method):
    x0 = torch.tensor([[1.0, 0.5]], dtype=D)
    order, errors = strong_order(Pendulum1(noise="levy"), method, x0, levels=(4, 5, 6, 7, 8), fine=12)
    assert 0.4 < order < 0.65, (order, errors)  # measured 0.55 (euler), 0.53 (rk4)


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_strong_order_one_with_additive_noise(method):
    order, errors = strong_order(Pendulum1(noise="additive"), method, torch.tensor([[1.0, 0.5]], dtype=D))
    assert 0.85 < order < 1.2, (order, errors)  # measured 1.02 (euler), 1.00 (rk4)


def test_deterministic_orders_one_and_four():
    x0 = torch.tensor([[1.0, 0.5]], dtype=D)
    euler, _ = strong_order(Pendulum1(sigma=0.0), "euler", x0, paths=1, levels=(3, 4, 5, 6))
    rk4, _ = strong_order(Pendulum1(sigma=0.0), "rk4", x0, paths=1, levels=(2, 3, 4, 5))
    assert 0.9 < euler < 1.15 and 3.7 < rk4 < 4.3, (euler, rk4)  # measured 1.01 and 4.01


def test_step_is_differentiable_and_reproducible():
    system = NoisySingleIntegrator2()
    integ = Integrator("rk4", 3)
    noise = [integ.noise(4, system, 0.1, torch.Generator().manual_seed(5)) for _ in range(2)]
    assert torch.equal(noise[0], noise[1]) and noise[0].shape == (4, 3, 2)
    x = torch.randn(4, 2, dtype=D, requires_grad=True)
    u = torch.randn(4, 2, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, u: integ.step(system, x, u, 0.1, noise[0]), (x, u))
    with pytest.raises(ValueError, match=r"dW must have shape \(4, 3, 2\)"):
        integ.step(system, x, u, 0.1, noise[0][:, :2])
    with pytest.raises(ValueError, match="substeps must be an int >= 1, got 0"):
        Integrator("rk4", 0)
    with pytest.raises(ValueError, match="method must be 'euler' or 'rk4', got 'heun'"):
        Integrator("heun")
