"""Reporting a closed loop's figures: the summary a person reads, the fit's before/after table, and the
files an evaluation writes (metrics.json, the layer, the trajectory figure, TensorBoard scalars).

Every function here reads a `hdsc_torch.metrics.ClosedLoopMetrics` (`closed_loop_metrics`); nothing here
computes a figure. Tables are one formatter, `table_cells` (header and rows of strings, for CSV) and
`to_markdown`, given a list of `Column`s: the fit's before/after table (`BEFORE_AFTER_COLUMNS`) and the
comparison table (`hdsc_torch.compare.COLUMNS`) are two column sets. The cell functions below (`of_n`,
`ci_percent`, …) write each quantity one way.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hdsc_torch._io import write_atomic, write_text_atomic

if TYPE_CHECKING:
    from hdsc_torch.experiment import Experiment
    from hdsc_torch.metrics import ClosedLoopMetrics, EventCount, Rate, SampleStatistics
    from hdsc_torch.sim import Rollout

__all__ = [
    "BEFORE_AFTER_COLUMNS",
    "Column",
    "LearningSummary",
    "before_after_table",
    "learning_summary",
    "learning_table",
    "scalars",
    "summary",
    "table_cells",
    "to_markdown",
    "write_outputs",
]


def write_outputs(
    output_dir: str | os.PathLike, experiment: Experiment, roll: Rollout, metrics: ClosedLoopMetrics
) -> None:
    """Write `metrics.json` and `safety_layer.pt` atomically, `trajectories.png`, and TensorBoard events."""
    from torch.utils.tensorboard import SummaryWriter

    from hdsc_torch.figures import trajectory_figure

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    experiment.layer.save(out / "safety_layer.pt")
    write_text_atomic(out / "metrics.json", json.dumps(metrics.to_dict(), indent=2) + "\n")
    fig = trajectory_figure(roll.x, roll.dt, experiment.goal, experiment.layer)
    write_atomic(out / "trajectories.png", lambda fh: fig.savefig(fh, format="png", dpi=100))
    with SummaryWriter(log_dir=str(out / "tensorboard")) as writer:
        for key, value in scalars(metrics):
            writer.add_scalar(f"eval/{key}", value, 0)
        writer.add_figure("eval/trajectories", fig, 0)


# -- cells: each quantity written one way ----------------------------------------------------------------


def of_n(r: Rate) -> str:
    """k/n."""
    return f"{r.count}/{r.trials}"


def ci_percent(r: Rate, spec: str = ".2f") -> str:
    """The 95 % interval of a rate in percent, "lo–hi %"."""
    return f"{100 * r.ci95_low:{spec}}–{100 * r.ci95_high:{spec}} %"


def upper_percent(r: Rate) -> str:
    """The upper end of the 95 % interval of a rate in percent, "hi %"."""
    return f"{100 * r.ci95_high:.2f} %"


def rate_ci(r: Rate) -> str:
    """p̂ and its 95 % interval in percent, "p̂ % (lo–hi %)"."""
    return f"{100 * r.rate:.2f} % ({ci_percent(r)})"


def number(value: float | None, spec: str, unit: str = "") -> str:
    """A number in `spec` (and its unit), "—" for None."""
    return "—" if value is None else format(value, spec) + unit


def step_count(m: ClosedLoopMetrics, kind: str, spec: str | None = None) -> str:
    """The running periods of one kind of step, "k/E" (with "(rate)" in `spec`); "—" without flags."""
    r = m.step_rates
    if r is None or not r.periods_running:
        return "—"
    text = f"{r.count(kind)}/{r.periods_running}"
    return text if spec is None else f"{text} ({getattr(r, kind):{spec}})"


def periods_entries(m: ClosedLoopMetrics, kind: str, spec: str | None = None) -> str:
    """An event's periods and entries of the E running periods, "k_p / k_e of E" (with their per-period
    rates "(k_p/E / k_e/E)" in `spec`); the step count where the metrics have no events."""
    ev = None if m.events is None else getattr(m.events, kind)
    if ev is None:
        return step_count(m, kind, spec)
    p, e = ev.periods, ev.entries
    text = f"{p.count} / {e.count} of {m.step_rates.periods_running}"
    return text if spec is None else f"{text} ({p.per_period.rate:{spec}} / {e.per_period.rate:{spec}})"


# -- the table formatter -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Column:
    """A table column: its header and the cell of one metrics record."""

    header: str
    cell: Callable[[ClosedLoopMetrics], str]


def table_cells(
    rows: Sequence[tuple[str, ClosedLoopMetrics | None]], columns: Sequence[Column], index: str
) -> list[list[str]]:
    """The header (`index`, then each column's) and one row per (name, metrics), as strings; a row
    without metrics (None) has "—" in every column."""
    head = [index, *(c.header for c in columns)]
    body = [[name, *(("—" if m is None else c.cell(m)) for c in columns)] for name, m in rows]
    return [head, *body]


def to_markdown(cells: list[list[str]]) -> str:
    """A Markdown table of `table_cells` (header, rule, rows; no final newline)."""
    head, *rows = cells
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _mean(stats: SampleStatistics | None) -> float | None:
    return None if stats is None else stats.mean


def _goal_cell(attribute: str) -> Callable[[ClosedLoopMetrics], str]:
    def cell(m: ClosedLoopMetrics) -> str:
        r = getattr(m, attribute)
        return "—" if r is None else f"{of_n(r)} ({ci_percent(r, '.1f')})"

    return cell


#: the fit's before/after table (`before_after_table`)
BEFORE_AFTER_COLUMNS = [
    Column("collisions (95 % upper)", lambda m: f"{of_n(m.violations)} (≤ {upper_percent(m.violations)})"),
    Column("goal reached (95 % CI)", _goal_cell("goal_reached")),
    Column("at the goal at T (95 % CI)", _goal_cell("at_goal_at_T")),
    Column("time to goal", lambda m: number(_mean(m.time_to_goal), ".2f", " s")),
    Column("final distance", lambda m: number(_mean(m.final_distance), ".3f")),
    # periods spent in the event / its entries (new excursions), of the running periods E, with both rates
    Column("infeasible periods / entries", lambda m: periods_entries(m, "infeasible", ".1e")),
    Column("recovery periods / entries", lambda m: periods_entries(m, "recovery", ".1e")),
    Column("off-Lyapunov-domain steps", lambda m: step_count(m, "off_lyapunov_domain", ".1e")),
]


def before_after_table(before: ClosedLoopMetrics | None, after: ClosedLoopMetrics) -> str:
    """The held-out figures before and after the fit, a Markdown table; infeasible and recovery as
    "periods / entries of E" (periods spent in the event, new excursions into it, running periods E;
    `hdsc_torch.metrics.event_statistics`), with the per-period rates of both."""
    cells = table_cells([("before", before), ("after", after)], BEFORE_AFTER_COLUMNS, "held-out")
    return to_markdown(cells)


# -- the summary and the scalars ---------------------------------------------------------------------------

#: the summary's name of each event kind
_EVENT_LABELS = {
    "infeasible": "infeasible",
    "recovery": "recovery",
    "off_lyapunov_domain": "off Lyapunov",
    "level_below_zero": "level ψ ≤ 0",
}


def summary(metrics: ClosedLoopMetrics) -> str:
    """A few lines a person reads: safety and task figures side by side.

    With `events` (`closed_loop_metrics`), one line per event kind: the periods spent in it and its
    entries (new excursions), each as count k, k / E per running period and k / N per episode with
    Garwood's exact 95 % interval, then the trajectories with one at least, the mean excursion length
    and, for the barrier levels, the periods / entries of each tower.
    """
    m = metrics

    def pct(r: Rate) -> str:
        return f"{of_n(r)} ({100 * r.rate:.1f} %, 95 % CI {ci_percent(r)})"

    lines = [
        f"{m.name or 'experiment'}: {m.trajectories} trajectories × {m.periods} periods of {m.dt} s "
        f"({m.integrator.method}, {m.integrator.substeps} sub-steps), {m.wall_seconds or 0.0:.1f} s",
        f"  violations     {pct(m.violations)}; bridge-corrected rate "
        f"{m.bridge_corrected_violation_rate:.2e}; diverged {m.diverged}",
    ]
    if m.goal_reached is not None:
        t, d = m.time_to_goal, m.final_distance
        t_text = "—" if t.mean is None else f"{t.mean:.2f} s (median {t.median:.2f} s)"
        lines.append(f"  goal reached   {pct(m.goal_reached)}; time to goal {t_text}")
        if m.at_goal_at_T is not None:
            lines.append(f"  at goal at T   {pct(m.at_goal_at_T)}")
        lines.append(f"  final distance {d.mean:.3f} ± {d.std:.3f}")
    if m.step_rates is not None:
        r = {k: 100 * v for k, v in m.step_rates.rates().items()}
        lines.append(
            f"  steps          recovery {r['recovery']:.2f} %, infeasible {r['infeasible']:.2f} %, "
            f"off Lyapunov domain {r['off_lyapunov_domain']:.2f} %, certified {r['certified']:.2f} %"
        )
    g = m.safeguards.to_dict() if m.safeguards is not None else {}
    if g:
        lines.append(
            f"  QP safeguards  δ weight capped in {g.get('slack_weight_capped', 0)}, target moved toward "
            f"the box in {g.get('target_scaled', 0)}, final check failed in {g.get('check_failed', 0)}"
            + (f", noise margin capped in {g['margin_capped']}" if g.get("margin_capped") else "")
            + f" of {m.step_rates.periods_running} periods"
        )

    def fig(c: EventCount) -> str:
        # a count k of periods or entries: k / E per running period and k / N per episode, Garwood 95 %
        p, e = c.per_period, c.per_episode
        return (
            f"{c.count} ({p.rate:.2e}/period, 95 % CI {p.ci95_low:.2e}–{p.ci95_high:.2e}; "
            f"{e.rate:.3g}/episode, {e.ci95_low:.3g}–{e.ci95_high:.3g})"
        )

    for kind, ev in m.events.items() if m.events is not None else []:
        length = "" if ev.mean_duration is None else f", {ev.mean_duration:.2f} periods each"
        if ev.by_barrier is not None:  # periods / entries of each tower
            length += "; by tower " + ", ".join(f"{b.periods}/{b.entries}" for b in ev.by_barrier)
        lines.append(
            f"  {_EVENT_LABELS.get(kind, kind):<14} periods {fig(ev.periods)}, entries {fig(ev.entries)}; "
            f"in {ev.trajectories.count}/{m.trajectories} trajectories{length}"
        )
    if m.min_h is not None:
        lines.append(f"  min over time of h (worst trajectory) {[round(v, 4) for v in m.min_h.worst]}")
    lines.append(f"  control effort ∫‖u‖²dt {m.control_effort.mean:.3g} (mean)")
    return "\n".join(lines)


def scalars(metrics: ClosedLoopMetrics) -> Iterator[tuple[str, int | float]]:
    """(tag, value) of every finite number of `metrics.to_dict()`, nested keys joined by "/" (e.g.
    `violations/rate`, `events/recovery/entries/per_period/rate`); lists, strings and bools are skipped."""
    yield from _numbers(metrics.to_dict())


def _numbers(d: dict, prefix: str = "") -> Iterator[tuple[str, int | float]]:
    for key, value in d.items():
        if isinstance(value, dict):
            yield from _numbers(value, f"{prefix}{key}/")
        elif isinstance(value, bool):
            continue
        elif isinstance(value, int | float) and math.isfinite(value):
            yield f"{prefix}{key}", value


# -- learning curves (`SafetyLearner.history`, fit_metrics.json "history") --------------------------------
@dataclass(frozen=True)
class LearningSummary:
    """What a fit's validation curve says about its stability: the best validation goal rate and its step
    (the first step at that rate), the last one, and the largest fall after the best (points of the rate,
    ≥ 0), over `validations` validations; `exported` is the step whose weights the fit exported."""

    validations: int
    best: float
    best_step: int
    last: float
    largest_fall: float
    exported: int | None


def learning_summary(history: dict, exported: int | None = None) -> LearningSummary | None:
    """The `LearningSummary` of a fit's history (None without a validation)."""
    val = [r for r in history.get("val", []) if "goal_reached_rate" in r]
    if not val:
        return None
    rates = [float(r["goal_reached_rate"]) for r in val]
    best = max(rates)
    i = rates.index(best)
    return LearningSummary(
        validations=len(val),
        best=best,
        best_step=int(val[i]["step"]),
        last=rates[-1],
        largest_fall=best - min(rates[i:]),
        exported=exported,
    )


def learning_table(fits: dict[str, LearningSummary]) -> str:
    """A markdown table of fits (label → `LearningSummary`), rates in percent."""
    cells = [
        [
            "fit",
            "validations",
            "best validation goal rate (step)",
            "last validation goal rate",
            "largest fall after the best",
            "exported step",
        ]
    ]
    for label, s in fits.items():
        cells.append(
            [
                label,
                str(s.validations),
                f"{100 * s.best:.1f} % ({s.best_step})",
                f"{100 * s.last:.1f} %",
                f"{100 * s.largest_fall:.1f} points",
                "—" if s.exported is None else str(s.exported),
            ]
        )
    return to_markdown(cells)
