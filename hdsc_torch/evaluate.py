"""Evaluate a configured (or learned) safety layer in closed loop on held-out episodes, without training.

    python -m hdsc_torch.evaluate --config configs/car_three_obstacles.yaml
    python -m hdsc_torch.evaluate --config configs/car_three_obstacles.yaml \
        --layer runs/car_three_obstacles/checkpoints/safety_layer.pt
    python -m hdsc_torch.evaluate --config configs/car_single_obstacle.yaml --set model.layer.lyapunov.d=-2.0
    hdsc-evaluate --config … (the same, installed as a console script)

It rolls out `--trajectories` held-out test episodes (default `data.test_episodes`, else 1,000; from
x0, each with its own Brownian path) and prints safety and task figures side by side; `--output` (default
`runs/<config stem>/evaluate`) receives metrics.json, safety_layer.pt, trajectories.png and TensorBoard
events. `--set KEY=VALUE` changes a config entry by its dotted path (VALUE is YAML; repeatable).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import yaml

from hdsc_torch.experiment import Experiment, load_config, set_dotted, summary, write_outputs
from hdsc_torch.layer import load_safety_layer


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        prog="hdsc-evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", type=Path, required=True, help="YAML config (its model section)")
    parser.add_argument("--layer", type=Path, help="a saved safety layer to evaluate instead of the config's")
    parser.add_argument("--trajectories", type=int, help="held-out episodes (default data.test_episodes)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config entry"
    )
    parser.add_argument("--output", type=Path, help="output directory (default runs/<config stem>/evaluate)")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set must be KEY=VALUE, got {item!r}")
        set_dotted(config, key, yaml.safe_load(value))
    layer = None if args.layer is None else load_safety_layer(args.layer)
    experiment = Experiment.from_config(config, layer)
    n = args.trajectories or (config.get("data") or {}).get("test_episodes", 1000)
    roll, metrics = experiment.held_out(n, progress=None)
    metrics = {"name": args.config.stem, **metrics}
    output = args.output or Path("runs") / args.config.stem / "evaluate"
    write_outputs(output, experiment, roll, metrics)
    print(summary(metrics))
    print(f"results written to {output}/")
    return metrics


if __name__ == "__main__":
    main()
