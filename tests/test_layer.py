"""SafetyLayer: the assembled QP against quadprog, infeasibility, persistence, use inside other models."""

from pathlib import Path

import numpy as np
import pytest
import torch
from systems_for_tests import (
    U_HI,
    U_LO,
    car_layer,
    car_states,
    layer_qp,
    near_obstacle_states,
    single_barrier_layer,
)

from hdsc_torch import BarrierTower, InfeasibleQPError, LyapunovTower, SafetyLayer, load_safety_layer
from hdsc_torch.functions import Ball, QuadraticLyapunov
from hdsc_torch.layer import FILE_FORMAT
from hdsc_torch.qp.testing import quadprog_reference
from hdsc_torch.systems import Unicycle

D = torch.float64


def states(n):
    """Admissible car states away from both obstacles of `car_layer`, moving at 0.5 … 1.5 m/s."""
    return car_states(n, low=(0.0, 1.6, -0.5, 0.5), high=(0.6, 2.2, 0.5, 1.5))


def test_layer_matches_quadprog_on_its_rows():
    layer = car_layer()
    x = states(64)
    u_ref = torch.randn(64, 2, dtype=D) * torch.tensor([2.0, 4.0], dtype=D)
    res = layer.solve(x, u_ref)
    assert bool(res.feasible.all())
    ref, _, ok = quadprog_reference(*layer_qp(res, u_ref, layer))
    assert ok.all()
    np.testing.assert_allclose(res.u.detach().numpy(), ref[:, :2], atol=1e-8, rtol=1e-8)
    np.testing.assert_allclose(res.delta.detach().numpy(), ref[:, 2], atol=1e-8)
    assert float(res.barrier_violation.detach().max()) < 1e-9
    # a mixture: some samples have an active bound, some not
    at_bound = ((res.u - torch.tensor(U_HI, dtype=D)).abs() < 1e-9) | (
        (res.u - torch.tensor(U_LO, dtype=D)).abs() < 1e-9
    )
    assert 0 < int(at_bound.any(1).sum()) < 64


def test_all_rows_inactive_returns_the_reference():
    car = Unicycle(sigma=0.1)
    far = BarrierTower(car, Ball([30.0, 30.0], 0.5), 2)
    layer = SafetyLayer(car, [far], None, Q=[1.0, 1.0], u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0])
    x = torch.tensor([[0.0, 0.0, 0.0, 1.0], [1.0, -1.0, 2.0, 0.5]], dtype=D)
    u_ref = torch.tensor([[0.3, -0.2], [-0.9, 0.9]], dtype=D)
    res = layer.solve(x, u_ref)
    torch.testing.assert_close(res.u, u_ref, atol=1e-12, rtol=0)
    assert float((res.a + torch.einsum("bkm,bm->bk", res.b, res.u)).detach().min()) > 0.1  # slack indeed


def test_u_ref_outside_the_box_is_projected_when_rows_are_slack():
    car = Unicycle(sigma=0.1)
    far = BarrierTower(car, Ball([30.0, 30.0], 0.5), 2)  # far away: its row is slack for small u
    layer = SafetyLayer(car, [far], None, Q=[1.0, 1.0], u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0])
    x = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=D)
    res = layer.solve(x, torch.tensor([[5.0, -7.0]], dtype=D))
    torch.testing.assert_close(res.u, torch.tensor([[1.0, -1.0]], dtype=D), atol=1e-12, rtol=0)
    assert bool(res.feasible.all())


