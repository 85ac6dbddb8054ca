"""The task a closed loop must achieve: reach a goal region (`docs/theory.md` §8).

A safe controller that never reaches its goal has failed its task, so every safety figure of this
package comes with the task figures of a `Goal`:

    distance(x) = ‖x_I − g‖                     (I = `dims`, g = `target`)
    reached(x)  = distance(x) ≤ tolerance  and  ‖x_R‖ ≤ rate_tolerance   (R = `rate_dims`, if any)

A trajectory has reached the goal when `reached` holds at some period end; its time to goal is the first
such time. For the car, I = (x, y) and the tolerance is 0.3 m; for the pendulum, I = (θ₁, θ₂) with the
target (π/2, 0) and R = (θ̇₁, θ̇₂), so that "reached" means swung up *and* nearly at rest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from hdsc_torch._config import check_keys


@dataclass(frozen=True)
class Goal:
    """A goal region in a subset of the state's coordinates.

    Attributes:
        target: the goal g, one value per index in `dims`.
        dims: the state indices I whose distance to g counts.
        tolerance: the radius (> 0) of the goal region in those coordinates.
        rate_dims: state indices R that must also be small (rates at rest), or empty.
        rate_tolerance: the bound on ‖x_R‖ (> 0), required when `rate_dims` is given.
    """

    target: tuple[float, ...]
    dims: tuple[int, ...]
    tolerance: float
    rate_dims: tuple[int, ...] = ()
    rate_tolerance: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        object.__setattr__(self, "dims", tuple(int(d) for d in self.dims))
        object.__setattr__(self, "rate_dims", tuple(int(d) for d in self.rate_dims))
        if len(self.target) != len(self.dims) or not self.dims:
            raise ValueError(
                f"target must have one entry per index in dims, got {len(self.target)} for dims {self.dims}"
            )
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"tolerance must be a finite float > 0, got {self.tolerance!r}")
        if self.rate_dims and not (
            self.rate_tolerance is not None and math.isfinite(self.rate_tolerance) and self.rate_tolerance > 0
        ):
            raise ValueError(
                f"rate_tolerance must be a finite float > 0 with rate_dims, got {self.rate_tolerance!r}"
            )

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Goal:
        """From the `task:` section of a config: `{target, dims, tolerance, [rate_dims, rate_tolerance]}`."""
        check_keys(
            "task",
            config,
            {"target", "dims", "tolerance", "rate_dims", "rate_tolerance"},
            required=("target", "dims", "tolerance"),
        )
        return cls(
            target=tuple(config["target"]),
            dims=tuple(config["dims"]),
            tolerance=float(config["tolerance"]),
            rate_dims=tuple(config.get("rate_dims") or ()),
            rate_tolerance=None if config.get("rate_tolerance") is None else float(config["rate_tolerance"]),
        )

    def check(self, state_dim: int) -> None:
        """Raise ValueError if an index lies outside a state of dimension `state_dim`."""
        for name, dims in (("dims", self.dims), ("rate_dims", self.rate_dims)):
            bad = [d for d in dims if not 0 <= d < state_dim]
            if bad:
                raise ValueError(f"task {name} must be state indices in 0 … {state_dim - 1}, got {bad}")

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """‖x_I − g‖ for states of any leading shape (…, n) → (…)."""
        g = torch.tensor(self.target, dtype=x.dtype, device=x.device)
        return torch.linalg.vector_norm(x[..., list(self.dims)] - g, dim=-1)

    def reached(self, x: torch.Tensor) -> torch.Tensor:
        """Whether states (…, n) lie in the goal region (…) (bool)."""
        ok = self.distance(x) <= self.tolerance
        if self.rate_dims:
            assert self.rate_tolerance is not None
            ok = ok & (torch.linalg.vector_norm(x[..., list(self.rate_dims)], dim=-1) <= self.rate_tolerance)
        return ok


def goal_distance_labels(goal: Goal, names: Sequence[str]) -> str:
    """A short human description, e.g. `‖(x, y) − (4, 4)‖ ≤ 0.3`."""
    coords = ", ".join(names[d] for d in goal.dims)
    target = ", ".join(f"{v:g}" for v in goal.target)
    text = f"‖({coords}) − ({target})‖ ≤ {goal.tolerance:g}"
    if goal.rate_dims:
        rates = ", ".join(names[d] for d in goal.rate_dims)
        text += f" and ‖({rates})‖ ≤ {goal.rate_tolerance:g}"
    return text
