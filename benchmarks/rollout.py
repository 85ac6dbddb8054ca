"""The closed-loop period, eager and compiled, measured side by side in one run (float64).

    python benchmarks/rollout.py [--periods 50] [--threads N] [--device cpu|cuda] [--batches 32 256]
                                 [--memory] [--no-qp] [--arm]

1. **The period, eager against compiled**: milliseconds per control period of a training rollout
   (`Experiment.rollout`, `hdsc_torch.sim.simulate`) without gradients (`torch.no_grad`) and with them
   (forward and backward of the training loss), and for the car also of an evaluation rollout (no graph,
   the Brownian-bridge crossing estimate: `Experiment.episode_rollout`), for the three-obstacle car
   (configs/car_three_obstacles.yaml) at each batch size of `--batches` and the elastic pendulum
   (configs/elastic_pendulum.yaml, batch 32, 4 RK4 sub-steps per period), and with `--arm` the coupled
   elastic arm's mode (b) loop (configs/elastic_arm_policy.yaml: its policy and layer at its training
   batch, 6 RK4 sub-steps); eager
   (`compile: false`) next to compiled (`compile: true`, `hdsc_torch.sim`, compiled periods), the ratio, and
   the compile time of each program (the first call's wall time less its periods at the measured rate), with
   the graphs inductor's on-disk cache gave back and those it compiled (a second run of this script reads
   every program back: `hdsc_torch.sim`).
2. **Where an eager forward period's time goes**: the share of the forward time spent in the towers
   (`SafetyLayer._rows`), the QP (`SafetyLayer._solve_qp`, elastic re-solves included), the integrator
   (`Integrator.step`) and the rest (target, masks, bookkeeping), car, batch 256, without gradients.
3. **The QP on real closed-loop states**: the QPs the three-obstacle car's layer posed during a rollout
   (batch 1024, 8 rows, 3 variables), solved again by the exact backend (eager), by the fixed-candidate-list
   solver of the compiled period (`solve_fixed`, through `torch.compile`; next to it the same list with every
   set padded to s slots, the enumeration before its size groups), by `qp.solve(compile=True)` (the
   public compiled solve, `hdsc_torch.qp._compiled`) and by qpth (its default
   settings, `QPFunction()`, and the package's qpth backend), forward and forward + backward, and the
   accuracy of each against quadprog.
4. With `--memory`: the peak resident memory of one 8 s car training rollout (800 periods, batch 256,
   forward + backward) without and with checkpointing (windows of 100 periods), each in a fresh process.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch._dynamo.utils import counters

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without installing

from hdsc_torch import qp, sim
from hdsc_torch.experiment import load_config
from hdsc_torch.integrators import Integrator
from hdsc_torch.layer import SafetyLayer
from hdsc_torch.qp import _common as qp_common
from hdsc_torch.qp import _exact as qp_exact
from hdsc_torch.qp.testing import quadprog_reference
from hdsc_torch.sim import Backprop
from hdsc_torch.training import SafetyLearner

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64


def learner(name: str, device: str = "cpu") -> SafetyLearner:
    return SafetyLearner(**load_config(ROOT / "configs" / f"{name}.yaml")["model"]).to(device)


def arm_batch() -> int:
    """The batch of configs/elastic_arm_policy.yaml's training steps."""
    return int(load_config(ROOT / "configs" / "elastic_arm_policy.yaml")["data"]["batch_size"])


def rollout_seconds(m: SafetyLearner, batch: int, periods: int, grad: bool | str, compiled: bool) -> float:
    """Wall seconds of one rollout of `periods` periods at `batch`: forward (`grad` False), forward +
    backward (True), or `"eval"`: the evaluation rollout (`simulate(gradients=None)`, as
    `Experiment.episode_rollout` runs it: no graph, the Brownian-bridge crossing estimate every period)."""
    exp = m.experiment
    exp.compile = compiled
    x0, noise = exp.episodes(torch.arange(batch), spread=False)
    noise = noise[:periods]
    _sync(x0)
    start = time.perf_counter()
    if grad == "eval":
        with torch.no_grad():
            controller, traced = exp.controller(x0)
            barriers = [t.function for t in exp.layer.barriers]
            sim.simulate(
                exp.layer.system, controller, x0, periods * exp.dt, exp.dt, barriers,
                integrator=exp.integrator, noise=noise, compile=traced, progress=False,
            )  # fmt: skip
    elif grad:
        traj = exp.rollout(x0, noise, Backprop(state_grad_clip=m.state_grad_clip))
        m.loss_terms(traj)["total"].backward()
    else:
        with torch.no_grad():
            exp.rollout(x0, noise)
    _sync(x0)
    return time.perf_counter() - start


