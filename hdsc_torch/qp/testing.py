"""Random QP instances shaped like the safety QP, and a `quadprog` reference (tests and benchmarks).

The safety-QP generator draws, per sample, with `z = (u, δ)`, `u ∈ ℝᵐ`:

* a box `u_lo ≤ u ≤ u_hi` and a point `u_f` inside it that satisfies every barrier row by construction
  (`a_k = −b_kᵀ u_f + margin_k`, `margin_k ≥ 0`; the first two rows pass through `u_f` with
  probability 0.4 each, never three, which would make a degenerate vertex), so the instance is
  feasible; the Lyapunov row `c + eᵀu + δ ≥ 0` is always satisfiable through `δ`;
* `Q = blockdiag(Q_u, p)` with `Q_u` diagonal, entries log-uniform in `[0.1, 1000]` (e.g. `diag(1000, 10)`),
  `p` log-uniform in `[1, 1000]`, and `q = (−Q_u u_ref, 0)` with `u_ref` drawn wider than the box, so that
  a mixture of barrier, Lyapunov and box rows is active;
* barrier coefficients `b_k` of log-uniform scale `1e-2 … 1e2`.

Rows in `G z ≤ h` form: barrier `[−b_kᵀ, 0] z ≤ a_k`, Lyapunov `[−eᵀ, −1] z ≤ c`, box `[I, 0] z ≤ u_hi`,
`[−I, 0] z ≤ −u_lo`, in this order.

`quadprog.solve_qp(G, a, C, b)` minimises `½xᵀGx − aᵀx` subject to `Cᵀx ≥ b`: it is called with
`(Q, −q, −Gᵀ, −h)`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["generic_qp", "infeasible_safety_qp", "quadprog_reference", "safety_qp"]


def _logu(g: torch.Generator, shape: tuple[int, ...], lo: float, hi: float) -> Tensor:
    return 10.0 ** (lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64))


def safety_qp(B: int, n_barrier: int, m: int = 2, seed: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`B` feasible safety-QP instances: `Q (B,n,n)`, `q (B,n)`, `G (B,k,n)`, `h (B,k)`, float64 CPU,
    `n = m + 1`, `k = n_barrier + 1 + 2m`."""
    g = torch.Generator().manual_seed(seed)
    center = 0.5 * torch.randn(B, m, generator=g, dtype=torch.float64)
    width = 0.5 + 4.5 * torch.rand(B, m, generator=g, dtype=torch.float64)
    u_lo, u_hi = center - width, center + width
    u_f = u_lo + (u_hi - u_lo) * (0.05 + 0.9 * torch.rand(B, m, generator=g, dtype=torch.float64))
    b = torch.randn(B, n_barrier, m, generator=g, dtype=torch.float64)
    b = b / b.norm(dim=-1, keepdim=True) * _logu(g, (B, n_barrier, 1), -2, 2)
    frac = 0.02 + 0.98 * torch.rand(B, n_barrier, generator=g, dtype=torch.float64)
    margin = frac * b.norm(dim=-1) * width.mean(-1, True)
    # At most two rows through u_f (two rows meet in a vertex of the u-plane; three would be degenerate).
    through = torch.rand(B, n_barrier, generator=g) < 0.4
    through[:, 2:] = False
    margin = torch.where(through, 0.0, margin)
    a = -(b @ u_f.unsqueeze(-1)).squeeze(-1) + margin
    e = torch.randn(B, m, generator=g, dtype=torch.float64) * _logu(g, (B, 1), -1, 1)
    c = torch.randn(B, generator=g, dtype=torch.float64) * _logu(g, (B,), -1, 1)
    Qu = _logu(g, (B, m), -1, 3)
    pd = _logu(g, (B,), 0, 3)
    u_ref = center + 2.0 * width * (2.0 * torch.rand(B, m, generator=g, dtype=torch.float64) - 1.0)
    return _assemble(Qu, pd, u_ref, a, b, c, e, u_lo, u_hi)


