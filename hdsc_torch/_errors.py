"""How the command lines (`train.py`, `hdsc-evaluate`, `hdsc-compare`) report an error: one line that names
the key and what is allowed, and an exit status, instead of a traceback (which `--debug` shows)."""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

#: exit status of a config, option or input error; a run that stopped (`TrainingStoppedError`) exits 1
USAGE_ERROR = 2


def run_command(fn: Callable[[list[str]], T], argv: list[str] | None, prog: str) -> T:
    """`fn(args)` with `args` = argv (default: the command line) less `--debug`; its errors as one line on
    stderr and `SystemExit` (module docstring), or re-raised with `--debug`."""
    from hdsc_torch._config import ConfigError
    from hdsc_torch.towers import DomainError, RelativeDegreeError
    from hdsc_torch.training import TrainingStoppedError

    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    try:
        return fn(args)
    except Exception as err:
        if debug:
            raise
        if isinstance(err, argparse.ArgumentError):  # jsonargparse: an unknown option, a wrong type
            lines = str(err).strip().splitlines()
            shown = "\n".join(lines[:6]) + ("\n  …" if len(lines) > 6 else "")
            message, status = f"{shown}\n  (`{prog} --help` lists the options)", USAGE_ERROR
        elif isinstance(err, TrainingStoppedError):
            message, status = str(err), 1
        elif isinstance(
            err, ConfigError | DomainError | RelativeDegreeError | FileNotFoundError | ImportError
        ):
            message, status = str(err), USAGE_ERROR
        elif isinstance(err, ValueError):  # a check of a user class, a layer file, an admissibility test
            where = traceback.extract_tb(err.__traceback__)[-1]
            message = f"{err}\n  (raised in {Path(where.filename).name}:{where.lineno}; --debug shows where)"
            status = USAGE_ERROR
        else:
            raise
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(status) from None


def console(main: Callable[..., Any]) -> Callable[[], None]:
    """A console-script entry point for `main`: its return value is not an exit status."""

    def entry() -> None:
        main()

    entry.__doc__ = f"The console script of `{main.__module__}.{main.__name__}`."
    return entry
