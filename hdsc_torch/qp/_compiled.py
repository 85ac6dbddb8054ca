"""The exact backend as fixed-shape programs: `solve(..., compile=True)`.

The eager exact backend (`_exact.solve_exact`) gathers the samples that need more work, factors masked
`k × k` matrices with LAPACK and branches on the host at every step: right for any batch, but at the
sizes the safety layer poses (n ≤ 4, up to about 12 rows) its time is the overhead of a few hundred small
operations. Here the same selection is written as tensor code of fixed shapes, so that `torch.compile`
makes one program of it per batch shape and row structure:

* the **row space** (`z₀ = −Q⁻¹q`, `M̂`, `r̂`, the row scales; `_rowspace`), with `Q⁻¹` from an unrolled
  LDLᵀ of the `n × n` objective, whose pivots also give the positive-definiteness test;
* **enumeration on a fixed candidate list** (`_exact.enumerate_dual_kernel_t`, the dual-feasible candidate
  of greatest objective) when the problem's structure leaves at most `COMPILED_ENUMERATION_MAX_SETS`
  candidate sets;
* otherwise the **dual active-set method** (Goldfarb & Idnani, as `_exact._dual_active_set`) on
  `s = min(n, k)` *slots*: the active set is a list of at most `s` row indices with its `s × s` matrix
  `M̂_AA` (identity rows in free slots), solved by the unrolled LDLᵀ (`_exact.ldl_solve_pivots`); every
  sample still running takes one step per iteration, inside `torch.while_loop` (the loop body is compiled
  once; the loop ends when no sample runs, or after `max_iter` steps), from the best dual-feasible set
  of at most two rows (a 2-slot enumeration) rather than from `λ = 0`, which shortens the loop; once at
  most an eighth of the batch still runs, those samples are gathered and finish in a second loop of that
  size (each sample's steps depend on its own data only, so the answer is the same).

Both then verify the chosen set (its multipliers solved again; primal and dual feasibility with the
tolerances of `_rowspace`). Samples that do not verify (in the enumeration: the infeasible ones, and rare
rounding ties), or whose dual method stopped on a numerical failure or the iteration limit, are repaired
after the program by the eager backend's full enumeration of those samples: every answer passes the
eager backend's KKT test (where the active set is not unique, the two may hold different valid sets).
A second program does the differentiable solve on the chosen set, the eager backend's KKT solve
(`_exact._kkt_solve`, one LU of the `(n + s)` KKT systems: the range-space solve is 10–100× less accurate,
docs/devnotes/closed_loop.md §17), so the gradients are the same implicit-function gradients.

Host synchronisations: the input checks (`_common.validate`), the problem's structure (one program, one
transfer), and one transfer of two flags after the selection: whether some sample needs the repair, and
whether some `Q` is not positive definite (then `ValueError`, naming the samples, as the eager backend).
`fullgraph=True`: a graph break is an error, never a silent eager stretch.

`solve_compiled(..., eager=True)` runs the same functions without inductor (`torch.while_loop` is then
traced by dynamo and run as a Python loop): the reference the tests hold the compiled programs to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch._higher_order_ops.while_loop import while_loop

from hdsc_torch._compile import allow_programs_per_function, silence_torch_deprecation

from ._common import Problem, QPSolution, check_pd, finish, unconstrained
from ._exact import (
    Method,
    _candidate_list,
    _kkt_solve,
    _raw_count,
    _select_enumerate,
    _structure,
    _table,
    enumerate_dual_kernel_t,
    ldl_solve_pivots,
    solve_exact,
    structure_keys,
    structure_packed,
)
from ._rowspace import (
    LAMBDA_RTOL,
    PIVOT_REL,
    PIVOT_TOL,
    ZERO_ROW_TOL,
    row_space,
)

__all__ = ["COMPILED_ENUMERATION_MAX_SETS", "solve_compiled"]

#: Enumerate (rather than run the dual method) in a compiled program when at most this many candidate
#: sets remain after structural pruning. Measured (`benchmarks/qp.py --sweep`, safety-shaped, B = 1024,
#: forward + backward, 1 thread, both compiled): the enumeration is 2.2–2.6× faster at 54–130 sets, 1.2×
#: at 212 (n = 4, 10 rows), and the dual method 1.3× faster at 404 (n = 4, 12 rows).
COMPILED_ENUMERATION_MAX_SETS = 250

#: The repair enumerates the samples the program could not verify when at most this many sets remain
#: (as the eager backend's `REPAIR_MAX_SETS`).
_REPAIR_MAX_SETS = 50_000


@dataclass(frozen=True)
class _RowSpaceT:
    """`_rowspace.RowSpace`'s quantities with the batch last (float64, no gradients)."""

    M: Tensor  # (k, k, B) M̂
    r: Tensor  # (k, B) r̂
    habs: Tensor  # (k, B) |ĥ|
    z0n: Tensor  # (B,) ‖z₀‖_Q
    zero_row: Tensor  # (k, B) bool
    zero_infeasible: Tensor  # (B,) bool


