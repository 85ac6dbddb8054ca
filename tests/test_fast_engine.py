"""The fast tower engine against the reference engine (nested autograd), rows and gradients, to 1e−10.

Every comparison builds two towers with identical arguments, one per engine, evaluates both on the same
admissible states (ψ_i > 0 at every level), and compares the levels, the top row (a, b), the
relative-degree terms (L_G φ_p, ‖∇φ_p‖) and the gradients of one scalar of the rows with respect to every
learnable parameter and x. The scalar weighs each output by the inverse of its size in the reference, so
that b (often 1e−7 next to a ≈ 10) counts as much as a.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from systems_for_tests import NoisySingleIntegrator2, OffSpanNoise3, car_h, car_V, pendulum_h
from systems_for_tests import car_states as shared_car_states
from torch import nn

from hdsc_torch import BarrierTower, LyapunovTower
from hdsc_torch.classk import Cubic, Linear
from hdsc_torch.engines.fast import FastEngineFallbackWarning
from hdsc_torch.systems import ChainOfIntegrators, ControlAffineSDE, ElasticTwoLink, Unicycle

D = torch.float64
RTOL = 1e-10


def chain_h(x):
    """Non-linear in x_0, so that every derivative order up to 2r is nonzero."""
    return 1.0 - x[:, 0] ** 2 - 0.5 * torch.sin(x[:, 0])


def offspan_h(x):
    return 1.0 - x[:, 0] ** 2


# -- helpers ----------------------------------------------------------------------------------------------


def both(make):
    """The same tower twice: (fast, reference). ``make(engine)`` builds it."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        return make("fast"), make("reference")


def admissible(tower, candidates, count):
    """The first ``count`` candidate states at which every level is > 0 (judged by the fast engine; the
    reference is compared on them afterwards, so a wrong fast engine cannot hide here)."""
    with torch.no_grad():
        ev = tower._engine.evaluate(candidates, with_lie=False)
    ok = (ev.levels > 0).all(dim=1) if ev.levels.shape[1] else torch.ones(len(candidates), dtype=torch.bool)
    x = candidates[ok][:count]
    assert len(x) == count, f"only {len(x)} admissible states among {len(candidates)} candidates"
    return x


def assert_close(ours, theirs, what):
    assert ours.shape == theirs.shape, f"{what}: shape {tuple(ours.shape)} vs {tuple(theirs.shape)}"
    ours, theirs = ours.detach(), theirs.detach()
    scale = float(theirs.abs().max()) if theirs.numel() else 0.0
    torch.testing.assert_close(ours, theirs, rtol=RTOL, atol=RTOL * scale, msg=lambda m: f"{what}: {m}")


def scalar_of_rows(ev, scales, weights):
    """Σ over levels, a and b of (fixed random weight × output / its reference size)."""
    parts = [ev.levels, ev.a.unsqueeze(1), ev.b]
    return sum((w * p / s).sum() for p, s, w in zip(parts, scales, weights, strict=True))


def compare(fast, ref, x):
    """Rows, relative-degree terms and gradients of the fast tower equal the reference's (rtol 1e−10).

    Through the public path: a tower's first ``evaluate`` also returns L_G φ_p and ‖∇φ_p‖ (its relative-degree
    check), later ones use the rows-only generated function; both fast paths are compared.
    """
    x_ref = x.clone().requires_grad_(True)
    ev_ref = ref.evaluate(x_ref)
    assert ev_ref.lie_G is not None
    parts = [ev_ref.levels, ev_ref.a.unsqueeze(1), ev_ref.b]
    scales = [p.detach().abs().amax(dim=0).clamp_min(1e-300) for p in parts]
    gen = torch.Generator().manual_seed(1)
    weights = [torch.rand(p.shape, generator=gen, dtype=D) + 0.5 for p in parts]
    names = ["x"] + [name for name, _ in ref.named_parameters()]
    assert names[1:] == [name for name, _ in fast.named_parameters()]

    def gradients(tower, ev, x_in):
        inputs = [x_in, *tower.parameters()]
        return torch.autograd.grad(scalar_of_rows(ev, scales, weights), inputs, allow_unused=True)

    g_ref = gradients(ref, ev_ref, x_ref)
    for path in ("with_lie", "rows only"):
        x_fast = x.clone().requires_grad_(True)
        ev_fast = fast.evaluate(x_fast)
        assert (ev_fast.lie_G is not None) == (path == "with_lie")
        fields = ("levels", "a", "b", "lie_G", "grad_norm") if path == "with_lie" else ("levels", "a", "b")
        for field in fields:
            assert_close(getattr(ev_fast, field), getattr(ev_ref, field), f"{field} ({path})")
        for name, gf, gr in zip(names, gradients(fast, ev_fast, x_fast), g_ref, strict=True):
            if gr is None:
                assert gf is None or float(gf.abs().max(initial=0.0)) == 0.0, name
                continue
            assert gf is not None, f"no gradient for {name} from the fast engine ({path})"
            assert_close(gf, gr, f"d/d{name} ({path})")
    assert fast._engine._fallback_reason is None


