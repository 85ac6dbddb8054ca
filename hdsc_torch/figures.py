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
    if len(dims) == 2:
        i, j = dims
        for tower in layer.barriers:
            fn = tower.function
            if isinstance(fn, Ball) and list(fn.dims) == dims:
                style = (
                    {"color": "tab:red", "alpha": 0.3} if fn.safe == "outside" else {"fill": False, "ls": ":"}
                )
                left.add_patch(_circle(fn.center, fn.radius, **style))
        for b in range(picked.shape[1]):
            left.plot(picked[:, b, i], picked[:, b, j], lw=0.9)
        left.add_patch(_circle(goal.target, goal.tolerance, fill=False, ls="--", color="k"))
        left.plot(*goal.target, "k*")
        left.set_xlabel(names[i])
        left.set_ylabel(names[j])
        left.set_aspect("equal", adjustable="datalim")
        left.set_title(f"{picked.shape[1]} sample trajectories")
    else:
        for b in range(picked.shape[1]):
            left.plot(t, picked[:, b, dims[0]], lw=0.9)
        left.axhline(goal.target[0], color="k", ls="--")
        left.set_xlabel("t (s)")
        left.set_ylabel(names[dims[0]])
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
