"""The compiled closed-loop period against the eager reference (`hdsc_torch.sim`, compiled periods).

Both run the same episodes; the compiled period takes the traced layer (`SafetyLayer.solve_traced`: a fixed
candidate list, the elastic re-solve as one opaque operator) through `torch.compile`. States,
controls, flags and the gradients of a loss with respect to every learnable parameter and to x0 must agree
to 1e−12 (relative to each tensor's scale). Each case compiles a forward-and-backward program and an
inference one, which is why the horizons are short: the agreement is per period, and a short horizon
already runs every branch the shipped configs reach (recovery and elastic periods are forced below).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hdsc_torch.experiment import load_config
from hdsc_torch.layer import SafetyLayer
from hdsc_torch.sim import Backprop, simulate
from hdsc_torch.training import SafetyLearner

pytestmark = pytest.mark.compiled

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64
TOL = 1e-12


def _close(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| / max(1, max |b|)."""
    scale = max(1.0, float(b.abs().max())) if b.numel() else 1.0
    return float((a - b).abs().max()) / scale if b.numel() else 0.0


def _learner(name: str, **model) -> SafetyLearner:
    config = load_config(ROOT / "configs" / f"{name}.yaml")["model"]
    return SafetyLearner(**{**config, **model})


def _run(m: SafetyLearner, ids: torch.Tensor, periods: int, compiled: bool):
    """Forward + backward of a loss over a short training rollout; returns the rollout and the gradients."""
    m.experiment.compile = compiled
    m.zero_grad()
    x0, noise = m.experiment.episodes(ids, spread=True)
    x0 = x0.clone().requires_grad_(True)
    roll = m.experiment.rollout(x0, noise[:periods], Backprop(state_grad_clip=m.state_grad_clip))
    loss = roll.x.pow(2).sum() + roll.u.pow(2).sum() + roll.elastic.sum() + roll.delta.sum()
    loss.backward()
    grads = {name: p.grad.clone() for name, p in m.named_parameters() if p.grad is not None}
    grads["x0"] = x0.grad.clone()
    return roll, grads


def _agree(m: SafetyLearner, ids: torch.Tensor, periods: int, inference: bool) -> None:
    eager, g_eager = _run(m, ids, periods, compiled=False)
    comp, g_comp = _run(m, ids, periods, compiled=True)
    for name in ("x", "u", "h", "delta", "elastic", "margin"):
        err = _close(getattr(comp, name).detach(), getattr(eager, name).detach())
        assert err <= TOL, f"{name}: compiled and eager differ by {err:.2e}"
    for name in eager.flags:
        assert torch.equal(comp.flags[name], eager.flags[name]), name
    assert set(g_comp) == set(g_eager) and len(g_eager) > 1
    for name, g in g_eager.items():
        err = _close(g_comp[name], g)
        assert err <= TOL, f"gradient of {name}: compiled and eager differ by {err:.2e}"
    if not inference:
        return
    # without gradients too (an inference program), with the Brownian-bridge estimate, and deployed with
    # the noise margin as `train.py fit` exports it (its rows are another generated program, which
    # `prepare_traced` must generate before the period is traced)
    ids_eval = ids[:4]
    m.layer.set_noise_margin({"z": 4.0, "dt": m.experiment.dt})
    m.experiment.compile = False
    with torch.no_grad():
        ev = m.experiment.episode_rollout(ids_eval)
    m.experiment.compile = True
    with torch.no_grad():
        ev_c = m.experiment.episode_rollout(ids_eval)
    for name in ("x", "u", "bridge_probability"):
        assert _close(getattr(ev_c, name), getattr(ev, name)) <= TOL, name


def test_car_three_obstacles_compiled_equals_eager():
    """The paper-CLF car. The default car (the backstepping CLF, p = 1e5) is a closed loop whose control is
    far more sensitive to its state: a 1-ulp change of x0 moves its eager rollout over these 30 periods by
    7.3e−14 (2.0e−16 here), and compiled and eager, which round differently at every operation of every
    period, differ there by 4.1e−12 (measured 2026-12-18): 1e−12 is then not a test of the programs."""
    m = _learner("car_three_obstacles_paper", T=0.3)
    _agree(m, torch.arange(8), 30, inference=True)


