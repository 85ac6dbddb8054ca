"""The safety layer: barrier and Lyapunov towers feeding one differentiable QP (`docs/theory.md` §5–6).

For a state x and a reference control u_ref (zero by default: the paper's problem, eq. (15)), the layer
returns

    u*(x) = argmin_{u, δ}  ½ (u − u_ref)ᵀ Q (u − u_ref) + ½ p δ²
            s.t.           a_k(x) + b_k(x)ᵀ u ≥ 0        k = 1 … K   (hard: one row per barrier tower)
                           c(x) + e(x)ᵀ u + δ ≥ 0                     (the relaxed Lyapunov row, if any)
                           u_lo ≤ u ≤ u_hi,

differentiable with respect to x, u_ref and every learnable parameter of the towers. With u_ref from
another model (a policy network) the layer is a safety filter.

**Each row where its tower holds** (`docs/theory.md` §6). A tower's row means something only inside the
tower's domain (all its levels > 0). Per sample:

* a barrier tower in its domain always contributes its hard row, whatever the other towers do;
* a barrier tower out of its domain (h > 0 but some ψ_i ≤ 0: physically safe, certificate lost) puts the
  sample in **recovery**: the QP's target becomes the control in the box that raises ψ_{r_b−1} of the broken
  tower(s) fastest, the hard rows of the towers still in their domain stay, the Lyapunov row is dropped.
  Only ψ_{r_b−1} has a rate that depends on u (relative degree), and b = (γ/ψ²) ∇ψ_{r_b−1}·G points along
  that rate's gradient whatever the signs of the levels below, so raising it pushes the chain of levels
  back toward its domain. The step is flagged and never counted as certified;
* the Lyapunov tower out of its domain (some χ_i ≤ 0) loses only its own row; by `lyapunov_fallback` the
  target becomes the control that raises χ_{r_l−1} fastest (`"recover"`, the default: it turns a car that
  heads away from the goal back toward it) or u_ref (`"reference"`, for a policy that drives the task).

**Infeasibility.** When the hard rows and the box cannot hold together, no QP has a meaningful answer. The
layer reports it per sample (`feasible = False`, never NaN) and, by `mode`:

* `"elastic"` (default): those samples are solved again with every barrier row softened by its own
  slack s_k, `(a_k + b_kᵀu)/‖(a_k + b_kᵀc, r ⊙ b_k)‖ + s_k ≥ 0` (normalised in box units, below),
  penalised by `½ ρ Σ s_k²` with ρ = `elastic_weight` × max diag RQR (large); the returned
  `barrier_violation` (B, K) = max(0, −(a_k + b_kᵀu)) says by how much each row is broken and is what
  training penalises;
* `"strict"`: raise `InfeasibleQPError` naming the sample indices.

**Units.** The QP is solved in box units, u = c + r ⊙ û (c the box centre, r its half-width; c = 0,
r = Q_ii^{−½} for a control with an infinite bound), so that its conditioning and its safeguards do not
depend on the units of u (`docs/theory.md` §5). Two safeguards remain, reported per sample where they bind
(`SafetyResult.slack_weight_capped`, `SafetyResult.target_scaled`).

**The promise.** `solve` and `forward` never raise on a finite state of the right shape in the elastic
mode: being out of a domain, recovering and being infeasible are per-sample flags of `SafetyResult`. For
any finite x and u_ref (any real dtype, any magnitude up to the float64 maximum) u is finite and within the
box, and `certified` is True only where a final check finds that the returned u satisfies every hard row
(to `ROW_TOL`) and the box.
"""

from __future__ import annotations

import importlib
import math
import os
import re
import types
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import nn

from hdsc_torch import _elastic_op, qp
from hdsc_torch._config import check_keys, check_option
from hdsc_torch._io import write_atomic
from hdsc_torch.margin import HEADROOM_FRACTION, NoiseMargin
from hdsc_torch.qp import _common as qp_common
from hdsc_torch.qp import _exact as qp_exact
from hdsc_torch.systems.base import ControlAffineSDE, build_system
from hdsc_torch.towers import (
    BarrierTower,
    DomainError,
    HOCBFTower,
    LyapunovTower,
    RelativeDegreeError,
    build_tower,
)

Mode = Literal["elastic", "strict"]
LyapunovFallback = Literal["recover", "reference"]

FILE_FORMAT = "hdsc_torch.SafetyLayer"
FILE_VERSION = 1
#: The QP is solved in box units (`SafetyLayer._box_scale`: u = c + r ⊙ û, Q̃ = RQR / max diag RQR), so that
#: nothing below depends on the units of u. Two safeguards remain, each reported per sample where it binds:
#:
#: * the weight of the scaled Lyapunov slack δ̂ = δ/s, p s² / max diag RQR, is capped at `_MAX_SLACK_WEIGHT`
#:   (flag `SafetyResult.slack_weight_capped`, set where the cap is below the posed weight and δ > 0). Past it
#:   the QP is lexicographic in effect (minimise δ first), the multipliers grow with the weight, and the
#:   active-set tolerance, which has a term 1000ε‖λ‖₁ (`hdsc_torch.qp._rowspace`), loosens every row with
#:   them, the hard barrier rows included. Measured on 20,000 random car states of each shipped car config
#:   (speeds 0.002 … 2.2 m/s): worst hard-row violation 1.5e−10 (normalised) with the cap at 1e6, 3e−8 with
#:   1e8, 5e−6 uncapped. Where it binds, δ costs more than 1e6 times the cost of moving the most expensive
#:   control across its half-box; the answer moves by O(1/cap) (1.1e−6 of the box in `tests/test_units.py`).
#: * the target's distance from the box centre, ‖(u_ref − c)/r‖_∞, is capped at `_MAX_TARGET` half-widths
#:   (flag `SafetyResult.target_scaled`): a farther target is moved toward the centre along its direction. The
#:   minimiser of a QP over a bounded set is piecewise affine in the target's distance and constant beyond
#:   its last breakpoint; for targets that far out the answer is that constant (the box vertex or face the
#:   pull ends at) in all but nearly degenerate cases. Without the cap the row-space solver's residuals carry
#:   a rounding error of ε times the target's size (a target of 1e16 returned u outside the box).
_MAX_SLACK_WEIGHT = 1e6
_MAX_TARGET = 1e4
#: The final check of every returned control (`SafetyResult.certified`): each hard row, normalised in box
#: units, (a_k + b_kᵀu) / ‖(a_k + b_kᵀc, r ⊙ b_k)‖ ≥ −(`ROW_TOL` + ε_out Σ_i |b_ki u_i| / ‖…‖), ε_out the unit
#: roundoff of the returned dtype (the rounding of u to it), and u_lo ≤ u ≤ u_hi exactly.
ROW_TOL = 1e-8
#: A component of a recovery direction counts as zero below this fraction of the direction's norm: that
#: control has no authority over the broken level, and keeps its reference value.
_AUTHORITY_TOL = 1e-9
_OPTIONS = (
    "Q",
    "p",
    "u_lo",
    "u_hi",
    "backend",
    "mode",
    "elastic_weight",
    "lyapunov_fallback",
    "recovery_step",
    "noise_margin",
)


