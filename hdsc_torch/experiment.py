"""Run a configured experiment: build the safety layer from YAML, roll it out, report statistics.

A config file has three sections (see ``configs/``):

```yaml
layer:        # SafetyLayer.from_config: system, barriers, lyapunov, Q, p, u_lo, u_hi, backend, mode
simulation:   # x0 (n floats), T, dt, trajectories, seed, device
output:       # dir (default runs/<name>)
```

The result is written atomically: ``metrics.json``, the layer file ``safety_layer.pt`` and TensorBoard
event files under the output directory.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import yaml

from hdsc_torch.evaluation import clopper_pearson
from hdsc_torch.layer import SafetyLayer
from hdsc_torch.sim import simulate


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML experiment config; its ``name`` defaults to the file's stem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    with path.open() as fh:
        config = yaml.safe_load(fh)
    if not isinstance(config, dict) or "layer" not in config:
        raise ValueError(f"{path}: a config must be a mapping with a 'layer' section")
    config.setdefault("name", path.stem)
    return config


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run_closed_loop(config: dict[str, Any], output_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Simulate the configured safety layer (u_ref = 0) and return the safety and task metrics."""
    sim = config.get("simulation", {})
    device = torch.device(sim.get("device", "cpu"))
    seed = int(sim.get("seed", 0))
    torch.manual_seed(seed)
    layer = SafetyLayer.from_config(config["layer"]).to(device)
    n_traj = int(sim.get("trajectories", 64))
    x0 = torch.tensor(sim["x0"], dtype=torch.float64, device=device).expand(n_traj, -1).clone()
    gen = torch.Generator(device=device).manual_seed(seed)
    layer.solve(x0[:1])  # x0 must lie in every tower's domain: a clear error naming the level otherwise

    def controller(x: torch.Tensor) -> torch.Tensor:
        result = layer.solve(x, validate=False)
        controller.infeasible += int((~result.feasible).sum())
        controller.calls += x.shape[0]
        return result.u

    controller.infeasible, controller.calls = 0, 0
    barriers = [tower._root for tower in layer.barriers]
    start = time.perf_counter()
    roll = simulate(
        layer.system, controller, x0, float(sim.get("T", 8.0)), float(sim.get("dt", 0.01)), barriers, gen
    )
    seconds = time.perf_counter() - start

    k = int(roll.violated.sum())
    lo, hi = clopper_pearson(k, n_traj)
    metrics: dict[str, Any] = {
        "name": config.get("name"),
        "trajectories": n_traj,
        "steps": int(roll.u.shape[0]),
        "violations": k,
        "violation_rate": k / n_traj,
        "violation_rate_ci95": [lo, hi],
        "bridge_corrected_violation_rate": float(roll.bridge_probability.mean()),
        "infeasible_fraction": controller.infeasible / max(controller.calls, 1),
        "wall_seconds": seconds,
    }
    if layer.lyapunov is not None:
        V = layer.lyapunov._root
        V_end = V(roll.x[-1]).detach()
        metrics.update(V0_start=float(V(roll.x[0]).mean()), V0_end_mean=float(V_end.mean()))
    if output_dir is not None:
        out = Path(output_dir)
        out.mkdir(parents=True, exist_ok=True)
        layer.save(out / "safety_layer.pt")
        _write_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(log_dir=str(out / "tensorboard")) as writer:
            for key in ("violation_rate", "bridge_corrected_violation_rate", "infeasible_fraction"):
                writer.add_scalar(f"eval/{key}", metrics[key], 0)
            for j in range(roll.h.shape[2]):
                min_h = roll.h[:, :, j].min(dim=1).values
                for s in range(0, roll.h.shape[0], max(1, roll.h.shape[0] // 200)):
                    writer.add_scalar(f"rollout/min_h{j}", float(min_h[s]), s)
    return metrics
