"""The coupled elastic arm, and the fast engine's translation of small dense linear algebra it relies on.

- `torch.linalg.solve`, `inv`/`inverse` and `det` of 1 × 1 to 3 × 3 (batched) matrices are translated by
  closed forms: the generated code equals torch's to 1e−12, and towers that use them equal the reference
  engine; a 4 × 4 matrix falls back with a message naming the op and the size.
- `ElasticArm`: its D, C, g are the Euler–Lagrange equations of two uniform rods, θ̈ from `solve` equals the
  closed-form 2 × 2 inverse, and its r = 4 barrier tower on h = π² − θ₁² agrees between the engines
  (relative degree 4 accepted, 3 and 5 rejected).
"""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import symengine as se
import torch

from hdsc_torch import BarrierTower
from hdsc_torch.classk import Cubic
from hdsc_torch.engines._symbolic.capture import UnsupportedError, translate
from hdsc_torch.engines._symbolic.codegen import generate
from hdsc_torch.engines.fast import FastEngineFallbackWarning
from hdsc_torch.systems import ControlAffineSDE, ElasticArm, build_system

D = torch.float64


def theta1_h(x):
    """h = π² − θ₁²."""
    return math.pi**2 - x[:, 0] ** 2


def assert_rel(ours, theirs, rtol, what):
    """|ours − theirs| ≤ rtol·|theirs| + 1e−3·rtol·max|theirs| (relative, floored)."""
    ours, theirs = ours.detach(), theirs.detach()
    assert ours.shape == theirs.shape, f"{what}: shape {tuple(ours.shape)} vs {tuple(theirs.shape)}"
    scale = float(theirs.abs().max()) if theirs.numel() else 0.0
    torch.testing.assert_close(
        ours, theirs, rtol=rtol, atol=rtol * 1e-3 * scale, msg=lambda m: f"{what}: {m}"
    )


# -- the translation of solve, inv, det ------------------------------------------------------------------


def generated(fn, n, x):
    """`fn` translated to expressions of one sample and compiled back to torch, evaluated at x (B, n)."""
    states, out = translate(fn, n)
    out = np.asarray(out, dtype=object)
    program = generate("translated", list(out.reshape(-1)), states, [])
    return torch.stack(program(x, []), dim=1).reshape(x.shape[0], *out.shape[1:])


def matrices_and_rhs(k, batch=64, seed=0):
    """x (B, k² + k): a well-conditioned k × k matrix 2I + 0.3 N/√k (row-major) and a right-hand side."""
    g = torch.Generator().manual_seed(seed + k)
    x = torch.randn(batch, k * k + k, generator=g, dtype=D)
    x[:, : k * k] = 2.0 * torch.eye(k, dtype=D).flatten() + 0.3 * x[:, : k * k] / math.sqrt(k)
    return x


def linalg_cases(k):
    def A(x):
        return x[:, : k * k].reshape(-1, k, k)

    def b(x):
        return x[:, k * k :]

    def stacked(x):  # an extra batch dimension inside the sample: (B, 2, k, k)
        return torch.stack([A(x), A(x).mT + 0.5 * torch.eye(k, dtype=x.dtype)], dim=1)

    return {
        "solve vector": lambda x: torch.linalg.solve(A(x), b(x)),
        "solve matrix": lambda x: torch.linalg.solve(A(x), A(x).mT + 1.0),
        "solve left=False": lambda x: torch.linalg.solve(A(x), A(x).mT + 1.0, left=False),
        "solve stacked": lambda x: torch.linalg.solve(stacked(x), b(x)[:, None, :, None].expand(-1, 2, k, 1)),
        "solve_ex": lambda x: torch.linalg.solve_ex(A(x), b(x))[0],
        "inv": lambda x: torch.linalg.inv(A(x)),
        "inverse @ b": lambda x: (torch.inverse(A(x)) @ b(x).unsqueeze(-1)).squeeze(-1),
        "inv_ex stacked": lambda x: torch.linalg.inv_ex(stacked(x))[0],
        "det": lambda x: torch.linalg.det(A(x)),
        "det stacked": lambda x: torch.det(stacked(x)),
        "det · inv": lambda x: torch.linalg.det(A(x))[:, None, None] * torch.linalg.inv(A(x)),
    }


@pytest.mark.parametrize("k", [1, 2, 3])
def test_translated_solve_inv_det_equal_torch(k):
    x = matrices_and_rhs(k)
    for name, fn in linalg_cases(k).items():
        assert_rel(generated(fn, k * k + k, x), fn(x), 1e-12, f"{k}×{k} {name}")


