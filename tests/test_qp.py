"""Tests of `hdsc_torch.qp`: accuracy against quadprog, infeasibility, gradients, degenerate cases, sizes.

Errors in `z` are measured per instance as `max|z − z_ref| / (1 + max|z_ref|)` (relative for large
solutions, absolute for small ones).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _qp_helpers import rel_err, single_thread  # noqa: F401 (single_thread: autouse)

from hdsc_torch.qp import ENUMERATION_MAX_SETS, QPSolution, count_candidate_sets, solve
from hdsc_torch.qp.testing import (
    generic_qp,
    infeasible_safety_qp,
    quadprog_reference,
    safety_qp,
)

F64 = torch.float64


def kkt_residual(sol: QPSolution, Q, q, G, h) -> torch.Tensor:
    """Relative stationarity residual ‖Qz + q + Gᵀλ‖∞ / (1 + ‖Qz‖∞ + ‖q‖∞ + ‖Gᵀλ‖∞) per sample."""
    B, n = q.shape
    Qz = (Q.expand(B, n, n) @ sol.z.detach().unsqueeze(-1)).squeeze(-1)
    Gl = (G.expand(B, -1, n).mT @ sol.multipliers.unsqueeze(-1)).squeeze(-1)
    res = (Qz + q + Gl).abs().amax(-1)
    return res / (1 + Qz.abs().amax(-1) + q.abs().amax(-1) + Gl.abs().amax(-1))


def assert_all_finite(sol: QPSolution) -> None:
    for name in ("z", "multipliers", "max_violation"):
        t = getattr(sol, name)
        assert torch.isfinite(t).all(), f"{name} has non-finite entries"


# ----------------------------------------------------------------------------------------------------------
# Accuracy on safety-QP-shaped instances (n = 3: u ∈ R², slack δ; 1-4 barrier rows, Lyapunov row, box)

SAFETY_BATCHES = [(nb, 2500, 100 + nb) for nb in (1, 2, 3, 4)]  # 10,000 instances in all


@pytest.fixture(scope="module")
def safety_data():
    out = []
    for nb, B, seed in SAFETY_BATCHES:
        Q, q, G, h = safety_qp(B, nb, seed=seed)
        z_ref, lam_ref, feas_ref = quadprog_reference(Q, q, G, h)
        assert feas_ref.all(), "the generator must produce feasible instances"
        out.append((nb, (Q, q, G, h), z_ref, lam_ref))
    return out


def test_generator_mixes_active_and_inactive_rows(safety_data):
    """The accuracy tests are not trivial: every row kind is active somewhere, and inactive elsewhere."""
    counts, both = [], 0
    for nb, (Q, q, G, h), _, _ in safety_data:
        act = solve(Q, q, G, h).active
        kinds = {"barrier": act[:, :nb], "lyapunov": act[:, nb : nb + 1], "box": act[:, nb + 1 :]}
        for name, a in kinds.items():
            frac = a.any(-1).double().mean().item()
            assert 0.05 < frac < 0.95, f"{name} rows active in a fraction {frac} of the samples (nb={nb})"
        counts.append(act.sum(-1))
        both += int((kinds["barrier"].any(-1) & kinds["box"].any(-1)).sum())
    n_act = torch.cat(counts)
    for c in (0, 1, 2, 3):
        assert (n_act == c).double().mean() > 0.02, f"too few samples with {c} active rows"
    assert both > 500, "an active barrier row together with an active box bound must be common"


@pytest.mark.parametrize("method", ["auto", "enumerate", "dual"])
def test_exact_matches_quadprog_on_10k_safety_qps(safety_data, method):
    for nb, (Q, q, G, h), z_ref, lam_ref in safety_data:
        sol = solve(Q, q, G, h, method=method)
        assert sol.feasible.all() and sol.optimal.all()
        err = rel_err(sol.z, z_ref)
        assert err.max() <= 1e-8, f"nb={nb}: {(err > 1e-8).sum()} instances off, worst {err.max():.3e}"
        lam_err = np.abs(sol.multipliers.numpy() - lam_ref).max(-1) / (1 + np.abs(lam_ref).max(-1))
        assert lam_err.max() <= 1e-7, f"nb={nb}: multipliers off by {lam_err.max():.3e}"
        assert (sol.multipliers >= 0).all()
        assert kkt_residual(sol, Q, q, G, h).max() <= 1e-10
        assert sol.max_violation.max() <= 1e-9 * (1 + h.abs().max())


def test_qpth_matches_quadprog_on_10k_safety_qps(safety_data):
    for nb, (Q, q, G, h), z_ref, _ in safety_data:
        sol = solve(Q, q, G, h, backend="qpth")
        assert_all_finite(sol)
        assert sol.feasible.all()
        assert sol.optimal.all(), f"nb={nb}: {(~sol.optimal).sum()} answers not certified"
        err = rel_err(sol.z, z_ref)
        assert err.max() <= 1e-5, f"nb={nb}: {(err > 1e-5).sum()} instances off, worst {err.max():.3e}"


def test_qpth_alone_is_not_accurate_on_all_instances():
    """Why the qpth backend certifies and retries: QPFunction, however configured, stalls on some
    instances (μ ≈ 1e-2). Records the measured fact; if a qpth release fixes it, this test says so."""
    from qpth.qp import QPFunction

    Q, q, G, h = safety_qp(2500, 1, seed=101)
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    e = torch.empty(0, dtype=F64)
    z = QPFunction(eps=1e-14, verbose=-1, notImprovedLim=5, maxIter=100)(Q, q, G, h, e, e)
    err = rel_err(z, z_ref)
    assert (err > 1e-5).sum() >= 1
    assert err.max() > 1e-2


# ----------------------------------------------------------------------------------------------------------
# Infeasible problems


@pytest.mark.parametrize("backend,method", [("exact", "enumerate"), ("exact", "dual"), ("qpth", "auto")])
def test_infeasible_instances_flagged_without_nan(backend, method):
    for nb in (1, 2, 3, 4):
        Q, q, G, h = infeasible_safety_qp(500, nb, seed=200 + nb)
        _, _, feas_ref = quadprog_reference(Q, q, G, h)
        assert not feas_ref.any()
        args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
        sol = solve(*args, backend=backend, method=method)
        assert_all_finite(sol)
        assert not sol.feasible.any(), f"nb={nb}: {sol.feasible.sum()} infeasible instances not flagged"
        assert not sol.optimal.any()
        assert (sol.max_violation > 0).all()
        assert (sol.multipliers == 0).all()
        sol.z.square().sum().backward()
        for name, a in zip("QqGh", args, strict=True):
            assert torch.isfinite(a.grad).all() and (a.grad == 0).all(), f"gradient of {name}"


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_mixed_batch_feasible_samples_unaffected(backend):
    Qf, qf, Gf, hf = safety_qp(300, 2, seed=7)
    Qi, qi, Gi, hi = infeasible_safety_qp(300, 2, seed=8)
    Q, q, G, h = (torch.cat([a, b]) for a, b in zip((Qf, qf, Gf, hf), (Qi, qi, Gi, hi), strict=True))
    perm = torch.randperm(600, generator=torch.Generator().manual_seed(0))
    Q, q, G, h = Q[perm], q[perm], G[perm], h[perm]
    z_ref, _, feas_ref = quadprog_reference(Q, q, G, h)
    sol = solve(Q, q, G, h, backend=backend)
    assert_all_finite(sol)
    assert torch.equal(sol.feasible, torch.from_numpy(feas_ref))
    err = rel_err(sol.z[sol.feasible], z_ref[feas_ref])
    assert err.max() <= (1e-8 if backend == "exact" else 1e-5)


# ----------------------------------------------------------------------------------------------------------
# Gradients


def _instance(u_ref, a, b, c, e, lo, hi, Qu=(1000.0, 10.0), p=1000.0):
    """One safety QP in G z ≤ h form (batch of 1)."""
    Qu_t = torch.tensor(Qu, dtype=F64)
    Q = torch.diag(torch.tensor([*Qu, p], dtype=F64)).unsqueeze(0)
    q = torch.cat([-Qu_t * torch.tensor(u_ref, dtype=F64), torch.zeros(1, dtype=F64)]).unsqueeze(0)
    rows = [[-bk[0], -bk[1], 0.0] for bk in b] + [[-e[0], -e[1], -1.0]]
    rows += [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    G = torch.tensor(rows, dtype=F64).unsqueeze(0)
    h = torch.tensor([*a, c, hi[0], hi[1], -lo[0], -lo[1]], dtype=F64).unsqueeze(0)
    return Q, q, G, h


# Non-degenerate instances (strictly complementary, well inside their active-set region).
GRAD_CASES = {
    0: _instance([0.3, -0.2], [2.0], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),  # nothing active
    1: _instance([0.3, -0.2], [-0.3], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),  # barrier
    2: _instance([1.5, 0.1], [0.2], [[-0.5, 1.0]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),  # barrier + box
    3: _instance([1.5, 0.1], [0.2], [[-0.5, 1.0]], -1.0, [0.3, 0.1], [-1, -1], [1, 1], p=10.0),  # + Lyapunov
}


@pytest.mark.parametrize("n_active", [0, 1, 2, 3])
def test_gradcheck_exact(n_active):
    Q, q, G, h = GRAD_CASES[n_active]
    sol = solve(Q, q, G, h)
    assert sol.active.sum().item() == n_active
    assert (sol.multipliers[sol.active] > 1e-2).all()

    def f(Q, q, G, h):
        return solve(Q, q, G, h).z

    inputs = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-6)


def test_gradcheck_exact_shared_Q_and_G_in_a_mixed_batch():
    """Q (n, n) and G (k, n) shared across a batch with 0, 1 and 2 active rows."""
    parts = [
        _instance([0.3, -0.2], [2.0], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),
        _instance([0.3, -0.2], [-0.3], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),
        _instance([-1.5, 0.1], [0.8], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1]),
    ]
    Q, G = parts[0][0][0], parts[0][2][0]
    q, h = torch.cat([p[1] for p in parts]), torch.cat([p[3] for p in parts])
    sol = solve(Q, q, G, h)
    assert sol.active.sum(-1).tolist() == [0, 1, 2]

    def f(Q, q, G, h):
        return solve(Q, q, G, h).z

    inputs = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_shared_parameters_get_the_sum_of_per_sample_gradients(backend):
    """qpth alone returns the batch mean for an unbatched Q; the wrapper must give the sum."""
    Q, q, G, h = safety_qp(16, 1, seed=3)
    Q0, G0 = Q[0], G[0]
    w = torch.randn(16, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    shared = [Q0.clone().requires_grad_(), G0.clone().requires_grad_()]
    (solve(shared[0], q, shared[1], h, backend=backend).z * w).sum().backward()
    batched = [Q0.expand(16, 3, 3).clone().requires_grad_(), G0.expand(16, -1, 3).clone().requires_grad_()]
    (solve(batched[0], q, batched[1], h, backend=backend).z * w).sum().backward()
    for s, b in zip(shared, batched, strict=True):
        assert s.grad.abs().max() > 0
        torch.testing.assert_close(s.grad, b.grad.sum(0), rtol=1e-9, atol=1e-12)


def test_exact_and_qpth_gradients_agree_on_nondegenerate_instances():
    Q, q, G, h = safety_qp(400, 2, seed=21)
    ref = solve(Q, q, G, h)
    slack = (G @ ref.z.unsqueeze(-1)).squeeze(-1) - h
    strict = (~ref.active | (ref.multipliers > 1e-2)) & (ref.active | (slack < -1e-2 * G.norm(dim=-1)))
    idx = strict.all(-1).nonzero().flatten()
    assert idx.numel() > 300
    w = torch.randn(idx.numel(), 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    grads = {}
    for backend in ("exact", "qpth"):
        args = [t[idx].clone().requires_grad_() for t in (Q, q, G, h)]
        (solve(*args, backend=backend).z * w).sum().backward()
        grads[backend] = [a.grad for a in args]
    for name, ge, gq in zip("QqGh", grads["exact"], grads["qpth"], strict=True):
        d = (ge - gq).abs().flatten(1).amax(-1) / (1 + ge.abs().flatten(1).amax(-1))
        assert d.max() <= 1e-3, f"{name}: worst relative gradient difference {d.max():.2e}"
        assert d.median() <= 1e-6, f"{name}: median relative gradient difference {d.median():.2e}"


# ----------------------------------------------------------------------------------------------------------
# Degenerate cases


def _check_against_quadprog(Q, q, G, h, tol=1e-8):
    z_ref, _, feas = quadprog_reference(Q, q, G, h)
    assert feas.all()
    for backend, t in (("exact", tol), ("qpth", 1e-5)):
        sol = solve(Q, q, G, h, backend=backend)
        assert sol.feasible.all() and sol.optimal.all(), backend
        assert rel_err(sol.z, z_ref).max() <= t, backend
    return solve(Q, q, G, h)


def test_active_box_bound_and_active_barrier_at_once():
    Q, q, G, h = GRAD_CASES[2]
    sol = _check_against_quadprog(Q, q, G, h)
    assert sol.active[0].tolist() == [True, False, True, False, False, False]
    # on the box bound u₁ ≤ 1, and on the barrier row 0.2 − 0.5 u₁ + u₂ ≥ 0: u = (1, 0.3)
    torch.testing.assert_close(sol.z, torch.tensor([[1.0, 0.3, 0.0]], dtype=F64), rtol=0, atol=1e-12)
    assert (sol.multipliers[0, [0, 2]] > 1).all()


def test_all_rows_inactive():
    Q, q, G, h = GRAD_CASES[0]
    for backend in ("exact", "qpth"):
        sol = solve(Q, q, G, h, backend=backend)
        assert not sol.active.any()
        assert (sol.multipliers == 0).all()
        torch.testing.assert_close(sol.z, torch.tensor([[0.3, -0.2, 0.0]], dtype=F64), rtol=0, atol=1e-7)


def test_u_ref_outside_the_box_is_clipped():
    Q, q, G, h = _instance([3.0, -2.5], [10.0], [[0.1, 0.1]], 50.0, [0.0, 0.0], [-1.0, -0.5], [2.0, 1.0])
    sol = _check_against_quadprog(Q, q, G, h)
    torch.testing.assert_close(sol.z, torch.tensor([[2.0, -0.5, 0.0]], dtype=F64), rtol=0, atol=1e-12)
    assert sol.active[0].tolist() == [False, False, True, False, False, True]


@pytest.mark.parametrize("b_scale", [0.0, 1e-12])
def test_row_without_control_authority_feasible(b_scale):
    """b ≈ 0 and a > 0: the row always holds; the answer is that of the problem without it."""
    base = _instance([0.5, 0.9], [0.3], [[-1.0, -1.0]], 1.0, [0.2, 0.3], [-1, -1], [1, 1])
    Q, q, G, h = _instance(
        [0.5, 0.9], [0.3, 2.0], [[-1.0, -1.0], [b_scale, -b_scale]], 1.0, [0.2, 0.3], [-1, -1], [1, 1]
    )
    sol = _check_against_quadprog(Q, q, G, h)
    ref = solve(*base)
    torch.testing.assert_close(sol.z, ref.z, rtol=0, atol=1e-12)
    assert not sol.active[0, 1]
    args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    solve(*args).z.sum().backward()
    assert all(torch.isfinite(a.grad).all() for a in args)


@pytest.mark.parametrize("b_scale", [0.0, 1e-12])
@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_row_without_control_authority_infeasible(b_scale, backend):
    """b ≈ 0 and a < 0: the row cannot hold in the box; flagged, finite, zero gradient."""
    Q, q, G, h = _instance(
        [0.5, 0.9], [0.3, -0.5], [[-1.0, -1.0], [b_scale, -b_scale]], 1.0, [0.2, 0.3], [-1, -1], [1, 1]
    )
    args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    sol = solve(*args, backend=backend)
    assert_all_finite(sol)
    assert not sol.feasible.any()
    sol.z.sum().backward()
    assert all((a.grad == 0).all() for a in args)


def test_duplicate_and_parallel_rows():
    """The same barrier row twice and a scaled copy, all active: z is that of one copy; the multipliers
    of the copies add up to the single one's (scaled)."""
    one = _instance([0.3, -0.2], [-0.3], [[1.0, 0.5]], 5.0, [0.3, 0.1], [-1, -1], [1, 1])
    Q, q, G, h = _instance(
        [0.3, -0.2],
        [-0.3, -0.3, -0.6],
        [[1.0, 0.5], [1.0, 0.5], [2.0, 1.0]],
        5.0,
        [0.3, 0.1],
        [-1, -1],
        [1, 1],
    )
    ref = solve(*one)
    for backend, tol in (("exact", 1e-12), ("qpth", 1e-6)):
        sol = solve(Q, q, G, h, backend=backend)
        assert_all_finite(sol)
        assert sol.feasible.all()
        torch.testing.assert_close(sol.z, ref.z, rtol=0, atol=tol)
        lam = sol.multipliers[0]
        assert (lam[0] + lam[1] + 2 * lam[2]).item() == pytest.approx(ref.multipliers[0, 0].item(), rel=1e-5)
    args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    solve(*args).z.sum().backward()
    assert all(torch.isfinite(a.grad).all() for a in args)


