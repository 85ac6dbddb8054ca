"""The command line of `train.py`: a LightningCLI around `SafetyLearner` and `EpisodeData`.

    python train.py fit                                    # the default: configs/car_three_obstacles.yaml
    python train.py fit --config configs/<name>.yaml [--model.lr 0.1 --trainer.max_steps 40 …]
    python train.py fit --config configs/<name>.yaml --ckpt_path last     # resume
    python train.py validate|test --config configs/<name>.yaml [--ckpt_path last|best|<file>]
    python train.py fit --config configs/<name>.yaml --print_config
    hdsc-train fit …                                       # the same, installed as a console script

A config has the LightningCLI sections `seed_everything`, `trainer`, `model` (the `SafetyLearner` arguments:
the layer, the task, x0, T, dt, the loss weights, …) and `data` (`EpisodeData`: episodes per step, held-out
episodes). Checkpoints go to `<trainer.default_root_dir>/checkpoints` (monitoring `val/objective`, with
`last.ckpt`), written atomically; `fit` ends by writing the learned layer `safety_layer.pt` there, from the
best validation checkpoint (`--export.weights last`: from the last step), and printing the held-out metrics
before and after; `test` writes `test_metrics.json` and prints the summary. TensorBoard
events go to `<trainer.default_root_dir>/lightning_logs`.

**Errors.** Every config value is checked before any work starts. A config or command-line error, an
unreadable file or a run that cannot progress prints one line `error: …` that names the key and what is
allowed, and exits with status 2 (1 for `TrainingStoppedError`); `--debug` shows the traceback instead.
A YAML key given twice is an error.

**User classes.** A config names a system, state function, class-K family or nominal controller by its
import path (`class: my_module.MySystem`); its module is imported from the Python path, the config file's
directory or the working directory (`hdsc_torch._config.Registry`). Built-in classes keep their bare names.

**Checkpoints.** `--ckpt_path <file>` resumes (or validates / tests) the weights of a checkpoint with the
config's and the command line's settings (a checkpoint of another structure is refused); `--ckpt_path last`
is the run's `last.ckpt` and an error where there is none, `--ckpt_path last_or_none` resumes it where it
exists and starts afresh otherwise. A resumed run is bit-identical to an uninterrupted one (the episode
order is part of the checkpoint, `EpisodeBatches`). `test` and `validate` without `--ckpt_path` say that
they measure the config's initial gains.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import torch
from pytorch_lightning.callbacks import ModelCheckpoint
from pytorch_lightning.cli import LightningCLI

from hdsc_torch._config import CONFIG_SECTIONS, ConfigError, add_search_path, read_yaml
from hdsc_torch._errors import console, run_command
from hdsc_torch._io import write_text_atomic
from hdsc_torch.experiment import summary
from hdsc_torch.layer import FILE_FORMAT
from hdsc_torch.training import (
    AtomicCheckpointIO,
    EpisodeData,
    LastCheckpoint,
    LayerExport,
    SafetyLearner,
    check_lr_schedule,
)

SUBCOMMANDS = ("fit", "validate", "test", "predict")
#: the sections of a config file (LightningCLI's)
_SECTIONS = CONFIG_SECTIONS
_SEED_MAX = 2**32 - 1  # numpy's


def default_config() -> Path:
    """The built-in default config (the three-obstacle car): shipped inside the package (`hdsc_torch/configs`,
    copied there when the wheel is built), or the checkout's `configs/` in an editable install."""
    packaged = Path(__file__).resolve().parent / "configs" / "car_three_obstacles.yaml"
    if packaged.is_file():
        return packaged
    return Path(__file__).resolve().parent.parent / "configs" / "car_three_obstacles.yaml"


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

    def _set_seed(self) -> None:
        seed = self._get(self.config, "seed_everything")
        if not isinstance(seed, bool) and not (isinstance(seed, int) and 0 <= seed <= _SEED_MAX):
            raise ConfigError(
                f"seed_everything must be an int in 0 … {_SEED_MAX} or true/false, got {seed!r}"
            )
        super()._set_seed()

    def _parse_ckpt_path(self) -> None:
        """Check a checkpoint file before any work (readable, a training checkpoint); unlike LightningCLI's
        default, its saved hyperparameters do not replace the config's and the command line's."""
        if not self.config.get("subcommand"):
            return
        ckpt_path = self.config[self.config.subcommand].get("ckpt_path")
        if ckpt_path in (None, "last", "best", "hpc", "registry", "last_or_none"):
            return
        path = Path(ckpt_path)
        if not path.is_file():
            raise ConfigError(f"--ckpt_path: no checkpoint file at {path} (or give last, last_or_none, best)")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise ConfigError(
                f"--ckpt_path {path} is not a readable checkpoint (truncated or not a torch file: "
                f"{type(err).__name__})"
            ) from None
        if isinstance(ckpt, dict) and ckpt.get("format") == FILE_FORMAT:
            raise ConfigError(
                f"--ckpt_path {path} is a safety-layer file, not a training checkpoint: evaluate it with "
                "`hdsc-evaluate --config … --layer` or load it with hdsc_torch.load_safety_layer"
            )
        if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
            raise ConfigError(f"--ckpt_path {path} is not a training checkpoint (it holds no state_dict)")

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        root = config.trainer.default_root_dir or "runs"
        if config.checkpoint.dirpath is None:  # independent of the logger's version: `--ckpt_path last`
            config.checkpoint.dirpath = str(Path(root) / "checkpoints")
        if not self.subcommand:
            return
        if self.subcommand == "fit":  # before the held-out evaluation that precedes the first step
            check_lr_schedule(config.model.get("lr_schedule", "constant"), config.trainer.max_steps)
        last = Path(config.checkpoint.dirpath) / "last.ckpt"
        if config.ckpt_path == "last_or_none":
            config.ckpt_path = "last" if last.is_file() else None
        elif config.ckpt_path == "last" and not last.is_file():
            raise ConfigError(
                f"--ckpt_path last: there is no {last} to resume (use --ckpt_path last_or_none to start "
                "afresh where there is none)"
            )
        if config.ckpt_path == "last":
            self._parse_ckpt_path_file(last)
        if self.subcommand in ("validate", "test") and config.ckpt_path is None:
            print(
                f"{self.subcommand}: no --ckpt_path given, so this measures the config's initial gains, "
                "not a trained layer",
                file=sys.stderr,
            )

    def _parse_ckpt_path_file(self, path: Path) -> None:
        saved = self.config[self.subcommand].ckpt_path
        self.config[self.subcommand].ckpt_path = str(path)
        try:
            self._parse_ckpt_path()
        finally:
            self.config[self.subcommand].ckpt_path = saved

    def instantiate_trainer(self, **kwargs):
        """The trainer, checkpoints written atomically (`AtomicCheckpointIO`) unless plugins are given."""
        kwargs.setdefault("plugins", [AtomicCheckpointIO()])
        return super().instantiate_trainer(**kwargs)

    def after_test(self) -> None:
        metrics = getattr(self.model, "test_metrics", None)
        if metrics is None or not self.trainer.is_global_zero:
            return
        metrics = metrics.replace(name=_name(self), wall_seconds=metrics.wall_seconds or 0.0)
        out = Path(self.trainer.log_dir or ".") / "test_metrics.json"
        write_text_atomic(out, json.dumps(metrics.to_dict(), indent=2) + "\n")
        print(summary(metrics))
        print(f"test metrics written to {out}")