def test_translated_inverse_and_det_are_exact():
    """At rational matrices the translated inverse is exactly A⁻¹ (A A⁻¹ = I in exact arithmetic), and the
    determinant exactly det A: closed forms, no rounding inside the expressions."""
    states, (inv, det) = translate(
        lambda x: (torch.linalg.inv(x.reshape(-1, 3, 3)), torch.det(x.reshape(-1, 3, 3))), 9
    )
    rng = np.random.default_rng(0)
    for _ in range(3):
        values = [
            se.Rational(int(p), int(q))
            for p, q in zip(rng.integers(-9, 10, 9), rng.integers(1, 5, 9), strict=True)
        ]
        A = np.array(values, dtype=object).reshape(3, 3)
        exact_det = se.Matrix(A.tolist()).det()
        if exact_det == 0:
            continue
        at = dict(zip(states, values, strict=True))
        inverse = np.array([[inv[0, i, j].subs(at) for j in range(3)] for i in range(3)], dtype=object)
        assert det[0].subs(at) == exact_det
        product = np.matmul(A, inverse)
        assert all(product[i, j] == (1 if i == j else 0) for i in range(3) for j in range(3)), product


@pytest.mark.parametrize(
    ("fn", "op"),
    [
        (
            lambda x: torch.linalg.solve(x[:, :16].reshape(-1, 4, 4), x[:, 16:]),
            "aten._linalg_solve_ex.default",
        ),
        (lambda x: torch.linalg.inv(x[:, :16].reshape(-1, 4, 4)), "aten.linalg_inv_ex.default"),
        (lambda x: torch.linalg.det(x[:, :16].reshape(-1, 4, 4)), "aten._linalg_det.default"),
    ],
    ids=["solve", "inv", "det"],
)
def test_4x4_is_unsupported_naming_the_op(fn, op):
    with pytest.raises(UnsupportedError, match=re.escape(f"{op} on a 4×4 matrix")):
        translate(fn, 20)


class LinalgSystem(ControlAffineSDE):
    """A user system written with a k × k solve in f and an inverse and a determinant in Σ (k = 2, 3, 4).

    M(x) = 2I + 0.2 [sin x_i cos x_j]_ij + 0.1 diag(x);  f = [x_1, …, x_{k−1}, 0] + 0.1 M⁻¹ tanh(x);
    G = e_k;  Σ = 0.05 det M · (M⁻¹)_{:, :1}: h(x_0) has relative degree ≥ 2 with noise in every level.
    """

    control_dim, noise_dim = 1, 1

    def __init__(self, size: int = 3):
        self.state_dim = size
        super().__init__()
        self.size = size

    def M(self, x):
        k = self.size
        return (
            2.0 * torch.eye(k, dtype=x.dtype)
            + 0.2 * torch.sin(x)[:, :, None] * torch.cos(x)[:, None, :]
            + 0.1 * x[:, :, None] * torch.eye(k, dtype=x.dtype)
        )

    def f(self, x):
        shift = torch.cat([x[:, 1:], torch.zeros_like(x[:, :1])], dim=1)
        return shift + 0.1 * torch.linalg.solve(self.M(x), torch.tanh(x))

    def G(self, x):
        G = x.new_zeros(x.shape[0], self.size, 1)
        G[:, -1, 0] = 1.0
        return G

    def diffusion(self, x):
        M = self.M(x)
        return 0.05 * torch.linalg.det(M)[:, None, None] * torch.linalg.inv(M)[:, :, :1]


def linalg_tower(size, engine):
    return BarrierTower(
        LinalgSystem(size), lambda x: 1.0 - x[:, 0] ** 2, 2, gamma=0.3, alpha=2.0, engine=engine
    )


@pytest.mark.parametrize("size", [2, 3])
def test_tower_through_solve_inv_det_matches_reference(size):
    """Levels, the row and its x-gradient through the translated solve, inverse and det (Σ(x) enters)."""
    fast, ref = linalg_tower(size, "fast"), linalg_tower(size, "reference")
    g = torch.Generator().manual_seed(11)
    x = 0.3 * torch.randn(8, size, generator=g, dtype=D)
    x_fast, x_ref = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    ev_fast, ev_ref = fast.evaluate(x_fast), ref.evaluate(x_ref)
    assert fast._engine._fallback_reason is None
    for name in ("levels", "a", "b"):
        assert_rel(getattr(ev_fast, name), getattr(ev_ref, name), 1e-10, name)
    (g_fast,) = torch.autograd.grad(ev_fast.a.sum() + ev_fast.b.sum(), [x_fast])
    (g_ref,) = torch.autograd.grad(ev_ref.a.sum() + ev_ref.b.sum(), [x_ref])
    assert_rel(g_fast, g_ref, 1e-10, "d(a + b)/dx")


