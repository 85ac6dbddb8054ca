"""Admissible initial states and gains for them (`docs/theory.md` §3, admissibility).

A tower's guarantee starts from x0 ∈ ∩C_i: every level below the top row is > 0 at x0 — ψ_0 … ψ_{r−1} of a
`BarrierTower` or an `HOCBFTower`, χ_1 … χ_{r−1} of a `LyapunovTower`. `check_admissibility` reports the
levels at x0 and whether it is admissible; `propose_gains` finds gains that make it so, with a margin.

**The procedure: level by level, in closed form.** Level j + 1 depends on the gains of steps 0 … j only,
and affinely on the gain of step j: with the gains of steps 0 … j − 1 fixed (and so ψ_j),

    stochastic tower (γ_j, or υ_j of a Lyapunov tower):   ψ_{j+1} = α_j(ψ_j) + γ_j c_j,
        c_j = 𝓛_0ψ_j/ψ_j² − ‖∇ψ_jᵀΣ‖²/ψ_j³ = −𝓛_0(1/ψ_j)         (`docs/theory.md` §2–3);
    HOCBF, with α_j(s) = k_j D_j(s) + ρ_j(s) affine in its gain k_j (`Linear`: D = s, ρ = 0):
                                                          ψ_{j+1} = L_fψ_j + ρ_j(ψ_j) + k_j D_j(ψ_j).

c_j and L_fψ_j are read off one evaluation of the tower at the current gains (c_j = (ψ_{j+1} − α_j(ψ_j))/γ_j
exactly). The requirement at level j + 1, at every state of x0, is that the level keeps at least the
fraction `margin` of its class-K term, a scale in the level's own units:

    ψ_{j+1}(x0) ≥ margin · α_j(ψ_j(x0)),        0 < margin < 1.

For the stochastic tower it reads γ_j c_j ≥ −(1 − margin) α_j(ψ_j), so γ_j ∈ (0, γ_max] with
γ_max = min over the states with c_j < 0 of (1 − margin) α_j(ψ_j)/(−c_j) (∞ if there are none). For the
HOCBF it reads k_j ≥ k_min = max over the states of (−L_fψ_j/(1 − margin) − ρ_j(ψ_j))/D_j(ψ_j). Both
intervals are non-empty whenever ψ_j(x0) > 0, so by induction from ψ_0 = h **gains exist if and only if
h(x0) > 0** (barrier and HOCBF towers). A Lyapunov tower's first level χ_1 = d − 𝓛_0V_0 − cV_0 depends on no
weight: gains exist if and only if χ_1(x0) > 0, which is a matter of d (the error says which d would do).

Within the interval, the tower's current gain is kept if it lies there; otherwise the nearest end is taken,
moved 1e−6 (relative) inside, so that rounding cannot leave the level below its floor. The gain of the top
step (γ_{r−1}, k_{r−1}, υ_{r−1}) shapes only the QP row and is kept. The proposal is checked by evaluating
the tower with the proposed gains; the tower itself is left unchanged (`GainProposal.apply` writes them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hdsc_torch.classk import ClassK
from hdsc_torch.towers import BarrierTower, HOCBFTower, LyapunovTower

__all__ = ["AdmissibilityReport", "GainProposal", "check_admissibility", "propose_gains"]

Tower = BarrierTower | HOCBFTower | LyapunovTower

#: where the current gain lies outside the admissible interval, the nearest end moved this far inside
_INSIDE = 1e-6


@dataclass
class AdmissibilityReport:
    """The levels of a tower at B initial states and whether each lies in its domain ∩C_i.

    Attributes:
        names: the L level names, e.g. `("psi_0", "psi_1")` or `("chi_1",)`.
        levels: (B, L) the levels at x0 (detached).
        in_domain: (B,) bool, every level > 0 (and finite).
        message: what holds, or which level fails where and what can be done about it.
    """

    names: tuple[str, ...]
    levels: torch.Tensor
    in_domain: torch.Tensor
    message: str

    @property
    def admissible(self) -> bool:
        """Every state of x0 lies in the domain."""
        return bool(self.in_domain.all())


@dataclass
class GainProposal:
    """Gains for which every state of x0 lies in the tower's domain with the requested margin.

    Attributes:
        parameter: what the gains are: `"gamma"` (barrier), `"upsilon"` (Lyapunov) or `"alpha.k"` (HOCBF,
            the gain k of each class-K function).
        gains: one gain per step, bottom to top (the top step's is the tower's, unchanged).
        intervals: `(lo, hi)` the admissible interval of each constrained step j = 0 … L − 2 (γ_j ∈ (0, hi],
            k_j ∈ [lo, ∞)), for the gains of the steps below as proposed.
        levels: (B, L) the levels at x0 with the proposed gains.
        floors: (B, L) what each level must exceed: 0 for the first level (ψ_0 = h or χ_1, strictly), and
            margin · α_j(ψ_j(x0)) for level j + 1 (≥).
        margin: the requested margin.
    """

    parameter: str
    gains: tuple[float, ...]
    intervals: tuple[tuple[float, float], ...]
    levels: torch.Tensor
    floors: torch.Tensor
    margin: float

    def apply(self, tower: Tower) -> None:
        """Write the proposed gains into `tower` (in place, without gradient)."""
        if _parameter(tower) != self.parameter or len(tower.class_k) != len(self.gains):
            raise ValueError(
                f"tower must be a tower with {len(self.gains)} steps of {self.parameter}, got a "
                f"{type(tower).__name__} with {len(tower.class_k)} steps of {_parameter(tower)}"
            )
        for j, value in enumerate(self.gains):
            _write(tower, j, value)


def check_admissibility(tower: Tower, x0: torch.Tensor) -> AdmissibilityReport:
    """The levels of `tower` at `x0` (n,) or (B, n) and whether x0 ∈ ∩C_i (module docstring).

    Never raises for a state outside the domain: the report says which level fails and whether gains can
    help (`propose_gains`). The declared relative degree is not checked here (the tower's own `evaluate`
    does that on its first call).
    """
    _check_tower(tower)
    x = _states(tower, x0)
    levels = _levels(tower, x)
    names = tuple(tower._level_name(i) for i in range(levels.shape[1]))
    ok = (levels > 0) & torch.isfinite(levels)
    in_domain = ok.all(dim=1)
    B = x.shape[0]
    if bool(in_domain.all()):
        if levels.shape[1] == 0:
            message = f"x0 lies in the domain of the {tower.kind} tower: it has no levels below its row"
        else:
            s, i = _argmin(levels)
            message = (
                f"x0 lies in the domain of the {tower.kind} tower at all {B} states: every level is > 0 "
                f"(the smallest is {names[i]}(x0) = {float(levels[s, i]):.6g} at sample {s})"
            )
        return AdmissibilityReport(names, levels, in_domain, message)
    i = int(torch.nonzero(~ok.all(dim=0))[0])  # the lowest failing level
    bad, col = ~ok[:, i], levels[:, i]
    s = int(torch.argmin(torch.where(torch.isfinite(col), col, -math.inf)))  # the worst state (NaN first)
    message = (
        f"x0 lies outside the domain of the {tower.kind} tower at {int((~in_domain).sum())} of {B} states: "
        f"{names[i]}(x0) = {float(levels[s, i]):.6g} is not > 0 at sample {s} "
        f"({int(bad.sum())} of {B} states fail at this level); "
    )
    if i == 0:
        message += _first_level_advice(tower, levels)
    else:
        message += (
            f"{names[0]} is > 0 there and the higher levels depend on the gains: propose_gains(tower, x0) "
            "finds gains that admit x0"
        )
    return AdmissibilityReport(names, levels, in_domain, message)


def propose_gains(tower: Tower, x0: torch.Tensor, margin: float = 0.1) -> GainProposal:
    """Gains that put every state of `x0` (n,) or (B, n) in the domain of `tower`, with
    ψ_{j+1}(x0) ≥ margin · α_j(ψ_j(x0)) at every level (module docstring: the procedure and the scale).

    Proposes γ_0 … γ_{r−2} of a `BarrierTower`, υ_1 … υ_{r−2} of a `LyapunovTower`, and the gains k of
    α_0 … α_{r−2} of an `HOCBFTower` (whose class-K functions must be affine in k, as `Linear` and `Cubic`
    are). The tower is left unchanged; `GainProposal.apply` writes the gains.

    Raises:
        ValueError: no gains can work — h(x0) ≤ 0 (or χ_1(x0) ≤ 0 for a Lyapunov tower: a matter of d) —
            or the margin is not in (0, 1); the message says which level, where, and why.
    """
    _check_tower(tower)
    if isinstance(margin, bool) or not isinstance(margin, float | int) or not 0 < margin < 1:
        raise ValueError(f"margin must be a float in (0, 1), got {margin!r}")
    x = _states(tower, x0)
    report = check_admissibility(tower, x)
    levels, names = report.levels, report.names
    L = levels.shape[1]
    current = _gains(tower)
    if L and not bool(((levels[:, 0] > 0) & torch.isfinite(levels[:, 0])).all()):
        raise ValueError(f"no gains make x0 admissible: {report.message}")
    gains, intervals = list(current), []
    backup = [p.detach().clone() for p in tower.parameters()]
    try:
        for j in range(L - 1):  # step j: from level j (final) to level j + 1
            now = _levels(tower, x)
            s, above = now[:, j], now[:, j + 1]
            alpha = tower.class_k[j]
            with torch.no_grad():
                A = alpha(s)
            if isinstance(tower, HOCBFTower):
                D, rho = _k_slope(alpha, s, j)
                lf = above - A  # L_f ψ_j
                bound = (-lf / (1 - margin) - rho) / D
                lo, hi = max(float(bound.max()), 0.0), math.inf
                what = f"L_f {names[j]}"
                values = lf
            else:
                c = (above - A) / gains[j]  # −𝓛_0(1/ψ_j): ψ_{j+1} = α_j(ψ_j) + γ_j c_j
                neg = c < 0
                ratio = (1 - margin) * A[neg] / -c[neg]
                lo, hi = 0.0, (float(ratio.min()) if bool(neg.any()) else math.inf)
                what = f"the Itô term of {names[j + 1]}"
                values = c
            finite = bool(torch.isfinite(values).all()) and math.isfinite(lo) and not math.isnan(hi)
            if not (finite and hi > 0):
                raise ValueError(
                    f"no gains found for {names[j + 1]}: {what} is not finite at some state of x0 "
                    f"({names[j]}(x0) ranges over [{float(s.min()):.6g}, {float(s.max()):.6g}])"
                )
            intervals.append((lo, hi))
            gains[j] = _choose(gains[j], lo, hi)
            _write(tower, j, gains[j])
        final = _levels(tower, x)
        floors = torch.zeros_like(final)
        with torch.no_grad():
            for j in range(L - 1):
                floors[:, j + 1] = margin * tower.class_k[j](final[:, j])
    finally:
        with torch.no_grad():
            for p, b in zip(tower.parameters(), backup, strict=True):
                p.copy_(b)
    above = torch.cat([final[:, :1] > 0, final[:, 1:] >= floors[:, 1:]], dim=1) & torch.isfinite(final)
    if not bool(above.all()):  # a closed form that rounding defeated: say so rather than return bad gains
        j = int(torch.nonzero(~above.all(dim=0))[0])
        raise ValueError(
            f"the proposed {_parameter(tower)} {gains} leave {names[j]}(x0) below its floor (min "
            f"{float((final[:, j] - floors[:, j]).min()):.3g}): the levels are too ill-conditioned at x0"
        )
    return GainProposal(_parameter(tower), tuple(gains), tuple(intervals), final, floors, float(margin))


# -- helpers ------------------------------------------------------------------------------------------


def _check_tower(tower: object) -> None:
    if not isinstance(tower, BarrierTower | HOCBFTower | LyapunovTower):
        raise ValueError(
            f"tower must be a BarrierTower, HOCBFTower or LyapunovTower, got {type(tower).__name__}"
        )


def _parameter(tower: Tower) -> str:
    return {"barrier": "gamma", "lyapunov": "upsilon", "hocbf": "alpha.k"}[tower.kind]


def _states(tower: Tower, x0: torch.Tensor) -> torch.Tensor:
    """x0 as a checked (B, n) batch in the tower's dtype and on its device."""
    device = next(tower.parameters()).device
    x = torch.as_tensor(x0, device=device)
    if x.ndim == 1:
        x = x[None]
    tower.system.check_state(x)
    return x.detach().to(tower.dtype)


