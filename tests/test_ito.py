"""The Itô generator against finite differences and against Monte Carlo."""

import pytest
import torch
from systems_for_tests import NoisySingleIntegrator2, OffSpanNoise3

from hdsc_torch import infinitesimal_generator

D = torch.float64


def phi(x):
    """A non-linear test function of three states."""
    return torch.sin(x[:, 0]) * x[:, 1] ** 2 + torch.exp(0.3 * x[:, 2]) + x[:, 0] * x[:, 2]


def generator_by_finite_differences(fn, system, x, u, eps=1e-4):
    """∇φ·(f + G u) + ½ tr(∇²φ ΣΣᵀ) with central differences for ∇φ and ∇²φ (O(eps²) accurate)."""
    n = x.shape[1]
    E = torch.eye(n, dtype=D) * eps
    grad = torch.stack([(fn(x + E[i]) - fn(x - E[i])) / (2 * eps) for i in range(n)], dim=1)
    hess = torch.empty(x.shape[0], n, n, dtype=D)
    for i in range(n):
        for j in range(n):
            hess[:, i, j] = (
                fn(x + E[i] + E[j]) - fn(x + E[i] - E[j]) - fn(x - E[i] + E[j]) + fn(x - E[i] - E[j])
            ) / (4 * eps**2)
    f, G, S = system.f(x), system.G(x), system.diffusion(x)
    drift = (grad * (f + torch.einsum("bnm,bm->bn", G, u))).sum(1)
    return drift + 0.5 * torch.einsum("bij,bjk,bik->b", hess, S, S)


def test_generator_matches_finite_differences_state_dependent_sigma():
    system = OffSpanNoise3()
    x = torch.randn(16, 3, dtype=D) * 0.7
    u = torch.randn(16, 1, dtype=D)
    ours = infinitesimal_generator(phi, system, x, u)
    fd = generator_by_finite_differences(phi, system, x, u)
    torch.testing.assert_close(ours, fd, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(
        infinitesimal_generator(phi, system, x), generator_by_finite_differences(phi, system, x, 0 * u)
    )


def without_noise(system_cls):
    """The same system with Σ = 0: its generator is the first-order part only."""
    return type(
        f"{system_cls.__name__}NoNoise",
        (system_cls,),
        {"diffusion": lambda s, z: 0 * system_cls.diffusion(s, z)},
    )()


def test_generator_second_order_term_is_needed():
    """The Hessian term is not negligible here, so the comparisons above test it."""
    x = torch.randn(8, 3, dtype=D)
    first_order = infinitesimal_generator(phi, without_noise(OffSpanNoise3), x)
    assert (infinitesimal_generator(phi, OffSpanNoise3(), x) - first_order).abs().max() > 1e-3


@pytest.mark.parametrize("system_cls", [OffSpanNoise3, NoisySingleIntegrator2])
def test_generator_matches_monte_carlo(system_cls):
    """(E[φ(X_dt)] − φ(x)) / dt → 𝓛_u φ(x), with one Euler–Maruyama step and antithetic pairs.

    With X_± = x + (f + G u) dt ± Σ √dt ξ, the pair mean (φ(X_+) + φ(X_−))/2 − φ(x) has mean 𝓛_u φ dt + O(dt²)
    and a standard deviation O(dt), so the estimate's standard error is O(1/√N) and the bias O(dt) = 1e−5.
    """
    torch.manual_seed(1)
    system = system_cls()
    n, m, w = system.state_dim, system.control_dim, system.noise_dim
    fn = phi if n == 3 else (lambda x: torch.sin(x[:, 0]) * x[:, 1] ** 2 + torch.exp(0.5 * x[:, 1]))
    x = torch.full((1, n), 0.4, dtype=D)
    x[0, 0] = -0.3
    u = torch.full((1, m), 0.5, dtype=D)
    exact = float(infinitesimal_generator(fn, system, x, u).detach())

    dt, N = 1e-5, 400_000
    f, G, S = system.f(x), system.G(x), system.diffusion(x)
    mean_step = x + (f + torch.einsum("bnm,bm->bn", G, u)) * dt
    xi = torch.randn(N, w, dtype=D)
    noise = torch.einsum("nw,bw->bn", S[0], xi) * dt**0.5
    samples = ((fn(mean_step + noise) + fn(mean_step - noise)) / 2 - fn(x)) / dt
    estimate = float(samples.mean())
    stderr = float(samples.std() / N**0.5)
    assert stderr < 0.01 * abs(exact)  # the interval is tight enough to mean something
    assert abs(estimate - exact) < 4 * stderr, (estimate, exact, stderr)
    # and a generator with the Itô term doubled (the ½ dropped) falls outside the interval
    ito_term = float(
        (
            infinitesimal_generator(fn, system, x, u)
            - infinitesimal_generator(fn, without_noise(system_cls), x, u)
        ).detach()
    )
    assert abs(estimate - (exact + ito_term)) > 4 * stderr


def test_generator_checks_u_shape():
    with pytest.raises(ValueError, match=r"u must have shape \(2, 1\)"):
        infinitesimal_generator(phi, OffSpanNoise3(), torch.zeros(2, 3, dtype=D), torch.zeros(2, 2, dtype=D))
