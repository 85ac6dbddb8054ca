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

**Checks and their errors.** Every tower checks its declared relative degree *when it is constructed*
(`docs/theory.md` §3: ∇ψ_i·G ≡ 0 for i < r − 1 and ∇ψ_{r−1}·G ≢ 0; for a Lyapunov tower the functions are
V_0, χ_1 … χ_{r_l−1}), on probe states that need no data: `probe` if given, else `probe_states(system)`,
32 states x ~ N(0, I_n) drawn with a fixed seed. Relative degree is a property of the functions, not of a
state, so any states where they are finite will do; probe states where a function or its gradient is not
finite are skipped. If none is left, or the user's functions fail there (a wrong shape or dtype: the first
evaluation names it for the caller's states), the first evaluation checks instead. The first evaluation of
a tower also checks, at its own states, that no function below the top depends on u; once the probe has
confirmed the top row's authority, a state where b = 0 (h = 1 − x₀² at x₀ = 0 with r = 1) is no error.
Three error classes say which check failed, all subclasses of `ValueError`:

| error                 | raised when                                                | message starts |
|-----------------------|------------------------------------------------------------|----------------|
| `RelativeDegreeError` | the declared r contradicts the system (at construction)    | `relative degree:` |
| `DomainError`         | a state lies outside the tower's domain ∩C_i (`evaluate`)  | `domain:`      |
| `AdmissibilityError`  | no gains admit x0 (`hdsc_torch.admissibility`)             | `admissibility:` |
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

#: how many probe states `probe_states` draws by default, and its seed
PROBE_COUNT, PROBE_SEED = 32, 0


class RelativeDegreeError(ValueError):
    """A tower's declared relative degree contradicts its system (`docs/theory.md` §3).

    The message starts with `"relative degree:"`, names the tower (`kind`) and its function, the declared
    relative degree and what was found.

    Attributes:
        kind: `"barrier"`, `"hocbf"` or `"lyapunov"`.
        function: the tower's function as the message names it, e.g. `"h (Ball)"`, `"V (QuadraticLyapunov)"`.
        declared: the relative degree the tower was given.
        found: the relative degree the states show, where it is lower than declared (the lowest function
            with ∇φ·G ≢ 0 gives it); None where the top row has no control authority at any state (the
            relative degree is higher than declared, or the states have none).
        level: the function whose L_G contradicts the declaration, e.g. `"psi_1"` or `"V_0"`.
    """

    def __init__(
        self, message: str, *, kind: str, function: str, declared: int, found: int | None, level: str
    ):
        super().__init__(message)
        self.kind, self.function, self.declared = kind, function, declared
        self.found, self.level = found, level


class DomainError(ValueError):
    """A state lies outside a tower's domain ∩C_i = {every level below the top row > 0}
    (`docs/theory.md` §3–4). The message starts with `"domain:"` and names the tower, the level, its value
    and the sample.

    Attributes:
        kind: `"barrier"`, `"hocbf"` or `"lyapunov"`.
        level: the lowest failing level's name, e.g. `"psi_1"` or `"chi_1"`.
        value: that level's value at the first failing sample (≤ 0, or NaN).
        sample: the index of that sample in the batch.
        count: how many samples of the batch are outside the domain.
    """

    def __init__(self, message: str, *, kind: str, level: str, value: float, sample: int, count: int):
        super().__init__(message)
        self.kind, self.level, self.value, self.sample, self.count = kind, level, value, sample, count