# -- agreement with the reference ------------------------------------------------------------------------


def car_states(count=300):
    return shared_car_states(count, seed=2)


def test_unicycle_barrier_r2_with_cubic():
    fast, ref = both(
        lambda e: BarrierTower(
            Unicycle(sigma=0.2), car_h, 2, gamma=[0.5, 0.7], alpha=[Linear(1.5), Cubic(2.0, 0.3)], engine=e
        )
    )
    compare(fast, ref, admissible(fast, car_states(), 12))


def test_unicycle_lyapunov_r2():
    fast, ref = both(
        lambda e: LyapunovTower(
            Unicycle(sigma=0.2), car_V, 2, upsilon=0.4, beta=Cubic(1.5, 0.2), d=3.0, engine=e
        )
    )
    compare(fast, ref, admissible(fast, car_states(), 8))


def test_lyapunov_r1_full_actuation():
    """r_l = 1: the row is χ_1 = d − 𝓛_uV_0 − cV_0 itself (needs L_G V_0 ≠ 0: G = I here)."""
    fast, ref = both(
        lambda e: LyapunovTower(
            NoisySingleIntegrator2(), lambda x: 0.5 * (x**2).sum(1), 1, d=0.5, decay=0.3, engine=e
        )
    )
    g = torch.Generator().manual_seed(7)
    compare(fast, ref, torch.randn(8, 2, generator=g, dtype=D))


def test_lyapunov_r3_chain():
    def V(x):
        return 0.5 * x[:, 0] ** 2 + 0.1 * torch.sin(x[:, 0])

    fast, ref = both(
        lambda e: LyapunovTower(
            ChainOfIntegrators(3, rho=0.5), V, 3, upsilon=[0.3, 0.2], beta=[Linear(2.0), Cubic(1.0, 0.5)],
            d=2.0, decay=0.1, engine=e,
        )
    )  # fmt: skip
    g = torch.Generator().manual_seed(8)
    compare(fast, ref, admissible(fast, 0.3 * torch.randn(200, 3, generator=g, dtype=D), 8))


def test_elastic_two_link_barrier_r4():
    def make(engine):
        alpha = [1.0, Cubic(2.0, 0.1), 1.5, 2.0]
        return BarrierTower(ElasticTwoLink(), pendulum_h, 4, [0.8, 1.2, 0.9, 1.1], alpha, engine=engine)

    fast, ref = both(make)
    g = torch.Generator().manual_seed(3)
    candidates = 0.1 * torch.randn(200, 8, generator=g, dtype=D)
    candidates[:, 0] = 2.0 * torch.rand(200, generator=g, dtype=D) - 1.0
    compare(fast, ref, admissible(fast, candidates, 3))


