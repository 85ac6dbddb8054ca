"""The Itô generator of a control-affine SDE, by autograd.

For `dx = (f + G u) dt + Σ dW` and a C² function φ the generator at control u is

    𝓛_u φ(x) = ∇φ·(f + G u) + ½ tr(∇²φ Σ Σᵀ) = 𝓛_0 φ(x) + (L_G φ)(x) u,
    𝓛_0 φ   = ∇φ·f + ½ Σ_j Σ_jᵀ ∇²φ Σ_j        (Σ_j the j-th column of Σ),
    L_G φ   = ∇φᵀ G                             (a row of m Lie derivatives).

The Hessian term is formed with one Hessian-vector product per noise column,
`grad(∇φ, x, grad_outputs=Σ_j(x), create_graph=True)`, with Σ_j(x) *not* detached, so that a later level
differentiating 𝓛_0 φ also differentiates through Σ(x) (`docs/theory.md` §1: detaching Σ, or forming
∇(∇φ·Σ_j), is wrong as soon as Σ depends on the state).

Everything here is the plain nested-autograd construction: obviously correct, exponential in the number of
nested generators, and therefore the *reference* against which faster engines are tested.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from hdsc_torch.systems.base import ControlAffineSDE


def _grad(y: torch.Tensor, x: torch.Tensor, v: torch.Tensor | None = None) -> torch.Tensor:
    """Vector-Jacobian product `vᵀ ∂y/∂x` with `create_graph=True`; zeros where y does not depend on x."""
    if not y.requires_grad:
        return torch.zeros_like(x)
    (g,) = torch.autograd.grad(y, x, grad_outputs=v, create_graph=True, allow_unused=True)
    return torch.zeros_like(x) if g is None else g


def ito_terms(
    phi: torch.Tensor, x: torch.Tensor, f: torch.Tensor, G: torch.Tensor, Sigma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The generator of φ split into its u-free and u-linear parts.

    Args:
        phi: (B,) values φ(x), computed from `x` with autograd history.
        x: (B, n) the state, `requires_grad=True`; row b of everything depends on x[b] only.
        f, G, Sigma: (B, n), (B, n, m), (B, n, w) evaluated at x (with history, not detached).

    Returns:
        `(L0, LG, grad)`: 𝓛_0 φ (B,), L_G φ = ∇φᵀG (B, m) and ∇φ (B, n), all differentiable.
    """
    g = _grad(phi.sum(), x)
    drift = (g * f).sum(dim=1)
    hessian_term = torch.zeros_like(drift)
    if g.requires_grad:
        for j in range(Sigma.shape[2]):
            sigma_j = Sigma[:, :, j]
            hessian_term = hessian_term + (_grad(g, x, sigma_j) * sigma_j).sum(dim=1)
    LG = torch.einsum("bn,bnm->bm", g, G)
    return drift + 0.5 * hessian_term, LG, g


def infinitesimal_generator(
    phi: Callable[[torch.Tensor], torch.Tensor],
    system: ControlAffineSDE,
    x: torch.Tensor,
    u: torch.Tensor | None = None,
) -> torch.Tensor:
    """𝓛_u φ(x) (B,) for a callable φ: (B, n) → (B,); `u` (B, m), `None` meaning u = 0.

    Differentiable with respect to `x`, `u` and whatever φ and the system depend on.
    """
    system.check_state(x)
    if not x.requires_grad:
        x = x.detach().requires_grad_(True)
    f, G, Sigma = system.dynamics(x)
    L0, LG, _ = ito_terms(phi(x), x, f, G, Sigma)
    if u is None:
        return L0
    if u.shape != (x.shape[0], system.control_dim):
        raise ValueError(f"u must have shape {(x.shape[0], system.control_dim)}, got {tuple(u.shape)}")
    return L0 + (LG * u).sum(dim=1)
