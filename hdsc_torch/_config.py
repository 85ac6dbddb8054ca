"""Plain-data descriptions of the user-extensible classes, and the check of option strings.

Each system, state function, class-K family or nominal controller is described as
`{"class": name, "kwargs": {...}}`: its constructor's keyword arguments, read back from the attributes of
the same names. Classes register themselves by qualified name (`module.QualName`) when defined. A config
may name a class by its import path (its module is then imported) or, where unambiguous, by its bare name;
a layer file records qualified names and is rebuilt under `no_imports`, from classes already defined, so
that loading a file never runs code (`Registry`).

`ConfigError` is the error of a config value, an option or an input file that is not allowed.

Option strings (`"barrier"`/`"lyapunov"`, `"exact"`/`"qpth"`, `"elastic"`/`"strict"`, …) are `Literal`
aliases next to the code they select; `check_option` is the one place that checks a value against one.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import importlib
import inspect
import math
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar, get_args

import torch
import yaml


class ConfigError(ValueError):
    """A config value, a command-line option or an input file is not what is allowed: the message names the
    key and what is expected. The command line prints it as one line, without a traceback (`--debug`)."""


def check_option(name: str, value: Any, options: Any) -> None:
    """Raise ValueError unless `value` is one of the strings of the `Literal` alias `options`."""
    allowed = get_args(options)
    if value not in allowed:
        listed = " or ".join(repr(a) for a in allowed)
        raise ConfigError(f"{name} must be {listed}, got {value!r}")


def check_keys(
    what: str, config: Any, known: set[str] | frozenset[str], required: tuple[str, ...] = ()
) -> None:
    """Raise ValueError unless `config` is a mapping whose keys are all in `known` and include `required`.

    A misspelt key (`trajectoriess: 5`) is an error that names it, never silently ignored.
    """
    if not isinstance(config, dict):
        raise ConfigError(f"{what} must be a mapping, got {type(config).__name__}")
    unknown = sorted(set(config) - set(known))
    if unknown:
        raise ConfigError(f"{what} has unknown key {unknown[0]!r}; the keys are {sorted(known)}")
    missing = [k for k in required if k not in config]
    if missing:
        raise ConfigError(f"{what} must have the key {missing[0]!r}")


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


#: whether `Registry.build` may import the module that a qualified class name names (`no_imports`)
_IMPORTS_ALLOWED: contextvars.ContextVar[bool] = contextvars.ContextVar("hdsc_imports", default=True)
#: directories searched, after `sys.path`, for a module a config names (`add_search_path`)
_SEARCH_PATH: list[str] = []


@contextlib.contextmanager
def no_imports() -> Iterator[None]:
    """Within this block `Registry.build` resolves only classes that are already defined: a name whose
    module is not imported is an error, and no module is imported (loading a file never runs code)."""
    token = _IMPORTS_ALLOWED.set(False)
    try:
        yield
    finally:
        _IMPORTS_ALLOWED.reset(token)


def add_search_path(directory: str | os.PathLike) -> None:
    """Also look for the modules a config names in `directory` (the CLI adds the config file's directory
    and the working directory), after `sys.path`."""
    d = str(Path(directory).resolve())
    if d not in _SEARCH_PATH:
        _SEARCH_PATH.append(d)


def qualified_name(cls: type) -> str:
    """`module.QualName` of a class: the name a config or a layer file records."""
    return f"{cls.__module__}.{cls.__qualname__}"


class Registry:
    """The classes of one family (systems, state functions, class-K families, nominal controllers), keyed by
    qualified name; `build` rebuilds an instance from its description `{"class": name, "kwargs": {...}}`.

    A name is resolved as follows:
    - a qualified name (`my_module.MySystem`, `hdsc_torch.systems.unicycle.Unicycle`) is the class of that
      module and name. If it is not defined yet, its module is imported (from `sys.path`, then
      `add_search_path`'s directories), except under `no_imports`, where it is an error;
    - a bare name (`Unicycle`, `MySystem`) is the one defined class of the family with that name. Two
      such classes in different modules make it an error that names both: use a qualified name.

    Defining a class again under the same qualified name (re-running a notebook cell, reloading a module)
    replaces it, as Python rebinds the name.
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._classes: dict[str, type] = {}

    def register(self, cls: type) -> None:
        if not cls.__name__.startswith("_"):  # a private helper base is not a class a config names
            self._classes[qualified_name(cls)] = cls

    def names(self) -> list[str]:
        """The bare names of the classes defined so far, sorted (for messages)."""
        return sorted({cls.__name__ for cls in self._classes.values()})

    def resolve(self, name: Any) -> type:
        """The class a config's `class` entry names (see the class docstring), or a ConfigError."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{self.kind}: 'class' must be a class name, got {name!r}")
        if not all(part.isidentifier() for part in name.split(".")):
            raise ConfigError(
                f"{self.kind}: 'class' must be a class name or an import path such as 'my_module.MySystem' "
                f"(dotted Python identifiers, no file path), got {name!r}"
            )
        if "." not in name:
            matches = sorted(
                (q for q, c in self._classes.items() if c.__name__ == name), key=lambda q: q.lower()
            )
            if not matches:
                raise ConfigError(
                    f"{self.kind} {name!r} is not defined; the defined ones are {self.names()}. A class of "
                    "your own is named by its import path, e.g. 'my_module.MySystem'"
                )
            if len(matches) > 1:
                raise ConfigError(
                    f"{self.kind} name {name!r} is ambiguous: it is defined as {' and as '.join(matches)}; "
                    "name it by its qualified name"
                )
            return self._classes[matches[0]]
        found = self._lookup(name)
        if found is not None:
            return found
        module = name.rsplit(".", 1)[0]
        if not _IMPORTS_ALLOWED.get():
            imported = _imported_prefix(name)
            if imported is not None:
                raise ConfigError(
                    f"{self.kind} {name!r} is not defined: its module {imported!r} is imported but defines "
                    f"no {self.kind} of that name (a {self.kind} subclasses the family's base class)"
                )
            raise ConfigError(
                f"{self.kind} {name!r} is not defined, and its module {module!r} is not imported: import it "
                "before loading (or pass it in modules=[...]); a file never imports a module itself"
            )
        _import(self.kind, name)
        found = self._lookup(name)
        if found is None:
            raise ConfigError(
                f"{self.kind} {name!r}: module {module!r} was imported but defines no {self.kind} of that "
                f"name (a {self.kind} subclasses the family's base class)"
            )
        return found

    def _lookup(self, name: str) -> type | None:
        """The defined class that the dotted `name` denotes: its qualified name, or an import path through
        an imported module that re-exports it (`hdsc_torch.systems.Unicycle`, `my_package.MySystem`),
        read from the modules' and classes' own `__dict__`s (no attribute hook runs); else None."""
        if name in self._classes:
            return self._classes[name]
        parts = name.split(".")
        for cut in range(len(parts) - 1, 0, -1):
            obj: Any = sys.modules.get(".".join(parts[:cut]))
            if obj is None:
                continue
            for attr in parts[cut:]:
                obj = vars(obj).get(attr) if hasattr(obj, "__dict__") else None
            if isinstance(obj, type) and self._classes.get(qualified_name(obj)) is obj:
                return obj
        return None

    def build(self, config: dict[str, Any], **extra: Any) -> Any:
        check_keys(self.kind, config, {"class", "kwargs"}, required=("class",))
        cls = self.resolve(config["class"])
        name = config["class"]
        kwargs = config.get("kwargs") or {}
        if not isinstance(kwargs, dict):
            raise ConfigError(f"{self.kind} {name}: kwargs must be a mapping, got {type(kwargs).__name__}")
        _check_finite(f"{self.kind} {name} kwargs", kwargs)
        params = inspect.signature(cls.__init__).parameters
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            known = {k for k in params if k != "self"} - set(extra)
            check_keys(f"{self.kind} {name} kwargs", kwargs, known)
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in kwargs.items()}
        try:
            return cls(**kwargs, **extra)
        except ConfigError:
            raise
        except (ValueError, TypeError) as err:
            raise ConfigError(f"{self.kind} {name}: {err}") from err


def _import(kind: str, name: str) -> None:
    """Import the module of the qualified class name `name` (the longest importable prefix)."""
    parts = name.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        module = ".".join(parts[:cut])
        try:
            with _search_path():
                importlib.import_module(module)
            return
        except ModuleNotFoundError as err:
            if err.name is None or not (err.name == module or module.startswith(err.name + ".")):
                raise  # the module exists, and an import inside it failed: the user's error, shown as is
    raise ConfigError(
        f"{kind} {name!r}: no module {'.'.join(parts[:-1])!r} on the Python path or in {_SEARCH_PATH or '[]'}"
    )


def _imported_prefix(name: str) -> str | None:
    """The longest module prefix of the dotted `name` that is imported (in `sys.modules`), or None."""
    parts = name.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        if ".".join(parts[:cut]) in sys.modules:
            return ".".join(parts[:cut])
    return None


@contextlib.contextmanager
def _search_path() -> Iterator[None]:
    """`add_search_path`'s directories at the end of `sys.path` while a config's module is imported. The one
    a module was imported from stays there (still after `sys.path`): the module's own later imports of its
    neighbours, and processes that unpickle its objects (spawned workers inherit `sys.path`), find it."""
    added = [d for d in _SEARCH_PATH if d not in sys.path]
    before = set(sys.modules)
    sys.path.extend(added)
    try:
        yield
    finally:
        used = set()
        for module in set(sys.modules) - before:
            spec = getattr(sys.modules[module], "__spec__", None)
            if "." in module or spec is None or not spec.has_location or not spec.origin:
                continue  # only a top-level module (or package) is found in a search directory
            found = Path(spec.origin).resolve().parent
            used.add(str(found.parent if spec.submodule_search_locations is not None else found))
        for d in added:
            if d in sys.path and d not in used:
                sys.path.remove(d)


def _check_finite(what: str, value: Any, path: str = "") -> None:
    """A NaN or infinite float anywhere in a description is an error that names it (σ = NaN would otherwise
    surface as ψ_1 = nan)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(what, v, f"{path}.{k}" if path else str(k))
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_finite(what, v, f"{path}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{what}: {path} must be finite, got {value!r}")


class Described:
    """Mixin of the user-extensible classes: every subclass registers by qualified name in its family's
    `_registry` (the class that sets `_registry` is the family's base and is not registered), and `config`
    describes an instance as `{"class": qualified name, "kwargs": init_kwargs(self)}`."""

    _registry: ClassVar[Registry]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "_registry" not in cls.__dict__:
            cls._registry.register(cls)

    def config(self) -> dict[str, Any]:
        return {"class": qualified_name(type(self)), "kwargs": init_kwargs(self)}


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's safe loader, except that a key given twice in one mapping is an error (PyYAML keeps the
    last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                line = key_node.start_mark.line + 1
                raise ConfigError(
                    f"{self.name}: line {line}: the key {key!r} is given twice in one mapping "
                    f"(first on line {seen[key]})"
                )
            seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: str | os.PathLike) -> Any:
    """The YAML document in the file `path` (safe loading; duplicate keys are a ConfigError)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        with path.open() as fh:
            return yaml.load(fh, Loader=_UniqueKeyLoader)  # a SafeLoader subclass: no objects built
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML: {err}") from None


def check_floats(key: str, value: Any, size: int) -> list[float]:
    """`value` as a list of `size` finite floats, or a ValueError naming `key`."""
    if not isinstance(value, list | tuple) or len(value) != size:
        raise ConfigError(f"{key} must be a list of {size} floats (the state dimension), got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{key} must be a list of {size} finite floats, got {value!r}")
        out.append(float(v))
    return out


def check_positive(key: str, value: Any) -> float:
    """`value` as a finite float > 0, or a ValueError naming `key`."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ConfigError(f"{key} must be a finite float > 0, got {value!r}")
    return float(value)


