"""A policy network with a safety layer inside it, trained by a plain PyTorch loop (no Lightning).

The policy π_θ(x) proposes a force F_ref; the layer of `examples/custom_system.py` (the wall barrier,
r_b = 2, and the sliding Lyapunov function, r_l = 1; or a layer file given with `--layer`) returns the
safe force F = layer(x, u_ref = π_θ(x)). Each step rolls a batch of episodes out with gradients
(`hdsc_torch.sim.simulate` with `Backprop`: pathwise, through the integrator, the towers and the QP, the
Brownian increments fixed) and takes one Adam step on the task loss

    J(θ) = (1/S) Σ_k E[(p_k − p_g)²] / (p_0 − p_g)²  +  w_F (1/S) Σ_k E[(F_k / 5 N)²],

with the layer's gains frozen. Safety is not in the loss: the layer enforces it. The script prints the
loss of every step and then the held-out figures of the trained policy behind the layer.

    python examples/policy_with_layer.py                          # 20 steps of 16 episodes
    python examples/policy_with_layer.py --layer runs/custom_system/forced_mass_layer.pt
"""

from __future__ import annotations

import argparse
import time

import torch
from custom_system import GOAL, build_layer  # examples/ is on the path when this file runs
from torch import nn

from hdsc_torch import load_safety_layer
from hdsc_torch.metrics import closed_loop_metrics
from hdsc_torch.sim import Backprop, simulate
from hdsc_torch.task import Goal

D = torch.float64


class SafePolicy(nn.Module):
    """F = layer(x, u_ref = 5 N · tanh(MLP(x))): a policy whose output passes through the safety layer."""

    def __init__(self, layer, hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2, hidden), nn.Tanh(), nn.Linear(hidden, 1)).to(D)
        nn.init.zeros_(self.net[-1].weight)  # start at F_ref = 0: the layer alone
        nn.init.zeros_(self.net[-1].bias)
        self.safety = layer

    def reference(self, x):  # (B, 2) -> (B, 1), in the box
        return 5.0 * torch.tanh(self.net(x))

    def solve(self, x):  # the layer's full answer (flags included), for the rollout to record
        return self.safety.solve(x, self.reference(x))

    def forward(self, x):
        return self.solve(x).u


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="Adam steps (default 20)")
    parser.add_argument("--batch", type=int, default=16, help="episodes per step (default 16)")
    parser.add_argument("--trajectories", type=int, default=64, help="held-out episodes (default 64)")
    parser.add_argument("--T", type=float, default=2.0, help="horizon (s, default 2)")
    parser.add_argument("--lr", type=float, default=0.02, help="Adam learning rate (default 0.02)")
    parser.add_argument("--layer", default=None, help="a layer file (default: the configured layer)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    torch.manual_seed(0)

    layer = build_layer() if args.layer is None else load_safety_layer(args.layer, modules=["custom_system"])
    layer.requires_grad_(False)  # the gains stay as they are; only the policy learns
    policy = SafePolicy(layer)
    system, h = layer.system, layer.barriers[0].function
    goal = Goal.from_config(GOAL)
    dt, x0 = 0.02, torch.tensor([0.0, 0.0], dtype=D)
    optimizer = torch.optim.Adam(policy.net.parameters(), lr=args.lr)
    g = torch.Generator().manual_seed(0)

    for step in range(args.steps):
        starts = x0 + 0.05 * (2 * torch.rand(args.batch, 2, generator=g, dtype=D) - 1)
        roll = simulate(
            system, policy.solve, starts, args.T, dt, [h], g, gradients=Backprop(state_grad_clip=16.0)
        )
        d = goal.distance(roll.x)  # (S + 1, B)
        loss = ((d[1:] / d[0]) ** 2).mean() + 0.01 * ((roll.u / 5.0) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        grad = torch.nn.utils.clip_grad_norm_(policy.net.parameters(), 10.0)
        optimizer.step()
        violated = int(roll.violated.sum())
        print(
            f"step {step:3d}  loss {float(loss.detach()):.5f}  |grad| {float(grad):.3g}  "
            f"violations {violated}/{args.batch}  final distance {float(d[-1].detach().mean()):.3f} m"
        )

    with torch.no_grad():
        held = torch.Generator().manual_seed(12345)  # other Brownian paths than training's
        roll = simulate(system, policy.solve, x0.expand(args.trajectories, 2).clone(), args.T, dt, [h], held)
    m = closed_loop_metrics(roll, goal)
    v, r, steps = m.violations, m.goal_reached, m.step_rates
    print(
        f"held-out: violations {v.count}/{m.trajectories} (95 % CI {100 * v.ci95_low:.2f}–"
        f"{100 * v.ci95_high:.2f} %), goal reached {r.count}/{m.trajectories}, final distance "
        f"{m.final_distance.mean:.3f} ± {m.final_distance.std:.3f} m, certified "
        f"{100 * steps.certified:.2f} % of periods, recovery {100 * steps.recovery:.2f} %, "
        f"infeasible {100 * steps.infeasible:.2f} %"
    )
    print(f"total {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
