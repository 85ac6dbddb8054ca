"""Learning through rollouts: rollout gradients against finite differences, the noise, reproducibility, the
smoke run end to end (TensorBoard, checkpoints, the learned layer in another process), DDP, resuming a
killed run, mode (b), and configuration errors raised before training."""

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch
import yaml
from _cli import run_cli
from systems_for_tests import CHAIN_LAYER
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train
from hdsc_torch import load_safety_layer
from hdsc_torch.compare import Suite, compare, exported_checkpoint
from hdsc_torch.experiment import TEST_EPISODES, Experiment, load_config
from hdsc_torch.training import EpisodeData, SafetyLearner

ROOT = Path(__file__).parent.parent
SMOKE = ROOT / "configs" / "smoke.yaml"
D = torch.float64


def chain_learner(**kwargs):
    """A double integrator that must stay in |x₀| < 1 and reach x₀ = 0.8: barrier and Lyapunov rows active."""
    options = dict(
        layer=CHAIN_LAYER,
        task={"target": [0.8], "dims": [0], "tolerance": 0.05},
        x0=[0.3, 0.5],
        T=1.0,
        dt=0.01,
    )
    options.update(kwargs)
    return SafetyLearner(**options)


def test_rollout_gradient_equals_central_finite_differences():
    """d loss / d parameter through 100 closed-loop periods (barrier and Lyapunov rows active, elastic solves
    included) against central differences with the same episodes (common random numbers)."""
    m = chain_learner(checkpoint_every=25)
    ids = torch.arange(6)
    traj = m.rollout(ids, False, 25)
    assert float(traj.elastic.sum()) > 0  # some periods were infeasible and solved elastically
    m.loss_terms(traj)["total"].backward()
    eps = 1e-5
    for name, p in m.named_parameters():
        for i in range(p.numel()):
            with torch.no_grad():
                p.view(-1)[i] += eps
                plus = float(m.loss_terms(m.rollout(ids, False, None))["total"])
                p.view(-1)[i] -= 2 * eps
                minus = float(m.loss_terms(m.rollout(ids, False, None))["total"])
                p.view(-1)[i] += eps
            fd = (plus - minus) / (2 * eps)
            ours = float(p.grad.view(-1)[i])
            assert abs(ours - fd) <= 1e-2 * abs(fd) + 1e-8, (name, i, ours, fd)
            assert abs(fd) > 1e-4, (name, i)  # every parameter matters here: the test can fail


def _judged_elastic(judge, traj, infeasible) -> float:
    """An independent value of the causal `elastic` term: (1/S) Σ_k max(0, −(a + bᵀu_k)) / ‖(a, b)‖ over the
    periods `infeasible` (S, B), with the rows of `judge` (a frozen copy of the layer) at the states the
    loop reached (k ≥ 1) and the rollout's own value at x_0."""
    S, B, n = traj.x.shape[0] - 1, traj.x.shape[1], traj.x.shape[2]
    r = judge.solve(traj.x[:-1].reshape(S * B, n).detach())
    value = r.a + (r.b * traj.u.detach().reshape(S * B, 1, -1)).sum(dim=2)
    norm = torch.linalg.vector_norm(torch.cat([r.a[..., None], r.b], dim=-1), dim=-1)
    ok = r.barrier_in_domain & (traj.alive & infeasible).reshape(S * B, 1)
    shortfall = torch.where(ok, torch.relu(-value) / norm, torch.zeros_like(value)).reshape(S, B, -1)
    shortfall[0] = traj.elastic[0].detach()
    return float(shortfall.sum(dim=2).mean())


def test_the_state_gradient_clip_means_the_same_at_every_batch_size():
    """`state_grad_clip` bounds the gradient of each trajectory's own loss term: one episode alone and the
    same episode four times (the same batch-mean loss) give the same gradient while the clip binds. A bound
    on the gradient of the mean itself would be four times looser in the batch of four."""
    m = chain_learner(state_grad_clip=1e-3)

    def gradient(ids, clip):
        m.zero_grad()
        loss = m.loss_terms(m.rollout(torch.tensor(ids), True, None, None, clip))["total"]
        loss.backward()
        return torch.cat([p.grad.flatten() for p in m.layer.parameters() if p.grad is not None])

    one, four = gradient([3], 1e-3), gradient([3, 3, 3, 3], 1e-3)
    exact = gradient([3], None)
    assert not torch.allclose(one, exact, rtol=1e-3)  # the clip binds
    torch.testing.assert_close(four, one, rtol=1e-12, atol=1e-15)