def test_weakly_active_row():
    """u_ref exactly on the bound u₁ ≤ 1: active with λ = 0. Finite answer and gradients."""
    Q, q, G, h = _instance([1.0, 0.2], [2.0], [[0.1, 0.1]], 5.0, [0.0, 0.0], [-1, -1], [1, 1])
    sol = _check_against_quadprog(Q, q, G, h, tol=1e-12)
    assert sol.multipliers.abs().max() <= 1e-9
    for backend in ("exact", "qpth"):
        args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
        solve(*args, backend=backend).z.sum().backward()
        assert all(torch.isfinite(a.grad).all() for a in args)


@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_nearly_parallel_barrier_and_box_rows(method):
    """A barrier row at an angle of 4e-4 to a box row: three rows in the u-plane are numerically
    independent only by rounding (a regression test for the dependence test of the dual method)."""
    b = [[-1.0, -4e-4]]
    for a, feasible in ((1.0, True), (-1.2, False)):
        Q, q, G, h = _instance([-2.0, -1.5], [a], b, 5.0, [0.0, 0.0], [-1, -1], [1, 1], Qu=(0.1, 0.3))
        sol = solve(Q, q, G, h, method=method)
        assert_all_finite(sol)
        assert sol.feasible.item() is feasible
        if feasible:
            z_ref, _, _ = quadprog_reference(Q, q, G, h)
            assert rel_err(sol.z, z_ref).max() <= 1e-8


