"""A configured closed-loop experiment: build it from YAML, roll it out, report safety and task together.

A config file has these sections (see `configs/`); an unknown or misspelt key is an error naming it:

```yaml
name: car_three_obstacles          # default: the file's stem
layer:        # SafetyLayer.from_config: system, barriers, lyapunov, Q, p, u_lo, u_hi, backend, mode, …
controller:   # optional: nominal: {class: GoToGoal, kwargs: {...}} gives u_ref (a safety filter); else 0
task:         # Goal: target, dims, tolerance, [rate_dims, rate_tolerance]
simulation:   # x0 (n floats), T, dt, trajectories, seed, device, [integrator: {method, substeps}]
output:       # optional: dir (default runs/<name>)
```

`run` returns the rollout and its metrics (`hdsc_torch.evaluation.closed_loop_metrics`); `write_outputs`
writes them: `metrics.json` and the layer file `safety_layer.pt` (both atomically) and TensorBoard events.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml

from hdsc_torch._config import check_keys
from hdsc_torch._io import write_text_atomic
from hdsc_torch.controllers import SafetyFilter, build_controller
from hdsc_torch.evaluation import closed_loop_metrics
from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyLayer
from hdsc_torch.sim import Rollout, simulate
from hdsc_torch.task import Goal

_SECTIONS = {"name", "layer", "controller", "task", "simulation", "output"}
_SIMULATION = {"x0", "T", "dt", "trajectories", "seed", "device", "integrator"}


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML experiment config; its `name` defaults to the file's stem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    with path.open() as fh:
        config = yaml.safe_load(fh)
    check_keys(f"{path}", config, _SECTIONS, required=("layer", "simulation"))
    config.setdefault("name", path.stem)
    return config


@dataclass
class Experiment:
    """Everything a closed-loop run needs, built and checked from a config (`Experiment.from_config`)."""

    name: str
    controller: SafetyFilter
    goal: Goal | None
    x0: torch.Tensor  # (n,)
    T: float
    dt: float
    trajectories: int
    seed: int
    device: torch.device
    integrator: Integrator

    @property
    def layer(self) -> SafetyLayer:
        return self.controller.layer

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Experiment:
        """Build and check the experiment; every error names the config key at fault."""
        check_keys("config", config, _SECTIONS, required=("layer", "simulation"))
        sim = config["simulation"]
        check_keys("simulation", sim, _SIMULATION, required=("x0",))
        device = torch.device(sim.get("device", "cpu"))
        layer = SafetyLayer.from_config(config["layer"]).to(device)
        system = layer.system
        controller = config.get("controller") or {}
        check_keys("controller", controller, {"nominal"})
        nominal = None if controller.get("nominal") is None else build_controller(controller["nominal"])
        goal = None
        if config.get("task") is not None:
            goal = Goal.from_config(config["task"])
            goal.check(system.state_dim)
        x0 = _floats("simulation.x0", sim["x0"], system.state_dim)
        T = _positive("simulation.T", sim.get("T", 8.0))
        dt = _positive("simulation.dt", sim.get("dt", 0.01))
        trajectories = _count("simulation.trajectories", sim.get("trajectories", 1000))
        seed = _count("simulation.seed", sim.get("seed", 0), minimum=0)
        spec = sim.get("integrator") or {}
        check_keys("simulation.integrator", spec, {"method", "substeps"})
        integrator = Integrator.for_system(system, dt, spec.get("method"), spec.get("substeps"))
        x0_t = torch.tensor(x0, dtype=torch.float64, device=device)
        try:
            layer.check_domain(x0_t[None])
        except ValueError as err:
            raise ValueError(
                f"simulation.x0 must lie in every tower's domain for the configured gains, got {err}"
            ) from None
        return cls(
            name=str(config.get("name", "experiment")),
            controller=SafetyFilter(layer, nominal).to(device),
            goal=goal,
            x0=x0_t,
            T=T,
            dt=dt,
            trajectories=trajectories,
            seed=seed,
            device=device,
            integrator=integrator,
        )

    def run(self, *, progress: bool | None = None) -> tuple[Rollout, dict[str, Any]]:
        """Roll out `trajectories` paths from x0 (one generator seeded with `seed`) and measure them."""
        gen = torch.Generator(device=self.device).manual_seed(self.seed)
        x0 = self.x0.expand(self.trajectories, -1).clone()
        barriers = [tower.function for tower in self.layer.barriers]
        start = time.perf_counter()
        roll = simulate(
            self.layer.system,
            self.controller.solve,
            x0,
            self.T,
            self.dt,
            barriers,
            gen,
            integrator=self.integrator,
            progress=progress,
        )
        seconds = time.perf_counter() - start
        metrics = {"name": self.name, **closed_loop_metrics(roll, self.goal), "wall_seconds": seconds}
        metrics["seed"] = self.seed
        return roll, metrics


def write_outputs(
    output_dir: str | os.PathLike, experiment: Experiment, roll: Rollout, metrics: dict[str, Any]
) -> None:
    """Write `metrics.json` and `safety_layer.pt` atomically and the TensorBoard events of a run."""
    from torch.utils.tensorboard import SummaryWriter

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    experiment.layer.save(out / "safety_layer.pt")
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    with SummaryWriter(log_dir=str(out / "tensorboard")) as writer:
        for key, value in _scalars(metrics):
            writer.add_scalar(f"eval/{key}", value, 0)
        for j in range(roll.h.shape[2]):
            min_h = roll.h[:, :, j].min(dim=1).values
            for s in range(0, roll.h.shape[0], max(1, roll.h.shape[0] // 200)):
                writer.add_scalar(f"rollout/min_h{j}", float(min_h[s]), s)


def summary(metrics: dict[str, Any]) -> str:
    """A few lines a person reads: safety and task figures side by side."""
    n = metrics["trajectories"]

    def pct(r: dict[str, Any]) -> str:
        lo, hi = r["ci95"]
        return f"{r['count']}/{n} ({100 * r['rate']:.1f} %, 95 % CI {100 * lo:.2f}–{100 * hi:.2f} %)"

    integ = metrics["integrator"]
    lines = [
        f"{metrics['name']}: {n} trajectories × {metrics['periods']} periods of {metrics['dt']} s "
        f"({integ['method']}, {integ['substeps']} sub-steps), {metrics['wall_seconds']:.1f} s",
        f"  violations     {pct(metrics['violations'])}; bridge-corrected rate "
        f"{metrics['bridge_corrected_violation_rate']:.2e}; diverged {metrics['diverged']}",
    ]
    if "goal_reached" in metrics:
        t, d = metrics["time_to_goal"], metrics["final_distance"]
        t_text = "—" if t["mean"] is None else f"{t['mean']:.2f} s (median {t['median']:.2f} s)"
        lines.append(f"  goal reached   {pct(metrics['goal_reached'])}; time to goal {t_text}")
        lines.append(f"  final distance {d['mean']:.3f} ± {d['std']:.3f}")
    if "step_rates" in metrics:
        r = {k: 100 * v for k, v in metrics["step_rates"].items()}
        lines.append(
            f"  steps          recovery {r['recovery']:.2f} %, infeasible {r['infeasible']:.2f} %, "
            f"off Lyapunov domain {r['off_lyapunov_domain']:.2f} %, certified {r['certified']:.2f} %"
        )
    if "min_h" in metrics:
        lines.append(
            f"  min over time of h (worst trajectory) {[round(v, 4) for v in metrics['min_h']['worst']]}"
        )
    lines.append(f"  control effort ∫‖u‖²dt {metrics['control_effort']['mean']:.3g} (mean)")
    return "\n".join(lines)


def _scalars(metrics: dict[str, Any], prefix: str = ""):
    for key, value in metrics.items():
        if isinstance(value, dict):
            yield from _scalars(value, f"{prefix}{key}/")
        elif isinstance(value, bool):
            continue
        elif isinstance(value, int | float) and math.isfinite(value):
            yield f"{prefix}{key}", value


def _floats(key: str, value: Any, size: int) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != size:
        raise ValueError(f"{key} must be a list of {size} floats (the state dimension), got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{key} must be a list of {size} finite floats, got {value!r}")
        out.append(float(v))
    return out


def _positive(key: str, value: Any) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ValueError(f"{key} must be a finite float > 0, got {value!r}")
    return float(value)


def _count(key: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{key} must be an int >= {minimum}, got {value!r}")
    return value