def probe_states(
    system: ControlAffineSDE,
    count: int = PROBE_COUNT,
    *,
    seed: int = PROBE_SEED,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The states (count, n) at which a tower checks its relative degree when it is built: x ~ N(0, I_n),
    drawn from a generator seeded with `seed`, so the check is the same in every process."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(count, system.state_dim, generator=g, dtype=dtype).to(device)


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
        probe: torch.Tensor | Sequence[Sequence[float]] | None = None,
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
        if callable(getattr(function, "bind", None)):
            function.bind(system)  # a StateFunction that reads the dynamics (BacksteppingLyapunov)
        self._root_name = root_name
        if weight_name is not None:  # an HOCBF tower has no weights
            w = _positive_vector(weights, n_steps, weight_name, dtype)
            self.log_weights = nn.Parameter(w.log())
        self.class_k = nn.ModuleList(_class_k_list(class_k, n_steps, classk_name, dtype))
        self._weight_name = weight_name
        self.engine_name = engine
        self._engine = make_engine(engine, self)
        #: the first evaluation checks ∇φ_i·G ≡ 0 below the top at its own states (once per tower)
        self._relative_degree_checked = False
        #: the probe states showed ∇ψ_{r−1}·G ≢ 0: the top row's authority is confirmed, and a state without
        #: any (e.g. h = 1 − x² at x = 0, r = 1) is then no relative-degree error
        self._authority_confirmed = False
        self._probe = None if probe is None else _probe_tensor(probe, system, dtype)

    def _check_at_construction(self) -> None:
        """Check the declared relative degree on the probe states (module docstring), the last step of every
        tower's constructor. Raises `RelativeDegreeError`.

        Any other error of the user's functions at the probe states (a wrong shape or dtype of f, G, Σ or
        h) is left to the first evaluation, which raises it for the caller's own states; so is the check
        where no probe state gives finite values.
        """
        first = next(iter(self.parameters()), None)
        device = torch.device("cpu") if first is None else first.device
        x = self._probe if self._probe is not None else probe_states(self.system, dtype=self.dtype)
        x = x.to(device)
        try:
            with torch.inference_mode(False), torch.enable_grad():  # the reference engine differentiates
                ev = self._engine.evaluate(x, with_lie=True)
        except Exception:  # the first evaluation raises it again, naming the caller's states
            return
        assert ev.lie_G is not None and ev.grad_norm is not None
        finite = (
            torch.isfinite(ev.lie_G.detach()).flatten(1).all(dim=1)
            & torch.isfinite(ev.grad_norm.detach()).all(dim=1)
            & torch.isfinite(ev.b.detach()).all(dim=1)
        )
        if not bool(finite.any()):  # nothing to judge here: the first evaluated states decide
            return
        keep = torch.nonzero(finite).flatten()
        subset = TowerEvaluation(
            x=ev.x[keep],
            levels=ev.levels[keep],
            a=ev.a[keep],
            b=ev.b[keep],
            lie_G=ev.lie_G[keep],
            grad_norm=ev.grad_norm[keep],
        )
        self._check_relative_degree(subset, where="probe state", index=keep)
        self._authority_confirmed = True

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

        Raises:
            DomainError: with `validate`, some state lies outside the tower's domain (the message names the
                level, its value and the sample).
        """
        self.system.check_state(x)
        return self._evaluate(x, validate)

    def evaluate_checked(self, x: torch.Tensor, *, with_noise: bool = False) -> TowerEvaluation:
        """`evaluate` for states the caller has already checked (finite, (B, n), floating): no host
        synchronisation and no domain check, so a closed-loop step validates its state once for all towers.
        The relative degree was checked at construction; the first call of a tower checks again at its own
        states that no function below the top depends on u. With `with_noise` (a barrier or HOCBF tower) the
        evaluation also carries q = ‖∇ψ_{r−1}ᵀΣ‖² (`TowerEvaluation.noise`, for `hdsc_torch.margin`)."""
        return self._evaluate(x, validate=False, with_noise=with_noise)

    def traceable(self, x: torch.Tensor, *, with_noise: bool = False) -> bool:
        """Whether `evaluate_traced` can run for this tower: the fast engine has derived it (set up at the
        checked states `x` if needed, the relative degree checked), with `with_noise` also its program of
        q = ‖∇ψ_{r−1}ᵀΣ‖² (a barrier or HOCBF tower under a noise margin). Host-side, before a compiled
        period."""
        if not hasattr(self._engine, "traceable"):
            return False
        if not self._relative_degree_checked:
            self._evaluate(x.to(self.dtype), validate=False)
        return bool(self._engine.traceable(x.to(self.dtype), with_noise=with_noise))

    def evaluate_traced(self, x: torch.Tensor, *, with_noise: bool = False) -> TowerEvaluation:
        """`evaluate_checked` as plain torch ops with no host synchronisation and no Python branch on data,
        for a period compiled with `torch.compile` (`hdsc_torch.sim`); `traceable` must hold."""
        return self._engine.evaluate_traced(x.to(self.dtype), with_noise=with_noise)

    def _evaluate(self, x: torch.Tensor, validate: bool, with_noise: bool = False) -> TowerEvaluation:
        x = x.to(self.dtype)
        check_lie = not self._relative_degree_checked
        ev = self._engine.evaluate(x, with_lie=check_lie, with_noise=with_noise)
        if validate:  # a state outside the domain is named before anything else is judged there
            self._check_levels(ev.levels)
        if check_lie:
            self._check_relative_degree(ev, top=not self._authority_confirmed)
            self._relative_degree_checked = True
        return ev

    def levels(self, x: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
        """The tower's levels below the top row at `x` (B, n), one column per level (B, r).

        With `validate=False` a state outside the domain is not an error (its levels are what is judged,
        e.g. by `hdsc_torch.admissibility`), and neither the top row nor the relative degree is evaluated."""
        if validate:
            return self.evaluate(x).levels
        self.system.check_state(x)
        return self._engine.evaluate(x.to(self.dtype), with_lie=False).levels

    def constraint(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The top row `(a, b)`: a (B,), b (B, m), meaning a + bᵀu ≥ 0."""
        ev = self.evaluate(x)
        return ev.a, ev.b

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as `constraint`."""
        return self.constraint(x)

    def check_relative_degree(self, x: torch.Tensor) -> None:
        """Raise `RelativeDegreeError` if the declared relative degree contradicts the system at the states
        `x` (B, n) (the constructor has already checked it on its probe states)."""
        self.system.check_state(x)
        self._check_relative_degree(self._engine.evaluate(x.to(self.dtype), with_lie=True))
        self._relative_degree_checked = self._authority_confirmed = True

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
        if self._probe is not None:  # a probe the user chose: the rebuilt tower checks at the same states
            config["probe"] = self._probe.tolist()
        return config

    # -- validation -------------------------------------------------------------------------------
    def _level_name(self, i: int) -> str:
        raise NotImplementedError

    def _describe(self) -> str:
        """The tower and its function as the error messages name them, e.g. `"barrier tower of h (Ball)"`."""
        return f"{self.kind} tower of {self._function_label()}"

    def _function_label(self) -> str:
        fn = self.function
        name = getattr(fn, "__name__", None) if not isinstance(fn, nn.Module) else None
        label = type(fn).__name__ if name is None else name
        return f"{self._root_name} ({label})"

    def _check_levels(self, levels: torch.Tensor) -> None:
        """Raise `DomainError` unless every level (B, L) is > 0 (NaN fails)."""
        bad = ~(levels > 0)
        if bool(bad.any()):
            sample, level = (int(v) for v in torch.nonzero(bad)[0])
            count = int(bad.any(dim=1).sum())
            name, value = self._level_name(level), float(levels[sample, level].detach())
            raise DomainError(
                f"domain: {self._describe()}: x must lie in the tower's domain, got "
                f"{name}(x) = {value:.6g}, not > 0, at sample {sample} ({count} of {levels.shape[0]} samples "
                "are outside)",
                kind=self.kind,
                level=name,
                value=value,
                sample=sample,
                count=count,
            )

    def _check_relative_degree(
        self,
        ev: TowerEvaluation,
        where: str = "sample",
        index: torch.Tensor | None = None,
        top: bool = True,
    ) -> None:
        """Raise `RelativeDegreeError` unless ∇φ_i·G vanishes at every state of `ev` for the functions below
        the top and (with `top`) not at all of them for the top one (module docstring). `where` and `index`
        (the states' indices in the caller's batch) name the state in the message."""
        assert ev.lie_G is not None and ev.grad_norm is not None
        G = self.system.G(ev.x)
        g_norm = torch.linalg.matrix_norm(G.detach()).unsqueeze(1)  # (B, 1)
        lie = torch.linalg.vector_norm(ev.lie_G.detach(), dim=2)  # (B, P)
        scale = ev.grad_norm.detach() * g_norm
        zero = lie <= RELATIVE_DEGREE_TOL * scale + 1e-300
        names = self._lie_names()
        r = self.relative_degree
        head = f"relative degree: {self._describe()}:"
        for i, name in enumerate(names[:-1]):
            if not bool(zero[:, i].all()):
                s = int(torch.nonzero(~zero[:, i])[0])
                at = s if index is None else int(index[s])
                raise RelativeDegreeError(
                    f"{head} relative_degree={r} contradicts the system: ∇{name}·G must vanish below the "
                    f"top, got |∇{name}·G| = {float(lie[s, i]):.3g} at {where} {at}, so the relative degree "
                    f"found is {i + 1}, not {r} (or the function is wrong)",
                    kind=self.kind,
                    function=self._function_label(),
                    declared=r,
                    found=i + 1,
                    level=name,
                )
        # b ≡ 0 only where L_G vanishes exactly: genuine authority can be 1e−17 of ‖∇ψ‖‖G‖ (a chain at r = 5
        # with small γ), far below any rounding threshold, and is not a wrong relative degree.
        if top and bool((lie[:, -1] == 0).all()):
            raise RelativeDegreeError(
                f"{head} relative_degree={r} contradicts the system: the top row must depend on u, got b ≡ 0 "
                f"(∇{names[-1]}·G = 0 at all {ev.b.shape[0]} {where}s), so the relative degree found is "
                f"higher than {r}, or the states have no control authority",
                kind=self.kind,
                function=self._function_label(),
                declared=r,
                found=None,
                level=names[-1],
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
        probe: states (P, n) at which the constructor checks the relative degree (module docstring);
            default `probe_states(system)`.

    Raises:
        RelativeDegreeError: `relative_degree` contradicts the system at the probe states.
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
        probe: torch.Tensor | Sequence[Sequence[float]] | None = None,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 0
        super().__init__(
            system, h, relative_degree, gamma, alpha, max(r, 1), ("h", "gamma", "alpha"), engine, dtype, probe
        )
        self._check_at_construction()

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
        probe: states (P, n) for the relative-degree check at construction, as for `BarrierTower`.

    Raises:
        RelativeDegreeError: `relative_degree` contradicts the system at the probe states.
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
        probe: torch.Tensor | Sequence[Sequence[float]] | None = None,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 0
        super().__init__(
            system, h, relative_degree, None, alpha, max(r, 1), ("h", None, "alpha"), engine, dtype, probe
        )
        self._check_at_construction()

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
        engine, dtype, probe: as for `BarrierTower`.

    Raises:
        RelativeDegreeError: `relative_degree` contradicts the system at the probe states (V_0, χ_1 …
            χ_{r_l−2} must not depend on u; χ_{r_l−1}'s rate must).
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
        probe: torch.Tensor | Sequence[Sequence[float]] | None = None,
    ):
        r = relative_degree if isinstance(relative_degree, int) else 1
        super().__init__(
            system, V, relative_degree, upsilon, beta, r - 1, ("V", "upsilon", "beta"), engine, dtype, probe
        )
        d_value = float(d.detach()) if isinstance(d, torch.Tensor) else d
        if isinstance(d_value, bool) or not isinstance(d_value, float | int) or not math.isfinite(d_value):
            raise ValueError(f"d must be a finite float, got {d!r}")
        if not (isinstance(decay, float | int) and math.isfinite(decay) and decay >= 0):
            raise ValueError(f"decay must be a finite float >= 0, got {decay!r}")
        self.d = nn.Parameter(torch.tensor(float(d_value), dtype=dtype))
        self.decay = float(decay)
        self._check_at_construction()

    @property
    def upsilon(self) -> torch.Tensor:
        """υ_1 … υ_{r_l−1} (r_l − 1,)."""
        return self.weights()

    def _level_name(self, i: int) -> str:
        return f"chi_{i + 1}"

    def _lie_names(self) -> list[str]:
        return ["V_0"] + [f"chi_{i}" for i in range(1, self.relative_degree)]


def _probe_tensor(
    probe: torch.Tensor | Sequence[Sequence[float]], system: ControlAffineSDE, dtype: torch.dtype
) -> torch.Tensor:
    """`probe` as a checked (P, n) tensor of the tower's dtype (finite, P ≥ 1)."""
    try:
        x = torch.as_tensor(probe, dtype=dtype).detach()
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"probe must be states (P, {system.state_dim}): a tensor or nested lists") from None
    if x.ndim == 1:
        x = x[None]
    system.check_state(x, "probe")
    if x.shape[0] == 0:
        raise ValueError(f"probe must hold at least one state (P, {system.state_dim}), got none")
    return x.clone()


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
    `probe` (a list of states, optional) replaces the default probe states of the relative-degree check.

    Raises:
        RelativeDegreeError: the declared relative degree contradicts the system (checked here, at
            construction).
    """
    from hdsc_torch.classk import build_class_k
    from hdsc_torch.functions import build_function

    kind = config.get("kind", "barrier")
    check_option("kind", kind, TowerKind)
    common_keys = {"kind", "function", "relative_degree", "class_k", "engine", "dtype", "probe"}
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
    function.check_state_dim(system.state_dim)
    common: dict = {"dtype": dtype}
    if config.get("probe") is not None:
        common["probe"] = config["probe"]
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
