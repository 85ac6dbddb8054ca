"""The exact small-QP backend: find the active set without gradients, then one differentiable KKT solve.

## Problem and optimality

For each sample, `min ½ zᵀQz + qᵀz  s.t.  Gz ≤ h` with `Q ≻ 0`. The minimiser `z*` is unique, and there
are multipliers `λ ≥ 0` with

    Q z* + q + Gᵀλ = 0,      G z* ≤ h,      λᵢ (G z* − h)ᵢ = 0.

By Carathéodory's theorem the multipliers can be chosen supported on a set `A` of *linearly independent*
rows (`|A| ≤ n`), and then `z*` is the minimiser of the objective on the affine set `{G_A z = h_A}`.
So `z*` is found by inspecting active sets.

## Working in the row space

With `z₀ = −Q⁻¹q`, `M = G Q⁻¹ Gᵀ` and `r = G z₀ − h`, the minimiser on an active set `A` is
`M_AA λ_A = r_A`, `z_A = z₀ − Q⁻¹G_Aᵀ λ_A`, its row residuals are `r − M_{:,A} λ_A` and its objective
`f(z₀) + ½ λ_Aᵀ r_A`: the selection never forms `z`. Rows are normalised to unit `Q⁻¹`-norm, so that the
pivots of `M̂_AA` measure linear independence (a pivot below `1e-10` marks a set as dependent: invalid,
never NaN) and the tolerances are relative; rows with no authority at all (zero rows) never enter a set.
Details in `hdsc_torch.qp._rowspace`.

## Two ways to pick the active set (both under `torch.no_grad`, in float64)

* **Enumeration** (`method="enumerate"`): every set of at most `n` rows that is not structurally
  dependent (no matching of its rows to distinct non-zero columns, or two rows parallel in every sample,
  e.g. `u₁ ≤ 1` and `−u₁ ≤ 1`) is solved at once, for the whole batch, by an LDLᵀ factorisation unrolled
  into elementwise operations on `(S, B)` blocks (sets padded to `s = min(n, k)` slots with identity
  rows). The choice rests on weak duality: a candidate with `λ_A ≥ 0` (*dual feasible*) has objective
  `f(z_A) = g(λ_A) ≤ f*`, with equality only at the minimiser. So per sample the dual-feasible
  candidate of **greatest** objective is taken, and then tested for primal feasibility (`r̂ − M̂λ̂ ≤ τ`).
  Samples that fail the test (infeasible problems, or a rounding tie between two candidates) go through
  the full test of every candidate: the *valid* one (primal and dual feasible) of least objective;
  else the primal-feasible one of least objective (which is `z*` up to the tolerance, since every
  primal-feasible candidate has `f ≥ f*`); else the sample is infeasible.
* **Dual active-set method** (`method="dual"`): Goldfarb & Idnani (1983), the algorithm of `quadprog`,
  batched, in the row space. Starting from `z₀` (dual feasible, `A = ∅`) it adds the most violated row
  `p`, raising its multiplier `t = λ_p` along `dλ_A = −M_AA⁻¹M_Ap` until row `p` is satisfied (full
  step, `p` joins `A`) or some `λ_j` reaches 0 (partial step, `j` leaves `A`). Each full step strictly
  increases the dual objective, so it terminates without cycling; when the violated row depends on `A`
  (its pivot `M_pp − M_pA M_AA⁻¹ M_Ap` is negligible, or `A ∪ {p}` has fewer non-zero columns than rows)
  and no multiplier can decrease, the dual is unbounded: the sample is infeasible (a Farkas
  certificate). The result is verified like an enumeration candidate; a sample that fails verification
  or stops on a numerical failure is enumerated instead when that is affordable (`REPAIR_MAX_SETS`).

`method="auto"` (the default) enumerates when at most `ENUMERATION_MAX_SETS = 100` candidate sets remain
and uses the dual method otherwise. Measured (`benchmarks/qp.py`, forward, B = 1024, 1 thread, eager):
enumeration is faster up to about 60 sets (1.3–1.4× at 42–57 sets), the dual method from about 130
(1.25× at 130 sets, 1.7× at 163, 3× at 386); the crossover, interpolated, is near 100 sets. The
safety QP (n = 3, 6–9 rows) has 28–70 sets after pruning: it is always enumerated; n = 5 with 12 rows
(1,586 sets) is not. `solve(..., compile=True)` runs the same selection as fixed-shape compiled
programs instead (`hdsc_torch.qp._compiled`).

## The differentiable solve

On the chosen set (padded to `s = min(n, k)` slots, unused slots as identity rows) one batched solve of

    [ Q    G_Aᵀ ] [ z   ]   [ −q  ]
    [ G_A  0    ] [ λ_A ] = [ h_A ]

gives `z`; autograd through `torch.linalg.solve` is the implicit-function gradient of the KKT
conditions on that active set (exact where the active set is locally constant, i.e. strict
complementarity).

## Infeasible samples

`z` is the minimiser of the objective with the rows of some linearly independent set held with equality:
for enumeration the candidate whose largest normalised violation is least, for the dual method its last
iterate. It is finite, carries zero gradient, and has no optimality meaning.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import torch
from torch import Tensor

from hdsc_torch._config import check_option

from ._common import Problem, QPSolution, finish, unconstrained
from ._rowspace import (
    LAMBDA_RTOL,
    PIVOT_REL,
    PIVOT_TOL,
    RowSpace,
    masked_cholesky,
    row_space,
    row_space_unchecked,
    small_matmul,
    verify,
)

__all__ = ["ENUMERATION_MAX_SETS", "count_candidate_sets", "select_active_set", "solve_exact"]

#: Enumerate when at most this many candidate active sets remain after structural pruning (the measured
#: crossover with the dual method, see the module docstring).
ENUMERATION_MAX_SETS = 100

#: Elements per enumeration chunk (bounds the memory of the `(B, S, ·)` stacks).
_CHUNK_ELEMENTS = 1 << 22

#: `solve_fixed`: when at most this many samples fail to verify, the full test runs on this many samples
#: gathered from the batch (the failed ones among them) rather than on the whole batch.
FULL_TEST_SAMPLES = 32

Method = Literal["auto", "enumerate", "dual"]


# --------------------------------------------------------------------------------------------------------
# Candidate sets


def _structure(G: Tensor) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...]]:
    """Host-side keys of the batch's row structure: each row's column support (a bit mask of the columns
    that are non-zero in some sample) and the pairs of rows that are parallel in every sample.

    Only rows that are the same in every sample (box rows, say) are tested for parallelism: cheap, and
    sound (a pair is pruned only if it is dependent in every sample)."""
    with torch.no_grad():
        return structure_keys(structure_packed(G).tolist(), G.shape[1])


def structure_packed(G: Tensor) -> Tensor:
    """The tensor part of `_structure`, packed into one `(k + k²,)` int64 tensor for one host transfer
    (tensor code only, so that `hdsc_torch.qp._compiled` compiles it)."""
    n = G.shape[-1]
    nz = (G != 0).any(0)  # (k, n)
    weights = 2 ** torch.arange(n, device=G.device, dtype=torch.int64)
    support = (nz.to(torch.int64) * weights).sum(-1)  # (k,)
    G0 = G[0].to(torch.float64)
    const = (G[:1] == G).all(0).all(-1) & (G0.abs().sum(-1) > 0)  # (k,)
    Gn = G0 / G0.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    par = (small_matmul(Gn, Gn.T).abs() >= 1.0 - 1e-12) & const.unsqueeze(0) & const.unsqueeze(1)
    return torch.cat([support, torch.triu(par, diagonal=1).reshape(-1).to(torch.int64)])


def structure_keys(packed: list[int], k: int) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...]]:
    """`structure_packed`'s list → `(support, pairs)`, the keys of `_candidate_list`."""
    pairs = tuple((i, j) for i in range(k) for j in range(k) if packed[k + i * k + j])
    return tuple(packed[:k]), pairs