def _levels(tower: Tower, x: torch.Tensor) -> torch.Tensor:
    """(B, L) the levels at x with the tower's current gains, detached, without the domain or relative-
    degree checks (a state outside the domain is what is being judged). Autograd stays on: the reference
    engine differentiates to evaluate."""
    with torch.enable_grad():
        return tower._engine.evaluate(x, with_lie=False).levels.detach()


def _gains(tower: Tower) -> list[float]:
    if isinstance(tower, HOCBFTower):
        return [float(_k(alpha, j).detach().exp()) for j, alpha in enumerate(tower.class_k)]
    return [float(w) for w in tower.weights().detach()]


def _write(tower: Tower, j: int, value: float) -> None:
    with torch.no_grad():
        if isinstance(tower, HOCBFTower):
            _k(tower.class_k[j], j).fill_(math.log(value))
        else:
            tower.log_weights[j] = math.log(value)


def _k(alpha: ClassK, j: int) -> torch.nn.Parameter:
    """The log-gain `log_k` of α_j, which the HOCBF proposal tunes."""
    if "k" not in alpha.gain_names:
        raise ValueError(
            f"alpha[{j}] must have a gain k for an HOCBF gain proposal, got {type(alpha).__name__} with "
            f"gains {alpha.gain_names}"
        )
    return alpha.log_k