@pytest.mark.parametrize("r", [1, 2, 3, 4, 5])
def test_chain_of_integrators_state_dependent_noise(r):
    def make(engine):
        alpha = ([Linear(1.0), Cubic(1.0, 0.05)] * 3)[:r]  # gains ~1 keep b well above round-off at r = 5
        return BarrierTower(ChainOfIntegrators(r, sigma=0.1, rho=0.5), chain_h, r, 0.3, alpha, engine=engine)

    fast, ref = both(make)
    g = torch.Generator().manual_seed(4)
    compare(fast, ref, admissible(fast, 0.15 * torch.randn(200, r, generator=g, dtype=D), 3 if r >= 4 else 8))


def test_state_dependent_noise_off_the_span_of_G_r3():
    """Σ(x) with columns outside span G: the lower levels see the noise, and Σ(x)'s own derivatives enter."""
    fast, ref = both(lambda e: BarrierTower(OffSpanNoise3(), offspan_h, 3, gamma=0.1, alpha=3.0, engine=e))
    g = torch.Generator().manual_seed(5)
    x = admissible(fast, 0.3 * torch.randn(200, 3, generator=g, dtype=D), 8)
    compare(fast, ref, x)

    # The test can tell: differentiating through Σ(x) matters here (detaching it changes the rows).
    class DetachedSigma(OffSpanNoise3):
        def diffusion(self, x):
            return super().diffusion(x.detach())

    detached = BarrierTower(DetachedSigma(), offspan_h, 3, gamma=0.1, alpha=3.0, engine="reference")
    a_detached = detached._engine.evaluate(x, with_lie=False).a
    a_fast = fast._engine.evaluate(x, with_lie=False).a
    assert float(((a_detached - a_fast).abs() / a_fast.abs()).max().detach()) > 1e3 * RTOL


# -- fallback ---------------------------------------------------------------------------------------------


def clamped_h(x):
    return 1.0 - torch.clamp(x[:, 0], min=-10.0) ** 2  # clamp has no symbolic translation


def branching_h(x):
    if bool((x[:, 0] > 0).all()):  # data-dependent control flow
        return 1.0 - x[:, 0] ** 2
    return 1.0 - 2.0 * x[:, 0] ** 2


class LearnedBarrier(nn.Module):
    def __init__(self):
        super().__init__()
        self.radius = nn.Parameter(torch.tensor(1.0, dtype=D))

    def forward(self, x):
        return self.radius**2 - x[:, 0] ** 2


@pytest.mark.parametrize(
    ("h", "reason"),
    [
        (clamped_h, "clamp"),
        (branching_h, "data-dependent"),
        (LearnedBarrier(), "trainable parameters"),
    ],
    ids=["unsupported-op", "control-flow", "trainable-root-module"],
)
def test_fallback_warns_once_and_matches_reference(h, reason):
    system = ChainOfIntegrators(2, rho=0.5)
    with pytest.warns(FastEngineFallbackWarning, match=reason):
        fast = BarrierTower(system, h, 2, gamma=0.1, alpha=2.0, engine="fast")
        x = torch.tensor([[0.1, 0.05], [0.2, -0.1], [-0.3, 0.02]], dtype=D)
        ev_fast = fast.evaluate(x)
    ref = BarrierTower(system, h, 2, gamma=0.1, alpha=2.0, engine="reference")
    ev_ref = ref.evaluate(x)
    for name in ("levels", "a", "b"):
        torch.testing.assert_close(getattr(ev_fast, name), getattr(ev_ref, name), rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)  # said once, not on every call
        fast.evaluate(x)
    if isinstance(h, nn.Module):  # the root's own parameters still get their gradients
        (g_fast,) = torch.autograd.grad(fast.evaluate(x).a.sum(), [fast.function.radius])
        (g_ref,) = torch.autograd.grad(ev_ref.a.sum(), [ref.function.radius])
        torch.testing.assert_close(g_fast, g_ref, rtol=0, atol=0)


def test_interacting_samples_are_detected():
    """A system whose rows depend on other samples breaks the contract; the capture check must notice."""

    class Interacting(ChainOfIntegrators):
        def f(self, x):
            return super().f(x) + 0.1 * x.mean(dim=0, keepdim=True)

    with pytest.warns(FastEngineFallbackWarning, match="disagrees"):
        fast = BarrierTower(Interacting(2), chain_h, 2, gamma=0.1, alpha=2.0, engine="fast")
        fast.evaluate(torch.tensor([[0.1, 0.05], [0.2, -0.1]], dtype=D))