def _name(cli: SafetyCLI) -> str:
    config = cli.config[cli.subcommand]
    paths = config.get("config") or []
    return Path(str(paths[-1])).stem if paths else "experiment"


def _config_files(args: list[str]) -> list[Path]:
    files = []
    for i, a in enumerate(args):
        if a == "--config" and i + 1 < len(args):
            files.append(Path(args[i + 1]))
        elif a.startswith("--config="):
            files.append(Path(a.partition("=")[2]))
    return files


def _check_config_file(path: Path) -> None:
    """A config file must exist and hold a mapping of the known sections, with no key given twice."""
    config = read_yaml(path)
    if not isinstance(config, dict):
        shown = "empty" if config is None else f"a {type(config).__name__}"
        raise ConfigError(
            f"--config {path} must hold a mapping of the sections {sorted(_SECTIONS)}; it is {shown}"
        )
    unknown = sorted(set(config) - _SECTIONS)
    if unknown:
        raise ConfigError(
            f"--config {path} has unknown section {unknown[0]!r}; the sections are {sorted(_SECTIONS)}"
        )


def main(argv: list[str] | None = None) -> SafetyCLI:
    """Run the CLI on `argv` (default: the command line); with a subcommand and no `--config`, the built-in
    default config is used. Errors print one line and exit (module docstring); `--debug` re-raises them."""
    args = list(sys.argv[1:] if argv is None else argv)
    return run_command(lambda a: _run(a, from_command_line=argv is None), args, _prog(args))


def _prog(args: list[str]) -> str:
    return "train.py " + args[0] if args and args[0] in SUBCOMMANDS else "train.py"


def _run(args: list[str], from_command_line: bool) -> SafetyCLI:
    configured = _config_files(args)
    helping = "--help" in args or "-h" in args
    if args and args[0] in SUBCOMMANDS and not configured and not helping:
        args[1:1] = ["--config", str(default_config())]
        configured = [default_config()]
    for path in configured:
        _check_config_file(path)
        add_search_path(path.parent)
    add_search_path(os.getcwd())
    if from_command_line:  # LightningCLI reads sys.argv itself
        sys.argv[1:] = args
    with warnings.catch_warnings():  # called from Python with argv, the process's own sys.argv is not ours
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        return SafetyCLI(
            SafetyLearner,
            EpisodeData,
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
            # parse errors raise (one line in `main`) instead of printing the whole usage
            parser_kwargs={"exit_on_error": False, **{c: {"exit_on_error": False} for c in SUBCOMMANDS}},
            args=None if from_command_line else args,
        )


#: the `hdsc-train` console script
run = console(main)
