"""Compare controllers on one experiment: N held-out rollouts each, one metrics table, the paper's figures.

    python -m hdsc_torch.compare --suite configs/compare/car_three_obstacles.yaml
    hdsc-compare --suite configs/compare/elastic_pendulum.yaml --trajectories 100 --output runs/compare/p

A *suite* (YAML) names a base experiment config and the controllers to compare on it:

    experiment: ../car_three_obstacles.yaml      # relative to the suite file
    trajectories: 1000                           # N per controller (overridden by --trajectories)
    controllers:
      - name: clf                                # file-safe name
        label: CLF only                          # table and legend label
        set: {model.layer.barriers: []}          # dotted overrides of the base config (YAML values)
      - name: learned
        label: HD-SCBF/SCLF, learned gains
        layer: ../../runs/car_three_obstacles/checkpoints/safety_layer.pt   # a saved SafetyLayer
      - name: policy
        label: learned policy + learned layer
        checkpoint: ../../runs/car_policy/checkpoints                      # a SafetyLearner checkpoint

A `checkpoint` is a `SafetyLearner` checkpoint file (mode b: the layer and its policy), or the checkpoint
directory of a `fit`, which stands for the checkpoint that fit exported (`fit_metrics.json`: the best
validation step, or last.ckpt when it exported the last step). Its dt and x0 must be the suite's; it runs
over the suite's horizon T, which may be longer than the one it was trained on.

Every controller runs the same held-out episodes (the same initial state and Brownian paths: common
random numbers, never seen in training) and is measured against the *base* config's safe sets, so that a
controller without barrier rows (CLF only) is judged by the same obstacles. Per controller the table gives
the violation rate with its 95 % Clopper–Pearson interval and the Brownian-bridge-corrected estimate, the
goal-reached rate and time to goal, the final distance (mean, σ), min over time of h, the infeasible,
recovery and off-Lyapunov-domain step rates, the mean control effort ∫‖u‖²dt and the wall time.

Outputs (`--output`, default `runs/compare/<suite stem>`), each written atomically: `metrics.csv`,
`metrics.md`, `metrics.json`, `bands.png` (mean ± σ of each goal coordinate over time, per controller) and
`samples.png` (7 sample paths per controller: x–y with the obstacles for a planar goal, else the first goal
coordinate over time with its barrier bounds), and TensorBoard events with the same figures and scalars.
"""

from __future__ import annotations

import argparse
import copy
import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from hdsc_torch._config import ConfigError, check_keys, read_yaml
from hdsc_torch._errors import console, run_command
from hdsc_torch._io import write_atomic, write_text_atomic
from hdsc_torch.experiment import Experiment, check_count, load_config, set_dotted
from hdsc_torch.layer import load_safety_layer
from hdsc_torch.metrics import ClosedLoopMetrics
from hdsc_torch.reporting import (
    Column,
    number,
    of_n,
    periods_entries,
    rate_ci,
    step_count,
    table_cells,
    to_markdown,
)
from hdsc_torch.sim import Rollout

__all__ = ["COLUMNS", "Controller", "Suite", "compare", "main", "markdown_table", "table_rows"]

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass
class Controller:
    """One entry of a suite: a base-config variant (`set`), a saved layer, or a learner checkpoint."""

    name: str
    label: str
    overrides: dict[str, Any]
    layer: Path | None = None
    checkpoint: Path | None = None


@dataclass
class Suite:
    """A base experiment config and the controllers compared on it (module docstring)."""

    path: Path
    config: dict[str, Any]
    trajectories: int
    controllers: list[Controller]

    @classmethod
    def load(cls, path: str | Path) -> Suite:
        path = Path(path)
        spec = read_yaml(path)
        if not isinstance(spec, dict):
            raise ConfigError(f"suite {path} must be a mapping, got {type(spec).__name__}")
        check_keys("suite", spec, {"experiment", "trajectories", "controllers"}, required=("experiment",))
        config = load_config(path.parent / spec["experiment"])
        n = check_count("suite.trajectories", spec.get("trajectories", 1000))
        entries = spec.get("controllers")
        if not isinstance(entries, list) or not entries:
            raise ValueError(f"suite.controllers must be a non-empty list, got {entries!r}")
        controllers, seen = [], set()
        for i, entry in enumerate(entries):
            key = f"suite.controllers[{i}]"
            if not isinstance(entry, dict):
                raise ValueError(f"{key} must be a mapping, got {type(entry).__name__}")
            check_keys(key, entry, {"name", "label", "set", "layer", "checkpoint"}, required=("name",))
            name = entry["name"]
            if not (isinstance(name, str) and _NAME.match(name)) or name in seen:
                raise ValueError(f"{key}.name must be a new name of letters, digits, _ . -, got {name!r}")
            seen.add(name)
            if entry.get("layer") and entry.get("checkpoint"):
                raise ValueError(f"{key} must give at most one of layer and checkpoint, got both")
            overrides = entry.get("set") or {}
            if not isinstance(overrides, dict):
                raise ValueError(f"{key}.set must be a mapping of dotted keys, got {overrides!r}")
            resolve = lambda p: None if p is None else (path.parent / p).resolve()  # noqa: E731
            controllers.append(
                Controller(
                    name,
                    str(entry.get("label", name)),
                    overrides,
                    resolve(entry.get("layer")),
                    resolve(entry.get("checkpoint")),
                )
            )
        return cls(path, config, n, controllers)