def test_causal_safety_judges_the_visited_states_at_fixed_gains():
    """With `causal_safety` the elastic and recovery terms keep their values, and the gradient of the
    elastic term in the gains is that of the rollout judged by a frozen copy of the layer after x_0 (central
    differences with common random numbers, over the periods that were infeasible: at a feasible period's
    active row the judged shortfall has a kink at 0), which differs from the rollout's own gradient by the
    direct term."""
    import copy

    m = chain_learner(causal_safety=True)
    plain = chain_learner()
    ids = torch.arange(6)
    traj = m.rollout(ids, False, None)
    ours, theirs = m.loss_terms(traj), plain.loss_terms(traj)
    assert float(ours["elastic"].detach()) > 0  # some periods were infeasible: the term is exercised
    for key in ("elastic", "recovery", "total"):
        assert float(ours[key]) == pytest.approx(float(theirs[key]), rel=1e-12, abs=1e-15), key
    judge = copy.deepcopy(m.layer).requires_grad_(False)
    infeasible = ~traj.flags["feasible"]
    assert _judged_elastic(judge, traj, infeasible) == pytest.approx(float(ours["elastic"]), rel=1e-9)
    params = dict(m.layer.named_parameters())
    causal = torch.autograd.grad(ours["elastic"], list(params.values()), retain_graph=True)
    total = torch.autograd.grad(theirs["elastic"], list(params.values()), allow_unused=True)
    eps, differs = 1e-5, 0
    for (name, p), g, g_total in zip(params.items(), causal, total, strict=True):
        for i in range(p.numel()):
            with torch.no_grad():
                p.view(-1)[i] += eps
                plus = _judged_elastic(judge, m.rollout(ids, False, None), infeasible)
                p.view(-1)[i] -= 2 * eps
                minus = _judged_elastic(judge, m.rollout(ids, False, None), infeasible)
                p.view(-1)[i] += eps
            fd = (plus - minus) / (2 * eps)
            grad = float(g.view(-1)[i])
            assert abs(grad - fd) <= 1e-2 * abs(fd) + 1e-8, (name, i, grad, fd)
            direct = float(g_total.view(-1)[i]) if g_total is not None else 0.0
            differs += abs(direct - fd) > 1e-2 * abs(fd) + 1e-6
    assert differs  # the rollout's own gradient has the direct term: the two are different objectives


def test_rate_term_measures_the_goal_rates_in_units_of_its_tolerance():
    """`rate` = ρ(x_S)/d₀, ρ = (tol/rate_tol)|x₁| for the chain's goal with rate_dims [1];
    without rate_dims it is 0, and its default weight 0 leaves `total` as it was."""
    task = {"target": [0.8], "dims": [0], "tolerance": 0.05, "rate_dims": [1], "rate_tolerance": 0.2}
    m = chain_learner(task=task)
    traj = m.rollout(torch.arange(3), False, None)
    terms = m.loss_terms(traj)
    rho = (0.05 / 0.2) * traj.x[-1, :, 1].abs()  # (B,)
    d0 = (traj.x[0, :, 0] - 0.8).abs()
    expected = (rho / d0).mean()
    assert float(terms["rate"]) == pytest.approx(float(expected), rel=1e-12) and float(expected) > 0
    weighted = chain_learner(task=task, loss={"rate": 2.0}).loss_terms(traj)
    assert float(weighted["total"] - terms["total"]) == pytest.approx(2 * float(expected), rel=1e-9)
    assert float(chain_learner().loss_terms(traj)["rate"]) == 0.0


def test_goal_window_takes_goal_and_rate_as_means_over_the_end_of_the_horizon():
    """With `goal_window` w, `goal` and `rate` are the means of d(x_k)/d₀ and ρ(x_k)/d₀ over the states at
    t_k ≥ T − w (x_S and the round(w/dt) before it); w = 0 is the final state alone, as without the key; the
    other terms are unchanged."""
    task = {"target": [0.8], "dims": [0], "tolerance": 0.05, "rate_dims": [1], "rate_tolerance": 0.2}
    final = chain_learner(task=task)
    traj = final.rollout(torch.arange(3), False, None)
    S = traj.x.shape[0] - 1
    d0 = (traj.x[0, :, 0] - 0.8).abs()
    for w in (0.0, 0.05, 0.3, final.experiment.T):
        m = chain_learner(task=task, goal_window=w)
        terms = m.loss_terms(traj)
        k0 = S - round(w / m.experiment.dt)
        assert 0 <= k0 <= S
        x = traj.x[k0:]  # (S − k0 + 1, B, n): t_k ≥ T − w
        goal = ((x[..., 0] - 0.8).abs() / d0).mean()
        rate = ((0.05 / 0.2) * x[..., 1].abs() / d0).mean()
        assert float(terms["goal"]) == pytest.approx(float(goal), rel=1e-12), w
        assert float(terms["rate"]) == pytest.approx(float(rate), rel=1e-12), w
        for key in ("goal_integral", "effort", "elastic", "recovery", "slack"):
            assert float(terms[key]) == float(final.loss_terms(traj)[key]), (w, key)
    plain = final.loss_terms(traj)
    zero = chain_learner(task=task, goal_window=0.0).loss_terms(traj)
    assert float(zero["goal"]) == float(plain["goal"]) and float(zero["rate"]) == float(plain["rate"])
    longer = chain_learner(task=task, goal_window=0.3).loss_terms(traj)
    assert float(longer["goal"]) != float(plain["goal"])  # the window is exercised


