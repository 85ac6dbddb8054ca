"""A small grid sweep of config values, each point rolled out and measured like `train.py` does.

    python scripts/sweep.py --config configs/car_single_obstacle.yaml --trajectories 200 \
        --grid model.layer.lyapunov.decay=0,0.1,0.2 --grid "model.layer.barriers.*.gamma=[1,1],[10,10]"

A `--grid KEY=V1,V2,…` names a config entry by its dotted path (`*` stands for every element of a list, e.g.
every barrier tower) and its values (YAML, separated by commas outside brackets). Every combination is run
on the same held-out episodes (`Experiment.held_out`: the config's seed, each episode its own Brownian
path) with the given number of trajectories; the table (Markdown, on standard output) gives
collisions and goal reached with 95 % Clopper–Pearson intervals, time to goal, final distance and the
recovery, infeasible and off-Lyapunov-domain step rates, best first (no collision, then most goals reached).
Combinations whose x0 lies outside a tower's domain are listed as inadmissible.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import sys
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without installing

from hdsc_torch.experiment import Experiment, load_config, set_dotted


def parse_grid(spec: str) -> tuple[str, list[Any]]:
    key, _, values = spec.partition("=")
    parts, depth, current = [], 0, ""
    for ch in values:
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    parts.append(current)
    return key.strip(), [yaml.safe_load(p) for p in parts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--trajectories", type=int, default=200)
    ap.add_argument("--grid", action="append", default=[], help="KEY=V1,V2,… (repeatable)")
    args = ap.parse_args()
    base = load_config(args.config)
    grids = [parse_grid(g) for g in args.grid]
    keys = [k for k, _ in grids]
    rows = []
    for values in itertools.product(*(v for _, v in grids)):
        config = copy.deepcopy(base)
        for k, v in zip(keys, values, strict=True):
            set_dotted(config, k, v)
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(keys, values, strict=True))
        try:
            experiment = Experiment.from_config(config)
        except ValueError as err:
            rows.append((label, None, str(err).split(": ", 1)[-1][:80]))
            print(f"{label}: inadmissible", file=sys.stderr)
            continue
        _, m = experiment.held_out(args.trajectories)
        rows.append((label, m, ""))
        print(
            f"{label}: {m.violations.count} collisions, {m.goal_reached.count} reached",
            file=sys.stderr,
        )

    def order(row):
        m = row[1]
        if m is None:
            return (2, 0.0)
        return (0 if m.violations.count == 0 else 1, -m.goal_reached.rate)

    rows.sort(key=order)
    n = args.trajectories
    print(f"{args.config} · {n} held-out trajectories per point · seed {base.get('seed_everything', 0)}\n")
    print(
        "| values | collisions (95 % CI) | goal reached (95 % CI) | time to goal | final distance | recovery "
        "| infeasible | off-Lyapunov |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for label, m, note in rows:
        if m is None:
            print(f"| {label} | inadmissible: {note} | | | | | | |")
            continue
        v, g = m.violations, m.goal_reached
        t = m.time_to_goal.mean
        r = m.step_rates.rates() if m.step_rates else {}
        print(
            f"| {label} | {v.count}/{n} ({100 * v.ci95_high:.1f} %) | {g.count}/{n} "
            f"({100 * g.ci95_low:.1f}–{100 * g.ci95_high:.1f} %) | {'—' if t is None else f'{t:.2f} s'} | "
            f"{m.final_distance.mean:.2f} ± {m.final_distance.std:.2f} | "
            f"{100 * r.get('recovery', 0):.2f} % | {100 * r.get('infeasible', 0):.2f} % | "
            f"{100 * r.get('off_lyapunov_domain', 0):.2f} % |"
        )


if __name__ == "__main__":
    main()
