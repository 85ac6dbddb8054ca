"""hdsc_torch: high-relative-degree stochastic control barrier and Lyapunov functions in PyTorch.

Data flows one way: system (f, G, Σ) → towers (ψ_i, χ_i) → QP rows → safe control → simulator.
"""

from hdsc_torch import classk, functions, qp, systems
from hdsc_torch.admissibility import check_admissibility, propose_gains
from hdsc_torch.ito import infinitesimal_generator
from hdsc_torch.layer import InfeasibleQPError, SafetyLayer, SafetyResult, load_safety_layer
from hdsc_torch.towers import BarrierTower, HOCBFTower, LyapunovTower

__all__ = [
    "BarrierTower",
    "HOCBFTower",
    "InfeasibleQPError",
    "LyapunovTower",
    "SafetyLayer",
    "SafetyResult",
    "check_admissibility",
    "classk",
    "functions",
    "infinitesimal_generator",
    "load_safety_layer",
    "propose_gains",
    "qp",
    "systems",
]
__version__ = "0.1.0"