def test_active_box_and_active_barrier_at_once():
    layer = single_barrier_layer()
    x = near_obstacle_states(400, layer)
    u_ref = torch.tensor([0.0, 6.0], dtype=D) + torch.randn(x.shape[0], 2, dtype=D) * torch.tensor(
        [8.0, 2.0], dtype=D
    )
    res = layer.solve(x, u_ref)
    assert float(res.feasible.double().mean()) > 0.5
    row = res.a[:, 0] + (res.b[:, 0] * res.u).sum(1)
    barrier_active = row.abs() < 1e-9 * res.a[:, 0].abs().clamp_min(1)
    box_active = ((res.u - torch.tensor(U_HI, dtype=D)).abs() < 1e-9).any(1) | (
        (res.u - torch.tensor(U_LO, dtype=D)).abs() < 1e-9
    ).any(1)
    both = torch.nonzero(barrier_active & box_active & res.feasible).flatten()
    assert both.numel() >= 5, "the sample must contain cases with a box bound and the barrier active at once"
    ref, _, ok = quadprog_reference(*layer_qp(res, u_ref, layer))
    assert ok[both.numpy()].all()
    np.testing.assert_allclose(res.u[both].detach().numpy(), ref[both.numpy(), :2], atol=1e-8)


def test_infeasible_samples_are_flagged_never_nan_elastic_reports_violation():
    tight = dict(u_lo=[-0.05, -0.05], u_hi=[0.05, 0.05])  # too little authority to turn or brake in time
    layer = single_barrier_layer(**tight)
    x = near_obstacle_states(400, layer)
    res = layer.solve(x)
    bad = ~res.feasible
    assert 0 < int(bad.sum()) < x.shape[0]
    assert bool(torch.isfinite(res.u).all()) and bool(torch.isfinite(res.delta).all())
    violation = res.barrier_violation.detach()
    assert float(violation[bad].min()) > 0 and float(violation[~bad].max()) < 1e-9
    assert bool(((res.u >= -0.05 - 1e-12) & (res.u <= 0.05 + 1e-12)).all())  # the box always holds
    # the elastic solution breaks the row by the least amount the box allows: compare with a scan
    i = int(torch.nonzero(bad)[0])
    grid = torch.linspace(-0.05, 0.05, 201, dtype=D)
    uu = torch.cartesian_prod(grid, grid)
    best = float((res.a[i, 0] + uu @ res.b[i, 0]).detach().max())
    assert best < 0 and abs(float(violation[i, 0]) + best) < 1e-3 * abs(best) + 1e-9
    with pytest.raises(InfeasibleQPError, match=r"infeasible for \d+ of \d+ samples \(indices \["):
        single_barrier_layer(mode="strict", **tight).solve(x)


def test_barrier_capacity_is_the_rows_best_value_in_the_box_and_its_sign_is_feasibility():
    """κ_k = max over the box of the normalised row k, against a 201 × 201 scan of the box (an LP over a box
    attains its maximum at a vertex, which the scan contains); one row: infeasible exactly where κ ≤ 0."""
    tight = dict(u_lo=[-0.05, -0.05], u_hi=[0.05, 0.05])
    layer = single_barrier_layer(**tight)
    x = near_obstacle_states(400, layer)
    res = layer.solve(x)
    kappa = layer.barrier_capacity(res).detach()[:, 0]
    grid = torch.linspace(-0.05, 0.05, 201, dtype=D)
    uu = torch.cartesian_prod(grid, grid)  # (201², 2)
    a, b = res.a.detach()[:, 0], res.b.detach()[:, 0]
    scan = (a[:, None] + b @ uu.T).max(dim=1).values / torch.linalg.vector_norm(
        torch.cat([a[:, None], b], 1), dim=1
    )
    torch.testing.assert_close(kappa, scan, atol=1e-12, rtol=1e-12)
    assert bool(((kappa > 0) == res.feasible).all()) and 0 < int((kappa <= 0).sum()) < x.shape[0]
    # differentiable with respect to the gains; +inf where the bound it would use is infinite
    kappa_sum = layer.barrier_capacity(res).sum()
    kappa_sum.backward()
    assert all(
        p.grad is not None and bool(torch.isfinite(p.grad).all())
        for p in layer.parameters()
        if p.requires_grad
    )
    open_box = single_barrier_layer(u_lo=[-0.05, -0.05], u_hi=[0.05, float("inf")])
    res_open = open_box.solve(x)
    kappa_open, b_open = open_box.barrier_capacity(res_open).detach()[:, 0], res_open.b.detach()[:, 0]
    torch.testing.assert_close(torch.isinf(kappa_open), b_open[:, 1] > 0)


