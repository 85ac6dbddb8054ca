"""An independent derivation of tower rows with sympy, straight from the definitions (docs/theory.md §3–4).

No autograd and no chain rule: every level differentiates the expression of γ_i/ψ_i itself. The systems are
written again here in sympy, so nothing is shared with the torch code under test.
"""

from __future__ import annotations

import sympy as sp


def generator_parts(phi, xs, f, G, S):
    """(𝓛_0 φ, L_G φ) for sympy expressions: ∇φ·f + ½ tr(∇²φ ΣΣᵀ) and ∇φᵀG."""
    grad = sp.Matrix([sp.diff(phi, xi) for xi in xs])
    hess = sp.Matrix([[sp.diff(gi, xj) for xj in xs] for gi in grad])
    L0 = (grad.T * f)[0, 0] + sp.Rational(1, 2) * (hess * S * S.T).trace()
    LG = grad.T * G
    return L0, LG


def barrier_rows(h, xs, f, G, S, gammas, alphas):
    """Levels [ψ_0 … ψ_{r−1}] and the top row (a, b) of the reciprocal barrier tower."""
    levels = [h]
    for i, (gamma, alpha) in enumerate(zip(gammas, alphas, strict=True)):
        L0, LG = generator_parts(gamma / levels[-1], xs, f, G, S)
        a = alpha(levels[-1]) - L0
        if i == len(gammas) - 1:
            return levels, a, -LG
        levels.append(a)
    raise AssertionError


def lyapunov_rows(V, xs, f, G, S, d, upsilons, betas, decay=0):
    """Levels [χ_1 … χ_{r−1}] and the top row (c, e) of the Lyapunov tower."""
    L0, LG = generator_parts(V, xs, f, G, S)
    chi = d - L0 - decay * V
    if not upsilons:
        return [], chi, -LG
    levels, a, b = barrier_rows(chi, xs, f, G, S, upsilons, betas)
    return levels, a, b


def lambdify(xs, exprs):
    return sp.lambdify([xs], exprs, modules="math", cse=True)
