"""Configs and the command line: every shipped config builds and starts in every tower's domain, the CLI
writes its results, and bad configs are clear errors that name the key."""

import copy
import json
from pathlib import Path

import pytest
import torch

from hdsc_torch import load_safety_layer
from hdsc_torch.experiment import Experiment, load_config, summary

CONFIGS = Path(__file__).parent.parent / "configs"
D = torch.float64


def test_train_cli_runs_the_default_config(tmp_path, capsys):
    import train

    metrics = train.main(["--trajectories", "4", "--T", "0.3", "--output", str(tmp_path)])
    assert metrics["trajectories"] == 4 and metrics["periods"] == 30
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["violations"] == metrics["violations"] and saved["goal_reached"] == metrics["goal_reached"]
    layer = load_safety_layer(tmp_path / "safety_layer.pt")
    assert layer.system.config()["class"] == "Unicycle"
    assert any((tmp_path / "tensorboard").iterdir())
    printed = capsys.readouterr().out
    assert "violations" in printed and "goal reached" in printed and "recovery" in printed
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_config_builds_and_starts_inside_every_tower_domain(path):
    experiment = Experiment.from_config(load_config(path))  # checks x0 against every tower's domain
    result = experiment.controller.solve(experiment.x0[None])
    assert bool(result.in_domain.all()) and bool(torch.isfinite(result.u).all())
    assert experiment.goal is not None and experiment.trajectories >= 1000


def test_summary_reports_safety_and_task_side_by_side():
    config = load_config(CONFIGS / "car_three_obstacles.yaml")
    config["simulation"].update(trajectories=3, T=0.2)
    _, metrics = Experiment.from_config(config).run(progress=False)
    text = summary(metrics)
    for word in (
        "violations",
        "bridge-corrected",
        "goal reached",
        "final distance",
        "recovery",
        "infeasible",
    ):
        assert word in text


def test_the_same_seed_gives_the_same_rollout():
    config = load_config(CONFIGS / "car_single_obstacle.yaml")
    config["simulation"].update(trajectories=5, T=0.3)
    runs = [Experiment.from_config(copy.deepcopy(config)).run(progress=False)[0] for _ in range(2)]
    assert torch.equal(runs[0].x, runs[1].x) and torch.equal(runs[0].u, runs[1].u)


def base():
    return load_config(CONFIGS / "car_single_obstacle.yaml")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["simulation"].update(trajectoriess=5), "simulation has unknown key 'trajectoriess'"),
        (lambda c: c["layer"].update(gammma=1.0), "layer has unknown key 'gammma'"),
        (
            lambda c: c["layer"]["barriers"][0].update(alpah=[1.0, 1.0]),
            "barrier tower has unknown key 'alpah'",
        ),
        (lambda c: c.update(simulaton={}), "config has unknown key 'simulaton'"),
        (
            lambda c: c["simulation"].update(dt="fast"),
            r"simulation.dt must be a finite float > 0, got 'fast'",
        ),
        (
            lambda c: c["simulation"].update(trajectories=0),
            r"simulation.trajectories must be an int >= 1, got 0",
        ),
        (lambda c: c["simulation"].update(x0=[0.0, 0.0]), r"simulation.x0 must be a list of 4 floats"),
        (
            lambda c: c["simulation"].update(x0=[3.0, 2.3, 0.0, 1.0]),  # inside the obstacle
            r"simulation.x0 must lie in every tower's domain .* barriers\[0\]: .*psi_0\(x\) = -0.32",
        ),
        (
            lambda c: c["layer"]["lyapunov"].update(d=-10.0),  # χ_1(x0) = d + 4 v0 < 0
            r"simulation.x0 must lie in every tower's domain .* lyapunov: .*chi_1\(x\)",
        ),
        (lambda c: c["task"].update(dims=[0, 7]), r"task dims must be state indices in 0 … 3, got \[7\]"),
        (lambda c: c["simulation"].update(integrator={"method": "heun"}), "method must be 'euler' or 'rk4'"),
    ],
)
def test_bad_configs_are_clear_errors_naming_the_key(edit, message):
    config = base()
    edit(config)
    with pytest.raises(ValueError, match=message):
        Experiment.from_config(config)