def test_episode_batches_give_every_epoch_whole_however_they_are_iterated():
    """Epoch e of `EpisodeBatches` is a permutation of the N ids in ⌈N/B⌉ batches, whether the caller runs
    each epoch's iterator to its end or takes exactly len() batches and stops (as Lightning does): no epoch
    is empty, and both orders are the same. A state saved mid-epoch resumes at the next batch."""
    from itertools import islice

    from hdsc_torch.training import EpisodeBatches

    N, B = 10, 4
    exhausted, taken = EpisodeBatches(N, B, seed=0), EpisodeBatches(N, B, seed=0)
    for epoch in range(3):
        full = list(exhausted)
        some = list(islice(iter(taken), len(taken)))
        assert len(full) == len(some) == 3, epoch
        assert all(torch.equal(a, b) for a, b in zip(full, some, strict=True)), epoch
        assert sorted(torch.cat(full).tolist()) == list(range(N)), epoch
    assert not torch.equal(torch.cat(list(EpisodeBatches(N, B, 0))), torch.cat(full))  # epochs differ
    resumed, reference = EpisodeBatches(N, B, seed=0), EpisodeBatches(N, B, seed=0)
    next(iter(resumed))
    state = resumed.state_dict()
    fresh = EpisodeBatches(N, B, seed=0)
    fresh.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(list(fresh), list(reference)[1:], strict=True))


def test_rollout_noise_increments_have_variance_sigma2_dt():
    m = chain_learner()
    _, noise = m.experiment.episodes(torch.arange(400), spread=False)  # (S, B, substeps, w)
    h = m.experiment.dt / m.experiment.integrator.substeps
    var = float(noise.var())
    n = noise.numel()
    assert abs(var - h) < 4 * h * math.sqrt(2 / n), (var, h)
    # the diffusion scales them by σ: the first period's change of the last state has variance σ² dt
    x0, noise = m.experiment.episodes(torch.arange(4000), spread=False)
    system = m.experiment.layer.system
    x1 = m.experiment.integrator.step(system, x0, torch.zeros(4000, 1, dtype=D), m.experiment.dt, noise[0])
    dv = x1[:, 1] - x0[:, 1]
    assert abs(float(dv.var()) - 0.2**2 * 0.01) < 4 * 0.2**2 * 0.01 * math.sqrt(2 / 4000)


