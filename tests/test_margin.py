"""The noise-aware margin (`hdsc_torch.margin`, `docs/theory.md` §7), checked by Monte Carlo.

* the oracle: a scalar Itô system whose barrier level is an Ornstein–Uhlenbeck process when the tightened
  HOCBF row is held active; the fraction of periods below 0 equals Φ(−z) for z ∈ {1, 2, 3} at
  Δt ∈ {0.02, 0.01, 0.005} (the stationary form);
* one period: from fixed states where the one-period margin binds, 10⁵ continuations give P(next ψ < 0) =
  Φ(−z) for both the reciprocal and the HOCBF tower;
* the engines agree on q = ‖∇ψ_{r−1}ᵀΣ‖² (fast against reference, values and gradients), the margin is
  differentiable, capped at the box's headroom, saved and loaded, and bad options are named.
"""

from __future__ import annotations

import math

import pytest
import torch

from hdsc_torch.classk import Linear
from hdsc_torch.layer import SafetyLayer, load_safety_layer
from hdsc_torch.margin import NoiseMargin
from hdsc_torch.systems import ChainOfIntegrators
from hdsc_torch.systems.base import ControlAffineSDE
from hdsc_torch.towers import BarrierTower, HOCBFTower, build_tower

F64 = torch.float64


def _phi(v: float) -> float:
    return 0.5 * math.erfc(-v / math.sqrt(2.0))


class Scalar(ControlAffineSDE):
    """dy = u dt + s dW: the barrier level y = h(y) = y is the state itself (a user's system)."""

    state_dim, control_dim, noise_dim = 1, 1, 1

    def __init__(self, s: float = 1.0, u_lo=(-1e4,), u_hi=(1e4,)):
        super().__init__(u_lo=u_lo, u_hi=u_hi)
        self.s = float(s)

    def f(self, x):
        return torch.zeros_like(x)

    def G(self, x):
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def diffusion(self, x):
        return torch.full((x.shape[0], 1, 1), self.s, dtype=x.dtype, device=x.device)


def _h(x):
    return x[:, 0]


def _active_control(layer: SafetyLayer, y: torch.Tensor) -> torch.Tensor:
    """The control that holds the (tightened) top row active, a' + b u = 0, as the layer poses it."""
    rows = layer.rows(y[:, None], check=False)
    return -(rows.a[:, 0] / rows.b[:, 0, 0])


@pytest.mark.parametrize("dt", [0.02, 0.01, 0.005])
def test_stationary_form_oracle_fraction_below_zero_is_phi_of_minus_z(dt):
    """OU oracle: with the HOCBF row u ≥ −a y + a m held active, y is the AR(1) chain of mean m and
    variance s²/(a(2 − aΔt)); m = z·σ_y puts Φ(−z) of the periods below 0, at every Δt."""
    a, s = 20.0, 1.0
    system = Scalar(s)
    gen = torch.Generator().manual_seed(int(dt * 1e4))
    B, burn, K = 10000, int(6 / (a * dt)), 200
    for z in (1.0, 2.0, 3.0):
        tower = HOCBFTower(system, _h, 1, [a])
        layer = SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=z, dt=dt, form="stationary"))
        sigma_y = s / math.sqrt(a * (2 - a * dt))
        y = torch.full((B,), z * sigma_y, dtype=F64)  # start at the predicted mean, then burn in
        below = torch.zeros(B, dtype=F64)
        with torch.no_grad():
            for k in range(burn + K):
                u = _active_control(layer, y)
                y = y + u * dt + s * math.sqrt(dt) * torch.randn(B, generator=gen, dtype=F64)
                if k >= burn:
                    below += (y < 0).to(F64)
        per_trajectory = below / K  # independent across trajectories: their spread gives the MC error
        p, se = float(per_trajectory.mean()), float(per_trajectory.std() / math.sqrt(B))
        expected = _phi(-z)
        assert abs(p - expected) <= 4 * se, (z, dt, p, expected, se)


