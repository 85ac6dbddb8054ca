"""Capture: the user's plain-torch f, G, Σ and h (or V_0) as symengine expressions of one sample.

The functions are traced once with `make_fx` (symbolic batch size, functionalized so that in-place
assignments such as `G[:, 2, 0] = 1.0` become pure `select_scatter`/`slice_scatter` ops). The aten graph
is then *interpreted* on symbolic data: every tensor is a numpy object array whose entries are symengine
expressions, with batch size 1, and the input is the row `[x_0 … x_{n−1}]` of state symbols. Because the
samples of a batch must not interact (the system contract), one symbolic row describes every row.

| graph value                    | represented as                                                        |
|--------------------------------|-----------------------------------------------------------------------|
| floating tensor (B, d1, …)     | object array (1, d1, …) of symengine expressions                      |
| integer tensor (indices)       | object array of Python ints                                           |
| SymInt (the batch size)        | the int 1                                                             |
| Python float constant          | the *exact* rational it stands for (`float.as_integer_ratio`)       |

Small dense linear algebra — `torch.linalg.solve`, `inv`/`inverse`, `det` (and their `_ex` forms) — is
translated by closed forms on the last two dimensions, for 1 × 1 to 3 × 3 matrices: det A by cofactor
expansion, A⁻¹ = adj(A)/det A (the transposed cofactor matrix), and A X = B as X = adj(A) B / det A
(Cramer's rule), so every entry is an exact rational function of the matrix entries. Larger matrices are
unsupported (the closed forms grow factorially and an exact elimination would need pivoting, which is
data-dependent). The LU factors and pivots these ops also return have no translation: only a graph that
uses them fails. A singular matrix, which torch reports as an error, gives ±inf or NaN in generated code.

Anything the interpreter does not know — an op outside the table of `_HANDLERS`, a comparison or
`where` (data-dependent), `detach` (it cuts derivatives the tower needs), a captured tensor that requires
grad, data-dependent control flow while tracing — raises `UnsupportedError`, whose message names the
reason; the engine then falls back to the reference.

Capture is exact by construction where it succeeds, and the engine still checks it once per tower against
the user's functions on real states (`_check_capture` in `hdsc_torch.engines.fast`).
"""

from __future__ import annotations

import functools
import hashlib
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import symengine as se
import torch
from torch.fx.experimental.proxy_tensor import make_fx

aten = torch.ops.aten

#: batch size of the dummy (fake) input the functions are traced with: ≥ 2 (make_fx specialises sizes 0 and
#: 1) and unlike any state dimension (equal sizes would share one symbol and be confused).
_TRACE_BATCH = 1009


class UnsupportedError(Exception):
    """The fast path cannot represent this system or function; the message says why."""


@dataclass(frozen=True)
class CapturedModel:
    """One sample of the system and the root function as symengine expressions.

    Attributes:
        x: the n state symbols x_0 … x_{n−1}.
        f: n drift entries f_k.
        G: n × m entries G_kc (tuple of rows).
        Sigma: n × w entries Σ_kj (tuple of rows).
        root: h (barrier) or V_0 (Lyapunov).
        fingerprint: sha256 of the traced graph, constants included: equal fingerprints, equal model.
    """

    x: tuple[se.Symbol, ...]
    f: tuple[se.Basic, ...]
    G: tuple[tuple[se.Basic, ...], ...]
    Sigma: tuple[tuple[se.Basic, ...], ...]
    root: se.Basic
    fingerprint: str


def state_symbols(n: int) -> tuple[se.Symbol, ...]:
    return tuple(se.Symbol(f"x{k}") for k in range(n))


