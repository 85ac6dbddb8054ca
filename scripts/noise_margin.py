"""The noise margin on a shipped closed loop: a z sweep on the same held-out episodes, and the one-period
check of its prediction from logged closed-loop states (`hdsc_torch.margin`, `docs/theory.md` §7).

    python scripts/noise_margin.py sweep --config configs/car_three_obstacles.yaml \
        --set model.layer.lyapunov.d=-2.0 --z none 0 1 2 3 4            # the hand-set layer
    python scripts/noise_margin.py sweep --config configs/car_three_obstacles.yaml \
        --layer runs/car_three_obstacles/checkpoints/safety_layer.pt --z none 3
    python scripts/noise_margin.py one-period --config configs/car_three_obstacles.yaml \
        --layer … --z 3 --continuations 100000

`sweep` rolls the first N held-out test episodes (the same for every z; `none` is the layer without a
margin) and prints one Markdown row per z: collisions, goals, at the goal at T, time to goal, final
distance, min h (the clearance), infeasible and recovery periods / entries, and how often the margin was
capped. `one-period` logs the states of those rollouts where an event (infeasible or recovery) begins and the
period before each, and from each state runs `--continuations` one-period continuations of the closed loop
(the layer's control held, the configured integrator, fresh noise): the fraction whose next state leaves
the tower's domain (some ψ_i ≤ 0) next to Φ(−z_eff), where z_eff = E[ψ_{r−1}]/std[ψ_{r−1}] is what the
one-period model predicts at that state with its control. `toy` measures, on the scalar system
dy = u dt + s dW with the reciprocal row of r = 1 held active (u = −a/b from the layer's rows, no margin;
a state below 0 is reflected back, as a recovery would), the fraction of periods below 0 at
Δt = 0.02, 0.01, 0.005: how the reciprocal tower's own Itô term makes it fall with Δt (`docs/theory.md`
§7). `--json` writes the figures.

    python scripts/noise_margin.py toy
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hdsc_torch._config import load_config, set_dotted  # noqa: E402
from hdsc_torch.experiment import TEST_EPISODES, Experiment  # noqa: E402
from hdsc_torch.layer import load_safety_layer  # noqa: E402
from hdsc_torch.margin import NoiseMargin  # noqa: E402
from hdsc_torch.metrics import ClosedLoopMetrics  # noqa: E402


def _experiment(args) -> Experiment:
    config = load_config(args.config)
    for item in args.set or []:
        key, _, value = item.partition("=")
        set_dotted(config, key, yaml.safe_load(value))
    layer = None if args.layer is None else load_safety_layer(args.layer)
    return Experiment.from_config(config, layer)


def _phi(v: float) -> float:
    return 0.5 * math.erfc(-v / math.sqrt(2.0))


def _row(label: str, m: ClosedLoopMetrics, seconds: float) -> str:
    n = m.trajectories
    v, g, a = m.violations, m.goal_reached, m.at_goal_at_T
    t = m.time_to_goal.mean
    E = m.step_rates.periods_running

    def pe(kind: str) -> str:
        ev = getattr(m.events, kind)
        return f"{ev.periods.count} / {ev.entries.count}"

    return (
        f"| {label} | {v.count}/{n} (≤ {100 * v.ci95_high:.2f} %) | {g.count}/{n} "
        f"({100 * g.ci95_low:.1f}–{100 * g.ci95_high:.1f} %) | {a.count}/{n} "
        f"({100 * a.ci95_low:.1f}–{100 * a.ci95_high:.1f} %) | {'—' if t is None else f'{t:.2f} s'} | "
        f"{m.final_distance.mean:.3f} | {min(m.min_h.worst):.4f} | {pe('infeasible')} | "
        f"{pe('recovery')} | {pe('infeasible')} + {pe('recovery')} of {E} | "
        f"{m.safeguards.margin_capped or 0} | {seconds:.0f} s |"
    )


def sweep(args) -> None:
    exp = _experiment(args)
    print(
        f"# {args.config}{' + ' + args.layer if args.layer else ''} {' '.join(args.set or [])}: "
        f"{args.trajectories} held-out episodes (test ids from {TEST_EPISODES}), dt = {exp.dt}, T = {exp.T}"
    )
    print(
        "| z | collisions (95 % upper) | goal reached (95 % CI) | at the goal at T (95 % CI) | time to goal "
        "| final distance | min h | infeasible periods / entries | recovery periods / entries | "
        "events in all | margin capped (periods) | wall |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = {}
    for z in args.z:
        margin = None if z == "none" else NoiseMargin(z=float(z), dt=exp.dt, form=args.form)
        exp.layer.set_noise_margin(margin)
        start = time.perf_counter()
        _, m = exp.held_out(args.trajectories)
        seconds = time.perf_counter() - start
        print(_row("none" if margin is None else f"{margin.z:g}", m, seconds), flush=True)
        out[z] = m.to_dict()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


def one_period(args) -> None:
    exp = _experiment(args)
    margin = NoiseMargin(z=float(args.z[0]), dt=exp.dt, form=args.form) if args.z[0] != "none" else None
    exp.layer.set_noise_margin(margin)
    roll, _ = exp.held_out(args.trajectories)
    f = roll.flags
    event = (~f["feasible"] | f["recovery"]) & roll.alive  # (S, N)
    start = event.clone()
    start[1:] &= ~event[:-1]
    picks = torch.nonzero(start)  # (k, n) of each event's first period
    states, kinds = [], []
    for k, n in picks.tolist():
        for lag, name in ((0, "event"), (1, "before")):
            if k - lag >= 0:
                states.append(roll.x[k - lag, n])
                kinds.append(name)
    if not states:
        print("no event in these rollouts")
        return
    X = torch.stack(states)
    print(
        f"# {len(picks)} event starts in {args.trajectories} episodes; {X.shape[0]} states, "
        f"{args.continuations} one-period continuations each, margin {margin}"
    )
    print("| state | kind | tower | ψ_{r−1} | predicted z_eff | predicted P | measured P (95 % CI) |")
    print("|---|---|---|---|---|---|---|")
    layer, system, dt = exp.layer, exp.layer.system, exp.dt
    g = torch.Generator().manual_seed(0)
    results = []
    with torch.no_grad():
        res = layer.solve(X)
        for i in range(X.shape[0]):
            x = X[i : i + 1].expand(args.continuations, -1).contiguous()
            u = res.u[i : i + 1].expand(args.continuations, -1)
            dW = exp.integrator.noise(args.continuations, system, dt, generator=g, dtype=x.dtype)
            x_next = exp.integrator.step(system, x, u, dt, dW)
            for j, tower in enumerate(layer.barriers):
                ev = tower.evaluate_checked(X[i : i + 1], with_noise=True)
                if not bool((ev.levels > 0).all()):
                    continue  # out of the domain already: no prediction
                y, s = float(ev.levels[0, -1]), math.sqrt(max(float(ev.noise[0]), 0.0))
                rows = layer.rows(X[i : i + 1], check=False)
                # E[Δψ_{r−1}] = Δt 𝓛_u ψ_{r−1}, from the (untightened) row at the returned control
                a0 = float(rows.a[0, j])
                if rows.noise_margin is not None:
                    a0 += float(rows.noise_margin[0, j])
                row_value = a0 + float(rows.b[0, j] @ res.u[i].to(rows.b.dtype))
                alpha = float(tower.class_k[-1](torch.tensor([y], dtype=torch.float64))[0])
                if tower.kind == "hocbf":
                    drift = row_value - alpha
                else:
                    gamma = float(tower.weights()[-1])
                    drift = (row_value - alpha) * y**2 / gamma + s**2 / y
                z_eff = (y + dt * drift) / (s * math.sqrt(dt)) if s > 0 else math.inf
                predicted = _phi(-z_eff)
                levels = tower.levels(x_next, validate=False)
                out = (~(levels > 0).all(dim=1)).to(torch.float64)
                p = float(out.mean())
                se = math.sqrt(max(p * (1 - p), 1.0 / args.continuations) / args.continuations)
                if predicted < 1e-12 and p == 0.0:
                    continue  # a tower far from this event: nothing to compare
                results.append(
                    {
                        "state": i,
                        "kind": kinds[i],
                        "tower": j,
                        "psi": y,
                        "z_eff": z_eff,
                        "predicted": predicted,
                        "measured": p,
                    }
                )
                print(
                    f"| {i} | {kinds[i]} | {j} | {y:.4g} | {z_eff:.3g} | {predicted:.3g} | "
                    f"{p:.3g} ({max(0.0, p - 1.96 * se):.3g}–{p + 1.96 * se:.3g}) |",
                    flush=True,
                )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


def toy(args) -> None:
    from hdsc_torch.classk import Linear
    from hdsc_torch.layer import SafetyLayer
    from hdsc_torch.systems.base import ControlAffineSDE
    from hdsc_torch.towers import BarrierTower

    class Scalar(ControlAffineSDE):
        state_dim, control_dim, noise_dim = 1, 1, 1

        def __init__(self, s: float):
            super().__init__(u_lo=(-1e9,), u_hi=(1e9,))
            self.s = s

        def f(self, x):
            return torch.zeros_like(x)

        def G(self, x):
            return torch.ones(x.shape[0], 1, 1, dtype=x.dtype)

        def diffusion(self, x):
            return torch.full((x.shape[0], 1, 1), self.s, dtype=x.dtype)

    print("| a | γ | s | Δt | fraction of periods below 0 | Φ(−2√2) (linear-Gaussian guess) |")
    print("|---|---|---|---|---|---|")
    g = torch.Generator().manual_seed(0)
    results = []
    for a, gamma, s in ((1.0, 1.0, 1.0), (4.0, 0.1, 0.5)):
        system = Scalar(s)
        layer = SafetyLayer(system, [BarrierTower(system, lambda x: x[:, 0], 1, [gamma], [Linear(a)])])
        for dt in (0.02, 0.01, 0.005):
            B, burn, K = 20000, 500, 3000
            y = torch.full((B,), (gamma * s * s / a) ** 0.25, dtype=torch.float64)
            below = 0
            with torch.no_grad():
                for k in range(burn + K):
                    rows = layer.rows(y[:, None], check=False)
                    u = -(rows.a[:, 0] / rows.b[:, 0, 0])
                    y = y + u * dt + s * math.sqrt(dt) * torch.randn(B, generator=g, dtype=torch.float64)
                    if k >= burn:
                        below += int((y < 0).sum())
                    y = y.abs()
            p = below / (B * K)
            results.append({"a": a, "gamma": gamma, "s": s, "dt": dt, "fraction_below": p})
            guess = _phi(-2 * math.sqrt(2))
            print(f"| {a:g} | {gamma:g} | {s:g} | {dt:g} | {p:.3g} | {guess:.3g} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("job", choices=["sweep", "one-period", "toy"])
    parser.add_argument("--config", default=str(ROOT / "configs/car_three_obstacles.yaml"))
    parser.add_argument("--layer", default=None, help="a saved layer to evaluate instead of the config's")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config entry")
    parser.add_argument("--z", nargs="+", default=["none", "0", "1", "2", "3", "4"])
    parser.add_argument("--form", default="one_period", choices=["one_period", "stationary"])
    parser.add_argument("--trajectories", type=int, default=1000)
    parser.add_argument("--continuations", type=int, default=100_000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    {"sweep": sweep, "one-period": one_period, "toy": toy}[args.job](args)


if __name__ == "__main__":
    main()
