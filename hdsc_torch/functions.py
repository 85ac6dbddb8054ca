"""Barrier and Lyapunov candidate functions that can be saved as plain data.

A tower accepts any callable h or V_0: (B, n) → (B,). To save a safety layer to a file and load it
elsewhere without executing code from that file, the functions must be described by data: the modules
here are, and a user adds one by subclassing `StateFunction` (its constructor keyword arguments
stored as attributes of the same names, as for systems).

| function                    | value                           | use                                   |
|-----------------------------|---------------------------------|---------------------------------------|
| `Ball(..., safe="outside")` | ‖x_I − c‖² − r²                 | a circular obstacle (theory §9.1)     |
| `Ball(..., safe="inside")`  | r² − ‖x_I − c‖²                 | stay in a ball, e.g. h = π² − θ₁²     |
| `QuadraticLyapunov`         | w ‖x_I − g‖²                    | V_0 of a goal g (w = ½ in the paper)  |
| `BacksteppingLyapunov`      | ½‖e‖² + ½k‖f_I(x) + λe‖²        | V_0 that arrives and stays (r_l = 1)  |

x_I are the state components with indices `dims`, e = x_I − g, and f_I the drift of those components.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import nn

from hdsc_torch._config import Described, Registry

if TYPE_CHECKING:
    from hdsc_torch.systems.base import ControlAffineSDE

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

    def bind(self, system: ControlAffineSDE) -> None:
        """Called by a tower with its system before anything is evaluated; a function that depends on the
        dynamics (`BacksteppingLyapunov` reads the drift f) keeps what it needs. Default: nothing."""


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


class BacksteppingLyapunov(_OnDims):
    """The backstepping Lyapunov candidate of a relative-degree-2 output y = x_I with goal g:

        V_0(x) = ½ ‖e‖² + ½ k ‖ẏ(x) − v_d(e)‖²,     e = x_I − g,   ẏ(x) = f_I(x)   (the drift of x_I),

    with the virtual control v_d(e) = −λe (`gain` λ > 0), or with a speed bound s (`max_speed`)

        v_d(e) = −λe / √(1 + ‖λe‖²/s²)            (‖v_d‖ < s, and v_d ≈ −λe near the goal),

    and k > 0 (`weight`). It is the textbook control Lyapunov function of the double integrator ÿ = v
    (Krstić, Kanellakopoulos & Kokotović, *Nonlinear and Adaptive Control Design*, 1995, §2.3; Khalil,
    *Nonlinear Systems*, 3rd ed., §14.3): ½‖e‖² decreases along ẏ = v_d (e·v_d < 0 for e ≠ 0), V_0 = 0
    exactly at rest at the goal, and the control enters V_0's rate through ÿ, so it is used with relative
    degree r_l = 1:

        𝓛_u V_0 = e·ẏ + k (ẏ − v_d)·(∂f_I/∂x (f + G u) − ∂v_d/∂e ẏ) + ½ tr(Σᵀ ∇²V_0 Σ).

    Why not ½‖e‖² with r_l = 2 (the paper's V_0): the control reaches that tower's top row through
    e(x) = ∇(𝓛_0 V_0)·G ∝ e, which vanishes at the goal, so the layer has no authority to brake where it
    must stop, and a car that arrives with speed drives through the goal (docs/theory.md §4). Here the
    control's coefficient is k (ẏ − v_d)·∂f_I/∂x G, non-zero wherever the output is off its virtual control.

    The speed bound keeps the approach from growing with the distance to the goal (−λe asks 4 m/s of a car
    5.7 m away at λ = 0.7, faster than the gaps between obstacles allow). ẏ = f_I(x) assumes that x_I is
    not actuated directly (G_I ≡ 0, an output of relative degree ≥ 2), so that ẏ is the velocity of x_I;
    the tower's system provides f through `bind`.
    """

    def __init__(
        self,
        goal: Sequence[float],
        dims: Sequence[int] = (0, 1),
        gain: float = 1.0,
        weight: float = 1.0,
        max_speed: float | None = None,
    ):
        super().__init__()
        self.dims = _dims(dims)
        self.goal = _vector("goal", goal, len(self.dims))
        for name, value in (("gain", gain), ("weight", weight), ("max_speed", max_speed)):
            if name == "max_speed" and value is None:
                continue
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not value > 0
                or value == float("inf")
            ):
                raise ValueError(f"{name} must be a finite float > 0, got {value!r}")
        self.gain, self.weight = float(gain), float(weight)
        self.max_speed = None if max_speed is None else float(max_speed)
        self.register_buffer("_g", torch.tensor(self.goal, dtype=torch.float64), persistent=False)
        self._f = None

    def bind(self, system: ControlAffineSDE) -> None:
        # a plain attribute (not a submodule): the system belongs to the tower, not to its function
        object.__setattr__(self, "_f", system.f)

    def virtual_control(self, e: torch.Tensor) -> torch.Tensor:
        """v_d(e) (B, |I|) for e (B, |I|)."""
        v = -self.gain * e
        if self.max_speed is None:
            return v
        return v / torch.sqrt(1 + (v**2).sum(dim=1, keepdim=True) / self.max_speed**2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._f is None:
            raise RuntimeError(
                "BacksteppingLyapunov needs the system's drift: use it in a tower (which calls bind(system)) "
                "or call bind(system) first"
            )
        e = x[:, self.dims] - self._g.to(x.dtype)
        velocity = self._f(x)[:, self.dims]
        tracking = velocity - self.virtual_control(e)
        return 0.5 * (e**2).sum(dim=1) + 0.5 * self.weight * (tracking**2).sum(dim=1)
