"""A QP that is right in any units (issue 21): the layer solves its QP in box units (u = c + r ⊙ û,
`hdsc_torch.layer.SafetyLayer._box_scale`), so the same physical problem written in N and in kN gives the same
physical control, the user's p is never overridden by a unit-dependent cap, and the answer equals quadprog's
on the documented objective whatever the scale of Q."""

import numpy as np
import pytest
import torch

from hdsc_torch import BarrierTower, LyapunovTower, SafetyLayer
from hdsc_torch.qp.testing import quadprog_reference
from hdsc_torch.systems import ControlAffineSDE

D = torch.float64


class UnitsTestPointMass(ControlAffineSDE):
    """A point mass in `dim` = 1 or 2 dimensions: state (position (m), velocity (m/s)), pushed by a force u in
    units of `unit` newtons (1: N, 1000: kN): ṗ = v, v̇ = unit · u / mass; velocity noise of a fixed size
    (m s^−3/2), so that Σ does not depend on the units of u."""

    def __init__(self, *, dim: int = 1, mass: float = 1e4, unit: float = 1.0, sigma: float = 0.05):
        self.state_dim, self.control_dim, self.noise_dim = 2 * dim, dim, dim
        self.dim, self.mass, self.unit, self.sigma = dim, mass, unit, sigma
        super().__init__()

    def f(self, x):
        k = self.dim
        return torch.cat([x[:, k:], torch.zeros_like(x[:, k:])], dim=1)

    def G(self, x):
        k = self.dim
        G = torch.zeros(x.shape[0], 2 * k, k, dtype=x.dtype, device=x.device)
        G[:, k:, :] = torch.eye(k, dtype=x.dtype, device=x.device) * (self.unit / self.mass)
        return G

    def diffusion(self, x):
        k = self.dim
        S = torch.zeros(x.shape[0], 2 * k, k, dtype=x.dtype, device=x.device)
        S[:, k:, :] = torch.eye(k, dtype=x.dtype, device=x.device) * self.sigma
        return S


def wall(x):
    """h = 5 − p: a wall at 5 m (relative degree 2 through the force)."""
    return 5.0 - x[:, 0]


def lyapunov_1d(x):
    """V = ½((p − 8)² + (p − 8 + v)²): the goal, 8 m, lies behind the wall (relative degree 1)."""
    e = x[:, 0] - 8.0
    return 0.5 * (e**2 + (e + x[:, 1]) ** 2)


def obstacle(x):
    """h = ‖p − (2, 2)‖² − 0.5²."""
    return (x[:, 0] - 2.0) ** 2 + (x[:, 1] - 2.0) ** 2 - 0.25


def lyapunov_2d(x):
    """V = ½ Σ_i ((p_i − 4)² + (p_i − 4 + v_i)²)."""
    e = x[:, :2] - 4.0
    return 0.5 * (e**2 + (e + x[:, 2:]) ** 2).sum(1)


def layer_1d(unit, p, Q_newton=1e-6, force=1e4):
    """The cart in units of `unit` N: Q (per unit²) = Q_newton · unit², the box ±force N = ±force/unit."""
    system = UnitsTestPointMass(dim=1, unit=unit)
    barrier = BarrierTower(system, wall, 2, gamma=[1.0, 1.0], alpha=[2.0, 2.0])
    lyap = LyapunovTower(system, lyapunov_1d, 1, d=0.5)
    F = force / unit
    return SafetyLayer(system, [barrier], lyap, Q=[Q_newton * unit**2], p=p, u_lo=[-F], u_hi=[F])


def states_1d(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([0.0, -1.0], dtype=D), torch.tensor([4.5, 2.0], dtype=D)
    return lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=D)


