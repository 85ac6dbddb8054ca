"""Regenerate docs/results.md: the paper's two experiments, every controller, N held-out rollouts each.

    python scripts/results.py                                  # both suites, N = 1000 per controller
    python scripts/results.py --suites car_three_obstacles     # one suite (the other's section is kept)
    python scripts/results.py --suites elastic_pendulum --trajectories 100

It trains what a suite needs when its files are missing (`NEEDS`: `python train.py fit` for the car's
learned gains, mode a; `--config configs/car_three_obstacles_policy.yaml` for mode b;
`--config configs/elastic_pendulum_learn.yaml` for the pendulum's learned gains,
`configs/elastic_pendulum_policy.yaml` for its mode b, `configs/elastic_arm_learn.yaml` and
`configs/elastic_arm_policy.yaml` for the arm's, `configs/acc_headway_learn.yaml` and
`configs/acc_gap_learn.yaml` for the noise benchmarks' learned gains, each written again at every σ of
its suite: `SIGMA_VARIANTS`), runs
`hdsc_torch.compare` on configs/compare/car_three_obstacles.yaml, elastic_pendulum.yaml, elastic_arm.yaml,
acc_headway.yaml and acc_gap.yaml (`python scripts/results.py --suites acc_headway acc_gap`: the ACC noise
benchmarks of issue 24, whose sections also list what `hdsc_torch.admissibility` says of their gains),
writes tables, figures and its section (`section.md`: the machine, N, the seeds, every constant, the table,
the figures) to docs/results/<suite>/, and rewrites the part of docs/results.md between the `generated`
markers from the sections present. The discussion outside the markers is written by hand from those
numbers.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hdsc_torch._io import write_text_atomic  # noqa: E402
from hdsc_torch.compare import Suite, compare, markdown_table, write_results  # noqa: E402

SUITES = ["car_three_obstacles", "elastic_pendulum", "elastic_arm", "acc_headway", "acc_gap"]
#: per suite, the trained files it reads and the `train.py` command that makes each
NEEDS = {
    "car_three_obstacles": {
        ROOT / "runs/car_three_obstacles/checkpoints/safety_layer.pt": ["fit"],
        ROOT / "runs/car_three_obstacles_policy/checkpoints/fit_metrics.json": [
            "fit",
            "--config",
            "configs/car_three_obstacles_policy.yaml",
        ],
    },
    "elastic_pendulum": {
        ROOT / "runs/elastic_pendulum_learn/checkpoints/safety_layer.pt": [
            "fit",
            "--config",
            "configs/elastic_pendulum_learn.yaml",
        ],
        ROOT / "runs/elastic_pendulum_policy/checkpoints/fit_metrics.json": [
            "fit",
            "--config",
            "configs/elastic_pendulum_policy.yaml",
        ],
    },
    "elastic_arm": {
        ROOT / "runs/elastic_arm_learn/checkpoints/safety_layer.pt": [
            "fit",
            "--config",
            "configs/elastic_arm_learn.yaml",
        ],
        ROOT / "runs/elastic_arm_policy/checkpoints/fit_metrics.json": [
            "fit",
            "--config",
            "configs/elastic_arm_policy.yaml",
        ],
    },
}
for _acc in ("acc_headway", "acc_gap"):
    NEEDS[_acc] = {
        ROOT / f"runs/{_acc}_learn/checkpoints/safety_layer.pt": [
            "fit",
            "--config",
            f"configs/{_acc}_learn.yaml",
        ],
    }
NEEDS["acc_headway"][ROOT / "runs/acc_headway_policy/checkpoints/fit_metrics.json"] = [
    "fit",
    "--config",
    "configs/acc_headway_policy.yaml",
]
#: per suite, the noise levels at which its learned layer (fitted at one σ) is written again: the file
#: safety_layer.pt with the system's `sigma` set to each level, saved as safety_layer_sigma<σ>.pt beside it
#: (the same learned gains and d; the SDE of that σ), which the suite's `layer:` entries read
SIGMA_VARIANTS = {
    "acc_headway": (ROOT / "runs/acc_headway_learn/checkpoints/safety_layer.pt", (0.0, 0.2, 0.5)),
    "acc_gap": (ROOT / "runs/acc_gap_learn/checkpoints/safety_layer.pt", (0.0, 0.5, 1.0)),
}
#: per suite, the batch its episodes are rolled out in where more than --batch (the ACC's 2-D QPs cost the
#: same per period at batch 1000 as at 250: about 4× faster)
BATCH = {"acc_headway": 1000, "acc_gap": 1000}
#: the ACC states (v, z) the admissibility check samples: from the lead's speed to the set speed, gaps up to
#: the start's (the states a closed loop of these suites meets)
ACC_STATE_BOX = ([13.89, 0.0], [24.0, 100.0])
BEGIN, END = "<!-- generated: begin -->", "<!-- generated: end -->"


def sigma_tag(sigma: float) -> str:
    """0.5 → '0p5' (file-safe)."""
    return str(float(sigma)).replace(".", "p")


def write_sigma_variants(name: str) -> None:
    """The suite's learned layer written again at each of its noise levels (`SIGMA_VARIANTS`)."""
    from hdsc_torch.layer import load_safety_layer

    if name not in SIGMA_VARIANTS:
        return
    source, sigmas = SIGMA_VARIANTS[name]
    for sigma in sigmas:
        layer = load_safety_layer(source)
        layer.system.sigma = float(sigma)
        layer.save(source.with_name(f"safety_layer_sigma{sigma_tag(sigma)}.pt"))