def _sync(x: torch.Tensor) -> None:
    if x.is_cuda:
        torch.cuda.synchronize()


def period_times(m: SafetyLearner, batch: int, periods: int, grad: bool, compiled: bool, rounds: int = 3):
    """(ms per period, compile seconds or None): the median of `rounds` rollouts after a first call, whose
    excess over the median is the compile time (compiled) or warm-up (eager)."""
    first = rollout_seconds(m, batch, periods, grad, compiled)
    times = [rollout_seconds(m, batch, periods, grad, compiled) for _ in range(rounds)]
    med = statistics.median(times)
    return 1e3 * med / periods, (max(0.0, first - med) if compiled else None)


def shares(m: SafetyLearner, batch: int, periods: int) -> dict[str, float]:
    """Forward time split between towers, QP, integrator and the rest (no gradients)."""
    spent = {"towers": 0.0, "QP": 0.0, "integrator": 0.0}
    originals = {"towers": SafetyLayer._rows, "QP": SafetyLayer._solve_qp, "integrator": Integrator.step}

    def timed(key):
        fn = originals[key]

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            spent[key] += time.perf_counter() - t0
            return out

        return wrapper

    SafetyLayer._rows, SafetyLayer._solve_qp, Integrator.step = (
        timed("towers"),
        timed("QP"),
        timed("integrator"),
    )
    try:
        start = time.perf_counter()
        rollout_seconds(m, batch, periods, grad=False, compiled=False)
        total = time.perf_counter() - start
    finally:
        SafetyLayer._rows, SafetyLayer._solve_qp, Integrator.step = (
            originals["towers"],
            originals["QP"],
            originals["integrator"],
        )
    out = {k: v / total for k, v in spent.items()}
    out["rest"] = 1.0 - sum(out.values())
    out["ms_per_period"] = 1e3 * total / periods
    return out


