"""Installed, not only checked out (issue 21): a user's own system, in the user's own file, through every
command line of a non-editable install, from a directory that is neither the checkout nor the package.

The package is built as a real wheel from a copy of the working tree and installed (`pip install
--no-deps`, not editable) into a fresh virtual environment in tmp_path, whose `.pth` file lends it the
running environment's site-packages for torch and the other dependencies (a venv's
`--system-site-packages` would lend the *base* interpreter's instead, which has no torch when the tests
run in a venv). With setuptools >= 77 in the running environment (pyproject's build requirement) the wheel
is built without build isolation, offline; otherwise pip builds it in an isolated environment from the
configured index.

Then, with the working directory a scratch folder that holds only `my_system.py` (a cart on a rail: a
double integrator in SI units, the control a force in newtons; a wall as a `StateFunction` of the user's,
r_b = 2, one of its class-K functions the user's own; a sliding-surface Lyapunov function, r_l = 1; a PD
controller of the user's as u_ref; in the suite also the package's `BacksteppingLyapunov`, which takes
the cart's f through `StateFunction.bind`) and `my.yaml`, it runs `hdsc-train fit`,
`validate --ckpt_path last`, `test --ckpt_path last`, `hdsc-evaluate --layer` and `hdsc-compare`, and a
tiny `hdsc-train fit` of the packaged default config with no `--config` from yet another directory. Each
command must exit 0 and write its results with finite numbers. The times of the install and of each
command are printed (`pytest -s`).
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import shutil
import site
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
#: setuptools that reads pyproject's SPDX `license = "MIT"` (pyproject's build-system requirement)
SETUPTOOLS_MIN = (77,)
#: one command's limit (s); a tiny run takes about 10–30 s on 2 shared cores, most of it imports
COMMAND_TIMEOUT = 300

MY_SYSTEM = '''
"""A user's own problem, outside the package: a cart on a rail and a wall at 2 m."""

import torch

from hdsc_torch.classk import ClassK
from hdsc_torch.controllers import NominalController
from hdsc_torch.functions import StateFunction
from hdsc_torch.systems import ControlAffineSDE


class Cart(ControlAffineSDE):
    """x = [p (m), v (m/s)], u = F (N):  dp = v dt,  dv = F/m dt + sigma dW."""

    state_dim, control_dim, noise_dim = 2, 1, 1
    state_names, control_names = ("p", "v"), ("F",)

    def __init__(self, *, mass: float = 5.0, sigma: float = 0.05):
        super().__init__()
        self.mass, self.sigma = float(mass), float(sigma)

    def f(self, x):
        return torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], dim=1)

    def G(self, x):
        column = torch.stack([torch.zeros_like(x[:, 0]), torch.full_like(x[:, 0], 1.0 / self.mass)], dim=1)
        return column[:, :, None]

    def diffusion(self, x):
        column = torch.stack([torch.zeros_like(x[:, 0]), torch.full_like(x[:, 0], self.sigma)], dim=1)
        return column[:, :, None]


class Wall(StateFunction):
    """h = limit - p: stay left of the wall (relative degree 2 on the cart)."""

    def __init__(self, limit: float = 2.0):
        super().__init__()
        self.limit = float(limit)

    def forward(self, x):
        return self.limit - x[:, 0]


class Sliding(StateFunction):
    """V_0 = 1/2 (v + lam (p - goal))^2: relative degree 1 on the cart."""

    def __init__(self, goal: float = 1.5, lam: float = 1.0):
        super().__init__()
        self.goal, self.lam = float(goal), float(lam)

    def forward(self, x):
        return 0.5 * (x[:, 1] + self.lam * (x[:, 0] - self.goal)) ** 2


class Soft(ClassK):
    """alpha(s) = k s + c s^2."""

    gain_names = ("k", "c")

    def __init__(self, k: float = 1.0, c: float = 0.1, *, dtype: torch.dtype = torch.float64):
        super().__init__(dtype=dtype, k=k, c=c)

    @staticmethod
    def formula(s, *, k, c):
        return k * s + c * s**2