@pytest.mark.parametrize("kind", ["barrier", "hocbf"])
def test_one_period_form_gives_phi_of_minus_z_where_it_binds(kind):
    """From states where the one-period margin binds, the layer's own QP (pushed toward the boundary by
    u_ref) gives E[y'] = z·std[y'], so P(y' < 0) = Φ(−z) exactly for this system; 10⁵ continuations each."""
    s, dt = 1.0, 0.01
    system = Scalar(s)
    gen = torch.Generator().manual_seed(1)
    N = 100_000
    # the reciprocal row's own Itô term already holds the bound for z ≤ 2 near the boundary (next test)
    for z in (2.5, 3.0, 4.0) if kind == "barrier" else (1.0, 2.0, 3.0):
        if kind == "barrier":
            tower = BarrierTower(system, _h, 1, [1.0], [Linear(1.0)])
        else:
            tower = HOCBFTower(system, _h, 1, [Linear(1.0)])
        layer = SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=z, dt=dt))
        plain = SafetyLayer(system, [tower])
        y0 = torch.tensor([0.1, 0.3, 0.5, 1.0, 2.0, 5.0], dtype=F64) * z * s * math.sqrt(dt)
        u_ref = torch.full((y0.shape[0], 1), -1e3, dtype=F64)
        with torch.no_grad():
            res = layer.solve(y0[:, None], u_ref)
            u_plain = plain.solve(y0[:, None], u_ref).u[:, 0]
        u = res.u[:, 0]
        assert bool(res.feasible.all()) and not bool(res.margin_capped.any())
        mean_next = y0 + u * dt
        binds = u > u_plain + 1e-9  # the margin asked for more than the tower's own row
        assert bool(binds.any())
        # where it binds the mean next level sits z one-period standard deviations above 0
        torch.testing.assert_close(mean_next[binds], torch.full_like(mean_next[binds], z * s * math.sqrt(dt)))
        noise = s * math.sqrt(dt) * torch.randn(N, generator=gen, dtype=F64)
        for i in range(y0.shape[0]):
            p = float(((mean_next[i] + noise) < 0).to(F64).mean())
            se = math.sqrt(_phi(-z) * (1 - _phi(-z)) / N)
            if bool(binds[i]):
                assert abs(p - _phi(-z)) <= 4 * se, (kind, z, i, p, _phi(-z))
            else:
                assert p <= _phi(-z) + 4 * se


def test_reciprocal_tower_alone_already_keeps_the_one_period_bound_for_z_below_two():
    """y + Δt·s²/y ≥ 2 s √Δt: the reciprocal row's Itô term is a built-in margin of z = 2 near the boundary,
    less the approach Δt·y²α(y)/γ its class-K term allows (docs/theory.md §7); so with z = 1.9 the one-period
    margin does not bind anywhere in the diffusion band, y ≤ 10 s √Δt."""
    s, dt = 1.0, 0.01
    system = Scalar(s)
    tower = BarrierTower(system, _h, 1, [1.0], [Linear(1.0)])
    layer = SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=1.9, dt=dt))
    y = torch.linspace(0.01, 1.0, 200, dtype=F64) * s * math.sqrt(dt) * 10
    rows = layer.rows(y[:, None])
    assert float(rows.noise_margin.detach().max()) == 0.0
    at_two = SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=2.2, dt=dt)).rows(y[:, None])
    assert float(at_two.noise_margin.detach().max()) > 0  # and above 2 it does


def test_fast_and_reference_engines_agree_on_the_noise_intensity_and_its_gradient():
    system = ChainOfIntegrators(3, sigma=0.3, rho=0.5)
    x = torch.tensor([[0.1, -0.2, 0.3], [0.2, 0.5, -0.1], [-0.3, 0.1, 0.2]], dtype=F64, requires_grad=True)

    def h(x):
        return 1.0 - x[:, 0] ** 2

    for kind in ("barrier", "hocbf"):
        if kind == "barrier":
            fast = BarrierTower(system, h, 3, [1.0, 2.0, 0.5], [1.0, 1.0, 1.0])
            ref = BarrierTower(system, h, 3, [1.0, 2.0, 0.5], [1.0, 1.0, 1.0], engine="reference")
        else:
            fast = HOCBFTower(system, h, 3, [1.0, 2.0, 3.0])
            ref = HOCBFTower(system, h, 3, [1.0, 2.0, 3.0], engine="reference")
        q_fast = fast.evaluate_checked(x, with_noise=True).noise
        q_ref = ref.evaluate_checked(x, with_noise=True).noise
        torch.testing.assert_close(q_fast, q_ref, rtol=1e-11, atol=1e-12)
        (g_fast,) = torch.autograd.grad(q_fast.sum(), x)
        (g_ref,) = torch.autograd.grad(q_ref.sum(), x)
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-12)
        # q against its definition, ‖∇ψ_{r−1}ᵀΣ‖², with ∇ψ_{r−1} by autograd of the level
        y = ref.evaluate_checked(x).levels[:, -1]
        (grad,) = torch.autograd.grad(y.sum(), x)
        Sigma = system.diffusion(x.detach())
        q_def = (torch.einsum("bn,bnw->bw", grad, Sigma) ** 2).sum(1)
        torch.testing.assert_close(q_ref.detach(), q_def, rtol=1e-11, atol=1e-12)


