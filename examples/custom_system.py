"""A system of your own, trained from Python end to end (`docs/getting-started.md` §§1–6 as a script).

A mass M on a line pushed by a force F (N), with viscous friction and noise on the velocity, must stop at
p_g = 0.6 m without reaching a wall at p_w = 1 m:

    dp = v dt,   dv = (F − c v)/M dt + σ dW,        h(x) = p_w − p  (r_b = 2),
    V_0(x) = ½ λ² e² + ½ (v + λ e)²,  e = p − p_g    (r_l = 1),      |F| ≤ 5 N.

The script checks the gains (admissibility at x0, QP feasibility on sampled states near the wall), measures
the layer on held-out episodes, trains its gains with `SafetyLearner` and `pl.Trainer` for `--steps` steps,
measures again, saves the learned layer and loads it back.

    python examples/custom_system.py                  # 3 steps of 4 episodes, 64 held-out episodes
    python examples/custom_system.py --steps 30 --batch 16 --trajectories 1000      # a real run
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import pytorch_lightning as pl
import torch

from hdsc_torch import (
    BarrierTower,
    LyapunovTower,
    SafetyLayer,
    check_admissibility,
    check_feasibility,
    load_safety_layer,
    sample_safe_states,
)
from hdsc_torch.experiment import Experiment, summary
from hdsc_torch.functions import StateFunction
from hdsc_torch.systems.base import ControlAffineSDE
from hdsc_torch.training import EpisodeData, SafetyLearner

D = torch.float64

if __name__ == "__main__":
    # Run as a script, this file is the module `__main__`, and a layer file saved from it would record
    # `__main__.ForcedMass`, which no other program can load. Import it under its own name instead, so that
    # the classes are `custom_system.ForcedMass` …, and the saved layer loads anywhere with
    # `load_safety_layer(path, modules=["custom_system"])` (examples/ on the path).
    import custom_system

    raise SystemExit(custom_system.main())


class ForcedMass(ControlAffineSDE):
    """x = [p, v] (m, m/s), u = [F] (N):  dp = v dt,  dv = (F − c v)/M dt + σ dW."""

    state_dim, control_dim, noise_dim = 2, 1, 1
    state_names, control_names = ("p", "v"), ("F",)

    def __init__(self, *, mass: float = 1.0, friction: float = 0.5, sigma: float = 0.05):
        super().__init__()
        self.mass, self.friction, self.sigma = float(mass), float(friction), float(sigma)

    def f(self, x):  # (B, 2) -> (B, 2)
        return torch.stack([x[:, 1], -self.friction / self.mass * x[:, 1]], dim=1)

    def G(self, x):  # (B, 2) -> (B, 2, 1)
        G = x.new_zeros(x.shape[0], 2, 1)
        G[:, 1, 0] = 1.0 / self.mass
        return G

    def diffusion(self, x):  # (B, 2) -> (B, 2, 1)
        S = x.new_zeros(x.shape[0], 2, 1)
        S[:, 1, 0] = self.sigma
        return S


class Wall(StateFunction):
    """h(x) = p_w − p (m)."""

    def __init__(self, position: float = 1.0):
        super().__init__()
        self.position = float(position)

    def forward(self, x):
        return self.position - x[:, 0]


class SlidingLyapunov(StateFunction):
    """V_0(x) = ½ λ² e² + ½ (v + λ e)², e = p − p_g."""

    def __init__(self, goal: float = 0.6, rate: float = 2.0):
        super().__init__()
        self.goal, self.rate = float(goal), float(rate)

    def forward(self, x):
        e = x[:, 0] - self.goal
        s = x[:, 1] + self.rate * e
        return 0.5 * (self.rate * e) ** 2 + 0.5 * s**2


GOAL = {"target": [0.6], "dims": [0], "tolerance": 0.05}


def build_layer() -> SafetyLayer:
    """The r_b = 2 wall barrier and the r_l = 1 sliding Lyapunov function, F ∈ [−5, 5] N."""
    mass = ForcedMass(mass=1.0, friction=0.5, sigma=0.05)
    barrier = BarrierTower(mass, Wall(1.0), relative_degree=2, gamma=[0.5, 0.5], alpha=[2.0, 2.0])
    lyapunov = LyapunovTower(mass, SlidingLyapunov(goal=0.6, rate=2.0), relative_degree=1, d=0.0, decay=1.0)
    return SafetyLayer(mass, [barrier], lyapunov, Q=[1.0], p=1000.0, u_lo=[-5.0], u_hi=[5.0])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3, help="training steps (default 3; a real run: 30)")
    parser.add_argument("--batch", type=int, default=4, help="episodes per training step (default 4)")
    parser.add_argument("--trajectories", type=int, default=64, help="held-out episodes (default 64)")
    parser.add_argument("--out", type=Path, default=Path("runs/custom_system"), help="where the layer goes")
    args = parser.parse_args(argv)
    start = time.perf_counter()

    layer = build_layer()
    x0 = torch.tensor([0.0, 0.0], dtype=D)
    for tower in [*layer.barriers, layer.lyapunov]:
        print(check_admissibility(tower, x0).message)
    states = sample_safe_states(layer, [-0.5, -1.0], [1.0, 1.5], 2000, band=0.3)
    print(check_feasibility(layer, states).message)

    pl.seed_everything(0, verbose=False)
    experiment = Experiment(layer, GOAL, x0.tolist(), x0_spread=[0.05, 0.05], T=2.0, dt=0.02)
    learner = SafetyLearner(experiment, lr=0.05, state_grad_clip=0.4)  # trains `layer` in place
    _, before = learner.experiment.held_out(args.trajectories)
    print("before training:\n" + summary(before))

    data = EpisodeData(
        batch_size=args.batch, train_episodes=1000, val_episodes=4, test_episodes=args.trajectories
    )
    trainer = pl.Trainer(
        max_steps=args.steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        accelerator="cpu",
        devices=1,
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        trainer.fit(learner, datamodule=data)
    print("learned gains:", {k: round(v, 4) for k, v in learner.gains().items()})
    _, after = learner.experiment.held_out(args.trajectories)
    print("after training:\n" + summary(after))

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "forced_mass_layer.pt"
    learner.layer.save(path)
    loaded = load_safety_layer(path)  # the classes are defined in this process: nothing is imported
    x = states[:256]
    with torch.no_grad():
        gap = float((loaded(x) - learner.layer(x)).abs().max())
    print(f"layer written to {path}; reloaded layer: max |ΔF| = {gap:g} N on {x.shape[0]} states")
    print(f"total {time.perf_counter() - start:.1f} s")