def _has_matching(rows: tuple[int, ...], support: tuple[int, ...], n: int) -> bool:
    """Whether the rows can be matched to distinct columns in their supports (structural rank)."""
    match: dict[int, int] = {}

    def augment(i: int, seen: set[int]) -> bool:
        for c in range(n):
            if support[i] >> c & 1 and c not in seen:
                seen.add(c)
                if c not in match or augment(match[c], seen):
                    match[c] = i
                    return True
        return False

    return all(augment(i, set()) for i in rows)


@lru_cache(maxsize=64)
def _candidate_list(
    k: int, n: int, support: tuple[int, ...], pairs: tuple[tuple[int, int], ...], max_size: int | None = None
) -> tuple[tuple[int, ...], ...]:
    """The candidate active sets, by size: no two rows of `pairs`, and a matching of the rows to distinct
    columns of their supports; at most `min(n, k)` rows, or `max_size`."""
    slots = min(n, k) if max_size is None else min(n, k, max_size)
    forbidden = set(pairs)
    out: list[tuple[int, ...]] = []
    for size in range(slots + 1):
        for rows in itertools.combinations(range(k), size):
            if any((a, b) in forbidden for a, b in itertools.combinations(rows, 2)):
                continue
            if _has_matching(rows, support, n):
                out.append(rows)
    return tuple(out)


def _raw_count(k: int, n: int) -> int:
    return sum(math.comb(k, s) for s in range(min(n, k) + 1))


def count_candidate_sets(G: Tensor) -> int:
    """Number of active sets the enumeration would solve for constraint matrices `G` `(B, k, n)`."""
    k, n = G.shape[-2], G.shape[-1]
    G3 = G if G.ndim == 3 else G.unsqueeze(0)
    support, pairs = _structure(G3)
    return len(_candidate_list(k, n, support, pairs))


@dataclass(frozen=True)
class _Table:
    """Index tensors of a candidate list, for `S` sets padded to `s` slots (dummy row index `k`)."""

    rows: Tensor  # (S, s) long, the rows of each set, padded with k
    mflat: Tensor  # (s·s·S,) long, into [M.flatten(), 1, 0]: M_AA of every set in (s, s, S) order
    vflat: Tensor  # (s·S,) long, into [v, 0]: v_A of every set in (s, S) order
    counts: tuple[int, ...] = ()  # sets of 0, 1, …, s rows, when the list is ordered by size (else empty)


_TABLES: dict[tuple, _Table] = {}


