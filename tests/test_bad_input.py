"""Bad input fails fast and by name: one table of cases, each one line.

Every case runs a command line in-process (`train.py fit` on the smoke config, `hdsc-evaluate`) or calls
the Python API, and asserts:
- the exit status (2 for a config, option or file error), or the exception class for the API;
- that the one-line message on stderr names the key (a regular expression), with no traceback;
- for the command-line cases, that no training step ran: no checkpoint and no TensorBoard event was
  written under the run's directory.

A new case is one line in `FIT`, `CONFIG`, `EVALUATE` or `API`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from _cli import run_cli

from hdsc_torch import SafetyLayer, load_safety_layer
from hdsc_torch.cli import main as train_main
from hdsc_torch.evaluate import main as evaluate_main
from hdsc_torch.experiment import set_dotted

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "smoke.yaml"


def smoke() -> dict[str, Any]:
    return yaml.safe_load(SMOKE.read_text())


def assert_named(status: int, err: str, pattern: str, expected_status: int = 2) -> None:
    assert status == expected_status, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    assert __import__("re").search(pattern, err), f"{pattern!r} not in {err!r}"
    print(f"MESSAGE {lines[0]}")  # shown with `pytest -s`: the table of cases and their messages


def assert_nothing_trained(root: Path) -> None:
    written = [p for p in root.rglob("*") if p.suffix == ".ckpt" or p.name.startswith("events.out")]
    assert not written, written


_WINDOW = r"model\.goal_window must be a float in \[0, model\.T = 1\] \(s\), got "

# -- train.py fit on the smoke config with one bad option: (option, value, the message must match) --------
FIT = [
    ("--model.loss", "{goal: .nan}", r"model\.loss\.goal must be a finite float >= 0, got nan"),
    ("--model.loss", "{goal: .inf}", r"model\.loss\.goal must be a finite float >= 0, got inf"),
    ("--model.loss", "{barrier: -100}", r"model\.loss\.barrier must be a finite float >= 0"),
    ("--model.loss", "{gaol: 1.0}", r"model\.loss has unknown key 'gaol'"),
    ("--model.lr", "-1", r"model\.lr must be a finite float > 0"),
    ("--model.lr", "0", r"model\.lr must be a finite float > 0"),
    ("--model.lr", ".nan", r"model\.lr must be a finite float > 0"),
    ("--model.policy_lr", "-0.001", r"model\.policy_lr must be a finite float > 0"),
    ("--model.lr_schedule", "linear", r"model\.lr_schedule"),
    ("--model.lr_final", "1.5", r"model\.lr_final must be a float in \[0, 1\], got 1\.5"),
    ("--model.lr_final", ".nan", r"model\.lr_final must be a float in \[0, 1\], got nan"),
    ("--model.goal_window", "-1", _WINDOW + r"-1"),
    ("--model.goal_window", "1e3", _WINDOW + r"1000"),
    ("--model.goal_window", ".nan", _WINDOW + r"nan"),
    ("--model.grad_clip", "0", r"model\.grad_clip must be a finite float > 0"),
    ("--model.barrier_margin", "-0.1", r"model\.barrier_margin must be a finite float > 0"),
    ("--model.state_grad_clip", "-1", r"model\.state_grad_clip must be a finite float > 0"),
    ("--model.checkpoint_every", "0", r"model\.checkpoint_every must be an int >= 1"),
    ("--model.truncate_every", "-3", r"model\.truncate_every must be an int >= 1"),
    ("--model.figure_trajectories", "0", r"model\.figure_trajectories must be an int >= 1"),
    ("--model.max_skipped_steps", "0", r"model\.max_skipped_steps must be an int >= 1"),
    ("--model.train_layer", "false", r"model\.train_layer must be true without a policy"),
    ("--model.causal_safety", "maybe", r"model\.causal_safety"),
    ("--model.compile", "sometimes", r"model\.compile"),
    ("--seed_everything", "-1", r"seed_everything must be an int in 0 … 4294967295"),
    ("--seed_everything", "5000000000", r"seed_everything must be an int in 0 … 4294967295"),
    ("--model.dt", "0.3", r"model\.dt \(0\.3\) must divide model\.T \(1\.0\) into a whole number"),
    ("--model.dt", "2.0", r"model\.dt \(2\.0\) must divide model\.T"),
    ("--model.dt", "0", r"model\.dt must be a finite float > 0"),
    ("--model.T", "-1", r"model\.T must be a finite float > 0"),
    ("--model.T", ".inf", r"model\.T must be a finite float > 0"),
    ("--model.policy", "{hidden: [0]}", r"model\.policy\.hidden must be a list of layer sizes >= 1"),
    ("--model.policy", "{hidden: [-4, 8]}", r"model\.policy\.hidden must be a list of layer sizes >= 1"),
    ("--model.policy", "{hiden: [4]}", r"model\.policy has unknown key 'hiden'"),
    ("--model.x0", "[0.0, 0.0, 0.0]", r"model\.x0 must be a list of 4 floats"),
    ("--model.x0", "[0.0, 0.0, 0.0, .nan]", r"model\.x0 must be a list of 4 finite floats"),
    ("--model.x0", "[1.0, 1.0, 0.0, 1.0]", r"model\.x0 must lie in every tower's domain"),
    ("--model.x0_spread", "[0.1, 0.1]", r"model\.x0_spread must be a list of 4 floats"),
    ("--model.integrator", "{method: rk5}", r"method"),
    ("--model.integrator", "{substeps: 0}", r"substeps"),
    ("--model.integrator", "{order: 2}", r"model\.integrator has unknown key 'order'"),
    ("--model.task", "{target: [4.0, 4.0], dims: [0, 1], tolerance: -1}", r"tolerance"),
    ("--model.task", "{target: [4.0, 4.0], dims: [0, 7], tolerance: 0.3}", r"dims"),
    ("--model.nominal", "{class: Nope}", r"nominal controller 'Nope' is not defined"),
    ("--model.nominal", "{class: no_such_module.GoToGoal}", r"no module 'no_such_module'"),
    ("--data.batch_size", "0", r"data\.batch_size must be an int >= 1"),
    ("--data.train_episodes", "0", r"data\.train_episodes must be an int >= 1"),
    ("--data.val_episodes", "-1", r"data\.val_episodes must be an int >= 1"),
    ("--data.test_episodes", "0", r"data\.test_episodes must be an int >= 1"),
    ("--data.eval_batch_size", "0", r"data\.eval_batch_size must be an int >= 1"),
    ("--export.weights", "middle", r"(?s)export\.weights.*'best', 'last'.*Got value: middle"),
    ("--trainer.max_steps", "abc", r"trainer\.max_steps"),
    ("--model.lrr", "3", r"unrecognized arguments: --model\.lrr"),
    ("--ckpt_path", "last", r"--ckpt_path last: there is no .*last\.ckpt to resume"),
    ("--ckpt_path", "@missing", r"--ckpt_path: no checkpoint file at"),
    ("--ckpt_path", "@truncated", r"--ckpt_path .* is not a readable checkpoint"),
    ("--ckpt_path", "@layer_file", r"--ckpt_path .* is a safety-layer file, not a training checkpoint"),
    ("--ckpt_path", "@text_file", r"--ckpt_path .* is not a readable checkpoint"),
    ("--config", "@missing_config", r"config file not found"),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Bad files the cases name: a truncated checkpoint, a layer file, a text file, missing paths. Made once
    per module (building the layer traces its four towers, about 2 s): the cases only read them, and
    write their own runs under their own `tmp_path`."""
    tmp_path = tmp_path_factory.mktemp("bad_files")
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    layer = SafetyLayer.from_config(smoke()["model"]["layer"])
    layer_file = tmp_path / "layer.pt"
    layer.save(layer_file)
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint\n")
    return {
        "missing": str(tmp_path / "nope.ckpt"),
        "truncated": str(truncated),
        "layer_file": str(layer_file),
        "text_file": str(text),
        "missing_config": str(tmp_path / "nope.yaml"),
    }