def test_zero_row_with_negative_right_hand_side_is_infeasible():
    Q = torch.eye(2, dtype=F64)
    q = torch.zeros(2, 2, dtype=F64)
    G = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=F64)
    h = torch.tensor([[-1e-3, 1.0], [0.0, 1.0]], dtype=F64)
    for backend in ("exact", "qpth"):
        sol = solve(Q, q, G, h, backend=backend)
        assert_all_finite(sol)
        assert sol.feasible.tolist() == [False, True]


# ----------------------------------------------------------------------------------------------------------
# Larger problems


@pytest.mark.parametrize("n,k,B", [(5, 12, 1000), (8, 20, 400)])
def test_larger_sizes_match_quadprog(n, k, B):
    Q, q, G, h = generic_qp(B, n, k, seed=n * 100 + k)
    z_ref, _, feas = quadprog_reference(Q, q, G, h)
    assert feas.all()
    assert count_candidate_sets(G) > ENUMERATION_MAX_SETS  # "auto" uses the dual method here
    methods = ["auto", "enumerate"] if n == 5 else ["auto"]
    for method in methods:
        sol = solve(Q, q, G, h, method=method)
        assert sol.feasible.all() and sol.optimal.all()
        err = rel_err(sol.z, z_ref)
        assert err.max() <= 1e-8, f"{method}: worst {err.max():.3e}"
        assert kkt_residual(sol, Q, q, G, h).max() <= 1e-10
        assert sol.active.sum(-1).float().mean() > n / 2  # many rows active: a real test
    sol = solve(Q[:200], q[:200], G[:200], h[:200], backend="qpth")
    assert sol.optimal.all()
    assert rel_err(sol.z, z_ref[:200]).max() <= 1e-5