# -- caching and invalidation -----------------------------------------------------------------------------


def test_artefact_shared_across_gain_values_and_not_across_configurations():
    x = torch.tensor([[0.1, 0.05, 0.0], [0.2, -0.1, 0.1]], dtype=D)
    towers = [
        BarrierTower(ChainOfIntegrators(3, rho=0.5), chain_h, 3, gamma=0.05, alpha=3.0, engine="fast"),
        BarrierTower(ChainOfIntegrators(3, rho=0.5), chain_h, 3, gamma=0.07, alpha=2.0, engine="fast"),
        BarrierTower(ChainOfIntegrators(3, rho=0.4), chain_h, 3, gamma=0.05, alpha=3.0, engine="fast"),
        BarrierTower(
            ChainOfIntegrators(3, rho=0.5), chain_h, 3, gamma=0.05, alpha=Cubic(3.0, 0.1), engine="fast"
        ),
    ]
    rows = [t.evaluate(x).a for t in towers]
    arts = [t._engine._artefact for t in towers]
    assert arts[0] is arts[1]  # same configuration, different gains: one derivation
    assert towers[1]._engine._setup_seconds["derive"] == 0.0
    assert arts[2] is not arts[0] and arts[3] is not arts[0]  # noise level or class-K family differ
    assert not torch.equal(rows[0], rows[1])
    ref = BarrierTower(ChainOfIntegrators(3, rho=0.5), chain_h, 3, gamma=0.07, alpha=2.0, engine="reference")
    assert_close(rows[1], ref.evaluate(x).a, "a of the tower that reused the artefact")


def test_changing_the_system_after_setup_rederives():
    system = Unicycle(sigma=0.1)
    fast = BarrierTower(system, car_h, 2, gamma=0.5, alpha=1.5, engine="fast")
    x = admissible(fast, car_states(), 4)
    fast.evaluate(x)
    system.sigma = 0.3  # baked into the captured Σ: the engine must notice
    ref = BarrierTower(Unicycle(sigma=0.3), car_h, 2, gamma=0.5, alpha=1.5, engine="reference")
    assert_close(fast.evaluate(x).a, ref.evaluate(x).a, "a after changing sigma")


def test_frozen_root_module_is_captured_and_tracked():
    """A root module without trainable parameters is captured (its values are constants); changing them in
    place afterwards triggers a new set-up instead of stale rows."""
    h = LearnedBarrier().requires_grad_(False)
    system = ChainOfIntegrators(2, rho=0.5)
    fast = BarrierTower(system, h, 2, gamma=0.1, alpha=2.0, engine="fast")
    x = torch.tensor([[0.1, 0.05], [0.2, -0.1], [-0.3, 0.02]], dtype=D)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        fast.evaluate(x)
        with torch.no_grad():
            h.radius.fill_(1.3)
        a = fast.evaluate(x).a
    ref = BarrierTower(system, h, 2, gamma=0.1, alpha=2.0, engine="reference")
    assert_close(a, ref.evaluate(x).a, "a after changing the frozen radius")


def test_noise_free_system():
    fast, ref = both(
        lambda e: BarrierTower(Unicycle(sigma=0.0), car_h, 2, gamma=0.5, alpha=Cubic(1.5, 0.2), engine=e)
    )
    compare(fast, ref, admissible(fast, car_states(), 6))


# -- the generated backward ------------------------------------------------------------------------------