def test_4x4_solve_falls_back_with_a_clear_message():
    x = 0.3 * torch.randn(4, 4, dtype=D)
    with pytest.warns(FastEngineFallbackWarning, match=r"aten\._linalg_solve_ex\.default on a 4×4 matrix"):
        ev_fast = linalg_tower(4, "fast").evaluate(x)
    ev_ref = linalg_tower(4, "reference").evaluate(x)
    for name in ("levels", "a", "b"):
        torch.testing.assert_close(getattr(ev_fast, name), getattr(ev_ref, name), rtol=0, atol=0)


# -- the elastic arm -------------------------------------------------------------------------------------


def arm_states(count, seed=0, theta1=1.0, spread=0.1):
    """Random arm states: θ₁ uniform in [−theta1, theta1], the other coordinates spread · N(0, 1)."""
    g = torch.Generator().manual_seed(seed)
    x = spread * torch.randn(count, 8, generator=g, dtype=D)
    x[:, 0] = theta1 * (2.0 * torch.rand(count, generator=g, dtype=D) - 1.0)
    return x


def test_arm_is_a_registered_system_with_validated_constants():
    arm = ElasticArm(m2=0.7, k=50.0, closed_form_inverse=True, u_lo=(-5, -5), u_hi=(5, 5))
    again = build_system(arm.config())
    assert type(again) is ElasticArm and again.config() == arm.config()
    x = arm_states(5)
    f, G, S = arm.dynamics(x)
    assert f.shape == (5, 8) and G.shape == (5, 8, 2) and S.shape == (5, 8, 2)
    torch.testing.assert_close(S, 0.05 * G, rtol=0, atol=0)
    assert G[0, ElasticArm.DTHETA1M, 0] == G[0, ElasticArm.DTHETA2M, 1] == 1.0 / arm.Jm
    assert int((G != 0).sum()) == 5 * 2
    for kwargs, message in (
        ({"m1": 0.0}, "m1 must be > 0, got 0.0"),
        ({"l2": -1.0}, "l2 must be > 0, got -1.0"),
        ({"xi": -0.1}, "xi must be >= 0, got -0.1"),
        ({"closed_form_inverse": 1}, "closed_form_inverse must be a bool, got 1"),
    ):
        with pytest.raises(ValueError, match=message):
            ElasticArm(**kwargs)


def test_arm_is_the_euler_lagrange_equations_of_two_uniform_rods():
    """D θ̈ + C θ̇ + g = d/dt ∂T/∂θ̇ − ∂T/∂θ + ∂P/∂θ with T, P from the rods' kinematics (autograd), and f's
    accelerations satisfy the link and motor equations of the module docstring."""
    arm = ElasticArm(m1=1.3, m2=0.6, l1=0.9, l2=1.1, g=9.81)
    lc1, lc2, I1, I2 = 0.45, 0.55, 1.3 * 0.9**2 / 12, 0.6 * 1.1**2 / 12

    def kinetic(q, dq):  # centres of mass of the rods (θ₁ from the downward vertical, θ₂ relative)
        p1 = lambda q: torch.stack([lc1 * torch.sin(q[0]), -lc1 * torch.cos(q[0])])  # noqa: E731
        p2 = lambda q: torch.stack(  # noqa: E731
            [
                0.9 * torch.sin(q[0]) + lc2 * torch.sin(q[0] + q[1]),
                -0.9 * torch.cos(q[0]) - lc2 * torch.cos(q[0] + q[1]),
            ]
        )
        v1 = torch.func.jvp(p1, (q,), (dq,))[1]
        v2 = torch.func.jvp(p2, (q,), (dq,))[1]
        spin = I1 * dq[0] ** 2 + I2 * (dq[0] + dq[1]) ** 2
        return 0.5 * (1.3 * v1 @ v1 + 0.6 * v2 @ v2 + spin)

    def potential(q):
        return -9.81 * (
            1.3 * lc1 * torch.cos(q[0]) + 0.6 * (0.9 * torch.cos(q[0]) + lc2 * torch.cos(q[0] + q[1]))
        )

    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        q, dq, ddq = (torch.randn(2, generator=g, dtype=D) for _ in range(3))
        momentum = lambda q, dq: torch.func.grad(kinetic, argnums=1)(q, dq)  # noqa: E731
        dp_dq, dp_ddq = torch.func.jacrev(momentum, argnums=(0, 1))(q, dq)
        lagrange = dp_dq @ dq + dp_ddq @ ddq - torch.func.grad(kinetic)(q, dq) + torch.func.grad(potential)(q)
        Dm = arm.inertia_matrix(q[None])[0]
        ours = Dm @ ddq + arm.coriolis_matrix(q[None], dq[None])[0] @ dq + arm.gravity_torque(q[None])[0]
        assert_rel(ours, lagrange, 1e-12, "D θ̈ + C θ̇ + g")
        assert_rel(Dm, dp_ddq, 1e-12, "D = ∂²T/∂θ̇²")

    x = arm_states(16, seed=2)
    f = arm.f(x)
    theta, theta_m, dtheta = x[:, :2], x[:, 2:4], x[:, 4:6]
    lhs = (arm.inertia_matrix(theta) @ f[:, 4:6, None]).squeeze(2)
    lhs = (
        lhs + (arm.coriolis_matrix(theta, dtheta) @ dtheta[:, :, None]).squeeze(2) + arm.gravity_torque(theta)
    )
    assert_rel(lhs, -arm.k * (theta - theta_m) - arm.xi * dtheta, 1e-12, "link equation")
    assert_rel(f[:, 6:8], arm.k * (theta - theta_m) / arm.Jm, 1e-14, "motor equation")
    assert_rel(f[:, :4], x[:, 4:], 0.0, "kinematics")


