"""Straight-line programs of elementwise torch ops, printed forward and in reverse (adjoint) mode.

A program is a list of instructions `out = op(args; c)` over named values — the state columns `x_k`
(B,), the parameters `p_i` (0-d), temporaries `t_j` — and Python float literals. Each instruction is
one torch op:

| op           | forward                        | adjoint contributions (ḡ = adjoint of out)           |
|--------------|--------------------------------|------------------------------------------------------|
| `mul`      | a · b                          | ā += ḡ b,  b̄ += ḡ a                                 |
| `div`      | a / b                          | ā += ḡ / b,  b̄ −= ḡ out / b                         |
| `add/sub`  | a ± b                          | ā += ḡ,  b̄ ±= ḡ                                     |
| `scale`    | c a  (`neg`: c = −1)         | ā += c ḡ                                             |
| `addc`     | a + c                          | ā += ḡ                                               |
| `rsubc`    | c − a                          | ā −= ḡ                                               |
| `rdivc`    | c / a                          | ā −= ḡ out / a                                       |
| `addcmul`  | s + c a b                      | s̄ += ḡ,  ā += c ḡ b,  b̄ += c ḡ a                   |
| `addcdiv`  | s + c a / b                    | s̄ += ḡ,  ā += c ḡ / b,  b̄ −= c ḡ a / b²            |
| `axpy`     | s + c a                        | s̄ += ḡ,  ā += c ḡ                                   |
| `pow`      | a ** c                         | ā += c ḡ a^(c−1)                                     |
| `powt`     | a ** b  (`rpowc`: c ** a)    | ā += ḡ b a^(b−1),  b̄ += ḡ out log a                 |
| `atan2`    | atan2(a, b)                    | ā += ḡ b / (a² + b²),  b̄ −= ḡ a / (a² + b²)         |
| `sqrt`, `rsqrt`, `exp`, `log`, `sin`, … | f(a) | ā += ḡ f′(a)                             |
| `bcast`    | zeros_like(x_0) + a            | ā += ḡ (a constant or parameter-only output)         |
| `clone`    | a.clone()                      | ā += ḡ (an output that is an input)                  |

The *forward* function evaluates the program; `Program` wraps it in a `torch.autograd.Function`
whose backward runs the generated *adjoint* (reverse-mode source transformation): plain tensor ops, no
autograd graph to record or walk. Measured on the chain of integrators with r = 6 at batch 1024 (2,034 ops):
forward+backward 17 ms, against 26 ms for autograd through the same forward code. When a caller asks for
higher derivatives (`create_graph=True`) the backward instead re-runs the forward under autograd and
differentiates that, so every order of differentiation stays exact.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

_NAME = re.compile(r"^[txp]\d+$")

#: one-argument functions: torch name, and the adjoint ā += ḡ · (factor), written in terms of a and out
_UNARY = {
    "sqrt": "torch.sqrt",
    "rsqrt": "torch.rsqrt",
    "exp": "torch.exp",
    "log": "torch.log",
    "sin": "torch.sin",
    "cos": "torch.cos",
    "tan": "torch.tan",
    "tanh": "torch.tanh",
    "sinh": "torch.sinh",
    "cosh": "torch.cosh",
    "asin": "torch.asin",
    "acos": "torch.acos",
    "atan": "torch.atan",
    "erf": "torch.erf",
}


@dataclass(frozen=True)
class Instr:
    """`out = op(args; c)`: one torch op (module docstring); `args` are names or float literals."""

    out: str
    op: str
    args: tuple[str, ...]
    c: float = 1.0


def _is_literal(s: str) -> bool:
    """A float literal such as `0.5` or `(-2.0)`, as opposed to a value name (x_k, p_i, t_j, g_j)."""
    try:
        float(s.strip("()"))
    except ValueError:
        return False
    return True


def is_name(s: str) -> bool:
    """A value (x_k, p_i, t_j), as opposed to a float literal."""
    return bool(_NAME.match(s))


def forward_text(ins: Instr) -> str:
    """The right-hand side of one instruction."""
    a = ins.args
    c = _lit(ins.c)
    match ins.op:
        case "mul":
            return f"{a[0]} * {a[1]}"
        case "div":
            return f"{a[0]} / {a[1]}"
        case "add":
            return f"{a[0]} + {a[1]}"
        case "sub":
            return f"{a[0]} - {a[1]}"
        case "scale":
            return f"{c} * {a[0]}"
        case "neg":
            return f"-{a[0]}"
        case "addc":
            return f"{a[0]} + {ins.c!r}" if ins.c >= 0 else f"{a[0]} - {-ins.c!r}"
        case "rsubc":
            return f"{c} - {a[0]}"
        case "rdivc":
            return f"{c} / {a[0]}"
        case "rpowc":
            return f"torch.pow({c}, {a[0]})"
        case "addcmul":
            return f"torch.addcmul({a[0]}, {a[1]}, {a[2]}{_value(ins.c)})"
        case "addcdiv":
            return f"torch.addcdiv({a[0]}, {a[1]}, {a[2]}{_value(ins.c)})"
        case "axpy":
            return f"torch.add({a[0]}, {a[1]}, alpha={c})"
        case "pow":
            k = int(ins.c) if ins.c == int(ins.c) else ins.c
            return f"{a[0]} ** {_lit(k)}"
        case "powt":
            return f"torch.pow({a[0]}, {a[1]})"
        case "atan2":
            return f"torch.atan2({a[0]}, {a[1]})"
        case "bcast":
            return f"torch.zeros_like({a[1]}) + {a[0]}"
        case "clone":
            return f"{a[0]}.clone()"
        case op if op in _UNARY:
            return f"{_UNARY[op]}({a[0]})"
    raise ValueError(f"unknown instruction {ins.op}")


#: an adjoint value: (name of a tensor, scale); the adjoint is scale × tensor. Scales are carried along and
#: folded into the fused ops that consume them (`value=`/`alpha=`), so a sign or a constant factor never
#: costs an op of its own.
_Adj = tuple[str, float]


class _Adjoint:
    """Reverse-mode code for a program: the adjoint of every value, accumulated with fused ops.

    Helper values the rules need (cos a for sin a, a^(k−1) for a^k, …) are taken from the forward program
    where it already computed them (its value-numbering table), otherwise written once.
    """

    def __init__(self, numbered: dict[tuple, str]) -> None:
        self.lines: list[str] = []
        self.grads: dict[str, _Adj] = {}
        self._numbered = numbered  # forward instructions by (op, args, c)
        self._helpers: dict[tuple, str] = {}
        self._count = 0

    def fresh(self, text: str) -> str:
        name = f"g{self._count}"
        self._count += 1
        self.lines.append(f"{name} = {text}")
        return name

    def helper(self, op: str, *args: str, c: float = 1.0) -> str:
        """The value op(args; c): a forward temporary if the forward computed it, else a new line."""
        if op == "pow" and c == 1.0:
            return args[0]
        if op == "pow" and c == 0.5:
            op, c = "sqrt", 1.0
        key = (op, tuple(args), c)
        if key in self._numbered:
            return self._numbered[key]
        if key not in self._helpers:
            self._helpers[key] = self.fresh(forward_text(Instr("", op, tuple(args), c)))
        return self._helpers[key]

    def square(self, a: str) -> str:
        return self.helper("pow", a, c=2.0)

    def times(self, g: _Adj, v: str) -> _Adj:
        """g · v, as an adjoint value (one op; the scale is carried)."""
        return self.fresh(f"{g[0]} * {v}"), g[1]

    def acc(self, target: str, kind: str, u: _Adj, v: str | None = None, c: float = 1.0) -> None:
        """target̄ += c·u (kind `one`), c·u·v (`mul`) or c·u/v (`div`)."""
        if not is_name(target):
            return
        if v is not None and _is_literal(v):  # a float literal factor (a constant): fold it into the scale
            literal = float(v.strip("()"))
            c, kind, v = (c * literal if kind == "mul" else c / literal), "one", None
        raw, k = u[0], c * u[1]
        cur = self.grads.get(target)
        if cur is None:
            if kind == "one":
                self.grads[target] = (raw, k)  # an alias: nothing is ever written in place
            else:
                self.grads[target] = (self.fresh(f"{raw} {'*' if kind == 'mul' else '/'} {v}"), k)
            return
        ratio = k / cur[1]
        if kind == "one":
            text = {1.0: f"{cur[0]} + {raw}", -1.0: f"{cur[0]} - {raw}"}.get(
                ratio, f"torch.add({cur[0]}, {raw}, alpha={ratio!r})"
            )
        else:
            text = f"torch.add{'cmul' if kind == 'mul' else 'cdiv'}({cur[0]}, {raw}, {v}{_value(ratio)})"
        self.grads[target] = (self.fresh(text), cur[1])

    def value(self, target: str, reduce: bool = False) -> str | None:
        """The finished adjoint of an input as an expression (summed over the batch for a parameter)."""
        if target not in self.grads:
            return None
        raw, k = self.grads[target]
        raw = f"{raw}.sum()" if reduce else raw
        return raw if k == 1.0 else f"{_lit(k)} * {raw}"

    def instruction(self, ins: Instr) -> None:
        g = self.grads.get(ins.out)
        if g is None:
            return
        a, out, c = ins.args, ins.out, ins.c
        match ins.op:
            case "mul":
                self.acc(a[0], "mul", g, a[1])
                self.acc(a[1], "mul", g, a[0])
            case "div":
                self.acc(a[0], "div", g, a[1])
                if is_name(a[1]):
                    self.acc(a[1], "div", self.times(g, out), a[1], -1.0)
            case "add":
                self.acc(a[0], "one", g)
                self.acc(a[1], "one", g)
            case "sub":
                self.acc(a[0], "one", g)
                self.acc(a[1], "one", g, c=-1.0)
            case "scale":
                self.acc(a[0], "one", g, c=c)
            case "neg" | "rsubc":
                self.acc(a[0], "one", g, c=-1.0)
            case "addc" | "bcast" | "clone":
                self.acc(a[0], "one", g)
            case "rdivc":
                self.acc(a[0], "div", self.times(g, out), a[0], -1.0)
            case "rpowc":
                self.acc(a[0], "mul", g, out, math.log(c))
            case "addcmul":
                self.acc(a[0], "one", g)
                self.acc(a[1], "mul", g, a[2], c)
                self.acc(a[2], "mul", g, a[1], c)
            case "addcdiv":
                self.acc(a[0], "one", g)
                self.acc(a[1], "div", g, a[2], c)
                self.acc(a[2], "div", self.times(g, a[1]), self.square(a[2]), -c)
            case "axpy":
                self.acc(a[0], "one", g)
                self.acc(a[1], "one", g, c=c)
            case "pow":
                self.acc(a[0], "mul", g, self.helper("pow", a[0], c=c - 1.0), c)
            case "powt":
                if is_name(a[0]):
                    power = self.helper("powt", a[0], self.helper("addc", a[1], c=-1.0))
                    self.acc(a[0], "mul", self.times(g, a[1]), power)
                self.acc(a[1], "mul", self.times(g, out), self.helper("log", a[0]))
            case "atan2":
                r2 = self.helper("add", self.square(a[0]), self.square(a[1]))
                self.acc(a[0], "div", self.times(g, a[1]), r2)
                self.acc(a[1], "div", self.times(g, a[0]), r2, -1.0)
            case "sqrt":
                self.acc(a[0], "div", g, out, 0.5)
            case "rsqrt":
                self.acc(a[0], "mul", g, self.helper("pow", out, c=3.0), -0.5)
            case "exp":
                self.acc(a[0], "mul", g, out)
            case "log":
                self.acc(a[0], "div", g, a[0])
            case "sin":
                self.acc(a[0], "mul", g, self.helper("cos", a[0]))
            case "cos":
                self.acc(a[0], "mul", g, self.helper("sin", a[0]), -1.0)
            case "tan":
                self.acc(a[0], "mul", g, self.helper("addc", self.square(out), c=1.0))
            case "tanh":
                self.acc(a[0], "mul", g, self.helper("rsubc", self.square(out), c=1.0))
            case "sinh":
                self.acc(a[0], "mul", g, self.helper("cosh", a[0]))
            case "cosh":
                self.acc(a[0], "mul", g, self.helper("sinh", a[0]))
            case "asin" | "acos":
                factor = self.helper("rsqrt", self.helper("rsubc", self.square(a[0]), c=1.0))
                self.acc(a[0], "mul", g, factor, 1.0 if ins.op == "asin" else -1.0)
            case "atan":
                self.acc(a[0], "div", g, self.helper("addc", self.square(a[0]), c=1.0))
            case "erf":
                gauss = self.helper("exp", self.helper("neg", self.square(a[0])))
                self.acc(a[0], "mul", g, gauss, 2.0 / math.sqrt(math.pi))
            case _:
                raise ValueError(f"no adjoint for instruction {ins.op}")


@dataclass
class Program:
    """A compiled program `(x (B, n), p: sequence of 0-d tensors) -> K tensors (B,)`, differentiable.

    Calling it runs the forward code; where autograd records, through `_ProgramFunction`, whose
    backward is the generated adjoint.
    """

    forward: Callable[..., tuple[torch.Tensor, ...]]
    forward_saving: Callable[..., tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]]
    adjoint: Callable[..., tuple[torch.Tensor, list[torch.Tensor]]]
    instructions: tuple[Instr, ...]
    source: str
    ops: int

    def __call__(self, x: torch.Tensor, p: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        if functorch_active():  # torch.func transforms (vmap, grad, jacrev) see the plain torch ops
            return self.forward(x, p)
        if torch.is_grad_enabled() and (x.requires_grad or any(q.requires_grad for q in p)):
            return _ProgramFunction.apply(self, x, *p)
        return self.forward(x, p)


def functorch_active() -> bool:
    """Whether a torch.func transform (vmap, grad, jacrev, …) is running."""
    active = getattr(torch._C, "_are_functorch_transforms_active", None)
    return bool(active()) if active is not None else False


class _ProgramFunction(torch.autograd.Function):
    """Forward: the program's code without recording; backward: its generated adjoint.

    Everything the adjoint reads is kept with `save_for_backward` (never as plain `ctx` attributes: an
    output kept that way would form a reference cycle and keep the whole graph alive until garbage
    collection).
    """

    @staticmethod
    def forward(ctx: Any, program: Program, x: torch.Tensor, *p: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outputs, saved = program.forward_saving(x, p)
        ctx.program, ctx.n_params = program, len(p)
        ctx.save_for_backward(x, *p, *saved)
        return outputs

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, *rest = ctx.saved_tensors
        p, saved = rest[: ctx.n_params], rest[ctx.n_params :]
        program: Program = ctx.program
        needs = ctx.needs_input_grad[1:]
        if torch.is_grad_enabled():  # create_graph=True: differentiate an autograd recording instead
            wanted = [t for t, need in zip([x, *p], needs, strict=True) if need]
            with torch.enable_grad():
                pairs = [(o, g) for o, g in zip(program.forward(x, p), grads, strict=True) if o.requires_grad]
                outputs, weights = [o for o, _ in pairs], [g for _, g in pairs]
                found = torch.autograd.grad(outputs, wanted, weights, create_graph=True, allow_unused=True)
            it = iter(found)
            return (None, *(next(it) if need else None for need in needs))
        gx, gp = program.adjoint(x, p, saved, grads)
        return (None, *(g if need else None for g, need in zip([gx, *gp], needs, strict=True)))


def compile_program(
    name: str,
    program: Sequence[Instr],
    outputs: Sequence[str],
    n: int,
    n_params: int,
    numbered: dict[tuple, str],
) -> Program:
    """Print and compile the forward, forward-with-saving and adjoint functions of `program`.

    `outputs` must be distinct temporaries (the caller clones or broadcasts anything else); `numbered`
    maps (op, args, c) to the temporary of the program that computes it.
    """
    head = [f"    {_targets('x', n)} = x.unbind(1)"]
    if n_params:
        head.append(f"    {_targets('p', n_params)} = p")
    body = [f"    {ins.out} = {forward_text(ins)}" for ins in program]
    result = f"({', '.join(outputs)}{',' if len(outputs) == 1 else ''})"

    adj = _Adjoint(numbered)
    for j, out in enumerate(outputs):
        adj.acc(out, "one", (f"grads[{j}]", 1.0))
    for ins in reversed(program):
        adj.instruction(ins)
    produced = {ins.out for ins in program}
    used = {tok for line in adj.lines for tok in re.findall(r"\bt\d+\b", line)}
    saved = sorted(used & produced, key=lambda s: int(s[1:]))
    saved_tuple = f"({', '.join(saved)}{',' if len(saved) == 1 else ''})"
    gx = [adj.value(f"x{k}") or "torch.zeros_like(x0)" for k in range(n)]
    gp = [adj.value(f"p{i}", reduce=True) or f"torch.zeros_like(p{i})" for i in range(n_params)]

    source = "\n".join(
        [f"def {name}(x, p):", *head, *body, f"    return {result}", ""]
        + [f"def {name}_saving(x, p):", *head, *body, f"    return {result}, {saved_tuple}", ""]
        + [f"def {name}_adjoint(x, p, saved, grads):", *head]
        + ([f"    {', '.join(saved)}{',' if len(saved) == 1 else ''} = saved"] if saved else [])
        + [f"    {line}" for line in adj.lines]
        + [f"    return torch.stack([{', '.join(gx)}], dim=1), [{', '.join(gp)}]", ""]
    )
    namespace: dict = {"torch": torch}
    exec(compile(source, f"<hdsc_torch generated {name}>", "exec"), namespace)
    return Program(
        forward=namespace[name],
        forward_saving=namespace[f"{name}_saving"],
        adjoint=namespace[f"{name}_adjoint"],
        instructions=tuple(program),
        source=source,
        ops=len(program),
    )


def _targets(prefix: str, count: int) -> str:
    """`x0, x1, x2` (or `x0,` for one name): the left-hand side of an unpacking."""
    names = ", ".join(f"{prefix}{i}" for i in range(count))
    return names + ("," if count == 1 else "")


def _lit(v: float) -> str:
    return f"({v!r})" if v < 0 else repr(v)


def _value(c: float) -> str:
    return "" if c == 1.0 else f", value={c!r}"
