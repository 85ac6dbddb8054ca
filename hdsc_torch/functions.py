"""Barrier and Lyapunov candidate functions that can be saved as plain data.

A tower accepts any callable h or V_0: (B, n) → (B,). To save a safety layer to a file and load it
elsewhere without executing code from that file, the functions must be described by data: the modules
here are, and a user adds one by subclassing `StateFunction` (its constructor keyword arguments
stored as attributes of the same names, as for systems).

| function             | value                                   | use                                  |
|----------------------|-----------------------------------------|--------------------------------------|
| `Ball(..., safe="outside")` | ‖x_I − c‖² − r²                | a circular obstacle (theory §9.1)     |
| `Ball(..., safe="inside")`  | r² − ‖x_I − c‖²                | stay in a ball, e.g. h = π² − θ₁²    |
| `QuadraticLyapunov`         | w ‖x_I − g‖²                   | V_0 of a goal g (w = ½ in the paper) |

x_I are the state components with indices `dims`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import nn

from hdsc_torch._config import Described, Registry

_FUNCTIONS = Registry("state function")


class StateFunction(Described, nn.Module):
    """A scalar function of the state, (B, n) → (B,), with a plain-data `config`.

    A subclass implements `forward(x: (B, n)) -> (B,)` in the dtype of x (differentiable: the towers take
    its derivatives with autograd), takes its parameters as constructor keyword arguments stored as
    attributes of the same names (so that `config` can describe it), and may override `check_state_dim`.
    """

    _registry = _FUNCTIONS

    def check_state_dim(self, n: int) -> None:
        """Raise ValueError unless the function can act on states of dimension n (called when a tower is
        built from a config, before anything is evaluated)."""


def build_function(config: dict[str, Any]) -> StateFunction:
    """Rebuild a `StateFunction` from its `StateFunction.config`."""
    return _FUNCTIONS.build(config)


def _dims(dims: Sequence[int]) -> list[int]:
    """State indices: distinct ints ≥ 0 (a negative one would silently count from the end of x)."""
    if isinstance(dims, str) or not isinstance(dims, Sequence) or not dims:
        raise ValueError(f"dims must be a non-empty list of state indices, got {dims!r}")
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims):
        raise ValueError(f"dims must hold state indices >= 0, got {list(dims)!r}")
    if len(set(dims)) != len(dims):
        raise ValueError(f"dims must not repeat an index, got {list(dims)!r}")
    return list(dims)


class _OnDims(StateFunction):
    """A function of the state components x_I, I = `self.dims`."""

    dims: list[int]

    def check_state_dim(self, n: int) -> None:
        if max(self.dims) >= n:
            raise ValueError(
                f"{type(self).__name__}: dims {self.dims} must index the state, 0 … {n - 1} (n = {n})"
            )


def _vector(name: str, value: Sequence[float], size: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in value]
    except TypeError:
        raise ValueError(f"{name} must be a sequence of floats, got {value!r}") from None
    if size is not None and len(values) != size:
        raise ValueError(f"{name} must have {size} entries (one per index in dims), got {len(values)}")
    return values


class Ball(_OnDims):
    """h(x) = ±(‖x_I − c‖² − r²): keep the state outside (an obstacle) or inside a ball."""

    def __init__(
        self,
        center: Sequence[float],
        radius: float,
        dims: Sequence[int] = (0, 1),
        safe: Literal["outside", "inside"] = "outside",
    ):
        super().__init__()
        self.dims = _dims(dims)
        self.center = _vector("center", center, len(self.dims))
        if not float(radius) > 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        if safe not in ("outside", "inside"):
            raise ValueError(f"safe must be 'outside' or 'inside', got {safe!r}")
        self.radius, self.safe = float(radius), safe
        self.register_buffer("_c", torch.tensor(self.center, dtype=torch.float64), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dist2 = ((x[:, self.dims] - self._c.to(x.dtype)) ** 2).sum(dim=1)
        value = dist2 - self.radius**2
        return value if self.safe == "outside" else -value


class QuadraticLyapunov(_OnDims):
    """V_0(x) = w ‖x_I − g‖²."""

    def __init__(self, goal: Sequence[float], dims: Sequence[int] = (0, 1), weight: float = 0.5):
        super().__init__()
        self.dims = _dims(dims)
        self.goal = _vector("goal", goal, len(self.dims))
        if not float(weight) > 0:
            raise ValueError(f"weight must be > 0, got {weight}")
        self.weight = float(weight)
        self.register_buffer("_g", torch.tensor(self.goal, dtype=torch.float64), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.weight * ((x[:, self.dims] - self._g.to(x.dtype)) ** 2).sum(dim=1)
