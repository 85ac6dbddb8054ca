"""Control-affine Itô stochastic differential equations.

A system is the SDE (paper eq. (1); `docs/theory.md` §1)

    dx = (f(x) + G(x) u) dt + Σ(x) dW,        x ∈ Rⁿ, u ∈ Rᵐ, W ∈ Rʷ a standard Wiener process,

written batch-first: `f(x)` is (B, n), `G(x)` is (B, n, m) and `diffusion(x)` = Σ(x) is (B, n, w) for a
state batch `x` of shape (B, n). These three are the abstract hooks of `ControlAffineSDE`: a subclass that
leaves one out cannot be instantiated. A user declares a system in a few lines of plain torch:

```python
class Pendulum(ControlAffineSDE):
    state_dim, control_dim, noise_dim = 2, 1, 1
    state_names, control_names = ("theta", "omega"), ("torque",)

    def __init__(self, *, sigma: float = 0.1):
        super().__init__()
        self.sigma = sigma  # a noise level; constructor kwargs are stored under the same names

    def f(self, x):
        return torch.stack([x[:, 1], -torch.sin(x[:, 0])], dim=1)

    def G(self, x):
        return torch.stack([torch.zeros_like(x[:, 0]), torch.ones_like(x[:, 0])], dim=1)[:, :, None]

    def diffusion(self, x):  # Σ(x); its columns need not lie in the span of G
        return self.sigma * self.G(x)
```

Samples must not interact: row b of `f(x)`, `G(x)`, `Σ(x)` may depend on `x[b]` only (the towers
differentiate a batch-sum with autograd). Constructor keyword arguments are stored as attributes of the same
names; `ControlAffineSDE.config` reads them back, so a system can be saved as plain data and rebuilt.

A system may also say how its SDE is best integrated (`max_step`, `default_integrator`): the closed-loop
simulator (`hdsc_torch.integrators`) sub-steps each control period accordingly.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import torch

from hdsc_torch._config import Described, Registry

_SYSTEMS = Registry("system class")


class ControlAffineSDE(Described, abc.ABC):
    """Base class of control-affine Itô SDEs `dx = (f + G u) dt + Σ dW` (batch-first).

    Subclasses give `state_dim` (n), `control_dim` (m) and `noise_dim` (w) — as class attributes, or as
    instance attributes set before `super().__init__()` where they depend on constructor arguments — and
    implement the three hooks `f`, `G` and `diffusion`. Optional: `state_names`, `control_names`, the
    control bounds `u_lo`/`u_hi` (sequences of m floats, `None` = unbounded), and the integration hints
    `default_integrator` and `max_step`.
    """

    state_dim: int
    control_dim: int
    noise_dim: int
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    #: the integration scheme the simulator uses unless told otherwise (`hdsc_torch.integrators`)
    default_integrator: ClassVar[str] = "rk4"
    _registry = _SYSTEMS

    def __init__(self, *, u_lo: tuple[float, ...] | None = None, u_hi: tuple[float, ...] | None = None):
        for attr in ("state_dim", "control_dim", "noise_dim"):
            value = getattr(self, attr, None)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{type(self).__name__}.{attr} must be a positive int, got {value!r}")
        if not self.state_names:
            self.state_names = tuple(f"x{i}" for i in range(self.state_dim))
        if not self.control_names:
            self.control_names = tuple(f"u{i}" for i in range(self.control_dim))
        if len(self.state_names) != self.state_dim:
            raise ValueError(
                f"state_names must have state_dim={self.state_dim} entries, got {len(self.state_names)}"
            )
        if len(self.control_names) != self.control_dim:
            raise ValueError(
                f"control_names must have control_dim={self.control_dim} entries, "
                f"got {len(self.control_names)}"
            )
        self.u_lo = self._bound("u_lo", u_lo)
        self.u_hi = self._bound("u_hi", u_hi)
        if (
            self.u_lo is not None
            and self.u_hi is not None
            and any(lo >= hi for lo, hi in zip(self.u_lo, self.u_hi, strict=True))
        ):
            raise ValueError(f"u_lo must be < u_hi elementwise, got u_lo={self.u_lo}, u_hi={self.u_hi}")

    def _bound(self, name: str, value: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if value is None:
            return None
        value = tuple(float(v) for v in value)
        if len(value) != self.control_dim:
            raise ValueError(f"{name} must have control_dim={self.control_dim} entries, got {len(value)}")
        return value

    # -- the model: the three hooks every system implements ------------------------------------------
    @abc.abstractmethod
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift f(x): (B, n) → (B, n)."""

    @abc.abstractmethod
    def G(self, x: torch.Tensor) -> torch.Tensor:
        """Control matrix G(x): (B, n) → (B, n, m)."""

    @abc.abstractmethod
    def diffusion(self, x: torch.Tensor) -> torch.Tensor:
        """Diffusion matrix Σ(x): (B, n) → (B, n, w)."""

    def max_step(self) -> float | None:
        """The largest internal time step (s) at which `default_integrator` is stable and accurate for this
        system, or None: one step per control period is fine. The simulator sub-steps a control period
        `dt` into `ceil(dt / max_step())` steps."""
        return None

    # -- validated access ---------------------------------------------------------------------------
    def check_state(self, x: torch.Tensor, name: str = "x") -> None:
        """Raise ValueError unless `x` is a finite floating (B, n) tensor (one host synchronisation)."""
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (B, {self.state_dim}), got {type(x)}")
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise ValueError(f"{name} must have shape (B, {self.state_dim}), got {tuple(x.shape)}")
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
        if not bool(torch.isfinite(x).all()):
            bad = torch.nonzero(~torch.isfinite(x).all(dim=1)).flatten()[:8].tolist()
            raise ValueError(f"{name} must be finite, got NaN or Inf in samples {bad}")

    def dynamics(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return `(f, G, Σ)` at `x` (B, n), checked for shape and dtype."""
        B, n, m, w = x.shape[0], self.state_dim, self.control_dim, self.noise_dim
        out = []
        for name, fn, shape in (
            ("f", self.f, (B, n)),
            ("G", self.G, (B, n, m)),
            ("diffusion", self.diffusion, (B, n, w)),
        ):
            value = fn(x)
            _check_output(f"{type(self).__name__}.{name}(x)", value, shape, x.dtype)
            out.append(value)
        return out[0], out[1], out[2]

    # -- persistence --------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """Plain data `{"class": name, "kwargs": {...}}` from which `build_system` rebuilds it.

        The keyword arguments are the constructor's, read back from the attributes of the same names.
        """
        return super().config()

    def __repr__(self) -> str:
        kwargs = ", ".join(f"{k}={v!r}" for k, v in self.config()["kwargs"].items())
        return f"{type(self).__name__}({kwargs})"


def _check_output(what: str, value: Any, shape: tuple[int, ...], dtype: torch.dtype) -> None:
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{what} must return a torch.Tensor of shape {shape}, got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise ValueError(f"{what} must return shape {shape}, got {tuple(value.shape)}")
    if value.dtype != dtype:
        raise ValueError(f"{what} must return dtype {dtype} (the dtype of x), got {value.dtype}")


def build_system(config: dict[str, Any]) -> ControlAffineSDE:
    """Rebuild a system from `ControlAffineSDE.config` output (no code is executed from the data)."""
    return _SYSTEMS.build(config)
