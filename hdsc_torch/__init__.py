"""hdsc_torch: high-relative-degree stochastic control barrier and Lyapunov functions in PyTorch.

Data flows one way: system (f, G, Σ) → towers (ψ_i, χ_i) → QP rows → safe control → simulator.
"""

from hdsc_torch import classk, functions, qp, systems
from hdsc_torch._config import ConfigError
from hdsc_torch.admissibility import (
    AdmissibilityError,
    check_admissibility,
    check_feasibility,
    propose_gains,
    sample_safe_states,
    scan_gains,
)
from hdsc_torch.ito import infinitesimal_generator
from hdsc_torch.layer import InfeasibleQPError, SafetyLayer, SafetyResult, load_safety_layer
from hdsc_torch.towers import (
    BarrierTower,
    DomainError,
    HOCBFTower,
    LyapunovTower,
    RelativeDegreeError,
)

__all__ = [
    "AdmissibilityError",
    "BarrierTower",
    "ConfigError",
    "DomainError",
    "HOCBFTower",
    "InfeasibleQPError",
    "LyapunovTower",
    "RelativeDegreeError",
    "SafetyLayer",
    "SafetyResult",
    "check_admissibility",
    "check_feasibility",
    "classk",
    "functions",
    "infinitesimal_generator",
    "load_safety_layer",
    "propose_gains",
    "qp",
    "sample_safe_states",
    "scan_gains",
    "systems",
]
__version__ = "0.1.0"