def posed_qp(layer, res, u_ref):
    """The documented objective on the rows the layer returned, in `hdsc_torch.qp` form, in the layer's own
    (physical) units: z = (u, δ), min ½(u − u_ref)ᵀQ(u − u_ref) + ½pδ² s.t. −b_kᵀu ≤ a_k (where tower k is
    in its domain), −eᵀu − δ ≤ c, u ≤ u_hi, −u ≤ −u_lo."""
    B, K, m = res.b.shape
    Q = layer.Q
    H = torch.zeros(B, m + 1, m + 1, dtype=D)
    H[:, :m, :m] = Q
    H[:, m, m] = layer.p
    q = torch.cat([-(u_ref @ Q), torch.zeros(B, 1, dtype=D)], dim=1)
    on = res.barrier_in_domain
    b = torch.where(on[..., None], res.b, 0.0)
    a = torch.where(on, res.a, 1.0)
    rows = [
        torch.cat([-b, torch.zeros(B, K, 1, dtype=D)], dim=2),
        torch.cat([-res.e, -torch.ones(B, 1)], 1)[:, None],
    ]
    rhs = [a, res.c[:, None]]
    eye = torch.eye(m, m + 1, dtype=D).expand(B, m, m + 1)
    rows += [eye, -eye]
    rhs += [layer.u_hi.expand(B, m), -layer.u_lo.expand(B, m)]
    return H, q, torch.cat(rows, 1).detach(), torch.cat(rhs, 1).detach()


P_VALUES = (2.0, 2e1, 2e2, 2e3, 2e4, 2e5, 2e6)


def test_newtons_and_kilonewtons_give_the_same_physical_control_for_every_p():
    """Q = 1e−6 N⁻² on a 10-tonne cart with ±10 kN (the issue's case: before the box scaling, the slack weight
    cap relative to max diag Q overrode p, and p = 2, 2e3, 2e6 returned the same control in N)."""
    x = states_1d(400)
    controls = {}
    for p in P_VALUES:
        newton, kilo = layer_1d(1.0, p), layer_1d(1000.0, p)
        xs = x[newton.solve(x).in_domain]
        assert xs.shape[0] > 200
        res_n, res_k = newton.solve(xs), kilo.solve(xs)
        u_n, u_k = res_n.u.detach(), 1000.0 * res_k.u.detach()
        # the same physical control to 1e−9 relative (of the control, or of 1 N where it is smaller), on the
        # infeasible states (the elastic problem, also solved in box units) too
        assert torch.equal(res_n.feasible, res_k.feasible) and 0 < int((~res_n.feasible).sum()) < 50
        err = ((u_n - u_k).abs() / u_n.abs().clamp_min(1.0)).max()
        assert float(err) <= 1e-9, (p, float(err))
        torch.testing.assert_close(res_n.delta, res_k.delta, rtol=1e-9, atol=1e-12)
        # where no safeguard binds the answer is the posed QP's: quadprog on the documented objective in N.
        # The δ weight cap binds (and is reported) only where the posed weight p s² exceeds 1e6 times the cost
        # of the control's half-box, here p = 2e6 on about a fifth of the states; there the answer moves by
        # O(1/cap) (measured 1.1e−6 of the box).
        assert not bool(res_n.target_scaled.any())
        capped = res_n.slack_weight_capped.numpy()
        assert torch.equal(res_n.slack_weight_capped, res_k.slack_weight_capped)
        assert not capped.any() if p < 1e6 else 0 < capped.sum() < 0.5 * len(capped)
        ok_n = res_n.feasible.numpy()
        ref, _, ok = quadprog_reference(*posed_qp(newton, res_n, torch.zeros(xs.shape[0], 1, dtype=D)))
        assert ok[ok_n].all()
        err = np.abs(u_n.numpy()[:, 0] - ref[:, 0]) / 1e4  # in box half-widths
        assert float(err[ok_n & ~capped].max()) <= 1e-10, (p, float(err[ok_n & ~capped].max()))
        if capped.any():
            assert float(err[ok_n & capped].max()) <= 1e-5
        controls[p] = (newton.solve(x).in_domain, newton.solve(x).u.detach())
    # p is the user's: the controls differ across p (the Lyapunov row is relaxed on most of these states)
    mask = controls[2.0][0] & controls[2e6][0]
    moved = (controls[2.0][1][mask] - controls[2e6][1][mask]).abs() > 10.0  # 10 N
    assert float(moved.double().mean()) > 0.3, float(moved.double().mean())


