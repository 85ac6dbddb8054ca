"""hdsc_torch: high-relative-degree stochastic control barrier and Lyapunov functions in PyTorch."""

from hdsc_torch import classk, systems
from hdsc_torch.ito import generator
from hdsc_torch.towers import BarrierTower, LyapunovTower

__all__ = ["BarrierTower", "LyapunovTower", "classk", "generator", "systems"]
__version__ = "0.1.0"