def test_row_without_control_authority():
    """h = 1 − θ² has r = 1 through u_θ, whose column of G is v: at v = 0 the row has b = 0 exactly."""
    car = Unicycle(sigma=0.1)
    tower = BarrierTower(car, lambda x: 1 - x[:, 2] ** 2, 1, gamma=[0.5], alpha=[1.0])
    layer = SafetyLayer(car, [tower], None, Q=[1.0, 1.0], u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0])
    x = torch.tensor([[0.0, 0.0, 0.5, 0.0], [0.0, 0.0, 0.5, 1.0]], dtype=D)
    u_ref = torch.tensor([[0.8, 0.2], [0.8, 0.2]], dtype=D)
    res = layer.solve(x, u_ref)
    assert float(res.b[0].detach().abs().max()) == 0.0 and float(res.a[0, 0].detach()) > 0
    assert bool(res.feasible.all())
    torch.testing.assert_close(res.u[0], u_ref[0], atol=1e-12, rtol=0)  # no authority, no constraint
    assert float(res.b[1].detach().abs().max()) > 0


def test_gradients_flow_to_x_u_ref_and_every_parameter():
    car = Unicycle(sigma=0.1)
    barrier = BarrierTower(car, Ball([3.0, 2.5], 0.6), 2, gamma=[1.0, 1.0], alpha=[2.0, 2.0])
    lyap = LyapunovTower(car, QuadraticLyapunov([4.0, 4.0]), 2, upsilon=[1.0], beta=[1.0], d=1.0)
    layer = SafetyLayer(car, [barrier], lyap, Q=[1000.0, 10.0], p=1000.0, u_lo=U_LO, u_hi=U_HI)
    x = near_obstacle_states(64, layer)[:16].requires_grad_(True)
    u_ref = (torch.randn(x.shape[0], 2, dtype=D) * 3).requires_grad_(True)
    u = layer(x, u_ref)
    u.square().sum().backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0
    assert u_ref.grad is not None and float(u_ref.grad.abs().sum()) > 0
    for name, param in layer.named_parameters():
        assert param.grad is not None and bool(torch.isfinite(param.grad).all()), name
        assert float(param.grad.abs().sum()) > 0, name


def test_gradcheck_through_the_layer_with_an_active_barrier():
    layer = single_barrier_layer()
    x = near_obstacle_states(50, layer)
    a, b = layer.barriers[0].constraint(x)
    u_ref = -(a[:, None] + 1.0) * b / (b**2).sum(1, keepdim=True)  # breaks the row by 1: it is active
    inside = (u_ref.abs() < torch.tensor([8.0, 2.0], dtype=D)).all(1)
    i = int(torch.nonzero(inside)[0])
    xi, ui = x[i : i + 1].clone().requires_grad_(True), u_ref[i : i + 1].detach().clone().requires_grad_(True)
    res = layer.solve(xi, ui)
    a0 = float(res.a[0, 0].detach())
    assert abs(float((res.a[0, 0] + (res.b[0, 0] * res.u[0]).sum()).detach())) < 1e-9 * max(1.0, abs(a0))
    assert torch.autograd.gradcheck(lambda x, u: layer(x, u), (xi, ui), eps=1e-6, atol=1e-6, rtol=1e-5)


# -- persistence ---------------------------------------------------------------------------------------