def _row_space_t(Qt: Tensor, qt: Tensor, Gt: Tensor, ht: Tensor) -> tuple[_RowSpaceT, Tensor]:
    """`_rowspace.row_space_unchecked` with the batch last, and whether each `Q` is positive definite:

        z₀ = −Q⁻¹q,  M = G Q⁻¹ Gᵀ,  r = G z₀ − h,  then rows normalised to unit `Q⁻¹`-norm,

    from contiguous batch-last inputs `Qt (n, n, B)`, `qt (n, B)`, `Gt (k, n, B)`, `ht (k, B)`.

    The batch is the last dimension, the layout of the enumeration kernel and of the dual loop: there
    every per-sample scalar (a pivot, a step length) is a contiguous `(B,)` row, which the compiled C++
    vectorises across samples (with the batch first, inductor loops over the samples and vectorises only
    the short row dimension: the dual loop's step measured 1.2–1.4 ms against 0.9 ms at n = 4, 12 rows,
    batch 1,024). The inputs arrive transposed (`solve_compiled` does it, eagerly): inductor lays out a
    program's loops by its inputs' strides, and from batch-first inputs it computed `M̂` with the batch
    outermost even through a `.contiguous()` copy (2.8 ms at n = 4, 12 rows, batch 1,024)."""
    Q_inv, pd = _spd_inverse_t(Qt)  # (n, n, B)
    n = Qt.shape[0]
    # the products over the n columns as unrolled sums of elementwise terms, for every n: no reduction
    # whose loop inductor could move innermost
    W = _contract_t([Q_inv[:, t].unsqueeze(1) for t in range(n)], [Gt[:, t].unsqueeze(0) for t in range(n)])
    # W (n, k, B) = Q⁻¹Gᵀ, then M (k, k, B) = G W
    M = _contract_t([Gt[:, t].unsqueeze(1) for t in range(n)], [W[t].unsqueeze(0) for t in range(n)])
    M = 0.5 * (M + M.transpose(0, 1))
    z0 = -_contract_t([Q_inv[:, t] for t in range(n)], [qt[t] for t in range(n)])  # (n, B)
    r = _contract_t([Gt[:, t] for t in range(n)], [z0[t] for t in range(n)]) - ht  # (k, B)
    d = M.diagonal(dim1=0, dim2=1).T  # (k, B)
    zero_row = ~(d > ZERO_ROW_TOL)
    sc = torch.where(zero_row, 0.0, d.clamp_min(ZERO_ROW_TOL).rsqrt())
    rs = _RowSpaceT(
        M=M * sc.unsqueeze(1) * sc.unsqueeze(0),
        r=r * sc,
        habs=(ht * sc).abs(),
        z0n=(-(qt * z0).sum(0)).clamp_min(0.0).sqrt(),
        zero_row=zero_row,
        zero_infeasible=(zero_row & (ht < 0)).any(0),
    )
    return rs, pd


