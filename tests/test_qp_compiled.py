"""Tests of `solve(..., compile=True)` (`hdsc_torch.qp._compiled`): the exact backend as fixed-shape programs.

Most tests run the programs' functions without `torch.compile` (`solve_compiled(..., eager=True)`: the same
tensor code, `torch.while_loop` as a Python loop), against quadprog and against the eager exact backend;
one test compiles them and holds the programs to those functions (1e-12), so that the compiled code is
checked by the same references.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from _qp_helpers import rel_err, single_thread  # noqa: F401 (single_thread: autouse)

from hdsc_torch.qp import COMPILED_ENUMERATION_MAX_SETS, count_candidate_sets, solve
from hdsc_torch.qp._common import validate
from hdsc_torch.qp._compiled import solve_compiled
from hdsc_torch.qp.testing import generic_qp, infeasible_safety_qp, quadprog_reference, safety_qp

F64 = torch.float64


def programs(*args, method="auto", **kw):
    return solve_compiled(validate(*args), method=method, eager=True, **kw)


#: (m, n_b): n = m + 1 = 3 … 4 variables, k = n_b + 1 + 2m = 6 … 12 rows (m ≥ 2: at most two rows meet in
#: a vertex of the u-plane, so the active set is unique and the gradients are defined)
SIZES = [(2, 1), (2, 5), (2, 7), (3, 1), (3, 5)]


@pytest.mark.parametrize("m,nb", SIZES)
@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_programs_match_quadprog_and_the_eager_backend(m, nb, method):
    Q, q, G, h = safety_qp(600, nb, m=m, seed=31 * m + nb)
    z_ref, lam_ref, feas = quadprog_reference(Q, q, G, h)
    assert feas.all()
    sol = programs(Q, q, G, h, method=method)
    eager = solve(Q, q, G, h)
    assert sol.feasible.all() and sol.optimal.all()
    assert rel_err(sol.z, z_ref).max() <= 1e-8
    lam_err = np.abs(sol.multipliers.numpy() - lam_ref).max(-1) / (1 + np.abs(lam_ref).max(-1))
    assert lam_err.max() <= 1e-7
    assert torch.equal(sol.active, eager.active)
    assert sol.max_violation.max() <= 1e-9 * (1 + h.abs().max())


@pytest.mark.parametrize("n,k", [(5, 12), (8, 20)])
def test_larger_generic_problems(n, k):
    """Beyond the safety layer's sizes: the dual method on 5 and 8 slots (n = 8 takes LAPACK's inverse)."""
    Q, q, G, h = generic_qp(200, n, k, seed=n + k)
    z_ref, _, feas = quadprog_reference(Q, q, G, h)
    sol = programs(Q, q, G, h)
    assert torch.equal(sol.feasible, torch.from_numpy(feas))
    assert rel_err(sol.z[sol.feasible], z_ref[feas]).max() <= 1e-8


def test_auto_enumerates_up_to_the_threshold_and_runs_the_dual_method_beyond():
    """Both paths are taken on the sizes the safety layer poses: n = 4 with 10 rows enumerates (212 sets),
    n = 4 with 12 rows (404 sets) runs the dual method, and both answer like quadprog."""
    for m, nb, enumerates in ((3, 3, True), (3, 5, False)):
        Q, q, G, h = safety_qp(300, nb, m=m, seed=7 + nb)
        assert (count_candidate_sets(G) <= COMPILED_ENUMERATION_MAX_SETS) == enumerates
        z_ref, _, _ = quadprog_reference(Q, q, G, h)
        assert rel_err(programs(Q, q, G, h).z, z_ref).max() <= 1e-8


@pytest.mark.parametrize("m,nb", [(2, 3), (3, 5)])
@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_infeasible_instances_flagged_without_nan(m, nb, method):
    Q, q, G, h = infeasible_safety_qp(300, nb, m=m, seed=5 * m + nb)
    assert not quadprog_reference(Q, q, G, h)[2].any()
    args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    sol = programs(*args, method=method)
    assert not sol.feasible.any() and not sol.optimal.any()
    assert torch.isfinite(sol.z).all() and (sol.multipliers == 0).all() and (sol.max_violation > 0).all()
    sol.z.square().sum().backward()
    for name, a in zip("QqGh", args, strict=True):
        assert torch.isfinite(a.grad).all() and (a.grad == 0).all(), f"gradient of {name}"


def test_mixed_batch_feasible_samples_unaffected():
    Q, q, G, h = safety_qp(200, 5, m=3, seed=3)
    Qi, qi, Gi, hi = infeasible_safety_qp(50, 5, m=3, seed=4)
    mixed = [torch.cat(pair) for pair in ((Q, Qi), (q, qi), (G, Gi), (h, hi))]
    sol = programs(*mixed, method="dual")
    assert sol.feasible[:200].all() and not sol.feasible[200:].any()
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    assert rel_err(sol.z[:200], z_ref).max() <= 1e-8


@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_gradients_equal_the_eager_backend(method):
    """The same KKT solve on the same active sets: the gradients w.r.t. Q, q, G and h agree with the eager
    backend's to rounding (the slots may hold the rows in another order)."""
    Q, q, G, h = safety_qp(300, 5, m=3, seed=21)
    w = torch.randn(300, 4, dtype=F64, generator=torch.Generator().manual_seed(1))
    grads = []
    for fn in (lambda *a: programs(*a, method=method), solve):
        leaves = [t.clone().requires_grad_() for t in (Q, q, G, h)]
        (fn(*leaves).z * w).sum().backward()
        grads.append([t.grad for t in leaves])
    for name, a, b in zip("QqGh", *grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=f"gradient of {name}")