def check_interval(key: str, value: Any, low: float, high: float, bounds: str | None = None) -> float:
    """`value` as a float in [low, high], or a ValueError naming `key` and the interval (`bounds`, if given,
    is how the message writes it, e.g. "[0, model.T = 10] (s)")."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise ConfigError(f"{key} must be a float in {bounds or f'[{low:g}, {high:g}]'}, got {value!r}")
    return float(value)


def check_count(key: str, value: Any, minimum: int = 1) -> int:
    """`value` as an int ≥ `minimum`, or a ValueError naming `key`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{key} must be an int >= {minimum}, got {value!r}")
    return value


#: the sections of a config file (LightningCLI's)
CONFIG_SECTIONS = frozenset(
    {
        "seed_everything",
        "trainer",
        "model",
        "data",
        "optimizer",
        "lr_scheduler",
        "ckpt_path",
        "checkpoint",
        "export",
        "last_checkpoint",
    }
)


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML config (the LightningCLI sections `seed_everything`, `trainer`, `model`, `data`)."""
    config = read_yaml(path)
    add_search_path(Path(path).parent)  # a user class it names may live next to it
    add_search_path(Path.cwd())
    if not isinstance(config, dict):
        shown = "empty" if config is None else f"a {type(config).__name__}"
        raise ConfigError(
            f"{path} must hold a mapping of the sections {sorted(CONFIG_SECTIONS)}; it is {shown}"
        )
    check_keys(f"{path}", config, CONFIG_SECTIONS, required=("model",))
    return config


def set_dotted(config: dict[str, Any], key: str, value: Any) -> None:
    """Set the entry at the dotted path `key` of a nested config (`*` = every element of a list)."""

    def walk(node: Any, parts: list[str]) -> None:
        head, rest = parts[0], parts[1:]
        if head == "*":
            if not rest:
                raise ValueError(f"{key}: '*' must not be the last part")
            for child in node:
                walk(child, rest)
            return
        index: Any = int(head) if isinstance(node, list) and re.fullmatch(r"\d+", head) else head
        if not rest:
            node[index] = copy.deepcopy(value)
            return
        if isinstance(node, dict) and index not in node:
            raise ValueError(f"{key}: no entry {head!r} in the config")
        walk(node[index], rest)

    walk(config, key.split("."))