def _table(sets: tuple[tuple[int, ...], ...], k: int, slots: int, device: torch.device) -> _Table:
    key = (sets, k, slots, str(device))
    t = _TABLES.get(key)
    if t is None:
        rows = torch.tensor([list(c) + [k] * (slots - len(c)) for c in sets], dtype=torch.long).reshape(
            len(sets), slots
        )
        ri = rows.T.unsqueeze(1)  # (s, 1, S)
        rj = rows.T.unsqueeze(0)  # (1, s, S)
        real = (ri < k) & (rj < k)
        diag = torch.eye(slots, dtype=torch.bool).unsqueeze(-1)
        mflat = torch.where(real, ri * k + rj, torch.where(diag, k * k, k * k + 1))
        sizes = [len(c) for c in sets]
        ordered = all(a <= b for a, b in itertools.pairwise(sizes)) and max(sizes, default=0) <= slots
        t = _Table(
            rows=rows.to(device),
            mflat=mflat.reshape(-1).to(device),
            vflat=rows.T.reshape(-1).to(device),
            counts=tuple(sizes.count(z) for z in range(slots + 1)) if ordered else (),
        )
        if len(_TABLES) > 256:
            _TABLES.clear()
        _TABLES[key] = t
    return t


# --------------------------------------------------------------------------------------------------------
# Enumeration


def _ldl_solve(m: list[list[Tensor]], rhs: list[Tensor]) -> tuple[list[Tensor], Tensor]:
    """Unrolled LDLᵀ solve of `m x = rhs` for a symmetric `s × s` matrix of same-shape tensors.

    Returns the solution (a list of `s` tensors) and `ok`: False where a pivot is below `PIVOT_TOL` or
    below its rounding error (`PIVOT_REL`); there the pivot is clamped to `PIVOT_TOL`, so that the values
    stay finite. Only arithmetic and comparisons: no `torch.where`, which is about 15× slower than a
    multiplication on CPU."""
    x, ok, _ = ldl_solve_pivots(m, rhs)
    return x, ok


def ldl_solve_pivots(m: list[list[Tensor]], rhs: list[Tensor]) -> tuple[list[Tensor], Tensor, Tensor]:
    """`_ldl_solve`, and the least pivot `min_j d_j` (before clamping) as a third result."""
    s = len(rhs)
    low: list[list[Tensor]] = [[rhs[0]] * s for _ in range(s)]  # low[i][j] = L_ij, j < i
    ld: list[list[Tensor]] = [[rhs[0]] * s for _ in range(s)]  # ld[i][j] = L_ij d_j
    d: list[Tensor] = []
    ok: Tensor | None = None
    dmin: Tensor | None = None
    for j in range(s):
        dj = m[j][j]
        for t in range(j):
            dj = dj - low[j][t] * ld[j][t]
        if dmin is None:
            ok, dmin = dj > PIVOT_TOL, dj
        else:
            ok = ok & (dj > PIVOT_TOL) & (dj * dmin > PIVOT_REL)
            dmin = torch.minimum(dmin, dj)
        dj = dj.clamp_min(PIVOT_TOL)
        d.append(dj)
        for i in range(j + 1, s):
            v = m[i][j]
            for t in range(j):
                v = v - low[i][t] * ld[j][t]
            ld[i][j] = v
            low[i][j] = v / dj
    y: list[Tensor] = []
    for i in range(s):
        v = rhs[i]
        for t in range(i):
            v = v - low[i][t] * y[t]
        y.append(v)
    x: list[Tensor] = list(y)
    for i in reversed(range(s)):
        v = y[i] / d[i]
        for t in range(i + 1, s):
            v = v - low[t][i] * x[t]
        x[i] = v
    assert ok is not None and dmin is not None
    return x, ok, dmin


# the enumeration's size groups (`enumerate_dual_kernel_t`) drop a padded slot's relative pivot test, which
# every real pivot above PIVOT_TOL implies only while PIVOT_TOL > PIVOT_REL
assert PIVOT_TOL > PIVOT_REL


def _enumerate_dual_kernel(
    M: Tensor,
    r: Tensor,
    habs: Tensor,
    z0n: Tensor,
    mflat: Tensor,
    vflat: Tensor,
    S: int,
    rtol: float,
    counts: tuple[int, ...] = (),
) -> tuple[Tensor, Tensor]:
    """The dual-feasible candidate of greatest objective per sample.

    Works in a `(slots, slots, S, B)` layout (each entry of every candidate's `M̂_AA` a contiguous
    `(S, B)` block). Returns `(chosen (B,) long, λ̂ of the chosen set (B, s))`."""
    B, k = r.shape
    return enumerate_dual_kernel_t(M.reshape(B, k * k).T, r.T, habs.T, z0n, mflat, vflat, S, rtol, counts)


