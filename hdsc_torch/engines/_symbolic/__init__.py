"""Symbolic machinery of the fast tower engine (private).

- `.capture` — trace f, G, Σ and the root function once (`make_fx`) and translate the aten graph into
  symengine expressions of the per-sample state symbols x_0 … x_{n−1};
- `.derive` — the tower's levels and top row by the exact Itô chain rule, gains as symbols;
- `.codegen` — common-subexpression elimination and emission of elementwise torch code.
"""
