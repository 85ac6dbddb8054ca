"""Configs and the evaluation command: every shipped config builds and starts in every tower's domain, the
evaluation writes its results, the episodes are reproducible, bad configs are clear errors naming the key."""

import copy
import json
from pathlib import Path

import pytest
import torch

from hdsc_torch import load_safety_layer
from hdsc_torch.evaluate import main as evaluate
from hdsc_torch.experiment import TEST_EPISODES, Experiment, load_config, set_dotted, summary

CONFIGS = Path(__file__).parent.parent / "configs"
D = torch.float64


def test_evaluate_cli_writes_metrics_layer_figure_and_events(tmp_path, capsys):
    metrics = evaluate(
        [
            "--config",
            str(CONFIGS / "smoke.yaml"),
            "--trajectories",
            "6",
            "--output",
            str(tmp_path),
            "--set",
            "model.layer.lyapunov.d=-1.5",
        ]
    )
    assert metrics.trajectories == 6 and metrics.periods == 100
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved == metrics.to_dict()
    layer = load_safety_layer(tmp_path / "safety_layer.pt")
    assert float(layer.lyapunov.d) == -1.5  # the --set override reached the layer
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000
    assert any((tmp_path / "tensorboard").iterdir())
    printed = capsys.readouterr().out
    assert "violations" in printed and "goal reached" in printed and "recovery" in printed
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind
    again = evaluate(
        [
            "--config",
            str(CONFIGS / "smoke.yaml"),
            "--trajectories",
            "6",
            "--output",
            str(tmp_path),
            "--layer",
            str(tmp_path / "safety_layer.pt"),
        ]
    )
    assert again.final_distance == metrics.final_distance  # a saved layer evaluates the same


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_config_builds_and_starts_inside_every_tower_domain(path):
    config = load_config(path)
    experiment = Experiment.from_config(config)  # checks x0 against every tower's domain
    result = experiment.solve(experiment.x0[None])
    assert bool(result.in_domain.all()) and bool(torch.isfinite(result.u).all())
    assert set(config) >= {"seed_everything", "trainer", "model", "data"}
    if path.stem != "smoke":
        assert config["data"]["test_episodes"] >= 1000


def test_summary_reports_safety_and_task_side_by_side():
    config = load_config(CONFIGS / "smoke.yaml")
    _, metrics = Experiment.from_config(config).held_out(3)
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


def test_episodes_are_reproducible_and_distinct():
    config = load_config(CONFIGS / "smoke.yaml")
    a, b = (Experiment.from_config(copy.deepcopy(config)) for _ in range(2))
    ids = torch.arange(TEST_EPISODES, TEST_EPISODES + 4)
    x0a, na = a.episodes(ids, spread=True)
    x0b, nb = b.episodes(ids, spread=True)
    assert torch.equal(x0a, x0b) and torch.equal(na, nb)
    assert not torch.equal(na[:, 0], na[:, 1])  # each episode its own path
    ra, rb = a.episode_rollout(ids), b.episode_rollout(ids)
    assert torch.equal(ra.x, rb.x) and torch.equal(ra.u, rb.u)
    x0c, nc = a.episodes(ids[1:], spread=True)  # an episode does not depend on its batch
    assert torch.equal(nc[:, 0], na[:, 1]) and torch.equal(x0c[0], x0a[1])


def base():
    return load_config(CONFIGS / "car_single_obstacle.yaml")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["model"]["layer"].update(gammma=1.0), "layer has unknown key 'gammma'"),
        (
            lambda c: c["model"]["layer"]["barriers"][0].update(alpah=[1.0, 1.0]),
            "barrier tower has unknown key 'alpah'",
        ),
        (lambda c: c["model"].update(dt="fast"), r"model.dt must be a finite float > 0, got 'fast'"),
        (lambda c: c["model"].update(x0=[0.0, 0.0]), r"model.x0 must be a list of 4 floats"),
        (
            lambda c: c["model"].update(x0=[3.0, 2.3, 0.0, 1.0]),  # inside the obstacle
            r"model.x0 must lie in every tower's domain .* barriers\[0\]: .*psi_0\(x\) = -0.32",
        ),
        (
            lambda c: c["model"]["layer"]["lyapunov"].update(d=-10.0),  # χ_1(x0) = d + 4 v0 < 0
            r"model.x0 must lie in every tower's domain .* lyapunov: .*chi_1\(x\)",
        ),
        (
            lambda c: c["model"]["task"].update(dims=[0, 7]),
            r"task dims must be state indices in 0 … 3, got \[7\]",
        ),
        (lambda c: c["model"].update(integrator={"method": "heun"}), "method must be 'euler' or 'rk4'"),
        (
            lambda c: c["model"].update(integrator={"methd": "rk4"}),
            "model.integrator has unknown key 'methd'",
        ),
    ],
)
def test_bad_configs_are_clear_errors_naming_the_key(edit, message):
    config = base()
    edit(config)
    with pytest.raises(ValueError, match=message):
        Experiment.from_config(config)


def test_set_dotted_reaches_every_list_element_and_rejects_unknown_paths():
    config = base()
    set_dotted(config, "model.layer.barriers.*.gamma", [2.0, 3.0])
    assert config["model"]["layer"]["barriers"][0]["gamma"] == [2.0, 3.0]
    with pytest.raises(ValueError, match="no entry 'lyapunovv'"):
        set_dotted(config, "model.layer.lyapunovv.d", 1.0)


def test_evaluate_a_layer_file_counts_violations_against_the_config_s_barriers(tmp_path):
    """`hdsc-evaluate --config B --layer A.pt`, B = A's obstacles plus one on the car's path that A's layer
    does not know: the trajectories that enter it are counted (20/20 here), with a warning that the
    barriers differ; metrics.json records the barriers counted. Against A itself, 0/20."""
    import yaml

    from hdsc_torch import SafetyLayer

    config = yaml.safe_load((CONFIGS / "smoke.yaml").read_text())
    SafetyLayer.from_config(config["model"]["layer"]).save(tmp_path / "A.pt")
    common = ["--layer", str(tmp_path / "A.pt"), "--trajectories", "20"]
    own = evaluate(["--config", str(CONFIGS / "smoke.yaml"), *common, "--output", str(tmp_path / "a")])
    assert own.violations.count == 0
    world = copy.deepcopy(config)
    extra = copy.deepcopy(world["model"]["layer"]["barriers"][0])
    extra["function"]["kwargs"].update(center=[-0.15, 0.6], radius=0.1)  # on the path at t ≈ 0.5 s
    world["model"]["layer"]["barriers"].append(extra)
    (tmp_path / "B.yaml").write_text(yaml.safe_dump(world))
    with pytest.warns(UserWarning, match="violations are counted against the config's barriers"):
        metrics = evaluate(["--config", str(tmp_path / "B.yaml"), *common, "--output", str(tmp_path / "b")])
    assert metrics.violations.count == 20
    assert len(metrics.violations_counted_against) == 4
    assert metrics.violations_counted_against[-1]["kwargs"]["center"] == [-0.15, 0.6]
