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

Violations are always counted against the config's barriers (the world's obstacles), also with `--layer`:
a layer for another system is an error, and one whose barriers or model constants differ from the
config's is evaluated with a warning that says so. metrics.json records which barriers were counted.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path
from typing import Any

import yaml

from hdsc_torch._config import ConfigError
from hdsc_torch._errors import console, run_command
from hdsc_torch.experiment import Experiment, load_config, set_dotted, summary, write_outputs
from hdsc_torch.functions import StateFunction, build_function
from hdsc_torch.layer import SafetyLayer, load_safety_layer
from hdsc_torch.metrics import ClosedLoopMetrics
from hdsc_torch.systems.base import ControlAffineSDE, build_system


def _world(config: dict[str, Any]) -> tuple[ControlAffineSDE, list[StateFunction]]:
    """The config's system and barrier functions h_j (the world's obstacles), against which a layer file is
    measured; built before the file is loaded, so that the user modules the config names are imported."""
    section = config["model"].get("layer") or {}
    system = build_system(section.get("system") or {})
    world = [build_function(entry["function"]) for entry in section.get("barriers") or []]
    for h in world:
        h.check_state_dim(system.state_dim)
    return system, world


def _check_world(
    path: Path, layer: SafetyLayer, system: ControlAffineSDE, world: list[StateFunction]
) -> None:
    """The layer must be for the config's system class (else a ConfigError); where its model's constants or
    its barriers differ from the config's, a warning says so (the layer still acts on its own model, and
    violations are counted against the config's barriers)."""
    mine, theirs = layer.system.config(), system.config()
    if mine["class"] != theirs["class"]:
        raise ConfigError(
            f"--layer {path} is a layer for the system {mine['class']}, but the config's system is "
            f"{theirs['class']}: evaluate it with a config of its own system"
        )
    if mine != theirs:
        warnings.warn(
            f"--layer {path}: its system's constants {mine['kwargs']} differ from the config's "
            f"{theirs['kwargs']}; the closed loop runs the layer's model",
            stacklevel=2,
        )
    ours = [t.function.config() for t in layer.barriers]
    if ours != [h.config() for h in world]:
        warnings.warn(
            f"--layer {path}: its {len(ours)} barrier function(s) differ from the config's {len(world)}; "
            "violations are counted against the config's barriers",
            stacklevel=2,
        )


def main(argv: list[str] | None = None) -> ClosedLoopMetrics:
    """Run `hdsc-evaluate` on `argv` (default: the command line); one-line errors (`--debug`: traceback)."""
    return run_command(_main, argv, "hdsc-evaluate")


def _main(argv: list[str]) -> ClosedLoopMetrics:
    parser = argparse.ArgumentParser(
        prog="hdsc-evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", type=Path, required=True, help="YAML config (its model section)")
    parser.add_argument("--layer", type=Path, help="a saved safety layer to evaluate instead of the config's")
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import this module before loading --layer (a user class the file names; repeatable)",
    )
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
    if args.layer is None:
        experiment = Experiment.from_config(config)
        monitor = [t.function for t in experiment.layer.barriers]
    else:
        system, monitor = _world(config)
        layer = load_safety_layer(args.layer, modules=args.imports)
        _check_world(args.layer, layer, system, monitor)
        experiment = Experiment.from_config(config, layer)
    n = args.trajectories
    if n is None:
        n = (config.get("data") or {}).get("test_episodes", 1000)
    roll, metrics = experiment.held_out(n, progress=None, monitor=monitor)
    metrics = metrics.replace(
        name=args.config.stem,
        layer=str(args.layer) if args.layer else "the config's",
        violations_counted_against=tuple(f.config() for f in monitor),
    )
    output = args.output or Path("runs") / args.config.stem / "evaluate"
    write_outputs(output, experiment, roll, metrics)
    print(summary(metrics))
    print(f"results written to {output}/")
    return metrics


#: the `hdsc-evaluate` console script
run = console(main)

if __name__ == "__main__":
    main()
