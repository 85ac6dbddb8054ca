"""The comparison command: a tiny suite run twice gives bit-identical rollouts and tables (deterministic
given its seeds), every controller is measured against the base config's obstacles, and the outputs and
errors are what the module documents."""

from pathlib import Path

import pytest
import torch
import yaml

from hdsc_torch.compare import Suite, compare, main

ROOT = Path(__file__).parent.parent


def tiny_suite(tmp_path: Path, **extra) -> Path:
    config = yaml.safe_load((ROOT / "configs" / "car_three_obstacles.yaml").read_text())
    config["model"]["T"] = 0.3
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(config))
    hocbf = [
        {"kind": "hocbf", "function": b["function"], "relative_degree": 2, "alpha": [4.0, 4.0]}
        for b in config["model"]["layer"]["barriers"]
    ]
    suite = {
        "experiment": "base.yaml",
        "trajectories": 3,
        "controllers": [
            {"name": "clf", "label": "CLF only", "set": {"model.layer.barriers": []}},
            {"name": "hocbf", "set": {"model.layer.barriers": hocbf}},
            {"name": "hdscbf", "set": {"model.layer.lyapunov.d": -2.0}},
        ],
        **extra,
    }
    path = tmp_path / "suite.yaml"
    path.write_text(yaml.safe_dump(suite))
    return path


def test_a_tiny_comparison_is_deterministic_and_measures_every_controller_by_the_base_obstacles(tmp_path):
    suite = Suite.load(tiny_suite(tmp_path))
    rolls1, metrics1, _ = compare(suite, progress=False)
    rolls2, metrics2, _ = compare(suite, progress=False)
    for name in rolls1:
        assert torch.equal(rolls1[name].x, rolls2[name].x)
        assert torch.equal(rolls1[name].u, rolls2[name].u)
        assert rolls1[name].h.shape[2] == 3  # the CLF-only layer has no barrier, the base config has three
    drop = lambda m: m.replace(wall_seconds=None)  # noqa: E731
    assert [drop(m) for m in metrics1.values()] == [drop(m) for m in metrics2.values()]
    # the same episodes for every controller: the same start, different controls
    assert torch.equal(rolls1["clf"].x[0], rolls1["hdscbf"].x[0])
    assert not torch.equal(rolls1["clf"].u, rolls1["hdscbf"].u)
    assert metrics1["clf"].label == "CLF only" and metrics1["hocbf"].label == "hocbf"


def test_the_command_writes_tables_figures_and_tensorboard(tmp_path, capsys):
    out = tmp_path / "out"
    metrics = main(["--suite", str(tiny_suite(tmp_path)), "--trajectories", "2", "--output", str(out)])
    assert set(metrics) == {"clf", "hocbf", "hdscbf"}
    for name in ("metrics.csv", "metrics.md", "metrics.json", "bands.png", "samples.png"):
        assert (out / name).stat().st_size > 0, name
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("controller,violations")
    assert list((out / "tensorboard").iterdir())
    assert "| CLF only | 0/2 |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "change, message",
    [
        ({"controllers": []}, "suite.controllers must be a non-empty list"),
        ({"controllers": [{"name": "a b"}]}, r"suite.controllers\[0\].name must be"),
        ({"controllers": [{"name": "a", "sett": {}}]}, "sett"),
        ({"controllers": [{"name": "a", "layer": "x.pt", "checkpoint": "y.ckpt"}]}, "at most one"),
        ({"trajectoriess": 3}, "trajectoriess"),
    ],
)
def test_a_bad_suite_is_an_error_that_names_the_key(tmp_path, change, message):
    path = tiny_suite(tmp_path)
    spec = yaml.safe_load(path.read_text())
    spec.update(change)
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ValueError, match=message):
        Suite.load(path)


def test_a_missing_layer_file_is_named(tmp_path):
    path = tiny_suite(tmp_path, controllers=[{"name": "learned", "layer": "missing.pt"}])
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        compare(Suite.load(path), progress=False)


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "compare").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_suite_builds_its_controllers_inside_their_domains(path):
    """Each shipped suite loads, and each controller that needs no trained file builds its closed loop
    (the experiment checks x0 against every tower's domain, e.g. the arm's HOCBF gains)."""
    from hdsc_torch.compare import build_experiment

    suite = Suite.load(path)
    assert suite.trajectories >= 1000
    for controller in suite.controllers:
        if controller.layer is None and controller.checkpoint is None:
            experiment = build_experiment(suite, controller)
            assert bool(experiment.solve(experiment.x0[None]).in_domain.all())
