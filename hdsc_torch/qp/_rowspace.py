"""The row-space form of a batch of QPs, and the KKT test of an active set (float64, no gradients).

With `z₀ = −Q⁻¹q` (the unconstrained minimiser), `W = Q⁻¹Gᵀ` `(n × k)`, `M = G Q⁻¹ Gᵀ` `(k × k)` and
`r = G z₀ − h` (the row residuals at `z₀`), the minimiser of the objective on `{G_A z = h_A}` is

    M_AA λ_A = r_A,      z_A = z₀ − W_A λ_A,      G z_A − h = r − M_{:,A} λ_A,
    f(z_A) − f(z₀) = ½ λ_Aᵀ r_A.

Rows are normalised to unit `Q⁻¹`-norm, `M̂ = D M D`, `r̂ = D r`, `λ̂ = D⁻¹ λ` with
`D = diag(M)^{-½}`: `r̂ᵢ` is the signed distance, in the metric `‖·‖_Q`, of `z₀` from the hyperplane of
row `i`, and `M̂_AA` has a unit diagonal, so its Cholesky pivots are the squared sines of the angles
between each row and the span of the previous ones (in the `Q⁻¹` metric). A pivot below `PIVOT_TOL`, or
below 1000 times its own rounding error (`PIVOT_REL`), marks a set as linearly dependent.

Rows with `‖Gᵢ‖²_{Q⁻¹} ≤ ZERO_ROW_TOL` (no authority at all) are *zero rows*: they never enter an active
set, and the sample is infeasible exactly when such a row has `hᵢ < 0`.

**Tolerances.** A row is satisfied when `r̂ᵢ − (M̂λ̂)ᵢ ≤ τᵢ` and the multipliers of a set `A` are
non-negative when `λ̂ⱼ ≥ −τ_A`, with

    τᵢ  = rtol · (‖z₀‖_Q + |ĥᵢ|)          + LAMBDA_RTOL · ‖λ̂‖₁,
    τ_A = rtol · (‖z₀‖_Q + Σ_{j∈A} |ĥⱼ|)  + LAMBDA_RTOL · ‖λ̂‖₁,

in the units of the quantities tested (`Q`-norm distances): `rtol` (default `1e-9`) relative to the
data, and `LAMBDA_RTOL = 1000 ε` relative to the multipliers, whose size only enters through rounding.
(A tolerance `rtol · ‖λ̂‖₁` would let nearly infeasible problems, whose multipliers blow up, pass as
feasible with visible violations.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ._common import Problem, check_pd

#: Cholesky pivot (squared sine of the angle to the span of the other rows) below which a set is dependent.
PIVOT_TOL = 1e-10

#: A pivot `d_j` must also exceed its own rounding error, about `ε / min_{t<j} d_t`, by a factor 1000:
#: `d_j · min_{t<j} d_t ≥ PIVOT_REL`. Without it, three rows of which two are nearly parallel and the
#: third is their exact combination can show a last pivot of rounding noise above `PIVOT_TOL`.
PIVOT_REL = 1e3 * torch.finfo(torch.float64).eps

#: Coefficient of `‖λ̂‖₁` in the tolerances: the rounding error of `r̂ − M̂λ̂` (`|M̂ᵢⱼ| ≤ 1`), with margin.
LAMBDA_RTOL = 1e3 * torch.finfo(torch.float64).eps

#: Squared `Q⁻¹`-norm below which a row counts as identically zero.
ZERO_ROW_TOL = 1e-150


@dataclass(frozen=True)
class RowSpace:
    """Normalised row-space data of a batch, float64, no grad."""

    M: Tensor  # (B, k, k) M̂, unit diagonal on non-zero rows, zero rows/columns for zero rows
    r: Tensor  # (B, k) r̂
    habs: Tensor  # (B, k) |ĥ| = |D h|
    z0n: Tensor  # (B,) ‖z₀‖_Q
    zero_row: Tensor  # (B, k) bool
    zero_infeasible: Tensor  # (B,) bool: a zero row with h < 0
    s: Tensor  # (B, k) the row scales D (0 on zero rows)
    z0: Tensor  # (B, n) −Q⁻¹q
    W: Tensor  # (B, n, k) Q⁻¹Gᵀ

    def take(self, idx: Tensor) -> RowSpace:
        """The samples `idx`."""
        return RowSpace(*(getattr(self, f.name)[idx] for f in fields(self)))


def small_matmul(a: Tensor, b: Tensor) -> Tensor:
    """`a @ b` for batches of tiny matrices, (…, i, j) @ (…, j, l) → (…, i, l), as a broadcast product and
    a sum over j. Written out because inductor (CPU) leaves every batched matmul an external call, about
    35 µs each for 256 products of 3 × 8 matrices and two more in the backward, where this one fuses into
    the kernels around it. For the compiled period (`solve_fixed`, `_kkt_row_space`) and the test of the
    chosen sets (`_check_chosen`, eager too); the rest of the eager solvers keep `@`."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def row_space(p: Problem) -> RowSpace:
    """Factor `Q` (raising a `ValueError` if it is not positive definite) and form the row space."""
    Q = p.Q.detach().to(torch.float64)
    q = p.q.detach().to(torch.float64)
    G = p.G.detach().to(torch.float64)
    h = p.h.detach().to(torch.float64)
    _, info = torch.linalg.cholesky_ex(Q)
    check_pd(info)
    return row_space_unchecked(Q, q, G, h)