def test_same_seed_gives_identical_rollouts_and_first_training_step(tmp_path):
    a, b = chain_learner(), chain_learner()
    ids = torch.arange(4)
    ta, tb = a.rollout(ids, True, None), b.rollout(ids, True, None)
    assert torch.equal(ta.x, tb.x) and torch.equal(ta.u, tb.u)
    params = []
    for run in range(2):
        torch.manual_seed(0)
        train.main(
            [
                "fit",
                "--config",
                str(SMOKE),
                "--trainer.max_steps",
                "1",
                "--trainer.default_root_dir",
                str(tmp_path / f"run{run}"),
                "--trainer.logger",
                "false",
                "--data.test_episodes",
                "2",
                "--trainer.val_check_interval",
                "1",
                "--data.val_episodes",
                "2",
            ]
        )
        layer = torch.load(tmp_path / f"run{run}" / "checkpoints" / "safety_layer.pt", weights_only=True)
        params.append(layer["state_dict"])
    assert params[0].keys() == params[1].keys()
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One `python train.py fit --config configs/smoke.yaml` in-process, shared by the tests below."""
    root = tmp_path_factory.mktemp("smoke")
    start = time.perf_counter()
    train.main(["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(root)])
    return root, time.perf_counter() - start


def test_smoke_fit_writes_checkpoints_layer_and_before_after_metrics(smoke_run):
    root, _ = smoke_run  # its time is not asserted: speed is measured in benchmarks/, not in unit tests
    ckpt = root / "checkpoints"
    assert (ckpt / "last.ckpt").is_file() and (ckpt / "safety_layer.pt").is_file()
    report = json.loads((ckpt / "fit_metrics.json").read_text())
    assert report["before"]["trajectories"] == report["after"]["trajectories"] == 16
    assert report["gains"] != {}
    assert not list(ckpt.glob(".*tmp"))
    # the learning curves: every step's training rates and every validation's, as TensorBoard has them
    history = report["history"]
    assert [r["step"] for r in history["train"]] == [0, 1, 2]
    assert [r["step"] for r in history["val"]] == [3]
    logged = _scalars(root, "val/goal_reached_rate")
    assert history["val"][0]["goal_reached_rate"] == pytest.approx(logged[max(logged)], rel=1e-6)
    objectives = _scalars(root, "train/total")
    assert [r["objective"] for r in history["train"]] == pytest.approx(
        [objectives[k] for k in sorted(objectives)], rel=1e-6
    )


def test_last_checkpoint_is_the_latest_step_even_when_the_objective_did_not_improve(tmp_path):
    """With `save_top_k: 0` Lightning's ModelCheckpoint writes nothing, not even last.ckpt (it writes last
    only with a top-k checkpoint); `LastCheckpoint` keeps last.ckpt at the final step all the same."""
    args = ["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(tmp_path)]
    train.main([*args, "--checkpoint.save_top_k", "0"])
    ckpt = tmp_path / "checkpoints"
    assert [p.name for p in ckpt.glob("*.ckpt")] == ["last.ckpt"]
    assert torch.load(ckpt / "last.ckpt", weights_only=False)["global_step"] == 3  # smoke: max_steps 3


@pytest.mark.parametrize("weights", ["best", "last"])
def test_fit_exports_the_best_validated_weights_or_the_last(tmp_path, weights):
    """`export.weights: best` (the default) writes the layer of the checkpoint with the best monitored
    val/objective, and reports that checkpoint; `last` writes the last step's. On the smoke run the
    objective falls with every step, so the monitor is inverted (`mode: max`) to make the best checkpoint
    an earlier one than the last: otherwise both settings would export the same weights."""
    args = ["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(tmp_path)]
    train.main(
        [
            *args,
            "--trainer.max_steps", "4",
            "--trainer.val_check_interval", "1",
            "--checkpoint.save_top_k", "-1",
            "--checkpoint.mode", "max",
            "--export.weights", weights,
        ]
    )  # fmt: skip
    events = sorted((tmp_path / "lightning_logs").glob("version_*/events.out.tfevents.*"))
    acc = EventAccumulator(str(events[0]), size_guidance={"scalars": 0})
    acc.Reload()
    objectives = {e.step + 1: e.value for e in acc.Scalars("val/objective")}  # logged at step − 1
    assert sorted(objectives) == [1, 2, 3, 4]
    ckpt = tmp_path / "checkpoints"
    report = json.loads((ckpt / "fit_metrics.json").read_text())
    if weights == "best":
        step = max(objectives, key=objectives.get)
        assert step != 4  # the test tells best from last only if they differ
        assert report["weights"]["checkpoint"] == str(ckpt / f"step{step}.ckpt")
        assert report["weights"]["val_objective"] == pytest.approx(objectives[step], rel=1e-6)
        source = ckpt / f"step{step}.ckpt"
    else:
        step, source = 4, ckpt / "last.ckpt"
        assert report["weights"]["checkpoint"] is None
    assert report["weights"]["step"] == step
    assert exported_checkpoint(ckpt) == source  # what a comparison suite's `checkpoint: <dir>` evaluates
    state = torch.load(source, weights_only=False)
    assert state["global_step"] == step
    layer = load_safety_layer(ckpt / "safety_layer.pt")
    for name, value in layer.state_dict().items():
        assert torch.equal(value, state["state_dict"][f"layer.{name}"]), name


def test_a_comparison_runs_a_fits_exported_checkpoint_over_the_suites_longer_horizon(smoke_run, tmp_path):
    """`checkpoint: <fit's checkpoint directory>` in a suite: the learner fit exported, rolled out over the
    suite's T (1.5 s) rather than the 1 s it was trained on, from the same episodes as the suite's layers."""
    root, _ = smoke_run
    config = load_config(SMOKE)
    config["model"]["T"] = 1.5
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(config))
    suite = {
        "experiment": "base.yaml",
        "trajectories": 2,
        "controllers": [{"name": "fit", "checkpoint": str(root / "checkpoints")}, {"name": "base"}],
    }
    (tmp_path / "suite.yaml").write_text(yaml.safe_dump(suite))
    rolls, metrics, _ = compare(Suite.load(tmp_path / "suite.yaml"), progress=False)
    assert rolls["fit"].x.shape[:2] == rolls["base"].x.shape[:2] == (151, 2)
    assert torch.equal(rolls["fit"].x[0], rolls["base"].x[0])
    assert bool(torch.isfinite(rolls["fit"].u).all())
    assert not torch.equal(rolls["fit"].u, rolls["base"].u)  # the learned gains, not the config's
    assert set(metrics) == {"fit", "base"}


def test_test_subcommand_evaluates_held_out_episodes_from_the_last_checkpoint(smoke_run, capsys):
    root, _ = smoke_run
    train.main(
        ["test", "--config", str(SMOKE), "--trainer.default_root_dir", str(root), "--ckpt_path", "last"]
    )
    files = sorted(root.glob("lightning_logs/version_*/test_metrics.json"))
    metrics = json.loads(files[-1].read_text())
    assert metrics["trajectories"] == 16 and "goal_reached" in metrics and "violations" in metrics
    after = json.loads((root / "checkpoints" / "fit_metrics.json").read_text())["after"]
    assert metrics["final_distance"] == after["final_distance"]  # the same held-out episodes, the same layer
    assert "goal reached" in capsys.readouterr().out


def test_tensorboard_holds_loss_scalars_gain_histograms_and_an_image(smoke_run):
    root, _ = smoke_run
    events = sorted((root / "lightning_logs").glob("version_*/events.out.tfevents.*"))
    acc = EventAccumulator(str(events[0]), size_guidance={"scalars": 0, "histograms": 0, "images": 0})
    acc.Reload()
    tags = acc.Tags()
    for name in (
        "train/total",
        "train/goal",
        "train/barrier",
        "train/elastic",
        "train/grad_norm",
        "val/objective",
        "val/goal_reached_rate",
        "train/infeasible_rate",
        "train/recovery_rate",
    ):
        assert name in tags["scalars"], name
    assert any(t.startswith("gains/") for t in tags["histograms"])
    assert any(t.startswith("gains/") for t in tags["scalars"])
    assert "val/trajectories" in tags["images"]
    assert (root / "lightning_logs" / "version_0" / "hparams.yaml").is_file()


def test_learned_layer_drives_an_independent_simulation_in_a_fresh_process(smoke_run):
    """A plain Euler loop of the car written here, not hdsc_torch.sim, driven by the loaded layer."""
    root, _ = smoke_run
    script = f"""