def test_pendulum_compiled_equals_eager():
    """Forward and backward only: the pendulum's r = 4 towers make its programs the slowest to compile
    (about 90 s each on the 2-core CPU), and the inference program is the car's case already."""
    m = _learner("elastic_pendulum", T=0.1)
    _agree(m, torch.arange(4), 10, inference=False)


def _custom_layer():
    from systems_for_tests import NoisySingleIntegrator2

    from hdsc_torch.functions import Ball, QuadraticLyapunov
    from hdsc_torch.towers import BarrierTower, LyapunovTower

    system = NoisySingleIntegrator2()
    barrier = BarrierTower(system, Ball([1.0, 0.0], 0.5, safe="outside"), 1, gamma=0.3, alpha=2.0)
    lyap = LyapunovTower(system, QuadraticLyapunov([2.0, 0.0]), 1, d=0.0)
    layer = SafetyLayer(
        system, [barrier], lyap, Q=[1.0, 2.0], p=100.0, u_lo=[-0.05, -0.05], u_hi=[0.05, 0.05]
    )
    return system, barrier, layer


def _custom_run(compiled: bool):
    """A user's system (tests/systems_for_tests.py), with bounds so tight that the hard QP is infeasible in
    some periods, rolled out over 40 periods with gradients: the rollout and the gradients of a loss with
    respect to x0 and every parameter. Built from nothing at every call (fixed x0 and noise), so that
    another process can run the same case."""
    system, barrier, layer = _custom_layer()
    x0 = torch.tensor([[0.3, -1.0], [0.2, -0.8], [0.0, 0.05], [-0.1, 0.0]], dtype=D)
    noise = torch.randn(40, 4, 1, 2, dtype=D, generator=torch.Generator().manual_seed(3)) * 0.1
    assert layer.prepare_traced(x0)
    x = x0.clone().requires_grad_(True)
    controller = layer.solve_traced if compiled else layer.solve
    roll = simulate(
        system,
        controller,
        x,
        0.4,
        0.01,
        [barrier.function],
        noise=noise,
        gradients=Backprop(),
        compile=compiled,
    )
    (roll.x.pow(2).sum() + roll.elastic.sum() + roll.u.sum()).backward()
    return roll, [x.grad.clone()] + [p.grad.clone() for p in layer.parameters() if p.grad is not None]


#: a second process: the custom case compiled again, with inductor's cache counters
_FROM_CACHE = """
import sys, torch
from torch._dynamo.utils import counters
import test_compiled
roll, grads = test_compiled._custom_run(True)
torch.save({"x": roll.x.detach(), "u": roll.u.detach(), "flags": roll.flags, "grads": grads,
            "counters": {k: dict(v) for k, v in counters.items()}}, sys.argv[1])
"""


def test_custom_system_compiled_equals_eager_through_every_branch(tmp_path):
    """The user's system through the elastic re-solve (`hdsc_torch._elastic_op`, inside the compiled
    period; its gradient through the operator's backward) against the eager re-solve; then a second
    process compiles the same period again, reads it back from inductor's on-disk caches (FX graph and
    AOT autograd, `hdsc_torch.sim`: the period's torch.cond is marked cacheable; the operator's key is an
    input, not a constant, so that the program does not depend on how many layers a process made), and
    must agree with the eager rollout as closely."""
    import os
    import subprocess
    import sys

    from torch._inductor.runtime.cache_dir_utils import cache_dir

    eager, g_eager = _custom_run(False)
    comp, g_comp = _custom_run(True)
    assert not bool(eager.flags["feasible"].all()), "the case must reach the elastic branch"

    def agree(x, u, flags, grads):
        assert _close(x, eager.x.detach()) <= TOL
        assert _close(u, eager.u.detach()) <= TOL
        assert all(torch.equal(flags[k], eager.flags[k]) for k in eager.flags)
        assert len(g_eager) == len(grads) > 1
        for a, b in zip(grads, g_eager, strict=True):
            assert _close(a, b) <= TOL

    agree(comp.x.detach(), comp.u.detach(), comp.flags, g_comp)
    out = tmp_path / "from_cache.pt"
    subprocess.run(
        [sys.executable, "-c", _FROM_CACHE, str(out)],
        cwd=Path(__file__).parent,
        env={**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache_dir()},
        check=True,
        timeout=600,
    )
    saved = torch.load(out)
    inductor, aot = saved["counters"].get("inductor", {}), saved["counters"].get("aot_autograd", {})
    assert inductor.get("fxgraph_cache_hit", 0) >= 1, inductor
    assert inductor.get("fxgraph_cache_bypass", 0) == inductor.get("fxgraph_cache_miss", 0) == 0, inductor
    assert aot.get("autograd_cache_hit", 0) >= 1 and not aot.get("autograd_cache_bypass", 0), aot
    agree(saved["x"], saved["u"], saved["flags"], saved["grads"])


