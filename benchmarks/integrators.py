"""One control period of the closed loop: `hdsc_torch.integrators.Integrator.step` against `torchsde.sdeint`.

    python benchmarks/integrators.py [--batch 1024] [--rounds 9]

The closed loop holds a control for one period Δt = 0.01 s and integrates the SDE across it; the control
changes every period, so an SDE library is called once per period. Measured side by side in this one run
(float64, CPU, median of interleaved rounds), per period, for the car (`Unicycle`, general non-commuting
noise Σ = σG(x)) and the elastic pendulum (additive noise, 4 sub-steps of 2.5 ms):

- `ours euler`, `ours rk4`: `Integrator(method, substeps).step(system, x, u, Δt, ΔW)` with the increments
  drawn beforehand;
- `torchsde euler`: `torchsde.sdeint(sde, x, [0, Δt], method="euler", dt=h, bm=...)` with a
  `BrownianInterval` built per period (what a closed loop with a new control each period must do), the
  control held in the SDE object — torchsde's only Itô scheme for general noise;
- `torchsde srk` (pendulum only: additive noise): the strong-order-1.5 stochastic Runge–Kutta;

forward only, and forward + backward (gradient of Σ x(Δt) with respect to x and u). Also printed: the
error at t = 10 s of each scheme against the pendulum's exact solution with σ = 0 (drift accuracy, which
decides stability on that stiff, lightly damped system).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without installing

from hdsc_torch.integrators import Integrator
from hdsc_torch.systems import ElasticTwoLink, Unicycle

D = torch.float64


class TorchSDE(torch.nn.Module):
    """A ControlAffineSDE under a held control, in torchsde's interface (f(t, y), g(t, y))."""

    noise_type = "general"
    sde_type = "ito"

    def __init__(self, system, u, noise_type="general"):
        super().__init__()
        self.system, self.u, self.noise_type = system, u, noise_type

    def f(self, t, y):
        return self.system.f(y) + torch.einsum("bnm,bm->bn", self.system.G(y), self.u)

    def g(self, t, y):
        return self.system.diffusion(y)


def timed(fn, rounds):
    out = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def cases(batch):
    g = torch.Generator().manual_seed(0)
    car = Unicycle(sigma=0.1)
    u01 = torch.rand(batch, 4, generator=g, dtype=D)
    x_car = torch.stack([4 * u01[:, 0], 4 * u01[:, 1], 2 * u01[:, 2] - 1, 0.5 + u01[:, 3]], 1)
    x_pend = 0.1 * torch.randn(batch, 8, generator=g, dtype=D)
    return [("car", car, x_car, 1, "general"), ("pendulum", ElasticTwoLink(), x_pend, 4, "additive")]


def bench_case(torchsde, system, x, sub, noise, dt, rounds):
    """{scheme: (forward s, forward+backward s)} for one control period."""
    B = x.shape[0]
    u = torch.randn(B, system.control_dim, dtype=D)
    h = dt / sub
    dW = torch.randn(B, sub, system.noise_dim, dtype=D) * math.sqrt(h)

    def ours(method, grad):
        xx, uu = x.clone().requires_grad_(grad), u.clone().requires_grad_(grad)
        y = Integrator(method, sub).step(system, xx, uu, dt, dW)
        if grad:
            y.sum().backward()

    def theirs(method, grad):
        xx, uu = x.clone().requires_grad_(grad), u.clone().requires_grad_(grad)
        area = "space-time" if method == "srk" else "none"
        bm = torchsde.BrownianInterval(
            0.0, dt, size=(B, system.noise_dim), dtype=D, levy_area_approximation=area
        )
        ts = torch.tensor([0.0, dt], dtype=D)
        y = torchsde.sdeint(TorchSDE(system, uu, noise), xx, ts, method=method, dt=h, bm=bm)[-1]
        if grad:
            y.sum().backward()

    schemes = {"ours euler": lambda g: ours("euler", g), "ours rk4": lambda g: ours("rk4", g)}
    schemes["torchsde euler"] = lambda g: theirs("euler", g)
    if noise == "additive":
        schemes["torchsde srk"] = lambda g: theirs("srk", g)
    for fn in schemes.values():  # warm-up
        fn(False)
        fn(True)
    return {
        label: (timed(lambda fn=fn: fn(False), rounds), timed(lambda fn=fn: fn(True), rounds))
        for label, fn in schemes.items()
    }


def drift_accuracy(torchsde, dt):
    """Relative error at t = 10 s against the pendulum's exact solution with σ = 0 (4 sub-steps)."""
    p = ElasticTwoLink(sigma=0.0)
    A = torch.autograd.functional.jacobian(lambda z: p.f(z[None])[0], torch.zeros(8, dtype=D))
    x0 = torch.tensor([[-math.pi / 2 + 0.05, 0.1, -math.pi / 2, 0.02, 0.1, -0.2, 0.3, 0.5]], dtype=D)
    exact = torch.linalg.matrix_exp(A * 10.0) @ x0[0]
    out = {}
    zero_u, zero_dW = torch.zeros(1, 2, dtype=D), torch.zeros(1, 4, 2, dtype=D)
    for method in ("euler", "rk4"):
        x = x0.clone()
        for _ in range(1000):
            x = Integrator(method, 4).step(p, x, zero_u, dt, zero_dW)
        out[f"ours {method}"] = float((x[0] - exact).norm() / exact.norm())
    sde = TorchSDE(p, zero_u, "additive")
    ts = torch.linspace(0, 10.0, 1001, dtype=D)
    for method in ("euler", "srk"):
        area = "space-time" if method == "srk" else "none"
        bm = torchsde.BrownianInterval(0.0, 10.0, size=(1, 2), dtype=D, levy_area_approximation=area)
        y = torchsde.sdeint(sde, x0, ts, method=method, dt=dt / 4, bm=bm)[-1]
        out[f"torchsde {method}"] = float((y[0] - exact).norm() / exact.norm())
    return out


def main() -> None:
    import torchsde

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=9)
    args = ap.parse_args()
    dt = 0.01
    print(
        f"torch {torch.__version__}, torchsde {torchsde.__version__}, float64, CPU, "
        f"{torch.get_num_threads()} threads, batch {args.batch}, Δt = {dt}, median of {args.rounds} rounds\n"
    )
    print("| system | scheme | sub-steps | forward (ms) | forward+backward (ms) | × ours rk4 (f+b) |")
    print("|---|---|---|---|---|---|")
    for name, system, x, sub, noise in cases(args.batch):
        rows = bench_case(torchsde, system, x, sub, noise, dt, args.rounds)
        ref = rows["ours rk4"][1]
        for label, (tf, tfb) in rows.items():
            print(f"| {name} | {label} | {sub} | {1e3 * tf:.3f} | {1e3 * tfb:.3f} | {tfb / ref:.2f} |")
    print("\n| scheme (pendulum, σ = 0, 10 s, 4 sub-steps of 2.5 ms) | relative error |")
    print("|---|---|")
    for label, err in drift_accuracy(torchsde, dt).items():
        print(f"| {label} | {err:.2e} |")


if __name__ == "__main__":
    main()
