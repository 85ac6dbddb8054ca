"""hdsc_torch command line: run a closed-loop experiment from a YAML config.

    python train.py                                  # the built-in default: configs/car_single_obstacle.yaml
    python train.py --config configs/car_three_obstacles.yaml --trajectories 1000

Learning the gains through rollouts is a later milestone; today the job builds the configured safety
layer (and nominal controller, for a safety filter), rolls it out in closed loop (one QP per control period,
the SDE sub-stepped within it) and reports safety and task figures side by side: violations with a 95 %
Clopper–Pearson interval and the Brownian-bridge-corrected rate, goal reached with its interval, time to
goal, final distance, recovery / infeasible / off-Lyapunov-domain step rates and control effort. Results go
to `runs/<name>/` (metrics.json, safety_layer.pt, TensorBoard events).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hdsc_torch.experiment import Experiment, load_config, summary, write_outputs

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "car_single_obstacle.yaml"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="YAML experiment config")
    parser.add_argument("--trajectories", type=int, help="override simulation.trajectories")
    parser.add_argument("--T", type=float, help="override simulation.T (seconds)")
    parser.add_argument("--output", type=Path, help="output directory (default runs/<name>)")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    sim = config["simulation"]
    if args.trajectories is not None:
        sim["trajectories"] = args.trajectories
    if args.T is not None:
        sim["T"] = args.T
    experiment = Experiment.from_config(config)
    roll, metrics = experiment.run()
    output = args.output or Path((config.get("output") or {}).get("dir", Path("runs") / experiment.name))
    write_outputs(output, experiment, roll, metrics)
    print(summary(metrics))
    print(f"results written to {output}/")
    return metrics


if __name__ == "__main__":
    main()