import math, torch
from hdsc_torch import load_safety_layer
layer = load_safety_layer({str(root / "checkpoints" / "safety_layer.pt")!r})
x = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 8, dtype=torch.float64)
g = torch.Generator().manual_seed(1)
for _ in range(200):
    u = layer(x)
    assert torch.isfinite(u).all()
    th, v = x[:, 2], x[:, 3]
    dx = torch.stack([v * torch.sin(th), v * torch.cos(th), v * u[:, 0], u[:, 1]], 1)
    noise = 0.1 * torch.randn(8, 2, generator=g, dtype=torch.float64) * math.sqrt(0.01)
    x = x + 0.01 * dx + torch.stack([0 * v, 0 * v, v * noise[:, 0], noise[:, 1]], 1)
print("ok", float(x[:, 1].mean()))
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("ok")


def fit_command(root, *extra):
    """`python train.py fit` on the smoke config, writing under root."""
    return [
        sys.executable,
        "train.py",
        "fit",
        "--config",
        str(SMOKE),
        "--trainer.default_root_dir",
        str(root),
        *extra,
    ]


def fit_in_process(root, extra, capsys) -> tuple[int, str]:
    """`fit_command(root, *extra)` run in this process (`tests/_cli.py`): (exit status, standard error)."""
    return run_cli(train.main, fit_command(root, *extra)[2:], capsys)


def test_ddp_two_cpu_processes_end_with_identical_parameters_and_draw_different_noise(tmp_path):
    cmd = fit_command(tmp_path, "--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu")
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    ranks = sorted(tmp_path.glob("lightning_logs/version_*/ranks/rank*.pt"))
    assert len(ranks) == 2
    r0, r1 = (torch.load(p, weights_only=True) for p in ranks)
    assert torch.equal(r0["parameters"], r1["parameters"])
    assert r0["noise_fingerprint"] != r1["noise_fingerprint"]
    assert "distributed_backend=gloo" in out.stdout + out.stderr


