"""The built-in systems: shapes, equations, constants as attributes, plain-data configuration."""

import math

import pytest
import torch
from systems_for_tests import OffSpanNoise3

from hdsc_torch.systems import ChainOfIntegrators, ElasticTwoLink, Unicycle, build_system

D = torch.float64


@pytest.mark.parametrize(
    ("system", "dims"),
    [
        (Unicycle(), (4, 2, 2)),
        (ElasticTwoLink(), (8, 2, 2)),
        (ChainOfIntegrators(5), (5, 1, 1)),
        (OffSpanNoise3(), (3, 1, 2)),
    ],
)
def test_shapes_and_dtype(system, dims):
    n, m, w = dims
    assert (system.state_dim, system.control_dim, system.noise_dim) == dims
    assert len(system.state_names) == n and len(system.control_names) == m
    x = torch.randn(7, n, dtype=D)
    f, G, S = system.dynamics(x)
    assert f.shape == (7, n) and G.shape == (7, n, m) and S.shape == (7, n, w)
    assert f.dtype == G.dtype == S.dtype == D


def test_unicycle_equations():
    car = Unicycle(sigma=0.3)
    x = torch.tensor([[1.0, 2.0, 0.5, 2.0]], dtype=D)
    f, G, S = car.dynamics(x)
    torch.testing.assert_close(f[0], torch.tensor([2 * math.sin(0.5), 2 * math.cos(0.5), 0, 0], dtype=D))
    torch.testing.assert_close(G[0], torch.tensor([[0, 0], [0, 0], [2.0, 0], [0, 1.0]], dtype=D))
    torch.testing.assert_close(S, 0.3 * G)
    assert car.sigma == 0.3


def test_elastic_two_link_equations():
    p = ElasticTwoLink(J1=2.0, J2=0.5, Jm=0.1, k=10.0, xi=0.5, sigma=0.05)
    x = torch.tensor([[0.1, 0.2, 0.3, -0.1, 1.0, 2.0, 3.0, 4.0]], dtype=D)
    f, G, S = p.dynamics(x)
    expected = [1.0, 2.0, 3.0, 4.0, (-10 * (0.1 - 0.3) - 0.5) / 2.0, (-10 * (0.2 + 0.1) - 1.0) / 0.5]
    expected += [10 * (0.1 - 0.3) / 0.1, 10 * (0.2 + 0.1) / 0.1]
    torch.testing.assert_close(f[0], torch.tensor(expected, dtype=D))
    assert G[0, 6, 0] == 10.0 and G[0, 7, 1] == 10.0 and G.abs().sum() == 20.0
    torch.testing.assert_close(S, 0.05 * G)
    assert (p.J1, p.J2, p.Jm, p.k, p.xi, p.sigma) == (2.0, 0.5, 0.1, 10.0, 0.5, 0.05)
    d = ElasticTwoLink()
    assert d.J1 > d.J2 and (d.Jm, d.k, d.xi, d.sigma) == (0.1, 100.0, 1.0, 0.05)


def test_chain_equations_and_state_dependent_noise():
    c = ChainOfIntegrators(3, sigma=0.1, rho=2.0)
    x = torch.tensor([[0.5, 1.0, 2.0]], dtype=D)
    f, G, S = c.dynamics(x)
    torch.testing.assert_close(f[0], torch.tensor([1.0, 2.0, 0.0], dtype=D))
    torch.testing.assert_close(G[0, :, 0], torch.tensor([0.0, 0.0, 1.0], dtype=D))
    torch.testing.assert_close(S[0, :, 0], torch.tensor([0.0, 0.0, 0.1 + 2.0 * 0.25], dtype=D))


@pytest.mark.parametrize(
    "system",
    [Unicycle(sigma=0.2, u_lo=(-1, -2), u_hi=(1, 2)), ElasticTwoLink(J1=3.0), ChainOfIntegrators(4, rho=0.1)],
)
def test_config_round_trip(system):
    config = system.config()
    rebuilt = build_system(config)
    assert type(rebuilt) is type(system) and rebuilt.config() == config
    x = torch.randn(3, system.state_dim, dtype=D)
    for a, b in zip(system.dynamics(x), rebuilt.dynamics(x), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_unknown_system_class():
    pattern = r"system class 'Nope' is not defined; the defined ones are \[.*'Unicycle'.*\]"
    with pytest.raises(ValueError, match=pattern):
        build_system({"class": "Nope", "kwargs": {}})
    with pytest.raises(ValueError, match=r"system class Unicycle kwargs has unknown key 'sigmaa'"):
        build_system({"class": "Unicycle", "kwargs": {"sigmaa": 0.1}})
    with pytest.raises(ValueError, match=r"system class has unknown key 'kwarg'"):
        build_system({"class": "Unicycle", "kwarg": {}})


def test_systems_run_on_other_dtype_and_keep_it():
    x = torch.randn(2, 4, dtype=torch.float32)
    assert all(t.dtype == torch.float32 for t in Unicycle().dynamics(x))