def capture(
    dynamics: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    root: Callable[[torch.Tensor], torch.Tensor],
    n: int,
    m: int,
    w: int,
    dtype: torch.dtype,
    device: torch.device,
) -> CapturedModel:
    """Trace `x ↦ (f, G, Σ, root)` and translate it; raises `UnsupportedError`."""

    def whole(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        f, G, Sigma = dynamics(x)
        return f, G, Sigma, root(x)

    graph = trace(whole, n, dtype, device)
    x, outputs = _interpret(graph, n)
    if not (isinstance(outputs, list | tuple) and len(outputs) == 4):
        raise UnsupportedError("the traced function did not return (f, G, Σ, root)")
    f, G, Sigma, r = (np.asarray(o, dtype=object) for o in outputs)
    for name, value, shape in (
        ("f", f, (1, n)),
        ("G", G, (1, n, m)),
        ("Σ", Sigma, (1, n, w)),
        ("root", r, (1,)),
    ):
        if value.shape != shape:
            raise UnsupportedError(f"{name} has shape {value.shape} on one symbolic sample, expected {shape}")
    return CapturedModel(
        x=x,
        f=tuple(f[0]),
        G=tuple(tuple(row) for row in G[0]),
        Sigma=tuple(tuple(row) for row in Sigma[0]),
        root=r[0],
        fingerprint=fingerprint(graph),
    )


def translate(
    fn: Callable[[torch.Tensor], Any],
    n: int,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> tuple[tuple[se.Symbol, ...], Any]:
    """Any batch-first function of x (B, n) as expressions of one sample; raises `UnsupportedError`.

    Returns the state symbols x_0 … x_{n−1} and `fn`'s output(s) as object arrays of their shapes with the
    batch size 1 (a tuple of outputs as a list). `capture` is this for the system and the root function.
    """
    return _interpret(trace(fn, n, dtype, torch.device(device)), n)


def _interpret(graph: torch.fx.GraphModule, n: int) -> tuple[tuple[se.Symbol, ...], Any]:
    x = state_symbols(n)
    X = np.empty((1, n), dtype=object)
    X[0, :] = x
    return x, _Interpreter(graph).run(X)


def trace(
    fn: Callable[[torch.Tensor], Any], n: int, dtype: torch.dtype, device: torch.device
) -> torch.fx.GraphModule:
    """`make_fx` of the functionalized `fn` on a fake (B, n) batch with a symbolic batch size B."""

    def traced(x: torch.Tensor) -> Any:  # a plain one-argument function: make_fx reads the signature
        return fn(x)

    batch = _TRACE_BATCH if n != _TRACE_BATCH else _TRACE_BATCH + 4
    dummy = torch.zeros(batch, n, dtype=dtype, device=device)
    try:
        gm = make_fx(
            torch.func.functionalize(traced, remove="mutations_and_views"),
            tracing_mode="symbolic",
            _allow_non_fake_inputs=True,
        )(dummy)
    except Exception as err:  # data-dependent control flow, .item(), unsupported Python on tensors, …
        kind = type(err).__name__
        text = str(err).strip().splitlines()[0] if str(err).strip() else ""
        if "data-dependent" in str(err) or "DataDependent" in kind:
            raise UnsupportedError(
                f"data-dependent control flow or value access while tracing ({kind}: {text})"
            ) from err
        raise UnsupportedError(f"tracing failed ({kind}: {text})") from err
    for node in gm.graph.nodes:
        if node.op == "get_attr":
            value = getattr(gm, node.target)
            if isinstance(value, torch.Tensor) and value.requires_grad:
                raise UnsupportedError(
                    "a tensor that requires grad is used by the system or the root function (shape "
                    f"{tuple(value.shape)}); it would be baked in as a constant and lose its gradient"
                )
    return gm


def fingerprint(gm: torch.fx.GraphModule) -> str:
    """sha256 of the graph's ops, arguments (floats exactly) and constant tensors' values."""
    h = hashlib.sha256()
    index: dict[torch.fx.Node, int] = {}

    def norm(a: Any) -> Any:
        if isinstance(a, torch.fx.Node):
            return ("node", index[a])
        if isinstance(a, float):
            return ("float", a.hex())
        if isinstance(a, list | tuple):
            return tuple(norm(v) for v in a)
        if isinstance(a, dict):
            return tuple(sorted((k, norm(v)) for k, v in a.items()))
        return repr(a)

    for i, node in enumerate(gm.graph.nodes):
        index[node] = i
        h.update(repr((node.op, str(node.target), norm(node.args), norm(node.kwargs))).encode())
        if node.op == "get_attr":
            value = getattr(gm, node.target)
            if isinstance(value, torch.Tensor):
                t = value.detach().cpu().contiguous()
                h.update(repr((t.dtype, tuple(t.shape))).encode())
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
            else:
                h.update(repr(value).encode())
    return h.hexdigest()


# -- the interpreter ------------------------------------------------------------------------------------


def number(v: Any) -> se.Basic:
    """A Python scalar as an exact symengine number (floats are dyadic rationals)."""
    if isinstance(v, se.Basic):
        return v
    if isinstance(v, bool):
        return se.Integer(int(v))
    if isinstance(v, int):
        return se.Integer(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise UnsupportedError(f"non-finite constant {v}")
        p, q = v.as_integer_ratio()
        return se.Integer(p) if q == 1 else se.Rational(p, q)
    raise UnsupportedError(f"cannot use {type(v).__name__} {v!r} as a number")


def _array(v: Any) -> np.ndarray:
    """A graph value as an object array of symengine numbers/expressions (scalars become 0-d arrays)."""
    if isinstance(v, np.ndarray):
        return v
    out = np.empty((), dtype=object)
    out[()] = number(v)
    return out


def _filled(shape: tuple[int, ...], value: Any) -> np.ndarray:
    out = np.empty(tuple(shape), dtype=object)
    out.fill(number(value))
    return out


def _elementwise(fn: Callable[..., Any], nargs: int = 1) -> Callable[..., np.ndarray]:
    ufunc = np.frompyfunc(fn, nargs, 1)

    def apply(*arrays: Any) -> np.ndarray:
        return _wrap(ufunc(*(_array(a) for a in arrays)))

    return apply


_sin, _cos, _tan = _elementwise(se.sin), _elementwise(se.cos), _elementwise(se.tan)
_exp, _log, _sqrt = _elementwise(se.exp), _elementwise(se.log), _elementwise(se.sqrt)
_tanh, _sinh, _cosh = _elementwise(se.tanh), _elementwise(se.sinh), _elementwise(se.cosh)
_asin, _acos, _atan = _elementwise(se.asin), _elementwise(se.acos), _elementwise(se.atan)
_erf = _elementwise(se.erf)
_atan2 = _elementwise(se.atan2, 2)


def _dim(d: int, ndim: int) -> int:
    return d + ndim if d < 0 else d


def _index(ndim: int, dim: int, key: Any) -> tuple:
    return (slice(None),) * dim + (key,) + (slice(None),) * (ndim - dim - 1)


def _slice(a: np.ndarray, dim: int = 0, start: int | None = None, end: int | None = None, step: int = 1):
    dim = _dim(dim, a.ndim)
    return a[_index(a.ndim, dim, slice(start, end, step))]


def _select(a: np.ndarray, dim: int, index: int) -> np.ndarray:
    dim = _dim(dim, a.ndim)
    return a[_index(a.ndim, dim, index)]


def _scatter(base: np.ndarray, src: np.ndarray, key: tuple) -> np.ndarray:
    out = np.array(base, dtype=object, copy=True)
    out[key] = _array(src)
    return out


def _reshape(a: np.ndarray, shape: Any) -> np.ndarray:
    return np.reshape(a, tuple(int(s) for s in shape))


def _expand(a: np.ndarray, size: Any) -> np.ndarray:
    size = list(size)
    lead = len(size) - a.ndim
    shape = [a.shape[i - lead] if s == -1 else int(s) for i, s in enumerate(size)]
    return np.array(np.broadcast_to(a, tuple(shape)), dtype=object)


def _squeeze(a: np.ndarray, dim: Any = None) -> np.ndarray:
    if dim is None:
        return np.squeeze(a)
    dims = [dim] if isinstance(dim, int) else list(dim)
    dims = tuple(_dim(d, a.ndim) for d in dims if a.shape[_dim(d, a.ndim)] == 1)
    return np.squeeze(a, axis=dims) if dims else a


def _sum(a: np.ndarray, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> np.ndarray:
    out = np.sum(a, axis=_axes(a, dim), keepdims=keepdim, initial=se.Integer(0))
    return _as_exprs(out)


def _axes(a: np.ndarray, dim: Any) -> tuple[int, ...]:
    if dim is None or (isinstance(dim, list | tuple) and len(dim) == 0):
        return tuple(range(a.ndim))
    return tuple(_dim(d, a.ndim) for d in ([dim] if isinstance(dim, int) else dim))


def _mean(a: np.ndarray, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> np.ndarray:
    count = int(np.prod([a.shape[d] for d in _axes(a, dim)]))
    return _sum(a, dim, keepdim) / _array(se.Integer(count))


def _wrap(v: Any) -> Any:
    """Results of numpy on object arrays: 0-d results come back as bare elements; make them arrays again."""
    if v is None or isinstance(v, _Unavailable):  # an op without a result, an output left out
        return v
    if isinstance(v, list | tuple):
        return [_wrap(e) for e in v]
    if isinstance(v, np.ndarray):
        return v if v.dtype == object else v.astype(object)
    return _array(v)


def _as_exprs(a: Any) -> np.ndarray:
    return _elementwise(number)(a)


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _as_exprs(np.matmul(a, b))


def _to_copy(a: np.ndarray, dtype: torch.dtype | None = None, **_: Any) -> np.ndarray:
    if dtype is not None and not dtype.is_floating_point:
        if all(isinstance(v, int) for v in a.flat):  # an index array changing integer type
            return a
        raise UnsupportedError(f"conversion of a function of x to {dtype}")
    return _as_exprs(a)


def _index_tensor(a: np.ndarray, indices: list) -> np.ndarray:
    key = tuple(slice(None) if i is None else np.asarray(i, dtype=np.int64) for i in indices)
    return a[key]


def _index_put(base: np.ndarray, indices: list, values: np.ndarray, accumulate: bool = False) -> np.ndarray:
    key = tuple(slice(None) if i is None else np.asarray(i, dtype=np.int64) for i in indices)
    out = np.array(base, dtype=object, copy=True)
    if accumulate:
        np.add.at(out, key, _array(values))
    else:
        out[key] = _array(values)
    return out


def _arange(start: Any, end: Any = None, step: Any = 1, **kw: Any) -> np.ndarray:
    if end is None:
        start, end = 0, start
    if not all(isinstance(v, int) for v in (start, end, step)):
        raise UnsupportedError("arange with non-integer bounds")
    return np.array(list(range(start, end, step)), dtype=object)


def _cat(tensors: list, dim: int = 0) -> np.ndarray:
    arrays = [_array(t) for t in tensors if not (_array(t).ndim == 1 and _array(t).shape[0] == 0)]
    return np.concatenate(arrays, axis=_dim(dim, arrays[0].ndim))


def _stack(tensors: list, dim: int = 0) -> np.ndarray:
    arrays = [_array(t) for t in tensors]
    return np.stack(arrays, axis=_dim(dim, arrays[0].ndim + 1))


def _split(a: np.ndarray, sizes: Any, dim: int = 0) -> list[np.ndarray]:
    dim = _dim(dim, a.ndim)
    if isinstance(sizes, int):
        bounds = list(range(sizes, a.shape[dim], sizes))
    else:
        bounds = list(np.cumsum(sizes)[:-1])
    return list(np.split(a, bounds, axis=dim))


def _pow(a: Any, b: Any) -> np.ndarray:
    return _elementwise(operator.pow, 2)(a, b)


def _scaled(b: Any, alpha: Any) -> Any:
    return b if alpha == 1 else _array(b) * _array(alpha)


def _diagonal(a: np.ndarray, offset: int = 0, dim1: int = 0, dim2: int = 1) -> np.ndarray:
    return np.array(np.diagonal(a, offset, _dim(dim1, a.ndim), _dim(dim2, a.ndim)), dtype=object)


# -- small dense linear algebra by closed forms ------------------------------------------------------------

#: the largest n for which n × n solve, inverse and determinant are translated (closed forms)
LINALG_MAX_SIZE = 3


class _Unavailable:
    """An output of an op that the interpreter does not represent (the LU factors and pivots that solve and
    det return next to their result). Harmless unless the graph uses it; then the op using it is unsupported.
    """

    def __init__(self, what: str):
        self.what = what


def _find_unavailable(v: Any) -> _Unavailable | None:
    if isinstance(v, _Unavailable):
        return v
    if isinstance(v, list | tuple):
        return next((u for u in map(_find_unavailable, v) if u is not None), None)
    if isinstance(v, dict):
        return _find_unavailable(list(v.values()))
    return None


def _square(A: np.ndarray, op: str) -> int:
    """n for a stack of n × n matrices (..., n, n), n ≤ `LINALG_MAX_SIZE`; otherwise `UnsupportedError`."""
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise UnsupportedError(f"the op {op} needs square matrices, got shape {A.shape}")
    n = A.shape[-1]
    if not 1 <= n <= LINALG_MAX_SIZE:
        raise UnsupportedError(
            f"the op {op} on a {n}×{n} matrix has no symbolic translation: the fast engine translates "
            f"solve, inverse and determinant by closed forms (adjugate, Cramer's rule) for 1×1 to "
            f"{LINALG_MAX_SIZE}×{LINALG_MAX_SIZE} matrices only"
        )
    return n


def _det_adj(A: np.ndarray, op: str) -> tuple[np.ndarray, np.ndarray]:
    """det A (...) and the adjugate adj A (..., n, n) of a stack of n × n matrices (..., n, n), n ≤ 3.

    adj A = Cᵀ with the cofactors C_ij; for n = 3 in cyclic form, indices mod 3,

        C_ij = A_{i+1,j+1} A_{i+2,j+2} − A_{i+1,j+2} A_{i+2,j+1},      det A = Σ_j A_0j C_0j,

    so that A adj A = adj A · A = det A · I exactly.
    """
    A = _array(A)
    n = _square(A, op)

    def e(i: int, j: int) -> Any:
        return A[..., i % n, j % n]

    adj = np.empty(A.shape, dtype=object)
    if n == 1:
        det = e(0, 0)
        adj[..., 0, 0] = se.Integer(1)
    elif n == 2:
        det = e(0, 0) * e(1, 1) - e(0, 1) * e(1, 0)
        adj[..., 0, 0], adj[..., 0, 1] = e(1, 1), -e(0, 1)
        adj[..., 1, 0], adj[..., 1, 1] = -e(1, 0), e(0, 0)
    else:
        for i in range(3):
            for j in range(3):
                adj[..., j, i] = e(i + 1, j + 1) * e(i + 2, j + 2) - e(i + 1, j + 2) * e(i + 2, j + 1)
        det = e(0, 0) * adj[..., 0, 0] + e(0, 1) * adj[..., 1, 0] + e(0, 2) * adj[..., 2, 0]
    return _as_exprs(det), _as_exprs(adj)


def _lu_outputs(op: str) -> tuple[_Unavailable, _Unavailable]:
    """The (LU, pivots) outputs of solve and det: not represented."""
    return _Unavailable(f"the LU factors of {op}"), _Unavailable(f"the pivots of {op}")


def _info(A: np.ndarray) -> np.ndarray:
    """The `info` output of the *_ex ops: 0 (success) per matrix; a singular one gives inf/NaN instead."""
    return np.full(np.shape(A)[:-2], 0, dtype=object)


def _det(A: Any, op: str) -> np.ndarray:
    return _det_adj(A, op)[0]


def _inv(A: Any, op: str) -> np.ndarray:
    det, adj = _det_adj(A, op)
    return _as_exprs(adj / det[..., None, None])


def _solve(A: Any, B: Any, left: bool = True, op: str = "solve") -> np.ndarray:
    """X with A X = B (left) or X A = B, for A (..., n, n) and B (..., n, k) — or a vector B (..., n) when
    B has A's shape without its last dimension (torch's rule) — as adj(A) B / det A (Cramer's rule)."""
    A, B = _array(A), _array(B)
    det, adj = _det_adj(A, op)
    vector = B.ndim == 1 or (B.ndim == A.ndim - 1 and B.shape == A.shape[:-1])
    B_ = B[..., None] if vector else B
    X = np.matmul(adj, B_) if left else np.matmul(B_, adj)
    X = X / det[..., None, None]
    return _as_exprs(X[..., 0] if vector else X)


def _views(*names: str) -> list:
    out = []
    for name in names:
        packet = getattr(aten, name, None)
        copy = getattr(aten, f"{name}_copy", None)
        out += [p for p in (packet, copy) if p is not None]
    return out


def _handlers() -> dict[Any, Callable[..., Any]]:
    h: dict[Any, Callable[..., Any]] = {}

    def reg(packets: list, fn: Callable[..., Any]) -> None:
        for p in packets:
            for overload in p.overloads():
                h[getattr(p, overload)] = fn

    # structure: views (functionalized as *_copy), selection, assembly, scatter
    reg(_views("alias"), lambda a: a)
    reg([aten.clone, aten.lift_fresh_copy, aten.lift_fresh, aten.contiguous], lambda a, **_: a)
    reg(_views("select"), _select)
    reg(_views("slice"), _slice)
    reg(_views("view", "_unsafe_view", "reshape"), _reshape)
    reg(_views("expand"), lambda a, size, implicit=False: _expand(a, size))
    reg(_views("unsqueeze"), lambda a, dim: np.expand_dims(a, _dim(dim, a.ndim + 1)))
    reg(_views("squeeze"), _squeeze)
    reg(_views("permute"), lambda a, dims: np.transpose(a, tuple(_dim(d, a.ndim) for d in dims)))
    reg(_views("transpose"), lambda a, d0, d1: np.swapaxes(a, _dim(d0, a.ndim), _dim(d1, a.ndim)))
    reg(_views("t"), lambda a: a.T)
    reg(_views("diagonal"), _diagonal)
    reg(_views("unbind"), lambda a, dim=0: [_select(a, dim, i) for i in range(a.shape[_dim(dim, a.ndim)])])
    reg(_views("split", "split_with_sizes"), _split)
    reg([aten.index], _index_tensor)
    reg([aten.cat], _cat)
    reg([aten.stack], _stack)
    reg([aten.select_scatter], lambda b, s, dim, i: _scatter(b, s, _index(b.ndim, _dim(dim, b.ndim), i)))
    reg(
        [aten.slice_scatter],
        lambda b, s, dim=0, start=None, end=None, step=1: _scatter(
            b, s, _index(b.ndim, _dim(dim, b.ndim), slice(start, end, step))
        ),
    )
    reg([aten.index_put], _index_put)
    reg([aten.copy], lambda a, src, non_blocking=False: _as_exprs(np.broadcast_to(_array(src), a.shape)))
    reg([aten.fill], lambda a, value: _filled(a.shape, _array(value)[()]))
    reg([aten._to_copy], _to_copy)
    # creation
    reg([aten.zeros], lambda size, **_: _filled(tuple(size), 0))
    reg([aten.ones], lambda size, **_: _filled(tuple(size), 1))
    reg([aten.full], lambda size, value, **_: _filled(tuple(size), value))
    reg([aten.new_zeros], lambda a, size, **_: _filled(tuple(size), 0))
    reg([aten.new_ones], lambda a, size, **_: _filled(tuple(size), 1))
    reg([aten.new_full], lambda a, size, value, **_: _filled(tuple(size), value))
    reg([aten.zeros_like], lambda a, **_: _filled(a.shape, 0))
    reg([aten.ones_like], lambda a, **_: _filled(a.shape, 1))
    reg([aten.full_like], lambda a, value, **_: _filled(a.shape, value))
    reg([aten.scalar_tensor], lambda value, **_: _array(value))
    reg([aten.arange], _arange)
    reg(
        [aten.eye],
        lambda n, m=None, **_: _as_exprs(np.eye(n, n if m is None else m, dtype=np.int64).astype(object)),
    )
    # arithmetic
    reg([aten.add], lambda a, b, alpha=1: _array(a) + _array(_scaled(b, alpha)))
    reg([aten.sub], lambda a, b, alpha=1: _array(a) - _array(_scaled(b, alpha)))
    reg([aten.rsub], lambda a, b, alpha=1: _array(b) - _array(_scaled(a, alpha)))
    reg([aten.mul], lambda a, b: _array(a) * _array(b))
    h[aten.div.Tensor] = h[aten.div.Scalar] = lambda a, b: _array(a) / _array(b)
    reg([aten.true_divide], lambda a, b: _array(a) / _array(b))
    reg([aten.neg], lambda a: -_array(a))
    reg([aten.reciprocal], lambda a: _array(se.Integer(1)) / _array(a))
    reg([aten.square], lambda a: _pow(a, 2))
    reg([aten.pow], _pow)
    reg([aten.sin], _sin)
    reg([aten.cos], _cos)
    reg([aten.tan], _tan)
    reg([aten.exp], _exp)
    reg([aten.log], _log)
    reg([aten.sqrt], _sqrt)
    reg([aten.rsqrt], lambda a: _array(se.Integer(1)) / _sqrt(a))
    reg([aten.tanh], _tanh)
    reg([aten.sinh], _sinh)
    reg([aten.cosh], _cosh)
    reg([aten.asin], _asin)
    reg([aten.acos], _acos)
    reg([aten.atan], _atan)
    reg([aten.atan2], _atan2)
    reg([aten.erf], _erf)
    reg([aten.sigmoid], lambda a: _array(se.Integer(1)) / (_array(se.Integer(1)) + _exp(-_array(a))))
    # reductions and products
    reg([aten.sum], _sum)
    reg([aten.mean], _mean)
    reg([aten.mm, aten.bmm, aten.matmul, aten.mv, aten.dot], _matmul)
    reg(
        [aten.addmm, aten.baddbmm],
        lambda bias, a, b, beta=1, alpha=1: _array(bias) * _array(beta) + _matmul(a, b) * _array(alpha),
    )

    # small dense linear algebra (closed forms up to 3 × 3); each handler names its op in its errors
    def reg_op(packets: list, fn: Callable[..., Any]) -> None:
        for p in packets:
            for overload in p.overloads():
                op = getattr(p, overload)
                h[op] = functools.partial(fn, op=str(op))

    def solve_ex(A: Any, B: Any, left: bool = True, check_errors: bool = False, *, op: str) -> tuple:
        return (_solve(A, B, left, op=op), *_lu_outputs(op), _info(A))  # (result, LU, pivots, info)

    def solve_ex_public(A: Any, B: Any, *, left: bool = True, check_errors: bool = False, op: str) -> tuple:
        return _solve(A, B, left, op=op), _info(A)  # (result, info)

    def inv_ex(A: Any, check_errors: bool = False, *, op: str) -> tuple:
        return _inv(A, op), _info(A)  # (inverse, info)

    def det_lu(A: Any, *, op: str) -> tuple:
        return (_det(A, op), *_lu_outputs(op))  # (det, LU, pivots)

    reg_op([aten._linalg_solve_ex], solve_ex)
    reg_op([aten.linalg_solve_ex], solve_ex_public)
    reg_op([aten.linalg_solve], lambda A, B, left=True, *, op: _solve(A, B, left, op=op))
    reg_op([aten.linalg_inv_ex], inv_ex)
    reg_op([aten.linalg_inv, aten.inverse], lambda A, *, op: _inv(A, op))
    reg_op([aten._linalg_det], det_lu)
    reg_op([aten.linalg_det, aten.det], lambda A, *, op: _det(A, op))
    # raises for a singular matrix at run time; symbolically there is nothing to check (module docstring)
    reg([aten._linalg_check_errors], lambda info, api_name, is_matrix: None)
    return h


_HANDLERS = _handlers()

_SYMINT_OPS: dict[Any, Callable[..., Any]] = {
    operator.add: operator.add,
    operator.sub: operator.sub,
    operator.mul: operator.mul,
    operator.floordiv: operator.floordiv,
    operator.mod: operator.mod,
    operator.neg: operator.neg,
    operator.getitem: operator.getitem,
}


class _Interpreter:
    """Runs an aten graph on object arrays of symengine expressions (batch dimension 1)."""

    def __init__(self, gm: torch.fx.GraphModule):
        self.gm = gm

    def run(self, x: np.ndarray) -> Any:
        env: dict[torch.fx.Node, Any] = {}

        def load(a: Any) -> Any:
            if isinstance(a, torch.fx.Node):
                return env[a]
            if isinstance(a, list | tuple):
                return type(a)(load(v) for v in a)
            return a

        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                env[node] = x
            elif node.op == "get_attr":
                env[node] = _constant(getattr(self.gm, node.target))
            elif node.op == "output":
                out = load(node.args[0])
                missing = _find_unavailable(out)
                if missing is not None:
                    raise UnsupportedError(f"the function returns {missing.what}, which has no translation")
                return out
            elif node.op == "call_function":
                env[node] = self._call(node, load(node.args), load(node.kwargs))
            else:
                raise UnsupportedError(f"graph node {node.op} {node.target}")
        raise UnsupportedError("the graph has no output")

    def _call(self, node: torch.fx.Node, args: tuple, kwargs: dict) -> Any:
        target = node.target
        if target in _SYMINT_OPS:
            return _SYMINT_OPS[target](*args)
        if target is aten.sym_size.int:
            return int(args[0].shape[_dim(args[1], args[0].ndim)])
        if target is aten.sym_numel.default:
            return int(np.prod(args[0].shape))
        missing = _find_unavailable((args, kwargs))
        if missing is not None:
            raise UnsupportedError(f"{target} uses {missing.what}, which has no symbolic translation")
        val = node.meta.get("val")
        if isinstance(val, torch.Tensor) and not (val.dtype.is_floating_point or _index_like(target)):
            raise UnsupportedError(
                f"{target} produces a {val.dtype} tensor (comparisons and masks are data-dependent)"
            )
        fn = _HANDLERS.get(target)
        if target in (aten.detach.default, getattr(aten, "detach_copy", aten.detach).default):
            raise UnsupportedError("detach() in the user's code cuts derivatives that the tower needs")
        if fn is None:
            raise UnsupportedError(f"the op {target} has no symbolic translation")
        try:
            return _wrap(fn(*args, **kwargs))
        except UnsupportedError:
            raise
        except Exception as err:
            raise UnsupportedError(f"translating {target} failed ({type(err).__name__}: {err})") from err


#: ops allowed to produce integer tensors (index arrays built from constants)
_INDEX_LIKE = {
    *("arange", "lift_fresh_copy", "lift_fresh", "clone", "alias", "select", "slice", "view", "unsqueeze"),
    *("expand", "cat", "stack", "_to_copy", "reshape", "_unsafe_view", "squeeze"),
}


def _index_like(target: Any) -> bool:
    name = getattr(target, "__name__", "").split(".")[0].removesuffix("_copy")
    return name in _INDEX_LIKE


def _constant(t: Any) -> Any:
    if not isinstance(t, torch.Tensor):
        raise UnsupportedError(f"graph attribute of type {type(t).__name__}")
    values = t.detach().cpu()
    if values.dtype.is_complex:
        raise UnsupportedError("complex constants")
    if values.dtype.is_floating_point:
        flat = [number(float(v)) for v in values.double().flatten().tolist()]
    elif values.dtype == torch.bool:
        raise UnsupportedError("boolean constant tensors (masks)")
    else:
        flat = [int(v) for v in values.flatten().tolist()]
    out = np.empty(len(flat), dtype=object)
    out[:] = flat
    return out.reshape(tuple(values.shape))