def _assemble(
    Qu: Tensor,
    pd: Tensor,
    u_ref: Tensor,
    a: Tensor,
    b: Tensor,
    c: Tensor,
    e: Tensor,
    u_lo: Tensor,
    u_hi: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    B, m = Qu.shape
    n = m + 1
    Q = torch.zeros(B, n, n, dtype=torch.float64)
    Q[:, :m, :m] = torch.diag_embed(Qu)
    Q[:, m, m] = pd
    q = torch.cat([-Qu * u_ref, torch.zeros(B, 1, dtype=torch.float64)], -1)
    zeros = torch.zeros(B, b.shape[1], 1, dtype=torch.float64)
    rows_b = torch.cat([-b, zeros], -1)
    rows_l = torch.cat([-e, -torch.ones(B, 1, dtype=torch.float64)], -1).unsqueeze(1)
    eye = torch.eye(m, dtype=torch.float64).expand(B, m, m)
    zc = torch.zeros(B, m, 1, dtype=torch.float64)
    rows_hi = torch.cat([eye, zc], -1)
    rows_lo = torch.cat([-eye, zc], -1)
    G = torch.cat([rows_b, rows_l, rows_hi, rows_lo], 1)
    h = torch.cat([a, c.unsqueeze(-1), u_hi, -u_lo], -1)
    return Q, q, G, h


def infeasible_safety_qp(
    B: int, n_barrier: int, m: int = 2, seed: int = 0
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Like `safety_qp`, but the first barrier row cannot hold anywhere in the box:
    `a_0 = −max_{u ∈ box} b_0ᵀu − gap`, `gap > 0` of relative size `1e-4 … 1`."""
    Q, q, G, h = safety_qp(B, n_barrier, m, seed)
    g = torch.Generator().manual_seed(seed + 7919)
    u_hi = h[:, n_barrier + 1 : n_barrier + 1 + m]
    u_lo = -h[:, n_barrier + 1 + m :]
    b0 = -G[:, 0, :m]
    best = torch.where(b0 > 0, b0 * u_hi, b0 * u_lo).sum(-1)  # max over the box of b0ᵀu
    scale = b0.abs().sum(-1) * (u_hi - u_lo).abs().amax(-1)
    gap = scale * _logu(g, (B,), -4, 0)
    h = h.clone()
    h[:, 0] = -best - gap
    return Q, q, G, h


def generic_qp(B: int, n: int, k: int, seed: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`B` feasible generic instances: random SPD `Q` (condition up to 1e2), random rows of norm
    `10^U(-0.5, 0.5)`, a feasible point `z_f` with `h = G z_f + margin` (each of the first `n − 1` margins
    zero with probability 1/3), `q` pulling the unconstrained minimiser
    away from the feasible region so that several rows are active."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    U, _ = torch.linalg.qr(X)
    ev = _logu(g, (B, n), 0, 2)
    Q = U @ torch.diag_embed(ev) @ U.mT
    Q = 0.5 * (Q + Q.mT)
    G = torch.randn(B, k, n, generator=g, dtype=torch.float64)
    G = G / G.norm(dim=-1, keepdim=True) * _logu(g, (B, k, 1), -0.5, 0.5)
    z_f = torch.randn(B, n, generator=g, dtype=torch.float64)
    margin = (0.02 + torch.rand(B, k, generator=g, dtype=torch.float64)) * G.norm(dim=-1)
    # Fewer than n rows through z_f: more than n would make a degenerate vertex.
    through = torch.rand(B, k, generator=g) < 0.33
    through[:, max(0, n - 1) :] = False
    margin = torch.where(through, 0.0, margin)
    h = (G @ z_f.unsqueeze(-1)).squeeze(-1) + margin
    z_target = z_f + 3.0 * torch.randn(B, n, generator=g, dtype=torch.float64)
    q = -(Q @ z_target.unsqueeze(-1)).squeeze(-1)
    return Q, q, G, h


def quadprog_reference(
    Q: Tensor, q: Tensor, G: Tensor, h: Tensor
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve each sample with `quadprog` (Goldfarb–Idnani, float64).

    Returns `(z (B, n), lam (B, k), feasible (B,))`; `z`, `lam` are NaN where quadprog reports
    inconsistent constraints."""
    import quadprog

    B, n = q.shape
    k = G.shape[-2]
    Qn = Q.expand(B, n, n).detach().cpu().double().numpy()
    qn = q.detach().cpu().double().numpy()
    Gn = G.expand(B, k, n).detach().cpu().double().numpy()
    hn = h.detach().cpu().double().numpy()
    z = np.full((B, n), np.nan)
    lam = np.full((B, k), np.nan)
    feas = np.zeros(B, dtype=bool)
    for i in range(B):
        try:
            if k == 0:
                out = quadprog.solve_qp(Qn[i], -qn[i])
            else:
                out = quadprog.solve_qp(Qn[i], -qn[i], -Gn[i].T.copy(), -hn[i])
        except ValueError:
            continue
        z[i] = out[0]
        if k:
            lam[i] = out[4]
        feas[i] = True
    return z, lam, feas
