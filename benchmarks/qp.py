"""Benchmark of the batched QP backends, measured side by side in one run (float64, CPU).

    python benchmarks/qp.py [--threads N] [--no-compile] [--rounds R]
    python benchmarks/qp.py --sweep [--threads N] [--rounds R] [--no-compile]

`--sweep` instead times random safety-shaped instances (`qp.testing.safety_qp`: m controls, so n = m + 1
variables with the slack, n_b barrier rows, one Lyapunov row and 2m box rows) over n = 2 … 4 and 4 … 12 rows
at batch 1024, forward + backward, the exact backend (eager, and compiled: `compile=True`, with the seconds
its first calls took to compile or to read inductor's cache) against qpth in its default settings
(`qpth-default`) and against the package's qpth backend, side by side, and prints each ratio, their geometric
means and the smallest; then the compiled enumeration against the compiled dual method near
`COMPILED_ENUMERATION_MAX_SETS`.

For each problem size and batch it prints the median time per call of

* `exact`          : `solve(..., backend="exact")` in eager mode (enumeration for the safety QP, the
                     dual active-set method for n = 5, 12 rows),
* `exact+compile`  : the same with `compile=True` (the selection and the KKT solve as compiled
                     fixed-shape programs, `hdsc_torch.qp._compiled`),
* `qpth`           : `solve(..., backend="qpth")` (qpth.qp.QPFunction in float64, maxIter 100, with the
                     wrapper's certificate and retries),
* `qpth-default`   : `qpth.qp.QPFunction()` in its default settings (eps 1e-12, maxIter 20, notImprovedLim
                     3), called directly: what a user would otherwise pick,
* `qpth-bare`      : `qpth.qp.QPFunction(eps=1e-14, maxIter=100, notImprovedLim=5)` called directly on
                     batched float64 tensors: no checks, no retries (the lower bound of qpth's cost),

forward only (inputs without `requires_grad`) and forward + backward (a random linear functional of `z`
w.r.t. Q, q, G, h), each measured in interleaved rounds after warm-up, and the ratios qpth / exact and
qpth-bare / exact. It also prints each backend's accuracy against quadprog (max abs error in z over the
batch), and the timings of enumeration vs the dual method that fixed `ENUMERATION_MAX_SETS`.

Threads: the default is 1. On the 2-core VM this was written on, every OpenMP parallel region that
has to wake the second thread can stall for milliseconds, which turns timings of sub-millisecond kernels
into noise (qpth at B = 32 measured anywhere between 15 and 900 ms). `--threads 2` measures anyway.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from qpth.qp import QPFunction

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hdsc_torch.qp import COMPILED_ENUMERATION_MAX_SETS, ENUMERATION_MAX_SETS, count_candidate_sets, solve
from hdsc_torch.qp.testing import generic_qp, quadprog_reference, safety_qp


def measure(
    cases: dict[str, Callable[[], object]], rounds: int, min_block_s: float = 0.05
) -> dict[str, float]:
    """Median seconds per call of each case, timed in interleaved rounds after warm-up."""
    reps = {}
    for name, f in cases.items():
        for _ in range(3):
            f()
        t = time.perf_counter()
        f()
        one = max(time.perf_counter() - t, 1e-6)
        reps[name] = max(1, int(min_block_s / one))
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, f in cases.items():
            t = time.perf_counter()
            for _ in range(reps[name]):
                f()
            times[name].append((time.perf_counter() - t) / reps[name])
    return {name: statistics.median(v) for name, v in times.items()}


def problem(kind: str, B: int) -> tuple[torch.Tensor, ...]:
    if kind.startswith("safety "):  # "safety m=M nb=K"
        m, nb = (int(part.split("=")[1]) for part in kind.split()[1:])
        # the first B instances quadprog solves: with m = 1 two rows through one point are degenerate
        Q, q, G, h = safety_qp(2 * B, nb, m=m, seed=10 * m + nb)
        keep = torch.from_numpy(quadprog_reference(Q, q, G, h)[2]).nonzero().squeeze(1)[:B]
        if keep.numel() < B:
            raise RuntimeError(f"{kind}: only {keep.numel()} of {2 * B} instances are solvable by quadprog")
        return Q[keep], q[keep], G[keep], h[keep]
    if kind == "n=3, 6 rows":
        return safety_qp(B, 1, seed=1)  # 1 barrier row, 1 Lyapunov row, 4 box rows
    return generic_qp(B, 5, 12, seed=2)


def bench_problem(kind: str, B: int, rounds: int, compile_: bool) -> list[tuple]:
    Q, q, G, h = problem(kind, B)
    z_ref, _, feas = quadprog_reference(Q, q, G, h)
    assert feas.all()
    w = torch.randn(B, q.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    leaves = [t.clone().requires_grad_() for t in (Q, q, G, h)]
    variants: dict[str, dict] = {"exact": {"backend": "exact"}}
    if compile_:
        variants["exact+compile"] = {"compile": True}
    variants["qpth"] = {"backend": "qpth"}
    variants["qpth-default"] = {"default": True}
    variants["qpth-bare"] = {"bare": True}
    e = torch.empty(0, dtype=torch.float64)
    bare = QPFunction(eps=1e-14, verbose=-1, notImprovedLim=5, maxIter=100)
    default = QPFunction(verbose=-1)  # verbose only silences its warnings; the rest are the defaults

    def run(args, kw):
        if kw.get("bare") or kw.get("default"):
            z = (bare if kw.get("bare") else default)(*args, e, e)
            return torch.nan_to_num(z) if z is not None else torch.zeros_like(args[1])
        return solve(*args, **kw).z

    def fwd(kw):
        return lambda: run((Q, q, G, h), kw)

    def fwd_bwd(kw):
        def f():
            for t in leaves:
                t.grad = None
            (run(leaves, kw) * w).sum().backward()

        return f

    cases = {}
    for name, kw in variants.items():
        cases[(name, "fwd")] = fwd(kw)
        cases[(name, "fwd+bwd")] = fwd_bwd(kw)
    compile_s = float("nan")
    if "exact+compile" in variants:  # the first calls compile (or read inductor's cache): timed apart
        t0 = time.perf_counter()
        cases[("exact+compile", "fwd")]()
        cases[("exact+compile", "fwd+bwd")]()
        compile_s = time.perf_counter() - t0
    t = measure(cases, rounds)
    rows = []
    for name, kw in variants.items():
        z = run((Q, q, G, h), kw).detach()
        err = float(np.abs(z.numpy() - z_ref).max())
        rows.append((kind, B, name, t[(name, "fwd")], t[(name, "fwd+bwd")], err, compile_s))
    return rows


def threshold_table(rounds: int) -> None:
    print("\nEnumeration vs dual method (forward, B = 1024, generic instances, eager):")
    print(f"{'n':>3} {'k':>3} {'sets':>6} {'enumerate ms':>13} {'dual ms':>9} {'dual/enum':>10}")
    for n, k in [(3, 6), (3, 9), (4, 6), (4, 8), (4, 10), (5, 8)]:
        Q, q, G, h = generic_qp(1024, n, k, seed=3)
        t = measure(
            {
                "e": lambda Q=Q, q=q, G=G, h=h: solve(Q, q, G, h, method="enumerate"),
                "d": lambda Q=Q, q=q, G=G, h=h: solve(Q, q, G, h, method="dual"),
            },
            rounds,
        )
        sets = count_candidate_sets(G)
        print(f"{n:>3} {k:>3} {sets:>6} {t['e'] * 1e3:>13.2f} {t['d'] * 1e3:>9.2f} {t['d'] / t['e']:>10.2f}")
    print(f"ENUMERATION_MAX_SETS = {ENUMERATION_MAX_SETS} (auto enumerates at most this many candidate sets)")


#: (m, n_b) of the sweep: n = m + 1 = 2 … 4 variables, k = n_b + 1 + 2m = 4 … 12 rows
SWEEP = [(1, 1), (1, 5), (1, 9), (2, 1), (2, 3), (2, 5), (2, 7), (3, 1), (3, 3), (3, 5)]


def sweep(rounds: int, compile_: bool) -> None:
    """The exact backend, eager and compiled, against qpth on random safety-shaped instances across the
    issue's sizes: qpth in its default settings (`QPFunction()`, what a user would otherwise pick) and the
    package's qpth backend."""
    print(f"\nRandom safety-shaped instances, B = 1024, forward + backward ({rounds} rounds):")
    header = (
        f"{'n':>3} {'rows':>5} {'sets':>5} {'exact ms':>9} {'compiled ms':>12} {'compile s':>10}"
        f" {'qpth default ms':>16} {'default/exact':>14} {'default/compiled':>17}"
        f" {'qpth backend ms':>16} {'backend/exact':>14} {'exact err':>10} {'compiled err':>13}"
        f" {'default err':>12}"
    )
    print(header)
    print("-" * len(header))
    keys = ["exact", "exact+compile"] if compile_ else ["exact"]
    ratios: dict[tuple[str, str], list[float]] = {(d, x): [] for d in ("qpth-default", "qpth") for x in keys}
    for m, nb in SWEEP:
        kind = f"safety m={m} nb={nb}"
        rows = {r[2]: r for r in bench_problem(kind, 1024, rounds, compile_=compile_)}
        for d, x in ratios:
            ratios[(d, x)].append(rows[d][4] / rows[x][4])
        comp = rows.get("exact+compile", (0,) * 4 + (float("nan"),) * 3)
        sets = count_candidate_sets(problem(kind, 8)[2])
        print(
            f"{m + 1:>3} {nb + 1 + 2 * m:>5} {sets:>5} {rows['exact'][4] * 1e3:>9.2f} {comp[4] * 1e3:>12.2f}"
            f" {comp[6]:>10.0f} {rows['qpth-default'][4] * 1e3:>16.2f}"
            f" {rows['qpth-default'][4] / rows['exact'][4]:>14.1f} {rows['qpth-default'][4] / comp[4]:>17.1f}"
            f" {rows['qpth'][4] * 1e3:>16.2f} {rows['qpth'][4] / rows['exact'][4]:>14.1f}"
            f" {rows['exact'][5]:>10.1e} {comp[5]:>13.1e} {rows['qpth-default'][5]:>12.1e}"
        )
    for (d, x), v in ratios.items():
        geo = float(np.exp(np.mean(np.log(v))))
        label = {"qpth-default": "qpth default", "qpth": "qpth backend"}[d]
        print(f"{label} / {x}: geometric mean {geo:.1f}, smallest {min(v):.1f}")
    if compile_:
        compiled_threshold_table(rounds)