def _k_slope(alpha: ClassK, s: torch.Tensor, j: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(D, ρ) with α_j(s) = k D(s) + ρ(s) at the values `s` (B,): checked affine in k with D > 0."""
    _k(alpha, j)
    with torch.no_grad():
        gains = {name: v.detach() for name, v in alpha.gains().items()}
        k = gains["k"]
        a1, a2, a3 = (alpha.formula(s, **{**gains, "k": t * k}) for t in (1, 2, 3))
        D = (a2 - a1) / k
        scale = float(torch.stack([a1, a2, a3]).abs().max())
        affine = torch.allclose(a3 - a2, a2 - a1, rtol=1e-9, atol=1e-12 * (1 + scale))
    if not (affine and bool((D > 0).all())):
        raise ValueError(
            f"alpha[{j}] must be affine in its gain k with a positive slope for an HOCBF gain proposal "
            f"(as Linear and Cubic are), got {type(alpha).__name__}"
        )
    return D, a1 - k * D


def _choose(current: float, lo: float, hi: float) -> float:
    """The current gain if it lies in [lo, hi] (a little inside), else the nearest end moved inside."""
    if lo * (1 + _INSIDE) <= current <= hi * (1 - _INSIDE):
        return current
    return hi * (1 - _INSIDE) if current > hi * (1 - _INSIDE) else lo * (1 + _INSIDE)


def _argmin(levels: torch.Tensor) -> tuple[int, int]:
    flat = int(torch.argmin(levels))
    return flat // levels.shape[1], flat % levels.shape[1]


def _first_level_advice(tower: Tower, levels: torch.Tensor) -> str:
    if isinstance(tower, LyapunovTower):
        d = float(tower.d.detach())
        d_min = d - float(levels[:, 0].min())  # χ_1 = d − (𝓛_0V_0 + cV_0)
        return (
            "chi_1 = d - L_0 V_0 - c V_0 depends on no weight upsilon_i, so no gains can help; it is > 0 at "
            f"every state of x0 for d > {d_min:.6g} (now d = {d:.6g})"
        )
    return (
        "h(x0) = psi_0(x0) ≤ 0: the state is outside the safe set C_0 = {h > 0}, and no gains can change that"
    )