def real_qps(m: SafetyLearner, batch: int, periods: int):
    """The (Q, q, G, h) the layer passed to `qp.solve` at every `periods // 8`-th period of a rollout."""
    captured, original = [], qp.solve
    count = {"n": 0}

    def capture(Q, q, G, h, *args, **kwargs):
        if count["n"] % max(1, periods // 8) == 0 and q.shape[0] == batch:
            captured.append(tuple(t.detach().clone() for t in (Q, q, G, h)))
        count["n"] += 1
        return original(Q, q, G, h, *args, **kwargs)

    import hdsc_torch.layer as layer_module

    layer_module.qp.solve = capture
    try:
        rollout_seconds(m, batch, periods, grad=False, compiled=False)
    finally:
        layer_module.qp.solve = original
    return captured


def time_qp(fn, inputs, rounds: int, grad: bool) -> float:
    times = []
    for _ in range(rounds):
        total = 0.0
        for Q, q, G, h in inputs:
            args = [t.clone().requires_grad_(grad) for t in (Q, q, G, h)]
            t0 = time.perf_counter()
            z = fn(*args)
            if grad:
                z.sum().backward()
            total += time.perf_counter() - t0
        times.append(total / len(inputs))
    return statistics.median(times)


def memory_case(checkpoint_every: str) -> None:
    """Child process: one 8 s car training rollout at batch 256; prints the peak RSS growth in MB."""
    m = learner("car_three_obstacles")
    ck = None if checkpoint_every == "none" else int(checkpoint_every)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    traj = m.rollout(torch.arange(256), False, ck, None, m.state_grad_clip)
    m.loss_terms(traj)["total"].backward()
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"{(peak - before) / 1024:.0f} {peak / 1024:.0f} {seconds:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--periods", type=int, default=50, help="periods per measured rollout")
    ap.add_argument("--batches", type=int, nargs="+", default=[32, 256], help="the car's batch sizes")
    ap.add_argument("--threads", type=int, default=None, help="intra-op threads (default: torch's)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--memory", action="store_true", help="also measure the peak memory (two 8 s rollouts)")
    ap.add_argument("--no-qp", action="store_true", help="skip the QP comparison on real states")
    ap.add_argument("--no-period", action="store_true", help="skip the period and share tables (QP only)")
    ap.add_argument("--arm", action="store_true", help="also the elastic arm's mode (b) loop (minutes)")
    ap.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        memory_case(args.memory_child)
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, float64, {args.device}, {torch.get_num_threads()} threads\n")
    car, pend = learner("car_three_obstacles", args.device), learner("elastic_pendulum", args.device)
    if not args.no_period:
        print("## The period, eager against compiled (ms per control period)\n")
        print(
            "| system | batch | gradients | eager | compiled | eager / compiled | compile (s) "
            "| inductor's cache |\n"
            "|---|---|---|---|---|---|---|---|"
        )
    cases = [("car, 3 obstacles", car, b, args.periods) for b in args.batches]
    cases.append(("pendulum", pend, 32, max(10, args.periods // 2)))
    if args.arm:
        arm = learner("elastic_arm_policy", args.device)
        cases.append(("arm, mode (b)", arm, arm_batch(), max(10, args.periods // 2)))
    if args.no_period:
        cases = []
    for name, m, batch, periods in cases:
        for grad in ("eval", False, True) if m is car else (False, True):
            eager, _ = period_times(m, batch, periods, grad, compiled=False)
            before = dict(counters["inductor"])
            comp, seconds = period_times(m, batch, periods, grad, compiled=True)
            cache = {
                k: counters["inductor"][k] - before.get(k, 0)
                for k in ("fxgraph_cache_hit", "fxgraph_cache_miss")
            }
            label = {"eval": "none, bridge estimate (evaluation)", False: "fwd", True: "fwd+bwd"}[grad]
            print(
                f"| {name} | {batch} | {label} | {eager:.2f} | {comp:.2f} | {eager / comp:.1f} "
                f"| {seconds:.0f} | {cache['fxgraph_cache_hit']} hit, {cache['fxgraph_cache_miss']} missed |"
            )
    if args.device != "cpu":
        return
    if not args.no_period:
        print("\n## Where an eager forward period's time goes (car, batch 256, no gradients)\n")
        s = shares(car, 256, args.periods)
        print("| towers | QP | integrator | rest | ms per period |")
        print("|---|---|---|---|---|")
        print(
            f"| {100 * s['towers']:.0f} % | {100 * s['QP']:.0f} % | {100 * s['integrator']:.0f} % | "
            f"{100 * s['rest']:.0f} % | {s['ms_per_period']:.2f} |"
        )
    if not args.no_qp:
        real_qp_table(car)
    if args.memory:
        print("\n## Peak memory of one 8 s car training rollout (800 periods, batch 256, fwd+bwd)\n")
        print("| checkpointing | peak RSS growth in the rollout (MB) | process peak RSS (MB) | seconds |")
        print("|---|---|---|---|")
        for ck in ("none", "100"):
            out = subprocess.run(
                [sys.executable, __file__, "--memory-child", ck], capture_output=True, text=True, check=True
            ).stdout.split()
            label = "whole graph" if ck == "none" else f"windows of {ck} periods"
            print(f"| {label} | {out[0]} | {out[1]} | {out[2]} |")


def real_qp_table(car: SafetyLearner) -> None:
    print("\n## The QP on real closed-loop states (three-obstacle car, batch 1024, per call)\n")
    inputs = real_qps(car, 1024, 400)
    from qpth.qp import QPFunction

    e = torch.empty(0, dtype=D)
    layer = car.layer
    layer.prepare_traced(car.experiment.x0[None])
    table = layer._tables["cpu"]
    for Q, *_ in inputs:  # the car's objective is diagonal, H = diag(Q, p s²): its inverse is elementwise
        assert torch.equal(Q, torch.diag_embed(torch.diagonal(Q, dim1=-2, dim2=-1)))

    def exact(Q, q, G, h):
        return qp.solve(Q, q, G, h, backend="exact").z

    def fixed_on(tb):
        def fixed(Q, q, G, h):
            Q = Q.expand(q.shape[0], -1, -1)
            Q_inv = torch.diag_embed(1.0 / torch.diagonal(Q, dim1=-2, dim2=-1))
            return qp_exact.solve_fixed(qp_common.Problem(Q, q, G, h), tb, Q_inv).z

        return fixed

    # compiled as the period compiles it (`hdsc_torch.sim`: the C++ wrapper on CPU), since that is where
    # the closed loop runs this solver; next to it the same list with every set padded to s slots (the
    # enumeration before its size groups, `_exact.enumerate_dual_kernel_t`: the same answer, bit for bit)
    options = dict(sim._CPU_OPTIONS) if inputs[0][1].device.type == "cpu" else None
    fixed_compiled = torch.compile(fixed_on(table), dynamic=False, options=options)
    padded_compiled = torch.compile(
        fixed_on(dataclasses.replace(table, counts=())), dynamic=False, options=options
    )

    def exact_compiled(Q, q, G, h):
        return qp.solve(Q, q, G, h, backend="exact", compile=True).z

    def qpth_backend(Q, q, G, h):
        return qp.solve(Q, q, G, h, backend="qpth").z

    def qpth_default(Q, q, G, h):  # verbose=-1 only silences its printed warnings; the rest are defaults
        return QPFunction(verbose=-1)(Q, q, G, h, e, e)

    refs = [quadprog_reference(*inp) for inp in inputs]
    ref = [r[0] for r in refs]
    feasible = [torch.as_tensor(r[2]) for r in refs]  # the accuracy is measured where quadprog solves
    infeasible = sum(int((~f).sum()) for f in feasible)
    holding = sum(bool((~f).any()) for f in feasible)
    print(
        f"{len(inputs)} batches of {inputs[0][1].shape[0]} QPs, {inputs[0][2].shape[1]} rows, "
        f"{inputs[0][1].shape[1]} variables; {infeasible} of the {sum(f.numel() for f in feasible)} QPs "
        f"are infeasible (quadprog; in {holding} of the batches), left out of the accuracy column (the layer "
        "re-solves them elastically). Where a sample's chosen set fails to verify, the fixed list runs its "
        f"full test on {qp_exact.FULL_TEST_SAMPLES} samples gathered from the batch (the whole batch when "
        "more fail)\n"
    )
    print(
        "| solver | forward (ms) | forward+backward (ms) | qpth default / this (f+b) "
        "| max ‖z − z_quadprog‖∞ |"
    )
    print("|---|---|---|---|---|")
    rows = []
    t0 = time.perf_counter()
    time_qp(fixed_compiled, inputs[:1], 1, True)
    time_qp(fixed_compiled, inputs[:1], 1, False)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    time_qp(padded_compiled, inputs[:1], 1, True)
    time_qp(padded_compiled, inputs[:1], 1, False)
    padded_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    time_qp(exact_compiled, inputs[:1], 1, True)
    time_qp(exact_compiled, inputs[:1], 1, False)
    solve_s = time.perf_counter() - t0
    for label, fn in (
        ("exact (eager)", exact),
        (f"exact, fixed candidate list, compiled ({compile_s:.0f} s to compile)", fixed_compiled),
        (f"the same, every set padded to s slots ({padded_s:.0f} s to compile)", padded_compiled),
        (f"exact, `solve(compile=True)` ({solve_s:.0f} s to compile)", exact_compiled),
        ("qpth (QPFunction(), defaults; its warnings silenced)", qpth_default),
        ("qpth backend", qpth_backend),
    ):
        f = time_qp(fn, inputs, 3, False)
        fb = time_qp(fn, inputs, 3, True)
        with torch.no_grad():
            err = max(
                float((fn(*inp).double() - torch.as_tensor(r))[f].abs().nan_to_num(float("inf")).max())
                for inp, r, f in zip(inputs, ref, feasible, strict=True)
            )
        rows.append((label, f, fb, err))
    qpth_fb = rows[4][2]
    for label, f, fb, err in rows:
        print(f"| {label} | {1e3 * f:.2f} | {1e3 * fb:.2f} | {qpth_fb / fb:.1f} | {err:.1e} |")


if __name__ == "__main__":
    main()