@pytest.mark.parametrize("n,k", [(5, 12), (8, 20)])
def test_larger_sizes_infeasible(n, k):
    Q, q, G, h = generic_qp(200, n, k, seed=5)
    G, h = G.clone(), h.clone()
    G[:, -1] = -G[:, 0]  # row k−1 is the opposite of row 0 ...
    h[:, -1] = -h[:, 0] - 0.1 * G[:, 0].norm(dim=-1)  # ... with a gap: no z satisfies both
    _, _, feas = quadprog_reference(Q, q, G, h)
    assert not feas.any()
    sol = solve(Q, q, G, h)
    assert_all_finite(sol)
    assert not sol.feasible.any()


@pytest.mark.parametrize("n,k", [(5, 12), (8, 20)])
def test_gradcheck_larger_sizes(n, k):
    Q, q, G, h = generic_qp(2, n, k, seed=n + k)
    sol = solve(Q, q, G, h)
    slack = (G @ sol.z.unsqueeze(-1)).squeeze(-1) - h
    assert (sol.active.sum(-1) >= 2).all()
    assert (sol.multipliers[sol.active] > 1e-3).all() and (slack[~sol.active] < -1e-3).all()

    def f(Q, q, G, h):
        return solve(Q, q, G, h).z

    inputs = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_enumeration_and_dual_method_agree():
    Q, q, G, h = generic_qp(2000, 4, 8, seed=9)
    a = solve(Q, q, G, h, method="enumerate")
    b = solve(Q, q, G, h, method="dual")
    assert a.optimal.all() and b.optimal.all()
    torch.testing.assert_close(a.z, b.z, rtol=0, atol=1e-9)