def test_solve_and_closed_form_inverse_give_the_same_arm():
    x = arm_states(256, seed=3)
    x[:, 1] = math.pi * (2.0 * torch.rand(256, dtype=D) - 1.0)  # every elbow angle, D least well conditioned
    solved, closed = ElasticArm(), ElasticArm(closed_form_inverse=True)
    assert_rel(solved.link_accelerations(x), closed.link_accelerations(x), 1e-12, "θ̈")
    assert_rel(solved.f(x), closed.f(x), 1e-12, "f")


def test_max_step_bounds_the_fastest_mode():
    arm = ElasticArm()
    fastest = 0.0
    for th1 in torch.linspace(-math.pi, math.pi, 7, dtype=D):
        for th2 in torch.linspace(-math.pi, math.pi, 9, dtype=D):
            x = torch.zeros(8, dtype=D)
            x[0], x[1], x[2], x[3] = th1, th2, th1, th2
            jac = torch.autograd.functional.jacobian(lambda z: arm.f(z[None])[0], x)
            fastest = max(fastest, float(torch.linalg.eigvals(jac).abs().max()))
    assert 0.8 * 0.1 / fastest <= arm.max_step() <= 0.1 / fastest
    assert math.ceil(0.01 / arm.max_step()) == 6  # the module docstring's claim for the defaults


def arm_tower(engine, r=4, **system):
    alpha = [1.0, Cubic(2.0, 0.1), 1.5, 2.0, 1.0][:r]
    gamma = [0.8, 1.2, 0.9, 1.1, 1.0][:r]
    return BarrierTower(ElasticArm(**system), theta1_h, r, gamma, alpha, engine=engine)


@pytest.mark.parametrize("closed_form_inverse", [False, True], ids=["solve", "closed-form"])
def test_arm_r4_tower_fast_equals_reference(closed_form_inverse):
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        fast = arm_tower("fast", closed_form_inverse=closed_form_inverse)
        x = arm_states(16, seed=4, theta1=2.0, spread=0.5)  # rates of 0.5 rad/s: Coriolis terms matter
        ev_fast = fast.evaluate(x)  # checks the relative degree and the domain (every level > 0)
    ref = arm_tower("reference", closed_form_inverse=closed_form_inverse)
    ev_ref = ref.evaluate(x)
    assert fast._engine._fallback_reason is None
    assert ev_fast.levels.shape == (16, 4) and ev_fast.b.shape == (16, 2)
    for name in ("levels", "a", "b"):
        assert_rel(getattr(ev_fast, name), getattr(ev_ref, name), 1e-9, name)
    assert float(ev_ref.b.detach().abs().min()) > 0  # control authority at every state


def test_arm_relative_degree_4_accepted_3_and_5_rejected():
    x = arm_states(8, seed=5)
    arm_tower("fast").check_relative_degree(x)
    with pytest.raises(
        ValueError, match=r"relative_degree=3 contradicts the system: the top row must depend"
    ):
        arm_tower("fast", r=3).evaluate(x)
    with pytest.raises(ValueError, match=r"relative_degree=3 contradicts the system"):
        arm_tower("reference", r=3).evaluate(x)
    with pytest.raises(ValueError, match=r"relative_degree=5 contradicts the system: ∇psi_3·G must vanish"):
        arm_tower("fast", r=5).check_relative_degree(x)
