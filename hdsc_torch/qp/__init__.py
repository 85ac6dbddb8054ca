"""# `hdsc_torch.qp` — batched, differentiable, small convex QPs

The safety layer of `hdsc_torch` solves, per state of a batch, the quadratic program (`docs/theory.md` §5)

    min_{u, δ}  ½ (u − u_ref)ᵀ Q_u (u − u_ref) + ½ p δ²
    s.t.        a_k + b_kᵀ u ≥ 0                 (one hard row per barrier)
                c + eᵀ u + δ ≥ 0                  (the relaxed Lyapunov row)
                u_lo ≤ u ≤ u_hi

which, with `z = (u, δ) ∈ ℝⁿ` (`n = m + 1`), is an instance of the generic form solved here
(`qpth`'s convention):

    minimise_z  ½ zᵀ Q z + qᵀ z      subject to  G z ≤ h

| argument | shape                    | meaning                                              |
|----------|--------------------------|------------------------------------------------------|
| `Q`      | `(B, n, n)` or `(n, n)`  | symmetric positive definite (only `½(Q + Qᵀ)` is used) |
| `q`      | `(B, n)`                 | linear term                                          |
| `G`      | `(B, k, n)` or `(k, n)`  | constraint rows, `k ≥ 0`                              |
| `h`      | `(B, k)`                 | right-hand sides                                     |

The answer is a `QPSolution`:

| field           | shape    | meaning                                                                 |
|-----------------|----------|-------------------------------------------------------------------------|
| `z`             | `(B, n)` | the minimiser; differentiable w.r.t. `Q, q, G, h`; always finite        |
| `feasible`      | `(B,)`   | False where `G z ≤ h` has no solution                                   |
| `multipliers`   | `(B, k)` | `λ ≥ 0`, `Qz + q + Gᵀλ = 0`, `λᵢ(Gz − h)ᵢ = 0`; detached; 0 if infeasible |
| `max_violation` | `(B,)`   | `max(0, maxᵢ (Gz − h)ᵢ)` of the returned `z` (detached)                  |
| `active`        | `(B, k)` | the rows held with equality                                             |
| `optimal`       | `(B,)`   | `z` verified to satisfy the KKT conditions (implies `feasible`)         |

**Infeasible samples** (`feasible = False`): `z` is finite but has no optimality meaning — for the
exact backend the minimiser of the objective with some linearly independent set of rows held with
equality (the candidate of least violation, or the dual method's last iterate), for qpth its answer
where finite, else the unconstrained minimiser `−Q⁻¹q`. It carries zero gradient, and its multipliers
are 0: a problem without a solution gives no training signal (the safety layer's elastic mode is the
way to learn from such states).

## Gradients

On a sample whose active set `A` is locally constant (strict complementarity), `z` is the solution of
the linear KKT system `[Q G_Aᵀ; G_A 0] [z; λ_A] = [−q; h_A]`, and its derivative is that of this system
(the implicit-function theorem): exactly what autograd through one batched linear solve gives. On a
sample with `feasible = False`, `z` has no meaning and carries zero gradient.

## Backends

* `"exact"` (default): finds the active set exactly — by enumerating every linearly independent
  candidate set when that is cheap (at most `ENUMERATION_MAX_SETS` sets: the safety QP, `n = 3` with up
  to 9 rows, has 28–70), else by a batched Goldfarb–Idnani dual active-set method — without gradient
  tracking, in float64, then does the one differentiable KKT solve. Detects infeasibility. Matches
  quadprog to 1e-11 on the tests' instances. See `hdsc_torch.qp._exact`. With `compile=True` the same
  backend runs as compiled fixed-shape programs (the enumeration on a fixed candidate list, or the dual
  method on `min(n, k)` slots inside one `torch.while_loop`; `hdsc_torch.qp._compiled`): on the safety
  layer's sizes at batch 1,024 1.2–5.4× faster than eager once compiled (`benchmarks/qp.py --sweep`),
  after one compilation per batch shape and row structure.
* `"qpth"`: `qpth.qp.QPFunction` (a batched interior-point method, OptNet) in float64 with its forward
  and backward, configured for accuracy, each answer certified against a verified KKT point, uncertified
  samples screened for infeasibility and retried on rescaled problems; non-finite results replaced.
  10–25× slower than `"exact"` on the safety QP. See `hdsc_torch.qp._qpth`.

Inputs of any floating dtype and device are accepted (all four alike); results come back in that dtype
and on that device. The active-set selection always runs in float64.

`hdsc_torch.qp.testing` generates instances shaped like the safety QP and solves them with quadprog, the
trusted reference of the tests and benchmarks.

## Example

    >>> import torch
    >>> from hdsc_torch.qp import solve
    >>> Q = torch.eye(2, dtype=torch.float64)
    >>> q = torch.tensor([[-2.0, -1.0]], dtype=torch.float64)  # unconstrained minimum at (2, 1)
    >>> G = torch.tensor([[1.0, 0.0]], dtype=torch.float64)  # z₁ ≤ 1
    >>> h = torch.tensor([[1.0]], dtype=torch.float64)
    >>> sol = solve(Q, q, G, h)
    >>> sol.z.tolist(), sol.multipliers.tolist(), sol.feasible.tolist()
    ([[1.0, 1.0]], [[1.0]], [True])
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor

from hdsc_torch._config import check_option

from ._common import QPSolution, validate
from ._compiled import COMPILED_ENUMERATION_MAX_SETS, solve_compiled
from ._exact import ENUMERATION_MAX_SETS, Method, count_candidate_sets, solve_exact
from ._qpth import solve_qpth

__all__ = [
    "COMPILED_ENUMERATION_MAX_SETS",
    "ENUMERATION_MAX_SETS",
    "Backend",
    "Method",
    "QPSolution",
    "count_candidate_sets",
    "solve",
]

Backend = Literal["exact", "qpth"]


def solve(
    Q: Tensor,
    q: Tensor,
    G: Tensor,
    h: Tensor,
    backend: Backend = "exact",
    *,
    method: Method = "auto",
    rtol: float = 1e-9,
    compile: bool = False,
    max_iter: int | None = None,
    cert_tol: float = 1e-6,
) -> QPSolution:
    """Solve `min ½zᵀQz + qᵀz s.t. Gz ≤ h` for every sample of a batch.

    Args:
        Q: `(B, n, n)` or `(n, n)`, symmetric positive definite (only `½(Q + Qᵀ)` is used).
        q: `(B, n)`.
        G: `(B, k, n)` or `(k, n)`; `k = 0` is allowed (unconstrained).
        h: `(B, k)`.
        backend: `"exact"` (default) or `"qpth"`.
        method: exact backend only. `"auto"` enumerates active sets when at most
            `ENUMERATION_MAX_SETS` candidate sets remain after structural pruning, else runs the dual
            (Goldfarb–Idnani) method; `"enumerate"` / `"dual"` force one.
        rtol: tolerance of the KKT tests (the exact backend's selection and verification; for qpth, of
            the verified point its answers are certified against): a row holds when its residual, as
            a `Q`-norm distance, is at most `rtol (‖z₀‖_Q + |hᵢ|/‖Gᵢ‖_{Q⁻¹}) + 1000 ε ‖λ̂‖₁`
            (`z₀ = −Q⁻¹q`, `λ̂` the multipliers in the same units); see `hdsc_torch.qp._rowspace`.
        compile: exact backend only: run the solve as compiled fixed-shape programs
            (`torch.compile`; `hdsc_torch.qp._compiled`): the same active sets, flags and gradients as
            the eager backend (the enumeration on a fixed candidate list up to
            `COMPILED_ENUMERATION_MAX_SETS` sets, else the dual method on `min(n, k)` slots inside one
            `torch.while_loop`), 1.2–5.4× faster at batch 1,024 once compiled. Each new batch shape,
            row structure or gradient mode is one more compilation (15–35 s on 2 CPU cores, read back
            from inductor's on-disk cache in later processes): for fixed shapes.
        max_iter: the dual method's iteration limit (default `10 (k + n) + 20`) or qpth's `maxIter`
            (default 100).
        cert_tol: qpth backend only: qpth's answer is certified (`optimal = True`) when it is within
            `cert_tol (1 + ‖z*‖_∞)` of a verified KKT point `z*`.

    Returns:
        A `QPSolution` whose tensors have the dtype and device of the inputs.

    Raises:
        TypeError: an argument is not a tensor.
        ValueError: a shape, dtype or device mismatch, a non-finite entry, a `Q` that is not positive
            definite, or an unknown backend / method; the message names the parameter and says what it
            must be and what it got.
    """
    check_option("backend", backend, Backend)
    p = validate(Q, q, G, h)
    if backend == "exact":
        if compile:
            return solve_compiled(p, method=method, rtol=rtol, max_iter=max_iter)
        return solve_exact(p, method=method, rtol=rtol, max_iter=max_iter)
    return solve_qpth(p, max_iter=100 if max_iter is None else max_iter, cert_tol=cert_tol, rtol=rtol)