class InfeasibleQPError(ValueError):
    """The hard barrier rows and the control box cannot hold together (`mode="strict"`)."""

    def __init__(self, indices: list[int], total: int):
        self.indices = indices
        super().__init__(
            f"safety QP infeasible for {len(indices)} of {total} samples (indices {indices[:20]}"
            f"{' …' if len(indices) > 20 else ''}): the barrier rows cannot hold within the control bounds"
        )


@dataclass
class SafetyResult:
    """One solve of the safety layer for B states, K barrier towers, m controls.

    Attributes:
        u: (B, m) the control, always finite and within the box (checked, and clamped into it in its own
            dtype), for any finite x and u_ref.
        delta: (B,) the Lyapunov slack δ (zeros where the Lyapunov row is not in the QP).
        feasible: (B,) bool, False where the hard rows in the QP and the box cannot hold together (`u` is
            then the elastic solution).
        certified: (B,) bool, True where every barrier tower is in its domain, the QP is feasible, and the
            final check holds: the returned `u` satisfies every barrier row to `ROW_TOL` (normalised in box
            units, plus the rounding of `u` to its dtype) and the box. Never True on a recovery step.
        recovery: (B,) bool, True where some barrier tower is out of its domain: `u` is the recovery control.
        barrier_in_domain: (B, K) bool, tower k's levels ψ_0 … ψ_{r_b−1} are all > 0 (and finite).
        lyapunov_in_domain: (B,) bool, the Lyapunov levels χ_1 … χ_{r_l−1} are all > 0 (True without one).
        barrier_violation: (B, K) max(0, −(a_k + b_kᵀu)) where tower k is in its domain, else 0.
        barrier_margin: (B, K) min_i ψ_i of tower k (ψ_0 = h included): > 0 exactly in its domain;
            differentiable, for losses on the levels rather than on γ/ψ.
        a: (B, K), b: (B, K, m) the barrier rows; c: (B,), e: (B, m) the Lyapunov row (None without one).
            As evaluated: meaningful only where the tower is in its domain.
        check_failed: (B,) bool, the QP was solved as feasible but the returned `u` failed the final check
            (a numerical failure; `certified` is then False).
        slack_weight_capped: (B,) bool, the δ weight cap (`_MAX_SLACK_WEIGHT`) changed the QP there: the
            posed weight p s² exceeds it and δ > 0 (`docs/theory.md` §5).
        target_scaled: (B,) bool, the QP's target lay more than `_MAX_TARGET` half-widths from the box centre
            and was moved toward it along its direction (`docs/theory.md` §5).
        margin_capped: (B,) bool, the noise margin (`noise_margin`) asked for more than some row's headroom
            in the box and was capped there (`hdsc_torch.margin`); all False without a margin.
        noise_margin: (B, K) the margin μ_k taken off each hard row (a_k + b_kᵀu ≥ μ_k in the rows as the
            towers give them; `a` above is already tightened), zeros without one.
    """

    u: torch.Tensor
    delta: torch.Tensor
    feasible: torch.Tensor
    certified: torch.Tensor
    recovery: torch.Tensor
    barrier_in_domain: torch.Tensor
    lyapunov_in_domain: torch.Tensor
    barrier_violation: torch.Tensor
    barrier_margin: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor | None
    e: torch.Tensor | None
    check_failed: torch.Tensor
    slack_weight_capped: torch.Tensor
    target_scaled: torch.Tensor
    margin_capped: torch.Tensor
    noise_margin: torch.Tensor

    @property
    def in_domain(self) -> torch.Tensor:
        """(B,) bool: every tower, barrier and Lyapunov, is in its domain."""
        return self.barrier_in_domain.all(dim=1) & self.lyapunov_in_domain


@dataclass
class TowerRows:
    """The towers' top rows at a batch of states, with each tower's domain mask (float64): barrier tower k
    asks a_k + b_kᵀu ≥ 0, the Lyapunov tower c + eᵀu + δ ≥ 0 (`SafetyLayer.rows`)."""

    a: torch.Tensor  # (B, K)
    b: torch.Tensor  # (B, K, m)
    in_domain: torch.Tensor  # (B, K)
    margin: torch.Tensor  # (B, K) min over each tower's levels
    c: torch.Tensor | None  # (B,)
    e: torch.Tensor | None  # (B, m)
    lyapunov_in_domain: torch.Tensor  # (B,)
    #: (B, K) the noise margin μ_k taken off a_k (after its cap), None without `noise_margin`
    noise_margin: torch.Tensor | None = None
    #: (B,) the noise margin's cap at a row's headroom bound somewhere (None without `noise_margin`)
    margin_capped: torch.Tensor | None = None