def test_a_killed_run_resumes_from_its_last_checkpoint_bit_identical_to_an_uninterrupted_run(tmp_path):
    """SIGKILL mid-fit, `--ckpt_path last`: every file whole, and the resumed run ends with exactly the
    parameters, the exported layer and the episode order of a run that was never interrupted."""
    cmd = fit_command(
        tmp_path,
        "--trainer.max_steps",
        "200",
        "--checkpoint.every_n_train_steps",
        "1",
        "--data.train_episodes",
        "1000",
    )
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = tmp_path / "checkpoints" / "last.ckpt"
    deadline = time.time() + 300
    step = 0
    while time.time() < deadline and step < 3:
        time.sleep(0.5)
        if last.is_file():
            try:
                step = torch.load(last, weights_only=False)["global_step"]
            except Exception:  # written atomically: this would be a failure of the atomic write
                raise AssertionError("last.ckpt was unreadable while the run was writing it") from None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert step >= 3
    killed_at = torch.load(last, weights_only=False)["global_step"]
    for path in (tmp_path / "checkpoints").glob("*.ckpt"):
        torch.load(path, weights_only=False)  # every checkpoint file is whole
    cmd2 = cmd[:]
    cmd2[cmd2.index("200")] = str(killed_at + 2)
    out = subprocess.run(
        [*cmd2, "--ckpt_path", "last"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Restoring states from the checkpoint" in out.stdout + out.stderr
    resumed = torch.load(last, weights_only=False)
    assert resumed["global_step"] == killed_at + 2
    whole = tmp_path / "uninterrupted"
    cmd3 = fit_command(whole, *cmd2[cmd2.index("--trainer.max_steps") :])
    out = subprocess.run(cmd3, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    reference = torch.load(whole / "checkpoints" / "last.ckpt", weights_only=False)
    assert reference["global_step"] == killed_at + 2
    assert resumed["state_dict"].keys() == reference["state_dict"].keys()
    for key, value in reference["state_dict"].items():
        assert torch.equal(resumed["state_dict"][key], value), key
    layers = [torch.load(d / "checkpoints" / "safety_layer.pt", weights_only=True) for d in (tmp_path, whole)]
    for key, value in layers[1]["state_dict"].items():
        assert torch.equal(layers[0]["state_dict"][key], value), key


def test_a_step_with_non_finite_gradients_is_skipped(tmp_path):
    """A loss whose gradient is NaN: the step is skipped (parameters unchanged), counted and logged."""
    import pytorch_lightning as pl

    from hdsc_torch.training import EpisodeData

    m = chain_learner()
    _poison(m)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    logged = {}

    class Capture(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            logged.update({k: float(v) for k, v in trainer.callback_metrics.items()})

    # A skipped step does not advance `global_step`, so one epoch (2 batches) bounds the run.
    trainer = pl.Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        limit_val_batches=0,
        callbacks=[Capture()],
        default_root_dir=tmp_path,
    )
    trainer.fit(m, datamodule=EpisodeData(batch_size=2, train_episodes=4, val_episodes=2, test_episodes=2))
    assert trainer.global_step == 0
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in before.items())
    assert logged["train/skipped_step"] == 1.0 and logged["train/nonfinite_grads"] > 0


def _poison(m):
    """Make every step's gradient NaN (the loss value stays finite)."""
    original = m.loss_terms

    def poisoned(traj):
        terms = original(traj)
        terms["total"] = terms["total"] + 0.0 * torch.sqrt(-m.experiment.layer.lyapunov.d.abs() - 1.0)
        return terms

    m.loss_terms = poisoned


def test_a_run_whose_every_step_is_non_finite_stops_with_its_checkpoint_intact(tmp_path):
    """Every step non-finite: after `max_skipped_steps` in a row the run stops with TrainingStoppedError
    naming the non-finite gradients; last.ckpt was written first, loads, and holds the initial parameters;
    it does not run on (a skipped step does not count toward max_steps: without the stop, it never ends)."""
    import pytorch_lightning as pl
    from pytorch_lightning.callbacks import ModelCheckpoint

    from hdsc_torch.training import EpisodeData, TrainingStoppedError

    m = chain_learner(max_skipped_steps=3)
    _poison(m)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    trainer = pl.Trainer(
        max_steps=5,
        max_epochs=-1,
        logger=False,
        enable_progress_bar=False,
        limit_val_batches=0,
        callbacks=[ModelCheckpoint(dirpath=tmp_path / "checkpoints")],
        default_root_dir=tmp_path,
    )
    data = EpisodeData(batch_size=2, train_episodes=100, val_episodes=2, test_episodes=2)
    with pytest.raises(TrainingStoppedError, match=r"3 consecutive steps were skipped.*non-finite gradients"):
        trainer.fit(m, datamodule=data)
    saved = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert saved["global_step"] == 0
    for key, value in before.items():
        assert torch.equal(saved["state_dict"][key], value), key


def test_a_step_that_would_overflow_a_gain_is_undone_and_named(tmp_path):
    """lr = 1e4 on log-gains: exp overflows after one Adam step; the step is undone (the parameters stay
    finite, as before) and, repeated, stops the run with a message that names the gain and lr."""
    import pytorch_lightning as pl

    from hdsc_torch.training import EpisodeData, TrainingStoppedError

    m = chain_learner(lr=1e4, max_skipped_steps=2)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    trainer = pl.Trainer(
        max_steps=5,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        limit_val_batches=0,
        default_root_dir=tmp_path,
    )
    data = EpisodeData(batch_size=2, train_episodes=100, val_episodes=2, test_episodes=2)
    with pytest.raises(
        TrainingStoppedError, match=r"would have made .*log_.* non-finite .*model\.lr = 10000"
    ):
        trainer.fit(m, datamodule=data)
    for key, value in before.items():
        assert torch.equal(m.state_dict()[key], value), key


def test_mode_b_trains_a_policy_against_a_frozen_layer(tmp_path):
    m = chain_learner(policy={"hidden": [8]}, train_layer=False)
    opt = m.configure_optimizers()
    before_layer = {k: v.clone() for k, v in m.experiment.layer.state_dict().items()}
    before_policy = [p.detach().clone() for p in m.experiment.policy.parameters()]
    loss = m.loss_terms(m.rollout(torch.arange(4), True, None))["total"]
    loss.backward()
    opt.step()
    assert all(torch.equal(v, m.experiment.layer.state_dict()[k]) for k, v in before_layer.items())
    assert any(
        not torch.equal(a, b) for a, b in zip(before_policy, m.experiment.policy.parameters(), strict=True)
    )
    u_ref = m.experiment.reference(torch.randn(16, 2, dtype=D) * 10)
    assert bool((u_ref.abs() <= 2.0).all())  # the policy's reference lies in the box


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--data.trajectoriess", "5"], "trajectoriess"),
        (["--model.dt", "fast"], "model.dt"),
        (["--data.test_episodes", "0"], "data.test_episodes must be an int >= 1, got 0"),
        (["--model.x0", "[3.0, 2.3, 0.0, 1.0]"], r"model.x0 must lie in every tower's domain"),
        (["--model.x0", "[0.0, 0.0, 0.0, 30.0]"], r"model.x0 must lie in every tower's domain"),
        (["--model.loss", "{goal: 1.0, goall: 2.0}"], "model.loss has unknown key 'goall'"),
    ],
)
def test_bad_input_is_a_clear_error_before_training(tmp_path, capsys, args, message):
    """In-process (`train.main`, what `python train.py` runs); the test after it runs one case as a
    separate `python train.py`, for its exit status."""
    status, err = fit_in_process(tmp_path, args, capsys)
    assert status != 0
    assert message in err or re.search(message, err), err[-2000:]
    assert not (tmp_path / "checkpoints").exists()  # nothing was trained


