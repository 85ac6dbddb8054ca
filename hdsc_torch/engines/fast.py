"""The fast engine: the tower derived once symbolically, evaluated as generated elementwise torch code.

The reference engine nests autograd, and its cost grows about tenfold per level (README, engines). This
engine does the calculus once per *configuration* instead of once per call:

1. **Capture.** f, G, Σ (`system.dynamics`) and the root function (h or V_0) are traced with `make_fx`
   and their aten graph is translated into symengine expressions of one sample's state symbols
   x_0 … x_{n−1} (`hdsc_torch.engines._symbolic.capture`). The user keeps writing plain torch.
2. **Derivation.** The levels follow from `docs/theory.md` §3–4 with the exact Itô chain rule of §2,

       𝓛_u(γ/ψ) = −γ 𝓛_uψ/ψ² + γ ‖∇ψᵀΣ‖²/ψ³,
       ψ_{i+1} = α_i(ψ_i) − 𝓛_0(γ_i/ψ_i),        a + bᵀu = α_{r−1}(ψ_{r−1}) − 𝓛_u(γ_{r−1}/ψ_{r−1}),

   where 𝓛_0φ = ∇φ·f + ½ Σ_j Σ_jᵀ∇²φ Σ_j differentiates through f(x) *and* Σ(x) (the symbols carry the state
   dependence, nothing is detached). Each level is derived from the previous level's expression; the
   weights γ_i (υ_i), the class-K gains and d stay symbols (`hdsc_torch.engines._symbolic.derive`). The
   deterministic HOCBF baseline (`kind="hocbf"`) is the same derivation with Σ = 0 and no reciprocal,
   ψ_{i+1} = L_fψ_i + α_i(ψ_i): cheaper (no Hessian), and Σ is still captured, only for the capture check.
3. **Code generation.** Common-subexpression elimination and one straight-line program of elementwise torch
   ops of the state columns and the parameter tensors (`hdsc_torch.engines._symbolic.codegen`), with a
   generated reverse-mode backward (`hdsc_torch.engines._symbolic.program`): rows differentiable with
   respect to x and every learnable parameter, to any order, on any device and dtype.

The derived artefact is cached in memory under everything that determines it — the system's class and
configuration, the traced graph with its constants, the tower kind, r, the class-K families and the decay
— so towers that differ only in their gain values share it, and a rollout pays the set-up once.

**Fallback.** Where the fast path cannot represent a tower exactly — an op without a symbolic translation,
data-dependent control flow, a tensor requiring grad inside f, G, Σ or the root (an `nn.Module` root with
trainable parameters), a class-K module that overrides `forward`, a capture that disagrees with the user's
functions on real states — the engine evaluates with the reference engine and says so once with a
`FastEngineFallbackWarning` naming the reason. It never returns a row it could not derive exactly.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any

import symengine as se
import torch
from torch import nn

from hdsc_torch.classk import ClassK
from hdsc_torch.engines import TowerEvaluation, TowerSpec
from hdsc_torch.engines._symbolic.capture import CapturedModel, UnsupportedError, capture
from hdsc_torch.engines._symbolic.codegen import generate, generate_views
from hdsc_torch.engines._symbolic.derive import (
    StepFamily,
    TowerDerivation,
    class_k_formula,
    derive,
    parameter_symbols,
)
from hdsc_torch.engines._symbolic.program import Program, functorch_active
from hdsc_torch.engines.reference import ReferenceEngine

__all__ = ["FastEngine", "FastEngineFallbackWarning", "clear_cache"]


class FastEngineFallbackWarning(UserWarning):
    """The fast engine cannot derive this tower exactly and evaluates it with the reference engine."""


@dataclass
class _Artefact:
    """What one configuration derives once: the generated programs and what the capture check needs.

    `rows(x, p)` returns the L levels, a and the m entries of b, each (B,); `rows_lie(x, p)` returns the
    same followed by the P·m entries of L_Gφ_p (row-major) and the P norms ‖∇φ_p‖; `rows_noise(x, p)` (None
    for a Lyapunov tower) the rows followed by q(ψ_{r−1}) = ‖∇ψ_{r−1}ᵀΣ‖². `model(x, [])` returns
    the captured f (n), G (n·m), Σ (n·w) and root, for the capture check.
    """

    derivation: TowerDerivation
    rows: Program
    rows_lie: Program
    model: Program
    states: tuple[se.Symbol, ...]
    model_entries: tuple[se.Basic, ...]
    _rows_noise: Program | None = None

    @property
    def rows_noise(self) -> Program | None:
        """The rows and q(ψ_{r−1}), generated on first use (a program of its own, so that the rows' programs
        stay what they are without a margin); None for a Lyapunov tower."""
        der = self.derivation
        if der.noise is None:
            return None
        if self._rows_noise is None:
            self._rows_noise = generate(
                "tower_rows_noise", [*der.levels, der.a, *der.b, der.noise], self.states, der.params
            )
        return self._rows_noise


#: configuration key → artefact, shared by every tower of that configuration in this process.
_CACHE: dict[tuple, _Artefact] = {}


def clear_cache() -> None:
    """Forget every derived artefact (`hdsc_torch.engines.clear_cache`; the benchmarks time the set-up)."""
    _CACHE.clear()


class FastEngine:
    """Symbolically derived, generated-code evaluation of a barrier, Lyapunov or HOCBF tower (module
    docstring).

    The set-up (capture, derivation, code generation) runs on the first `evaluate`, on the device and
    dtype of that call's state, and again only if the system's attributes or the root module's tensors
    change; every other call runs the generated code.
    """

    def __init__(self, tower: TowerSpec):
        self.tower = tower
        self._artefact: _Artefact | None = None
        self._fallback_reason: str | None = None
        self._warned = False
        self._reference: ReferenceEngine | None = None
        self._token: tuple | None = None
        self._setup_seconds: dict[str, float] = {}  # capture / derive / codegen / check, for the benchmarks

    def evaluate(self, x: torch.Tensor, with_lie: bool, with_noise: bool = False) -> TowerEvaluation:
        """Levels (B, L), top row a (B,), b (B, m); with `with_lie` also L_Gφ_p (B, P, m), ‖∇φ_p‖ (B, P);
        with `with_noise` (barrier and HOCBF towers) also q = ‖∇ψ_{r−1}ᵀΣ‖² (B,)."""
        token = _state_token(self.tower)
        if token != self._token:  # first call, or what the capture baked in has changed
            if functorch_active():  # the set-up checks need real tensors: this call goes to the reference
                return self._reference_engine().evaluate(x, with_lie, with_noise)
            self._setup(x, token)
        if self._fallback_reason is not None:
            return self._reference_engine().evaluate(x, with_lie, with_noise)
        assert self._artefact is not None
        art = self._artefact
        if with_noise and not with_lie:
            return self._with_noise(art.rows_noise, x, traced=False)
        out = (art.rows_lie if with_lie else art.rows)(x, self._parameters())
        B, m = x.shape[0], self.tower.system.control_dim
        L, P = len(art.derivation.levels), len(art.derivation.grad_norm)
        levels = torch.stack(out[:L], dim=1) if L else x.new_zeros(B, 0)
        ev = TowerEvaluation(x=x, levels=levels, a=out[L], b=torch.stack(out[L + 1 : L + 1 + m], dim=1))
        if with_lie:
            rest = out[L + 1 + m :]
            ev.lie_G = torch.stack(rest[: P * m], dim=1).reshape(B, P, m)
            ev.grad_norm = torch.stack(rest[P * m :], dim=1)
        if with_noise:  # with the relative-degree terms too: a first call, once per tower
            ev.noise = self._with_noise(art.rows_noise, x, traced=False).noise
        return ev

    def _with_noise(self, program: Program | None, x: torch.Tensor, traced: bool) -> TowerEvaluation:
        """The rows and q(ψ_{r−1}) from the `rows_noise` program (plain ops when `traced`)."""
        assert self._artefact is not None
        if program is None:
            raise ValueError(f"a {self.tower.kind} tower has no noise intensity of a top barrier level")
        out = (program.forward if traced else program)(x, self._parameters())
        m, L = self.tower.system.control_dim, len(self._artefact.derivation.levels)
        levels = torch.stack(out[:L], dim=1) if L else x.new_zeros(x.shape[0], 0)
        return TowerEvaluation(
            x=x, levels=levels, a=out[L], b=torch.stack(out[L + 1 : L + 1 + m], dim=1), noise=out[L + 1 + m]
        )

    def traceable(self, x: torch.Tensor, with_noise: bool = False) -> bool:
        """Set up at `x` if needed, and say whether `evaluate_traced` can run: the tower is derived (no
        fallback). With `with_noise`, the `rows_noise` program is generated here too: its code generation
        (symengine) cannot run inside a traced period. Host-side; call it before tracing or compiling a
        closed-loop period."""
        token = _state_token(self.tower)
        if token != self._token:
            self._setup(x, token)
        if self._fallback_reason is not None:
            return False
        if with_noise:
            assert self._artefact is not None
            self._artefact.rows_noise  # noqa: B018 (generated on first use)
        return True

    def evaluate_traced(self, x: torch.Tensor, with_noise: bool = False) -> TowerEvaluation:
        """Levels and the top row by the generated code's plain torch ops, with no set-up check and no
        custom autograd function: what `torch.compile` traces (its AOT autograd derives the backward and
        fuses it). The caller has checked `traceable` for this configuration."""
        assert self._artefact is not None and self._fallback_reason is None
        art = self._artefact
        if with_noise:
            return self._with_noise(art.rows_noise, x, traced=True)
        out = art.rows.forward(x, self._parameters())
        m = self.tower.system.control_dim
        L = len(art.derivation.levels)
        levels = torch.stack(out[:L], dim=1) if L else x.new_zeros(x.shape[0], 0)
        return TowerEvaluation(x=x, levels=levels, a=out[L], b=torch.stack(out[L + 1 : L + 1 + m], dim=1))

    def _reference_engine(self) -> ReferenceEngine:
        if self._reference is None:
            self._reference = ReferenceEngine(self.tower)
        return self._reference

    # -- set-up -----------------------------------------------------------------------------------
    def _setup(self, x: torch.Tensor, token: tuple) -> None:
        # The user's functions are checked on the real states first, so that a wrong shape or dtype is the
        # user's ValueError (naming the function), not a fallback.
        with torch.no_grad():
            self.tower.system.dynamics(x)
            self.tower.root(x)
        self._token = token
        self._artefact, self._fallback_reason = None, None
        try:
            self._artefact = self._build(x)
        except UnsupportedError as err:
            self._fall_back(str(err))
        except Exception as err:  # anything unexpected: the reference engine still gives exact rows
            self._fall_back(f"unexpected {type(err).__name__} in the fast path: {err}")

    def _fall_back(self, reason: str) -> None:
        self._fallback_reason = reason
        if not self._warned:
            self._warned = True
            tower = self.tower
            warnings.warn(
                f"fast engine: falling back to the reference engine for this {tower.kind} tower "
                f"(r={tower.relative_degree}, {type(tower.system).__name__}): {reason}",
                FastEngineFallbackWarning,
                stacklevel=5,
            )

    def _build(self, x: torch.Tensor) -> _Artefact:
        tower, system = self.tower, self.tower.system
        families = [_family(alpha, i) for i, (_, alpha) in enumerate(tower.steps())]
        if isinstance(tower.function, nn.Module):
            trainable = [name for name, p in tower.function.named_parameters() if p.requires_grad]
            if trainable:
                raise UnsupportedError(
                    "the root function is an nn.Module with trainable parameters "
                    f"({', '.join(trainable[:4])}); they would be baked in as constants and lose their "
                    "gradients"
                )
        decay = float(tower.decay)
        t0 = time.perf_counter()
        model = capture(
            system.dynamics,
            tower.root,
            system.state_dim,
            system.control_dim,
            system.noise_dim,
            tower.dtype,
            x.device,
        )
        t1 = time.perf_counter()
        key = (
            model.fingerprint,
            type(system).__module__,
            type(system).__qualname__,
            _config(system),
            tower.kind,
            tower.relative_degree,
            tuple(_family_key(fam) for fam in families),
            decay,
        )
        seconds = {"capture": t1 - t0, "derive": 0.0, "codegen": 0.0}
        art = _CACHE.get(key)
        if art is None:
            art = _derive_artefact(model, tower.kind, tower.relative_degree, families, decay, seconds)
            _CACHE[key] = art
        t2 = time.perf_counter()
        _check_capture(art, system, tower, x)
        seconds["check"] = time.perf_counter() - t2
        self._setup_seconds = seconds
        return art

    def _parameters(self) -> list[torch.Tensor]:
        """The inputs `p` of the generated code, in `parameter_symbols` order (0-d tensors)."""
        steps = self.tower.steps()
        params = [weight for weight, _ in steps if weight is not None]  # an HOCBF tower has none
        for _, alpha in steps:
            gains = alpha.gains()
            params += [gains[name] for name in alpha.gain_names]
        if self.tower.kind == "lyapunov":
            params.append(self.tower.d)
        return params


def _derive_artefact(
    model: CapturedModel,
    kind: str,
    r: int,
    families: list[StepFamily],
    decay: float,
    seconds: dict[str, float],
) -> _Artefact:
    t0 = time.perf_counter()
    der = derive(model, kind, r, families, decay)
    t1 = time.perf_counter()
    rows_out = [*der.levels, der.a, *der.b]
    lie_out = [e for row in der.lie_G for e in row] + list(der.grad_norm)
    views = {"tower_rows": range(len(rows_out)), "tower_rows_lie": range(len(rows_out) + len(lie_out))}
    programs = generate_views(views, rows_out + lie_out, model.x, der.params)
    rows, rows_lie = programs["tower_rows"], programs["tower_rows_lie"]
    entries = [*model.f] + [e for row in model.G for e in row] + [e for row in model.Sigma for e in row]
    model_fn = generate("captured_model", [*entries, model.root], model.x, [])
    seconds.update(derive=t1 - t0, codegen=time.perf_counter() - t1)
    return _Artefact(
        derivation=der,
        rows=rows,
        rows_lie=rows_lie,
        model=model_fn,
        states=model.x,
        model_entries=(*entries, model.root),
    )


def _family(alpha: Any, i: int) -> StepFamily:
    """The class-K module of step i as a formula; only modules that *are* their formula qualify."""
    if not isinstance(alpha, ClassK):
        raise UnsupportedError(f"step {i}: {type(alpha).__name__} is not a ClassK module")
    if type(alpha).forward is not ClassK.forward:
        raise UnsupportedError(f"step {i}: {type(alpha).__name__} overrides forward(), not only formula()")
    expected = {f"log_{name}" for name in alpha.gain_names}
    names = {name for name, _ in alpha.named_parameters()}
    if names != expected:
        raise UnsupportedError(
            f"step {i}: {type(alpha).__name__} has parameters {sorted(names)}, "
            f"expected exactly {sorted(expected)}"
        )
    return StepFamily(gain_names=tuple(alpha.gain_names), formula=type(alpha).formula)


def _family_key(fam: StepFamily) -> tuple:
    """A class-K family by what it computes: its gain names and its formula written out symbolically."""
    _, gains, _ = parameter_symbols([fam], "barrier")
    return fam.gain_names, str(class_k_formula(fam, se.Symbol("s"), gains[0]))


def _config(system: Any) -> str | None:
    try:
        return repr(system.config())
    except Exception:  # a user system whose constructor arguments are not stored: the graph still decides
        return None


def _state_token(tower: TowerSpec) -> tuple:
    """A cheap snapshot of what the captured graph baked in: the system's attributes and the root module's
    tensors (identity and in-place version). A change triggers a fresh set-up."""
    items: list[Any] = [("system", id(tower.system))]
    items += [(k, _token(v)) for k, v in sorted(vars(tower.system).items())]
    if isinstance(tower.function, nn.Module):
        items.append(("root", _token(tower.function)))
    return tuple(items)


def _token(v: Any) -> Any:
    if isinstance(v, torch.Tensor):
        return ("tensor", id(v), v._version, v.requires_grad)
    if isinstance(v, nn.Module):
        tensors = [*v.named_parameters(), *v.named_buffers()]
        return ("module", id(v), tuple((name, _token(t)) for name, t in tensors))
    if isinstance(v, float):
        return ("float", v.hex())
    if v is None or isinstance(v, bool | int | str):
        return v
    if isinstance(v, tuple | list):
        return (type(v).__name__, tuple(_token(e) for e in v))
    return ("object", id(v))


def _check_capture(art: _Artefact, system: Any, tower: TowerSpec, x: torch.Tensor) -> None:
    """Compare the captured f, G, Σ and root with the user's functions at real states (≥ 2 distinct rows, so
    that samples interacting show up), and check that they are tracked by autograd where they depend on x.

    A capture error is gross (a wrong op, another sample's value), so the tolerance only has to absorb the
    round-off of evaluating the same expression in another order: 1e−9 relative in float64, 1e−4 in float32.
    """
    rtol = 1e-9 if x.dtype == torch.float64 else 1e-4
    with torch.inference_mode(False), torch.enable_grad():  # the check needs autograd, whatever the caller's
        xs = x[:8].clone().detach()
        if xs.shape[0] < 2:
            xs = torch.cat([xs, xs * 1.01 + 0.01])
        xg = xs.clone().requires_grad_(True)
        f, G, Sigma = system.dynamics(xg)
        root = tower.root(xg)
    B = xs.shape[0]
    theirs = {"f": f, "G": G, "Σ": Sigma, "root": root}
    with torch.no_grad():
        ours_flat = art.model.forward(xs, [])
    state, entries = set(art.states), art.model_entries
    start = 0
    for name, value in theirs.items():
        value = value.reshape(B, -1)
        width = value.shape[1]
        ours = torch.stack(ours_flat[start : start + width], dim=1)
        depends = any(bool(e.free_symbols & state) for e in entries[start : start + width])
        start += width
        ref = value.detach()
        scale = float(ref.abs().nan_to_num(0.0).max()) if ref.numel() else 0.0
        if not torch.allclose(ours, ref, rtol=rtol, atol=1e-3 * rtol * (1.0 + scale), equal_nan=True):
            dev = float((ours - ref).abs().nan_to_num(float("inf")).max())
            raise UnsupportedError(
                f"the captured {name} disagrees with the user's code at real states (max deviation "
                f"{dev:.3g}); samples may interact, or an op was traced differently than it runs"
            )
        if depends and not value.requires_grad:
            raise UnsupportedError(f"{name} depends on x but is computed without autograd (no_grad, detach)")
