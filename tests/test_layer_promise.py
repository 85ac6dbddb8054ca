"""The layer's promise for every finite input (issue 23): u finite and in the box for any finite state and any
u_ref of any real dtype up to the float64 maximum; `certified` only where the returned u satisfies every hard
row (to `hdsc_torch.layer.ROW_TOL`, normalised in box units) and the box; integer u_ref converted, never
truncated; bool and complex u_ref refused by name."""

import math
from pathlib import Path

import pytest
import torch

from hdsc_torch import SafetyLayer
from hdsc_torch.experiment import load_config
from hdsc_torch.layer import _MAX_TARGET, ROW_TOL

D = torch.float64
# the paper-CLF car (p = 1000): with the default's p = 1e5 the far-target claim below holds for all but 2 of
# the 2,000 states (docs/theory.md §5, the target cap)
CONFIG = Path(__file__).parent.parent / "configs" / "car_three_obstacles_paper.yaml"
DTYPES = (torch.float16, torch.float32, torch.float64, torch.int32, torch.int64)


@pytest.fixture(scope="module")
def car():
    return SafetyLayer.from_config(load_config(CONFIG)["model"]["layer"])


def random_states(n, seed):
    """Car states around the three obstacles: positions in [−1, 5]² (inside obstacles too: h < 0), any
    heading, speeds −0.5 … 3 m/s (stopped and reversing cars, out of the towers' domains)."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.0, -1.0, -math.pi, -0.5], dtype=D)
    hi = torch.tensor([5.0, 5.0, math.pi, 3.0], dtype=D)
    return lo + (hi - lo) * torch.rand(n, 4, generator=g, dtype=D)


def random_u_ref(n, dtype, seed):
    """u_ref with magnitudes 10^U(−3, 308) (capped at the dtype's largest value, which is included) and
    random signs, in `dtype` (an integer dtype rounds the small ones to 0 and ±1)."""
    g = torch.Generator().manual_seed(seed)
    big = torch.finfo(dtype).max if dtype.is_floating_point else torch.iinfo(dtype).max
    mag = 10.0 ** (-3.0 + 311.0 * torch.rand(n, 2, generator=g, dtype=D))
    mag = torch.where(torch.rand(n, 2, generator=g) < 0.02, torch.inf, mag).clamp(max=float(big))
    sign = torch.where(torch.rand(n, 2, generator=g) < 0.5, -1.0, 1.0).to(D)
    u = sign * mag
    if dtype.is_floating_point:
        return u.to(dtype)
    # float64 → int64 rounds to the nearest representable float below 2^63 first: stay inside the range
    return u.clamp(-(2.0**62), 2.0**62).to(torch.int64).to(dtype) if dtype == torch.int64 else u.to(dtype)


def box_normalised_rows(layer, res, u):
    """(a_k + b_kᵀu) / ‖(a_k + b_kᵀc, r ⊙ b_k)‖ (B, K), c, r the box centre and half-width, and the
    rounding allowance ε_out Σ|b_ki u_i| / ‖…‖: an independent evaluation of the documented check."""
    a, b = res.a.detach(), res.b.detach()
    c = (layer.u_lo + layer.u_hi) / 2
    r = (layer.u_hi - layer.u_lo) / 2
    scale = torch.maximum(a.abs(), b.abs().amax(-1)).clamp_min(1e-300)
    a, b = a / scale, b / scale[..., None]
    norm = torch.linalg.vector_norm(torch.cat([(a + b @ c)[..., None], b * r], -1), dim=-1)
    value = (a + torch.einsum("bkm,bm->bk", b, u)) / norm
    return value, (b.abs() * u.abs()[:, None, :]).sum(-1) / norm


def test_u_is_finite_and_in_the_box_and_certified_rows_hold_for_every_magnitude_and_dtype(car):
    """10⁵ states, u_ref across 1e−3 … 1e308 in five dtypes (2·10⁴ states each)."""
    n = 20_000
    totals = {"certified": 0, "active": 0, "scaled": 0, "recovery": 0}
    for i, dtype in enumerate(DTYPES):
        x = random_states(n, seed=10 + i)
        u_ref = random_u_ref(n, dtype, seed=20 + i)
        with torch.no_grad():
            res = car.solve(x, u_ref)
        out = dtype if dtype.is_floating_point else D
        assert res.u.dtype == out, dtype
        u = res.u.to(D)
        assert bool(torch.isfinite(u).all()), dtype
        assert bool(((u >= car.u_lo) & (u <= car.u_hi)).all()), dtype
        value, rounding = box_normalised_rows(car, res, u)
        eps = torch.finfo(out).eps
        held = (value >= -(ROW_TOL + eps * rounding)) | ~res.barrier_in_domain
        cert = res.certified
        assert bool(held[cert].all()), (dtype, float(value[cert].min()))
        assert not bool((cert & res.recovery).any()) and not bool((cert & ~res.feasible).any())
        assert not bool(res.check_failed.any()), (dtype, int(res.check_failed.sum()))
        totals["certified"] += int(cert.sum())
        totals["active"] += int((cert[:, None] & (value.abs() < 1e-9)).any(1).sum())
        totals["scaled"] += int(res.target_scaled.sum())
        totals["recovery"] += int(res.recovery.sum())
    # the sample is not vacuous: many certified controls, many with an active hard row, far targets, and
    # states out of the towers' domains
    assert totals["certified"] > 30_000 and totals["active"] > 1_000, totals
    assert totals["scaled"] > 30_000 and totals["recovery"] > 10_000, totals


def test_far_targets_return_the_minimiser_the_pull_ends_at(car):
    """For a target beyond the cap the answer does not depend on how far it is: the QP over the bounded box
    has a minimiser that is constant in the target's distance past its last breakpoint. At the issue's case,
    u_ref = 1e16 (u was [24, 2.05], outside the box, certified) and 1e300 (u was NaN, certified)."""
    x = random_states(2000, seed=3)
    g = torch.Generator().manual_seed(5)
    direction = torch.randn(x.shape[0], 2, generator=g, dtype=D)
    answers = []
    for t in (1e6, 1e16, 1e100, 1e300, torch.finfo(D).max / 2):
        with torch.no_grad():
            res = car.solve(x, direction / direction.abs().amax(1, keepdim=True) * t)
        # the target is u_ref where every tower is in its domain (else a recovery or fallback vertex)
        assert bool(res.target_scaled[res.in_domain].all()) and int(res.in_domain.sum()) > 500
        assert bool(((res.u >= car.u_lo) & (res.u <= car.u_hi)).all())
        answers.append(res.u)
    # the moved target's direction is exact to ε · _MAX_TARGET (2e−12 half-widths): so is the answer
    for u in answers[1:]:
        torch.testing.assert_close(u, answers[0], atol=1e-10, rtol=0)
    # and a target just inside the cap gives the same control as one far beyond it, where the pull has ended
    # (here: every sample of this set whose control sits at a vertex of the box)
    with torch.no_grad():
        near = car.solve(x, direction / direction.abs().amax(1, keepdim=True) * (_MAX_TARGET * 9.0))
    vertex = ((answers[0] - car.u_lo).abs() < 1e-12) | ((answers[0] - car.u_hi).abs() < 1e-12)
    vertex = vertex.all(1)
    assert int(vertex.sum()) > 100
    torch.testing.assert_close(near.u[vertex], answers[0][vertex], atol=1e-10, rtol=0)
    # the state
    x0 = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=D)
    for t in (1e16, 1e300, -1e300):
        res = car.solve(x0, torch.full((1, 2), t, dtype=D))
        assert bool(((res.u >= car.u_lo) & (res.u <= car.u_hi)).all()) and bool(torch.isfinite(res.u).all())
        value, _ = box_normalised_rows(car, res, res.u.detach())
        assert bool(res.certified) and float(value.min()) >= -ROW_TOL


def test_integer_u_ref_is_converted_never_truncated(car):
    x = random_states(64, seed=7)
    g = torch.Generator().manual_seed(8)
    ints = torch.randint(-40, 40, (64, 2), generator=g)
    ref = car.solve(x, ints.to(D))
    for dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8):
        u_ref = ints.clamp(min=0) if dtype == torch.uint8 else ints
        res = car.solve(x, u_ref.to(dtype))
        assert res.u.dtype == D  # the dtype of x: an integer control would truncate
        expected = car.solve(x, u_ref.to(D)).u if dtype == torch.uint8 else ref.u
        torch.testing.assert_close(res.u, expected, atol=0, rtol=0)
    assert not bool((ref.u == ref.u.round()).all())  # the controls are not integers
    # beyond 2^53 an int64 is rounded to the nearest float64, as torch converts it
    big = torch.tensor([[2**62 + 1, -(2**61) - 3]], dtype=torch.int64)
    res = car.solve(x[:1], big)
    torch.testing.assert_close(res.u, car.solve(x[:1], big.to(D)).u, atol=0, rtol=0)
    # the dtype of a float32 x is kept for an integer u_ref
    assert car.solve(x.float(), ints).u.dtype == torch.float32


@pytest.mark.parametrize("dtype", [torch.bool, torch.complex128])
def test_bool_and_complex_u_ref_are_refused_by_name(car, dtype):
    x = random_states(4, seed=9)
    with pytest.raises(ValueError, match=rf"u_ref must have a real dtype .*got {dtype}"):
        car.solve(x, torch.zeros(4, 2, dtype=dtype))


def test_states_far_outside_every_domain_still_get_a_control_in_the_box(car):
    """Finite states of any size, in or out of the domains (inside an obstacle, huge coordinates, huge
    speeds): a finite control in the box, and `certified` only where the rows hold."""
    x = torch.tensor(
        [
            [1.0, 1.0, 0.0, 1.0],  # the centre of an obstacle
            [3.0, 2.5, 1.0, -2.0],
            [1e6, -1e6, 1e3, 1e4],
            [1e150, 1e150, 1e150, 1e150],
            [-1e300, 1e300, -1e300, 1e300],
            [0.0, 0.0, 0.0, 0.0],  # stopped: no steering authority
            [0.0, 0.0, 0.0, 1e-300],
        ],
        dtype=D,
    )
    for u_ref in (None, torch.full((x.shape[0], 2), 1e308, dtype=D), torch.full((x.shape[0], 2), -3.0)):
        res = car.solve(x, u_ref)
        assert bool(torch.isfinite(res.u).all()), res.u
        assert bool(((res.u.to(D) >= car.u_lo) & (res.u.to(D) <= car.u_hi)).all())
        value, rounding = box_normalised_rows(car, res, res.u.detach().to(D))
        eps = torch.finfo(res.u.dtype).eps
        held = (value >= -(ROW_TOL + eps * rounding)) | ~res.barrier_in_domain
        assert bool(held[res.certified].all())
        # inside an obstacle (h < 0), or rows that overflow: out of the domain, never certified
        assert not bool(res.certified[[0, 1, 3, 4]].any()) and bool(res.recovery[[0, 1, 3, 4]].all())
