"""The noise benchmarks of issue 24: adaptive cruise control with noise on the follower's speed.

The system's equations and constants, the affine barrier, where the noise meets each barrier (∇hᵀΣ and
∇ψ_1ᵀΣ), the shipped configs and suites, and at σ = 0 the closed loop against an independent ODE solve
(scipy's DOP853 at rtol = atol = 1e−13) under the zero-order-hold controls the closed loop recorded.
"""

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from hdsc_torch.compare import Suite
from hdsc_torch.experiment import Experiment, load_config, set_dotted
from hdsc_torch.functions import build_function
from hdsc_torch.systems import AdaptiveCruiseControl, AffineFunction, build_system
from hdsc_torch.towers import build_tower

D = torch.float64
ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ("acc_headway", "acc_gap")


def test_acc_equations_and_constants():
    acc = AdaptiveCruiseControl(sigma=0.3)
    assert (acc.state_dim, acc.control_dim, acc.noise_dim) == (2, 1, 1)
    # the sources' constants are the defaults (Ames et al., CDC 2014 / TAC 2017)
    assert (acc.m, acc.f0, acc.f1, acc.f2, acc.v_lead) == (1650.0, 0.1, 5.0, 0.25, 13.89)
    x = torch.tensor([[20.0, 100.0], [0.0, 5.0]], dtype=D)
    f, G, S = acc.dynamics(x)
    drag = 0.1 + 5.0 * 20.0 + 0.25 * 400.0
    torch.testing.assert_close(f[0], torch.tensor([-drag / 1650.0, 13.89 - 20.0], dtype=D))
    torch.testing.assert_close(f[1], torch.tensor([-0.1 / 1650.0, 13.89], dtype=D))
    torch.testing.assert_close(G, torch.tensor([[[1 / 1650.0], [0.0]]] * 2, dtype=D))
    torch.testing.assert_close(S, torch.tensor([[[0.3], [0.0]]] * 2, dtype=D))
    assert build_system(acc.config()).config() == acc.config()
    with pytest.raises(ValueError, match="sigma"):
        AdaptiveCruiseControl(sigma=-0.1)
    with pytest.raises(ValueError, match="m must"):
        AdaptiveCruiseControl(m=0.0)
    assert AdaptiveCruiseControl(sigma=0.0).diffusion(x).abs().sum() == 0


def test_affine_function():
    h = AffineFunction(weights=[-1.8, 1.0], offset=-2.0)
    x = torch.tensor([[20.0, 100.0], [10.0, 10.0]], dtype=D)
    torch.testing.assert_close(h(x), torch.tensor([100.0 - 36.0 - 2.0, 10.0 - 18.0 - 2.0], dtype=D))
    assert build_function(h.config()).config() == h.config()
    h.check_state_dim(2)
    with pytest.raises(ValueError, match="n = 3"):
        h.check_state_dim(3)
    with pytest.raises(ValueError, match="non-zero"):
        AffineFunction(weights=[0.0, 0.0])


def _grad(fn, x):
    x = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(fn(x).sum(), x)
    return g


def test_where_the_noise_meets_each_barrier():
    """Headway: ∇hᵀΣ = −T_h σ ≠ 0 (noise enters h). Minimum gap: ∇hᵀΣ = 0 and ∇ψ_1ᵀΣ ≠ 0 (the first level
    of either tower depends on v, which the noise drives)."""
    acc = AdaptiveCruiseControl(sigma=0.5)
    x = torch.tensor([[20.0, 100.0], [15.0, 40.0]], dtype=D)
    S = acc.diffusion(x)
    headway = AffineFunction(weights=[-1.8, 1.0])
    torch.testing.assert_close(
        torch.einsum("bn,bnw->bw", _grad(headway, x), S), torch.full((2, 1), -0.9, dtype=D)
    )
    gap = AffineFunction(weights=[0.0, 1.0], offset=-10.0)
    assert torch.einsum("bn,bnw->bw", _grad(gap, x), S).abs().max() == 0
    for kind, extra in (("barrier", {"gamma": [100.0, 100.0]}), ("hocbf", {})):
        spec = {"kind": kind, "function": gap.config(), "relative_degree": 2, "alpha": [1.0, 1.0], **extra}
        tower = build_tower(spec, acc)
        psi_1 = lambda z, tower=tower: tower.levels(z, validate=False)[:, 1]  # noqa: E731
        noise_on_psi_1 = torch.einsum("bn,bnw->bw", _grad(psi_1, x), S)
        assert bool((noise_on_psi_1.abs() > 1e-3).all()), (kind, noise_on_psi_1)


