"""Where u_ref comes from: nominal controllers, a safety layer filtering one, and the policy network.

A nominal controller is what a user would otherwise run: it drives the task and knows nothing of safety.
Filtered by a `SafetyLayer` (`SafetyFilter`), its control is changed only where a barrier row requires it.

| controller  | system     | what it does                                                            |
|-------------|------------|-------------------------------------------------------------------------|
| `GoToGoal`  | `Unicycle` | turns toward a goal point and drives at up to `v_max`, slowing near it   |

`Policy` is the network π_θ(x) of mode (b), whose output lies in the box (`hdsc_torch.training`).

Controllers register by qualified name; a config names a built-in one by its bare name, `{class: GoToGoal,
kwargs: {...}}`, and a user's by its import path (`hdsc_torch._config.Registry`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from hdsc_torch._config import Described, Registry
from hdsc_torch.layer import SafetyLayer, SafetyResult

_CONTROLLERS = Registry("nominal controller")


class NominalController(Described, nn.Module):
    """A state feedback u = π(x): (B, n) → (B, m), described by plain data (`config`)."""

    _registry = _CONTROLLERS


def build_controller(config: dict[str, Any]) -> NominalController:
    """Rebuild a nominal controller from its `config`."""
    return _CONTROLLERS.build(config)


class GoToGoal(NominalController):
    """Goal seeking for the `Unicycle` [x, y, θ, v] (θ from the +y axis), controls [u_θ, u_v]:

        β = atan2(g_x − x, g_y − y),   e = wrap(β − θ) ∈ (−π, π],
        u_θ = k_θ e,                   u_v = k_v (v* − v),   v* = v_max · min(1, ‖g − p‖ / r_slow).

    Args:
        goal: the goal point (g_x, g_y).
        v_max: the cruise speed (m/s).
        k_heading: k_θ, the heading gain (θ̇ = v u_θ).
        k_speed: k_v, the speed gain (1/s).
        slow_radius: r_slow, the distance (m) inside which the speed target falls linearly to 0.
    """

    def __init__(
        self,
        goal: Sequence[float] = (4.0, 4.0),
        v_max: float = 1.5,
        k_heading: float = 4.0,
        k_speed: float = 2.0,
        slow_radius: float = 1.0,
    ):
        super().__init__()
        self.goal = [float(g) for g in goal]
        if len(self.goal) != 2:
            raise ValueError(f"goal must be a point (g_x, g_y), got {list(goal)}")
        for name, value in (
            ("v_max", v_max),
            ("k_heading", k_heading),
            ("k_speed", k_speed),
            ("slow_radius", slow_radius),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite float > 0, got {value!r}")
        self.v_max, self.k_heading, self.k_speed, self.slow_radius = (
            float(v) for v in (v_max, k_heading, k_speed, slow_radius)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx, dy = self.goal[0] - x[:, 0], self.goal[1] - x[:, 1]
        error = torch.remainder(torch.atan2(dx, dy) - x[:, 2] + math.pi, 2 * math.pi) - math.pi
        speed = self.v_max * (torch.sqrt(dx**2 + dy**2) / self.slow_radius).clamp(max=1.0)
        return torch.stack([self.k_heading * error, self.k_speed * (speed - x[:, 3])], dim=1)


class SafetyFilter(nn.Module):
    """A nominal controller filtered by a safety layer: u = layer(x, u_ref = nominal(x))."""

    def __init__(self, layer: SafetyLayer, nominal: nn.Module | None = None):
        super().__init__()
        self.layer = layer
        self.nominal = nominal

    def solve(self, x: torch.Tensor) -> SafetyResult:
        """The layer's full answer (control and per-sample flags)."""
        u_ref = None if self.nominal is None else self.nominal(x)
        return self.layer.solve(x, u_ref)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.solve(x).u


class Policy(nn.Module):
    """π_θ(x) = c + r ⊙ tanh(MLP(x)), with c, r the centre and half-width of the control box (an unbounded
    component gets c = 0, r = 1): a reference control that always lies in the box."""

    def __init__(
        self, state_dim: int, u_lo: torch.Tensor, u_hi: torch.Tensor, hidden: Sequence[int] = (64, 64)
    ):
        super().__init__()
        sizes = [state_dim, *[int(h) for h in hidden], u_lo.shape[0]]
        layers: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1], dtype=torch.float64))
            if i < len(sizes) - 2:
                layers.append(nn.Tanh())
        self.net = nn.Sequential(*layers)
        finite = torch.isfinite(u_lo) & torch.isfinite(u_hi)
        self.register_buffer("centre", torch.where(finite, (u_lo + u_hi) / 2, 0.0))
        self.register_buffer("radius", torch.where(finite, (u_hi - u_lo) / 2, 1.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.centre + self.radius * torch.tanh(self.net(x.to(torch.float64)))