#: Q's diagonal, per N² of each control: scales 1e−8 … 1e8, and cost ratios between the two controls, in box
#: units (Q_ii r_i²), up to 2.8e6. Past about 1e9 the exact solver's test of linear independence, made in the
#: objective's metric (`hdsc_torch.qp._rowspace`: a pivot of M = G Q⁻¹ Gᵀ below 1e−10), declares the rows of a
#: vertex dependent: feasible states come back infeasible (the strict xfail below documents it).
Q_CASES = [
    (1e-8, 1e-8),
    (1e8, 1e8),
    (1e-8, 1e-4),
    (1e4, 1e8),
    (1e-6, 1e2),
    (1e2, 1e-2),
    (1e-4, 1e-8),
    (1e-8, 1.0),
    (1e-8, 1e-2),
    pytest.param((1.0, 1e-8), marks=pytest.mark.xfail(strict=True, reason="cost ratio 3.6e9: pivot test")),
]


@pytest.mark.parametrize("q_diag", Q_CASES)
def test_layer_equals_quadprog_for_badly_scaled_Q(q_diag):
    """A planar point mass, an obstacle (r_b = 2), a goal (r_l = 1); Q's diagonal entries 1e−8 … 1e8 in
    several combinations, p = 10 · max_i Q_ii r_i² (r the box half-widths) so that the δ weight cap
    (`_MAX_SLACK_WEIGHT`) stays far away; u_ref spread over twice the box. 300 real states each."""
    system = UnitsTestPointMass(dim=2, mass=1.0)
    barrier = BarrierTower(system, obstacle, 2, gamma=[1.0, 1.0], alpha=[2.0, 2.0])
    lyap = LyapunovTower(system, lyapunov_2d, 1, d=0.0)
    box = torch.tensor([3.0, 0.5], dtype=D)
    Q = torch.tensor(q_diag, dtype=D)
    p = 10.0 * float((Q * box**2).max())
    layer = SafetyLayer(system, [barrier], lyap, Q=Q.tolist(), p=p, u_lo=(-box).tolist(), u_hi=box.tolist())
    g = torch.Generator().manual_seed(1)
    lo = torch.tensor([0.0, 0.0, -1.0, -1.0], dtype=D)
    hi = torch.tensor([4.0, 4.0, 1.0, 1.0], dtype=D)
    x = lo + (hi - lo) * torch.rand(1500, 4, generator=g, dtype=D)
    x = x[layer.solve(x).in_domain][:300]
    assert x.shape[0] == 300
    u_ref = (2.0 * torch.rand(300, 2, generator=g, dtype=D) - 1.0) * 2.0 * box
    res = layer.solve(x, u_ref)
    feasible = res.feasible.numpy()
    assert feasible.sum() > 250 and bool(res.certified[res.feasible].all())
    assert not bool(res.slack_weight_capped.any()) and not bool(res.target_scaled.any())
    # quadprog's own tolerances are absolute: it gets the documented objective divided by its largest
    # diagonal entry (a positive factor, the same minimiser), in the user's units of u
    H, q, G, h = posed_qp(layer, res, u_ref)
    scale = H.diagonal(dim1=1, dim2=2).amax(1)
    ref, _, ok = quadprog_reference(H / scale[:, None, None], q / scale[:, None], G, h)
    assert (ok == feasible).all()  # quadprog agrees on which states are infeasible
    u = res.u.detach().numpy()
    err = np.abs(u - ref[:, :2])[feasible] / box.numpy()
    assert float(err.max()) <= 1e-8, float(err.max())
    # a mixture: active barrier rows, active bounds, a relaxed Lyapunov row
    row = (res.a[:, 0] + (res.b[:, 0] * res.u).sum(1)).detach()
    at_bound = ((res.u.detach().abs() - box).abs() < 1e-9 * box).any(1)
    assert int((row.abs() < 1e-9 * res.a[:, 0].detach().abs().clamp_min(1.0)).sum()) >= 5
    assert int(at_bound.sum()) >= 5 and int((res.delta.detach() > 0).sum()) >= 5
