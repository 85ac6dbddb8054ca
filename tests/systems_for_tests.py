"""User-style systems for the tests, declared exactly as a user would (a few lines of plain torch)."""

import math

import torch

from hdsc_torch.systems import ControlAffineSDE


class OffSpanNoise3(ControlAffineSDE):
    """Relative degree 3 for h(x0), with a state-dependent Σ whose columns are NOT in the span of G = e3.

    f = [x1, x2 + 0.2 sin x0, −x1],  G = e3,  Σ(x) = [[0.1 cos x1, 0], [0.05 x0, 0.1], [0, 0.2]].
    """

    state_dim, control_dim, noise_dim = 3, 1, 2

    def f(self, x):
        return torch.stack([x[:, 1], x[:, 2] + 0.2 * torch.sin(x[:, 0]), -x[:, 1]], dim=1)

    def G(self, x):
        G = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype, device=x.device)
        G[:, 2, 0] = 1.0
        return G

    def sigma(self, x):
        zero = torch.zeros_like(x[:, 0])
        rows = [
            torch.stack([0.1 * torch.cos(x[:, 1]), zero], dim=1),
            torch.stack([0.05 * x[:, 0], zero + 0.1], dim=1),
            torch.stack([zero, zero + 0.2], dim=1),
        ]
        return torch.stack(rows, dim=1)


class NoisySingleIntegrator2(ControlAffineSDE):
    """dx = (f(x) + u) dt + Σ(x) dW in R², f = [−x1, sin x0], Σ = [[0.2 + 0.1 x1, 0.05], [0.1 x0, 0.3]]."""

    state_dim, control_dim, noise_dim = 2, 2, 2

    def f(self, x):
        return torch.stack([-x[:, 1], torch.sin(x[:, 0])], dim=1)

    def G(self, x):
        return torch.eye(2, dtype=x.dtype, device=x.device).expand(x.shape[0], 2, 2)

    def sigma(self, x):
        row0 = torch.stack([0.2 + 0.1 * x[:, 1], torch.full_like(x[:, 0], 0.05)], dim=1)
        row1 = torch.stack([0.1 * x[:, 0], torch.full_like(x[:, 0], 0.3)], dim=1)
        return torch.stack([row0, row1], dim=1)


def car_h(x):
    """The paper's obstacle: centre (3, 2.5), radius 0.6."""
    return (x[:, 0] - 3.0) ** 2 + (x[:, 1] - 2.5) ** 2 - 0.6**2


def car_V(x):
    """V_0 = ½ ‖(x, y) − (4, 4)‖²."""
    return 0.5 * ((x[:, 0] - 4.0) ** 2 + (x[:, 1] - 4.0) ** 2)


def pendulum_h(x):
    """h = π² − θ₁²."""
    return math.pi**2 - x[:, 0] ** 2