def enumerate_dual_kernel_t(
    Mt: Tensor,
    r: Tensor,
    habs: Tensor,
    z0n: Tensor,
    mflat: Tensor,
    vflat: Tensor,
    S: int,
    rtol: float,
    counts: tuple[int, ...] = (),
) -> tuple[Tensor, Tensor]:
    """`_enumerate_dual_kernel` on batch-last inputs: `Mt (k², B)` (M̂ flattened row-major) and
    `r, habs (k, B)`.

    For every candidate set A (padded to s slots with identity rows and r = 0): λ̂_A = M̂_AA⁻¹ r̂_A by the
    unrolled LDLᵀ, dual feasible when its pivots pass and min λ̂ ≥ −tol, objective Σ λ̂ r̂; the chosen set
    is the dual-feasible one of greatest objective.

    `counts` (`_Table.counts`: the list ordered by size, `counts[j]` sets of j rows): each size is solved
    on its j × j block alone. The padded slots of a set of j < s rows add exact zeros to every sum (their
    off-diagonal entries and λ̂ are 0, their pivots 1), and their tests are implied by the block's: the
    relative pivot test 1 · min d > `PIVOT_REL` by every real pivot above `PIVOT_TOL`, and λ̂ = 0 ≥ −tol
    by a tolerance ≥ 0. So the block gives the same bits (`tests/test_qp.py`), for about half the work on
    the car's 54 sets of at most 3 rows (1 + 8 + 26 + 19 by size). Empty `counts`: every set at s slots."""
    B = r.shape[1]
    s = vflat.shape[0] // S
    one, zero = Mt.new_ones(1, B), Mt.new_zeros(1, B)
    Mx = torch.cat([Mt, one, zero], 0)
    rx, hx = torch.cat([r, zero], 0), torch.cat([habs, zero], 0)
    mtab, vtab = mflat.view(s, s, S), vflat.view(s, S)
    groups = [(s, 0, S)]  # (rows per set, first set, end)
    if counts and len(counts) == s + 1 and sum(counts) == S:
        ends = [sum(counts[: j + 1]) for j in range(s + 1)]
        groups = [(j, ends[j] - counts[j], ends[j]) for j in range(s + 1) if counts[j]]
    keys = []
    for j, a, b in groups:
        Sg = b - a
        if j == 0:  # the empty set: λ̂ = 0, objective 0, dual feasible where the tolerance is ≥ 0
            dfeas = -(rtol * z0n) <= 0.0
            keys.append(Mt.new_zeros(Sg, B) - (~dfeas).to(Mt.dtype).expand(Sg, B) * 1e300)
            continue
        mi = mtab[:j, :j, a:b].reshape(-1)
        vi = vtab[:j, a:b].reshape(-1)
        Ms = Mx.index_select(0, mi).view(j, j, Sg, B)
        rs = rx.index_select(0, vi).view(j, Sg, B)
        hs = hx.index_select(0, vi).view(j, Sg, B)
        lam, ok = _ldl_solve([[Ms[i, t] for t in range(j)] for i in range(j)], [rs[i] for i in range(j)])
        lam1, obj, lam_min, hsum = lam[0].abs(), lam[0] * rs[0], lam[0], hs[0]
        for t in range(1, j):
            lam1 = lam1 + lam[t].abs()
            obj = obj + lam[t] * rs[t]
            lam_min = torch.minimum(lam_min, lam[t])
            hsum = hsum + hs[t]
        dfeas = ok & (lam_min >= -(rtol * (z0n + hsum) + LAMBDA_RTOL * lam1))
        # max over the dual-feasible candidates, without torch.where: the others are pushed to -1e300
        # (the objective of a singular candidate is finite but meaningless; clamp keeps it far above that).
        keys.append(obj.clamp(-1e250, 1e250) - (~dfeas).to(obj.dtype) * 1e300)
    key = keys[0] if len(keys) == 1 else torch.cat(keys, 0)
    chosen = key.max(0).indices
    # λ̂ of the chosen set only, solved again on its s × s matrix (the same arithmetic, so the same bits as
    # the candidate's, padded slots included): cheaper than keeping every candidate's λ̂ for a gather
    Mc = Mx.gather(0, mtab.reshape(s * s, S).index_select(1, chosen))  # (s·s, B)
    rc = rx.gather(0, vtab.index_select(1, chosen))  # (s, B)
    lam_c, _ = _ldl_solve([[Mc[i * s + t] for t in range(s)] for i in range(s)], [rc[i] for i in range(s)])
    return chosen, torch.stack(lam_c, -1)