class SafetyLayer(nn.Module):
    """Barrier towers (hard rows) + an optional Lyapunov tower (relaxed row) + the QP, as one module.

    Args:
        system: the control-affine SDE all towers share.
        barriers: one `BarrierTower` (or `HOCBFTower`, the deterministic baseline) per safe set (the safe
            set is their intersection); each gives one hard row.
        lyapunov: a `LyapunovTower` or None.
        Q: (m, m) positive-definite control weight, or (m,) its diagonal.
        p: weight of the Lyapunov slack δ (> 0).
        u_lo, u_hi: (m,) control bounds; `None` takes the system's (`system.u_lo`/`u_hi`), and an
            unbounded direction may be given as ±inf.
        backend: the QP backend, `"exact"` (default) or `"qpth"` (see `hdsc_torch.qp`).
        mode: `"elastic"` (default) or `"strict"` (see the module docstring).
        elastic_weight: the penalty on (row-normalised) barrier slacks in the elastic re-solve, relative
            to the largest entry of Q's diagonal.
        lyapunov_fallback: the target where the Lyapunov tower is out of its domain: `"recover"` (the
            control that raises χ_{r_l−1} fastest) or `"reference"` (u_ref).
        recovery_step: how far (in control units) a recovery moves a control component whose bound in the
            direction of ascent is infinite; bounded components go to their bound.
        noise_margin: None (default), or a `hdsc_torch.margin.NoiseMargin` (or a dict `{z, dt, form}`):
            every hard row is tightened so that the next sample stays in the tower's domain with
            probability ≥ Φ(z) (`docs/theory.md` §7); capped at each row's headroom in the box.
    """

    def __init__(
        self,
        system: ControlAffineSDE,
        barriers: Sequence[BarrierTower | HOCBFTower],
        lyapunov: LyapunovTower | None = None,
        Q: Sequence[float] | torch.Tensor | float = 1.0,
        p: float = 1000.0,
        u_lo: Sequence[float] | None = None,
        u_hi: Sequence[float] | None = None,
        *,
        backend: qp.Backend = "exact",
        mode: Mode = "elastic",
        elastic_weight: float = 1e4,
        lyapunov_fallback: LyapunovFallback = "recover",
        recovery_step: float = 1.0,
        noise_margin: NoiseMargin | dict[str, Any] | None = None,
    ):
        super().__init__()
        if not isinstance(system, ControlAffineSDE):
            raise ValueError(f"system must be a ControlAffineSDE, got {type(system).__name__}")
        barriers = list(barriers)
        for i, tower in enumerate(barriers):
            if not isinstance(tower, BarrierTower | HOCBFTower):
                raise ValueError(
                    f"barriers[{i}] must be a BarrierTower or an HOCBFTower, got {type(tower).__name__}"
                )
            if tower.system is not system:
                raise ValueError(f"barriers[{i}] must be built for `system`, got a tower of another system")
        if lyapunov is not None:
            if not isinstance(lyapunov, LyapunovTower):
                raise ValueError(f"lyapunov must be a LyapunovTower or None, got {type(lyapunov).__name__}")
            if lyapunov.system is not system:
                raise ValueError("lyapunov must be built for `system`, got a tower of another system")
        if not barriers and lyapunov is None:
            raise ValueError("barriers and lyapunov must give at least one tower, got none")
        check_option("backend", backend, qp.Backend)
        check_option("mode", mode, Mode)
        check_option("lyapunov_fallback", lyapunov_fallback, LyapunovFallback)
        for name, value in (("p", p), ("elastic_weight", elastic_weight), ("recovery_step", recovery_step)):
            if (
                isinstance(value, bool)
                or not isinstance(value, float | int)
                or not (math.isfinite(value) and value > 0)
            ):
                raise ValueError(f"{name} must be a finite float > 0, got {value!r}")
        m = system.control_dim
        self.system = system
        self.barriers = nn.ModuleList(barriers)
        self.lyapunov = lyapunov
        self.register_buffer("Q", _control_weight(Q, m))
        self.p = float(p)
        self.register_buffer("u_lo", _bound("u_lo", system.u_lo if u_lo is None else u_lo, m, -math.inf))
        self.register_buffer("u_hi", _bound("u_hi", system.u_hi if u_hi is None else u_hi, m, math.inf))
        if bool((self.u_lo >= self.u_hi).any()):
            raise ValueError(f"u_lo must be < u_hi, got u_lo={self.u_lo.tolist()}, u_hi={self.u_hi.tolist()}")
        self.backend = backend
        self.mode = mode
        self.elastic_weight = float(elastic_weight)
        self.lyapunov_fallback = lyapunov_fallback
        self.recovery_step = float(recovery_step)
        self.set_noise_margin(noise_margin)
        #: device → the fixed active-set table of `solve_traced`'s hard QP (`prepare_traced`)
        self._tables: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        """A copied or pickled layer drops what `prepare_traced` set up (its tables and the key under which
        `hdsc_torch._elastic_op` finds it): the copy prepares its own, so that no key names two layers."""
        state = super().__getstate__()
        state.pop("_elastic_key", None)
        state["_tables"] = {}
        return state

    def set_noise_margin(self, noise_margin: NoiseMargin | dict[str, Any] | None) -> None:
        """Switch the noise margin on (a `NoiseMargin` or `{z, dt, form}`), change it, or off (None), e.g. on
        a layer loaded from a file; checked against the towers as in the constructor. A layer prepared for
        `solve_traced` must be prepared again (`prepare_traced`): the margin's rows are other programs."""
        margin = NoiseMargin.build(noise_margin)
        if margin is not None:
            for i, tower in enumerate(self.barriers):
                margin.check_tower(tower, i)
        self.noise_margin = margin
        self._tables = {}  # `solve_traced` needs `prepare_traced` again: the margin's rows are other programs

    # -- the control --------------------------------------------------------------------------------
    def forward(self, x: torch.Tensor, u_ref: torch.Tensor | None = None) -> torch.Tensor:
        """The safe control u (B, m) at states `x` (B, n), in the dtype of a floating `u_ref` (else of x)."""
        return self.solve(x, u_ref).u

    def solve(self, x: torch.Tensor, u_ref: torch.Tensor | None = None) -> SafetyResult:
        """Solve the safety QP at `x` (B, n) with reference `u_ref` (B, m) or None (= 0).

        `x` and `u_ref` are checked once (shape, finiteness); the towers then run on the checked states.
        `u_ref` may have any real dtype: floating (the result comes back in it) or integer (converted to
        float64, never truncated; the result comes back in the dtype of `x`); bool and complex are refused.
        Any finite magnitude up to the float64 maximum is accepted (`docs/theory.md` §5).
        """
        out_dtype = _out_dtype(x, u_ref)
        u_ref = self._check_inputs(x, u_ref)
        return self._solve(x, u_ref, out_dtype, traced=False)

    def prepare_traced(self, x: torch.Tensor) -> bool:
        """Get ready for `solve_traced` at the checked states `x` (host-side: the towers' set-up, with a
        noise margin the barrier towers' programs of q = ‖∇ψ_{r−1}ᵀΣ‖², the fixed active-set tables of both
        QPs on x's device) and say whether it can run: every tower is derived by the fast engine and the
        mode is elastic (a strict layer raises, which no compiled program can)."""
        if self.mode != "elastic" or self.backend != "exact":
            return False
        with_noise = self.noise_margin is not None
        if not all(t.traceable(x, with_noise=with_noise) for t in self.barriers):
            return False
        if self.lyapunov is not None and not self.lyapunov.traceable(x):
            return False
        self._Q_inv = torch.linalg.inv(self.Q).to(x.device)  # Q is a buffer: data, never learned
        if str(x.device) not in self._tables:
            n, support, pairs = self._structure()
            sets = qp_exact.candidate_sets(support, pairs, n)
            self._tables[str(x.device)] = qp_exact.fixed_table(sets, len(support), n, x.device)
        _elastic_op.register(self)
        return True

    def solve_traced(self, x: torch.Tensor, u_ref: torch.Tensor | None = None) -> SafetyResult:
        """`solve` as straight-line tensor code for fixed shapes, so that `torch.compile` can fuse a whole
        closed-loop period (`hdsc_torch.sim`): no input check, no gathering of samples, no host
        synchronisation in Python, no Python branch on data.

        The same answer as `solve` (the tests hold them to 1e−12). The active set is picked from a
        candidate list fixed by the rows' structure (`_structure`) rather than read from the data. The two
        rare paths: the QP's full test of every candidate is a `torch.cond`
        (`hdsc_torch.qp._exact.solve_fixed`); where some sample's hard QP is infeasible, the elastic
        re-solve is one opaque operator that runs `solve`'s own re-solve of those samples, eagerly
        (`hdsc_torch._elastic_op`). `x` must be finite (B, n) and `prepare_traced(x)` must have returned
        True.
        """
        if str(x.device) not in self._tables:
            raise ValueError(
                f"solve_traced needs prepare_traced(x) first (on device {x.device}), and it must return True"
            )
        out_dtype = _out_dtype(x, u_ref)
        u_ref = (
            x.new_zeros(x.shape[0], self.system.control_dim, dtype=torch.float64) if u_ref is None else u_ref
        )
        return self._solve(x, u_ref.to(torch.float64), out_dtype, traced=True)

    def _solve(
        self, x: torch.Tensor, u_ref: torch.Tensor, out_dtype: torch.dtype, traced: bool
    ) -> SafetyResult:
        rows = self._rows(x, traced)
        recovery = ~rows.in_domain.all(dim=1)
        target = self._target(rows, recovery, u_ref)
        lyapunov_on = rows.lyapunov_in_domain & ~recovery
        # the two safeguards depend on the target and the Lyapunov row only (the same in the elastic problem)
        u, delta, feasible, heavy, t_scaled = self._solve_qp(
            rows, lyapunov_on, target, soft=False, traced=traced
        )
        if traced:
            u, delta = self._elastic_where_infeasible(rows, lyapunov_on, target, u, delta, feasible)
        elif bool((~feasible).any()):
            bad = ~feasible
            idx = torch.nonzero(bad).flatten()
            if self.mode == "strict":
                raise InfeasibleQPError(idx.tolist(), x.shape[0])
            u_el, delta_el = self._elastic_resolve(rows, idx, lyapunov_on, target)
            u = u.index_put((idx,), u_el)
            delta = delta.index_put((idx,), delta_el)
        u_out, u64, ok = self._final_check(rows, u, out_dtype)
        violation = torch.relu(-(rows.a + torch.bmm(rows.b, u64.unsqueeze(-1)).squeeze(-1)))
        violation = torch.where(rows.in_domain, violation, torch.zeros_like(violation))
        return SafetyResult(
            u=u_out,
            delta=delta,
            feasible=feasible,
            certified=feasible & ~recovery & ok,
            recovery=recovery,
            barrier_in_domain=rows.in_domain,
            lyapunov_in_domain=rows.lyapunov_in_domain,
            barrier_violation=violation,
            barrier_margin=rows.margin,
            a=rows.a,
            b=rows.b,
            c=rows.c,
            e=rows.e,
            check_failed=feasible & ~ok,
            slack_weight_capped=heavy & (delta.detach() > 0),
            target_scaled=t_scaled,
            margin_capped=(
                torch.zeros_like(feasible) if rows.margin_capped is None else rows.margin_capped & ~recovery
            ),
            noise_margin=torch.zeros_like(rows.a) if rows.noise_margin is None else rows.noise_margin,
        )

    def _final_check(
        self, rows: TowerRows, u: torch.Tensor, out_dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The returned control and its check, for every sample (tensor code, no host synchronisation).

        u (float64) goes to `out_dtype`, a non-finite entry (none is expected) is replaced by the box centre
        (0 where unbounded), and the result is clamped into the box as represented in `out_dtype` (each bound
        rounded inward; a bound beyond the dtype's range becomes its largest finite value). Then each hard
        row in its domain is checked at the returned value, normalised in box units, against `ROW_TOL` plus
        the rounding of u to `out_dtype` (`ROW_TOL`'s comment), and so is the box. Returns (u in `out_dtype`,
        the same u in float64, ok (B,) bool)."""
        f64 = torch.float64
        centre, half, _, _ = self._box_scale()
        lo, hi = _inward(self.u_lo, out_dtype, -1), _inward(self.u_hi, out_dtype, +1)
        u_out = u.to(out_dtype)
        finite = torch.isfinite(u_out)
        u_out = torch.where(finite, u_out, torch.where(torch.isfinite(centre), centre, 0.0).to(out_dtype))
        u_out = torch.clamp(u_out, lo, hi)
        u64 = u_out.to(f64)
        uc = u64.detach()
        ok = finite.all(dim=1) & ((uc >= self.u_lo) & (uc <= self.u_hi)).all(dim=1)
        if rows.a.shape[1]:
            a1, b1 = _prescaled(rows.a.detach(), rows.b.detach())
            a_hat, b_hat = a1 + b1 @ centre, b1 * half
            norm = torch.linalg.vector_norm(torch.cat([b_hat, a_hat[..., None]], dim=-1), dim=-1)
            norm = norm.clamp_min(1e-300)
            value = (a_hat + (b_hat * ((uc - centre) / half)[:, None, :]).sum(-1)) / norm
            rounding = torch.finfo(out_dtype).eps * (b1.abs() * uc.abs()[:, None, :]).sum(-1) / norm
            held = (value >= -(ROW_TOL + rounding)) | ~rows.in_domain
            ok = ok & held.all(dim=1)
        return u_out, u64, ok

    def _elastic_where_infeasible(
        self,
        rows: TowerRows,
        lyapunov_on: torch.Tensor,
        target: torch.Tensor,
        u: torch.Tensor,
        delta: torch.Tensor,
        feasible: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`solve_traced`'s elastic path: the operator `hdsc_torch::elastic_resolve` re-solves the infeasible
        samples eagerly (`_elastic_resolve`, as `solve` does), and its answer is kept there.

        The operator is called only when some sample is infeasible: a `torch.cond` on `feasible.all()`,
        whose other branch returns zeros (which `torch.where` then discards). Every call of the operator
        crosses into Python (about 40–60 µs, forward and backward alike), in a period whose compiled
        kernels take about 1 ms, for a path that runs in a few periods in a million."""
        lyapunov = rows.c is not None
        operands = (self._elastic_key, feasible, rows.a, rows.b, rows.in_domain, rows.margin)
        operands += (rows.lyapunov_in_domain, lyapunov_on)
        at_target = len(operands)  # where the target (B, m) sits among the operands
        operands += (target,)
        operands += (rows.c, rows.e) if lyapunov else ()

        def resolve(*ops):
            return torch.ops.hdsc_torch.elastic_resolve(*ops, *(() if lyapunov else (None, None)))

        def feasible_everywhere(*ops):  # zeros shaped as (u (B, m), δ (B,))
            u0 = ops[at_target]
            return u0.new_zeros(u0.shape), u0.new_zeros(u0.shape[0])

        u_el, delta_el = torch.cond(feasible.all(), feasible_everywhere, resolve, operands)
        return torch.where(feasible[:, None], u, u_el), torch.where(feasible, delta, delta_el)

    def _elastic_resolve(
        self, rows: TowerRows, idx: torch.Tensor, lyapunov_on: torch.Tensor, target: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The elastic problem of the samples `idx` (every hard row softened, `docs/theory.md` §5), from the
        rows of the whole batch: (u (len(idx), m) clipped into the box, δ (len(idx),)). The elastic problem
        is feasible by construction; should the solver still fail, the control at least respects the
        actuator bounds (the sample stays flagged infeasible)."""
        u_el, delta_el, _, _, _ = self._solve_qp(_take(rows, idx), lyapunov_on[idx], target[idx], soft=True)
        return self._clip(u_el), delta_el

    def check_domain(self, x: torch.Tensor) -> None:
        """Raise `DomainError` unless every state of `x` lies in every tower's domain (naming the tower, the
        level and the sample; other ValueErrors of the towers pass through with the tower named).

        The paper's guarantee needs x(t₀) ∈ ∩C_i; a rollout's initial states are checked with this.
        """
        towers = [*(("barriers", i, t) for i, t in enumerate(self.barriers))]
        if self.lyapunov is not None:
            towers.append(("lyapunov", None, self.lyapunov))
        for name, i, tower in towers:
            label = name if i is None else f"{name}[{i}]"
            try:
                tower.evaluate(x)
            except DomainError as err:
                raise DomainError(
                    f"{label}: {err}",
                    kind=err.kind,
                    level=err.level,
                    value=err.value,
                    sample=err.sample,
                    count=err.count,
                ) from None
            except RelativeDegreeError:
                raise
            except ValueError as err:
                raise ValueError(f"{label}: {err}") from None

    def barrier_capacity(self, result: SafetyResult) -> torch.Tensor:
        """The box's headroom for each hard row of a solve (B, K): κ_k = max over u_lo ≤ u ≤ u_hi of
        (a_k + b_kᵀu) / ‖(a_k, b_k)‖, attained with each u_i at its bound in the sign of b_ki (+inf where
        that bound is infinite; 0 where tower k is out of its domain).

        κ_k ≤ 0 where row k alone cannot hold within the box: the cause of an infeasible step when one row
        is active. Differentiable; a diagnostic, computed only when asked for.
        """
        a, b = result.a, result.b
        norm = torch.linalg.vector_norm(torch.cat([a[..., None], b], dim=-1), dim=-1)
        capacity = self._headroom(a, b) / norm.clamp_min(1e-300)  # +inf stays +inf
        return torch.where(result.barrier_in_domain, capacity, torch.zeros_like(capacity))

    def _check_inputs(self, x: torch.Tensor, u_ref: torch.Tensor | None) -> torch.Tensor:
        """Check x and u_ref with one host synchronisation; return u_ref in float64 (zeros for None): an
        integer u_ref is converted, never truncated (its values up to 2⁵³ exactly, beyond rounded)."""
        system, m = self.system, self.system.control_dim
        if not (isinstance(x, torch.Tensor) and x.ndim == 2 and x.shape[1] == system.state_dim):
            system.check_state(x)  # raises the descriptive error
        if not x.is_floating_point():
            system.check_state(x)
        B = x.shape[0]
        if u_ref is not None and not (isinstance(u_ref, torch.Tensor) and u_ref.shape == (B, m)):
            shape = tuple(u_ref.shape) if isinstance(u_ref, torch.Tensor) else type(u_ref).__name__
            raise ValueError(f"u_ref must have shape {(B, m)}, got {shape}")
        if u_ref is not None and (u_ref.dtype == torch.bool or u_ref.is_complex()):
            raise ValueError(
                f"u_ref must have a real dtype (floating, or integer: converted to float64), "
                f"got {u_ref.dtype}"
            )
        checks = [torch.isfinite(x).all()] + ([] if u_ref is None else [torch.isfinite(u_ref).all()])
        finite = torch.stack(checks).tolist()
        if not finite[0]:
            system.check_state(x)
        if u_ref is None:
            return x.new_zeros(B, m, dtype=torch.float64)
        if not finite[1]:
            raise ValueError("u_ref must be finite, got NaN or Inf")
        return u_ref.to(torch.float64)

    # -- rows, domains and the target -----------------------------------------------------------------
    def rows(self, x: torch.Tensor, *, check: bool = True) -> TowerRows:
        """Every tower's top row at states `x` (B, n) and where each tower is in its domain, as the QP
        poses them; differentiable in x and in the gains. `x` is checked (shape, dtype, finite) unless
        `check=False` (states of a rollout, whose rows the caller masks)."""
        if check:
            self._check_inputs(x, None)
        return self._rows(x)

    def _rows(self, x: torch.Tensor, traced: bool = False) -> TowerRows:
        """Every tower's top row at the checked states `x`, and where each tower is in its domain."""
        B, m, f64 = x.shape[0], self.system.control_dim, torch.float64
        a_rows, b_rows, masks, margins, noise, capped = [], [], [], [], [], []
        nm = self.noise_margin
        for tower in self.barriers:
            with_noise = nm is not None
            if traced:
                ev = tower.evaluate_traced(x, with_noise=with_noise)
            else:
                ev = tower.evaluate_checked(x, with_noise=with_noise)
            a, b = ev.a.to(f64), ev.b.to(f64)
            masks.append(_in_domain(ev.levels, a, b))
            margins.append(ev.levels.min(dim=1).values.to(f64))
            if nm is not None:  # a + bᵀu ≥ μ, μ capped at the row's headroom in the box (hdsc_torch.margin)
                mu = nm.row_margin(tower, ev).to(f64)
                room = torch.relu(self._headroom(a, b)) * HEADROOM_FRACTION
                capped.append(mu > room)
                mu = torch.minimum(mu, room)
                noise.append(mu)
                a = a - mu
            a_rows.append(a)
            b_rows.append(b)
        c = e = None
        lyapunov_in_domain = torch.ones(B, dtype=torch.bool, device=x.device)
        if self.lyapunov is not None:
            ev = self.lyapunov.evaluate_traced(x) if traced else self.lyapunov.evaluate_checked(x)
            c, e = ev.a.to(f64), ev.b.to(f64)
            lyapunov_in_domain = _in_domain(ev.levels, c, e)
        if not a_rows:
            empty = torch.zeros(B, 0, dtype=torch.bool, device=x.device)
            none = x.new_zeros(B, 0, dtype=f64)
            return TowerRows(none, x.new_zeros(B, 0, m, dtype=f64), empty, none, c, e, lyapunov_in_domain)
        return TowerRows(
            torch.stack(a_rows, 1),
            torch.stack(b_rows, 1),
            torch.stack(masks, 1),
            torch.stack(margins, 1),
            c,
            e,
            lyapunov_in_domain,
            noise_margin=torch.stack(noise, 1) if noise else None,
            margin_capped=torch.stack(capped, 1).any(dim=1) if capped else None,
        )

    def _headroom(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """max over the box of a + bᵀu for rows a (...,), b (..., m): each u_i at its bound in the sign of
        b_i (+inf where that bound is infinite). Unnormalised; `barrier_capacity` divides by ‖(a, b)‖."""
        lo, hi = self.u_lo.to(b.dtype), self.u_hi.to(b.dtype)
        bound = torch.where(b > 0, hi, torch.where(b < 0, lo, torch.zeros_like(b)))
        finite = torch.isfinite(bound)
        best = a + (b * torch.where(finite, bound, torch.zeros_like(bound))).sum(dim=-1)
        return torch.where(finite.all(dim=-1), best, torch.full_like(best, math.inf))

    def _target(self, rows: TowerRows, recovery: torch.Tensor, u_ref: torch.Tensor) -> torch.Tensor:
        """The control the QP stays closest to: u_ref, or a recovery / Lyapunov-fallback vertex (B, m)."""
        target = u_ref
        if self.lyapunov is not None and self.lyapunov_fallback == "recover":
            fallback = self._ascent_vertex(_unit(rows.e)[:, None, :], u_ref)
            target = torch.where(rows.lyapunov_in_domain[:, None], target, fallback)
        if rows.a.shape[1]:
            broken = ~rows.in_domain  # (B, K): the recovery raises ψ_{r_b−1} of each broken tower
            direction = torch.where(broken[:, :, None], _unit(rows.b), torch.zeros_like(rows.b))
            target = torch.where(recovery[:, None], self._ascent_vertex(direction, u_ref), target)
        return target

    def _ascent_vertex(self, directions: torch.Tensor, u_ref: torch.Tensor) -> torch.Tensor:
        """argmax over the box of Σ_j d_jᵀu for unit directions `directions` (B, J, m): each control at its
        bound in the sign of the summed direction, at u_ref (clipped) where it has no authority (B, m)."""
        d = directions.sum(dim=1).detach()
        tol = _AUTHORITY_TOL * torch.linalg.vector_norm(d, dim=1, keepdim=True)
        lo, hi = self.u_lo.to(u_ref.dtype), self.u_hi.to(u_ref.dtype)
        up = torch.where(torch.isfinite(hi), hi, u_ref + self.recovery_step)
        down = torch.where(torch.isfinite(lo), lo, u_ref - self.recovery_step)
        return torch.where(d > tol, up, torch.where(d < -tol, down, self._clip(u_ref)))

    def _clip(self, u: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(u, self.u_hi.to(u.dtype)), self.u_lo.to(u.dtype))

    # -- the QP ---------------------------------------------------------------------------------------
    def _structure(self) -> tuple[int, list[int], list[tuple[int, int]]]:
        """The structure of the hard QP `_solve_qp` assembles, known without data: the number of variables,
        each row's column support (a bit mask) and the pairs of box rows that cannot be active together.
        Rows: the K barrier rows (u), the Lyapunov row (u and δ), u ≤ u_hi, −u ≤ −u_lo (one column each; an
        infinite bound is the zero row, never active)."""
        K, m = len(self.barriers), self.system.control_dim
        L = int(self.lyapunov is not None)
        support = [(1 << m) - 1] * K
        support += [((1 << m) - 1) | (1 << m)] * L
        for bound in (self.u_hi, self.u_lo):
            support += [(1 << i) if math.isfinite(float(bound[i])) else 0 for i in range(m)]
        pairs = [(K + L + i, K + L + m + i) for i in range(m)]
        return m + L, support, pairs

    def _box_scale(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The non-dimensionalisation u = c + r ⊙ û of the QP (`docs/theory.md` §5): c the box centre and r
        its half-width where both bounds are finite, else c = 0 and r = Q_ii^{−½} (the control's cost scale);
        Q̃ = R Q R / q̂ (max diag Q̃ = 1) and q̂ = max diag RQR. Returns (c, r, Q̃, q̂), float64 (m,), (m,),
        (m, m), 0-d. Every quantity of the scaled QP is then invariant under a change of the units of u."""
        lo, hi, Q = self.u_lo, self.u_hi, self.Q
        both = torch.isfinite(lo) & torch.isfinite(hi)
        centre = torch.where(both, 0.5 * lo + 0.5 * hi, torch.zeros_like(lo))
        half = torch.where(both, 0.5 * hi - 0.5 * lo, torch.diagonal(Q).rsqrt())
        Qs = Q * half[:, None] * half[None, :]
        q_hat = torch.diagonal(Qs).max()
        return centre, half, Qs / q_hat, q_hat

    def _solve_qp(
        self,
        rows: TowerRows,
        lyapunov_on: torch.Tensor,
        target: torch.Tensor,
        soft: bool,
        traced: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Assemble `min ½zᵀHz + qᵀz s.t. Gz ≤ h` in box units, z = (û, [δ̂], [s_1 … s_K]), and solve it.

        Rows of towers out of their domain (and the Lyapunov row where `lyapunov_on` is False) enter as the
        harmless row 1 + 0ᵀu ≥ 0. Returns u (B, m) and δ (B,) in the user's units, the solver's feasibility
        (B,), and (B,) bool: where the posed δ̂ weight exceeds `_MAX_SLACK_WEIGHT` on a Lyapunov row in the
        QP (the cap binds where, in addition, δ > 0), and where the target was moved (`_MAX_TARGET`).
        """
        B, K, m = rows.b.shape
        centre, half, Q_t, q_hat = self._box_scale()
        has_lyapunov = rows.c is not None
        n_slack = K if soft else 0
        n = m + int(has_lyapunov) + n_slack
        target_hat, target_scaled = _target_in_box_units(target, centre, half)
        H, q = self._objective(Q_t, target_hat, n, n_slack)
        a = torch.where(rows.in_domain, rows.a, 1.0)
        b = torch.where(rows.in_domain[:, :, None], rows.b, 0.0)
        G_b, h_b = self._barrier_rows(a, b, centre, half, int(has_lyapunov), n_slack)
        G_rows, h_rows = [G_b], [h_b]
        delta_scale = None
        weight_capped = torch.zeros(B, dtype=torch.bool, device=target.device)
        if has_lyapunov:
            c = torch.where(lyapunov_on, rows.c, 1.0)
            e = torch.where(lyapunov_on[:, None], rows.e, 0.0)
            G_l, h_l, delta_scale = self._lyapunov_row(c, e, centre, half, n_slack)
            G_rows.append(G_l)
            h_rows.append(h_l)
            # the posed weight of δ̂ = δ / s relative to max diag Q̃: p s² / q̂ (inf where it overflows)
            weight = self.p * delta_scale**2 / q_hat
            weight_capped = weight > _MAX_SLACK_WEIGHT
            H = H.expand(B, n, n).clone()
            H[:, m, m] = weight.clamp(max=_MAX_SLACK_WEIGHT)
        G_box, h_box = self._box_rows(B, n, centre, half)
        G, h = torch.cat([*G_rows, G_box], 1), torch.cat([*h_rows, h_box], 1)
        if traced:
            table = self._tables[str(target.device)]
            H = H.expand(B, n, n)
            H_inv = self._objective_inverse(H, half, q_hat)
            sol = qp_exact.solve_fixed(qp_common.Problem(H, q, G, h), table, H_inv)
        else:
            sol = qp.solve(H, q, G, h, backend=self.backend)
        z = sol.z
        u = centre + half * z[:, :m]
        if has_lyapunov:
            delta = z[:, m] * delta_scale
            weight_capped = weight_capped & lyapunov_on
        else:
            delta = z.new_zeros(B)
        return u, delta, sol.feasible, weight_capped, target_scaled

    def _objective_inverse(self, H: torch.Tensor, half: torch.Tensor, q_hat: torch.Tensor) -> torch.Tensor:
        """H⁻¹ (B, n, n) of the block-diagonal objective of `_objective` (Q̃, then the δ̂ weight, then ρ I for
        any slacks), from Q⁻¹ (`prepare_traced`) and reciprocals: no factorisation in a compiled period."""
        B, n, _ = H.shape
        m = self.system.control_dim
        inv = torch.zeros(B, n, n, dtype=H.dtype, device=H.device)
        Q_t_inv = self._Q_inv.to(H.dtype) * q_hat / (half[:, None] * half[None, :])  # (R Q R / q̂)⁻¹
        inv[:, :m, :m] = Q_t_inv
        diag = torch.diagonal(H, dim1=-2, dim2=-1)[:, m:]  # δ̂ and slack weights, (B, n − m)
        idx = torch.arange(m, n, device=H.device)
        inv[:, idx, idx] = 1.0 / diag
        return inv

    def _objective(
        self, Q_t: torch.Tensor, target_hat: torch.Tensor, n: int, n_slack: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """H (n, n) and q (B, n) of ½(û − t̂)ᵀQ̃(û − t̂) [+ ½ w δ̂², set with the Lyapunov row]
        [+ ½ ρ Σ s_k², ρ = elastic_weight (max diag Q̃ = 1): breaking a row costs more than any control]."""
        B, m = target_hat.shape
        H = torch.zeros(n, n, dtype=target_hat.dtype, device=target_hat.device)
        H[:m, :m] = Q_t.to(target_hat.dtype)
        if n_slack:
            H[n - n_slack :, n - n_slack :] = self.elastic_weight * torch.eye(
                n_slack, dtype=H.dtype, device=H.device
            )
        q = torch.cat([-(target_hat @ Q_t.to(target_hat.dtype)), target_hat.new_zeros(B, n - m)], dim=1)
        return H, q

    @staticmethod
    def _barrier_rows(
        a: torch.Tensor, b: torch.Tensor, centre: torch.Tensor, half: torch.Tensor, n_delta: int, n_slack: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows −b̂_kᵀû (− s_k) ≤ â_k in box units, each scaled to unit norm (B, K, n), (B, K):
        a + bᵀu = â + b̂ᵀû with â = a + bᵀc, b̂ = r ⊙ b (`_box_scale`).

        Scaling a hard row does not change the solution, only the conditioning (|b| ≈ 1e−7 next to |a| ≈ 10
        on the pendulum), so for hard rows the scale is detached, which is exact. The elastic slack s_k is in
        units of the normalised row: there the scale shapes the solution and keeps its gradient.
        """
        B, K, _ = b.shape
        a1, b1 = _prescaled(a, b)
        a_hat, b_hat = a1 + b1 @ centre, b1 * half
        G = torch.cat([-b_hat, b.new_zeros(B, K, n_delta)], dim=2)
        norm = torch.linalg.vector_norm(torch.cat([b_hat, a_hat[..., None]], dim=-1), dim=-1).clamp_min(
            1e-300
        )
        if not n_slack:
            norm = norm.detach()
        G, h = G / norm[..., None], a_hat / norm
        if n_slack:
            G = torch.cat([G, -torch.eye(K, dtype=b.dtype, device=b.device).expand(B, K, K)], dim=2)
        return G, h

    @staticmethod
    def _lyapunov_row(
        c: torch.Tensor, e: torch.Tensor, centre: torch.Tensor, half: torch.Tensor, n_slack: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The row −êᵀû − δ̂ ≤ ĉ in box units (ĉ = c + eᵀc_box, ê = r ⊙ e) in the variable δ̂ = δ / s,
        s = max(‖(ê, ĉ)‖, 1) (detached): (B, 1, n), (B, 1) and s (B,).

        −(ê/s)ᵀû − δ̂ ≤ ĉ/s with cost ½ p s² δ̂² is the same problem, but δ̂ stays O(1) where the tower's values
        are huge (χ_1 → 0⁺ near the edge of its domain gives |c| ~ 1e5), which would otherwise leave δ a
        coefficient of 1e−6 after row normalisation and no solver a usable tolerance. The row is divided by
        max(|c|, |e|_∞, 1) first (and s multiplied by it), so that no finite value overflows.
        """
        pre = torch.maximum(c.abs(), e.abs().amax(-1)).clamp_min(1.0).detach()
        c1, e1 = c / pre, e / pre[:, None]
        c_hat, e_hat = c1 + e1 @ centre, e1 * half
        s1 = torch.linalg.vector_norm(torch.cat([e_hat, c_hat[:, None]], dim=1), dim=1).detach()
        s1 = torch.maximum(s1, 1.0 / pre)
        G = torch.cat(
            [-e_hat / s1[:, None], -torch.ones_like(c)[:, None], e.new_zeros(e.shape[0], n_slack)], dim=1
        )
        return G[:, None, :], (c_hat / s1)[:, None], pre * s1

    def _box_rows(
        self, B: int, n: int, centre: torch.Tensor, half: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """û ≤ (u_hi − c)/r and −û ≤ (c − u_lo)/r (= 1 where both bounds are finite): (B, 2m, n), (B, 2m). An
        infinite bound enters as the zero row 0 ≤ 1, which the solver prunes; no host synchronisation."""
        m = self.system.control_dim
        device = centre.device
        eye = torch.eye(m, n, dtype=torch.float64, device=device)
        both = torch.isfinite(self.u_lo) & torch.isfinite(self.u_hi)
        bounds = torch.cat([(self.u_hi - centre) / half, (centre - self.u_lo) / half])
        bounds = torch.where(torch.cat([both, both]), 1.0, bounds)
        finite = torch.isfinite(bounds)
        G = torch.where(finite[:, None], torch.cat([eye, -eye]), 0.0)
        return G.expand(B, -1, -1), torch.where(finite, bounds, 1.0).expand(B, -1)

    # -- persistence --------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """Plain data (no code) describing the layer; `load_safety_layer` rebuilds it."""
        return {
            "system": self.system.config(),
            "barriers": [t.config() for t in self.barriers],
            "lyapunov": None if self.lyapunov is None else self.lyapunov.config(),
            "Q": self.Q.tolist(),
            "p": self.p,
            "u_lo": self.u_lo.tolist(),
            "u_hi": self.u_hi.tolist(),
            "backend": self.backend,
            "mode": self.mode,
            "elastic_weight": self.elastic_weight,
            "lyapunov_fallback": self.lyapunov_fallback,
            "recovery_step": self.recovery_step,
            "noise_margin": None if self.noise_margin is None else self.noise_margin.config(),
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> SafetyLayer:
        """Build a layer from plain data: `config` output, or the `layer:` section of a YAML config.

        Missing entries take the constructor's defaults; towers may be written as in `build_tower`. An
        unknown key is an error that names it. A barrier entry is a stochastic `BarrierTower` unless it says
        `kind: hocbf` (the deterministic `HOCBFTower` baseline: `alpha`, no `gamma`).
        """
        check_keys("layer", config, {"system", "barriers", "lyapunov", *_OPTIONS}, required=("system",))
        system = build_system(config["system"])
        barrier_configs = config.get("barriers") or []
        if not isinstance(barrier_configs, list):
            raise ValueError(f"layer.barriers must be a list of towers, got {type(barrier_configs).__name__}")
        for i, c in enumerate(barrier_configs):
            kind = c.get("kind", "barrier") if isinstance(c, dict) else "barrier"
            if kind not in ("barrier", "hocbf"):
                raise ValueError(f"layer.barriers[{i}].kind must be 'barrier' or 'hocbf', got {kind!r}")
        barriers = [build_tower({"kind": "barrier", **c}, system) for c in barrier_configs]
        lyap = config.get("lyapunov")
        lyapunov = None if lyap is None else build_tower({**lyap, "kind": "lyapunov"}, system)
        return cls(system, barriers, lyapunov, **{k: config[k] for k in _OPTIONS if k in config})

    def save(self, path: str | os.PathLike) -> None:
        """Write the configuration and the tensors to one file, atomically (never a half-written file).

        A class defined in a script run as `python script.py` is recorded as `__main__.Name`, which another
        program cannot resolve: a warning says so (define such classes in a module and import it)."""
        config = self.config()
        in_main = sorted(set(re.findall(r"'(__main__\.[^']+)'", repr(config))))
        if in_main:
            warnings.warn(
                f"SafetyLayer.save({path}): {', '.join(in_main)} is defined in the script being run "
                "(__main__); another program cannot load this file. Define it in a module and import it.",
                stacklevel=2,
            )
        payload = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "config": config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        write_atomic(path, lambda fh: torch.save(payload, fh))


def load_safety_layer(
    path: str | os.PathLike,
    map_location: str | torch.device | None = None,
    modules: Sequence[str | types.ModuleType] = (),
) -> SafetyLayer:
    """Rebuild a `SafetyLayer` saved with `SafetyLayer.save`.

    Loading a file never runs code from it: it is read with `torch.load(weights_only=True)` (only tensors
    and plain data), and its classes — systems, state functions, class-K families, recorded by qualified
    name — are resolved among the classes already defined (`hdsc_torch._config.no_imports`). A user class
    whose module is not imported is an error that names the module. `modules` are imported first, by the
    caller's explicit choice (names or module objects). A parameter or buffer that is not finite is refused
    by name.
    """
    from pathlib import Path

    from hdsc_torch._config import ConfigError, no_imports

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no safety-layer file at {path}")
    for module in modules:
        if isinstance(module, str):
            try:
                importlib.import_module(module)
            except ModuleNotFoundError as err:
                raise ValueError(f"load_safety_layer(modules=...): no module {module!r} ({err})") from None
        elif not isinstance(module, types.ModuleType):
            raise ValueError(f"modules must hold module names or modules, got {type(module).__name__}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated, corrupted, or not a torch file at all
        raise ValueError(
            f"{path} is not a readable hdsc_torch safety-layer file ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
        raise ValueError(
            f"{path} is not an hdsc_torch safety-layer file (format {_get(payload, 'format')!r})"
        )
    if payload.get("version") != FILE_VERSION:
        raise ValueError(
            f"{path} has safety-layer file version {payload.get('version')!r}; this hdsc_torch reads version "
            f"{FILE_VERSION}"
        )
    state = payload.get("state_dict")
    if isinstance(state, dict):
        for key, value in state.items():
            if (
                isinstance(value, torch.Tensor)
                and value.is_floating_point()
                and not torch.isfinite(value).all()
            ):
                if key.endswith(("u_lo", "u_hi")) and not torch.isnan(value).any():
                    continue  # an unbounded control: ±inf is its documented value
                raise ValueError(f"{path}: the parameter {key!r} is not finite ({value.tolist()})")
    try:
        with no_imports():
            layer = SafetyLayer.from_config(payload["config"])
        layer.load_state_dict(payload["state_dict"], strict=True)
    except ConfigError as err:
        raise ValueError(f"{path}: {err}") from None
    except (KeyError, TypeError, RuntimeError) as err:
        raise ValueError(f"{path}: malformed safety-layer file ({type(err).__name__}: {err})") from None
    return layer.to(map_location) if map_location is not None else layer


def _in_domain(levels: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,) bool: all levels > 0 and the row finite (ψ_i = 0 exactly makes γ/ψ_i infinite)."""
    finite = torch.isfinite(a) & torch.isfinite(b).all(dim=-1)
    return (levels > 0).all(dim=1) & torch.isfinite(levels).all(dim=1) & finite


def _out_dtype(x: torch.Tensor, u_ref: torch.Tensor | None) -> torch.dtype:
    """The dtype of the returned control: that of a floating `u_ref`, else that of `x`."""
    if isinstance(u_ref, torch.Tensor) and u_ref.is_floating_point():
        return u_ref.dtype
    return x.dtype if isinstance(x, torch.Tensor) and x.is_floating_point() else torch.float64


def _inward(bound: torch.Tensor, dtype: torch.dtype, side: int) -> torch.Tensor:
    """A bound (float64, (m,)) in `dtype`, rounded toward the inside of the box (`side` +1 for an upper
    bound, −1 for a lower one), an infinite or out-of-range one as the dtype's largest finite value."""
    t = bound.to(dtype)
    toward = torch.full_like(t, -side * math.inf)
    outside = t.to(torch.float64) > bound if side > 0 else t.to(torch.float64) < bound
    t = torch.where(outside, torch.nextafter(t, toward), t)
    big = torch.finfo(dtype).max
    return t.clamp(-big, big)


def _prescaled(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows (a, b) (B, K), (B, K, m) divided by max(|a|, |b|_∞) (detached; an exact rescaling of a row), so
    that moving them to box units cannot overflow for any finite value."""
    pre = torch.maximum(a.abs(), b.abs().amax(-1)).clamp_min(1e-300).detach()
    return a / pre, b / pre[..., None]


def _target_in_box_units(
    target: torch.Tensor, centre: torch.Tensor, half: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The target in box units, t̂ = (target − c)/r (B, m), moved toward the box centre along its own
    direction where ‖t̂‖_∞ exceeds `_MAX_TARGET`, and where that happened (B,) bool.

    Computed without overflow for any finite target (up to the float64 maximum): the target is first divided
    by κ = max(1, ‖target‖_∞). Differentiable; where the target is moved, the gradient is that of the moved
    target, which is the posed problem's wherever its minimiser no longer depends on the distance."""
    kappa = target.detach().abs().amax(1, keepdim=True).clamp_min(1.0)
    d = target / kappa - centre / kappa  # |d| ≤ 1 + |c|/κ: finite
    ratio = (d.abs() / half).amax(1, keepdim=True).clamp_min(1e-100)  # ‖t̂‖_∞ / κ (a floor: no 0 · inf)
    limit = _MAX_TARGET / ratio
    scaled = kappa > limit
    # the direct formula where the target is near enough (it may overflow only where it is not selected)
    return torch.where(scaled, d * (limit / half), (target - centre) / half), scaled[:, 0]


def _unit(v: torch.Tensor) -> torch.Tensor:
    """v / ‖v‖ along the last axis, 0 where v is zero or not finite."""
    v = torch.where(torch.isfinite(v), v, torch.zeros_like(v))
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return torch.where(norm > 0, v / norm.clamp_min(1e-300), torch.zeros_like(v))


def _take(rows: TowerRows, idx: torch.Tensor) -> TowerRows:
    def pick(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t[idx]

    return TowerRows(
        rows.a[idx],
        rows.b[idx],
        rows.in_domain[idx],
        rows.margin[idx],
        pick(rows.c),
        pick(rows.e),
        rows.lyapunov_in_domain[idx],
        pick(rows.noise_margin),
        pick(rows.margin_capped),
    )


def _get(payload: Any, key: str) -> Any:
    return payload.get(key) if isinstance(payload, dict) else type(payload).__name__


def _control_weight(Q: Sequence[float] | torch.Tensor | float, m: int) -> torch.Tensor:
    Q = torch.as_tensor(Q, dtype=torch.float64)
    if Q.ndim == 0:
        Q = Q * torch.eye(m, dtype=torch.float64)
    elif Q.ndim == 1:
        if Q.shape[0] != m:
            raise ValueError(f"Q as a diagonal must have {m} entries (control_dim), got {Q.shape[0]}")
        Q = torch.diag(Q)
    if Q.shape != (m, m):
        raise ValueError(f"Q must be ({m}, {m}), ({m},) or a float, got shape {tuple(Q.shape)}")
    if not bool(torch.isfinite(Q).all()) or not torch.allclose(Q, Q.T):
        raise ValueError(f"Q must be finite and symmetric, got {Q.tolist()}")
    if float(torch.linalg.eigvalsh(Q).min()) <= 0:
        raise ValueError(f"Q must be positive definite, got eigenvalues {torch.linalg.eigvalsh(Q).tolist()}")
    return Q


def _bound(name: str, value: Sequence[float] | None, m: int, default: float) -> torch.Tensor:
    if value is None:
        return torch.full((m,), default, dtype=torch.float64)
    t = torch.as_tensor([float(v) for v in value], dtype=torch.float64)
    if t.shape != (m,):
        raise ValueError(f"{name} must have {m} entries (control_dim), got {t.shape[0]}")
    if bool(torch.isnan(t).any()):
        raise ValueError(f"{name} must not contain NaN, got {t.tolist()}")
    return t