def exported_checkpoint(path: Path) -> Path:
    """`path` itself if it is a checkpoint file; for a fit's checkpoint directory, the checkpoint that fit
    exported (its `fit_metrics.json`: `weights.checkpoint`, or last.ckpt when it exported the last step)."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    record = path / "fit_metrics.json"
    if not record.is_file():
        raise FileNotFoundError(
            f"checkpoint directory {path} has no fit_metrics.json (written at the end of `fit`): name a "
            "checkpoint file instead"
        )
    chosen = json.loads(record.read_text())["weights"]["checkpoint"]
    found = path / (Path(chosen).name if chosen else "last.ckpt")
    if not found.is_file():
        raise FileNotFoundError(f"{record} names the checkpoint {found}, which does not exist")
    return found


def build_experiment(suite: Suite, controller: Controller) -> Experiment:
    """The controller's closed loop: the base config with its overrides, its layer or its checkpoint."""
    if controller.checkpoint is not None:
        from hdsc_torch.training import SafetyLearner

        path = exported_checkpoint(controller.checkpoint)
        learner = SafetyLearner.load_from_checkpoint(path, map_location="cpu")
        experiment = learner.experiment
        base = Experiment.from_config(suite.config)
        if experiment.dt != base.dt or not torch.equal(experiment.x0, base.x0):
            raise ValueError(
                f"{controller.name}: the checkpoint's dt and x0 must be the suite's "
                f"({base.dt}, {base.x0.tolist()}), got ({experiment.dt}, {experiment.x0.tolist()})"
            )
        experiment.set_horizon(base.T)
        experiment.seed = base.seed
        return experiment.eval()
    config = copy.deepcopy(suite.config)
    for key, value in controller.overrides.items():
        set_dotted(config, key, value)
    layer = None
    if controller.layer is not None:
        if not controller.layer.is_file():
            raise FileNotFoundError(f"{controller.name}: layer file {controller.layer} does not exist")
        layer = load_safety_layer(controller.layer)
    return Experiment.from_config(config, layer)


def compare(
    suite: Suite, trajectories: int | None = None, *, progress: bool | None = None, batch: int = 250
) -> tuple[dict[str, Rollout], dict[str, ClosedLoopMetrics], Experiment]:
    """Roll every controller out on the same held-out episodes; returns the rollouts and metrics by
    controller name, and the base experiment (whose safe sets measured them). `batch`: episodes rolled out
    together (`Experiment.held_out`); each episode's start and noise depend on its id only, so it changes
    the wall time, not the episodes."""
    from tqdm.auto import tqdm

    n = check_count("trajectories", trajectories or suite.trajectories)
    base = Experiment.from_config(suite.config)
    monitor = [t.function for t in base.layer.barriers]
    rolls, metrics = {}, {}
    bar = tqdm(suite.controllers, desc="controllers", unit="controller", disable=progress is False)
    for controller in bar:
        bar.set_postfix_str(controller.label)
        experiment = build_experiment(suite, controller)
        with torch.no_grad():
            roll, m = experiment.held_out(n, batch, progress=progress, monitor=monitor)
        rolls[controller.name] = roll
        metrics[controller.name] = m.replace(label=controller.label)
    return rolls, metrics, base