def _enumerate_full_kernel(
    M: Tensor,
    r: Tensor,
    habs: Tensor,
    z0n: Tensor,
    zero_row: Tensor,
    rows: Tensor,
    mflat: Tensor,
    vflat: Tensor,
    rtol: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """Test every candidate for primal and dual feasibility (the fallback of the dual kernel).

    Returns `(chosen (B,) long, any primal feasible (B,), any valid (B,))`: the valid candidate of least
    objective, else the primal-feasible one of least objective, else the least violating one."""
    B, k = r.shape
    S, s = rows.shape
    one, zero = M.new_ones(B, 1), M.new_zeros(B, 1)
    Ms = torch.cat([M.reshape(B, k * k), one, zero], 1).index_select(1, mflat).view(B, s, s, S)
    rs = torch.cat([r, zero], 1).index_select(1, vflat).view(B, s, S)
    hs = torch.cat([habs, zero], 1).index_select(1, vflat).view(B, s, S)
    m = [[Ms[:, i, j] for j in range(s)] for i in range(s)]
    lam, ok = _ldl_solve(m, [rs[:, i] for i in range(s)])  # s × (B, S)
    lam1, obj, lam_min, hsum = lam[0].abs(), lam[0] * rs[:, 0], lam[0], hs[:, 0]
    for j in range(1, s):
        lam1 = lam1 + lam[j].abs()
        obj = obj + lam[j] * rs[:, j]
        lam_min = torch.minimum(lam_min, lam[j])
        hsum = hsum + hs[:, j]
    # Row residuals of every candidate: r − M λ, as one batched product with λ scattered to (B, S, k+1).
    lam_full = M.new_zeros(B, S, k + 1).scatter_(2, rows.unsqueeze(0).expand(B, S, s), torch.stack(lam, -1))
    Mz = torch.cat([M, M.new_zeros(B, 1, k)], 1)  # the dummy row k has no effect
    bound = torch.where(zero_row, -math.inf, r - rtol * habs)  # zero rows are tested apart
    worst = (bound.unsqueeze(1) - lam_full @ Mz).amax(-1)  # (B, S)
    slack_tol = rtol * z0n.unsqueeze(-1) + LAMBDA_RTOL * lam1
    pfeas = ok & (worst <= slack_tol)
    dfeas = lam_min >= -(slack_tol + rtol * hsum)
    inf = torch.tensor(math.inf, dtype=M.dtype, device=M.device)
    valid = pfeas & dfeas
    best_valid = torch.where(valid, obj, inf).argmin(-1)
    best_pfeas = torch.where(pfeas, obj, inf).argmin(-1)
    least_viol = torch.where(ok, worst - slack_tol, inf).argmin(-1)
    any_valid = valid.any(-1)
    chosen = torch.where(any_valid, best_valid, torch.where(pfeas.any(-1), best_pfeas, least_viol))
    return chosen, pfeas.any(-1), any_valid


def _check_chosen(rs: RowSpace, idx: Tensor, lam: Tensor, rtol: float) -> Tensor:
    """Primal feasibility of the chosen sets `idx (B, s)` (dummy index k) with multipliers `lam (B, s)`."""
    M, r = rs.M, rs.r
    B, k = r.shape
    # columns M[:, :, idx] with the dummy index k as a zero column (a gather and a mask rather than a cat
    # with a zero column: inductor writes a cat's inputs into the cat's buffer, and a torch.cond that then
    # receives M as a strided view of it fails in torch 2.13)
    real = (idx < k).to(M.dtype).unsqueeze(1)
    cols = M.gather(2, idx.clamp(max=k - 1).unsqueeze(1).expand(B, k, idx.shape[1])) * real  # (B, k, s)
    slack = r - small_matmul(cols, lam.unsqueeze(-1)).squeeze(-1)
    tol = rtol * (rs.z0n.unsqueeze(-1) + rs.habs) + LAMBDA_RTOL * lam.abs().sum(-1, keepdim=True)
    viol = (slack - tol).masked_fill(rs.zero_row, -math.inf)
    return ~(viol > 0).any(-1)


def _select_enumerate(
    rs: RowSpace, sets: tuple[tuple[int, ...], ...], n: int, rtol: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Returns `(idx (B, s) long, slot_mask (B, s) bool, feasible (B,), optimal (B,))`.

    By weak duality every dual-feasible candidate's objective `f(z_A) = g(λ_A)` is at most `f*`, with
    equality only at the minimiser: the dual-feasible candidate of greatest objective is the solution if
    it is primal feasible. Samples where it is not (infeasible problems, rare near-ties) are resolved by
    testing every candidate for primal feasibility."""
    B, k = rs.r.shape
    slots = min(n, k)
    tb = _table(sets, k, slots, rs.r.device)
    S = tb.rows.shape[0]
    chunk = max(1, _CHUNK_ELEMENTS // max(1, S * (slots + slots * slots)))
    parts = []
    for b0 in range(0, B, chunk):
        sl = slice(b0, min(B, b0 + chunk))
        parts.append(
            _enumerate_dual_kernel(
                rs.M[sl], rs.r[sl], rs.habs[sl], rs.z0n[sl], tb.mflat, tb.vflat, S, rtol, tb.counts
            )
        )
    chosen, lam = (torch.cat(t) for t in zip(*parts, strict=True))
    idx = tb.rows[chosen]
    valid = _check_chosen(rs, idx, lam, rtol)
    feasible = valid.clone()
    redo = ~valid
    if bool(redo.any()):
        sub = redo.nonzero().squeeze(-1)
        part = rs.take(sub)
        chunk = max(1, _CHUNK_ELEMENTS // max(1, S * (2 * k + slots + slots * slots)))
        outs = []
        for b0 in range(0, sub.numel(), chunk):
            sl = slice(b0, min(sub.numel(), b0 + chunk))
            args = (part.M[sl], part.r[sl], part.habs[sl], part.z0n[sl], part.zero_row[sl], tb.rows)
            outs.append(_enumerate_full_kernel(*args, tb.mflat, tb.vflat, rtol))
        c2, pf2, v2 = (torch.cat(t) for t in zip(*outs, strict=True))
        idx[sub], feasible[sub], valid[sub] = tb.rows[c2], pf2, v2
    feasible = feasible & ~rs.zero_infeasible
    mask = idx < k
    return torch.where(mask, idx, 0), mask, feasible, valid & feasible


# --------------------------------------------------------------------------------------------------------
# Dual active-set method (Goldfarb-Idnani), batched in the row space


def _dual_active_set(rs: RowSpace, support: Tensor, rtol: float, max_iter: int) -> tuple[Tensor, Tensor]:
    """Returns `(active (B, k) bool, status (B,) int8)`: status 1 optimal, 2 infeasible (certified),
    3 numerical failure or iteration limit.

    Batched: every iteration takes one step (full or partial) for each sample still running, on the
    compacted sub-batch of those samples."""
    M, r = rs.M, rs.r
    B, k = r.shape
    dev, dt = r.device, r.dtype
    A = torch.zeros(B, k, dtype=torch.bool, device=dev)
    lam = torch.zeros(B, k, dtype=dt, device=dev)
    p = torch.full((B,), -1, dtype=torch.long, device=dev)
    status = torch.zeros(B, dtype=torch.int8, device=dev)
    selectable = ~rs.zero_row
    support = support.to(dt)  # (k, n) 1 where a row has a non-zero column in some sample
    inf = torch.tensor(math.inf, dtype=dt, device=dev)
    run = torch.arange(B, device=dev)
    for _ in range(max_iter):
        if run.numel() == 0:
            break
        Mr, rr, Ar, lr, pr = M[run], r[run], A[run], lam[run], p[run]
        b = run.numel()
        ar = torch.arange(b, device=dev)
        # 1. slacks of the current iterate; pick the most violated row where no row is being added
        slack = rr - (Mr @ lr.unsqueeze(-1)).squeeze(-1)
        tau = rtol * (rs.z0n[run].unsqueeze(-1) + rs.habs[run]) + LAMBDA_RTOL * lr.abs().sum(-1, keepdim=True)
        need = pr < 0
        v = torch.where(Ar | ~selectable[run], -inf, slack - tau)
        vmax, vi = v.max(-1)
        optimal = need & ~(vmax > 0)
        pr = torch.where(need, vi, pr)
        # 2. step directions for raising λ_p by t: dλ_A = −M_AA⁻¹ M_Ap, slack change gd, curvature c
        D = Ar.to(dt)
        Lc, ok = masked_cholesky(Mr, Ar)
        mp = Mr[ar, :, pr]
        dlam = -torch.cholesky_solve((mp * D).unsqueeze(-1), Lc).squeeze(-1) * D
        gd = -(mp + (Mr @ dlam.unsqueeze(-1)).squeeze(-1))
        c = -gd[ar, pr]  # the pivot row p would have after A
        sp = slack[ar, pr]
        # 3. full step (row p becomes active) or partial step (some λ_j reaches 0). Row p is dependent on A
        # when its pivot is below PIVOT_TOL or its rounding error, or when the rows A ∪ {p} have fewer
        # non-zero columns than rows (a structural test, exact for rows in a subspace, e.g. the box).
        dmin = (Lc.diagonal(dim1=-2, dim2=-1) ** 2).amin(-1)
        cols = ((Ar.to(dt) @ support) + support[pr] > 0).sum(-1)
        can_full = (c > PIVOT_TOL) & (c * dmin > PIVOT_REL) & (cols > Ar.sum(-1))
        t1 = torch.where(can_full, sp.clamp_min(0.0) / c.clamp_min(PIVOT_TOL), inf)
        ratio = torch.where(Ar & (dlam < 0), lr / (-dlam).clamp_min(1e-300), inf)
        t2, j = ratio.min(-1)
        failed = ~ok & ~optimal
        infeasible = ~can_full & torch.isinf(t2) & ~optimal & ~failed
        moving = ~(optimal | infeasible | failed)
        t = torch.where(moving, torch.minimum(t1, t2), 0.0)
        full = moving & (t1 <= t2)
        drop = moving & ~full
        lr = lr + t.unsqueeze(-1) * dlam
        lr[ar, pr] = lr[ar, pr] + t
        Ar = Ar.clone()
        Ar[ar[full], pr[full]] = True
        Ar[ar[drop], j[drop]] = False
        lr[ar[drop], j[drop]] = 0.0
        lr = lr.clamp_min(0.0)
        pr = torch.where(full, -1, pr)
        st = torch.zeros(b, dtype=torch.int8, device=dev)
        st = torch.where(optimal, 1, st)
        st = torch.where(infeasible, 2, st)
        st = torch.where(failed, 3, st).to(torch.int8)
        A[run], lam[run], p[run], status[run] = Ar, lr, pr, st
        run = run[st == 0]
    status = torch.where(status == 0, 3, status).to(torch.int8)
    return A, status


#: The repair enumerates the failed samples of the dual method when at most this many sets remain.
REPAIR_MAX_SETS = 50_000


def _select_dual(
    rs: RowSpace, G: Tensor, n: int, rtol: float, max_iter: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    k = rs.r.shape[1]
    slots = min(n, k)
    A, status = _dual_active_set(rs, (G != 0).any(0), rtol, max_iter)
    A = A & (torch.cumsum(A.to(torch.int64), -1) <= slots)
    verdict = verify(rs, A, rtol)
    feasible = (status == 1) & verdict.primal_feasible & ~rs.zero_infeasible
    optimal = (status == 1) & verdict.valid
    idx, mask = _mask_to_slots(A, slots)
    # Repair: samples that stopped on a numerical failure / the iteration limit, or whose result does
    # not verify, are enumerated when that is affordable (otherwise they keep optimal = False).
    redo = ((status == 1) & ~verdict.valid) | (status == 3)
    if bool(redo.any()):
        sub = redo.nonzero().squeeze(-1)
        if _raw_count(k, n) <= 64 * REPAIR_MAX_SETS:
            support, pairs = _structure(G[sub])
            sets = _candidate_list(k, n, support, pairs)
            if len(sets) <= REPAIR_MAX_SETS:
                i2, m2, f2, o2 = _select_enumerate(rs.take(sub), sets, n, rtol)
                idx[sub], mask[sub], feasible[sub], optimal[sub] = i2, m2, f2, o2
    return idx, mask, feasible, optimal


def _mask_to_slots(A: Tensor, slots: int) -> tuple[Tensor, Tensor]:
    """`(B, k)` mask → `(B, slots)` row indices (padded with 0) and the slot mask."""
    order = torch.sort((~A).to(torch.uint8), dim=-1, stable=True).indices[:, :slots]
    mask = torch.arange(slots, device=A.device) < A.sum(-1, keepdim=True)
    return torch.where(mask, order, 0), mask


# --------------------------------------------------------------------------------------------------------
# Differentiable recompute and the backend entry point


def _kkt_solve(p: Problem, idx: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Differentiable `(z (B, n), λ_A (B, s))` from the KKT system on the chosen, padded active set."""
    B, n = p.q.shape
    s = idx.shape[-1]
    m = mask.to(p.q.dtype)
    GA = p.G.gather(1, idx.unsqueeze(-1).expand(B, s, n)) * m.unsqueeze(-1)
    hA = p.h.gather(1, idx) * m
    top = torch.cat([p.Q, GA.mT], -1)
    bottom = torch.cat([GA, torch.diag_embed(1.0 - m)], -1)
    K = torch.cat([top, bottom], -2)
    sol = torch.linalg.solve(K, torch.cat([-p.q, hA], -1))
    return sol[:, :n], sol[:, n:]


def _kkt_row_space(p: Problem, Q_inv: Tensor, idx: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Differentiable `(z (B, n), λ_A (B, s))` on the chosen, padded active set, in the row space:

        M_AA λ_A = r_A,   z = z₀ − Q⁻¹G_Aᵀ λ_A,   z₀ = −Q⁻¹q,  M = G Q⁻¹ Gᵀ,  r = G z₀ − h,

    with `M_AA` solved by the unrolled LDLᵀ of `_ldl_solve` (elementwise, recorded by autograd; unused
    slots are identity rows with r = 0, so their λ is 0). Algebraically the KKT solve of `_kkt_solve`;
    `Q_inv` (`Q⁻¹`, treated as data: the safety layer's Q carries no gradient) replaces its factorisation."""
    B, n = p.q.shape
    s = idx.shape[-1]
    m = mask.to(p.q.dtype)
    GA = p.G.gather(1, idx.unsqueeze(-1).expand(B, s, n)) * m.unsqueeze(-1)  # (B, s, n)
    hA = p.h.gather(1, idx) * m
    z0 = -small_matmul(Q_inv, p.q.unsqueeze(-1)).squeeze(-1)  # (B, n)
    WA = small_matmul(Q_inv, GA.mT)  # (B, n, s)
    MA = small_matmul(GA, WA) + torch.diag_embed(1.0 - m)  # (B, s, s)
    rA = small_matmul(GA, z0.unsqueeze(-1)).squeeze(-1) - hA  # (B, s)
    lam, _ = _ldl_solve([[MA[:, i, j] for j in range(s)] for i in range(s)], [rA[:, i] for i in range(s)])
    lam_t = torch.stack(lam, -1) * m
    z = z0 - small_matmul(WA, lam_t.unsqueeze(-1)).squeeze(-1)
    return z, lam_t


def select_active_set(
    rs: RowSpace,
    G: Tensor,
    method: Method = "auto",
    rtol: float = 1e-9,
    max_iter: int | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The active set of every sample (no grad): `(idx (B, s), slot_mask (B, s), feasible, optimal)`."""
    k, n = G.shape[1:]
    sets = None
    if method == "enumerate" or (method == "auto" and _raw_count(k, n) <= 64 * ENUMERATION_MAX_SETS):
        support, pairs = _structure(G)
        sets = _candidate_list(k, n, support, pairs)
        if method == "auto" and len(sets) > ENUMERATION_MAX_SETS:
            sets = None
    if sets is not None:
        return _select_enumerate(rs, sets, n, rtol)
    iters = max_iter if max_iter is not None else 10 * (k + n) + 20
    return _select_dual(rs, G, n, rtol, iters)


def solve_exact(
    p: Problem,
    *,
    method: Method = "auto",
    rtol: float = 1e-9,
    max_iter: int | None = None,
) -> QPSolution:
    """The exact backend on validated inputs (see the module docstring)."""
    check_option("method", method, Method)
    B, n, k = p.B, p.n, p.k
    if k == 0:
        return unconstrained(p)
    dev = p.q.device
    if B == 0:
        none = torch.zeros(0, dtype=torch.bool, device=dev)
        return finish(
            p,
            p.q.new_zeros(0, n),
            none,
            p.q.new_zeros(0, k),
            torch.zeros(0, k, dtype=torch.bool, device=dev),
            none,
        )
    with torch.no_grad():
        rs = row_space(p)
        idx, mask, feasible, optimal = select_active_set(rs, p.G, method, rtol, max_iter)
    z, lamA = _kkt_solve(p, idx, mask)
    lamA = lamA.detach() * mask
    multipliers = torch.zeros(B, k, dtype=p.q.dtype, device=dev).scatter_add_(1, idx, lamA)
    active = torch.zeros(B, k, dtype=torch.int64, device=dev).scatter_add_(1, idx, mask.to(torch.int64)) > 0
    return finish(p, z, feasible, multipliers.clamp_min(0.0), active, optimal)


# --------------------------------------------------------------------------------------------------------
# A fixed candidate list: the whole selection as straight-line tensor code (for a compiled period)


def candidate_sets(
    support: Sequence[int], pairs: Sequence[tuple[int, int]], n: int
) -> tuple[tuple[int, ...], ...]:
    """The candidate active sets of a problem *structure*: `support[i]`, a bit mask of the columns row `i`
    may use (bit c for column c), and `pairs`, the rows that can never be active together (parallel rows
    such as `u₁ ≤ 1` and `−u₁ ≤ 1`). A caller that knows its rows' structure (the safety layer does) gets
    the list once, with no look at the data (`solve_fixed`)."""
    return _candidate_list(len(support), n, tuple(int(s) for s in support), tuple(sorted(map(tuple, pairs))))


def fixed_table(sets: tuple[tuple[int, ...], ...], k: int, n: int, device: torch.device | str) -> _Table:
    """The index tensors of a fixed candidate list (`solve_fixed`), made once, outside any compiled code."""
    return _table(sets, k, min(n, k), torch.device(device))


def solve_fixed(p: Problem, tb: _Table, Q_inv: Tensor, rtol: float = 1e-9) -> QPSolution:
    """The exact backend on a fixed candidate list (`fixed_table`), as tensor code for fixed shapes, so that
    it can run inside one compiled program (`torch.compile(fullgraph=True)`).

    Same answer as `solve_exact(method="enumerate")` whenever the table's sets contain that method's
    candidate list (a superset is harmless: a set that is singular in a sample fails its pivot test
    there): the dual-feasible candidate of greatest objective where it verifies, else the full test of
    every candidate. Only when some sample's candidate fails to verify (an infeasible problem, a rounding
    tie) does the full test run: on `FULL_TEST_SAMPLES` samples gathered from the batch, the failed ones
    among them, when at most that many fail (the eager path gathers exactly the failed samples, a shape
    a fixed-shape program cannot have), else on the whole batch, kept elementwise where it is needed.
    Nested `torch.cond`s, so that the program stays one graph; on the car's closed-loop QPs (batch
    1,024) one infeasible sample made its batch's solve about 5× slower before the gathered branch
    (docs/devnotes/closed_loop.md §26). `p` must be valid (finite, `Q` positive definite) and `Q_inv`
    (B, n, n) must be `Q⁻¹` (the caller knows it: the safety layer's `Q` is block diagonal): nothing is
    checked here.

    No factorisation runs: the row space is one product with `Q_inv`, and the differentiable solve on the
    chosen set is `_kkt_row_space` (the unrolled LDLᵀ of the selection, now recorded by autograd), the
    same implicit-function gradient as `_kkt_solve`'s KKT system, in the row space."""
    B, k = p.B, p.k
    f64 = torch.float64
    # the selection works on detached copies: no graph is recorded (a `torch.no_grad` block inside a
    # `torch.cond` branch fails AOT autograd's backward in torch 2.13)
    rs = row_space_unchecked(*(t.detach().to(f64) for t in (p.Q, p.q, p.G, p.h, Q_inv)))
    S = tb.rows.shape[0]
    chosen, lam = _enumerate_dual_kernel(rs.M, rs.r, rs.habs, rs.z0n, tb.mflat, tb.vflat, S, rtol, tb.counts)
    idx = tb.rows[chosen]
    valid = _check_chosen(rs, idx, lam, rtol)

    def verified(idx, valid, M, r, habs, z0n, zero_row, zero_infeasible, rows, mflat, vflat):
        feasible = ~zero_infeasible
        return idx.clone(), feasible, feasible.clone()

    def full_test(idx, valid, M, r, habs, z0n, zero_row, zero_infeasible, rows, mflat, vflat):
        c2, pf2, v2 = _enumerate_full_kernel(M, r, habs, z0n, zero_row, rows, mflat, vflat, rtol)
        feasible = (valid | pf2) & ~zero_infeasible
        return torch.where(valid[:, None], idx, rows[c2]), feasible, (valid | v2) & feasible

    K = min(B, FULL_TEST_SAMPLES)

    def few_failed(idx, valid, M, r, habs, z0n, zero_row, zero_infeasible, rows, mflat, vflat):
        # `full_test` on K samples, the failed ones among them (a stable sort puts 0, failed, first):
        # every other sample verified, where `full_test` keeps its candidate. Each sample's test reads
        # only its own data, so the answer is `full_test`'s, at K / B of its cost.
        sub = torch.argsort(valid.to(torch.uint8), stable=True)[:K]
        part = (t.index_select(0, sub) for t in (M, r, habs, z0n, zero_row))
        c2, pf2, v2 = _enumerate_full_kernel(*part, rows, mflat, vflat, rtol)
        vs = valid.index_select(0, sub)
        idx = idx.index_copy(0, sub, torch.where(vs[:, None], idx.index_select(0, sub), rows[c2]))
        feasible = valid.index_copy(0, sub, vs | pf2) & ~zero_infeasible
        return idx, feasible, valid.index_copy(0, sub, vs | v2) & feasible

    def not_verified(idx, valid, *rest):
        if K == B:
            return full_test(idx, valid, *rest)
        return torch.cond((~valid).sum() <= K, few_failed, full_test, (idx, valid, *rest))

    # the full test only where some sample's candidate fails to verify: `torch.cond`, one program
    operands = (idx, valid, rs.M, rs.r, rs.habs, rs.z0n, rs.zero_row, rs.zero_infeasible, tb.rows)
    operands = (*operands, tb.mflat, tb.vflat)
    idx, feasible, optimal = torch.cond(valid.all(), verified, not_verified, operands)
    mask = idx < k
    idx = torch.where(mask, idx, 0)
    z, lamA = _kkt_row_space(p, Q_inv.to(p.q.dtype), idx, mask)
    lamA = lamA.detach() * mask
    multipliers = torch.zeros(B, k, dtype=p.q.dtype, device=p.q.device).scatter_add(1, idx, lamA)
    active = (
        torch.zeros(B, k, dtype=torch.int64, device=p.q.device).scatter_add(1, idx, mask.to(torch.int64)) > 0
    )
    return finish(p, z, feasible, multipliers.clamp_min(0.0), active, optimal)