def admissibility(suite: Suite) -> str:
    """For a suite with an `hocbf` controller: what `hdsc_torch.admissibility` says of the HOCBF's and the
    hand-set HD-SCBF's gains at each σ of the suite — `propose_gains` at x0 (are the gains kept?) and
    `check_feasibility` on 2,000 safe states sampled within a band of the boundary (fraction feasible)."""
    from hdsc_torch.admissibility import check_feasibility, propose_gains, sample_safe_states
    from hdsc_torch.compare import build_experiment

    lines = []
    for controller in suite.controllers:
        if not controller.name.startswith(("hocbf", "hdscbf")):
            continue
        experiment = build_experiment(suite, controller)
        layer = experiment.layer
        x0 = experiment.x0
        parts = []
        for k, tower in enumerate(layer.barriers):
            proposal = propose_gains(tower, x0)
            current = tuple(float(g) for g in _gains_of(tower))
            pairs = zip(proposal.gains, current, strict=True)
            kept = all(abs(a - b) <= 1e-9 * max(1.0, abs(b)) for a, b in pairs)
            parts.append(
                f"barrier {k}: propose_gains at x0 ({proposal.parameter}) → "
                f"{[round(g, 6) for g in proposal.gains]} ({'the gains are kept' if kept else 'CHANGED'})"
            )
        band = float(layer.barriers[0].function(x0[None]).item()) / 10.0
        low, high = ACC_STATE_BOX
        states = sample_safe_states(layer, low, high, 2000, band=band, seed=0)
        report = check_feasibility(layer, states)
        parts.append(
            f"check_feasibility on states (v, z) in [{low[0]:g}, {high[0]:g}] m/s × "
            f"[{low[1]:g}, {high[1]:g}] m within {band:.3g} m of the boundary: {report.message}"
        )
        lines.append(f"* {controller.label}: " + "; ".join(parts) + ".")
    return "\n".join(lines) + "\n" if lines else ""


def _gains_of(tower) -> list[float]:
    from hdsc_torch import admissibility as adm

    return adm._gains(tower)


def learning_curves(suite: Suite, out: Path) -> str:
    """For each controller of the suite that a fit made (a `checkpoint:` directory, or a `layer:` file
    beside its fit_metrics.json): its validation stability (`hdsc_torch.reporting.learning_table`) and the
    figure of its training and validation goal rates over the steps, out/learning.png; "" if none has a
    history."""
    import json

    from hdsc_torch._io import write_atomic
    from hdsc_torch.figures import learning_figure
    from hdsc_torch.reporting import learning_summary, learning_table

    histories, summaries = {}, {}
    for controller in suite.controllers:
        where = controller.checkpoint or (controller.layer.parent if controller.layer else None)
        record = where / "fit_metrics.json" if where is not None else None
        if record is None or not record.is_file():
            continue
        report = json.loads(record.read_text())
        history = report.get("history")
        if not history:
            continue
        exported = report.get("weights", {}).get("step")
        summary = learning_summary(history, exported)
        histories[controller.label] = history
        if summary is not None:
            summaries[controller.label] = summary
    if not histories:
        return ""
    fig = learning_figure(histories)
    write_atomic(out / "learning.png", lambda fh: fig.savefig(fh, format="png", dpi=100))
    rel = out.relative_to(ROOT / "docs")
    text = "Learning curves of the fits above (their fit_metrics.json):\n\n"
    if summaries:
        text += learning_table(summaries) + "\n\n"
    return text + f"![learning curves]({rel}/learning.png)\n"