def test_a_bad_option_ends_python_train_py_with_status_2_and_one_line(tmp_path):
    out = subprocess.run(
        fit_command(tmp_path, "--model.dt", "fast"), cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 2, out.stderr[-2000:]
    assert "model.dt" in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert [line.startswith("error: ") for line in out.stderr.splitlines()].count(True) == 1, out.stderr
    assert not (tmp_path / "checkpoints").exists()


def test_training_keys_are_the_learner_arguments_the_experiment_does_not_take():
    import inspect

    from hdsc_torch.experiment import TRAINING_KEYS, Experiment

    learner = set(inspect.signature(SafetyLearner.__init__).parameters) - {"self", "experiment"}
    experiment = set(inspect.signature(Experiment.__init__).parameters) - {"self"}
    assert learner - experiment == TRAINING_KEYS and experiment <= learner


def test_unknown_key_inside_the_layer_section_is_named(tmp_path):
    config = load_config(SMOKE)
    config["model"]["layer"]["lyapunov"]["upsilonn"] = [1.0]
    with pytest.raises(ValueError, match="lyapunov tower has unknown key 'upsilonn'"):
        SafetyLearner(**config["model"])
    assert TEST_EPISODES > 0


def test_fit_with_a_relative_degree_one_lyapunov_tower_exports_a_layer(tmp_path):
    """A Lyapunov tower of r_l = 1 has no weights υ_i: its empty `log_weights` must not reach TensorBoard's
    histogram (which raised "The input has no element" after step 1), and the fit must end with a layer."""
    config = {
        "seed_everything": 0,
        "trainer": {
            "max_steps": 2,
            "val_check_interval": 2,
            "check_val_every_n_epoch": None,
            "num_sanity_val_steps": 0,
            "log_every_n_steps": 1,
            "enable_progress_bar": False,
            "enable_model_summary": False,
        },
        "model": {
            "layer": {
                "system": {"class": "ChainOfIntegrators", "kwargs": {"order": 2, "sigma": 0.1}},
                "barriers": [
                    {
                        "function": {
                            "class": "Ball",
                            "kwargs": {"center": [-3.0], "radius": 0.5, "dims": [0], "safe": "outside"},
                        },
                        "relative_degree": 2,
                    }
                ],
                "lyapunov": {
                    "function": {
                        "class": "QuadraticLyapunov",
                        "kwargs": {"goal": [1.0, 0.0], "dims": [0, 1]},
                    },
                    "relative_degree": 1,
                },
                "u_lo": [-2.0],
                "u_hi": [2.0],
            },
            "task": {"target": [1.0], "dims": [0], "tolerance": 0.2},
            "x0": [0.0, 0.2],
            "T": 0.5,
            "dt": 0.05,
        },
        "data": {"batch_size": 2, "train_episodes": 4, "val_episodes": 2, "test_episodes": 4},
    }
    path = tmp_path / "chain_rl1.yaml"
    path.write_text(yaml.safe_dump(config))
    train.main(["fit", "--config", str(path), "--trainer.default_root_dir", str(tmp_path)])
    assert (tmp_path / "checkpoints" / "safety_layer.pt").is_file()


def test_an_explicit_checkpoint_keeps_the_config_and_command_line_settings(tmp_path, capsys):
    """`--ckpt_path <file>` resumes the weights with the settings given now (T, lr), not the checkpoint's
    saved hyperparameters; a checkpoint of another structure (a barrier fewer) is refused by name."""
    status, err = fit_in_process(tmp_path / "a", ["--trainer.max_steps", "3"], capsys)
    assert status == 0, err[-3000:]
    ckpt = tmp_path / "a" / "checkpoints" / "last.ckpt"
    extra = ["--trainer.max_steps", "6", "--model.T", "0.5", "--model.lr", "0.02", "--ckpt_path", str(ckpt)]
    status, err = fit_in_process(tmp_path / "b", extra, capsys)
    assert status == 0, err[-3000:]
    resumed = torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", weights_only=False)
    assert resumed["global_step"] == 6
    assert resumed["hyper_parameters"]["T"] == 0.5
    assert [g["lr"] for g in resumed["optimizer_states"][0]["param_groups"]] == [0.02]
    config = load_config(SMOKE)
    del config["model"]["layer"]["barriers"][2]
    fewer = tmp_path / "fewer.yaml"
    fewer.write_text(yaml.safe_dump(config))
    argv = ["fit", "--config", str(fewer), "--trainer.default_root_dir", str(tmp_path / "c")]
    status, err = run_cli(train.main, [*argv, "--ckpt_path", str(ckpt)], capsys)
    assert status == 2, err[-3000:]
    assert "the checkpoint does not fit the configured model" in err
    assert "layer.barriers.2" in err
    assert "Traceback" not in err


def _scalars(root: Path, tag: str) -> dict[int, float]:
    """step → value of a TensorBoard scalar, over every version of the run's logs."""
    values: dict[int, float] = {}
    for events in sorted((root / "lightning_logs").glob("version_*/events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            values.update({e.step: e.value for e in acc.Scalars(tag)})
    return values


def test_the_cosine_schedule_sets_both_rates_at_every_step_and_resumes_its_count_and_curves(tmp_path, capsys):
    """`lr_schedule: cosine`: the logged rates of the gains and of the policy at step k are
    lr · (f + (1 − f)·½(1 + cos(πk/N))) for N = trainer.max_steps; a fit resumed with a longer
    max_steps continues from the checkpoint's step (the rates are a function of the step count alone)."""
    f, lr, policy_lr = 0.2, 0.1, 0.01
    args = ["--model.lr_schedule", "cosine", "--model.lr_final", str(f), "--model.policy", "{hidden: [4]}"]
    args += ["--model.policy_lr", str(policy_lr), "--trainer.max_steps", "4"]
    status, err = fit_in_process(tmp_path, args, capsys)
    assert status == 0, err[-3000:]

    def expected(k: int, N: int) -> float:
        return f + (1 - f) * 0.5 * (1 + math.cos(math.pi * k / N))

    gains, policy = _scalars(tmp_path, "train/lr_gains"), _scalars(tmp_path, "train/lr_policy")
    assert sorted(gains) == [0, 1, 2, 3]
    for k in range(4):
        assert gains[k] == pytest.approx(lr * expected(k, 4), rel=1e-6)
        assert policy[k] == pytest.approx(policy_lr * expected(k, 4), rel=1e-6)
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    rates = [g["lr"] for g in ckpt["optimizer_states"][0]["param_groups"]]
    assert rates == pytest.approx(
        [lr * expected(3, 4), policy_lr * expected(3, 4)], rel=1e-12
    )  # the last step's
    longer = [*args[:-1], "6", "--ckpt_path", "last"]
    status, err = fit_in_process(tmp_path, longer, capsys)
    assert status == 0, err[-3000:]
    gains = _scalars(tmp_path, "train/lr_gains")
    assert gains[4] == pytest.approx(lr * expected(4, 6), rel=1e-6)  # not lr · expected(0, 6): not restarted
    assert gains[5] == pytest.approx(lr * expected(5, 6), rel=1e-6)
    history = json.loads((tmp_path / "checkpoints" / "fit_metrics.json").read_text())["history"]
    assert [r["step"] for r in history["train"]] == [
        0,
        1,
        2,
        3,
        4,
        5,
    ]  # the curves continue across the resume


def test_last_or_none_starts_afresh_and_test_without_a_checkpoint_says_what_it_measures(tmp_path, capsys):
    """`--ckpt_path last_or_none` with no last.ckpt trains from the config (where `last` is an error,
    tests/test_bad_input.py); `test` without `--ckpt_path` says that it measures the initial gains."""
    from hdsc_torch.cli import main

    root = tmp_path / "run"
    common = ["--config", str(SMOKE), "--trainer.default_root_dir", str(root), "--data.test_episodes", "4"]
    main(["fit", *common, "--trainer.max_steps", "1", "--ckpt_path", "last_or_none"])
    assert torch.load(root / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 1
    capsys.readouterr()
    main(["test", *common])
    assert "no --ckpt_path given, so this measures the config's initial gains" in capsys.readouterr().err


def test_fit_without_a_progress_bar_prints_a_line_per_validation(tmp_path, capsys):
    """`enable_progress_bar: false` (the smoke config): each validation prints its step and figures."""
    from hdsc_torch.cli import main

    common = [
        "--config",
        str(SMOKE),
        "--trainer.default_root_dir",
        str(tmp_path),
        "--data.test_episodes",
        "4",
    ]
    main(["fit", *common, "--trainer.max_steps", "2", "--trainer.val_check_interval", "1"])
    out = capsys.readouterr().out
    assert "step 1/2: val/objective" in out and "step 2/2: val/objective" in out
    assert "at the goal at T" in out


def test_a_learner_composed_around_an_experiment_trains_and_reloads_from_its_checkpoint(tmp_path):
    """`SafetyLearner(Experiment(...), lr=…)`: the experiment's layer is the one trained (composition),
    the checkpoint records the flat keys, and `load_from_checkpoint` rebuilds the learner with its gains."""
    experiment = Experiment(
        CHAIN_LAYER, {"target": [0.8], "dims": [0], "tolerance": 0.05}, [0.3, 0.5], T=1.0, dt=0.01
    )
    learner = SafetyLearner(experiment, lr=0.05)
    assert learner.experiment is experiment and learner.layer is experiment.layer
    assert learner.hparams["layer"] == experiment.config()["layer"] and learner.hparams["lr"] == 0.05
    before = dict(learner.gains())
    trainer = pl.Trainer(
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        default_root_dir=tmp_path,
        accelerator="cpu",
        devices=1,
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        trainer.fit(learner, datamodule=EpisodeData(batch_size=4, train_episodes=64, val_episodes=4))
    assert learner.gains() != before
    path = tmp_path / "composed.ckpt"
    trainer.save_checkpoint(path)
    reloaded = SafetyLearner.load_from_checkpoint(path)
    assert reloaded.gains() == learner.gains() and reloaded.lr == 0.05 and reloaded.experiment.T == 1.0
    with pytest.raises(ValueError, match="an experiment or its keys, not both: got experiment and layer"):
        SafetyLearner(experiment, layer=CHAIN_LAYER)
    with pytest.raises(ValueError, match=r"needs an experiment, or the model keys layer, task and x0"):
        SafetyLearner(lr=0.05)