def row_space_unchecked(Q: Tensor, q: Tensor, G: Tensor, h: Tensor, Q_inv: Tensor | None = None) -> RowSpace:
    """`row_space` of float64 inputs whose `Q` is known to be positive definite (no host synchronisation);
    with `Q_inv` (B, n, n) given, no factorisation either (one product)."""
    k = h.shape[1]
    if Q_inv is not None:  # separate products, no slices: inductor's torch.cond wants whole buffers
        W = small_matmul(Q_inv, G.mT)  # (B, n, k)
        z0 = -small_matmul(Q_inv, q.unsqueeze(-1))  # (B, n, 1)
        M = small_matmul(G, W)
        r = small_matmul(G, z0).squeeze(-1) - h
    else:
        # one LU solve for Q⁻¹[Gᵀ, q] and one product for G Q⁻¹ [Gᵀ, q] (faster than Cholesky solves for
        # batches of tiny matrices on CPU; backward stable, Q is positive definite)
        X = torch.linalg.solve(Q, torch.cat([G.mT, q.unsqueeze(-1)], -1))  # (B, n, k+1)
        Y = G @ X  # (B, k, k+1)
        W, z0 = X[..., :k], -X[..., k:]
        M = Y[..., :k]
        r = -Y[..., k] - h
    M = 0.5 * (M + M.mT)
    d = M.diagonal(dim1=-2, dim2=-1)
    zero_row = ~(d > ZERO_ROW_TOL)
    s = torch.where(zero_row, 0.0, d.clamp_min(ZERO_ROW_TOL).rsqrt())
    Mh = M * s.unsqueeze(-1) * s.unsqueeze(-2)
    z0 = z0.squeeze(-1)
    z0n = (-(q * z0).sum(-1)).clamp_min(0.0).sqrt()
    return RowSpace(
        M=Mh,
        r=r * s,
        habs=(h * s).abs(),
        z0n=z0n,
        zero_row=zero_row,
        zero_infeasible=(zero_row & (h < 0)).any(-1),
        s=s,
        z0=z0,
        W=W,
    )


def masked_cholesky(M: Tensor, A: Tensor) -> tuple[Tensor, Tensor]:
    """Cholesky factor of `M` restricted to the rows `A` (identity elsewhere) and a success flag
    (False where the factorisation fails or a pivot is below `PIVOT_TOL`)."""
    D = A.to(M.dtype)
    Mt = M * D.unsqueeze(-1) * D.unsqueeze(-2) + torch.diag_embed(1.0 - D)
    L, info = torch.linalg.cholesky_ex(Mt)
    ok = info == 0
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    L = torch.where(ok.view(-1, 1, 1), L, eye)
    ok = ok & pivots_ok(L.diagonal(dim1=-2, dim2=-1) ** 2)
    return L, ok


def pivots_ok(d: Tensor) -> Tensor:
    """`(B, s)` pivots → `(B,)`: every pivot above `PIVOT_TOL` and above its rounding error."""
    prev = torch.cummin(d, -1).values
    prev = torch.cat([torch.ones_like(d[..., :1]), prev[..., :-1]], -1)
    return ((d > PIVOT_TOL) & (d * prev > PIVOT_REL)).all(-1)


@dataclass(frozen=True)
class Verdict:
    """The KKT test of an active set per sample."""

    valid: Tensor  # (B,) non-singular, primal and dual feasible: z_A is the minimiser
    primal_feasible: Tensor  # (B,) non-singular and primal feasible
    lam: Tensor  # (B, k) multipliers λ (original row units), zero off A
    z: Tensor  # (B, n) z_A, float64


def verify(rs: RowSpace, A: Tensor, rtol: float) -> Verdict:
    """Solve the equality-constrained problem on the rows `A` `(B, k)` and test its KKT conditions."""
    M, r = rs.M, rs.r
    D = A.to(M.dtype)
    L, ok = masked_cholesky(M, A)
    lam = torch.cholesky_solve((r * D).unsqueeze(-1), L).squeeze(-1) * D
    slack = r - (M @ lam.unsqueeze(-1)).squeeze(-1)
    base = rtol * rs.z0n.unsqueeze(-1) + LAMBDA_RTOL * lam.abs().sum(-1, keepdim=True)
    viol = (slack - base - rtol * rs.habs).masked_fill(rs.zero_row, -math.inf)
    pfeas = ok & ~(viol > 0).any(-1)
    dfeas = (lam >= -(base + rtol * (rs.habs * D).sum(-1, keepdim=True))).all(-1)
    lam_orig = lam * rs.s
    z = rs.z0 - (rs.W @ lam_orig.unsqueeze(-1)).squeeze(-1)
    return Verdict(valid=pfeas & dfeas, primal_feasible=pfeas, lam=lam_orig, z=z)