def _contract_t(a: list[Tensor], b: list[Tensor]) -> Tensor:
    """Σ_t a[t] · b[t] (broadcast), summed term by term in order."""
    out = a[0] * b[0]
    for at, bt in zip(a[1:], b[1:], strict=True):
        out = out + at * bt
    return out


def _spd_inverse_t(Q: Tensor) -> tuple[Tensor, Tensor]:
    """`(Q⁻¹, positive definite (B,))` of symmetric `Q (n, n, B)` (batch last). For `n ≤ 6` an unrolled
    LDLᵀ, elementwise (LAPACK's batched Cholesky and inverse of 1,024 tiny matrices cost about 0.4 ms,
    mostly per-matrix overhead); its pivots are not clamped, since `Q` is in the user's units: `Q` is
    positive definite when every pivot is (`torch.linalg.cholesky`'s test). Larger `n`: LAPACK."""
    n = Q.shape[0]
    if n > 6:
        Qb = Q.permute(2, 0, 1)
        L, info = torch.linalg.cholesky_ex(Qb)
        pd = info == 0
        eye = torch.eye(n, dtype=Q.dtype, device=Q.device)
        return torch.cholesky_inverse(torch.where(pd.view(-1, 1, 1), L, eye)).permute(1, 2, 0), pd
    low: list[list[Tensor]] = [[Q[0, 0]] * n for _ in range(n)]
    d: list[Tensor] = []
    pd: Tensor | None = None
    for j in range(n):
        dj = Q[j, j]
        for t in range(j):
            dj = dj - low[j][t] * low[j][t] * d[t]
        pd = dj > 0 if pd is None else pd & (dj > 0)
        dj = torch.where(dj > 0, dj, 1.0)  # finite values where Q is not positive definite
        d.append(dj)
        for i in range(j + 1, n):
            v = Q[i, j]
            for t in range(j):
                v = v - low[i][t] * low[j][t] * d[t]
            low[i][j] = v / dj
    # X = L⁻¹ (unit lower triangular), then Q⁻¹ = Xᵀ D⁻¹ X
    x: list[list[Tensor]] = [[Q[0, 0]] * n for _ in range(n)]
    for i in range(n):
        for j in range(i):
            v = -low[i][j]
            for t in range(j + 1, i):
                v = v - low[i][t] * x[t][j]
            x[i][j] = v
    inv: list[list[Tensor]] = [[Q[0, 0]] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            v = 1.0 / d[j] if i == j else x[j][i] / d[j]
            for t in range(j + 1, n):
                v = v + x[t][i] * x[t][j] / d[t]
            inv[i][j] = inv[j][i] = v
    assert pd is not None
    return torch.stack([torch.stack(row, 0) for row in inv], 0), pd


def _slot_matrix(Mflat: Tensor, slot: Tensor, k: int) -> list[list[Tensor]]:
    """`M̂_AA` of the sets in `slot (s, B)` as `s × s` entries `(B,)`, identity rows in free slots."""
    s = slot.shape[0]
    fm = (slot < k).to(Mflat.dtype)
    si = slot.clamp(max=k - 1)
    ent = [[Mflat.gather(0, (si[i] * k + si[j]).unsqueeze(0)).squeeze(0) for j in range(s)] for i in range(s)]
    return [
        [ent[i][j] * fm[i] * fm[j] + (1.0 - fm[i] if i == j else 0.0) for j in range(s)] for i in range(s)
    ]


def _verify_t(rs: _RowSpaceT, slot: Tensor, rtol: float) -> tuple[Tensor, Tensor]:
    """The KKT test of the sets in `slot (s, B)` (the dummy `k` in free slots): their multipliers solved
    again, primal and dual feasibility with `_rowspace`'s tolerances. Returns `(primal_feasible, valid)`."""
    M, r = rs.M, rs.r
    k, B = r.shape
    s = slot.shape[0]
    real = slot < k
    fm = real.to(M.dtype)
    si = slot.clamp(max=k - 1)
    rA = r.gather(0, si) * fm
    lam, ok, _ = ldl_solve_pivots(_slot_matrix(M.reshape(k * k, B), slot, k), [rA[i] for i in range(s)])
    lam_t = torch.stack(lam, 0) * fm  # (s, B)
    slack = r
    for i in range(s):  # r − M̂_{:,A} λ̂_A
        slack = slack - M.gather(1, si[i].view(1, 1, B).expand(k, 1, B)).squeeze(1) * lam_t[i]
    lam1 = lam_t.abs().sum(0)
    tol = rtol * (rs.z0n + rs.habs) + LAMBDA_RTOL * lam1
    pfeas = ok & ~((slack - tol).masked_fill(rs.zero_row, -math.inf) > 0).any(0)
    bound = rtol * (rs.z0n + (rs.habs.gather(0, si) * fm).sum(0)) + LAMBDA_RTOL * lam1
    dfeas = ((lam_t >= -bound) | ~real).all(0)
    return pfeas, pfeas & dfeas


#: the dual method's compacted tail: once at most B // `_TAIL_FRACTION` samples still run, they are gathered
#: into a batch of that size and finish there. At n = 4, 12 rows, batch 1,024 (the sweep's instances) the
#: running samples fall 1,024 → 659 → 316 → 208 → 111 → 45 → 16 → 5 → 2 → 0 over the 9 iterations, and every
#: iteration of the whole batch costs the same: the last five run on 128 samples instead
#: (docs/devnotes/closed_loop.md §21).
_TAIL_FRACTION = 8
#: batches below this many samples run one loop (a tail of a few samples saves nothing)
_TAIL_MIN_BATCH = 64
#: the dual method starts from the best dual-feasible set of at most this many rows (an enumeration of those
#: sets); at n = 4, 12 rows, batch 1,024, forward + backward, 2 threads, interleaved: 15.44 ms from one row,
#: 15.81 from two, 34.55 from three (the 3-slot enumeration of 266 sets costs more than the steps it saves)
_DUAL_START_ROWS = 2


def _dual_slots(
    rs: _RowSpaceT, support: Tensor, slots: int, rtol: float, max_iter: int, start: Tensor, lam0: Tensor
) -> tuple[Tensor, Tensor]:
    """Goldfarb–Idnani in the row space, every sample one step per iteration, as fixed-shape tensor code.

    The algorithm, tolerances and tests are `_exact._dual_active_set`'s: from `λ = 0` add the most violated
    row `p`, raising `λ_p` by `t` along `dλ_A = −M̂_AA⁻¹ M̂_Ap` until row `p` holds (full step) or some
    `λ_j` reaches 0 (partial step, `j` leaves); a dependent `p` with no multiplier to decrease certifies
    infeasibility. Here the active set is also kept as `slot (s, B)`, its row indices (the dummy `k` in
    free slots), with `M̂_AA (s, s, B)` (identity rows in free slots), updated as rows enter and leave,
    and `M̂_AA⁻¹ M̂_Ap` is its unrolled LDLᵀ. The slacks `r̂ − M̂λ̂` are carried too: a step `t` changes
    them by `−t M̂(dλ + e_p)`, the product the step test needs anyway. The chosen set is verified afresh
    afterwards (`_verify_t`), so that rounding in these updates cannot pass a wrong set.

    The method starts from `start (w, B)`, a set of at most `w ≤ s` rows per sample (the dummy `k` in
    free entries) with its multipliers `lam0 (w, B)`: a dual-feasible set whose iterate holds its rows with
    equality, as every iterate of the method does (`_select_program` takes the best such set of at most
    two rows from an enumeration). From there a sample needs only the steps its remaining rows need, and
    the loop, which runs as long as its slowest sample, is shorter: at n = 4, 12 rows, batch 1,024 (the
    sweep's instances) 9 iterations instead of 12, and 45 samples unfinished after 5 instead of 321.

    Each sample's steps depend on its own data only, so the loop runs in two stages of fixed shapes: the
    whole batch while more than `B // _TAIL_FRACTION` samples run, then those samples (and finished ones
    to fill the tail's size, whose slots and status a step leaves as they are), gathered, until none runs.
    Both stages share the iteration count `max_iter`.

    `support (k, n)`: 1 where a row has a non-zero column in some sample. Returns `(slot (s, B) long,
    status (B,) int8)`: 1 optimal, 2 infeasible (certified), 3 numerical failure or iteration limit."""
    M, r = rs.M, rs.r
    k, B = r.shape
    dev, dt = r.device, r.dtype
    s = slots
    tau0 = rtol * (rs.z0n.unsqueeze(0) + rs.habs)
    w = start.shape[0]
    slot0 = torch.cat([start, torch.full((s - w, B), k, dtype=torch.int64, device=dev)], 0)
    real0 = (start < k).to(dt)
    lam_start = M.new_zeros(k + 1, B).scatter_add(0, start, lam0.clamp_min(0.0) * real0)[:k]
    A0 = M.new_zeros(k + 1, B).scatter_add(0, start, real0)[:k] > 0
    maa0 = _slot_matrix(M.reshape(k * k, B), slot0, k)
    state = (
        torch.zeros((), dtype=torch.int64, device=dev),
        A0,
        lam_start,
        r - (M * lam_start.unsqueeze(0)).sum(1),
        torch.full((B,), -1, dtype=torch.int64, device=dev),
        torch.zeros(B, dtype=torch.int8, device=dev),
        slot0,
        torch.stack([torch.stack(row, 0) for row in maa0], 0),
    )
    tail = B // _TAIL_FRACTION if B >= _TAIL_MIN_BATCH else 0
    cond, body = _dual_step(M, tau0, rs.zero_row, support, s, max_iter, more_than=tail)
    state = while_loop(cond, body, state)
    if tail:
        # the running samples first (a stable order: finished samples fill the rest of the tail)
        sub = torch.argsort((state[5] != 0).to(torch.int8), stable=True)[:tail]
        cond_t, body_t = _dual_step(
            M.index_select(2, sub),
            tau0.index_select(1, sub),
            rs.zero_row.index_select(1, sub),
            support,
            s,
            max_iter,
            more_than=0,
        )
        it, *per_sample = state  # the batch is the last dimension of every per-sample carry
        sub_state = (it, *(t.index_select(t.dim() - 1, sub) for t in per_sample))
        out = while_loop(cond_t, body_t, sub_state)
        slot = state[6].index_copy(1, sub, out[6])
        status = state[5].index_copy(0, sub, out[5])
    else:
        slot, status = state[6], state[5]
    return slot, torch.where(status == 0, 3, status).to(torch.int8)


def _dual_step(
    M: Tensor, tau0: Tensor, blocked: Tensor, support: Tensor, s: int, max_iter: int, more_than: int
):
    """`while_loop`'s `(cond, body)` of `_dual_slots` on the samples of `M (k, k, B)`, `tau0 (k, B)` and
    `blocked (k, B)` (the rows that are zero in a sample): the loop goes on while fewer than `max_iter`
    steps were taken and more than `more_than` samples still run."""
    k, B = M.shape[1], M.shape[2]
    dev, dt = M.device, M.dtype
    inf = torch.tensor(math.inf, dtype=dt, device=dev)
    ar_s = torch.arange(s, device=dev).unsqueeze(-1)
    ar_k = torch.arange(k, device=dev).unsqueeze(-1)
    eye_s = torch.eye(s, dtype=dt, device=dev).unsqueeze(-1)

    def cond(it, A, lam, slack, p, status, slot, MAA):
        return (it < max_iter) & ((status == 0).sum() > more_than)

    def body(it, A, lam, slack, p, status, slot, MAA):
        run = status == 0
        Mflat = M.reshape(k * k, B)
        # 1. the most violated row where no row is being added
        tau = tau0 + LAMBDA_RTOL * lam.abs().sum(0, keepdim=True)
        need = p < 0
        vmax, vi = (slack - tau).masked_fill(A | blocked, -math.inf).max(0)
        optimal = need & ~(vmax > 0)
        p = torch.where(need, vi, p)
        onep = (ar_k == p.unsqueeze(0)).to(dt)  # (k, B)
        # 2. step directions for raising λ_p by t: dλ_A = −M̂_AA⁻¹ M̂_Ap on the slots
        real = slot < k
        fm = real.to(dt)
        mpA = Mflat.gather(0, slot.clamp(max=k - 1) * k + p.unsqueeze(0)) * fm  # (s, B)
        y, ok, dmin = ldl_solve_pivots(
            [[MAA[i, j] for j in range(s)] for i in range(s)], [mpA[i] for i in range(s)]
        )
        dls = -torch.stack(y, 0) * fm  # (s, B)
        v = M.new_zeros(k + 1, B).scatter_add(0, slot, dls)[:k] + onep  # dλ + e_p
        gd = -(M * v.unsqueeze(0)).sum(1)  # the slacks' change per unit t
        c = -(gd * onep).sum(0)  # the pivot row p would have after A
        sp = (slack * onep).sum(0)
        # 3. full step (row p becomes active) or partial step (some λ_j reaches 0); the tests of
        # `_dual_active_set` (identity slots have pivot 1)
        nA = A.sum(0)
        sup = support.unsqueeze(-1)  # (k, n, 1)
        cols = ((A.to(dt).unsqueeze(1) * sup).sum(0) + (onep.unsqueeze(1) * sup).sum(0) > 0).sum(0)
        can_full = (c > PIVOT_TOL) & (c * dmin.clamp_max(1.0) > PIVOT_REL) & (cols > nA) & (nA < s)
        t1 = torch.where(can_full, sp.clamp_min(0.0) / c.clamp_min(PIVOT_TOL), inf)
        ratio = torch.where(A & (v < 0), lam / (-v).clamp_min(1e-300), inf)
        t2, j = ratio.min(0)
        failed = ~ok & ~optimal
        infeasible = ~can_full & torch.isinf(t2) & ~optimal & ~failed
        moving = run & ~(optimal | infeasible | failed)
        t = torch.where(moving, torch.minimum(t1, t2), 0.0)
        full = moving & (t1 <= t2)
        drop = moving & ~full
        onej = (ar_k == j.unsqueeze(0)) & drop.unsqueeze(0)
        lam = (lam + t.unsqueeze(0) * v).masked_fill(onej, 0.0).clamp_min(0.0)
        slack = slack + t.unsqueeze(0) * gd
        A = (A | ((onep > 0) & full.unsqueeze(0))) & ~onej
        # the slots: p enters the first free slot (one exists where a full step is taken), j leaves its own
        first_free = (~real).to(torch.int64).argmax(0)
        enter = (ar_s == first_free.unsqueeze(0)) & full.unsqueeze(0)  # (s, B)
        new_row = torch.where(
            ar_s == first_free.unsqueeze(0), Mflat.gather(0, (p * (k + 1)).unsqueeze(0)), mpA
        )
        MAA = torch.where(enter.unsqueeze(1), new_row.unsqueeze(0), MAA)
        MAA = torch.where(enter.unsqueeze(0), new_row.unsqueeze(1), MAA)
        leave = (slot == j.unsqueeze(0)) & drop.unsqueeze(0)
        MAA = torch.where(leave.unsqueeze(1) | leave.unsqueeze(0), eye_s, MAA)
        slot = torch.where(enter, p.unsqueeze(0), slot)
        slot = torch.where(leave, k, slot)
        p = torch.where(full, -1, p)
        new = torch.where(optimal, 1, torch.where(infeasible, 2, torch.where(failed, 3, 0)))
        status = torch.where(run, new.to(torch.int8), status)
        return it + 1, A, lam, slack, p, status, slot, MAA

    return cond, body


def _select_program(
    Qt: Tensor,
    qt: Tensor,
    Gt: Tensor,
    ht: Tensor,
    rows: Tensor,
    mflat: Tensor,
    vflat: Tensor,
    support: Tensor,
    rtol: float,
    max_iter: int,
    dual: bool,
    counts: tuple[int, ...] = (),
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The selection (float64, no gradients) from the batch-last problem (`_row_space_t`): `(slot (B, s),
    feasible, optimal, redo, flags)`.

    Without `dual`: the dual-feasible candidate of greatest objective of the candidate table (`rows`,
    every candidate set; `counts`: its sets of each size, `_exact._Table.counts`). With `dual`: the dual
    method on slots (`support (k, n)`), started from the table's best candidate (`rows`: the sets of at
    most two rows). `redo`: the samples the repair must enumerate. `flags (2,)`: whether any sample
    needs the repair and whether some sample's `Q` is not positive definite (one host transfer for
    both)."""
    k, n = ht.shape[0], qt.shape[0]
    rs, pd = _row_space_t(Qt, qt, Gt, ht)
    Mt = rs.M.reshape(k * k, -1)
    chosen, lam = enumerate_dual_kernel_t(
        Mt, rs.r, rs.habs, rs.z0n, mflat, vflat, rows.shape[0], rtol, counts
    )
    if not dual:
        slot = rows[chosen].T
        pfeas, valid = _verify_t(rs, slot, rtol)
        redo = ~valid
        feasible = valid
    else:
        slot, status = _dual_slots(rs, support, min(n, k), rtol, max_iter, rows[chosen].T, lam.T)
        pfeas, valid = _verify_t(rs, slot, rtol)
        redo = ((status == 1) & ~valid) | (status == 3)
        feasible = (status == 1) & pfeas
        valid = (status == 1) & valid
    feasible = feasible & ~rs.zero_infeasible
    flags = torch.stack([(redo & pd).any(), ~pd.all()])
    return slot.T, feasible, valid & feasible, redo & pd, flags


def _kkt_program(
    Q: Tensor, q: Tensor, G: Tensor, h: Tensor, idx: Tensor, mask: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Differentiable `z` on the chosen sets by the eager backend's KKT solve (`_exact._kkt_solve`: LU of
    the `(n + s)` KKT matrix, more accurate than the row space's normal equations when rows are nearly
    parallel), with the multipliers `(B, k)` (detached) and the active rows `(B, k)`."""
    B, k = h.shape
    z, lamA = _kkt_solve(Problem(Q, q, G, h), idx, mask)
    lamA = lamA.detach() * mask
    multipliers = torch.zeros(B, k, dtype=q.dtype, device=q.device).scatter_add(1, idx, lamA)
    active = (
        torch.zeros(B, k, dtype=torch.int64, device=q.device).scatter_add(1, idx, mask.to(torch.int64)) > 0
    )
    return z, multipliers.clamp_min(0.0), active