def test_save_load_round_trip_is_bit_identical(tmp_path):
    layer = car_layer()
    with torch.no_grad():
        layer.barriers[0].log_weights.add_(0.123)
        layer.lyapunov.d.add_(0.5)
    x, u_ref = states(16), torch.randn(16, 2, dtype=D)
    layer.save(tmp_path / "layer.pt")
    loaded = load_safety_layer(tmp_path / "layer.pt")
    assert torch.equal(loaded(x, u_ref), layer(x, u_ref))
    assert loaded.config() == layer.config()
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_truncated_corrupted_and_wrong_version_files(tmp_path):
    layer = car_layer()
    good = tmp_path / "layer.pt"
    layer.save(good)
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.pt is not a readable hdsc_torch safety-layer file"):
        load_safety_layer(tmp_path / "truncated.pt")
    corrupted = bytearray(data)
    corrupted[100:160] = b"\x00" * 60
    (tmp_path / "corrupted.pt").write_bytes(bytes(corrupted))
    with pytest.raises(ValueError, match="corrupted.pt"):
        load_safety_layer(tmp_path / "corrupted.pt")
    payload = torch.load(good, weights_only=True)
    torch.save({**payload, "version": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="version 99; this hdsc_torch reads version 1"):
        load_safety_layer(tmp_path / "future.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not an hdsc_torch safety-layer file"):
        load_safety_layer(tmp_path / "other.pt")
    torch.save({**payload, "state_dict": {}}, tmp_path / "nostate.pt")
    with pytest.raises(ValueError, match="malformed safety-layer file"):
        load_safety_layer(tmp_path / "nostate.pt")
    with pytest.raises(FileNotFoundError):
        load_safety_layer(tmp_path / "missing.pt")
    assert payload["format"] == FILE_FORMAT


def test_saving_a_lambda_barrier_is_a_clear_error(tmp_path):
    car = Unicycle()
    layer = SafetyLayer(car, [BarrierTower(car, lambda x: x[:, 0] + 10, 2)])
    with pytest.raises(ValueError, match="h is a function, which cannot be saved as data"):
        layer.save(tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_loaded_layer_inside_another_model_trains_one_step(tmp_path):
    car_layer().save(tmp_path / "layer.pt")

    class SafePolicy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
            self.safety = load_safety_layer(tmp_path / "layer.pt")

        def forward(self, x):
            return self.safety(x, u_ref=self.policy(x.float()))

    model = SafePolicy()
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    x = states(32)
    before = [p.detach().clone() for p in model.policy.parameters()]
    u = model(x)
    assert u.dtype == torch.float32  # the dtype of the upstream network
    loss = ((u - torch.tensor([0.0, 2.0])) ** 2).mean()
    loss.backward()
    grads = [p.grad for p in model.policy.parameters()]
    assert all(g is not None and float(g.abs().sum()) > 0 for g in grads)
    assert model.safety.barriers[0].log_weights.grad is not None
    opt.step()
    assert any(not torch.equal(b, p) for b, p in zip(before, model.policy.parameters(), strict=True))


def test_huge_lyapunov_row_near_the_edge_of_its_domain_is_solved():
    """Nearly stopped (v = 0.002): χ_1 → 0⁺, the Lyapunov row is c ≈ −4e5, e ≈ (0.4, 9e4); solved, in the box.

    A regression from a three-obstacle rollout (γ = 10, α = 4, υ = β = 1, d = 0): before δ was rescaled the
    solver reported it infeasible and the elastic fallback returned u_v = 5 outside u_v ≤ 3. Minimising δ
    dominates: u = (u_θ max, u_v max).
    """
    from hdsc_torch.experiment import load_config

    paper = Path(__file__).parent.parent / "configs" / "car_three_obstacles_paper.yaml"
    config = load_config(paper)["model"]["layer"]
    for tower in config["barriers"]:
        tower.update(gamma=[10.0, 10.0], alpha=[4.0, 4.0])
    config["lyapunov"].update(upsilon=[1.0], beta=[1.0], d=0.0, decay=0.0)
    config["Q"] = [10.0, 1000.0]
    layer = SafetyLayer.from_config(config)
    x = torch.tensor(
        [[0.058332854586544115, 1.2799860308984712, 0.06101506107412315, 0.00198832905642143]], dtype=D
    )
    res = layer.solve(x)
    assert float(res.c.detach()) < -1e5
    assert bool(res.feasible.all())
    # within the 1e−6 trade-off of the capped δ weight (layer._MAX_SLACK_WEIGHT), which is reported
    assert bool(res.slack_weight_capped.all())
    torch.testing.assert_close(res.u, torch.tensor([[10.0, 3.0]], dtype=D), atol=1e-5, rtol=0)
    row = res.c + (res.e * res.u).sum(1) + res.delta
    assert abs(float(row.detach())) < 1e-6 * abs(float(res.c.detach()))  # δ closes the Lyapunov row exactly
