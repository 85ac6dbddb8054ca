"""Barrier, HOCBF and Lyapunov towers (`docs/theory.md` §3–4): from h or V₀ to one affine QP row.

**Barrier tower**, relative degree r_b ≥ 1, gains γ_0 … γ_{r_b−1} > 0 and class-K α_0 … α_{r_b−1}:

    ψ_0 = h,
    ψ_{i+1}(x) = α_i(ψ_i(x)) − 𝓛_0(γ_i/ψ_i)(x),                         i = 0 … r_b − 2,
    ψ_{r_b}(x, u) = α_{r_b−1}(ψ_{r_b−1}) − 𝓛_u(γ_{r_b−1}/ψ_{r_b−1}) = a(x) + b(x)ᵀu ≥ 0.

The state must lie in ∩C_i, i.e. ψ_i(x) > 0 for i < r_b. r_b = 1 is Clark's stochastic reciprocal CBF.

**HOCBF tower** (the deterministic baseline of Xiao & Belta, zeroing form; `docs/theory.md` §3), relative
degree r ≥ 1, class-K α_0 … α_{r−1}, no weights:

    ψ_0 = h,   ψ_{i+1}(x) = L_f ψ_i + α_i(ψ_i),   ψ_r(x, u) = L_f ψ_{r−1} + L_G ψ_{r−1} u + α_{r−1}(ψ_{r−1}).

It ignores Σ entirely (drift only, no Itô term) and certifies nothing under noise: a baseline to compare
the stochastic tower with. Its hard row enters a `SafetyLayer` exactly like a barrier tower's.

**Lyapunov tower**, relative degree r_l ≥ 1, margin d, weights υ_1 … υ_{r_l−1} > 0, class-K β_1 … β_{r_l−1},
optional decay c ≥ 0:

    χ_1 = d − 𝓛_0 V_0 − c V_0                   (r_l ≥ 2;  for r_l = 1: χ_1(x, u) = d − 𝓛_u V_0 − c V_0),
    χ_{i+1} = β_i(χ_i) − 𝓛_0(υ_i/χ_i),            i = 1 … r_l − 2,
    χ_{r_l}(x, u) = β_{r_l−1}(χ_{r_l−1}) − 𝓛_u(υ_{r_l−1}/χ_{r_l−1}) = c(x) + e(x)ᵀu,

the row that the QP relaxes with a slack. The state must satisfy χ_i(x) > 0 for i < r_l.

Both towers are `nn.Module`s whose learnable parameters (log γ_i or log υ_i, the class-K gains, d) receive
gradients from the rows; the rows are differentiable with respect to x as well. They compute in float64 by
default (the reciprocal chain makes |b| tiny next to |a|; float32 loses the row).

How the rows are computed is an *engine*, chosen with `engine=`: `"fast"` (the default) captures f, G,
Σ and h once, derives the tower symbolically with the exact Itô chain rule and runs the emitted elementwise
torch code (`hdsc_torch.engines.fast`), falling back to the reference with a warning where it cannot;
`"reference"` is plain nested autograd (`hdsc_torch.engines.reference`), exact and exponential in
the relative degree — the oracle the fast engine is tested against.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from hdsc_torch._config import check_keys, check_option
from hdsc_torch.classk import ClassK, as_class_k
from hdsc_torch.engines import EngineName, TowerEvaluation, TowerKind, make_engine
from hdsc_torch.systems.base import ControlAffineSDE

#: ∇ψ_i·G counts as zero where ‖∇ψ_i·G‖ ≤ this × ‖∇ψ_i‖ ‖G‖ (plus an absolute floor). Structural zeros
#: come out exactly 0 (or at rounding level); genuine authority can be tiny: 7e−11 relative on the pendulum
#: Lyapunov tower with d = 1000 at rest (`docs/theory.md`, engines), so the threshold sits far below that.
RELATIVE_DEGREE_TOL = 1e-12

Scalar = float | int | torch.Tensor


class _Tower(nn.Module):
    """What the towers share: the system, the root function, the chain of steps, an engine.

    Satisfies `hdsc_torch.engines.TowerSpec`, the contract the engines are written against.
    """

    kind: TowerKind
    d: torch.Tensor | None
    decay: float

    def __init__(
        self,
        system: ControlAffineSDE,
        function: Callable[[torch.Tensor], torch.Tensor],
        relative_degree: int,
        weights: Sequence[Scalar] | Scalar,
        class_k: Sequence[ClassK | Scalar] | ClassK | Scalar,
        n_steps: int,
        names: tuple[str, str | None, str],
        engine: EngineName,
        dtype: torch.dtype,
    ):
        super().__init__()
        if not isinstance(system, ControlAffineSDE):
            raise ValueError(f"system must be a ControlAffineSDE, got {type(system).__name__}")
        if not callable(function):
            raise ValueError(f"{names[0]} must be a callable (B, n) → (B,), got {type(function).__name__}")
        if isinstance(relative_degree, bool) or not isinstance(relative_degree, int) or relative_degree < 1:
            raise ValueError(f"relative_degree must be an int >= 1, got {relative_degree!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
        root_name, weight_name, classk_name = names
        self.system = system
        self.relative_degree = relative_degree
        self.dtype = dtype
        #: h or V_0 as given; an nn.Module is registered, so that its parameters are part of the tower
        self.function = function
        self._root_name = root_name
        if weight_name is not None:  # an HOCBF tower has no weights
            w = _positive_vector(weights, n_steps, weight_name, dtype)
            self.log_weights = nn.Parameter(w.log())
        self.class_k = nn.ModuleList(_class_k_list(class_k, n_steps, classk_name, dtype))
        self._weight_name = weight_name
        self.engine_name = engine
        self._engine = make_engine(engine, self)
        self._relative_degree_checked = False

    # -- the TowerSpec interface the engines read -----------------------------------------------------
    def root(self, x: torch.Tensor) -> torch.Tensor:
        """h(x) or V_0(x) (B,), shape- and dtype-checked."""
        value = self.function(x)
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != (x.shape[0],):
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(
                f"{self._root_name}(x) must return a tensor of shape ({x.shape[0]},), got {shape}"
            )
        if value.dtype != x.dtype:
            raise ValueError(
                f"{self._root_name}(x) must return dtype {x.dtype} (the dtype of x), got {value.dtype}"
            )
        return value

    def weights(self) -> torch.Tensor:
        """The positive reciprocal weights (γ_i or υ_i), shape (n_steps,)."""
        return self.log_weights.exp()

    def steps(self) -> list[tuple[torch.Tensor, ClassK]]:
        """`[(weight_i, class-K_i)]` of the reciprocal steps, bottom to top."""
        return list(zip(self.weights().unbind(0), self.class_k, strict=True))

    # -- public API -------------------------------------------------------------------------------
    def evaluate(self, x: torch.Tensor, *, validate: bool = True) -> TowerEvaluation:
        """Levels and the top row at `x` (B, n) (see `levels`, `constraint`).

        `x` is checked (shape, dtype, finite). With `validate=False` a state outside the domain (some level
        ≤ 0) is not an error: its row is then meaningless and the caller masks it with
        `(levels > 0).all(1)`.
        """
        self.system.check_state(x)
        return self._evaluate(x, validate)

    def evaluate_checked(self, x: torch.Tensor) -> TowerEvaluation:
        """`evaluate` for states the caller has already checked (finite, (B, n), floating): no host
        synchronisation and no domain check, so a closed-loop step validates its state once for all towers.
        Only the first call of a tower checks the declared relative degree."""
        return self._evaluate(x, validate=False)

    def traceable(self, x: torch.Tensor) -> bool:
        """Whether `evaluate_traced` can run for this tower: the fast engine has derived it (set up at the
        checked states `x` if needed, the relative degree checked). Host-side, before a compiled period."""
        if not hasattr(self._engine, "traceable"):
            return False
        if not self._relative_degree_checked:
            self._evaluate(x.to(self.dtype), validate=False)
        return bool(self._engine.traceable(x.to(self.dtype)))

    def evaluate_traced(self, x: torch.Tensor) -> TowerEvaluation:
        """`evaluate_checked` as plain torch ops with no host synchronisation and no Python branch on data,
        for a period compiled with `torch.compile` (`hdsc_torch.sim`); `traceable` must hold."""
        return self._engine.evaluate_traced(x.to(self.dtype))

    def _evaluate(self, x: torch.Tensor, validate: bool) -> TowerEvaluation:
        x = x.to(self.dtype)
        check_lie = not self._relative_degree_checked
        ev = self._engine.evaluate(x, with_lie=check_lie)
        if validate:  # a state outside the domain is named before anything else is judged there
            self._check_levels(ev.levels)
        if check_lie:
            self._check_relative_degree(ev)
            self._relative_degree_checked = True
        return ev

    def levels(self, x: torch.Tensor) -> torch.Tensor:
        """The tower's levels below the top row at `x` (B, n), one column per level."""
        return self.evaluate(x).levels

    def constraint(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The top row `(a, b)`: a (B,), b (B, m), meaning a + bᵀu ≥ 0."""
        ev = self.evaluate(x)
        return ev.a, ev.b

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as `constraint`."""
        return self.constraint(x)

    def check_relative_degree(self, x: torch.Tensor) -> None:
        """Raise ValueError if the declared relative degree contradicts the system at the states `x`."""
        self.system.check_state(x)
        self._check_relative_degree(self._engine.evaluate(x.to(self.dtype), with_lie=True))
        self._relative_degree_checked = True

    # -- persistence ------------------------------------------------------------------------------
    def config(self) -> dict:
        """Plain data that, with the system, rebuilds this tower (see `build_tower`)."""
        if not hasattr(self.function, "config"):
            raise ValueError(
                f"{self._root_name} is a {type(self.function).__name__}, which cannot be saved as data: "
                "use a hdsc_torch.functions.StateFunction (e.g. Ball, QuadraticLyapunov) or subclass it"
            )
        config = {
            "kind": self.kind,
            "function": self.function.config(),
            "relative_degree": self.relative_degree,
        }
        if self._weight_name is not None:  # an HOCBF tower has no weights
            config[self._weight_name] = self.weights().detach().tolist()
        config.update(
            class_k=[k.config() for k in self.class_k],
            engine=self.engine_name,
            dtype=str(self.dtype).removeprefix("torch."),
        )
        if self.d is not None:
            config.update(d=float(self.d.detach()), decay=self.decay)
        return config

    # -- validation -------------------------------------------------------------------------------
    def _level_name(self, i: int) -> str:
        raise NotImplementedError

    def _check_levels(self, levels: torch.Tensor) -> None:
        bad = ~(levels > 0)
        if bool(bad.any()):
            sample, level = (int(v) for v in torch.nonzero(bad)[0])
            count = int(bad.any(dim=1).sum())
            raise ValueError(
                f"x must lie in the tower's domain, got {self._level_name(level)}(x) = "
                f"{float(levels[sample, level].detach()):.6g}, not > 0, at sample {sample} "
                f"({count} of {levels.shape[0]} samples are outside)"
            )

    def _check_relative_degree(self, ev: TowerEvaluation) -> None:
        assert ev.lie_G is not None and ev.grad_norm is not None
        G = self.system.G(ev.x)
        g_norm = torch.linalg.matrix_norm(G.detach()).unsqueeze(1)  # (B, 1)
        lie = torch.linalg.vector_norm(ev.lie_G.detach(), dim=2)  # (B, P)
        scale = ev.grad_norm.detach() * g_norm
        zero = lie <= RELATIVE_DEGREE_TOL * scale + 1e-300
        names = self._lie_names()
        r = self.relative_degree
        for i, name in enumerate(names[:-1]):
            if not bool(zero[:, i].all()):
                s = int(torch.nonzero(~zero[:, i])[0])
                raise ValueError(
                    f"relative_degree={r} contradicts the system: ∇{name}·G must vanish below the top, "
                    f"got |∇{name}·G| = {float(lie[s, i]):.3g} at sample {s} (the relative degree is {i + 1} "
                    "or the function is wrong)"
                )
        # b ≡ 0 only where L_G vanishes exactly: genuine authority can be 1e−17 of ‖∇ψ‖‖G‖ (a chain at r = 5
        # with small γ), far below any rounding threshold, and is not a wrong relative degree.
        if bool((lie[:, -1] == 0).all()):
            raise ValueError(
                f"relative_degree={r} contradicts the system: the top row must depend on u, got b ≡ 0 "
                f"(∇{names[-1]}·G = 0 at all {ev.b.shape[0]} states); the relative degree is higher than "
                f"{r}, or the states have no control authority"
            )

    def _lie_names(self) -> list[str]:
        raise NotImplementedError


class BarrierTower(_Tower):
    """Stochastic reciprocal barrier tower of relative degree r_b (`docs/theory.md` §3); its top row is hard.

    Args:
        system: the control-affine SDE.
        h: callable (B, n) → (B,), the safe set {h > 0}; an `nn.Module` h contributes its parameters.
        relative_degree: r_b ≥ 1.
        gamma: r_b positive weights γ_0 … γ_{r_b−1} (a single float is repeated).
        alpha: r_b class-K modules α_0 … α_{r_b−1}, or floats k meaning `Linear(k)` (one is repeated).
        engine: `"fast"` (default: the tower derived symbolically once and emitted as torch code,
            `hdsc_torch.engines.fast`) or `"reference"` (nested autograd, the test oracle).
        dtype: computation dtype, float64 by default.
    """

    kind = "barrier"
    d = None  # no margin, no decay: the TowerSpec fields of a Lyapunov tower
    decay = 0.0

    def __init__(
        self,
        system: ControlAffineSDE,
        h: Callable[[torch.Tensor], torch.Tensor],
        relative_degree: int,
        gamma: Sequence[Scalar] | Scalar = 1.0,
        alpha: Sequence[ClassK | Scalar] | ClassK | Scalar = 1.0,
        *,
        engine: EngineName = "fast",
        dtype: torch.dtype = torch.float64,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 0
        super().__init__(
            system, h, relative_degree, gamma, alpha, max(r, 1), ("h", "gamma", "alpha"), engine, dtype
        )

    @property
    def gamma(self) -> torch.Tensor:
        """γ_0 … γ_{r_b−1} (r_b,)."""
        return self.weights()

    def _level_name(self, i: int) -> str:
        return f"psi_{i}"

    def _lie_names(self) -> list[str]:
        return [f"psi_{i}" for i in range(self.relative_degree)]


class HOCBFTower(_Tower):
    """Deterministic high-order CBF of relative degree r (Xiao & Belta's zeroing HOCBF), a baseline for the
    stochastic `BarrierTower` (`docs/theory.md` §3, the HOCBF baseline); its top row is hard.

        ψ_0 = h,   ψ_{i+1}(x) = L_f ψ_i + α_i(ψ_i)   (i < r − 1),
        ψ_r(x, u) = L_f ψ_{r−1} + L_G ψ_{r−1} u + α_{r−1}(ψ_{r−1}) = a(x) + b(x)ᵀu ≥ 0,

    with L_f ψ = ∇ψ·f and L_G ψ = ∇ψᵀG (B, m). Σ is ignored entirely (no Itô term): the rows are those of
    the noiseless system at any noise level, and under noise they certify nothing. There are no weights γ_i:
    the class-K gains are the only parameters.

    Its domain is ∩C_i = {ψ_i ≥ 0, i < r} (a zeroing CBF: nothing is reciprocal, ψ_i = 0 is a valid
    state); like the other towers, `evaluate` and the `SafetyLayer` use the open set {ψ_i > 0}, which
    differs only on the boundary. In a `SafetyLayer` it is one more hard row, with the same domain mask and
    recovery: b = L_G ψ_{r−1} is ∇_u of the rate of ψ_{r−1}, as for the stochastic tower.

    Args:
        system: the control-affine SDE (its Σ is not used).
        h: callable (B, n) → (B,), the safe set {h ≥ 0}; an `nn.Module` h contributes its parameters.
        relative_degree: r ≥ 1 (r = 1 is the ordinary CBF condition L_f h + L_G h u + α_0(h) ≥ 0).
        alpha: r class-K modules α_0 … α_{r−1}, or floats k meaning `Linear(k)` (one is repeated).
        engine: `"fast"` (default: derived symbolically with Σ = 0) or `"reference"` (autograd).
        dtype: computation dtype, float64 by default.
    """

    kind = "hocbf"
    d = None
    decay = 0.0

    def __init__(
        self,
        system: ControlAffineSDE,
        h: Callable[[torch.Tensor], torch.Tensor],
        relative_degree: int,
        alpha: Sequence[ClassK | Scalar] | ClassK | Scalar = 1.0,
        *,
        engine: EngineName = "fast",
        dtype: torch.dtype = torch.float64,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 0
        super().__init__(
            system, h, relative_degree, None, alpha, max(r, 1), ("h", None, "alpha"), engine, dtype
        )

    def weights(self) -> torch.Tensor:
        """No weights: an empty tensor (0,)."""
        return next(self.class_k.parameters()).new_zeros(0)

    def steps(self) -> list[tuple[None, ClassK]]:
        """`[(None, α_i)]`, bottom to top: the HOCBF steps have no weights."""
        return [(None, alpha) for alpha in self.class_k]

    def _level_name(self, i: int) -> str:
        return f"psi_{i}"

    def _lie_names(self) -> list[str]:
        return [f"psi_{i}" for i in range(self.relative_degree)]


class LyapunovTower(_Tower):
    """Stochastic Lyapunov tower of relative degree r_l (`docs/theory.md` §4); its top row is relaxed.

    Args:
        system: the control-affine SDE.
        V: callable (B, n) → (B,), the Lyapunov candidate V_0 ≥ 0.
        relative_degree: r_l ≥ 1.
        upsilon: r_l − 1 positive weights υ_1 … υ_{r_l−1} (a single float is repeated; unused for r_l = 1).
        beta: r_l − 1 class-K modules β_1 … β_{r_l−1} or floats (a single one is repeated).
        d: the margin of χ_1 = d − 𝓛_0 V_0 − c V_0 (learnable).
        decay: c ≥ 0, a fixed requested decay rate (default 0, the paper's form).
        engine, dtype: as for `BarrierTower`.
    """

    kind = "lyapunov"

    def __init__(
        self,
        system: ControlAffineSDE,
        V: Callable[[torch.Tensor], torch.Tensor],
        relative_degree: int,
        upsilon: Sequence[Scalar] | Scalar = 1.0,
        beta: Sequence[ClassK | Scalar] | ClassK | Scalar = 1.0,
        d: Scalar = 0.0,
        *,
        decay: float = 0.0,
        engine: EngineName = "fast",
        dtype: torch.dtype = torch.float64,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 1
        super().__init__(
            system, V, relative_degree, upsilon, beta, r - 1, ("V", "upsilon", "beta"), engine, dtype
        )
        d_value = float(d.detach()) if isinstance(d, torch.Tensor) else d
        if isinstance(d_value, bool) or not isinstance(d_value, float | int) or not math.isfinite(d_value):
            raise ValueError(f"d must be a finite float, got {d!r}")
        if not (isinstance(decay, float | int) and math.isfinite(decay) and decay >= 0):
            raise ValueError(f"decay must be a finite float >= 0, got {decay!r}")
        self.d = nn.Parameter(torch.tensor(float(d_value), dtype=dtype))
        self.decay = float(decay)

    @property
    def upsilon(self) -> torch.Tensor:
        """υ_1 … υ_{r_l−1} (r_l − 1,)."""
        return self.weights()

    def _level_name(self, i: int) -> str:
        return f"chi_{i + 1}"

    def _lie_names(self) -> list[str]:
        return ["V_0"] + [f"chi_{i}" for i in range(1, self.relative_degree)]


def _positive_vector(
    values: Sequence[Scalar] | Scalar, n: int, name: str, dtype: torch.dtype
) -> torch.Tensor:
    if isinstance(values, torch.Tensor) and values.ndim == 0:
        values = float(values.detach())
    if isinstance(values, float | int) and not isinstance(values, bool):
        values = [values] * n
    if isinstance(values, torch.Tensor):
        values = values.detach().flatten().tolist()
    try:
        values = [float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} positive floats, got {values!r}") from None
    if len(values) != n:
        raise ValueError(f"{name} must have {n} entries (one per level), got {len(values)}")
    for i, v in enumerate(values):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}[{i}] must be a finite float > 0, got {v}")
    return torch.tensor(values, dtype=dtype)


def _class_k_list(values: Sequence[ClassK | Scalar] | ClassK | Scalar, n: int, name: str, dtype: torch.dtype):
    if isinstance(values, ClassK):
        import copy

        values = [values] + [copy.deepcopy(values) for _ in range(n - 1)]
    elif isinstance(values, float | int | torch.Tensor) and not isinstance(values, bool):
        values = [values] * n
    values = list(values)
    if len(values) != n:
        raise ValueError(f"{name} must have {n} entries (one per level), got {len(values)}")
    return [as_class_k(v, f"{name}[{i}]", dtype) for i, v in enumerate(values)]


def build_tower(config: dict, system: ControlAffineSDE) -> BarrierTower | HOCBFTower | LyapunovTower:
    """Rebuild a tower from `BarrierTower.config` / `HOCBFTower.config` / `LyapunovTower.config` (data only).

    Also the form written by hand in YAML configs: `engine` and `dtype` may be left out, and the
    class-K functions may be given as `alpha`/`beta` (floats k for `Linear(k)` or `{class, kwargs}`).
    `kind` is `"barrier"` (the default), `"hocbf"` (keys as for a barrier, without `gamma`) or `"lyapunov"`.
    """
    from hdsc_torch.classk import build_class_k
    from hdsc_torch.functions import build_function

    kind = config.get("kind", "barrier")
    check_option("kind", kind, TowerKind)
    common_keys = {"kind", "function", "relative_degree", "class_k", "engine", "dtype"}
    own = {"barrier": {"gamma", "alpha"}, "hocbf": {"alpha"}, "lyapunov": {"upsilon", "beta", "d", "decay"}}
    known = common_keys | own[kind]
    check_keys(f"{kind} tower", config, known, required=("function", "relative_degree"))
    dtypes = {"float64": torch.float64, "float32": torch.float32}
    if config.get("dtype", "float64") not in dtypes:
        raise ValueError(f"dtype must be one of {sorted(dtypes)}, got {config['dtype']!r}")
    dtype = dtypes[config.get("dtype", "float64")]
    class_k = config.get("class_k", config.get("beta" if kind == "lyapunov" else "alpha", 1.0))
    if isinstance(class_k, list):
        class_k = [build_class_k(c, dtype) if isinstance(c, dict) else c for c in class_k]
    elif isinstance(class_k, dict):
        class_k = build_class_k(class_k, dtype)
    function = build_function(config["function"])
    common = {"dtype": dtype}
    if "engine" in config:
        common["engine"] = config["engine"]
    r = config["relative_degree"]
    if kind == "barrier":
        return BarrierTower(system, function, r, config.get("gamma", 1.0), class_k, **common)
    if kind == "hocbf":
        return HOCBFTower(system, function, r, class_k, **common)
    upsilon = config.get("upsilon", 1.0)
    if r == 1:
        upsilon, class_k = 1.0, 1.0
    return LyapunovTower(
        system, function, r, upsilon, class_k, config.get("d", 0.0), decay=config.get("decay", 0.0), **common
    )