_PROGRAMS: dict[str, object] = {}


def _select_dual_program(*args) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """`_select_program` for the dual method (`dual=True` among `args`): a code object of its own, so
    that it is compiled with `_SELECT_DUAL_OPTIONS`."""
    return _select_program(*args)


_FUNCTIONS = {
    "select": _select_program,
    "select_dual": _select_dual_program,
    "kkt": _kkt_program,
    "structure": structure_packed,
}

#: inductor's options for the dual method's selection: materialise an intermediate once it is read twice
#: or holds 10 operations (inductor's CPU defaults: 4 reads, 50 operations, 12 accumulated reads), rather
#: than recompute it inside each consumer: the loop's step reads its pivots and directions many times. At
#: n = 4, 12 rows, batch 1,024 the selection took 15.05 ms against 21.58 ms with the defaults (interleaved,
#: one process, the same sets chosen). The enumeration keeps the defaults: with these options its 212
#: sets at n = 4, 10 rows took 36.7 ms against 18.4 for the dual method, where the defaults make it the
#: faster (docs/devnotes/closed_loop.md §18).
_SELECT_DUAL_OPTIONS = {
    "realize_cpu_opcount_threshold": 10,
    "realize_reads_threshold": 2,
    "realize_cpu_acc_reads_threshold": 4,
}


