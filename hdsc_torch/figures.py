"""Figures of closed-loop trajectories, as in the paper's: sample paths with the obstacles drawn, and the
mean ± σ band of each goal coordinate over time. Matplotlib with the non-interactive Agg canvas (no
screen needed); the figures are logged to TensorBoard and saved as PNG by the evaluation."""

from __future__ import annotations

import torch

from hdsc_torch.functions import Ball
from hdsc_torch.layer import SafetyLayer
from hdsc_torch.task import Goal


def trajectory_figure(x: torch.Tensor, dt: float, goal: Goal, layer: SafetyLayer, count: int = 7):
    """x (S + 1, B, n): left, `count` sample paths in the goal's coordinates (with the ball-shaped barriers
    drawn, the goal region dashed) or the first goal coordinate over time; right, mean ± σ over the batch of
    every goal coordinate over time."""
    from matplotlib.figure import Figure

    x = x.detach().to("cpu", torch.float64)
    t = torch.arange(x.shape[0], dtype=torch.float64) * dt
    names = layer.system.state_names
    dims = list(goal.dims)
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    left, right = fig.subplots(1, 2)
    picked = x[:, : max(1, min(count, x.shape[1]))]
    _sample_panel(left, picked, t, goal, layer)
    left.set_title(f"{picked.shape[1]} sample trajectories")
    for d, target in zip(dims, goal.target, strict=True):
        mean, std = x[:, :, d].mean(dim=1), x[:, :, d].std(dim=1) if x.shape[1] > 1 else torch.zeros_like(t)
        (line,) = right.plot(t, mean, label=names[d])
        right.fill_between(t, mean - std, mean + std, alpha=0.25, color=line.get_color())
        right.axhline(target, color=line.get_color(), ls="--", lw=0.8)
    right.set_xlabel("t (s)")
    right.set_title(f"mean ± σ over {x.shape[1]} trajectories")
    right.legend()
    return fig


def _circle(centre, radius, **style):
    from matplotlib.patches import Circle

    return Circle(tuple(centre), radius, **style)


def band_figure(rolls: dict, labels: dict[str, str], goal: Goal, system):
    """Mean ± σ over the batch of each goal coordinate over time, one panel per coordinate, one band per
    controller (`hdsc_torch.compare`; the paper's x(t), y(t) and θ₁(t), θ₂(t) figures)."""
    from matplotlib.figure import Figure

    dims = list(goal.dims)
    fig = Figure(figsize=(5 * len(dims), 3.8), layout="constrained")
    axes = fig.subplots(1, len(dims), squeeze=False)[0]
    for ax, d, target in zip(axes, dims, goal.target, strict=True):
        for name, roll in rolls.items():
            x = roll.x.detach().to("cpu", torch.float64)[:, :, d]
            t = roll.t.detach().cpu()
            mean = x.mean(dim=1)
            std = x.std(dim=1) if x.shape[1] > 1 else torch.zeros_like(mean)
            (line,) = ax.plot(t, mean, label=labels[name], lw=1.2)
            ax.fill_between(t, mean - std, mean + std, alpha=0.2, color=line.get_color())
        ax.axhline(target, color="k", ls="--", lw=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(system.state_names[d])
    first = next(iter(rolls.values()))
    axes[0].set_title(f"mean ± σ over {first.x.shape[1]} trajectories")
    axes[-1].legend(fontsize=8)
    return fig


def samples_figure(rolls: dict, labels: dict[str, str], goal: Goal, layer: SafetyLayer, count: int = 7):
    """`count` sample paths per controller, one panel each: in the plane of a 2-D goal with the ball-shaped
    barriers of `layer` drawn, else the first goal coordinate over time with the bounds of interval-shaped
    (1-D `Ball`) barriers on it."""
    from matplotlib.figure import Figure

    k = len(rolls)
    fig = Figure(figsize=(4.2 * k, 4.0), layout="constrained")
    axes = fig.subplots(1, k, squeeze=False)[0]
    for ax, (name, roll) in zip(axes, rolls.items(), strict=True):
        x = roll.x.detach().to("cpu", torch.float64)[:, : max(1, min(count, roll.x.shape[1]))]
        t = roll.t.detach().cpu()
        _sample_panel(ax, x, t, goal, layer)
        ax.set_title(labels[name], fontsize=9)
    return fig


def _sample_panel(ax, x: torch.Tensor, t: torch.Tensor, goal: Goal, layer: SafetyLayer) -> None:
    """Sample paths x (S + 1, b, n): over time, the goal coordinate that a 1-D ball-shaped barrier bounds
    (its bounds drawn: the pendulum's θ₁ with ±π); else, for a 2-D goal, in its plane with the ball-shaped
    barriers drawn (filled where the outside is safe); else the first goal coordinate over time."""
    dims, names = list(goal.dims), layer.system.state_names
    balls = [tw.function for tw in layer.barriers if isinstance(tw.function, Ball)]
    bounded = [fn.dims[0] for fn in balls if len(fn.dims) == 1 and fn.dims[0] in dims]
    if len(dims) == 2 and not bounded:
        i, j = dims
        for fn in balls:
            if list(fn.dims) == dims:
                style = (
                    {"color": "tab:red", "alpha": 0.3} if fn.safe == "outside" else {"fill": False, "ls": ":"}
                )
                ax.add_patch(_circle(fn.center, fn.radius, **style))
        for b in range(x.shape[1]):
            ax.plot(x[:, b, i], x[:, b, j], lw=0.9)
        ax.add_patch(_circle(goal.target, goal.tolerance, fill=False, ls="--", color="k"))
        ax.plot(*goal.target, "k*")
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.set_aspect("equal", adjustable="datalim")
        return
    d = bounded[0] if bounded else dims[0]
    for b in range(x.shape[1]):
        ax.plot(t, x[:, b, d], lw=0.9)
    for fn in balls:
        if list(fn.dims) == [d]:
            for edge in (fn.center[0] - fn.radius, fn.center[0] + fn.radius):
                ax.axhline(edge, color="tab:red", ls=":", lw=1.0)
    ax.axhline(goal.target[dims.index(d)], color="k", ls="--", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(names[d])


def learning_figure(histories: dict[str, dict]):
    """One panel per fit (label → `SafetyLearner.history`): the goal-reached and at-the-goal-at-T rates of
    every training batch (thin lines) and of every validation (markers) over the optimizer steps."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5 * len(histories), 3.6), layout="constrained")
    axes = fig.subplots(1, len(histories), squeeze=False)[0]
    for ax, (label, history) in zip(axes, histories.items(), strict=True):
        for key, name, colour in (
            ("goal_reached_rate", "goal reached", "C0"),
            ("at_goal_rate", "at the goal at T", "C1"),
        ):
            train = [(r["step"], r[key]) for r in history.get("train", []) if key in r]
            val = [(r["step"], r[key]) for r in history.get("val", []) if key in r]
            if train:
                ax.plot(*zip(*train, strict=True), color=colour, lw=0.8, alpha=0.6, label=f"training: {name}")
            if val:
                ax.plot(*zip(*val, strict=True), "o-", color=colour, label=f"validation: {name}")
        ax.set_xlabel("optimizer step")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7)
    return fig
