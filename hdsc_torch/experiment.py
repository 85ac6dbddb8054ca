"""A closed-loop experiment: the controller, the task, the episodes, and their measurement.

An `Experiment` is built from the `model:` section of a config (the same arguments as
`hdsc_torch.training.SafetyLearner`): the safety layer, where u_ref comes from (nothing, a fixed nominal
controller, or a policy network), the goal, the initial state, the horizon and the integrator.

**Episodes.** An episode id fixes, through a generator seeded by (seed, id), an initial state (x0 plus a
uniform perturbation of half-width `x0_spread`, used in training only) and the whole Brownian path of the
rollout. The same id gives the same episode on any rank and in any process; evaluation uses held-out ids
(`TEST_EPISODES` + i) from x0 exactly.

`Experiment.episode_rollout` rolls held-out episodes out (`hdsc_torch.sim.simulate`: no gradients, per-step
flags, the Brownian-bridge estimate) and `closed_loop_metrics` measures safety and task together;
`hdsc_torch.reporting.summary` prints them and `write_outputs` writes metrics.json (atomically), the layer
file, figures and TensorBoard events.
"""

from __future__ import annotations

import copy
import inspect
import math
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
from torch import nn

from hdsc_torch._config import (
    ConfigError,
    check_count,
    check_floats,
    check_keys,
    check_positive,
    load_config,
    set_dotted,
)
from hdsc_torch.controllers import Policy, build_controller
from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyLayer, SafetyResult
from hdsc_torch.metrics import ClosedLoopMetrics, closed_loop_metrics
from hdsc_torch.reporting import summary, write_outputs
from hdsc_torch.sim import Backprop, Controller, Rollout, simulate
from hdsc_torch.task import Goal
from hdsc_torch.towers import RelativeDegreeError

# `load_config`, `set_dotted` (config files, `hdsc_torch._config`), `summary`, `write_outputs` (reporting,
# `hdsc_torch.reporting`) and `Policy` (`hdsc_torch.controllers`) live beside what they belong with; they are
# importable from here too, where the evaluation of an experiment uses them.
__all__ = [
    "TEST_EPISODES",
    "TRAINING_KEYS",
    "VAL_EPISODES",
    "Experiment",
    "Policy",
    "load_config",
    "merge_rollouts",
    "periods",
    "set_dotted",
    "summary",
    "write_outputs",
]

#: the `model:` arguments of `hdsc_torch.training.SafetyLearner` that only training uses
TRAINING_KEYS = frozenset(
    {
        "train_layer",
        "loss",
        "goal_window",
        "barrier_margin",
        "lr",
        "policy_lr",
        "lr_schedule",
        "lr_final",
        "grad_clip",
        "checkpoint_every",
        "truncate_every",
        "state_grad_clip",
        "causal_safety",
        "figure_trajectories",
        "max_skipped_steps",
    }
)
#: held-out episode ids start here (validation) and at twice this (test)
VAL_EPISODES = 1 << 40
TEST_EPISODES = 2 << 40


def _margin_period(layer: dict[str, Any], dt: float) -> dict[str, Any]:
    """The layer's configuration with `noise_margin.dt` taken from the closed loop's `model.dt` where it is
    left out (the margin is sized for the period the control is held)."""
    margin = layer.get("noise_margin") if isinstance(layer, dict) else None
    if isinstance(margin, dict) and "dt" not in margin:
        return {**layer, "noise_margin": {**margin, "dt": dt}}
    return layer