def test_gradcheck():
    Q, q, G, h = safety_qp(6, 3, m=2, seed=2)
    args = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    assert torch.autograd.gradcheck(lambda *a: programs(*a, method="dual").z, args)


def test_user_units():
    """A problem in other units (the objective ×1e6 or ×1e−12, the rows ×1e−3 or ×1e3) has the same
    minimiser: quadprog's answer to the unscaled problem (quadprog itself fails on the first scaling).
    The positive-definiteness test of the unrolled factorisation is not fooled by the scale."""
    Q, q, G, h = safety_qp(300, 5, m=3, seed=17)
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    for sQ, sG in ((1e6, 1e-3), (1e-12, 1e3)):
        args = (Q * sQ, q * sQ, G * sG, h * sG)
        for method in ("enumerate", "dual"):
            sol = programs(*args, method=method)
            assert sol.optimal.all()
            assert rel_err(sol.z, z_ref).max() <= 1e-8


def test_non_positive_definite_Q_rejected_by_name():
    Q, q, G, h = safety_qp(8, 2, m=2, seed=0)
    Q = Q.clone()
    Q[5, 1, 1] = -1.0
    with pytest.raises(ValueError, match=r"^Q must be symmetric positive definite, got .*\[5\]"):
        programs(Q, q, G, h)


def test_dual_iteration_limit_repaired_by_enumeration():
    """With one iteration the dual method stops on most samples (status 3); the repair enumerates them."""
    Q, q, G, h = safety_qp(300, 5, m=3, seed=12)
    z_ref, _, _ = quadprog_reference(Q, q, G, h)
    sol = programs(Q, q, G, h, method="dual", max_iter=1)
    assert sol.optimal.all()
    assert rel_err(sol.z, z_ref).max() <= 1e-8


def test_the_dual_methods_compacted_tail_changes_no_answer(monkeypatch):
    """The dual loop's last iterations run on the gathered running samples (`_TAIL_FRACTION`): the same
    active sets, z and multipliers, bit for bit, as one loop over the whole batch, and the tail ran."""
    from hdsc_torch.qp import _compiled

    Q, q, G, h = safety_qp(512, 5, m=3, seed=23)
    entering = []  # the running samples of each loop as it starts

    def counted(cond, body, carry):
        entering.append((int((carry[5] == 0).sum()), carry[5].shape[0]))
        return while_loop(cond, body, carry)

    while_loop = _compiled.while_loop
    monkeypatch.setattr(_compiled, "while_loop", counted)
    tail = programs(Q, q, G, h, method="dual")
    assert len(entering) == 2 and entering[1][1] == 512 // _compiled._TAIL_FRACTION
    assert 0 < entering[1][0] <= entering[1][1]  # some samples were still running when the tail took over
    monkeypatch.setattr(_compiled, "_TAIL_MIN_BATCH", 10**9)
    entering.clear()
    one = programs(Q, q, G, h, method="dual")
    assert len(entering) == 1
    assert sol_equal(tail, one)


def sol_equal(a, b) -> bool:
    return all(
        torch.equal(getattr(a, name), getattr(b, name))
        for name in ("z", "multipliers", "active", "feasible", "optimal")
    )


@pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("clang++") is None, reason="torch.compile on CPU needs C++"
)
@pytest.mark.compiled
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile
@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_compiled_programs_equal_their_functions(method):
    """`solve(compile=True)` against the same functions run eagerly: z, the flags and the gradients."""
    Q, q, G, h = safety_qp(64, 3, m=2, seed=13)
    Qi, qi, Gi, hi = infeasible_safety_qp(16, 3, m=2, seed=14)
    data = [torch.cat(pair) for pair in ((Q, Qi), (q, qi), (G, Gi), (h, hi))]
    w = torch.randn(80, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    out = []
    for fn in (lambda *a: programs(*a, method=method), lambda *a: solve(*a, method=method, compile=True)):
        leaves = [t.clone().requires_grad_() for t in data]
        sol = fn(*leaves)
        (sol.z * w).sum().backward()
        out.append((sol, [t.grad for t in leaves]))
    (ref, gref), (sol, gsol) = out
    assert torch.equal(sol.feasible, ref.feasible) and torch.equal(sol.optimal, ref.optimal)
    assert torch.equal(sol.active, ref.active) and not sol.feasible[64:].any()
    torch.testing.assert_close(sol.z, ref.z, rtol=0, atol=1e-12)
    for name, a, b in zip("QqGh", gsol, gref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, msg=f"gradient of {name}")


@pytest.mark.compiled
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("method", ["enumerate", "dual"])
def test_compiled_on_cuda_matches_cpu(method):
    Q, q, G, h = safety_qp(256, 5, m=3, seed=6)
    ref = programs(Q, q, G, h, method=method)
    args = [t.cuda().requires_grad_() for t in (Q, q, G, h)]
    sol = solve(*args, method=method, compile=True)
    assert sol.z.device.type == "cuda" and sol.feasible.device.type == "cuda"
    assert torch.equal(sol.feasible.cpu(), ref.feasible)
    torch.testing.assert_close(sol.z.cpu(), ref.z, rtol=0, atol=1e-8)
    sol.z.sum().backward()
    assert all(torch.isfinite(a.grad).all() for a in args)