def test_custom_system_without_gradients_compiled_equals_eager_with_the_bridge_estimate():
    """The evaluation rollout (no gradients) of the user's system, where the noise reaches the barrier:
    the Brownian-bridge crossing probabilities, whose ∇h is taken inside the compiled period
    (`torch.func.grad`, `hdsc_torch.sim._diffusion_of`), must agree with the eager rollout's, and must not
    all be 0 (the car's barriers see no noise, so its inference case above compares zeros)."""
    system, barrier, layer = _custom_layer()
    # the last two start 0.03 from the ball's boundary, where the crossing estimate is far from 0
    x0 = torch.tensor([[0.3, -1.0], [0.2, -0.8], [0.0, 0.05], [-0.1, 0.0], [0.47, 0.0], [1.0, 0.53]], dtype=D)
    assert layer.prepare_traced(x0)
    out = {}
    for compiled in (False, True):
        controller = layer.solve_traced if compiled else layer.solve
        with torch.no_grad():
            out[compiled] = simulate(
                system, controller, x0, 0.4, 0.01, [barrier.function],
                generator=torch.Generator().manual_seed(3), compile=compiled,
            )  # fmt: skip
    eager, comp = out[False], out[True]
    assert float(eager.bridge_probability.max()) > 1e-3
    assert not bool(eager.flags["feasible"].all()), "the case must reach the elastic branch"
    for name in ("x", "u", "h", "bridge_probability"):
        err = _close(getattr(comp, name), getattr(eager, name))
        assert err <= TOL, f"{name}: compiled and eager differ by {err:.2e}"
    assert all(torch.equal(comp.flags[k], eager.flags[k]) for k in eager.flags)


def test_elastic_operator_equals_the_eager_resolve_and_its_gradient():
    """`solve_traced` run eagerly (nothing compiled) where the hard QP is infeasible: the elastic operator
    (`hdsc_torch._elastic_op`) gives `solve`'s control and slack, and its backward `solve`'s gradients with
    respect to the states and every parameter. Two safe-inside balls whose lens is too thin for the noise:
    their rows sum to γ(h₁ + h₂) − 2‖Σ‖²_F < 0 whatever u, so the elastic control is a compromise inside
    the box (its gradient is not the box's zero)."""
    from systems_for_tests import NoisySingleIntegrator2

    from hdsc_torch.functions import Ball, QuadraticLyapunov
    from hdsc_torch.towers import BarrierTower, LyapunovTower

    system = NoisySingleIntegrator2()
    towers = [
        BarrierTower(system, Ball([c, 0.0], 0.6, safe="inside"), 1, gamma=1.0, alpha=1.0)
        for c in (-0.55, 0.55)
    ]
    lyap = LyapunovTower(system, QuadraticLyapunov([0.0, 0.3]), 1, d=0.0)
    layer = SafetyLayer(system, towers, lyap, Q=[1.0, 2.0], p=100.0, u_lo=[-1.0, -1.0], u_hi=[1.0, 1.0])
    x = torch.tensor([[0.0, 0.0], [0.01, -0.02], [-0.02, 0.01], [0.3, 0.0]], dtype=D)
    assert layer.prepare_traced(x)
    out = {}
    for name, solve in (("eager", layer.solve), ("traced", layer.solve_traced)):
        layer.zero_grad()
        xg = x.clone().requires_grad_(True)
        res = solve(xg)
        (res.u.pow(2).sum() + res.u.sum() + 3 * res.delta.sum()).backward()
        grads = [xg.grad] + [p.grad.clone() for p in layer.parameters() if p.grad is not None]
        out[name] = (res, grads)
    (e, ge), (t, gt) = out["eager"], out["traced"]
    assert e.feasible.tolist() == [False, False, False, True]
    assert torch.equal(t.feasible, e.feasible)
    inside = (e.u[:3].abs() < 1 - 1e-6).any(dim=1)
    assert bool(inside.all()), "the elastic controls must not all sit on the box"
    assert _close(t.u.detach(), e.u.detach()) <= TOL and _close(t.delta.detach(), e.delta.detach()) <= TOL
    assert float(ge[0][:3].abs().amax(dim=1).min()) > 0  # every elastic sample has its own gradient
    assert len(gt) == len(ge) > 1
    for a, b in zip(gt, ge, strict=True):
        assert _close(a, b) <= TOL