def test_margin_is_differentiable_and_matches_finite_differences_in_the_gain():
    system = ChainOfIntegrators(2, sigma=0.5)

    def h(x):
        return x[:, 0]

    # states with ψ_1 = 2h + x_1/h² one one-period standard deviation s√Δt (s = 0.5/h²) above 0: in the band
    # where the margin binds
    h0 = torch.tensor([0.4, 0.3, 0.6], dtype=F64)
    y_target = 0.5 / h0**2 * math.sqrt(0.01)
    x = torch.stack([h0, (y_target - 2 * h0) * h0**2], dim=1)
    tower = BarrierTower(system, h, 2, [1.0, 1.0], [2.0, 2.0])
    layer = SafetyLayer(system, [tower], u_lo=[-1e3], u_hi=[1e3], noise_margin={"z": 3.0, "dt": 0.01})

    def total():
        return layer.rows(x).noise_margin.sum()

    value = total()
    assert float(value.detach()) > 0
    p = tower.class_k[1].log_k
    (grad,) = torch.autograd.grad(value, p)
    eps = 1e-6
    with torch.no_grad():
        p += eps
        up = float(total())
        p -= 2 * eps
        down = float(total())
        p += eps
    assert abs(float(grad) - (up - down) / (2 * eps)) <= 1e-6 * max(1.0, abs(float(grad)))


def test_margin_is_capped_at_the_headroom_of_the_box_and_reported():
    system = Scalar(1.0, u_lo=(-1.0,), u_hi=(1.0,))
    tower = HOCBFTower(system, _h, 1, [1.0])
    layer = SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=4.0, dt=0.01))
    y = torch.tensor([[0.001], [5.0]], dtype=F64)
    res = layer.solve(y)
    # at y = 0.001 the margin asks u ≥ (4·0.1 − 0.001)/0.01 ≈ 40, beyond u_hi = 1: capped, still feasible
    assert res.margin_capped.tolist() == [True, False]
    assert bool(res.feasible.all())
    assert float(res.u[0, 0]) == pytest.approx(1.0, abs=1e-6)


def test_noise_margin_saved_and_loaded(tmp_path):
    system = ChainOfIntegrators(2, sigma=0.5)
    from hdsc_torch.functions import Ball

    h = Ball(center=[0.0], radius=1.0, dims=[0], safe="inside")
    tower = BarrierTower(system, h, 2, [1.0, 1.0], [2.0, 2.0])
    layer = SafetyLayer(system, [tower], u_lo=[-5.0], u_hi=[5.0], noise_margin={"z": 2.5, "dt": 0.02})
    path = tmp_path / "layer.pt"
    layer.save(path)
    loaded = load_safety_layer(path)
    assert loaded.noise_margin == NoiseMargin(z=2.5, dt=0.02)
    x = torch.tensor([[0.5, 0.3], [-0.8, -0.2]], dtype=F64)
    torch.testing.assert_close(loaded(x), layer(x), rtol=0, atol=0)
    rebuilt = build_tower(tower.config(), system)
    assert rebuilt.relative_degree == 2


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({"z": -1.0, "dt": 0.01}, "noise_margin.z must be a finite float ≥ 0, got -1.0"),
        ({"z": float("nan"), "dt": 0.01}, "noise_margin.z must be a finite float ≥ 0, got nan"),
        ({"z": 1.0, "dt": 0.0}, "noise_margin.dt must be a finite float > 0, got 0.0"),
        ({"z": 1.0}, "noise_margin"),
        ({"z": 1.0, "dt": 0.01, "zz": 2}, "unknown key 'zz'"),
        ({"z": 1.0, "dt": 0.01, "form": "average"}, "noise_margin.form must be"),
        ({"z": 1.0, "dt": 0.01, "form": "stationary"}, "needs an HOCBF tower"),
    ],
)
def test_bad_noise_margin_is_named(value, message):
    system = ChainOfIntegrators(2, sigma=0.5)
    tower = BarrierTower(system, lambda x: 1.0 - x[:, 0] ** 2, 2, [1.0, 1.0], [2.0, 2.0])
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        SafetyLayer(system, [tower], noise_margin=value)