class PD(NominalController):
    """F = kp (goal - p) - kd v (N): drives to the goal, knows nothing of the wall."""

    def __init__(self, goal: float = 1.5, kp: float = 20.0, kd: float = 15.0):
        super().__init__()
        self.goal, self.kp, self.kd = float(goal), float(kp), float(kd)

    def forward(self, x):
        return (self.kp * (self.goal - x[:, 0]) - self.kd * x[:, 1])[:, None]
'''

MY_CONFIG = """
seed_everything: 0
trainer:
  max_steps: 2
  val_check_interval: 2
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  enable_progress_bar: false
  default_root_dir: runs/my
model:
  layer:
    system: {class: my_system.Cart, kwargs: {mass: 5.0, sigma: 0.05}}
    barriers:
      - function: {class: my_system.Wall, kwargs: {limit: 2.0}}
        relative_degree: 2
        gamma: [1.0, 1.0]
        alpha: [{class: my_system.Soft, kwargs: {k: 2.0, c: 0.5}}, 2.0]
    lyapunov:
      function: {class: my_system.Sliding, kwargs: {goal: 1.5, lam: 1.0}}
      relative_degree: 1
      d: 0.0
      decay: 1.0
    Q: [1.0]
    p: 100.0
    u_lo: [-50.0]
    u_hi: [50.0]
  task: {target: [1.5], dims: [0], tolerance: 0.2}
  nominal: {class: my_system.PD, kwargs: {goal: 1.5, kp: 20.0, kd: 15.0}}
  x0: [0.0, 0.0]
  x0_spread: [0.05, 0.05]
  T: 0.3
  dt: 0.01
  lr: 0.05
data:
  batch_size: 2
  train_episodes: 4
  val_episodes: 2
  test_episodes: 4
  eval_batch_size: 4
"""

MY_SUITE = """
experiment: my.yaml
trajectories: 8
controllers:
  - name: clf
    label: CLF only
    set: {model.layer.barriers: []}
  - name: learned
    label: learned gains (the exported layer)
    layer: runs/my/checkpoints/safety_layer.pt
  - name: checkpoint
    label: the checkpoint fit exported
    checkpoint: runs/my/checkpoints
  - name: backstepping
    label: the package's backstepping CLF on the user's cart (its f through StateFunction.bind)
    set:
      model.layer.lyapunov:
        function: {class: BacksteppingLyapunov, kwargs: {goal: [1.5], dims: [0], gain: 1.0, max_speed: 1.0}}
        relative_degree: 1
        d: 0.0
        decay: 1.0
"""


def _setuptools_recent() -> bool:
    try:
        version = importlib.metadata.version("setuptools")
    except importlib.metadata.PackageNotFoundError:
        return False
    parts = tuple(int(p) for p in version.split(".")[:1] if p.isdigit())
    return parts >= SETUPTOOLS_MIN


def _finite_numbers(value, path="") -> list[tuple[str, float]]:
    """Every int or float in a JSON document, with its path; asserts that each is finite."""
    found = []
    if isinstance(value, dict):
        for k, v in value.items():
            found += _finite_numbers(v, f"{path}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            found += _finite_numbers(v, f"{path}[{i}]")
    elif isinstance(value, int | float) and not isinstance(value, bool):
        assert math.isfinite(value), f"{path} = {value} is not finite"
        found.append((path, float(value)))
    return found


class Commands:
    """Runs commands in the installed environment, from a given directory, and records their times."""

    def __init__(self, venv: Path):
        self.venv, self.bin = venv, venv / "bin"
        env = {
            k: v
            for k, v in os.environ.items()
            if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV")
        }
        env["PATH"] = f"{self.bin}{os.pathsep}{env.get('PATH', '')}"
        env["VIRTUAL_ENV"] = str(venv)
        env.setdefault("OMP_NUM_THREADS", "1")  # tiny batches: one thread is fastest (tests/conftest.py)
        env["MPLBACKEND"] = "Agg"
        self.env = env
        self.times: dict[str, float] = {}

    def __call__(self, name: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
        start = time.perf_counter()
        out = subprocess.run(
            args,
            cwd=cwd,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=COMMAND_TIMEOUT,
            stdin=subprocess.DEVNULL,
        )
        self.times[name] = time.perf_counter() - start
        assert out.returncode == 0, (
            f"{name}: {' '.join(map(str, args))} exited {out.returncode}\n"
            f"--- stdout\n{out.stdout[-4000:]}\n--- stderr\n{out.stderr[-6000:]}"
        )
        return out

    def report(self) -> None:
        print("\ninstalled-package timings (s):")
        for name, seconds in self.times.items():
            print(f"  {name:<32} {seconds:7.1f}")
        print(f"  {'total':<32} {sum(self.times.values()):7.1f}")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with hdsc_torch installed from a wheel built from a copy of the working tree."""
    base = tmp_path_factory.mktemp("installed")
    start = time.perf_counter()
    src = base / "src"  # pip builds in the source tree (build/, *.egg-info): never in the checkout itself
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", ".ci-venv", "venv", ".tox", "build", "dist", "runs", "*.egg-info",
            "__pycache__", ".pytest_cache", ".ruff_cache", "lightning_logs", "outputs",
        ),
    )  # fmt: skip
    copied = time.perf_counter() - start
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    lent = [*site.getsitepackages(), *([site.getusersitepackages()] if site.ENABLE_USER_SITE else [])]
    Path(purelib, "_hdsc_parent_env.pth").write_text("\n".join(lent) + "\n")
    made = time.perf_counter() - start - copied
    commands = Commands(venv)
    isolated = not _setuptools_recent()
    pip = [
        str(python),
        "-m",
        "pip",
        "install",
        "--no-deps",
        "--ignore-installed",
        "--disable-pip-version-check",
    ]
    pip += [] if isolated else ["--no-build-isolation", "--no-index"]
    commands("pip install (wheel build)" + (" isolated" if isolated else ""), [*pip, str(src)], cwd=base)
    commands.times = {"copy tree": copied, "venv": made, **commands.times}
    yield commands, base
    commands.report()


def test_installed_package_is_the_wheel_not_the_checkout(installed):
    commands, base = installed
    probe = textwrap.dedent(
        """
        import importlib.metadata, importlib.util, json, pathlib
        spec = importlib.util.find_spec("hdsc_torch")
        dist = importlib.metadata.distribution("hdsc_torch")
        direct = dist.read_text("direct_url.json")
        scripts = sorted(e.name for e in dist.entry_points if e.group == "console_scripts")
        where = str(dist.locate_file(""))
        print(json.dumps({"origin": spec.origin, "dist": where, "direct_url": direct, "scripts": scripts}))
        """
    )
    out = commands("where is hdsc_torch", [str(commands.bin / "python"), "-c", probe], cwd=base)
    found = json.loads(out.stdout)
    package = Path(found["origin"]).resolve().parent
    assert package.is_relative_to(commands.venv.resolve()), found
    assert not package.is_relative_to(ROOT), found
    assert Path(found["dist"]).resolve().is_relative_to(commands.venv.resolve()), found
    assert not json.loads(found["direct_url"] or "{}").get("dir_info", {}).get("editable", False), found
    assert found["scripts"] == ["hdsc-compare", "hdsc-evaluate", "hdsc-train"]
    assert (package / "configs" / "car_three_obstacles.yaml").is_file()
    assert (package / "configs" / "compare" / "car_three_obstacles.yaml").is_file()
    assert not (package / "configs" / "__init__.py").exists()
    for name in ("hdsc-train", "hdsc-evaluate", "hdsc-compare"):
        assert (commands.bin / name).is_file(), name


def test_user_system_through_every_command(installed):
    commands, base = installed
    work = base / "user"
    work.mkdir()
    (work / "my_system.py").write_text(MY_SYSTEM)
    (work / "my.yaml").write_text(MY_CONFIG)
    (work / "suite.yaml").write_text(MY_SUITE)
    train = str(commands.bin / "hdsc-train")

    fit = commands("hdsc-train fit", [train, "fit", "--config", "my.yaml"], cwd=work)
    checkpoints = work / "runs" / "my" / "checkpoints"
    layer_file = checkpoints / "safety_layer.pt"
    assert layer_file.is_file(), fit.stdout
    assert (checkpoints / "last.ckpt").is_file()
    assert "| before |" in fit.stdout and "| after |" in fit.stdout, fit.stdout
    payload = torch.load(layer_file, map_location="cpu", weights_only=True)
    config = payload["config"]
    assert config["system"]["class"] == "my_system.Cart"
    assert config["barriers"][0]["function"]["class"] == "my_system.Wall"
    assert config["lyapunov"]["function"]["class"] == "my_system.Sliding"
    assert config["barriers"][0]["class_k"][0]["class"] == "my_system.Soft"
    hparams = next((work / "runs" / "my" / "lightning_logs").glob("*/hparams.yaml")).read_text()
    assert "my_system.PD" in hparams
    for key, value in payload["state_dict"].items():
        if value.is_floating_point() and not key.endswith(("u_lo", "u_hi")):
            assert torch.isfinite(value).all(), key
    fit_record = json.loads((checkpoints / "fit_metrics.json").read_text())
    assert _finite_numbers(fit_record)

    validate = commands(
        "hdsc-train validate", [train, "validate", "--config", "my.yaml", "--ckpt_path", "last"], cwd=work
    )
    assert "val/objective" in validate.stdout, validate.stdout

    before = set((work / "runs" / "my" / "lightning_logs").glob("*/test_metrics.json"))
    test = commands(
        "hdsc-train test", [train, "test", "--config", "my.yaml", "--ckpt_path", "last"], cwd=work
    )
    written = set((work / "runs" / "my" / "lightning_logs").glob("*/test_metrics.json")) - before
    assert len(written) == 1, (written, test.stdout)
    test_metrics = json.loads(written.pop().read_text())
    assert test_metrics["trajectories"] == 4
    assert test_metrics["violations"]["count"] == 0
    assert _finite_numbers(test_metrics)

    commands(
        "hdsc-evaluate --layer",
        [
            str(commands.bin / "hdsc-evaluate"), "--config", "my.yaml", "--layer", str(layer_file),
            "--trajectories", "20", "--output", "out/evaluate",
        ],
        cwd=work,
    )  # fmt: skip
    evaluated = json.loads((work / "out" / "evaluate" / "metrics.json").read_text())
    assert evaluated["trajectories"] == 20 and evaluated["layer"] == str(layer_file)
    assert evaluated["violations_counted_against"][0]["class"] == "my_system.Wall"
    assert _finite_numbers(evaluated)
    assert (work / "out" / "evaluate" / "safety_layer.pt").is_file()

    commands(
        "hdsc-compare",
        [
            str(commands.bin / "hdsc-compare"),
            "--suite",
            "suite.yaml",
            "--output",
            "out/compare",
            "--no-progress",
        ],
        cwd=work,
    )
    compared = json.loads((work / "out" / "compare" / "metrics.json").read_text())
    assert list(compared["controllers"]) == ["clf", "learned", "checkpoint", "backstepping"]
    for name, metrics in compared["controllers"].items():
        assert metrics["trajectories"] == 8, name
        assert _finite_numbers(metrics), name
    # the exported layer and the checkpoint it was exported from are the same controller
    assert compared["controllers"]["learned"]["final_distance"] == pytest.approx(
        compared["controllers"]["checkpoint"]["final_distance"], rel=1e-9
    )
    for name in ("metrics.csv", "metrics.md", "bands.png", "samples.png"):
        assert (work / "out" / "compare" / name).is_file(), name


@pytest.mark.compiled  # the default config compiles its training period (`model.compile: training`)
def test_packaged_default_config_from_another_directory(installed):
    commands, base = installed
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    root = base / "default_run"
    fit = commands(
        "hdsc-train fit (packaged default)",
        [
            str(commands.bin / "hdsc-train"), "fit", "--trainer.max_steps", "1", "--data.batch_size", "2",
            "--data.val_episodes", "2", "--data.test_episodes", "4", "--model.T", "0.1",
            "--trainer.val_check_interval", "1", "--trainer.default_root_dir", str(root),
        ],
        cwd=elsewhere,
    )  # fmt: skip
    assert "| before |" in fit.stdout and "| after |" in fit.stdout, fit.stdout
    assert (root / "checkpoints" / "safety_layer.pt").is_file()
    record = json.loads((root / "checkpoints" / "fit_metrics.json").read_text())
    assert _finite_numbers(record)
    assert not list(elsewhere.iterdir()), "fit wrote into the working directory"
    saved = next((root / "lightning_logs").glob("*/config.yaml")).read_text()
    assert "Unicycle" in saved  # the default: the three-obstacle car
