"""The elastic re-solve of a compiled period, as one opaque operator (`torch.library.custom_op`).

Where some sample's hard QP is infeasible, `SafetyLayer.solve` solves the elastic problem for those samples
only (`docs/theory.md` §5). In a compiled period (`SafetyLayer.solve_traced`, `hdsc_torch.sim`) the same
re-solve runs as the operator `hdsc_torch::elastic_resolve`: eagerly, with `solve`'s own code, on the
infeasible samples only, and never compiled. It returns, for every sample of the batch,

    u_el (B, m): the elastic control clipped into the box, δ_el (B,): its Lyapunov slack

where the hard QP is infeasible, and 0 elsewhere; the caller keeps them where `feasible` is False. Its
gradient is the eager re-solve's, recomputed in the backward pass (`hdsc_torch::elastic_resolve_backward`),
with respect to the rows (a, b, c, e) and the target; the layer's Q, p, box and elastic weight are data.

Why an operator and not a `torch.cond` around the traced elastic problem (the previous design): the
elastic problem has six variables and 144 candidate sets of up to six rows, so compiling it for the whole
batch doubled the graph inductor compiled for a path that runs in a few periods in a million. Measured on
the car's forward period at batch 256 (2-core CPU, cold cache): 132 s to compile with it, 58 s without
(docs/devnotes/closed_loop.md §16).

The layer is found by a key (`register`), since an operator takes tensors and numbers only: every call to
`SafetyLayer.prepare_traced` registers the layer, and a copied or unpickled layer drops its key
(`SafetyLayer.__getstate__`), so that a key never names another layer.
"""

import itertools
import weakref
from typing import Any

import torch
from torch import Tensor

_LAYERS: weakref.WeakValueDictionary[int, Any] = weakref.WeakValueDictionary()
_KEYS = itertools.count()
#: the dispatcher's thread-local key sets of plain eager code (taken at import): an operator's body runs
#: below autograd, and the backward's recomputation needs autograd back (as torch's invoke_leaf_function)
_EAGER_KEYS = (torch._C._dispatch_tls_local_include_set(), torch._C._dispatch_tls_local_exclude_set())


def register(layer: Any) -> Tensor:
    """The key of `layer` (a `SafetyLayer`), registered under a fresh key unless it holds one already: a
    0-d int64 tensor on the CPU, held as `layer._elastic_key`. A tensor, not an int, so that a compiled
    program takes it as an input: an int would be a constant of the program, and the same period of two
    layers, or of one layer in two processes, two programs (and no hit in inductor's cache)."""
    key = layer.__dict__.get("_elastic_key")
    if key is None or _LAYERS.get(int(key)) is not layer:
        k = next(_KEYS)
        _LAYERS[k] = layer
        key = layer.__dict__["_elastic_key"] = torch.tensor(k, dtype=torch.int64)
    return key


def _layer(key: Tensor) -> Any:
    layer = _LAYERS.get(int(key))
    if layer is None:
        raise RuntimeError(f"hdsc_torch::elastic_resolve: no layer is registered under key {int(key)}")
    return layer


def _solve(key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target, c, e):
    """(u_el, δ_el) of the infeasible samples `idx`, differentiable in the given tensors, and `idx`."""
    from hdsc_torch.layer import TowerRows  # here: hdsc_torch.layer imports this module

    idx = torch.nonzero(~feasible).flatten()
    rows = TowerRows(a, b, in_domain, margin, c, e, lyapunov_in_domain)
    u_el, delta_el = _layer(key)._elastic_resolve(rows, idx, lyapunov_on, target)
    return u_el, delta_el, idx