def compiled_threshold_table(rounds: int) -> None:
    """Compiled enumeration against the compiled dual method near `COMPILED_ENUMERATION_MAX_SETS`."""
    print(
        "\nCompiled: enumeration vs dual method (safety-shaped, B = 1024, forward + backward, "
        f"{rounds} rounds):"
    )
    print(f"{'n':>3} {'rows':>5} {'sets':>5} {'enumerate ms':>13} {'dual ms':>8} {'dual/enum':>10}")
    for m, nb in [(2, 3), (2, 5), (3, 1), (2, 7), (3, 3), (3, 5)]:
        Q, q, G, h = problem(f"safety m={m} nb={nb}", 1024)
        leaves = [t.clone().requires_grad_() for t in (Q, q, G, h)]
        w = torch.randn(1024, m + 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

        def f(method, leaves=leaves, w=w):
            for t in leaves:
                t.grad = None
            (solve(*leaves, method=method, compile=True).z * w).sum().backward()

        t = measure({"e": lambda f=f: f("enumerate"), "d": lambda f=f: f("dual")}, rounds)
        print(
            f"{m + 1:>3} {nb + 1 + 2 * m:>5} {count_candidate_sets(G):>5} {t['e'] * 1e3:>13.2f}"
            f" {t['d'] * 1e3:>8.2f} {t['d'] / t['e']:>10.2f}"
        )
    print(f"COMPILED_ENUMERATION_MAX_SETS = {COMPILED_ENUMERATION_MAX_SETS}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1, see above)")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile variant")
    ap.add_argument("--rounds", type=int, default=9, help="interleaved timing rounds (median reported)")
    ap.add_argument("--sweep", action="store_true", help="random safety-shaped instances, n = 2-4, 4-12 rows")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, float64, CPU, {torch.get_num_threads()} thread(s), "
        f"median of {args.rounds} interleaved rounds"
    )
    if args.sweep:
        sweep(args.rounds, not args.no_compile)
        return
    rows = []
    for kind, B in [("n=3, 6 rows", 32), ("n=3, 6 rows", 1024), ("n=5, 12 rows", 32), ("n=5, 12 rows", 1024)]:
        rows += bench_problem(kind, B, args.rounds, not args.no_compile)
    print()
    header = (
        f"{'problem':<13} {'B':>5} {'backend':<14} {'fwd ms':>9} {'fwd+bwd ms':>11} {'qpth/x fwd':>11}"
        f" {'qpth/x f+b':>11} {'bare/x f+b':>11} {'max|z-z_quadprog|':>18}"
    )
    print(header)
    print("-" * len(header))
    for kind, B, name, tf, tfb, err, _ in rows:
        ref = next(r for r in rows if r[:3] == (kind, B, "qpth"))
        bare = next(r for r in rows if r[:3] == (kind, B, "qpth-bare"))
        ratios = f"{ref[3] / tf:>11.1f} {ref[4] / tfb:>11.1f} {bare[4] / tfb:>11.1f}"
        if name.startswith("qpth"):
            ratios = " " * 35
        print(f"{kind:<13} {B:>5} {name:<14} {tf * 1e3:>9.2f} {tfb * 1e3:>11.2f} {ratios} {err:>18.2e}")
    print("qpth/x, bare/x: the time of qpth (the backend) / of qpth-bare, divided by this row's time.")
    threshold_table(max(3, args.rounds // 3))


if __name__ == "__main__":
    main()
