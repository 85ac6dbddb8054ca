"""Learning a safety layer through batched stochastic closed-loop rollouts (PyTorch Lightning).

`SafetyLearner` wraps a `SafetyLayer` (composition: the layer knows nothing of Lightning) and, optionally,
a policy network π_θ(x) that gives the layer its u_ref. Each training step draws a batch of *episodes* —
an episode id fixes, through a generator seeded by (seed, id), the initial state (x0 plus a uniform
perturbation of half-width `x0_spread`) and the whole Brownian path — rolls them out with gradients
(`hdsc_torch.sim.Backprop`, pathwise: the increments are fixed, x carries gradients) and takes one step of
Adam on the loss below. Episode ids are the data (`EpisodeData`): training ids 0, 1, …; validation and test
ids are fixed, held out, and start from x0 exactly.

**The loss** (every term a mean over the batch; d(x) = ‖x_I − g‖ the goal distance of `Goal`, d₀ = d(x0)):

| term | value | default weight |
|---|---|---|
| `goal` | d(x_S)/d₀, the final distance (with `goal_window` w > 0: its mean over the last w s) | 1 |
| `goal_integral` | (1/S) Σ_k d(x_k)/d₀, its time integral over T | 1 |
| `rate` | ρ(x_S)/d₀, ρ = (tol/rate_tol)‖x_R‖ the final rates (0 without `rate_dims`; w as `goal`) | 0 |
| `effort` | (1/S) Σ_k ‖u_k ⊘ ū‖², ū the half-width of the box | 0.01 |
| `barrier` | Σ_j relu(m − softmin_k h_j(x_k)) / m, softmin at temperature m/4 | 100 |
| `elastic` | (1/S) Σ_k Σ_j the normalised violation of hard row j (elastic solves) | 100 |
| `recovery` | (1/S) Σ_k Σ_j log(1 + relu(−min_i ψ_i^j)) | 10 |
| `slack` | (1/S) Σ_k log(1 + |δ_k|) | 0.1 |

With `causal_safety` the `elastic` and `recovery` terms judge each state the closed loop visited after x_0
with the gains held fixed (`SafetyLearner._frozen_safety_terms`): they then ask the gains to avoid such
states, not to redefine the certificate at them.

ρ measures the goal's rates (`Goal.rate_dims`, e.g. the pendulum's link velocities) in units of its
tolerance, so that a rate of `rate_tolerance` counts as much as a distance of `tolerance`; it is off by
default (weight 0) and asks, where weighted, for arriving at rest rather than passing through. It is
taken at the final state only: its time integral would be the length of the path, and penalise the
swing itself (with it, the pendulum's policy learned to stop short of the goal).

`effort` at its default weight prices a control at the edge of the box (in one component) at 0.01 per
period, next to goal terms of order 0.1: a policy network (mode b) can then buy a slightly better goal
term with a control that chatters. The pendulum's policy learned to hold its links still by driving its
motors back and forth with two fifths to two thirds of the box, and drifted off the goal after its
training horizon; `configs/elastic_pendulum_policy.yaml` sets the weight to 0.2
(docs/devnotes/closed_loop.md §23). Likewise `goal` at its default weight can be outbid by
`goal_integral`: the car's policy, for whom arriving early paid more than staying, drove through the goal
or circled it; `configs/car_three_obstacles_policy.yaml` sets `goal` to 10 (§24).

`goal_window` w > 0 takes `goal` and `rate` as means over the states x_k at t_k ∈ [T − w, T] (the last
round(w/dt) periods and x_S) instead of at x_S alone: they then ask the closed loop to *stay* at the goal
over the end of the horizon, not to be passing through it at T, and the derivative of a mean over a window
does not swing with the phase of a trajectory that circles the goal as that of x_S does.

Safety terms (h, the elastic violations, the broken levels) dominate the task terms; they are put on h and
ψ, never on γ/ψ, whose gradient blows up at the boundary. The gains stay positive through their log
parametrisation; d is free. Gradients are clipped to `grad_clip` (norm logged), and a step whose gradient is
not finite is skipped on every rank alike (the flag is all-reduced), so DDP never hangs.

**Modes**: (a) `policy: null` — only the layer's gains, u_ref = 0 (or a fixed `nominal` controller);
(b) `policy: {hidden: [64, 64]}` — an MLP gives u_ref (scaled into the box by tanh), trained jointly with
the gains or, with `train_layer: false`, against a frozen layer.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Literal

import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import Checkpoint
from pytorch_lightning.plugins.io import TorchCheckpointIO

from hdsc_torch._config import ConfigError, check_count, check_interval, check_option, check_positive
from hdsc_torch._io import write_atomic, write_text_atomic
from hdsc_torch.experiment import TEST_EPISODES, TRAINING_KEYS, VAL_EPISODES, Experiment, merge_rollouts
from hdsc_torch.margin import NoiseMargin
from hdsc_torch.metrics import ClosedLoopMetrics, closed_loop_metrics
from hdsc_torch.reporting import before_after_table
from hdsc_torch.sim import Backprop, Rollout

__all__ = [
    "LOSS_WEIGHTS",
    "AtomicCheckpointIO",
    "EpisodeData",
    "LastCheckpoint",
    "LayerExport",
    "SafetyLearner",
    "TrainingStoppedError",
]


class TrainingStoppedError(RuntimeError):
    """Training cannot make progress: `max_skipped_steps` consecutive steps had a non-finite gradient or
    would have made a parameter non-finite. The message names the non-finite terms; the checkpoint
    `last.ckpt` (the state before those steps) was written first."""


#: default weights of the loss terms (module docstring); safety dominates the task
LOSS_WEIGHTS = {
    "goal": 1.0,
    "goal_integral": 1.0,
    "rate": 0.0,
    "effort": 0.01,
    "barrier": 100.0,
    "elastic": 100.0,
    "recovery": 10.0,
    "slack": 0.1,
}


def loss_weights(loss: dict[str, Any] | None) -> dict[str, float]:
    """`LOSS_WEIGHTS` overridden key by key by `loss`; each weight a finite float ≥ 0 (a NaN weight makes
    every gradient NaN, a negative one rewards what it should penalise)."""
    if loss is None:
        loss = {}
    if not isinstance(loss, dict):
        raise ConfigError(f"model.loss must be a mapping of loss weights, got {type(loss).__name__}")
    out = dict(LOSS_WEIGHTS)
    for key, value in loss.items():
        if key not in LOSS_WEIGHTS:
            raise ConfigError(f"model.loss has unknown key {key!r}; the keys are {sorted(LOSS_WEIGHTS)}")
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value < 0
        ):
            raise ConfigError(f"model.loss.{key} must be a finite float >= 0, got {value!r}")
        out[key] = float(value)
    return out


#: how the learning rates move over a fit (`SafetyLearner`, `lr_schedule`)
LRSchedule = Literal["constant", "cosine"]


#: what `SafetyLearner.history` records per training step and per validation
LEARNING_CURVE_KEYS = ("objective", "goal_reached_rate", "at_goal_rate", "violation_rate")


def _curve(measured: dict[str, float]) -> dict[str, float]:
    """The `LEARNING_CURVE_KEYS` of a dict of measured rates (those present)."""
    return {k: float(measured[k]) for k in LEARNING_CURVE_KEYS if k in measured}


def check_lr_schedule(schedule: str, max_steps: int | None) -> None:
    """Raise ConfigError unless a schedule other than "constant" has a step count to run over."""
    if schedule != "constant" and not (max_steps or 0) > 0:
        raise ConfigError(
            f"model.lr_schedule {schedule!r} runs over trainer.max_steps, which must be a count > 0, got "
            f"{max_steps}"
        )


class SafetyLearner(pl.LightningModule):
    """Learn the gains of a safety layer (and optionally a policy) through closed-loop rollouts.

    The closed loop is an `Experiment` (layer, task, episodes), composed into the learner as Lightning
    examples compose a backbone: `SafetyLearner(Experiment(layer, task, x0, …), lr=0.05)`. A config's `model:`
    section gives the same closed loop as flat keys (`layer`, `task`, `x0`, …, what `train.py` reads), from
    which the learner builds the experiment; either way the checkpoint's hyperparameters are the flat keys,
    so that `SafetyLearner.load_from_checkpoint` rebuilds it.

    Args:
        experiment: the closed loop to learn in, or None to build it from the keys below (which must then
            be left out or given, not both).
        layer: the `SafetyLayer` configuration (`SafetyLayer.from_config`: system, barriers, lyapunov, Q, …).
        task: the goal region (`Goal.from_config`: target, dims, tolerance, …).
        x0: the nominal initial state (n floats); it must lie in every tower's domain.
        x0_spread: half-widths (n floats) of the uniform perturbation of x0 in training episodes (default
            0); a perturbed state outside a tower's domain is replaced by x0.
        T, dt: horizon and control period (s).
        integrator: `{method, substeps}` (default: the system's, `Integrator.for_system`).
        nominal: a fixed nominal controller giving u_ref (`{class, kwargs}`, `hdsc_torch.controllers`).
        policy: `{hidden: [sizes]}` for a trained policy network giving u_ref (mode b), or None.
        train_layer: learn the layer's gains (False: a frozen layer, with a policy).
        loss: weights of the loss terms, overriding `LOSS_WEIGHTS` key by key.
        goal_window: w (s) in [0, T]: the `goal` and `rate` terms are means over the last w seconds of the
            horizon (module docstring); 0 (default): at the final state alone.
        barrier_margin: m, the margin of the soft minimum of h in the `barrier` term.
        lr, policy_lr: Adam learning rates of the gains and of the policy (the initial ones with a schedule).
        lr_schedule: "constant" (default), or "cosine": both rates fall as
            lr_k = lr · (f + (1 − f)·½(1 + cos(π k / N))) over the N = `trainer.max_steps` steps taken
            (skipped steps do not advance it), f = `lr_final`: smaller late steps. It did not by itself stop
            mode (b)'s late fall on the pendulum (docs/devnotes/closed_loop.md §12).
        lr_final: f, the fraction of each rate left at the last step of the cosine schedule, in [0, 1].
        grad_clip: the gradient-norm clip.
        checkpoint_every: periods per checkpointed window of the rollout (memory ∝ one window); None keeps
            the whole graph.
        truncate_every: the gradient reaches back at most this many periods (truncated backpropagation
            through time, `hdsc_torch.sim.Backprop`); None: exact gradients through the whole horizon.
        state_grad_clip: c: the gradient of each trajectory's own loss term into each of its states is
            clipped to norm c (`hdsc_torch.sim.Backprop`: ∂L/∂x_k^b to c/B for the batch-mean loss L, so
            that c means the same at every batch size); None: exact gradients.
        causal_safety: evaluate the `elastic` and `recovery` terms with the towers' gains held fixed
            (`_frozen_safety_terms`), so that they reach the gains only through the closed loop's states
            and controls; False: the rollout's own values, whose direct derivative in the gains rewards
            redefining the certificate at a state rather than avoiding the state.
        seed: the global seed of the episodes (with the episode id it seeds each episode's generator).
        figure_trajectories: how many validation trajectories the TensorBoard figures draw.
        compile: run each closed-loop period as one compiled program (`hdsc_torch.sim`, compiled
            periods; `Experiment`): True, False, or `"training"` (the training steps' rollouts only).
        max_skipped_steps: stop with `TrainingStoppedError` (after writing `last.ckpt`) once this many
            consecutive steps were skipped (a non-finite gradient, or a step that would make a parameter
            non-finite); skipped steps do not count toward `trainer.max_steps`.
    """

    def __init__(
        self,
        experiment: Experiment | None = None,
        layer: dict[str, Any] | None = None,
        task: dict[str, Any] | None = None,
        x0: list[float] | None = None,
        x0_spread: list[float] | None = None,
        T: float = 8.0,
        dt: float = 0.01,
        integrator: dict[str, Any] | None = None,
        nominal: dict[str, Any] | None = None,
        policy: dict[str, Any] | None = None,
        train_layer: bool = True,
        loss: dict[str, float] | None = None,
        goal_window: float = 0.0,
        barrier_margin: float = 0.1,
        lr: float = 0.05,
        policy_lr: float = 1e-3,
        lr_schedule: LRSchedule = "constant",
        lr_final: float = 0.1,
        grad_clip: float = 10.0,
        checkpoint_every: int | None = None,
        truncate_every: int | None = None,
        state_grad_clip: float | None = None,
        causal_safety: bool = False,
        seed: int = 0,
        figure_trajectories: int = 7,
        compile: bool | Literal["training"] = False,
        max_skipped_steps: int = 3,
    ):
        arguments = {k: v for k, v in locals().items() if k not in ("self", "experiment", "__class__")}
        super().__init__()
        self.automatic_optimization = False
        if experiment is None:
            missing = [k for k, v in (("layer", layer), ("task", task), ("x0", x0)) if v is None]
            if missing:
                raise ConfigError(
                    f"SafetyLearner needs an experiment, or the model keys layer, task and x0 (missing "
                    f"{', '.join(missing)})"
                )
            self.save_hyperparameters(ignore=["experiment"])
            self.experiment = Experiment(
                layer, task, x0, x0_spread, T, dt, integrator, nominal, policy, seed, compile
            )
        else:
            if not isinstance(experiment, Experiment):
                raise ValueError(f"experiment must be an Experiment or None, got {type(experiment).__name__}")
            given = {
                k: v
                for k, v in (("layer", layer), ("task", task), ("x0", x0), ("x0_spread", x0_spread))
                if v is not None
            }
            if given:
                raise ValueError(
                    f"SafetyLearner takes an experiment or its keys, not both: got experiment and "
                    f"{', '.join(given)}"
                )
            self.experiment = experiment
            try:
                closed_loop = experiment.config()
            except ValueError as err:  # non-data functions: trainable, not rebuildable from hparams
                warnings.warn(
                    f"the experiment cannot be written as data ({err}); checkpoints keep the trained tensors "
                    "but SafetyLearner.load_from_checkpoint cannot rebuild it",
                    stacklevel=2,
                )
                closed_loop = {}
            training = {k: v for k, v in arguments.items() if k in TRAINING_KEYS}
            self.save_hyperparameters({**closed_loop, **training})
        self.layer, self.policy = self.experiment.layer, self.experiment.policy
        if not train_layer and self.policy is None:
            raise ValueError(
                "model.train_layer must be true without a policy (nothing would be trained), got false"
            )
        self.train_layer = bool(train_layer)
        self.layer.requires_grad_(self.train_layer)
        self.weights = loss_weights(loss)
        T = self.experiment.T
        self.goal_window = check_interval("model.goal_window", goal_window, 0, T, f"[0, model.T = {T:g}] (s)")
        #: W: `goal` and `rate` are taken over the states x_k, k ≥ S − W
        self._window_periods = round(self.goal_window / self.experiment.dt)
        self.barrier_margin = check_positive("model.barrier_margin", barrier_margin)
        self.lr, self.policy_lr = check_positive("model.lr", lr), check_positive("model.policy_lr", policy_lr)
        check_option("model.lr_schedule", lr_schedule, LRSchedule)
        self.lr_schedule = lr_schedule
        self.lr_final = check_interval("model.lr_final", lr_final, 0, 1)
        self.grad_clip = check_positive("model.grad_clip", grad_clip)
        if checkpoint_every is not None:
            check_count("model.checkpoint_every", checkpoint_every)
        if truncate_every is not None:
            check_count("model.truncate_every", truncate_every)
        self.checkpoint_every, self.truncate_every = checkpoint_every, truncate_every
        self.state_grad_clip = (
            None if state_grad_clip is None else check_positive("model.state_grad_clip", state_grad_clip)
        )
        if not isinstance(causal_safety, bool):
            raise ValueError(f"model.causal_safety must be true or false, got {causal_safety!r}")
        self.causal_safety = causal_safety
        self.figure_trajectories = check_count("model.figure_trajectories", figure_trajectories)
        self.max_skipped_steps = check_count("model.max_skipped_steps", max_skipped_steps)
        self._skipped_in_a_row = 0
        self._skipped_total = 0
        #: the learning curves: per optimizer step the training batch's rates and objective, per
        #: validation its rates and objective (`LEARNING_CURVE_KEYS`); kept in every checkpoint, written
        #: into fit_metrics.json ("history")
        self.history: dict[str, list[dict[str, float]]] = {"train": [], "val": []}
        self._noise_fingerprint: float | None = None

    def rollout(
        self,
        ids: torch.Tensor,
        spread: bool,
        checkpoint_every: int | None = None,
        truncate_every: int | None = None,
        state_grad_clip: float | None = None,
    ) -> Rollout:
        """The differentiable rollout of the episodes `ids` (`hdsc_torch.sim.Backprop`); exact gradients
        unless `truncate_every` or `state_grad_clip` say otherwise."""
        x0, noise = self.experiment.episodes(ids, spread)
        if self._noise_fingerprint is None and spread:
            self._noise_fingerprint = float(noise.sum())
        return self.experiment.rollout(x0, noise, Backprop(checkpoint_every, truncate_every, state_grad_clip))

    # -- the loss -------------------------------------------------------------------------------------
    def loss_terms(self, traj: Rollout) -> dict[str, torch.Tensor]:
        """The documented loss terms (scalars) and their weighted sum `total`."""
        d = self.experiment.goal.distance(traj.x)  # (S + 1, B)
        d0 = d[0].clamp_min(1e-6)
        end = -1 - min(self._window_periods, d.shape[0] - 1)  # x_k for k ≥ S − W: the goal window
        radius = torch.where(
            torch.isfinite(self.layer.u_lo) & torch.isfinite(self.layer.u_hi),
            (self.layer.u_hi - self.layer.u_lo) / 2,
            1.0,
        )
        m, tau = self.barrier_margin, self.barrier_margin / 4
        terms = {
            "goal": (d[end:] / d0).mean(),
            "goal_integral": (d[1:] / d0).mean(),
            "rate": traj.x.new_zeros(()),
            "effort": ((traj.u / radius) ** 2).sum(dim=2).mean(),
            "barrier": traj.x.new_zeros(()),
            "elastic": traj.elastic.sum(dim=2).mean(),
            "recovery": torch.log1p(torch.relu(-traj.margin)).sum(dim=2).mean(),
            "slack": torch.log1p(traj.delta.abs()).mean(),
        }
        goal = self.experiment.goal
        if goal.rate_dims:
            assert goal.rate_tolerance is not None
            rho = (goal.tolerance / goal.rate_tolerance) * torch.linalg.vector_norm(
                traj.x[end:][..., list(goal.rate_dims)], dim=-1
            )  # (W + 1, B)
            terms["rate"] = (rho / d0).mean()
        if traj.h.shape[2]:
            soft_min = -tau * torch.logsumexp(-traj.h / tau, dim=0)  # (B, K)
            terms["barrier"] = (torch.relu(m - soft_min) / m).sum(dim=1).mean()
            if self.causal_safety and torch.is_grad_enabled():  # without gradients the values are the same
                terms.update(self._frozen_safety_terms(traj))
        terms["total"] = sum(self.weights[k] * v for k, v in terms.items())
        return terms

    def _frozen_safety_terms(self, traj: Rollout) -> dict[str, torch.Tensor]:
        """The `elastic` and `recovery` terms with the towers judged at fixed gains θ̄ = θ.detach() at every
        state the closed loop reached (k ≥ 1); at x_0, which no control caused, the rollout's own values:

            elastic  = (1/S) Σ_k Σ_j max(0, −(a_j + b_jᵀu_k)) / ‖(a_j, b_j)‖   at (x_k; θ̄), in-domain rows
                       of the periods the QP solved elastically (infeasible)
            recovery = (1/S) Σ_k Σ_j log(1 + max(0, −min_i ψ_i^j(x_k; θ̄)))

        The same values as the rollout's own terms; for k ≥ 1 the gradient reaches θ only through x_k and
        u_k. At a fixed state every level grows with α_i and the top row's box shortfall shrinks (measured
        at the infeasible states of the learned three-obstacle car: ∂(violation)/∂log α_0 ≈ −175 … −200,
        docs/devnotes/closed_loop.md §7), so the rollout's own terms ask for larger α, which makes the car
        approach faster and meet more such states; judged at fixed gains they can only ask the closed loop
        to avoid them. At x_0 the direct term is the right one: only the gains can keep x_0 inside ∩C_i (a
        frozen judge let a run move x_0 out of C_1 of the first obstacle). One batched tower evaluation at the
        S·B visited states, without gradients into θ.
        """
        S, B, n = traj.x.shape[0] - 1, traj.x.shape[1], traj.x.shape[2]
        x, u = traj.x[:-1].reshape(S * B, n), traj.u.reshape(S * B, -1)
        frozen = {f"layer.{name}": p.detach() for name, p in self.layer.named_parameters()}
        rows = torch.func.functional_call(_RowsOf(self.layer), frozen, (x,))
        alive = traj.alive.reshape(S * B, 1)
        infeasible = alive & ~traj.flags["feasible"].reshape(S * B, 1)
        value = rows.a + (rows.b * u[:, None, :].to(rows.b.dtype)).sum(dim=2)  # (S·B, K)
        norm = torch.linalg.vector_norm(torch.cat([rows.a[..., None], rows.b], dim=-1), dim=-1)
        # only the periods the QP solved elastically, as in the rollout's term: a feasible period's active
        # rows sit at value = 0 up to round-off, and must not pass their gradient through relu
        ok = rows.in_domain & infeasible
        shortfall = torch.relu(-torch.where(ok, value, torch.zeros_like(value)))
        elastic = shortfall / torch.where(ok, norm, torch.ones_like(norm)).clamp_min(1e-300)
        elastic = elastic.reshape(S, B, -1)
        margin = torch.where(torch.isfinite(rows.margin), rows.margin, torch.zeros_like(rows.margin))
        margin = margin.reshape(S, B, -1)
        elastic = torch.cat([traj.elastic[:1], elastic[1:]])
        margin = torch.cat([traj.margin[:1], margin[1:]])
        return {
            "elastic": elastic.sum(dim=2).mean(),
            "recovery": torch.log1p(torch.relu(-margin)).sum(dim=2).mean(),
        }

    def rates(self, traj: Rollout) -> dict[str, float]:
        """Violation and goal-reached rates over the batch, per-period step rates, and per-period entry
        rates: `…_entry_rate` = Σ_{k,b} e_kb ∧ ¬e_{k−1,b} / Σ_{k,b} alive_kb, the new excursions into an
        event e (`hdsc_torch.metrics.entries`) per running period."""
        from hdsc_torch.metrics import entries, event_masks

        running = traj.alive.sum().clamp_min(1)
        violated = (traj.h <= 0).any(dim=2).any(dim=0)
        reached_t = self.experiment.goal.reached(traj.x)  # (S + 1, B)
        reached = reached_t.any(dim=0)
        f = traj.flags
        events = event_masks(traj)
        return {
            "violation_rate": float(violated.double().mean()),
            "goal_reached_rate": float(reached.double().mean()),
            "at_goal_rate": float((reached_t[-1] & ~violated).double().mean()),
            "infeasible_rate": float((~f["feasible"] & traj.alive).sum() / running),
            "recovery_rate": float(f["recovery"].sum() / running),
            "off_lyapunov_rate": float((~f["lyapunov_in_domain"] & traj.alive).sum() / running),
            "infeasible_entry_rate": float(entries(events["infeasible"]).sum() / running),
            "recovery_entry_rate": float(entries(events["recovery"]).sum() / running),
            "off_lyapunov_entry_rate": float(entries(events["off_lyapunov_domain"]).sum() / running),
        }

    # -- Lightning ------------------------------------------------------------------------------------
    def lr_factor(self, step: int) -> float:
        """The fraction of the configured rates used at optimizer step `step` (`lr_schedule`); skipped
        steps do not advance `global_step`, so they do not advance the schedule either."""
        if self.lr_schedule == "constant":
            return 1.0
        N = self.trainer.max_steps
        k = min(max(step, 0), N)
        return self.lr_final + (1 - self.lr_final) * 0.5 * (1 + math.cos(math.pi * k / N))

    def configure_optimizers(self):
        groups = []
        if self.train_layer:
            groups.append({"params": list(self.layer.parameters()), "lr": self.lr})
        if self.policy is not None:
            groups.append({"params": list(self.policy.parameters()), "lr": self.policy_lr})
        if self.lr_schedule != "constant":  # a constant rate needs no trainer (the optimizer alone)
            check_lr_schedule(self.lr_schedule, self.trainer.max_steps)
        return torch.optim.Adam(groups)

    def _set_rates(self) -> dict[str, float]:
        """Each group's rate for the coming step: the configured rate × `lr_factor(global_step)`. A function
        of the step count alone (no scheduler state), so that a fit resumed from any checkpoint, one
        written under another schedule included, continues on the same curve."""
        opt = self.optimizers()
        optimizer = getattr(opt, "optimizer", opt)
        factor = self.lr_factor(self.global_step)
        rates = {}
        for g, group in zip(self._groups(), optimizer.param_groups, strict=True):
            group["lr"] = (self.lr if g == "gains" else self.policy_lr) * factor
            rates[f"train/lr_{g}"] = group["lr"]
        return rates

    def training_step(self, batch: torch.Tensor, batch_idx: int) -> torch.Tensor:
        opt = self.optimizers()
        step = self.global_step  # the updates the rolled-out parameters have had
        lrs = self._set_rates()
        traj = self.rollout(batch, True, self.checkpoint_every, self.truncate_every, self.state_grad_clip)
        terms = self.loss_terms(traj)
        opt.zero_grad()
        self.manual_backward(terms["total"])
        named = [(n, p) for n, p in self.named_parameters() if p.grad is not None]
        bad = [n for n, p in named if not bool(torch.isfinite(p.grad).all())]
        nonfinite = sum(int((~torch.isfinite(p.grad)).sum()) for _, p in named)
        params = [p for _, p in named]
        norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip) if not bad else torch.tensor(math.inf)
        overflowed: list[str] = []
        if not self._all_ranks(bool(bad)):
            before = [p.detach().clone() for p in params]
            opt.step()
            overflowed = [n for n, p in self.named_parameters() if not self._finite_value(n, p)]
            if self._all_ranks(bool(overflowed)):  # the step itself made a gain non-finite: undo it
                with torch.no_grad():
                    for p, old in zip(params, before, strict=True):
                        p.copy_(old)
                skipped = True
            else:
                skipped = False
        else:
            opt.zero_grad()
            skipped = True
        B = batch.shape[0]
        self.log_dict(lrs, batch_size=B)
        rates = self.rates(traj)
        self.log_dict({f"train/{k}": v.detach() for k, v in terms.items()}, batch_size=B)
        self.log_dict({f"train/{k}": v for k, v in rates.items()}, batch_size=B)
        self.log("train/grad_norm", float(norm), batch_size=B)
        self.log("train/nonfinite_grads", float(nonfinite), batch_size=B)
        self.log("train/skipped_step", float(skipped), batch_size=B)
        self._skipped_total += int(skipped)
        if not skipped:
            measured = {**rates, "objective": float(terms["total"].detach())}
            self.history["train"].append({"step": step, **_curve(measured)})
        self.log("train/skipped_steps_total", float(self._skipped_total), batch_size=B)
        self._skipped_in_a_row = self._skipped_in_a_row + 1 if skipped else 0
        if self._skipped_in_a_row >= self.max_skipped_steps:
            self._stop(terms, bad, overflowed)
        return terms["total"].detach()

    def _all_ranks(self, flag: bool) -> bool:
        """`flag` or-ed over the DDP ranks, so that every rank skips a step alike (never a hang)."""
        value = torch.tensor(float(flag), device=self.device)
        return float(self.trainer.strategy.reduce(value, reduce_op="max")) > 0

    @staticmethod
    def _finite_value(name: str, p: torch.Tensor) -> bool:
        """Whether a parameter is finite as the model uses it (a log-gain through exp)."""
        value = p.detach().exp() if "log_" in name else p.detach()
        return bool(torch.isfinite(value).all())

    def _stop(self, terms: dict[str, torch.Tensor], bad: list[str], overflowed: list[str]) -> None:
        """Write last.ckpt (the state before the skipped steps) and raise `TrainingStoppedError`."""
        callback = self.trainer.checkpoint_callback
        where = "no checkpoint directory"
        if callback is not None and callback.dirpath is not None:
            path = Path(callback.dirpath) / "last.ckpt"
            self.trainer.save_checkpoint(path)
            where = f"the state before them is in {path}"
        terms_bad = [k for k, v in terms.items() if not bool(torch.isfinite(v.detach()))]
        weights_bad = [k for k, w in self.weights.items() if not math.isfinite(w)]
        if overflowed:
            cause = (
                f"a step would have made {', '.join(overflowed)} non-finite (is model.lr = {self.lr} or "
                f"model.policy_lr = {self.policy_lr} too large?)"
            )
        else:
            cause = (
                f"non-finite loss terms {terms_bad or 'none'}, non-finite gradients of {bad or 'none'}"
                + (f", non-finite loss weights {weights_bad}" if weights_bad else "")
            )
        raise TrainingStoppedError(
            f"training stopped at step {self.global_step}: {self._skipped_in_a_row} consecutive steps were "
            f"skipped (model.max_skipped_steps = {self.max_skipped_steps}): {cause}; {where}"
        )

    def on_train_start(self) -> None:
        """The configured learning rates, also after resuming (the optimizer state in a checkpoint carries
        the rates it was made with; the config and the command line decide)."""
        self._set_rates()

    def _groups(self) -> list[str]:
        """The names of the optimizer's parameter groups, in order."""
        return (["gains"] if self.train_layer else []) + (["policy"] if self.policy is not None else [])

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["learning_curves"] = self.history

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint whose parameters do not fit this model's structure, by name; take its
        learning curves (a resumed fit continues them)."""
        theirs = checkpoint.get("state_dict")
        if not isinstance(theirs, dict):
            raise ConfigError("--ckpt_path: the checkpoint holds no state_dict (not a training checkpoint)")
        ours = self.state_dict()
        for key in sorted(set(ours) | set(theirs)):
            if key not in theirs or key not in ours:
                side = "this config has" if key in ours else "the checkpoint has"
                raise ConfigError(
                    f"--ckpt_path: the checkpoint does not fit the configured model: {side} {key!r} and the "
                    "other does not (a different layer, barrier list or policy)"
                )
            if tuple(ours[key].shape) != tuple(theirs[key].shape):
                raise ConfigError(
                    f"--ckpt_path: the checkpoint does not fit the configured model: {key!r} has shape "
                    f"{tuple(theirs[key].shape)} there and {tuple(ours[key].shape)} here"
                )
        curves = checkpoint.get("learning_curves")
        if isinstance(curves, dict):
            self.history = {"train": list(curves.get("train", [])), "val": list(curves.get("val", []))}

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        self._log_gains()

    def validation_step(self, batch: torch.Tensor, batch_idx: int) -> None:
        with torch.inference_mode(False), torch.no_grad():
            traj = self.rollout(batch.clone(), False, None)
            terms = self.loss_terms(traj)
        B = batch.shape[0]
        self.log("val/objective", terms["total"], batch_size=B, sync_dist=True, prog_bar=True)
        self.log_dict({f"val/{k}": v for k, v in terms.items() if k != "total"}, batch_size=B, sync_dist=True)
        self.log_dict({f"val/{k}": v for k, v in self.rates(traj).items()}, batch_size=B, sync_dist=True)
        if batch_idx == 0:
            self._log_figures(traj)

    def on_validation_epoch_end(self) -> None:
        """Without a progress bar (`trainer.enable_progress_bar: false`, a log file), one line per
        validation, so that a long fit is never silent until its end."""
        trainer = self.trainer
        if trainer.sanity_checking:
            return
        m = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        if "val/objective" not in m:
            return
        self.history["val"].append({"step": self.global_step, **_curve({k[4:]: v for k, v in m.items()})})
        if trainer.progress_bar_callback is not None or not trainer.is_global_zero:
            return
        print(
            f"step {self.global_step}/{trainer.max_steps}: val/objective {m['val/objective']:.4g}, "
            f"violations {m.get('val/violation_rate', math.nan):.3f}, goal reached "
            f"{m.get('val/goal_reached_rate', math.nan):.3f}, at the goal at T "
            f"{m.get('val/at_goal_rate', math.nan):.3f}, "
            f"skipped steps {self._skipped_total}",
            flush=True,
        )

    def on_test_epoch_start(self) -> None:
        self._test_rollouts: list = []
        self._test_start = time.perf_counter()

    def test_step(self, batch: torch.Tensor, batch_idx: int) -> None:
        with torch.inference_mode(False):
            self._test_rollouts.append(self.experiment.episode_rollout(batch.clone()))

    def on_test_epoch_end(self) -> None:
        metrics = closed_loop_metrics(merge_rollouts(self._test_rollouts), self.experiment.goal)
        metrics = metrics.replace(wall_seconds=time.perf_counter() - self._test_start)
        self.test_metrics = metrics
        scalars = {
            "test/violation_rate": metrics.violations.rate,
            "test/goal_reached_rate": metrics.goal_reached.rate,
        }
        for key, value in (metrics.step_rates.rates() if metrics.step_rates else {}).items():
            scalars[f"test/{key}_rate"] = value
        for key, ev in metrics.events.items() if metrics.events else []:  # new excursions per running period
            scalars[f"test/{key}_entry_rate"] = ev.entries.per_period.rate
        self.log_dict(scalars)

    # -- logging helpers ------------------------------------------------------------------------------
    def gains(self) -> dict[str, float]:
        """Every learnable gain of the layer as a positive value (exp of its log) or d."""
        out = {}
        for name, p in self.layer.named_parameters():
            values = p.detach().exp() if "log_" in name else p.detach()
            label = name.replace("log_", "")
            for i, v in enumerate(values.flatten().tolist()):
                out[f"{label}[{i}]" if values.numel() > 1 else label] = v
        return out

    def _log_gains(self) -> None:
        if not self.train_layer:
            return
        self.log_dict({f"gains/{k}": v for k, v in self.gains().items()})
        writer = _tensorboard(self)
        if writer is not None and self.trainer.is_global_zero:
            for name, p in self.layer.named_parameters():
                if p.numel() == 0:  # a relative-degree-1 Lyapunov tower has no weights υ_i
                    continue
                values = p.detach().exp() if "log_" in name else p.detach()
                writer.add_histogram(
                    f"gains/{name.replace('log_', '')}", values.flatten().cpu(), self.global_step
                )

    def _log_figures(self, traj: Rollout) -> None:
        writer = _tensorboard(self)
        if writer is None or not self.trainer.is_global_zero:
            return
        from hdsc_torch.figures import trajectory_figure

        ex = self.experiment
        fig = trajectory_figure(traj.x.cpu(), ex.dt, ex.goal, self.layer, self.figure_trajectories)
        writer.add_figure("val/trajectories", fig, self.global_step)

    def on_fit_end(self) -> None:
        if self.trainer.world_size > 1:  # what each rank ended with, for checking DDP runs
            out = Path(self.trainer.log_dir or ".") / "ranks"
            out.mkdir(parents=True, exist_ok=True)
            flat = torch.cat([p.detach().flatten().cpu() for p in self.parameters()])
            payload = {"parameters": flat, "noise_fingerprint": self._noise_fingerprint}
            write_atomic(out / f"rank{self.trainer.global_rank}.pt", lambda fh: torch.save(payload, fh))


class _RowsOf(torch.nn.Module):
    """The layer's tower rows at the visited states (`SafetyLayer.rows`), as a module for
    `torch.func.functional_call` (`SafetyLearner._frozen_safety_terms`)."""

    def __init__(self, layer: torch.nn.Module):
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor):
        return self.layer.rows(x, check=False)


class EpisodeData(pl.LightningDataModule):
    """Episode ids as the data: training ids 0 … train_episodes − 1 (reshuffled each epoch), validation ids
    `VAL_EPISODES` + i, test ids `TEST_EPISODES` + i (`hdsc_torch.experiment`). Under DDP each rank gets its
    own share of the ids, hence its own noise.

    Args:
        batch_size: episodes per training step.
        train_episodes: episodes per training epoch.
        val_episodes: held-out episodes of each validation (val/objective, which the checkpoint monitors).
        test_episodes: held-out episodes of `test` (and of the before/after evaluation of `fit`).
        eval_batch_size: episodes per validation / test batch.
    """

    def __init__(
        self,
        batch_size: int = 16,
        train_episodes: int = 10_000,
        val_episodes: int = 64,
        test_episodes: int = 1000,
        eval_batch_size: int = 250,
    ):
        super().__init__()
        for name in ("batch_size", "train_episodes", "val_episodes", "test_episodes", "eval_batch_size"):
            check_count(f"data.{name}", locals()[name])
        self.batch_size, self.eval_batch_size = batch_size, eval_batch_size
        self.train_episodes, self.val_episodes, self.test_episodes = (
            train_episodes,
            val_episodes,
            test_episodes,
        )

    def _loader(self, start: int, count: int, batch: int, shuffle: bool):
        ids = torch.arange(start, start + count, dtype=torch.int64)
        return torch.utils.data.DataLoader(ids, batch_size=batch, shuffle=shuffle)

    def train_dataloader(self) -> EpisodeBatches:
        trainer = self.trainer
        if trainer is None:
            return EpisodeBatches(self.train_episodes, self.batch_size, 0)
        seed = trainer.lightning_module.experiment.seed
        return EpisodeBatches(
            self.train_episodes, self.batch_size, seed, trainer.global_rank, trainer.world_size
        )

    def val_dataloader(self):
        return self._loader(VAL_EPISODES, self.val_episodes, self.eval_batch_size, False)

    def test_dataloader(self):
        return self._loader(TEST_EPISODES, self.test_episodes, self.eval_batch_size, False)


class EpisodeBatches:
    """The training episode ids, in batches: epoch e is a permutation of 0 … N − 1 drawn from a generator
    seeded by (seed, e); under DDP rank r of R takes every R-th id of it (padded by wrapping around to
    ⌈N/R⌉, as `DistributedSampler` does), cut into batches of `batch_size` (the last one shorter).

    Stateful (`state_dict` / `load_state_dict`, which Lightning saves in a checkpoint): a run resumed from a
    checkpoint trains on exactly the batches an uninterrupted run would, so that both end bit-identical.
    """

    def __init__(self, episodes: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        self.episodes, self.batch_size, self.seed = episodes, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.per_rank = math.ceil(episodes / world_size)
        self.epoch, self.position = 0, 0

    def __len__(self) -> int:
        return math.ceil(self.per_rank / self.batch_size)

    def _share(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed((self.seed * 0x9E3779B97F4A7C15 + 0x5EED + epoch) % (1 << 63))
        order = torch.randperm(self.episodes, generator=g)
        padded = order.repeat(math.ceil(self.per_rank * self.world_size / self.episodes))
        return padded[: self.per_rank * self.world_size][self.rank :: self.world_size]

    def __iter__(self):
        # An epoch whose last batch was taken is over when the next one starts, whether or not the caller
        # ran the generator to its end: Lightning stops after len(self) batches without exhausting it, and
        # rolling over only at exhaustion made every second epoch empty.
        if self.position >= len(self):
            self.epoch, self.position = self.epoch + 1, 0
        share = self._share(self.epoch)
        while self.position < len(self):
            k = self.position
            self.position += 1
            yield share[k * self.batch_size : (k + 1) * self.batch_size]

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.position = int(state["epoch"]), int(state["position"])


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written through a temporary file and a rename: a run killed mid-write leaves the previous
    checkpoint intact, never a half-written one."""

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options=None
    ) -> None:
        write_atomic(path, lambda fh: torch.save(checkpoint, fh))


class LastCheckpoint(Checkpoint):
    """Keep `last.ckpt` (next to the monitored checkpoints) the latest state: after every validation and at
    the end of training, so that `--ckpt_path last` resumes where the run stopped.

    A `Checkpoint` subclass, so that Lightning runs it after the `ModelCheckpoint` (it moves checkpoint
    callbacks to the end, in order): last.ckpt then records that callback's best checkpoint of the same
    validation, and a run resumed from it exports the same best weights as one never interrupted.

    Lightning 2.6's `ModelCheckpoint(save_last=True)` writes last.ckpt only when it also writes a top-k
    checkpoint: after a validation that did not improve `val/objective`, last.ckpt stayed at an older step
    (measured: a 30-step run left it at step 10). Writes go through the trainer's checkpoint IO (atomic)."""

    def _save(self, trainer: pl.Trainer) -> None:
        callback = trainer.checkpoint_callback
        if callback is None or callback.dirpath is None:
            return
        trainer.save_checkpoint(Path(callback.dirpath) / "last.ckpt")  # every rank calls; rank 0 writes

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.sanity_checking:
            self._save(trainer)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._save(trainer)


#: which weights `LayerExport` writes at the end of fit
ExportWeights = Literal["best", "last"]


class LayerExport(pl.Callback):
    """Before fit: the held-out metrics of the initial layer. After fit: write the learned layer with
    `SafetyLayer.save` next to the checkpoints, its held-out metrics, and print the path and both.

    Args:
        weights: `"best"` (default): the learner first takes the weights of the checkpoint with the best
            monitored value (`ModelCheckpoint.best_model_path`, `val/objective`), as `--ckpt_path best`
            would; the layer (and, in mode b, the policy) that `fit` reports is the validated one, not
            whatever the last Adam step left. Without a best checkpoint (no validation ran, or
            `save_top_k: 0`) it keeps the last weights. `"last"`: always the weights of the last step.
        noise_margin: `{z, form}` (or None, the default): the exported layer is deployed with this
            `hdsc_torch.margin.NoiseMargin`, sized for the closed loop's `model.dt`: the file records it and
            the "after" figures are measured with it. Training is unchanged (the margin is a sampled-data
            tightening for deployment; trained with it, the default car reached its goal less often:
            `docs/results.md`, the noise margin). `train.py test` / `validate` measure a checkpoint's layer as
            trained; `hdsc-evaluate --layer <file>` measures the exported one.
    """

    def __init__(self, weights: ExportWeights = "best", noise_margin: dict[str, Any] | None = None):
        check_option("export.weights", weights, ExportWeights)
        self.weights = weights
        if noise_margin is not None:
            if not isinstance(noise_margin, dict) or "dt" in noise_margin:
                raise ConfigError(
                    "export.noise_margin must be a mapping {z, form} (its dt is the closed loop's model.dt) "
                    f"or null, got {noise_margin!r}"
                )
            try:  # the keys and values, checked before training
                NoiseMargin.build({**noise_margin, "dt": 1.0})
            except ValueError as err:
                raise ConfigError(f"export.{err}") from None
        self.noise_margin = noise_margin

    def on_fit_start(self, trainer: pl.Trainer, pl_module: SafetyLearner) -> None:
        self.before = self._held_out(trainer, pl_module) if trainer.is_global_zero else None

    def on_fit_end(self, trainer: pl.Trainer, pl_module: SafetyLearner) -> None:
        if not trainer.is_global_zero:
            return
        callback = trainer.checkpoint_callback
        directory = Path(callback.dirpath if callback else trainer.log_dir)
        source = {"checkpoint": None, "step": int(trainer.global_step), "val_objective": None}
        best = getattr(callback, "best_model_path", "") if callback is not None else ""
        if self.weights == "best" and best and Path(best).is_file():
            state = torch.load(best, map_location=pl_module.device, weights_only=False)
            pl_module.load_state_dict(state["state_dict"])
            score = callback.best_model_score
            source = {
                "checkpoint": str(best),
                "step": int(state["global_step"]),
                "val_objective": None if score is None else float(score),
            }
        if self.noise_margin is not None:
            pl_module.layer.set_noise_margin({**self.noise_margin, "dt": pl_module.experiment.dt})
        path = directory / "safety_layer.pt"
        pl_module.layer.save(path)
        after = self._held_out(trainer, pl_module)
        margin = pl_module.layer.noise_margin
        report = {
            "layer": str(path),
            "weights": source,
            "noise_margin": None if margin is None else margin.config(),
            "before": None if self.before is None else self.before.to_dict(),
            "after": after.to_dict(),
            "gains": pl_module.gains(),
            "history": pl_module.history,
        }
        import json

        write_text_atomic(directory / "fit_metrics.json", json.dumps(report, indent=2) + "\n")
        shown = "?" if source["val_objective"] is None else f"{source['val_objective']:.4g}"
        origin = (
            f"the best validation checkpoint {Path(source['checkpoint']).name} (step {source['step']}, "
            f"val/objective {shown})"
            if source["checkpoint"]
            else f"the last step ({source['step']})"
        )
        with_margin = "" if margin is None else f", deployed with the noise margin z = {margin.z:g}"
        print(f"\nlearned safety layer written to {path}, from {origin}{with_margin}")
        print(before_after_table(self.before, after))

    @staticmethod
    def _held_out(trainer: pl.Trainer, pl_module: SafetyLearner) -> ClosedLoopMetrics:
        data = trainer.datamodule
        n = data.test_episodes if data is not None else 1000
        batch = data.eval_batch_size if data is not None else 250
        was_training = pl_module.training
        pl_module.eval()
        with torch.inference_mode(False):
            _, metrics = pl_module.experiment.held_out(n, batch)
        pl_module.train(was_training)
        return metrics


def _tensorboard(module: pl.LightningModule):
    logger = module.logger
    experiment = getattr(logger, "experiment", None) if logger is not None else None
    return experiment if hasattr(experiment, "add_histogram") else None