@pytest.mark.parametrize("bench", BENCHMARKS)
def test_configs_and_suites_load(bench):
    config = load_config(ROOT / "configs" / f"{bench}.yaml")
    experiment = Experiment.from_config(config)
    assert isinstance(experiment.layer.system, AdaptiveCruiseControl)
    assert experiment.layer.u_hi.tolist() == pytest.approx([0.3 * 1650.0 * 9.81])
    suite = Suite.load(ROOT / "configs" / "compare" / f"{bench}.yaml")
    names = [c.name for c in suite.controllers]
    expected = {"clf_s0p0", "hocbf_s0p0", "hdscbf_s0p0", "learned_s0p0", "hocbf_s0p5", "hdscbf_s0p5"}
    assert expected <= set(names)
    for c in suite.controllers:
        if c.layer is None and c.checkpoint is None:
            tag = c.name.rsplit("_s", 1)[1]
            assert c.overrides["model.layer.system.kwargs.sigma"] == float(tag.replace("p", "."))


def _zero_noise_closed_loop(bench: str, kind: str):
    config = load_config(ROOT / "configs" / f"{bench}.yaml")
    set_dotted(config, "model.layer.system.kwargs.sigma", 0.0)
    # 10 s from a gap of 50 m: the approach, the braking and the settling behind the lead
    set_dotted(config, "model.T", 10.0)
    set_dotted(config, "model.x0", [20.0, 50.0])
    if kind == "hocbf":
        barrier = config["model"]["layer"]["barriers"][0]
        r = barrier["relative_degree"]
        hocbf = {"kind": "hocbf", "function": barrier["function"], "relative_degree": r, "alpha": [1.0] * r}
        set_dotted(config, "model.layer.barriers", [hocbf])
    experiment = Experiment.from_config(config)
    with torch.no_grad():
        roll, metrics = experiment.held_out(1)
    return experiment, roll, metrics


@pytest.mark.parametrize("bench", BENCHMARKS)
@pytest.mark.parametrize("kind", ["hdscbf", "hocbf"])
def test_zero_noise_closed_loop_matches_solve_ivp(bench, kind):
    """σ = 0: the simulated closed loop (RK4, one step per 0.02 s period) against DOP853 over the first
    10 s from z0 = 50 m (the approach, the braking, the settling), piecewise per period under the recorded
    zero-order-hold force, to 1e−9 in every state component at every period end. Both certificates hold:
    h > 0 throughout, no violation."""
    experiment, roll, metrics = _zero_noise_closed_loop(bench, kind)
    acc = experiment.layer.system
    x = roll.x[:, 0].numpy()  # (S + 1, 2)
    u = roll.u[:, 0, 0].numpy()  # (S,)
    t = roll.t.numpy()
    assert len(u) == 500 and bool(roll.alive.all())

    def rhs(_t, y, force):
        v, _z = y
        return [(-(acc.f0 + acc.f1 * v + acc.f2 * v * v) + force) / acc.m, acc.v_lead - v]

    y = x[0].copy()
    worst = 0.0
    for k in range(len(u)):
        sol = solve_ivp(rhs, (t[k], t[k + 1]), y, method="DOP853", rtol=1e-13, atol=1e-13, args=(u[k],))
        y = sol.y[:, -1]
        worst = max(worst, float(np.abs(y - x[k + 1]).max()))
    assert worst < 1e-9, worst
    assert metrics.violations.count == 0
    assert float(roll.h.min()) > 0
    # the controls are not trivially constant: the loop brakes behind the lead
    assert u.min() < -100.0 and u.max() - u.min() > 500.0


def test_compare_batch_changes_nothing_but_the_wall_time():
    """`compare(batch=)` (the ACC suites roll out 1,000 episodes at once): the same episodes, the same
    trajectories, bit for bit, at batch 1, 2 and 4."""
    from hdsc_torch.compare import compare

    suite = Suite.load(ROOT / "configs" / "compare" / "acc_headway.yaml")
    set_dotted(suite.config, "model.T", 0.2)
    suite.controllers = [c for c in suite.controllers if c.name in ("hocbf_s0p5", "hdscbf_s0p5")]
    runs = [compare(suite, 4, progress=False, batch=b) for b in (1, 2, 4)]
    for rolls, metrics, _ in runs[1:]:
        for name, roll in rolls.items():
            assert torch.equal(roll.x, runs[0][0][name].x) and torch.equal(roll.u, runs[0][0][name].u)
            assert metrics[name].violations == runs[0][1][name].violations
    assert runs[0][0]["hdscbf_s0p5"].x[-1, :, 0].unique().numel() == 4  # four different noise paths
