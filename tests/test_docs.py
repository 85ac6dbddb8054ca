"""The user docs and the examples run as written.

`docs/getting-started.md` and `docs/extending.md`: every ```python block runs, in order, in one namespace,
in a temporary working directory; a block (```python or ```yaml) whose first line is `# file: NAME` is
written to the file NAME there instead of being run, as a reader would save it. The classes the docs
define register in the package's class registries; each test restores the registries and `sys.modules`
afterwards, so that no other test sees them. `train.py fit` on the tutorial's YAML config runs in a
subprocess with tiny overrides (and `train.py test` on its last checkpoint), and each example runs as a
script with tiny sizes; the assertions read the figures they print. The figures the tutorial quotes (forces,
feasible counts, final distances, d) are asserted too, so that a change of the numerics shows up here as a
stale tutorial.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).parent.parent
DOCS = ROOT / "docs"
EXAMPLES = ROOT / "examples"
BLOCK = re.compile(r"```(python|yaml|bash)\n(.*?)```", flags=re.S)
FILE = re.compile(r"# file: (\S+)\n")


def blocks(path: Path) -> list[tuple[str, str]]:
    """The (language, text) of every fenced python / yaml / bash block of `path`, in order."""
    return BLOCK.findall(path.read_text())


def run_markdown(path: Path, workdir: Path) -> dict:
    """Write the `# file:` blocks of `path` into `workdir` and run its other python blocks, in order, in
    one namespace, with `workdir` as the working directory; return the namespace."""
    namespace: dict = {"__name__": f"docs_{path.stem.replace('-', '_')}"}
    ran = 0
    for language, text in blocks(path):
        named = FILE.match(text)
        if named:
            (workdir / named.group(1)).write_text(text)
        elif language == "python":
            exec(compile(text, f"{path.name} (python block {ran})", "exec"), namespace)
            ran += 1
    assert ran >= 3, f"{path} has only {ran} runnable python blocks"
    return namespace


def _registries():
    from hdsc_torch.classk import _FAMILIES
    from hdsc_torch.controllers import _CONTROLLERS
    from hdsc_torch.functions import _FUNCTIONS
    from hdsc_torch.systems.base import _SYSTEMS

    return (_SYSTEMS, _FUNCTIONS, _FAMILIES, _CONTROLLERS)


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """A temporary working directory on the Python path; the class registries and `sys.modules` are put
    back as they were afterwards (the docs define classes, e.g. `forced_mass.ForcedMass`)."""
    from hdsc_torch import _config

    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    registries = [(r, dict(r._classes)) for r in _registries()]
    modules, search = set(sys.modules), list(_config._SEARCH_PATH)
    yield tmp_path
    for registry, saved in registries:
        registry._classes.clear()
        registry._classes.update(saved)
    for name in set(sys.modules) - modules:  # only the modules the docs wrote (e.g. forced_mass)
        where = getattr(sys.modules[name], "__file__", None) or ""
        if Path(where).resolve().is_relative_to(tmp_path.resolve()):
            sys.modules.pop(name)
    _config._SEARCH_PATH[:] = search


def check_edge_free(ns: dict) -> bool:
    """Every sampled state with ψ_1 ≥ 0.05 is feasible (the tutorial's claim about the edge of C_1)."""
    from hdsc_torch import check_feasibility

    return check_feasibility(ns["layer"], ns["edge_free"]).holds


def test_getting_started_runs(sandbox):
    ns = run_markdown(DOCS / "getting-started.md", sandbox)
    # §2: the closed forms of the text, ψ_1 = k_0 h − γ_0 v/h², at the three example states
    levels = ns["levels"][:2]
    h, v = 1.0 - ns["x"][:2, 0], ns["x"][:2, 1]
    torch.testing.assert_close(levels[:, 1], 2.0 * h - 0.5 * v / h**2, rtol=1e-12, atol=1e-12)
    res = ns["res"]
    assert res.certified.tolist() == [True, True, False] and bool(res.recovery[2])
    # §3: x0 admissible, the feasibility report judged near-boundary states of the safe set
    assert ns["proposal"].gains == (0.5, 0.5)
    assert ns["feasibility"].count == 2000 and check_edge_free(ns)
    report = ns["feasibility"]
    assert report.count == 2000 and report.fraction > 0.99
    assert bool((ns["states"][:, 0] >= 0.7).all())  # 0 < h ≤ 0.3 m: within 30 cm of the wall
    # §4–5: two training steps moved a gain; the held-out figures are those of 16 trajectories
    assert ns["before"].trajectories == ns["after"].trajectories == 16
    assert ns["after"].violations.count == 0
    assert ns["learner"].gains()["lyapunov.d"] != 0.0
    # the figures the text quotes (a change of the numerics must update the tutorial)
    torch.testing.assert_close(
        res.u[:, 0], torch.tensor([1.2002, -0.849, -5.0], dtype=res.u.dtype), atol=1e-4, rtol=0
    )
    assert report.feasible_count == 1998 and ns["scan"].holding == (3.0,)
    assert round(ns["before"].final_distance.mean, 3) == 0.230
    assert round(ns["after"].final_distance.mean, 3) == 0.188
    assert abs(ns["learner"].gains()["lyapunov.d"] + 0.1000) < 1e-4
    # §6: the reloaded layer is the trained one (same configuration, same tensors)
    assert ns["loaded"].config() == ns["learner"].layer.config()
    # §7: the policy's output went through the layer and its gradient reached the network
    F = ns["F"]
    assert F.shape == (3, 1) and F.dtype == torch.float32 and bool((F.abs() <= 5.0).all())
    assert all(p.grad is not None for p in ns["policy"].net.parameters())
    assert all(p.grad is None for p in ns["policy"].safety.parameters())


def test_getting_started_yaml_trains_with_train_py(sandbox):
    """§8: the tutorial's module and YAML config, saved as files, train with `train.py fit` in a fresh
    process from the user's directory (tiny overrides), and export a layer that loads with the module."""
    for _, text in blocks(DOCS / "getting-started.md"):
        named = FILE.match(text)
        if named:
            (sandbox / named.group(1)).write_text(text)
    assert (sandbox / "forced_mass.py").is_file() and (sandbox / "forced_mass.yaml").is_file()
    command = [
        sys.executable,
        str(ROOT / "train.py"),
        "fit",
        "--config",
        "forced_mass.yaml",
        "--trainer.max_steps",
        "1",
        "--trainer.val_check_interval",
        "1",
        "--trainer.logger",
        "false",
        "--data.batch_size",
        "4",
        "--data.train_episodes",
        "4",
        "--data.val_episodes",
        "2",
        "--data.test_episodes",
        "4",
        "--data.eval_batch_size",
        "4",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(command, cwd=sandbox, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "learned safety layer written to" in out.stdout
    assert re.search(r"\| after \| 0/4 ", out.stdout), out.stdout[-2000:]
    path = sandbox / "runs" / "forced_mass" / "checkpoints" / "safety_layer.pt"
    # the tutorial's second command: the held-out test of the last checkpoint
    test = [sys.executable, str(ROOT / "train.py"), "test", "--config", "forced_mass.yaml"]
    test += ["--ckpt_path", "last", "--trainer.logger", "false"]
    test += ["--data.test_episodes", "4", "--data.eval_batch_size", "4"]
    out = subprocess.run(test, cwd=sandbox, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert re.search(r"4 trajectories × 100 periods", out.stdout), out.stdout[-2000:]
    assert re.search(r"violations +0/4 ", out.stdout), out.stdout[-2000:]
    from hdsc_torch import load_safety_layer

    layer = load_safety_layer(path, modules=["forced_mass"])
    assert type(layer.system).__module__ == "forced_mass" and layer.lyapunov.relative_degree == 1


def test_extending_runs(sandbox):
    ns = run_markdown(DOCS / "extending.md", sandbox)
    assert ns["checked"], "extending.md sets `checked` once its last block has run"


def _run_example(name: str, *args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def test_example_custom_system(tmp_path):
    out = _run_example("custom_system.py", "--steps", "2", "--trajectories", "16", "--out", str(tmp_path))
    # the summary of 16 held-out trajectories, before and after, safety and task side by side
    assert out.count("16 trajectories × 100 periods") == 2, out
    before, after = (float(d) for d in re.findall(r"final distance ([0-9.]+)", out))
    violations = [int(v) for v in re.findall(r"violations +(\d+)/16", out)]
    assert violations == [0, 0], out
    assert after < before, out  # two steps on the task loss brought the masses closer to the goal
    assert "reloaded layer: max |ΔF| = 0" in out, out
    # the file records custom_system.ForcedMass (not __main__.ForcedMass): another program loads it
    path = tmp_path / "forced_mass_layer.pt"
    load = (
        "import sys; sys.path.insert(0, 'examples'); from hdsc_torch import load_safety_layer; "
        f"layer = load_safety_layer({str(path)!r}, modules=['custom_system']); "
        "print(layer.config()['system'])"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    loaded = subprocess.run([sys.executable, "-c", load], cwd=ROOT, env=env, capture_output=True, text=True)
    assert loaded.returncode == 0, loaded.stderr[-3000:]
    assert "'class': 'custom_system.ForcedMass'" in loaded.stdout, loaded.stdout


def test_example_policy_with_layer():
    out = _run_example("policy_with_layer.py", "--steps", "4", "--batch", "4", "--trajectories", "16")
    losses = [float(v) for v in re.findall(r"step +\d+ +loss ([0-9.]+)", out)]
    assert len(losses) == 4, out
    assert losses[-1] < losses[0], out  # the user's own loop lowered its loss through the layer
    match = re.search(r"held-out: violations (\d+)/16 .* certified ([0-9.]+) %", out)
    assert match, out
    assert int(match.group(1)) == 0 and float(match.group(2)) > 90.0, out