def test_auto_enumerates_the_safety_qp():
    for nb in (1, 2, 3, 4):
        _, _, G, _ = safety_qp(8, nb, seed=0)
        assert count_candidate_sets(G) <= ENUMERATION_MAX_SETS


def _padded_and_grouped(Q, q, G, h):
    """The enumeration kernel's (chosen set, λ̂) with every set at s slots and by size groups."""
    from hdsc_torch.qp import _exact
    from hdsc_torch.qp._common import validate
    from hdsc_torch.qp._rowspace import row_space

    p = validate(Q, q, G, h)
    rs = row_space(p)
    k, n = p.G.shape[1:]
    tb = _exact._table(_exact._candidate_list(k, n, *_exact._structure(p.G)), k, min(n, k), q.device)
    assert sum(tb.counts) == tb.rows.shape[0] and len(tb.counts) == min(n, k) + 1
    args = (rs.M, rs.r, rs.habs, rs.z0n, tb.mflat, tb.vflat, tb.rows.shape[0], 1e-9)
    return _exact._enumerate_dual_kernel(*args, ()), _exact._enumerate_dual_kernel(*args, tb.counts)


@pytest.mark.parametrize(
    "instance",
    [("safety", nb, m) for nb in (1, 3, 4) for m in (1, 2, 3)]
    + [("infeasible", nb, 2) for nb in (1, 3)]
    + [("generic", n, k) for n, k in ((2, 8), (3, 10), (4, 10), (5, 8))],
    ids=str,
)
def test_enumeration_by_size_groups_gives_the_padded_answer_bit_for_bit(instance):
    """Each size's sets solved on their own j × j block (`_Table.counts`) choose the same set with the
    same λ̂, bit for bit, as every set padded to s slots with identity rows (the kernel's reference)."""
    kind, a, b = instance
    if kind == "safety":
        data = safety_qp(1500, a, m=b, seed=a + 10 * b)
    elif kind == "infeasible":
        data = infeasible_safety_qp(500, a, seed=a)
    else:
        data = generic_qp(500, a, b, seed=a * b)
    (c0, lam0), (c1, lam1) = _padded_and_grouped(*data)
    assert torch.equal(c0, c1) and torch.equal(lam0, lam1)


