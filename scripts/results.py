"""Regenerate docs/results.md: the paper's two experiments, every controller, N held-out rollouts each.

    python scripts/results.py                                  # both suites, N = 1000 per controller
    python scripts/results.py --suites car_three_obstacles     # one suite (the other's section is kept)
    python scripts/results.py --suites elastic_pendulum --trajectories 100

It trains what a suite needs when its files are missing (`NEEDS`: `python train.py fit` for the car's
learned gains, mode a; `--config configs/car_three_obstacles_policy.yaml` for mode b;
`--config configs/elastic_pendulum_learn.yaml` for the pendulum's learned gains,
`configs/elastic_pendulum_policy.yaml` for its mode b, `configs/elastic_arm_learn.yaml` and
`configs/elastic_arm_policy.yaml` for the arm's), runs
`hdsc_torch.compare` on configs/compare/car_three_obstacles.yaml, elastic_pendulum.yaml and elastic_arm.yaml,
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

SUITES = ["car_three_obstacles", "elastic_pendulum", "elastic_arm"]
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
BEGIN, END = "<!-- generated: begin -->", "<!-- generated: end -->"


def machine() -> str:
    cores = os.cpu_count()
    return (
        f"{platform.machine()}, {cores} CPU cores, {platform.system()} {platform.release()}; Python "
        f"{platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )


def section(name: str, suite: Suite, metrics: dict, out: Path, stamp: str) -> str:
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
            f"`{suite.path.relative_to(ROOT)}`: {first['trajectories']} trajectories per controller, "
            f"{first['periods']} periods of {first['dt']} s ({first['integrator']['method']}, "
            f"{first['integrator']['substeps']} sub-steps); {first['episodes']}, the same for every "
            "controller.",
            "",
            markdown_table(metrics),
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
    parser.add_argument("--suites", nargs="+", choices=SUITES, default=SUITES, help="the suites to run")
    args = parser.parse_args()
    for name in args.suites:
        for path, command in NEEDS.get(name, {}).items():
            if not path.is_file():
                print(f"{path.relative_to(ROOT)} is missing: python train.py {' '.join(command)}", flush=True)
                subprocess.run([sys.executable, "train.py", *command], cwd=ROOT, check=True)
    for name in args.suites:
        suite = Suite.load(ROOT / "configs" / "compare" / f"{name}.yaml")
        rolls, metrics, base = compare(suite, args.trajectories)
        out = ROOT / "docs" / "results" / name
        write_results(out, suite, rolls, metrics, base)
        stamp = (
            f"Generated by `python scripts/results.py --suites {name} --trajectories {args.trajectories}` "
            f"on {datetime.date.today().isoformat()}; machine: {machine()}."
        )
        write_text_atomic(out / "section.md", section(name, suite, metrics, out, stamp))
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
