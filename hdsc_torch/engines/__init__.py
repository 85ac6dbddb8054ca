"""Tower engines: the evaluators that turn a tower's definition into its levels and top row.

An engine is built from a tower (``Engine(tower)``) and implements
``evaluate(x, with_lie) -> TowerEvaluation`` for a validated float state batch ``x`` (B, n) in the tower's
dtype. It reads the tower through its small interface only: ``tower.system``, ``tower.kind``
(``"barrier"`` or ``"lyapunov"``), ``tower.relative_degree``, ``tower.root(x)`` (h or V_0),
``tower.steps()`` (the reciprocal weights and class-K modules, bottom to top) and, for Lyapunov towers,
``tower.d`` and ``tower.decay``. Callers never see which engine runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch

if TYPE_CHECKING:
    from hdsc_torch.towers import _Tower


@dataclass
class TowerEvaluation:
    """Everything one evaluation of a tower returns (B states, L levels, P = r pre-top functions).

    Attributes:
        x: (B, n) the state, in the tower's dtype.
        levels: (B, L) ψ_0 … ψ_{r_b−1} (barrier) or χ_1 … χ_{r_l−1} (Lyapunov).
        a: (B,) and b: (B, m): the top row a + bᵀu (c, e for a Lyapunov tower).
        lie_G: (B, P, m) L_G of each function below the top row (barrier ψ_0 … ψ_{r_b−1}; Lyapunov V_0,
            χ_1 … χ_{r_l−1}) for the relative-degree check, or None when not requested.
        grad_norm: (B, P) ‖∇‖ of the same functions, the scale of that check, or None.
    """

    x: torch.Tensor
    levels: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    lie_G: torch.Tensor | None = None
    grad_norm: torch.Tensor | None = None


class TowerEngine(Protocol):
    def evaluate(self, x: torch.Tensor, with_lie: bool) -> TowerEvaluation: ...


_ENGINES: dict[str, type] = {}


def register_engine(name: str, cls: type) -> None:
    _ENGINES[name] = cls


def make_engine(name: str, tower: _Tower) -> TowerEngine:
    if name not in _ENGINES:
        raise ValueError(f"engine must be one of {sorted(_ENGINES)}, got {name!r}")
    return _ENGINES[name](tower)


from hdsc_torch.engines.reference import ReferenceEngine  # noqa: E402

register_engine("reference", ReferenceEngine)


def _fast_engine(tower: _Tower) -> TowerEngine:
    from hdsc_torch.engines.fast import FastEngine  # imported lazily: it pulls in symengine

    return FastEngine(tower)


register_engine("fast", _fast_engine)