def _mixed_safety_qp(B: int, n_infeasible: int, seed: int):
    """`B` safety-shaped QPs (n = 3, 7 rows), the first barrier row infeasible in `n_infeasible` of them
    (spread over the batch)."""
    ok, bad = safety_qp(B, 2, seed=seed), infeasible_safety_qp(B, 2, seed=seed)
    pick = torch.zeros(B, dtype=torch.bool)
    pick[torch.randperm(B, generator=torch.Generator().manual_seed(seed))[:n_infeasible]] = True
    return tuple(torch.where(pick.view(-1, *[1] * (a.ndim - 1)), b, a) for a, b in zip(ok, bad, strict=True))


@pytest.mark.parametrize("B, n_infeasible", [(100, 0), (100, 1), (100, 32), (100, 33), (100, 70), (20, 5)])
def test_fixed_list_solver_repairs_the_failed_samples_as_the_eager_backend(B, n_infeasible):
    """`solve_fixed` (the compiled period's solver) on samples whose chosen set fails to verify: none,
    at most `FULL_TEST_SAMPLES` (the full test on that many gathered samples), more (the full test on the
    whole batch), and a batch no larger than `FULL_TEST_SAMPLES`. Every flag and active set is the eager
    backend's (which gathers the failed samples), `z` agrees to rounding, infeasible samples stay finite;
    through `torch.compile` (`aot_eager`: the same graph, `torch.cond` nested, without inductor's C++) the
    answer is the same."""
    from hdsc_torch.qp import _common, _exact

    assert _exact.FULL_TEST_SAMPLES == 32
    Q, q, G, h = _mixed_safety_qp(B, n_infeasible, seed=B + n_infeasible)
    k, n = G.shape[1:]
    tb = _exact.fixed_table(_exact.candidate_sets(*_exact._structure(G), n), k, n, "cpu")

    def fixed(Q, q, G, h):
        s = _exact.solve_fixed(_common.Problem(Q, q, G, h), tb, torch.linalg.inv(Q))
        return s.z, s.feasible, s.optimal, s.active, s.multipliers

    ref = solve(Q, q, G, h, backend="exact", method="enumerate")
    assert int((~ref.feasible).sum()) == n_infeasible
    eager = fixed(Q, q, G, h)
    compiled = torch.compile(fixed, backend="aot_eager", fullgraph=True, dynamic=False)(Q, q, G, h)
    for z, feasible, optimal, active, lam in (eager, compiled):
        assert torch.isfinite(z).all() and torch.isfinite(lam).all()
        assert torch.equal(feasible, ref.feasible) and torch.equal(optimal, ref.optimal)
        assert torch.equal(active, ref.active)
        assert rel_err(z[ref.feasible], ref.z[ref.feasible].numpy()).max() <= 1e-10
    for a, b in zip(eager, compiled, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# k = 0, dtypes, devices, shapes


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_unconstrained(backend):
    Q, q, _, _ = generic_qp(5, 3, 1, seed=4)
    G = torch.zeros(5, 0, 3, dtype=F64)
    h = torch.zeros(5, 0, dtype=F64)
    sol = solve(Q, q, G, h, backend=backend)
    torch.testing.assert_close(sol.z, torch.linalg.solve(Q, -q), rtol=1e-12, atol=1e-12)
    assert sol.feasible.all() and sol.multipliers.shape == (5, 0) and (sol.max_violation == 0).all()
    inputs = [Q.clone().requires_grad_(), q.clone().requires_grad_(), G, h]
    assert torch.autograd.gradcheck(lambda Q, q: solve(Q, q, G, h, backend=backend).z, inputs[:2])


def test_float32_inputs():
    Q, q, G, h = safety_qp(200, 2, seed=5)
    ref = solve(Q, q, G, h)
    for backend in ("exact", "qpth"):
        sol = solve(Q.float(), q.float(), G.float(), h.float(), backend=backend)
        assert sol.z.dtype == torch.float32 and sol.multipliers.dtype == torch.float32
        assert sol.feasible.all()
        assert rel_err(sol.z, ref.z.numpy()).max() <= 1e-4


def test_empty_batch():
    sol = solve(
        torch.eye(3, dtype=F64),
        torch.zeros(0, 3, dtype=F64),
        torch.ones(2, 3, dtype=F64),
        torch.zeros(0, 2, dtype=F64),
    )
    assert sol.z.shape == (0, 3) and sol.feasible.shape == (0,) and sol.multipliers.shape == (0, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_cuda_matches_cpu(backend):
    Q, q, G, h = safety_qp(256, 3, seed=6)
    ref = solve(Q, q, G, h, backend=backend)
    args = [t.cuda().requires_grad_() for t in (Q, q, G, h)]
    sol = solve(*args, backend=backend)
    assert sol.z.device.type == "cuda" and sol.feasible.device.type == "cuda"
    torch.testing.assert_close(sol.z.cpu(), ref.z, rtol=0, atol=1e-8)
    sol.z.sum().backward()


# ----------------------------------------------------------------------------------------------------------
# Validation


def _good():
    return safety_qp(4, 1, seed=0)


@pytest.mark.parametrize(
    "mutate,name",
    [
        (lambda Q, q, G, h: (Q[:, :2, :2], q, G, h), "Q"),
        (lambda Q, q, G, h: (Q, q.unsqueeze(0), G, h), "q"),
        (lambda Q, q, G, h: (Q, q, G[:, :, :2], h), "G"),
        (lambda Q, q, G, h: (Q, q, G[:3], h), "G"),
        (lambda Q, q, G, h: (Q, q, G, h[:, :3]), "h"),
        (lambda Q, q, G, h: (Q.float(), q, G, h), "Q"),
        (lambda Q, q, G, h: (Q, q, G, h.float()), "h"),
        (lambda Q, q, G, h: (Q, q.long(), G, h), "q"),
    ],
)
def test_shape_and_dtype_errors_name_the_parameter(mutate, name):
    with pytest.raises(ValueError, match=rf"^{name} must "):
        solve(*mutate(*_good()))


@pytest.mark.parametrize("name", ["Q", "q", "G", "h"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_entries_rejected(name, bad):
    args = dict(zip("QqGh", (t.clone() for t in _good()), strict=True))
    args[name].view(-1)[0] = bad
    with pytest.raises(ValueError, match=rf"^{name} must be finite, got NaN or inf"):
        solve(args["Q"], args["q"], args["G"], args["h"])


@pytest.mark.parametrize("backend", ["exact", "qpth"])
def test_non_positive_definite_Q_rejected(backend):
    Q, q, G, h = _good()
    Q = Q.clone()
    Q[2, 2, 2] = -1.0
    with pytest.raises(ValueError, match=r"^Q must be symmetric positive definite, got .*\[2\]"):
        solve(Q, q, G, h, backend=backend)


def test_bad_options_and_types():
    Q, q, G, h = _good()
    with pytest.raises(ValueError, match="backend"):
        solve(Q, q, G, h, backend="cvxpy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="method"):
        solve(Q, q, G, h, method="simplex")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="G"):
        solve(Q, q, G.numpy(), h)  # type: ignore[arg-type]


def test_dual_method_repair_by_enumeration():
    """With an iteration limit of 1 the dual method stops on every sample; the repair enumerates them."""
    Q, q, G, h = safety_qp(500, 3, seed=12)
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    sol = solve(Q, q, G, h, method="dual", max_iter=1)
    assert sol.feasible.all() and sol.optimal.all()
    assert rel_err(sol.z, z_ref).max() <= 1e-8


@pytest.mark.parametrize("n,k", [(3, 1), (5, 2), (4, 4)])
@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_fewer_rows_than_variables(n, k, method):
    Q, q, G, h = generic_qp(300, n, k, seed=n + 10 * k)
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    sol = solve(Q, q, G, h, method=method)
    assert sol.optimal.all()
    assert rel_err(sol.z, z_ref).max() <= 1e-8
