"""Plain-data descriptions of the user-extensible classes (systems, state functions, class-K families).

Each such object is described as ``{"class": name, "kwargs": {...}}``: its constructor's keyword arguments,
read back from the attributes of the same names. Classes register themselves by name when defined, so a
description is rebuilt without executing code from the data (a user class must be imported first).
"""

from __future__ import annotations

import inspect
from typing import Any

import torch


def init_kwargs(obj: Any) -> dict[str, Any]:
    """The constructor keyword arguments of ``obj``, from its attributes of the same names, as plain data."""
    kwargs = {}
    for name, param in inspect.signature(type(obj).__init__).parameters.items():
        if name == "self" or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
            continue
        if not hasattr(obj, name):
            raise ValueError(
                f"{type(obj).__name__}: constructor argument {name!r} is not stored as an attribute; "
                f"store it as self.{name} so that the object can be saved"
            )
        kwargs[name] = _plain(getattr(obj, name))
    return kwargs


def _plain(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, torch.Tensor):
        return value.tolist()
    return value


class Registry:
    """Classes of one kind by name; :meth:`build` rebuilds an instance from its description."""

    def __init__(self, kind: str):
        self.kind = kind
        self._classes: dict[str, type] = {}

    def register(self, cls: type) -> None:
        self._classes[cls.__name__] = cls

    def build(self, config: dict[str, Any], **extra: Any) -> Any:
        name = config.get("class") if isinstance(config, dict) else None
        if name not in self._classes:
            raise ValueError(
                f"unknown {self.kind} {name!r}; known: {sorted(self._classes)} "
                "(import the module that defines a user class before loading)"
            )
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in config.get("kwargs", {}).items()}
        return self._classes[name](**kwargs, **extra)
