"""Running a command line's `main` in the test process (`train.py`, `hdsc-evaluate`): a separate Python
process would cost about 7 s of imports (torch, Lightning) before any work."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def run_cli(main: Callable[[list[str]], Any], argv: list[str], capsys) -> tuple[int, str]:
    """`main(argv)` in this process: (its exit status, 0 if it returned; what it wrote to standard error)."""
    capsys.readouterr()
    try:
        main(argv)
        status = 0
    except SystemExit as stop:
        status = int(stop.code or 0)
    return status, capsys.readouterr().err
