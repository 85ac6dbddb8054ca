"""Shared pieces of the QP backends: the result type, input validation, small helpers.

Every backend solves, for each sample `b` of a batch, the strictly convex quadratic program

    minimise_z   ½ zᵀ Q_b z + q_bᵀ z
    subject to   G_b z ≤ h_b                                   (row-wise)

with `z ∈ ℝⁿ`, `k` rows, `Q_b` symmetric positive definite. Only the symmetric part of `Q` enters the
objective, so every backend works with `½ (Q + Qᵀ)`; a gradient with respect to `Q` is therefore the
gradient of the true objective (the same for `Q_ij` and `Q_ji`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Problem", "QPSolution", "finish", "unconstrained", "validate"]


@dataclass(frozen=True)
class QPSolution:
    """The per-sample answer of `hdsc_torch.qp.solve`.

    Attributes:
        z: `(B, n)` the minimiser, in the dtype and on the device of the inputs. Differentiable with respect
            to `Q, q, G, h` (implicit-function gradient of the KKT system on the active set) for every
            sample with `feasible = True`. Always finite. For a sample with `feasible = False` it is a
            finite point with no optimality meaning (see the backend's notes) and carries **zero**
            gradient: no training signal comes out of a problem that has no solution.
        feasible: `(B,)` bool, False where `G z ≤ h` has no solution (within the solver's tolerance).
        multipliers: `(B, k)` the Lagrange multipliers `λ ≥ 0` of the rows, detached
            (`Q z + q + Gᵀ λ = 0`, `λ_i (G z − h)_i = 0`). Zero for samples with `feasible = False`.
        max_violation: `(B,)` `max(0, maxᵢ (G z − h)ᵢ)` of the returned `z`, detached; 0 when `k = 0`.
        active: `(B, k)` bool, the rows treated as active (held with equality) in the returned `z`.
        optimal: `(B,)` bool, True where `z` was *verified* to be the minimiser: the KKT conditions hold on
            `active` within the tolerance. Implies `feasible`. The exact backend verifies every feasible
            sample (False only after a numerical failure it could not repair); for the qpth backend it
            is the certificate described in `hdsc_torch.qp._qpth`.
    """

    z: Tensor
    feasible: Tensor
    multipliers: Tensor
    max_violation: Tensor
    active: Tensor
    optimal: Tensor


@dataclass(frozen=True)
class Problem:
    """Validated, broadcast inputs: `Q (B,n,n)` symmetrised, `q (B,n)`, `G (B,k,n)`, `h (B,k)`."""

    Q: Tensor
    q: Tensor
    G: Tensor
    h: Tensor

    @property
    def B(self) -> int:
        return self.q.shape[0]

    @property
    def n(self) -> int:
        return self.q.shape[1]

    @property
    def k(self) -> int:
        return self.G.shape[1]


def _shape(t: Tensor) -> tuple[int, ...]:
    return tuple(t.shape)


def validate(Q: Tensor, q: Tensor, G: Tensor, h: Tensor) -> Problem:
    """Check shapes, dtypes, devices and finiteness; broadcast `Q` and `G` over the batch.

    Raises:
        TypeError: an argument is not a `torch.Tensor`.
        ValueError: naming the parameter, with the expected and the actual shape / dtype / device, or
            the batch indices holding non-finite entries.
    """
    for name, t in (("Q", Q), ("q", q), ("G", G), ("h", h)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not q.is_floating_point():
        raise ValueError(f"q must have a floating-point dtype, got {q.dtype}")
    for name, t in (("Q", Q), ("G", G), ("h", h)):
        if t.dtype != q.dtype:
            raise ValueError(f"{name} must have dtype {q.dtype} (the dtype of q), got {t.dtype}")
        if t.device != q.device:
            raise ValueError(f"{name} must be on device {q.device} (the device of q), got {t.device}")
    if q.ndim != 2:
        raise ValueError(f"q must have shape (B, n), got {_shape(q)}")
    B, n = q.shape
    if n < 1:
        raise ValueError(f"q must have shape (B, n) with n >= 1, got {_shape(q)}")
    if _shape(Q) not in ((n, n), (B, n, n)):
        raise ValueError(f"Q must have shape ({n}, {n}) or ({B}, {n}, {n}) (n, B from q), got {_shape(Q)}")
    if G.ndim not in (2, 3) or G.shape[-1] != n or (G.ndim == 3 and G.shape[0] != B):
        raise ValueError(f"G must have shape (k, {n}) or ({B}, k, {n}) (n, B from q), got {_shape(G)}")
    k = G.shape[-2]
    if _shape(h) != (B, k):
        raise ValueError(f"h must have shape ({B}, {k}) (B from q, k from G), got {_shape(h)}")
    if B > 0:
        finite = torch.stack([torch.isfinite(t).all() for t in (Q, q, G, h)]).tolist()
        for name, t, ok in zip(("Q", "q", "G", "h"), (Q, q, G, h), finite, strict=True):
            if not ok:
                where = ""
                if t.ndim == 3 or name in ("q", "h"):
                    bad = ~torch.isfinite(t).reshape(B, -1).all(-1)
                    where = f" at batch indices {bad.nonzero().flatten()[:10].tolist()}"
                raise ValueError(f"{name} must be finite, got NaN or inf{where}")
    Qb = Q.expand(B, n, n)
    Qb = 0.5 * (Qb + Qb.mT)
    return Problem(Q=Qb, q=q, G=G.expand(B, k, n), h=h)


def check_pd(info: Tensor) -> None:
    """Raise a `ValueError` naming the samples whose `Q` failed its Cholesky factorisation."""
    bad = info != 0
    if bool(bad.any()):
        idx = bad.nonzero().flatten()[:10].tolist()
        raise ValueError(
            "Q must be symmetric positive definite, got a Cholesky factorisation of ½(Q + Qᵀ) that "
            f"failed at batch indices {idx}"
        )


def unconstrained(p: Problem) -> QPSolution:
    """`k = 0`: `z = −Q⁻¹ q` by a differentiable Cholesky solve."""
    with torch.no_grad():
        _, info = torch.linalg.cholesky_ex(p.Q.detach())
    check_pd(info)
    L = torch.linalg.cholesky(p.Q)
    z = -torch.cholesky_solve(p.q.unsqueeze(-1), L).squeeze(-1)
    B = p.B
    empty = p.q.new_zeros(B, 0)
    ones = torch.ones(B, dtype=torch.bool, device=p.q.device)
    return QPSolution(
        z=z,
        feasible=ones,
        multipliers=empty,
        max_violation=p.q.new_zeros(B),
        active=torch.zeros(B, 0, dtype=torch.bool, device=p.q.device),
        optimal=ones,
    )


def max_violation(G: Tensor, h: Tensor, z: Tensor) -> Tensor:
    """`(B,)` `max(0, maxᵢ (G z − h)ᵢ)`, detached (of detached inputs: no `torch.no_grad` block, which a
    `torch.cond` branch of a compiled period cannot hold, `hdsc_torch.qp._exact.solve_fixed`)."""
    G, h, z = G.detach(), h.detach(), z.detach()
    r = (G @ z.unsqueeze(-1)).squeeze(-1) - h
    return r.amax(-1).clamp_min(0.0) if r.shape[-1] > 0 else z.new_zeros(z.shape[0])


def finish(
    p: Problem, z: Tensor, feasible: Tensor, multipliers: Tensor, active: Tensor, optimal: Tensor
) -> QPSolution:
    """Detach `z` of infeasible samples, zero their multipliers, compute the violation."""
    z = torch.where(feasible.unsqueeze(-1), z, z.detach())
    multipliers = torch.where(feasible.unsqueeze(-1), multipliers.detach(), 0.0)
    return QPSolution(
        z=z,
        feasible=feasible,
        multipliers=multipliers,
        max_violation=max_violation(p.G.detach(), p.h.detach(), z.detach()),
        active=active,
        optimal=optimal & feasible,
    )
