"""hdsc_torch: high-relative-degree stochastic control barrier and Lyapunov functions in PyTorch.

Data flows one way: system (f, G, Σ) → towers (ψ_i, χ_i) → QP rows → safe control → simulator.
"""

from hdsc_torch import classk, functions, qp, systems
from hdsc_torch.ito import infinitesimal_generator
from hdsc_torch.layer import InfeasibleQPError, SafetyLayer, SafetyResult, load_safety_layer
from hdsc_torch.towers import BarrierTower, LyapunovTower

__all__ = [
    "BarrierTower",
    "InfeasibleQPError",
    "LyapunovTower",
    "SafetyLayer",
    "SafetyResult",
    "classk",
    "functions",
    "infinitesimal_generator",
    "load_safety_layer",
    "qp",
    "systems",
]
__version__ = "0.1.0"