@torch.library.custom_op("hdsc_torch::elastic_resolve", mutates_args=())
def elastic_resolve(
    key: Tensor,
    feasible: Tensor,
    a: Tensor,
    b: Tensor,
    in_domain: Tensor,
    margin: Tensor,
    lyapunov_in_domain: Tensor,
    lyapunov_on: Tensor,
    target: Tensor,
    c: Tensor | None,
    e: Tensor | None,
) -> tuple[Tensor, Tensor]:
    B, m = target.shape
    u_out, delta_out = target.new_zeros(B, m), target.new_zeros(B)
    if bool(feasible.all()):
        return u_out, delta_out
    # the body runs below the dispatcher's autograd key: no graph is recorded here
    u_el, delta_el, idx = _solve(
        key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target, c, e
    )
    u_out = u_out.index_put((idx,), u_el.to(u_out.dtype))
    return u_out, delta_out.index_put((idx,), delta_el.to(u_out.dtype))


@elastic_resolve.register_fake
def _(key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target, c, e):
    B, m = target.shape
    return target.new_empty(B, m), target.new_empty(B)


@torch.library.custom_op("hdsc_torch::elastic_resolve_backward", mutates_args=())
def elastic_resolve_backward(
    key: Tensor,
    feasible: Tensor,
    a: Tensor,
    b: Tensor,
    in_domain: Tensor,
    margin: Tensor,
    lyapunov_in_domain: Tensor,
    lyapunov_on: Tensor,
    target: Tensor,
    c: Tensor | None,
    e: Tensor | None,
    grad_u: Tensor,
    grad_delta: Tensor,
) -> list[Tensor]:
    """The gradients of ⟨grad_u, u_el⟩ + ⟨grad_δ, δ_el⟩ with respect to a, b, target, c and e (an empty
    tensor for an absent c or e), by autograd through the eager re-solve of the infeasible samples."""
    inputs = [a, b, target] + [t for t in (c, e) if t is not None]
    grads = [torch.zeros_like(t) for t in inputs]
    if not bool(feasible.all()):
        with torch._C._ForceDispatchKeyGuard(*_EAGER_KEYS), torch.enable_grad():
            leaves = [t.detach().requires_grad_(True) for t in inputs]
            la, lb, lt = leaves[:3]
            lc, le = (leaves[3], leaves[4]) if c is not None else (None, None)
            u_el, delta_el, idx = _solve(
                key, feasible, la, lb, in_domain, margin, lyapunov_in_domain, lyapunov_on, lt, lc, le
            )
            outs = torch.autograd.grad(
                (u_el, delta_el),
                leaves,
                (grad_u[idx].to(u_el.dtype), grad_delta[idx].to(delta_el.dtype)),
                allow_unused=True,
            )
        grads = [g if o is None else o.to(g.dtype) for g, o in zip(grads, outs, strict=True)]
    empty = a.new_empty(0)
    if c is None:
        grads += [empty, empty]
    return grads


@elastic_resolve_backward.register_fake
def _(key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target, c, e, *grads):
    empty = a.new_empty(0)
    return [torch.empty_like(a), torch.empty_like(b), torch.empty_like(target)] + (
        [empty, empty] if c is None else [torch.empty_like(c), torch.empty_like(e)]
    )


def _setup_context(ctx, inputs, output) -> None:
    ctx.has_lyapunov = inputs[9] is not None
    ctx.save_for_backward(*(t for t in inputs if t is not None))


def _backward(ctx, grad_u: Tensor, grad_delta: Tensor):
    saved = ctx.saved_tensors
    key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target = saved[:9]
    c, e = (saved[9], saved[10]) if ctx.has_lyapunov else (None, None)
    ga, gb, gt, gc, ge = torch.ops.hdsc_torch.elastic_resolve_backward(
        key, feasible, a, b, in_domain, margin, lyapunov_in_domain, lyapunov_on, target, c, e,
        grad_u, grad_delta,
    )  # fmt: skip
    if not ctx.has_lyapunov:
        gc = ge = None
    return None, None, ga, gb, None, None, None, None, gt, gc, ge


elastic_resolve.register_autograd(_backward, setup_context=_setup_context)