def _program(name: str, eager: bool):
    """`_select_program`, `_kkt_program` or `_exact.structure_packed`, through `torch.compile` (fixed
    shapes, one graph) unless `eager`. Every problem shape, structure and gradient mode is a program of
    the same code object (`allow_programs_per_function`)."""
    if eager:
        return _FUNCTIONS[name]
    if name not in _PROGRAMS:
        allow_programs_per_function()
        silence_torch_deprecation()
        options = _SELECT_DUAL_OPTIONS if name == "select_dual" else None
        _PROGRAMS[name] = torch.compile(_FUNCTIONS[name], dynamic=False, fullgraph=True, options=options)
    return _PROGRAMS[name]


def solve_compiled(
    p: Problem,
    *,
    method: Method = "auto",
    rtol: float = 1e-9,
    max_iter: int | None = None,
    eager: bool = False,
) -> QPSolution:
    """The exact backend as compiled fixed-shape programs (see the module docstring). `eager=True` runs the
    same functions without inductor: the reference the tests hold the programs to."""
    B, n, k = p.B, p.n, p.k
    if k == 0 or B == 0:
        return solve_exact(p, rtol=rtol) if k else unconstrained(p)
    dev = p.q.device
    with torch.no_grad():
        Q, q, G, h = (t.detach().to(torch.float64) for t in (p.Q, p.q, p.G, p.h))
        support, pairs = structure_keys(_program("structure", eager)(G).tolist(), k)
        slots = min(n, k)
        sets = None
        if method == "enumerate" or (
            method == "auto" and _raw_count(k, n) <= 64 * COMPILED_ENUMERATION_MAX_SETS
        ):
            sets = _candidate_list(k, n, support, pairs)
            if method == "auto" and len(sets) > COMPILED_ENUMERATION_MAX_SETS:
                sets = None
        dual = sets is None
        if dual:  # the dual method's start: the best set of at most two rows
            sets = _candidate_list(k, n, support, pairs, _DUAL_START_ROWS)
        tb = _table(sets, k, min(_DUAL_START_ROWS, slots) if dual else slots, dev)
        sup = (G != 0).any(0).to(torch.float64)
        iters = max_iter if max_iter is not None else 10 * (k + n) + 20
        select = _program("select_dual" if dual else "select", eager)
        # batch last, transposed here rather than inside the program (see `_row_space_t`)
        Qt, Gt = Q.permute(1, 2, 0).contiguous(), G.permute(1, 2, 0).contiguous()
        qt, ht = q.T.contiguous(), h.T.contiguous()
        args = (Qt, qt, Gt, ht, tb.rows, tb.mflat, tb.vflat, sup, rtol, iters, dual, tb.counts)
        slot, feasible, optimal, redo, flags = select(*args)
        any_redo, not_pd = flags.tolist()
        if not_pd:
            _, info = torch.linalg.cholesky_ex(Q)
            check_pd(info)  # raises, naming the samples
    if not_pd:  # LAPACK's Cholesky passed a Q whose unrolled pivots were not all positive (a borderline
        # matrix): the eager backend, which factors with LAPACK, answers instead
        return solve_exact(p, method=method, rtol=rtol, max_iter=max_iter)
    with torch.no_grad():
        idx, mask = slot.clamp(max=k - 1), slot < k
        if any_redo:  # the eager backend's repair, on the samples that need it
            sub = redo.nonzero().squeeze(-1)
            if _raw_count(k, n) <= 64 * _REPAIR_MAX_SETS:
                sp, pr = _structure(G[sub])
                rep = _candidate_list(k, n, sp, pr)
                if len(rep) <= _REPAIR_MAX_SETS:
                    part = row_space(Problem(Q[sub], q[sub], G[sub], h[sub]))
                    i2, m2, f2, o2 = _select_enumerate(part, rep, n, rtol)
                    idx, mask, feasible, optimal = (
                        idx.clone(),
                        mask.clone(),
                        feasible.clone(),
                        optimal.clone(),
                    )
                    idx[sub], mask[sub], feasible[sub], optimal[sub] = i2, m2, f2, o2
        idx = torch.where(mask, idx, 0)
    z, multipliers, active = _program("kkt", eager)(p.Q, p.q, p.G, p.h, idx, mask)
    return finish(p, z, feasible, multipliers, active, optimal)