def test_a_copied_layer_gets_its_own_elastic_key():
    """A copy of a prepared layer must prepare itself (`SafetyLayer.__getstate__`), and then the elastic
    operator finds the copy under its own key, never the original."""
    import copy

    from hdsc_torch import _elastic_op

    _, _, layer = _custom_layer()
    x = torch.tensor([[0.3, -1.0]], dtype=D)
    assert layer.prepare_traced(x)
    twin = copy.deepcopy(layer)
    with pytest.raises(ValueError, match="prepare_traced"):
        twin.solve_traced(x)
    assert twin.prepare_traced(x)
    assert int(twin._elastic_key) != int(layer._elastic_key)
    assert _elastic_op._layer(twin._elastic_key) is twin and _elastic_op._layer(layer._elastic_key) is layer
    assert layer.prepare_traced(x) and _elastic_op._layer(layer._elastic_key) is layer  # the key is kept


def test_prepare_traced_refuses_what_cannot_be_compiled():
    m = _learner("car_three_obstacles", T=0.1)
    layer = m.layer
    x = m.experiment.x0[None]
    assert layer.prepare_traced(x)
    fresh = SafetyLayer.from_config(layer.config())
    with pytest.raises(ValueError, match="prepare_traced"):
        fresh.solve_traced(x)
    # a changed noise margin asks for the preparation again (its rows are other programs)
    layer.set_noise_margin({"z": 2.0, "dt": 0.01})
    with pytest.raises(ValueError, match="prepare_traced"):
        layer.solve_traced(x)
    assert layer.prepare_traced(x)
    strict = SafetyLayer.from_config({**layer.config(), "mode": "strict"})
    assert not strict.prepare_traced(x)
    with pytest.warns(UserWarning, match="cannot be traced"):
        m2 = _learner("car_three_obstacles", T=0.1, compile=True)
        m2.layer.mode = "strict"
        m2.experiment.controller(x)


def test_compile_training_compiles_the_rollouts_with_gradients_only():
    """`model.compile: training` (the default config's): a rollout with gradients gets the traced layer,
    one without (validation, the held-out tables) the eager one; True compiles both, False neither."""
    m = _learner("car_three_obstacles", T=0.1)
    assert m.experiment.compile == "training"  # the shipped default
    x0 = m.experiment.x0[None]
    exp = m.experiment
    for setting, with_grad, without_grad in (
        ("training", True, False),
        (True, True, True),
        (False, False, False),
    ):
        exp.compile = setting
        controller, compiled = exp.controller(x0, training=True)
        assert compiled is with_grad and (controller == exp.solve_traced) is with_grad
        controller, compiled = exp.controller(x0, training=False)
        assert compiled is without_grad and (controller == exp.solve_traced) is without_grad
    with pytest.raises(ValueError, match="model.compile"):
        _learner("car_three_obstacles", T=0.1, compile="sometimes")