@pytest.mark.parametrize(("option", "value", "pattern"), FIT, ids=[f"{o}={v}" for o, v, _ in FIT])
def test_fit_option(option, value, pattern, files, tmp_path, capsys):
    root = tmp_path / "run"
    value = files.get(value[1:], value) if value.startswith("@") else value
    argv = ["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(root), option, value]
    if option == "--config":
        argv = ["fit", "--config", value, "--trainer.default_root_dir", str(root)]
    status, err = run_cli(train_main, argv, capsys)
    assert_named(status, err, pattern)
    assert_nothing_trained(root)


# -- a config file with one bad entry: (dotted key in the smoke config or a whole-file edit, value, match) --
def _file(text: str) -> Callable[[dict], str]:
    return lambda _config: text


def _with(config: dict, entries: dict[str, Any]) -> dict:
    for key, value in entries.items():
        set_dotted(config, key, value)
    return config


BALL = smoke()["model"]["layer"]["barriers"][0]
LYAP = smoke()["model"]["layer"]["lyapunov"]
RD = r"relative degree: .* relative_degree=3 contradicts the system"
CONFIG: list[tuple[str, Any, str]] = [
    ("<file>", _file(""), r"must hold a mapping of the sections .*; it is empty"),
    ("<file>", _file("- 1\n- 2\n"), r"must hold a mapping of the sections .*; it is a list"),
    ("<file>", _file("model:\n  lr: 0.1\n  lr: 0.2\n"), r"the key 'lr' is given twice in one mapping"),
    ("<file>", _file("modle:\n  lr: 0.1\n"), r"unknown section 'modle'"),
    ("<file>", _file("model: {lr: [1,\n"), r"is not valid YAML"),
    ("model.layer.system.class", "Nope", r"system class 'Nope' is not defined"),
    ("model.layer.system.class", "not_a_module_xyz.Car", r"no module 'not_a_module_xyz'"),
    ("model.layer.system.kwargs", {"sigma": math.nan}, r"system class Unicycle kwargs: sigma must be finite"),
    ("model.layer.system.kwargs", {"sigmaa": 0.1}, r"system class Unicycle kwargs has unknown key 'sigmaa'"),
    ("model.layer.barriers.0.function.kwargs.dims", [-1, 1], r"Ball: dims must hold state indices >= 0"),
    (
        "model.layer.barriers.0.function.kwargs.dims",
        [0, 9],
        r"Ball: dims \[0, 9\] must index the state, 0 … 3",
    ),
    ("model.layer.barriers.0.function.kwargs.dims", [0, 0], r"Ball: dims must not repeat an index"),
    ("model.layer.barriers.0.function.kwargs.radius", -1.0, r"radius must be > 0"),
    ("model.layer.barriers.0.function.class", "Circle", r"state function 'Circle' is not defined"),
    ("model.layer.barriers.0", {**BALL, "relative_degree": 3, "gamma": [1.0] * 3, "alpha": [1.0] * 3}, RD),
    ("model.layer.barriers.0.relative_degree", 0, r"relative_degree"),
    ("model.layer.barriers.0.gamma", [10.0], r"gamma"),
    ("model.layer.barriers.0.alpha", [4.0, -4.0], r"alpha|k must be > 0|gain"),
    ("model.layer.Q", [-1.0, 1.0], r"Q"),
    ("model.layer.u_lo", [10.0, -3.0], r"u_lo"),
    ("model.layer.mode", "stricter", r"mode must be 'elastic' or 'strict'"),
    ("model.layer.backend", "cvx", r"backend must be"),
    ("model.layer.noise_margin", {"z": -1.0}, r"noise_margin\.z must be a finite float ≥ 0, got -1\.0"),
    ("model.layer.noise_margin", {"z": 2.0, "form": "stationary"}, r"'stationary' needs an HOCBF tower"),
    ("model.layer.noise_margin", {"zed": 2.0}, r"noise_margin has unknown key 'zed'"),
    ("model.layer.lyapunov", {**LYAP, "relative_degree": 3, "upsilon": [1.0] * 2, "beta": [1.0] * 2}, RD),
    ("model.layer.colour", "red", r"unknown key 'colour'"),
    ("model.task.tolerance", 0.0, r"tolerance"),
    (
        "<file>",
        _file(yaml.safe_dump(_with(smoke(), {"trainer.max_steps": -1, "model.lr_schedule": "cosine"}))),
        r"model\.lr_schedule 'cosine' runs over trainer\.max_steps, which must be a count > 0, got -1",
    ),
]

CONFIG_IDS = [f"{i}-{k}={'…' if callable(v) else v!r}"[:60] for i, (k, v, _) in enumerate(CONFIG)]


@pytest.mark.parametrize(
    ("key", "value", "pattern"),
    CONFIG,
    ids=CONFIG_IDS,
)
def test_config_entry(key, value, pattern, tmp_path, capsys):
    path = tmp_path / "config.yaml"
    if key == "<file>":
        path.write_text(value(None))
    else:
        config = copy.deepcopy(smoke())
        set_dotted(config, key, value)
        path.write_text(yaml.safe_dump(config))
    root = tmp_path / "run"
    status, err = run_cli(
        train_main, ["fit", "--config", str(path), "--trainer.default_root_dir", str(root)], capsys
    )
    assert_named(status, err, pattern)
    assert_nothing_trained(root)


# -- hdsc-evaluate on the smoke config: (arguments, match); @name is a file of the fixture ----------------
EVALUATE = [
    (["--layer", "@missing"], r"no safety-layer file at"),
    (["--layer", "@truncated"], r"is not a readable hdsc_torch safety-layer file"),
    (["--layer", "@nan_gains"], r"the parameter 'barriers\.0\.class_k\.0\.log_k' is not finite"),
    (["--layer", "@other_system"], r"is a layer for the system .*ChainOfIntegrators.*config's system is"),
    (["--trajectories", "0"], r"trajectories must be an int >= 1"),
    (["--set", "model.nope=1"], r"model has unknown key 'nope'"),
    (["--set", "model.dt=0.3"], r"model\.dt \(0\.3\) must divide model\.T"),
]


@pytest.fixture(scope="module")
def eval_files(files: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp_path = tmp_path_factory.mktemp("bad_eval_files")
    layer = SafetyLayer.from_config(smoke()["model"]["layer"])
    payload = torch.load(files["layer_file"], weights_only=True)
    payload["state_dict"]["barriers.0.class_k.0.log_k"] = torch.tensor(math.nan, dtype=torch.float64)
    nan_file = tmp_path / "nan_gains.pt"
    torch.save(payload, nan_file)
    chain = SafetyLayer.from_config(
        {
            "system": {"class": "ChainOfIntegrators", "kwargs": {"order": 2, "sigma": 0.1}},
            "barriers": [
                {
                    "function": {"class": "Ball", "kwargs": {"center": [0.0], "radius": 1.0, "dims": [0]}},
                    "relative_degree": 2,
                    "gamma": [1.0, 1.0],
                    "alpha": [1.0, 1.0],
                }
            ],
            "u_lo": [-1.0],
            "u_hi": [1.0],
        }
    )
    other = tmp_path / "chain.pt"
    chain.save(other)
    del layer
    return {**files, "nan_gains": str(nan_file), "other_system": str(other)}


@pytest.mark.parametrize(("args", "pattern"), EVALUATE, ids=[" ".join(a) for a, _ in EVALUATE])
def test_evaluate(args, pattern, eval_files, tmp_path, capsys):
    argv = ["--config", str(SMOKE), "--output", str(tmp_path / "out")]
    argv += [eval_files.get(a[1:], a) if a.startswith("@") else a for a in args]
    status, err = run_cli(evaluate_main, argv, capsys)
    assert_named(status, err, pattern)
    assert not (tmp_path / "out" / "metrics.json").exists()


# -- the Python API: (what, call, exception class, match) --------------------------------------------------
def _layer() -> SafetyLayer:
    return SafetyLayer.from_config(smoke()["model"]["layer"])


D = torch.float64
X = [[0.0, 0.0, 0.0, 1.0]]
API: list[tuple[str, Callable[[], Any], type[Exception], str]] = [
    ("x as a list", lambda: _layer().solve(X), ValueError, r"x must be a torch\.Tensor"),
    (
        "x of the wrong width",
        lambda: _layer().solve(torch.zeros(1, 3, dtype=torch.float64)),
        ValueError,
        r"x",
    ),
    ("x NaN", lambda: _layer().solve(torch.full((1, 4), math.nan, dtype=torch.float64)), ValueError, r"x"),
    (
        "u_ref of the wrong shape",
        lambda: _layer().solve(torch.tensor(X, dtype=torch.float64), torch.zeros(1, 3)),
        ValueError,
        r"u_ref must have shape \(1, 2\)",
    ),
    (
        "u_ref NaN",
        lambda: _layer().solve(torch.tensor(X, dtype=torch.float64), torch.full((1, 2), math.nan)),
        ValueError,
        r"u_ref must be finite",
    ),
    (
        "unknown layer option",
        lambda: SafetyLayer.from_config({**smoke()["model"]["layer"], "pp": 1.0}),
        ValueError,
        r"unknown key 'pp'",
    ),
    (
        "load a missing file",
        lambda: load_safety_layer("/nonexistent/layer.pt"),
        FileNotFoundError,
        r"no safety",
    ),
    (
        "modules that are not modules",
        lambda: load_safety_layer(__file__, modules=[3]),
        ValueError,
        r"modules must hold module names or modules",
    ),
]


@pytest.mark.parametrize(("what", "call", "error", "pattern"), API, ids=[a[0] for a in API])
def test_api(what, call, error, pattern):
    with pytest.raises(error, match=pattern):
        call()


def test_the_table_has_at_least_60_cases():
    assert len(FIT) + len(CONFIG) + len(EVALUATE) + len(API) >= 60