def test_generated_adjoint_matches_autograd_for_every_instruction():
    """The generated reverse-mode code (the backward of every fast row) against autograd through the same
    generated forward, on expressions that use every instruction of the program IR."""
    import symengine as se

    from hdsc_torch.engines._symbolic.codegen import generate

    x0, x1, x2 = se.symbols("x0 x1 x2")
    p0, p1 = se.symbols("p0 p1")
    s = 0.5 + x0**2  # > 0, for log, sqrt, powers
    outputs = [
        se.sin(x0) * se.cos(x1) + se.tan(0.3 * x2) - se.tanh(x0 * x1) / s,
        se.sinh(0.5 * x1) * se.cosh(x2) + se.exp(-(x0**2)) * p0 + se.log(s) * se.sqrt(s),
        se.asin(0.3 * se.tanh(x1)) + se.acos(0.2 * x2 / (1 + x2**2)) + se.atan(x0 - p1),
        se.atan2(x1, s) + s ** (p0 / 3) + 2 ** (x2 * p1) + p1 / s ** se.Rational(3, 2) - 3 / (1 + s),
        se.erf(x0 * p0) + 1 / se.sqrt(s) + p0 * p1**2 - 2 * x0 * x1 * x2 * p0 + x1 / (x2**2 + 1),
        1 / se.sqrt(s + p0**2),
        p0**2 + 3 * p1,  # parameter-only: broadcast
        x1,  # a state column itself
    ]
    program = generate("every_op", outputs, (x0, x1, x2), (p0, p1))
    ops = {ins.op for ins in program.instructions}
    expected = {"sin", "cos", "tan", "tanh", "sinh", "cosh", "exp", "log", "sqrt", "rsqrt", "asin", "acos"}
    expected |= {"atan", "atan2", "erf", "powt", "rpowc", "rdivc", "addcmul", "addcdiv", "bcast", "clone"}
    assert expected <= ops, expected - ops
    gen = torch.Generator().manual_seed(10)
    x = (0.8 * torch.randn(16, 3, generator=gen, dtype=D)).requires_grad_(True)
    p = [torch.tensor(0.7, dtype=D, requires_grad=True), torch.tensor(-0.4, dtype=D, requires_grad=True)]
    weights = [torch.randn(16, generator=gen, dtype=D) for _ in outputs]

    def gradients(fn):
        out = fn(x, p)
        return torch.autograd.grad(sum((w * o).sum() for w, o in zip(weights, out, strict=True)), [x, *p])

    ours = gradients(program)  # autograd.Function: the generated adjoint
    theirs = gradients(program.forward)  # autograd through the forward ops
    for name, a, b in zip(["x", "p0", "p1"], ours, theirs, strict=True):
        assert_close(a, b, f"adjoint d/d{name}")
    # higher order (create_graph=True) re-records the forward: second derivatives agree too
    (gx,) = torch.autograd.grad(program(x, p)[3].sum(), [x], create_graph=True)
    (gx_ref,) = torch.autograd.grad(program.forward(x, p)[3].sum(), [x], create_graph=True)
    assert_close(torch.autograd.grad(gx.sum(), p[0])[0], torch.autograd.grad(gx_ref.sum(), p[0])[0], "d²")


def test_rows_under_torch_func_transforms():
    """torch.func (here jacrev over one state) sees plain torch ops and gets the reference's Jacobian."""
    fast, ref = both(lambda e: BarrierTower(Unicycle(sigma=0.2), car_h, 2, gamma=0.5, alpha=1.5, engine=e))
    x = car_states()[:1]
    first = torch.func.jacrev(lambda z: fast._engine.evaluate(z, with_lie=False).a)(x)  # before any set-up
    x = admissible(fast, car_states(), 1)  # sets up
    jac = [torch.func.jacrev(lambda z, t=t: t._engine.evaluate(z, with_lie=False).a)(x) for t in (fast, ref)]
    assert_close(jac[0], jac[1], "jacrev of a")
    assert first.shape == jac[0].shape and fast._engine._fallback_reason is None


def test_double_backward_through_a_tower_matches_reference():
    """∂/∂γ of ∂a/∂x: the fast rows stay exact under create_graph=True."""
    fast, ref = both(
        lambda e: BarrierTower(Unicycle(sigma=0.2), car_h, 2, gamma=[0.5, 0.7], alpha=1.5, engine=e)
    )
    x = admissible(fast, car_states(), 6)
    results = []
    for tower in (fast, ref):
        xg = x.clone().requires_grad_(True)
        (gx,) = torch.autograd.grad(tower.evaluate(xg).a.sum(), [xg], create_graph=True)
        results.append(torch.autograd.grad((gx**2).sum(), [tower.log_weights])[0])
    assert_close(results[0], results[1], "d/dlog γ of |∂a/∂x|²")


