"""The command line of `train.py`: a LightningCLI around `SafetyLearner` and `EpisodeData`.

    python train.py fit                                    # the default: configs/car_three_obstacles.yaml
    python train.py fit --config configs/<name>.yaml [--model.lr 0.1 --trainer.max_steps 40 …]
    python train.py fit --config configs/<name>.yaml --ckpt_path last     # resume
    python train.py validate|test --config configs/<name>.yaml [--ckpt_path last|best|<file>]
    python train.py fit --config configs/<name>.yaml --print_config

A config has the LightningCLI sections `seed_everything`, `trainer`, `model` (the `SafetyLearner` arguments:
the layer, the task, x0, T, dt, the loss weights, …) and `data` (`EpisodeData`: episodes per step, held-out
episodes). Checkpoints go to `<trainer.default_root_dir>/checkpoints` (monitoring `val/objective`, with
`last.ckpt`), written atomically; `fit` ends by writing the learned layer `safety_layer.pt` there, from the
best validation checkpoint (`--export.weights last`: from the last step), and printing the held-out metrics
before and after; `test` writes `test_metrics.json` and prints the summary. TensorBoard
events go to `<trainer.default_root_dir>/lightning_logs`.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

from pytorch_lightning.callbacks import ModelCheckpoint
from pytorch_lightning.cli import LightningCLI

from hdsc_torch._io import write_text_atomic
from hdsc_torch.experiment import summary
from hdsc_torch.training import AtomicCheckpointIO, EpisodeData, LastCheckpoint, LayerExport, SafetyLearner

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "car_three_obstacles.yaml"
SUBCOMMANDS = ("fit", "validate", "test", "predict")


class SafetyCLI(LightningCLI):
    """LightningCLI with the checkpoint policy and the layer export built in (`checkpoint.*` overridable)."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults(
            {
                "checkpoint.monitor": "val/objective",
                "checkpoint.mode": "min",
                "checkpoint.save_last": False,  # last.ckpt: `LastCheckpoint` (always the latest step)
                "checkpoint.filename": "step{step}",
                "checkpoint.auto_insert_metric_name": False,
            }
        )
        parser.add_lightning_class_args(LayerExport, "export")
        parser.add_lightning_class_args(LastCheckpoint, "last_checkpoint")
        parser.link_arguments("seed_everything", "model.seed")

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        if (
            config.checkpoint.dirpath is None
        ):  # independent of the logger's version: `--ckpt_path last` finds it
            root = config.trainer.default_root_dir or "runs"
            config.checkpoint.dirpath = str(Path(root) / "checkpoints")

    def instantiate_trainer(self, **kwargs):
        """The trainer, checkpoints written atomically (`AtomicCheckpointIO`) unless plugins are given."""
        kwargs.setdefault("plugins", [AtomicCheckpointIO()])
        return super().instantiate_trainer(**kwargs)

    def after_test(self) -> None:
        metrics = getattr(self.model, "test_metrics", None)
        if metrics is None or not self.trainer.is_global_zero:
            return
        metrics = {"name": _name(self), **metrics}
        metrics.setdefault("wall_seconds", 0.0)
        out = Path(self.trainer.log_dir or ".") / "test_metrics.json"
        write_text_atomic(out, json.dumps(metrics, indent=2) + "\n")
        print(summary(metrics))
        print(f"test metrics written to {out}")


def _name(cli: SafetyCLI) -> str:
    config = cli.config[cli.subcommand]
    paths = config.get("config") or []
    return Path(str(paths[-1])).stem if paths else "experiment"


def main(argv: list[str] | None = None) -> SafetyCLI:
    """Run the CLI on `argv` (default: the command line); with a subcommand and no `--config`, the default
    config is used."""
    args = list(sys.argv[1:] if argv is None else argv)
    configured = any(a == "--config" or a.startswith("--config=") for a in args)
    helping = "--help" in args or "-h" in args
    if args and args[0] in SUBCOMMANDS and not configured and not helping:
        args[1:1] = ["--config", str(DEFAULT_CONFIG)]
    if argv is None:  # LightningCLI reads sys.argv itself
        sys.argv[1:] = args
    with warnings.catch_warnings():  # called from Python with argv, the process's own sys.argv is not ours
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        return SafetyCLI(
            SafetyLearner,
            EpisodeData,
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
            args=None if argv is None else args,
        )