#: the comparison table's columns, after the controller's label (`hdsc_torch.reporting.table_cells`)
COLUMNS = [
    Column("violations", lambda m: of_n(m.violations)),
    Column("violation rate (95 % CI)", lambda m: rate_ci(m.violations)),
    Column("bridge-corrected rate", lambda m: number(m.bridge_corrected_violation_rate, ".2e")),
    Column("goal reached (95 % CI)", lambda m: f"{of_n(m.goal_reached)} ({rate_ci(m.goal_reached)})"),
    Column(
        "at the goal at T (95 % CI)",
        lambda m: "—" if m.at_goal_at_T is None else f"{of_n(m.at_goal_at_T)} ({rate_ci(m.at_goal_at_T)})",
    ),
    Column("time to goal (s)", lambda m: number(m.time_to_goal.mean, ".2f")),
    Column("final distance", lambda m: f"{m.final_distance.mean:.3f} ± {m.final_distance.std:.3f}"),
    Column(
        "min h (worst)", lambda m: ", ".join(f"{v:.3g}" for v in (m.min_h.worst if m.min_h else ())) or "—"
    ),
    # periods spent in the event / its entries (new excursions), of the running periods
    Column("infeasible periods / entries", lambda m: periods_entries(m, "infeasible")),
    Column("recovery periods / entries", lambda m: periods_entries(m, "recovery")),
    Column("off-Lyapunov-domain steps", lambda m: step_count(m, "off_lyapunov_domain")),
    Column("effort ∫‖u‖²dt", lambda m: f"{m.control_effort.mean:.3g}"),
    Column("wall (s)", lambda m: f"{m.wall_seconds:.1f}"),
]


def table_rows(metrics: dict[str, ClosedLoopMetrics]) -> list[list[str]]:
    """The header and one row per controller (labelled by its `label`, else its name), as strings."""
    rows = [(name if m.label is None else m.label, m) for name, m in metrics.items()]
    return table_cells(rows, COLUMNS, "controller")


def markdown_table(metrics: dict[str, ClosedLoopMetrics]) -> str:
    """The metrics table in Markdown."""
    return to_markdown(table_rows(metrics)) + "\n"


def write_results(
    output: str | Path,
    suite: Suite,
    rolls: dict[str, Rollout],
    metrics: dict[str, ClosedLoopMetrics],
    base: Experiment,
) -> None:
    """metrics.csv / .md / .json, bands.png, samples.png and TensorBoard events under `output`."""
    from torch.utils.tensorboard import SummaryWriter

    from hdsc_torch.figures import band_figure, samples_figure
    from hdsc_torch.reporting import scalars

    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    csv.writer(buffer).writerows(table_rows(metrics))
    write_text_atomic(out / "metrics.csv", buffer.getvalue())
    write_text_atomic(out / "metrics.md", markdown_table(metrics))
    record = {"suite": str(suite.path), "controllers": {k: m.to_dict() for k, m in metrics.items()}}
    write_text_atomic(out / "metrics.json", json.dumps(record, indent=2) + "\n")
    labels = {name: metrics[name].label for name in rolls}
    figures = {
        "bands": band_figure(rolls, labels, base.goal, base.layer.system),
        "samples": samples_figure(rolls, labels, base.goal, base.layer),
    }
    for name, fig in figures.items():
        write_atomic(out / f"{name}.png", lambda fh, fig=fig: fig.savefig(fh, format="png", dpi=110))
    with SummaryWriter(log_dir=str(out / "tensorboard")) as writer:
        for name, m in metrics.items():
            for key, value in scalars(m):
                writer.add_scalar(f"{name}/{key}", value, 0)
        for name, fig in figures.items():
            writer.add_figure(f"compare/{name}", fig, 0)


def main(argv: list[str] | None = None) -> dict[str, ClosedLoopMetrics]:
    """Run `hdsc-compare` on `argv` (default: the command line); one-line errors (`--debug`: traceback)."""
    return run_command(_main, argv, "hdsc-compare")


def _main(argv: list[str]) -> dict[str, ClosedLoopMetrics]:
    parser = argparse.ArgumentParser(
        prog="hdsc-compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", type=Path, required=True, help="the suite YAML (module docstring)")
    parser.add_argument("--trajectories", type=int, help="held-out episodes per controller")
    parser.add_argument("--output", type=Path, help="output directory (default runs/compare/<suite stem>)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    suite = Suite.load(args.suite)
    rolls, metrics, base = compare(suite, args.trajectories, progress=False if args.no_progress else None)
    output = args.output or Path("runs") / "compare" / args.suite.stem
    write_results(output, suite, rolls, metrics, base)
    print(markdown_table(metrics))
    print(f"results written to {output}/")
    return metrics


#: the `hdsc-compare` console script
run = console(main)

if __name__ == "__main__":
    main()