def machine() -> str:
    cores = os.cpu_count()
    return (
        f"{platform.machine()}, {cores} CPU cores, {platform.system()} {platform.release()}; Python "
        f"{platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )


def section(name: str, suite: Suite, metrics: dict, out: Path, stamp: str, extra: str = "") -> str:
    base = suite.config
    first = next(iter(metrics.values()))
    rel = out.relative_to(ROOT / "docs")
    constants = yaml.safe_dump({"seed_everything": base.get("seed_everything"), "model": base["model"]})
    controllers = yaml.safe_dump(
        [{"name": c.name, "label": c.label, "set": c.overrides} for c in suite.controllers], width=200
    )
    return "\n".join(
        [
            f"### {name}",
            "",
            stamp,
            "",
            f"`{suite.path.relative_to(ROOT)}`: {first.trajectories} trajectories per controller, "
            f"{first.periods} periods of {first.dt} s ({first.integrator.method}, "
            f"{first.integrator.substeps} sub-steps); {first.episodes}, the same for every "
            "controller.",
            "",
            markdown_table(metrics),
            *([extra] if extra else []),
            f"![mean ± σ]({rel}/bands.png)",
            "",
            f"![samples]({rel}/samples.png)",
            "",
            "<details><summary>every constant (the base config and the controllers' overrides)</summary>",
            "",
            "```yaml",
            constants.rstrip(),
            "```",
            "",
            "```yaml",
            controllers.rstrip(),
            "```",
            "",
            "</details>",
            "",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trajectories", type=int, default=1000, help="held-out episodes per controller")
    parser.add_argument(
        "--batch", type=int, default=250, help="episodes rolled out together (wall time only; acc_*: 1000)"
    )
    parser.add_argument("--suites", nargs="+", choices=SUITES, default=SUITES, help="the suites to run")
    args = parser.parse_args()
    for name in args.suites:
        for path, command in NEEDS.get(name, {}).items():
            if not path.is_file():
                print(f"{path.relative_to(ROOT)} is missing: python train.py {' '.join(command)}", flush=True)
                subprocess.run([sys.executable, "train.py", *command], cwd=ROOT, check=True)
    for name in args.suites:
        write_sigma_variants(name)
    for name in args.suites:
        suite = Suite.load(ROOT / "configs" / "compare" / f"{name}.yaml")
        batch = max(args.batch, BATCH.get(name, 0))
        rolls, metrics, base = compare(suite, args.trajectories, batch=batch)
        out = ROOT / "docs" / "results" / name
        write_results(out, suite, rolls, metrics, base)
        stamp = (
            f"Generated by `python scripts/results.py --suites {name} --trajectories {args.trajectories}` "
            f"on {datetime.date.today().isoformat()}; machine: {machine()}."
        )
        extra = learning_curves(suite, out)
        if name in SIGMA_VARIANTS:
            extra += "Admissibility (`hdsc_torch.admissibility`, at the suite's x0):\n\n"
            extra += admissibility(suite)
        write_text_atomic(out / "section.md", section(name, suite, metrics, out, stamp, extra))
        print(markdown_table(metrics), flush=True)
    parts = [BEGIN, ""]
    for name in SUITES:
        part = ROOT / "docs" / "results" / name / "section.md"
        if part.is_file():
            parts.append(part.read_text())
    parts.append(END)
    page = ROOT / "docs" / "results.md"
    text = page.read_text() if page.is_file() else f"# Results\n\n{BEGIN}\n{END}\n"
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    write_text_atomic(page, head + "\n".join(parts) + tail)
    print(f"wrote {page.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