# -- user systems, dtype, device --------------------------------------------------------------------------


class MatrixSystem(ControlAffineSDE):
    """Written with in-place assignment, einsum, matmul and constant tensors, as users do."""

    state_dim, control_dim, noise_dim = 3, 1, 2

    def __init__(self):
        super().__init__()
        self.A = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -0.5, -0.2]], dtype=D)

    def f(self, x):
        return torch.einsum("ij,bj->bi", self.A.to(x), x) + 0.1 * torch.tanh(x) ** 2

    def G(self, x):
        G = x.new_zeros(x.shape[0], 3, 1)
        G[:, 2, 0] = 1.0 + 0.1 * torch.cos(x[:, 0])
        return G

    def diffusion(self, x):
        S = torch.zeros(x.shape[0], 3, 2, dtype=x.dtype, device=x.device)
        S[:, :, 0] = 0.05 * x @ self.A.to(x).T
        S[:, 2, 1] = torch.exp(-(x[:, 1] ** 2))
        return S


def test_user_system_with_inplace_einsum_and_matmul():
    def h(x):  # erf: its derivative brings the constant 2/√π into the rows
        return 1.0 - (x[:, :1] ** 2).sum(1) - 0.1 * torch.erf(x[:, 0])

    fast, ref = both(lambda e: BarrierTower(MatrixSystem(), h, 3, gamma=0.1, alpha=3.0, engine=e))
    g = torch.Generator().manual_seed(6)
    compare(fast, ref, admissible(fast, 0.2 * torch.randn(200, 3, generator=g, dtype=D), 6))


def test_float32_tower_follows_its_dtype():
    """A float32 tower runs the generated code in float32 (no fallback); on these states it agrees with the
    float64 rows to float32 accuracy."""
    t32 = BarrierTower(ElasticTwoLink(), pendulum_h, 4, engine="fast", dtype=torch.float32)
    t64 = BarrierTower(ElasticTwoLink(), pendulum_h, 4, engine="fast")
    x = 0.1 * torch.randn(16, 8, generator=torch.Generator().manual_seed(9), dtype=D)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        ev32, ev64 = t32.evaluate(x), t64.evaluate(x)
    for name in ("levels", "a", "b"):
        ours, theirs = getattr(ev32, name).detach(), getattr(ev64, name).detach()
        assert ours.dtype == torch.float32
        assert float((ours.double() - theirs).abs().max() / theirs.abs().max()) < 1e-5, name


def test_setup_under_inference_mode():
    """The first call may come under ``torch.inference_mode()`` (a rollout): the set-up still checks."""
    fast = BarrierTower(Unicycle(sigma=0.2), car_h, 2, gamma=0.5, alpha=1.5, engine="fast")
    ref = BarrierTower(Unicycle(sigma=0.2), car_h, 2, gamma=0.5, alpha=1.5, engine="reference")
    x = car_states()[:16]
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastEngineFallbackWarning)
        with torch.inference_mode():
            ev = fast._engine.evaluate(x, with_lie=False)
    assert_close(ev.a, ref._engine.evaluate(x, with_lie=False).a, "a")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    def make():
        return BarrierTower(Unicycle(sigma=0.2), car_h, 2, gamma=0.5, alpha=Cubic(1.5, 0.1), engine="fast")

    cpu = make()
    x = admissible(cpu, car_states(), 8)
    gpu = make().to("cuda")
    ev_gpu, ev_cpu = gpu.evaluate(x.cuda()), cpu.evaluate(x)
    assert ev_gpu.a.device.type == "cuda"
    for name in ("levels", "a", "b"):
        assert_close(getattr(ev_gpu, name).cpu(), getattr(ev_cpu, name), name)
