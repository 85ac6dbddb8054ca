"""The same computations on every available device (CUDA when present; CPU always)."""

import pytest
import torch

from hdsc_torch import BarrierTower, LyapunovTower, SafetyLayer
from hdsc_torch.functions import Ball, QuadraticLyapunov
from hdsc_torch.sim import simulate
from hdsc_torch.systems import Unicycle

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("engine", ["reference", "fast"])
def test_layer_and_rollout_run_on_device(device, engine):
    car = Unicycle(sigma=0.1)
    barrier = BarrierTower(car, Ball([3.0, 2.5], 0.6), 2, gamma=[1.0, 1.0], alpha=[2.0, 2.0], engine=engine)
    lyap = LyapunovTower(car, QuadraticLyapunov([4.0, 4.0]), 2, d=1.0, engine=engine)
    layer = SafetyLayer(car, [barrier], lyap, Q=[1000.0, 10.0], u_lo=[-10, -3], u_hi=[10, 3]).to(device)
    x = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.5, 1.0, 0.3, 0.8]], dtype=torch.float64, device=device)
    x.requires_grad_(True)
    u = layer(x)
    assert u.device.type == device
    u.sum().backward()
    assert x.grad.device.type == device and bool(torch.isfinite(x.grad).all())
    gen = torch.Generator(device=device).manual_seed(0)
    roll = simulate(car, layer.solve, x.detach(), 0.05, 0.01, [barrier.function], gen)
    assert roll.x.device.type == device and bool(torch.isfinite(roll.x).all())
    assert roll.flags["certified"].device.type == device
    if device != "cpu":  # the same numbers as on the CPU
        cpu = layer.to("cpu")(x.detach().cpu())
        torch.testing.assert_close(u.detach().cpu(), cpu, rtol=1e-9, atol=1e-12)