class Experiment(nn.Module):
    """The controller (layer + u_ref source), the task and the episodes of a configured closed loop.

    Args:
        layer: the `SafetyLayer` configuration (`SafetyLayer.from_config`), or a layer.
        task: the goal region (`Goal.from_config`).
        x0: the nominal initial state (n floats); it must lie in every tower's domain.
        x0_spread: half-widths (n floats) of the uniform perturbation of x0 in training episodes.
        T, dt: horizon and control period (s).
        integrator: `{method, substeps}` (default `Integrator.for_system`).
        nominal: a fixed nominal controller giving u_ref (`{class, kwargs}`, `hdsc_torch.controllers`).
        policy: `{hidden: [sizes]}`: a policy network giving u_ref, or None.
        seed: the seed of the episodes.
        compile: run each closed-loop period as one compiled program (`hdsc_torch.sim`, compiled periods),
            where the layer can be traced (`SafetyLayer.prepare_traced`): True for every rollout,
            `"training"` for the rollouts with gradients only (the training steps; validation and held-out
            evaluation then run eagerly: each of their batch sizes would be one more program to compile,
            a minute or more on a CPU, for a few rollouts); otherwise, and with False, eager.
    """

    def __init__(
        self,
        layer: dict[str, Any] | SafetyLayer,
        task: dict[str, Any],
        x0: list[float],
        x0_spread: list[float] | None = None,
        T: float = 8.0,
        dt: float = 0.01,
        integrator: dict[str, Any] | None = None,
        nominal: dict[str, Any] | None = None,
        policy: dict[str, Any] | None = None,
        seed: int = 0,
        compile: bool | Literal["training"] = False,
    ):
        super().__init__()
        #: what rebuilds this closed loop (`config`): the arguments as given, a layer object as its data
        self._arguments = {
            "layer": layer,
            "task": task,
            "x0": x0,
            "x0_spread": x0_spread,
            "T": T,
            "dt": dt,
            "integrator": integrator,
            "nominal": nominal,
            "policy": policy,
            "seed": seed,
            "compile": compile,
        }
        if not (isinstance(compile, bool) or compile == "training"):
            raise ValueError(f'model.compile must be true, false or "training", got {compile!r}')
        self.compile = compile
        if isinstance(layer, SafetyLayer):
            margin = layer.noise_margin
            if margin is not None and isinstance(dt, float | int) and not math.isclose(margin.dt, dt):
                warnings.warn(
                    f"the layer's noise margin is sized for a control period of {margin.dt:g} s, but this "
                    f"closed loop holds each control for model.dt = {dt:g} s",
                    stacklevel=2,
                )
            self.layer = layer
        else:
            self.layer = SafetyLayer.from_config(_margin_period(layer, dt))
        system = self.layer.system
        self.goal = Goal.from_config(task)
        self.goal.check(system.state_dim)
        self.register_buffer(
            "x0", torch.tensor(check_floats("model.x0", x0, system.state_dim), dtype=torch.float64)
        )
        spread = [0.0] * system.state_dim if x0_spread is None else x0_spread
        spread_t = torch.tensor(
            check_floats("model.x0_spread", spread, system.state_dim), dtype=torch.float64
        )
        self.register_buffer("x0_spread", spread_t)
        self.T, self.dt = check_positive("model.T", T), check_positive("model.dt", dt)
        self.periods = periods("model.T", self.T, self.dt)
        spec = integrator or {}
        check_keys("model.integrator", spec, {"method", "substeps"})
        self.integrator = Integrator.for_system(system, self.dt, spec.get("method"), spec.get("substeps"))
        if nominal is not None and policy is not None:
            raise ValueError("model.nominal and model.policy must not both be given: u_ref comes from one")
        self.nominal = None if nominal is None else build_controller(nominal)
        self.policy = None
        if policy is not None:
            check_keys("model.policy", policy, {"hidden"})
            hidden = policy.get("hidden", (64, 64))
            if not isinstance(hidden, list | tuple) or not all(
                isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden
            ):
                raise ConfigError(f"model.policy.hidden must be a list of layer sizes >= 1, got {hidden!r}")
            self.policy = Policy(system.state_dim, self.layer.u_lo, self.layer.u_hi, hidden)
        self.seed = check_count("seed", seed, minimum=0)
        self._warned_eager = False
        try:
            self.layer.check_domain(self.x0[None])
        except RelativeDegreeError:
            raise
        except ValueError as err:
            raise ConfigError(
                f"model.x0 must lie in every tower's domain for the configured gains, got {err}"
            ) from None
        with torch.no_grad():  # the towers' first call checks, at x0, that no lower level depends on u
            self.solve(self.x0[None])

    @classmethod
    def from_config(cls, config: dict[str, Any], layer: SafetyLayer | None = None) -> Experiment:
        """From a whole config (its `model` section and `seed_everything`), optionally with another layer."""
        model = {k: v for k, v in config["model"].items() if k not in TRAINING_KEYS}
        known = set(inspect.signature(cls.__init__).parameters) - {"self"}
        check_keys("model", model, known, required=("layer", "task", "x0"))
        model.setdefault("seed", config.get("seed_everything", 0) or 0)
        if layer is not None:
            model["layer"] = layer
        return cls(**model)

    def config(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this closed loop as constructed (plain data: a layer given as
        an object is written as its `SafetyLayer.config()`, with the gains it had when the experiment was
        built; the trained values live in the state dict). Raises ValueError for a layer that cannot be
        written as data (a state function that is not a `StateFunction`)."""
        out = copy.deepcopy({k: v for k, v in self._arguments.items() if k != "layer"})
        layer = self._arguments["layer"]
        out["layer"] = layer.config() if isinstance(layer, SafetyLayer) else copy.deepcopy(layer)
        for key in ("x0", "x0_spread"):
            if isinstance(out[key], torch.Tensor):
                out[key] = out[key].tolist()
        return out

    def set_horizon(self, T: float) -> None:
        """Run this closed loop over the horizon T (s) from now on (a policy trained on a shorter one)."""
        self.T = check_positive("T", T)
        self.periods = periods("T", self.T, self.dt)

    # -- the closed loop ------------------------------------------------------------------------------
    def reference(self, x: torch.Tensor) -> torch.Tensor | None:
        """u_ref at states x: from the policy, or the nominal controller, or None (u_ref = 0)."""
        if self.policy is not None:
            return self.policy(x)
        if self.nominal is not None:
            return self.nominal(x)
        return None

    def solve(self, x: torch.Tensor) -> SafetyResult:
        """The layer's answer at states x with this experiment's u_ref."""
        return self.layer.solve(x, self.reference(x))

    def solve_traced(self, x: torch.Tensor) -> SafetyResult:
        """`solve` as a traceable program (`SafetyLayer.solve_traced`), for a compiled period."""
        return self.layer.solve_traced(x, self.reference(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.solve(x).u

    def controller(self, x0: torch.Tensor, training: bool = False) -> tuple[Controller, bool]:
        """The closed loop's controller and whether its periods are compiled: `solve_traced` when `compile`
        is on for this rollout (True, or `"training"` for a rollout with gradients, `training`) and the
        layer can be traced at `x0` (else `solve`, with a warning naming why not)."""
        if not (self.compile is True or (self.compile == "training" and training)):
            return self.solve, False
        if self.layer.prepare_traced(x0.detach()):
            return self.solve_traced, True
        if not self._warned_eager:
            self._warned_eager = True
            warnings.warn(
                "model.compile: this layer cannot be traced (a tower falls back to the reference engine, or "
                "the layer is strict or uses the qpth backend); its periods run eagerly",
                stacklevel=2,
            )
        return self.solve, False

    def episodes(self, ids: torch.Tensor, spread: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial states (B, n) and Brownian increments (S, B, substeps, w) of the episodes `ids`.

        With `spread`, x0 is perturbed uniformly by ±`x0_spread`; a perturbed state outside a tower's domain
        is replaced by x0.
        """
        system, device = self.layer.system, self.x0.device
        x0, spread_t = self.x0.cpu(), self.x0_spread.cpu()
        starts, noises = [], []
        for episode in ids.tolist():
            g = torch.Generator().manual_seed((self.seed * 0x9E3779B97F4A7C15 + int(episode)) % (1 << 63))
            offset = (2 * torch.rand(system.state_dim, generator=g, dtype=torch.float64) - 1) * spread_t
            starts.append(x0 + offset if spread else x0)
            noises.append(self.integrator.noise(1, system, self.dt, g, periods=self.periods)[:, 0])
        starts_t = torch.stack(starts).to(device)
        if spread and bool(spread_t.any()):
            with torch.no_grad():
                inside = self.layer.solve(starts_t).in_domain
            starts_t = torch.where(inside[:, None], starts_t, self.x0)
        return starts_t, torch.stack(noises, dim=1).to(device)

    def rollout(self, x0: torch.Tensor, noise: torch.Tensor, gradients: Backprop | None = None) -> Rollout:
        """The differentiable closed-loop rollout from `x0` driven by `noise` (`hdsc_torch.sim.simulate` with
        `gradients`, default `Backprop()`: the whole graph, exact gradients)."""
        barriers = [t.function for t in self.layer.barriers]
        controller, compiled = self.controller(x0, training=torch.is_grad_enabled())
        return simulate(
            self.layer.system,
            controller,
            x0,
            noise.shape[0] * self.dt,
            self.dt,
            barriers,
            integrator=self.integrator,
            noise=noise,
            gradients=Backprop() if gradients is None else gradients,
            compile=compiled,
            progress=False,
        )

    def episode_rollout(
        self,
        ids: torch.Tensor,
        *,
        progress: bool | None = False,
        monitor: Sequence[Callable[[torch.Tensor], torch.Tensor]] | None = None,
    ) -> Rollout:
        """The evaluation rollout of the episodes `ids` from x0 (no gradients, flags, bridge estimate).

        `monitor`: the safe sets {h_j > 0} the rollout measures (default: the layer's barrier functions);
        a controller without barrier rows (CLF only) is measured against the safe sets of another."""
        x0, noise = self.episodes(ids, spread=False)
        barriers = [t.function for t in self.layer.barriers] if monitor is None else list(monitor)
        controller, compiled = self.controller(x0)
        return simulate(
            self.layer.system,
            controller,
            x0,
            self.T,
            self.dt,
            barriers,
            integrator=self.integrator,
            noise=noise,
            compile=compiled,
            progress=progress,
        )

    def held_out(
        self,
        n: int,
        batch: int = 250,
        *,
        progress: bool | None = False,
        monitor: Sequence[Callable[[torch.Tensor], torch.Tensor]] | None = None,
    ) -> tuple[Rollout, ClosedLoopMetrics]:
        """Roll out the first `n` held-out test episodes in batches and measure them together (`monitor` as
        in `episode_rollout`)."""
        start = time.perf_counter()
        ids = torch.arange(TEST_EPISODES, TEST_EPISODES + check_count("trajectories", n), dtype=torch.int64)
        rollouts = [
            self.episode_rollout(chunk, progress=progress, monitor=monitor) for chunk in ids.split(batch)
        ]
        roll = merge_rollouts(rollouts)
        metrics = closed_loop_metrics(roll, self.goal).replace(
            wall_seconds=time.perf_counter() - start,
            episodes=f"held-out test ids {TEST_EPISODES} … {TEST_EPISODES + n - 1}, seed {self.seed}",
        )
        return roll, metrics


#: how far T/dt may be from a whole number of periods, relative to it (round-off of decimal T and dt)
PERIODS_RTOL = 1e-9


def periods(key: str, T: float, dt: float) -> int:
    """The number of control periods T/dt, which must be a whole number ≥ 1 (to `PERIODS_RTOL`): a horizon
    is never shortened or lengthened silently (dt = 0.3 with T = 1 would run 0.9 s)."""
    ratio = T / dt
    whole = round(ratio)
    if whole < 1 or abs(ratio - whole) > PERIODS_RTOL * ratio:
        raise ConfigError(
            f"model.dt ({dt}) must divide {key} ({T}) into a whole number >= 1 of control periods; "
            f"{key}/dt = {ratio:.6g}"
        )
    return whole


def merge_rollouts(rollouts: list[Rollout]) -> Rollout:
    """Concatenate rollouts of the same horizon along the batch."""
    r0 = rollouts[0]

    def cat(name: str, dim: int) -> torch.Tensor | None:
        if getattr(r0, name) is None:
            return None
        return torch.cat([getattr(r, name) for r in rollouts], dim)

    return Rollout(
        t=r0.t,
        x=cat("x", 1),
        u=cat("u", 1),
        h=cat("h", 1),
        alive=cat("alive", 1),
        violated=cat("violated", 0),
        diverged=cat("diverged", 0),
        dt=r0.dt,
        integrator=r0.integrator,
        flags={k: torch.cat([r.flags[k] for r in rollouts], 1) for k in r0.flags},
        delta=cat("delta", 1),
        elastic=cat("elastic", 1),
        margin=cat("margin", 1),
        bridge_probability=cat("bridge_probability", 0),
    )
