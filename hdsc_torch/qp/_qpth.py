"""The `qpth` backend: Amos & Kolter's batched primal-dual interior-point method (OptNet), checked.

`qpth.qp.QPFunction` solves `min ½zᵀQz + qᵀz s.t. Gz ≤ h` by a Mehrotra predictor-corrector iteration
and differentiates the KKT conditions at the returned point. This wrapper keeps its forward *and* its
backward (it is an independent solver to compare against), and:

* runs it in float64 with `maxIter = 100` (default 20), `eps = 1e-14` (its stopping test is an absolute
  residual), `notImprovedLim = 5` (stop once no sample of the batch improved for 5 iterations),
  `verbose = -1` (no printed warnings) and `check_Q_spd = True` (after our own positive-definiteness
  check, which raises a `ValueError`);
* passes every argument batched, `(B, …)`: for an argument shared across the batch `qpth` returns the
  batch *mean* of the per-sample gradients instead of their sum. Here `Q (n, n)` and `G (k, n)` are
  expanded before the call and autograd sums the per-sample gradients;
* **certifies** each answer. From the returned `z` it takes the rows within a small distance of
  activity, solves the equality-constrained problem on them exactly and tests its KKT conditions
  (`hdsc_torch.qp._rowspace.verify`); the sample is certified (`optimal = True`) when those hold and
  `‖z − z_A‖_∞ ≤ cert_tol (1 + ‖z_A‖_∞)`. Measured on the safety QP (n = 3, 6–9 rows, float64), about
  0.2 % of the samples are not: qpth's iteration stalls with `μ ≈ 1e-2` (errors up to 0.6) whatever
  `maxIter`, `eps` and `notImprovedLim`;
* **screens** the uncertified samples for infeasibility. `qpth` does not detect infeasibility, can
  return NaN (qpth issues 31, 47, 53), and one infeasible sample poisons the whole batch: its step length
  is a batch-wide maximum, so once a diverging sample turns NaN every sample stops improving (measured:
  300 infeasible samples in a batch of 600 left 36 of the 300 feasible ones wrong, alone 2). The
  uncertified samples are therefore classified by the exact backend's infeasibility certificate
  (`hdsc_torch.qp._exact.select_active_set`); infeasible ones are flagged and not retried;
* **retries** the feasible uncertified samples, as one smaller batch, on equivalent rescaled problems
  (rows of `G` normalised; then variables scaled by `diag(Q)^{-½}`; then both), keeping the first
  certified answer; gradients flow through the rescaling;
* never returns NaN. A feasible sample never certified keeps qpth's first answer where it is finite
  (`optimal = False`, with qpth's gradient), else the exact backend's point without gradient (qpth returns
  `None` for the whole batch when its first factorisation fails, e.g. on a zero row). An infeasible sample
  keeps qpth's answer where finite, else the unconstrained minimiser `−Q⁻¹q`, with zero gradient. The
  gradients flowing back into `qpth` for every sample whose answer is not used are set to zero, so that no
  NaN reaches a parameter shared across the batch.

`feasible` is thus True where qpth's answer is certified, and the exact backend's verdict elsewhere;
a point that violates a row (beyond the exact backend's `rtol`) or is non-finite is never certified.

`multipliers` and `active` come from the certificate (zero / the near-active rows where uncertified).
It needs `k ≥ 1`; `k = 0` is solved directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ._common import Problem, QPSolution, finish, unconstrained
from ._exact import select_active_set
from ._rowspace import RowSpace, Verdict, row_space, verify

if TYPE_CHECKING:
    from qpth.qp import QPFunction

__all__ = ["solve_qpth"]

_FORMULATIONS = ("raw", "rows", "cols", "rows+cols")


def _formulate(
    kind: str, Q: Tensor, q: Tensor, G: Tensor, h: Tensor
) -> tuple[tuple[Tensor, Tensor, Tensor, Tensor], Callable[[Tensor], Tensor]]:
    """An equivalent problem (constant, detached scalings) and the map from its solution back to `z`."""
    if "rows" in kind:
        rn = G.detach().norm(dim=-1)
        rn = torch.where(rn > 0, rn, 1.0)
        G, h = G / rn.unsqueeze(-1), h / rn
    if "cols" in kind:
        c = Q.detach().diagonal(dim1=-2, dim2=-1).rsqrt()
        Q = Q * c.unsqueeze(-1) * c.unsqueeze(-2)
        q, G = q * c, G * c.unsqueeze(-2)
        return (Q, q, G, h), lambda y: y * c
    return (Q, q, G, h), lambda y: y


def _certify(
    rs: RowSpace, z: Tensor, G: Tensor, h: Tensor, rtol: float, cert_tol: float
) -> tuple[Tensor, Tensor, Tensor]:
    """`(certified (b,), active (b, k), lam (b, k))` for float64 points `z` (no grad)."""
    finite = torch.isfinite(z).all(-1)
    zf = torch.where(finite.unsqueeze(-1), z, rs.z0)
    slack = ((G @ zf.unsqueeze(-1)).squeeze(-1) - h) * rs.s  # Q-norm distances
    near = (slack >= -10.0 * cert_tol * (rs.z0n.unsqueeze(-1) + rs.habs)) & ~rs.zero_row
    v = verify(rs, near, rtol)
    A = torch.where(v.valid.unsqueeze(-1), near, near & (v.lam > 0))
    v2 = verify(rs, A, rtol)
    close = (zf - v2.z).abs().amax(-1) <= cert_tol * (1.0 + v2.z.abs().amax(-1))
    certified = finite & v2.valid & close
    return certified, A, torch.where(certified.unsqueeze(-1), v2.lam, 0.0)


def _close_to(exact: Verdict, z: Tensor, cert_tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """Certify points `z` against verified exact solutions."""
    finite = torch.isfinite(z).all(-1)
    close = (z - exact.z).abs().amax(-1) <= cert_tol * (1.0 + exact.z.abs().amax(-1))
    certified = finite & exact.valid & close
    lam = torch.where(certified.unsqueeze(-1), exact.lam, 0.0)
    return certified, (exact.lam != 0) & certified.unsqueeze(-1), lam


def _take_verdict(v: Verdict, keep: Tensor) -> Verdict:
    return Verdict(v.valid[keep], v.primal_feasible[keep], v.lam[keep], v.z[keep])


def _zero_where(bad: Tensor) -> Callable[[Tensor], Tensor]:
    def hook(g: Tensor) -> Tensor:
        return torch.where(bad.view((-1,) + (1,) * (g.ndim - 1)), 0.0, g)

    return hook


@dataclass
class _Pass:
    """The qpth calls of one solve and what each certified: the answers kept so far, per sample."""

    rs: RowSpace
    Q: Tensor
    q: Tensor
    G: Tensor
    h: Tensor
    fn: QPFunction
    rtol: float
    cert_tol: float
    certified: Tensor  # (B,) bool
    active: Tensor  # (B, k) bool
    lam: Tensor  # (B, k)
    z: Tensor  # (B, n), the kept answers (differentiable where certified)
    calls: list[tuple[tuple[Tensor, ...], Tensor]] = field(default_factory=list)  # (qpth inputs, used)

    def keep(self, todo: Tensor, z: Tensor, c: Tensor, A: Tensor, lm: Tensor) -> None:
        """Keep the answers `z` of the samples `todo` where `c` certifies them."""
        take = todo[c]
        self.z = self.z.index_copy(0, take, z[c])
        self.certified[take], self.active[take], self.lam[take] = True, A[c], lm[c]

    def attempt(self, kind: str, todo: Tensor, exact: Verdict | None = None) -> Tensor:
        """Solve the samples `todo` with one formulation; keep the certified answers. Returns z."""
        args, back = _formulate(kind, *(t[todo].contiguous() for t in (self.Q, self.q, self.G, self.h)))
        e = torch.empty(0, dtype=torch.float64, device=self.q.device)
        y = self.fn(*args, e, e)
        if y is None:  # qpth returns None when its first KKT factorisation fails (e.g. a zero row)
            y = torch.full(
                (todo.numel(), self.q.shape[1]), torch.nan, dtype=torch.float64, device=self.q.device
            )
        z = back(y)
        with torch.no_grad():
            if exact is None:
                Gd, hd = self.G.detach()[todo], self.h.detach()[todo]
                c, A, lm = _certify(self.rs.take(todo), z.detach(), Gd, hd, self.rtol, self.cert_tol)
            else:
                c, A, lm = _close_to(exact, z.detach(), self.cert_tol)
        self.keep(todo, z, c, A, lm)
        self.calls.append((args, c))
        return z


def solve_qpth(
    p: Problem,
    *,
    max_iter: int = 100,
    eps: float = 1e-14,
    not_improved_lim: int = 5,
    cert_tol: float = 1e-6,
    rtol: float = 1e-9,
) -> QPSolution:
    """The qpth backend on validated inputs (see the module docstring)."""
    B, n, k = p.B, p.n, p.k
    if k == 0:
        return unconstrained(p)
    dev = p.q.device
    if B == 0:
        none = torch.zeros(0, dtype=torch.bool, device=dev)
        empty = torch.zeros(0, k, dtype=torch.bool, device=dev)
        return finish(p, p.q.new_zeros(0, n), none, p.q.new_zeros(0, k), empty, none)
    with torch.no_grad():
        rs = row_space(p)  # raises ValueError if Q is not positive definite
    # imported here, not at the top: qpth imports cvxpy (and through it scipy.signal), about 1 s of every
    # process's start (`python -X importtime`), for a backend only the comparisons and tests choose
    from qpth.qp import QPFunction

    fn = QPFunction(eps=eps, verbose=-1, notImprovedLim=not_improved_lim, maxIter=max_iter, check_Q_spd=True)
    f64 = {"dtype": torch.float64, "device": dev}
    run = _Pass(
        rs,
        *(t.to(torch.float64) for t in (p.Q, p.q, p.G, p.h)),
        fn,
        rtol,
        cert_tol,
        certified=torch.zeros(B, dtype=torch.bool, device=dev),
        active=torch.zeros(B, k, dtype=torch.bool, device=dev),
        lam=torch.zeros(B, k, **f64),
        z=torch.zeros(B, n, **f64),
    )
    first_z = run.attempt(_FORMULATIONS[0], torch.arange(B, device=dev))
    feasible, fallback = _screen_and_retry(run, first_z)
    z_out, active, use_first = _settle_uncertified(run, first_z, feasible, fallback)
    # Zero every gradient qpth returns for a sample whose answer is not used.
    run.calls[0] = (run.calls[0][0], run.calls[0][1] | use_first)
    for args, used in run.calls:
        for t in args:
            if t.requires_grad:
                t.register_hook(_zero_where(~used))
    return finish(p, z_out.to(p.q.dtype), feasible, run.lam.to(p.q.dtype), active, run.certified)


def _screen_and_retry(run: _Pass, first_z: Tensor) -> tuple[Tensor, Tensor]:
    """Classify the samples qpth's first pass left uncertified; retry the feasible ones on rescaled problems.

    One infeasible sample poisons qpth's whole batch (its step length is a batch-wide maximum, so a
    diverging sample's NaN reaches every sample). The uncertified samples are solved by the exact backend's
    selection: infeasible ones are flagged and not retried; for the others its verified solution is the
    reference the answers are certified against (rows that are dependent, e.g. duplicated, defeat the
    near-active-set certificate but not this one). Returns `feasible (B,)` and, for samples never
    certified, a finite fallback point `(B, n)`.
    """
    B, n = first_z.shape
    dev = first_z.device
    feasible = torch.ones(B, dtype=torch.bool, device=dev)
    fallback = torch.zeros(B, n, dtype=torch.float64, device=dev)
    todo = (~run.certified).nonzero().squeeze(-1)
    if todo.numel() == 0:
        return feasible, fallback
    k = run.G.shape[1]
    with torch.no_grad():
        sub = run.rs.take(todo)
        idx, mask, f_sub, o_sub = select_active_set(sub, run.G.detach()[todo], rtol=run.rtol)
        A_sub = torch.zeros(todo.numel(), k, dtype=torch.int64, device=dev)
        A_sub = A_sub.scatter_add_(1, idx, mask.to(torch.int64)) > 0
        exact = verify(sub, A_sub, run.rtol)
        exact = Verdict(exact.valid & o_sub, exact.primal_feasible, exact.lam, exact.z)
        c, A, lm = _close_to(exact, first_z.detach()[todo], run.cert_tol)
        fallback[todo] = torch.where(f_sub.unsqueeze(-1), exact.z, sub.z0)
    run.keep(todo, first_z[todo], c, A, lm)
    run.calls[0] = (run.calls[0][0], run.calls[0][1].index_fill(0, todo[c], True))
    feasible[todo] = f_sub
    retry = f_sub & ~c
    todo, exact = todo[retry], _take_verdict(exact, retry)
    for kind in _FORMULATIONS[1:]:
        if todo.numel() == 0:
            break
        run.attempt(kind, todo, exact)
        left = ~run.certified[todo]
        todo, exact = todo[left], _take_verdict(exact, left)
    return feasible, fallback


def _settle_uncertified(
    run: _Pass, first_z: Tensor, feasible: Tensor, fallback: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Samples never certified keep qpth's first answer where it is finite, else the fallback point.

    Returns `z (B, n)`, `active (B, k)` and `use_first (B,)` (the samples answered by the first pass).
    """
    rs = run.rs
    with torch.no_grad():
        rest = ~run.certified
        finite = torch.isfinite(first_z.detach()).all(-1)
        use_first = rest & finite & feasible
        zf = torch.where(finite.unsqueeze(-1), first_z.detach(), fallback)
        slack = (run.G.detach() @ zf.unsqueeze(-1)).squeeze(-1) - run.h.detach()
        near = slack * rs.s >= -10.0 * run.cert_tol * (rs.z0n.unsqueeze(-1) + rs.habs)
        active = torch.where(rest.unsqueeze(-1), near & use_first.unsqueeze(-1), run.active)
    z_out = torch.where(use_first.unsqueeze(-1), first_z, run.z)
    z_out = torch.where((rest & ~use_first).unsqueeze(-1), zf, z_out)
    return z_out, active, use_first
