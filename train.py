"""hdsc_torch command line: run an experiment from a YAML config.

    python train.py                                  # the built-in default: configs/car_single_obstacle.yaml
    python train.py --config configs/car_three_obstacles.yaml --trajectories 1000

Learning the gains through rollouts is a later milestone; today the job builds the configured safety
layer, rolls it out in closed loop (Euler–Maruyama, batched) and reports the violation rate with a 95 %
Clopper–Pearson interval, the Brownian-bridge-corrected rate and the final distance to the goal. Results go
to ``runs/<name>/`` (metrics.json, safety_layer.pt, TensorBoard events).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hdsc_torch.experiment import load_config, run_closed_loop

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
    sim = config.setdefault("simulation", {})
    if args.trajectories is not None:
        sim["trajectories"] = args.trajectories
    if args.T is not None:
        sim["T"] = args.T
    output = args.output or Path(config.get("output", {}).get("dir", Path("runs") / config["name"]))
    metrics = run_closed_loop(config, output)
    print(json.dumps(metrics, indent=2))
    print(f"results written to {output}/")
    return metrics


if __name__ == "__main__":
    main()