def test_stationary_form_refuses_an_unstable_sampled_loop():
    system = Scalar(1.0)
    tower = HOCBFTower(system, _h, 1, [300.0])
    with pytest.raises(ValueError, match="dt < 2"):
        SafetyLayer(system, [tower], noise_margin=NoiseMargin(z=1.0, dt=0.01, form="stationary"))


def test_traced_solve_with_a_margin_equals_the_eager_solve():
    """The straight-line path a compiled period runs (`solve_traced`) takes the margin too: same u, flags
    and margins as `solve` on real car states (float64, to 1e−12). The layer is the paper-CLF car (p = 1000):
    with the default's p = 1e5 the two paths' rounding differs by up to 1e−10 in u (the slack weight's
    conditioning; measured 2026-12-18), which is not what this test is about."""
    from pathlib import Path

    import yaml

    path = Path(__file__).resolve().parent.parent / "configs" / "car_three_obstacles_paper.yaml"
    config = yaml.safe_load(path.read_text())["model"]["layer"]
    layer = SafetyLayer.from_config({**config, "noise_margin": {"z": 3.0, "dt": 0.01}})
    g = torch.Generator().manual_seed(0)
    x = torch.rand(256, 4, generator=g, dtype=F64) * torch.tensor([4.0, 4.0, 6.28, 2.0], dtype=F64)
    x = x - torch.tensor([0.0, 0.0, 3.14, 0.0], dtype=F64)
    eager = layer.solve(x)
    assert layer.prepare_traced(x)
    traced = layer.solve_traced(x)
    torch.testing.assert_close(traced.u, eager.u, rtol=0, atol=1e-12)
    torch.testing.assert_close(traced.noise_margin, eager.noise_margin, rtol=1e-12, atol=1e-12)
    assert torch.equal(traced.margin_capped, eager.margin_capped)
    assert torch.equal(traced.feasible, eager.feasible)
    assert float(eager.noise_margin.detach().max()) > 0


def test_a_learner_with_a_margin_gets_finite_gradients_and_the_config_period():
    """`model.layer.noise_margin: {z: 3}` in a learner: dt comes from model.dt, the margin binds in the
    closed loop (the barrier row is active), and the loss's gradients in every gain are finite."""
    from systems_for_tests import CHAIN_LAYER

    from hdsc_torch.training import SafetyLearner

    layer = {**CHAIN_LAYER, "noise_margin": {"z": 3.0}}
    learner = SafetyLearner(
        layer=layer, task={"target": [0.8], "dims": [0], "tolerance": 0.05}, x0=[0.3, 0.5], T=1.0, dt=0.02
    )
    assert learner.layer.noise_margin == NoiseMargin(z=3.0, dt=0.02)
    traj = learner.rollout(torch.arange(8), True)
    loss = learner.loss_terms(traj)["total"]
    loss.backward()
    grads = [p.grad for p in learner.layer.parameters() if p.requires_grad]
    assert grads and all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    res = learner.layer.solve(traj.x[:, :4].reshape(-1, 2).detach())
    assert float(res.noise_margin.detach().max()) > 0


def test_export_noise_margin_deploys_the_exported_layer_with_it(tmp_path, capsys):
    """`--export.noise_margin '{z: 4}'`: the exported file records the margin at the closed loop's dt, the
    fit's metrics say so, and a bad value is refused before training, by name."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cmd = [sys.executable, str(root / "train.py"), "fit", "--config", str(root / "configs" / "smoke.yaml")]
    out = subprocess.run(
        [*cmd, "--trainer.default_root_dir", str(tmp_path), "--export.noise_margin", "{z: 4.0}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "deployed with the noise margin z = 4" in out.stdout
    layer = load_safety_layer(tmp_path / "checkpoints" / "safety_layer.pt")
    assert layer.noise_margin == NoiseMargin(z=4.0, dt=0.01)
    report = json.loads((tmp_path / "checkpoints" / "fit_metrics.json").read_text())
    assert report["noise_margin"] == {"z": 4.0, "dt": 0.01, "form": "one_period"}
    from _cli import run_cli  # the bad value in this process

    from hdsc_torch.cli import main

    bad = [*cmd[2:], "--trainer.default_root_dir", str(tmp_path / "bad")]
    bad += ["--export.noise_margin", "{z: -1.0}"]
    status, err = run_cli(main, bad, capsys)
    assert status == 2, err
    assert "error: export.noise_margin.z must be a finite float ≥ 0, got -1.0" in err
    assert not (tmp_path / "bad" / "checkpoints").exists()
