"""Plain-data descriptions of the user-extensible classes, and the check of option strings.

Each system, state function or class-K family is described as `{"class": name, "kwargs": {...}}`: its
constructor's keyword arguments, read back from the attributes of the same names. Classes register
themselves by name when defined, so a description is rebuilt without executing code from the data (a user
class must be imported first).

Option strings (`"barrier"`/`"lyapunov"`, `"exact"`/`"qpth"`, `"elastic"`/`"strict"`, …) are `Literal`
aliases next to the code they select; `check_option` is the one place that checks a value against one.
"""

from __future__ import annotations

import inspect
from typing import Any, ClassVar, get_args

import torch


def check_option(name: str, value: Any, options: Any) -> None:
    """Raise ValueError unless `value` is one of the strings of the `Literal` alias `options`."""
    allowed = get_args(options)
    if value not in allowed:
        listed = " or ".join(repr(a) for a in allowed)
        raise ValueError(f"{name} must be {listed}, got {value!r}")


def check_keys(
    what: str, config: Any, known: set[str] | frozenset[str], required: tuple[str, ...] = ()
) -> None:
    """Raise ValueError unless `config` is a mapping whose keys are all in `known` and include `required`.

    A misspelt key (`trajectoriess: 5`) is an error that names it, never silently ignored.
    """
    if not isinstance(config, dict):
        raise ValueError(f"{what} must be a mapping, got {type(config).__name__}")
    unknown = sorted(set(config) - set(known))
    if unknown:
        raise ValueError(f"{what} has unknown key {unknown[0]!r}; the keys are {sorted(known)}")
    missing = [k for k in required if k not in config]
    if missing:
        raise ValueError(f"{what} must have the key {missing[0]!r}")


def init_kwargs(obj: Any) -> dict[str, Any]:
    """The constructor keyword arguments of `obj`, from its attributes of the same names, as plain data."""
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
    """Classes of one kind by name; `build` rebuilds an instance from its description."""

    def __init__(self, kind: str):
        self.kind = kind
        self._classes: dict[str, type] = {}

    def register(self, cls: type) -> None:
        self._classes[cls.__name__] = cls

    def build(self, config: dict[str, Any], **extra: Any) -> Any:
        check_keys(self.kind, config, {"class", "kwargs"}, required=("class",))
        name = config["class"]
        if name not in self._classes:
            raise ValueError(
                f"{self.kind} must be one of {sorted(self._classes)}, got {name!r} "
                "(import the module that defines a user class before loading)"
            )
        kwargs = config.get("kwargs") or {}
        if not isinstance(kwargs, dict):
            raise ValueError(f"{self.kind} {name}: kwargs must be a mapping, got {type(kwargs).__name__}")
        cls = self._classes[name]
        params = inspect.signature(cls.__init__).parameters
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            known = {k for k in params if k != "self"} - set(extra)
            check_keys(f"{self.kind} {name} kwargs", kwargs, known)
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in kwargs.items()}
        return cls(**kwargs, **extra)


class Described:
    """Mixin of the user-extensible classes: every subclass registers by name in its family's `_registry`
    (the class that sets `_registry` is the family's base and is not registered), and `config` describes an
    instance as `{"class": name, "kwargs": init_kwargs(self)}`."""

    _registry: ClassVar[Registry]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "_registry" not in cls.__dict__:
            cls._registry.register(cls)

    def config(self) -> dict[str, Any]:
        return {"class": type(self).__name__, "kwargs": init_kwargs(self)}
