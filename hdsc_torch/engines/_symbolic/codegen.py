"""Code generation: symengine expressions → a straight-line program of elementwise torch ops.

The outputs are first reduced with common-subexpression elimination (`symengine.cse`); the reduced DAG is
then written as a program (`.program`): one instruction per compound node, each node once, an
identical instruction once (value numbering); sums with their shared factors pulled out, and products of
two factors fused into the sum that uses them (`torch.addcmul`/`addcdiv`). For the unicycle's obstacle
barrier with r_b = 2 the forward code begins

```python
def tower_rows(x, p):
    x0, x1, x2, x3 = x.unbind(1)          # the state columns, (B,) each
    p0, p1, p2, p3 = p                    # 0-d parameters: γ_0, γ_1, k of α_0, k of α_1
    t0 = x1 - 2.5
    t1 = x0 - 3.0
    t2 = t1 ** 2
    t3 = torch.addcmul(t2, t0, t0)
    t4 = t3 - 0.36                        # ψ_0 = h
    ...
    t17 = torch.addcmul(t16, t5, t15)     # ψ_1 = α_0(ψ_0) − 𝓛_0(γ_0/ψ_0)
    ...
```

and the same program printed in reverse is its backward. Only arithmetic, `**` and `torch.<elementwise>`
calls are written, so the code follows the dtype and device of `x` and `p`. Constants are written as
Python floats (`repr`, an exact round trip). The source is produced from expression trees by this package
alone and compiled with `compile`/`exec` in a namespace holding only `torch`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction

import symengine as se

from hdsc_torch.engines._symbolic.capture import UnsupportedError
from hdsc_torch.engines._symbolic.program import Instr, Program, compile_program, is_name

#: symengine functions with a one-argument instruction of the same name (see `.program`)
_FUNCTIONS = {"sin", "cos", "tan", "log", "tanh", "sinh", "cosh", "asin", "acos", "atan", "erf"}


def generate(
    name: str,
    outputs: Sequence[se.Basic],
    states: Sequence[se.Symbol],
    params: Sequence[se.Symbol],
) -> Program:
    """Compile `outputs` (expressions of `states` and `params`) into `name(x, p)`.

    Args:
        outputs: K expressions; the function returns K tensors of shape (B,) (constants are broadcast).
        states: the n state symbols; `x` is (B, n) with column k ↔ `states[k]`.
        params: the parameter symbols; `p` is a sequence of 0-d tensors in this order.
    """
    return generate_views({name: range(len(outputs))}, outputs, states, params)[name]


def generate_views(
    views: Mapping[str, Sequence[int]],
    outputs: Sequence[se.Basic],
    states: Sequence[se.Symbol],
    params: Sequence[se.Symbol],
) -> dict[str, Program]:
    """Several programs over one set of outputs: one cse and one program for all, then for each view
    (name → indices of the outputs it returns) the instructions those outputs need, compiled."""
    replacements, reduced = se.cse(list(outputs))
    writer = _Writer()
    for k, s in enumerate(states):
        writer.names[s] = f"x{k}"
    for i, s in enumerate(params):
        writer.names[s] = f"p{i}"
    for sym, expr in replacements:
        writer.names[sym] = writer.value(expr)
    finals: list[str] = []
    for expr, value in zip(outputs, (writer.value(e) for e in reduced), strict=True):
        if not (expr.free_symbols & set(states)):  # a constant or parameter-only output: broadcast to (B,)
            value = writer.emit("bcast", value, "x0", unique=True)
        elif not value.startswith("t") or value in finals:  # a state column itself, or a repeated output
            value = writer.emit("clone", value, unique=True)
        finals.append(value)
    programs = {}
    for name, indices in views.items():
        wanted = [finals[i] for i in indices]
        needed = set(wanted)
        kept = []
        for ins in reversed(writer.program):  # dead-code elimination: what these outputs depend on
            if ins.out in needed:
                kept.append(ins)
                needed.update(a for a in ins.args if is_name(a))
        kept.reverse()
        outs = {ins.out for ins in kept}
        numbered = {key: out for key, out in writer.numbered.items() if out in outs}
        programs[name] = compile_program(name, kept, wanted, len(states), len(params), numbered)
    return programs


#: a product c · Π base_i ** k_i, with the bases already named: (c, ((name_i, k_i), …))
_Term = tuple[float, tuple[tuple[str, float], ...]]


class _Writer:
    """A straight-line program for a DAG of expressions: one temporary per compound node.

    Sums are written with their common factors pulled out (greedily, the most shared factor first):
    x·a + x·b − x·c becomes x·(a + b − c), two multiplications fewer. The terms of a reduced sum are used once
    (cse has extracted every repeated subexpression), so this never duplicates work. A product of two factors
    is fused into the sum that uses it (`addcmul`/`addcdiv`), an identical instruction is written once
    (value numbering), and symbol-free nodes (√2, 1/√π) become literals.
    """

    def __init__(self) -> None:
        self.names: dict[se.Basic, str] = {}
        self.program: list[Instr] = []
        self.numbered: dict[tuple, str] = {}
        self.constants: dict[se.Basic, float] = {}

    def value(self, expr: se.Basic) -> str:
        """A name or a float literal for `expr`, writing the instructions it needs first."""
        stack: list[tuple[se.Basic, bool]] = [(expr, False)]
        while stack:
            node, ready = stack.pop()
            if node in self.names or _literal(node) is not None:
                continue
            if ready:
                if all(self._constant(c) is not None for c in _children(node)):  # e.g. sqrt(2), 1/sqrt(pi)
                    self.constants[node] = _float(node)
                    self.names[node] = _float_literal(self.constants[node])
                else:
                    self.names[node] = self._render(node)
                continue
            stack.append((node, True))
            for child in _children(node):
                if child not in self.names and _literal(child) is None:
                    stack.append((child, False))
        return self._atom(expr)

    def emit(self, op: str, *args: str, c: float = 1.0, unique: bool = False) -> str:
        """Append `t = op(args; c)` (or reuse an identical earlier instruction) and return t.

        An instruction whose operands are all numbers is evaluated here instead (constant folding), so that
        no temporary ever holds a Python float where a tensor is expected.
        """
        if args and not any(is_name(a) for a in args) and op in _FOLD:
            return _float_literal(_FOLD[op](*(float(a.strip("()")) for a in args), c))
        key = (op, args, c)
        if not unique and key in self.numbered:
            return self.numbered[key]
        out = f"t{len(self.program)}"
        self.program.append(Instr(out, op, tuple(args), c))
        self.numbered[key] = out
        return out

    def _tensor(self, v: str) -> str:
        """A name for `v`: literals become a broadcast tensor (for ops that need a tensor operand)."""
        return v if is_name(v) else self.emit("bcast", v, "x0")

    def _constant(self, e: se.Basic) -> float | None:
        """The value of a symbol-free node (a number, π, e, or a compound of those seen before), else None."""
        if _literal(e) is not None:
            return _float(e)
        return self.constants.get(e)

    def _atom(self, e: se.Basic) -> str:
        lit = _literal(e)
        return lit if lit is not None else self.names[e]

    def _render(self, e: se.Basic) -> str:
        if isinstance(e, se.Add):
            terms, const = [], 0.0
            for term in e.args:
                if self._constant(term) is not None:
                    const += self._constant(term)
                else:
                    terms.append(self._term(term))
            return self._sum(terms, const)
        if isinstance(e, se.Mul):
            return self._product(*self._term(e))
        if isinstance(e, se.Pow):
            base, exponent = e.args
            if base == se.E:
                return self.emit("exp", self._atom(exponent))
            k = _numeric_exponent(e)
            if k is None:
                if self._constant(base) is not None:
                    return self.emit("rpowc", self._atom(exponent), c=self._constant(base))
                return self.emit("powt", self._atom(base), self._tensor(self._atom(exponent)))
            if k == -0.5:
                return self.emit("rsqrt", self._atom(base))
            if k < 0 and k == int(k):
                return self.emit("pow", self._atom(base), c=k)
            return self._product(*self._term(e))
        if isinstance(e, se.Function):
            fname = type(e).__name__.lower()
            if fname == "atan2":
                return self.emit("atan2", *(self._tensor(self._atom(a)) for a in e.args))
            if fname in _FUNCTIONS:
                return self.emit(fname, self._atom(e.args[0]))
        if isinstance(e, se.Symbol):
            raise UnsupportedError(f"unexpected free symbol {e} in the derived expressions")
        raise UnsupportedError(f"no torch translation for {type(e).__name__} ({str(e)[:80]})")

    def _term(self, e: se.Basic) -> _Term:
        """A product (or a single factor) as (coefficient, ((base name, exponent), …))."""
        coeff, factors = 1.0, []
        for factor in e.args if isinstance(e, se.Mul) else (e,):
            k = _numeric_exponent(factor) if isinstance(factor, se.Pow) else None
            if self._constant(factor) is not None:
                coeff *= self._constant(factor)
            elif k is not None and self._constant(factor.args[0]) is not None:
                coeff *= _float(factor)
            elif k is not None:
                factors.append((self._atom(factor.args[0]), k))
            else:
                factors.append((self._atom(factor), 1.0))
        return coeff, tuple(factors)

    def _power(self, name: str, k: float) -> str:
        """`name ** k` for a numeric k > 0."""
        if k == 1:
            return name
        if k == 0.5:
            return self.emit("sqrt", name)
        return self.emit("pow", name, c=k)

    def _chain(self, factors: list[str]) -> str:
        acc = factors[0]
        for f in factors[1:]:
            acc = self.emit("mul", acc, f)
        return acc

    def _product(self, coeff: float, factors: tuple[tuple[str, float], ...]) -> str:
        """c · Π base ** k."""
        num = [self._power(b, k) for b, k in factors if k > 0]
        den = [self._power(b, -k) for b, k in factors if k < 0]
        if not num:
            if not den:
                return _float_literal(coeff)
            return self.emit("rdivc", self._chain(den), c=coeff)
        value = self._chain(num)
        if den:
            value = self.emit("div", value, self._chain(den))
        if coeff == -1.0:
            return self.emit("neg", value)
        return value if coeff == 1.0 else self.emit("scale", value, c=coeff)

    def _sum(self, terms: list[_Term], const: float) -> str:
        """Σ terms + const, the most shared factor pulled out first (class docstring)."""
        terms = list(terms)
        while True:
            counts: dict[tuple[str, bool], int] = {}
            for _, factors in terms:
                for b, k in factors:
                    counts[(b, k > 0)] = counts.get((b, k > 0), 0) + 1
            best = max(counts.items(), key=lambda item: item[1], default=None)
            if best is None or best[1] < 2:
                break
            (base, positive), _ = best
            group = [t for t in terms if any(b == base and (k > 0) == positive for b, k in t[1])]
            rest = [t for t in terms if t not in group]
            k_out = min((k for _, fs in group for b, k in fs if b == base), key=abs)
            inner = [(c, _divide(fs, base, k_out)) for c, fs in group]
            common = abs(inner[0][0]) if len({abs(c) for c, _ in inner}) == 1 else 1.0
            inner = [(c / common, fs) for c, fs in inner]
            inner_name = self._sum([t for t in inner if t[1]], sum(c for c, fs in inner if not fs))
            if is_name(inner_name):
                terms = [*rest, (common, ((inner_name, 1.0), (base, k_out)))]
            else:  # the group's cofactors add up to a number: fold it into the coefficient
                terms = [*rest, (common * float(inner_name.strip("()")), ((base, k_out),))]
        const += sum(c for c, factors in terms if not factors)
        terms = sorted((t for t in terms if t[1]), key=lambda t: t[0] < 0)  # a positive term first
        if not terms:
            return _float_literal(const)
        value = self._product(*terms[0])
        for c, factors in terms[1:]:
            value = self._accumulate(value, c, factors)
        return value if const == 0.0 else self.emit("addc", value, c=const)

    def _accumulate(self, acc: str, c: float, factors: tuple[tuple[str, float], ...]) -> str:
        """acc + c · Π base ** k in as few ops as possible: a product of two factors and its coefficient are
        fused into the addition (`addcmul`/`addcdiv`)."""
        if len(factors) == 1 and factors[0][1] == 2.0:  # c·b²: b·b fused, no power of its own
            return self.emit("addcmul", acc, factors[0][0], factors[0][0], c=c)
        num = [self._power(b, k) for b, k in factors if k > 0]
        den = [self._power(b, -k) for b, k in factors if k < 0]
        for v in [v for v in num if not is_name(v)]:  # powers of constants folded to numbers
            c *= float(v.strip("()"))
            num.remove(v)
        for v in [v for v in den if not is_name(v)]:
            c /= float(v.strip("()"))
            den.remove(v)
        if not num and not den:
            return self.emit("addc", acc, c=c)
        if not num:
            return self.emit("add", acc, self.emit("rdivc", self._chain(den), c=c))
        if len(num) == 2 and not den:
            return self.emit("addcmul", acc, num[0], num[1], c=c)
        if len(num) == 1 and len(den) == 1:
            return self.emit("addcdiv", acc, num[0], den[0], c=c)
        if len(num) == 1 and not den:
            if abs(c) == 1.0:
                return self.emit("add" if c > 0 else "sub", acc, num[0])
            return self.emit("axpy", acc, num[0], c=c)
        term = self._chain(num) if not den else self.emit("div", self._chain(num), self._chain(den))
        term = term if abs(c) == 1.0 else self.emit("scale", term, c=abs(c))
        return self.emit("add" if c > 0 else "sub", acc, term)


def _divide(factors: tuple[tuple[str, float], ...], base: str, k: float) -> tuple[tuple[str, float], ...]:
    """The factors of a product divided by base ** k."""
    out = []
    for b, e in factors:
        if b == base:
            e = e - k
        if e != 0:
            out.append((b, e))
    return tuple(out)


def _numeric_exponent(e: se.Pow) -> float | None:
    exponent = e.args[1]
    if e.args[0] == se.E:
        return None
    return _float(exponent) if isinstance(exponent, se.Number) else None


def _children(e: se.Basic) -> list[se.Basic]:
    """The nodes whose names the rendering of `e` refers to (sums and products see through to bases)."""
    if isinstance(e, se.Add):
        return [c for term in e.args if not isinstance(term, se.Number) for c in _children_of_product(term)]
    if isinstance(e, se.Mul):
        return _children_of_product(e)
    if isinstance(e, se.Pow):
        if e.args[0] == se.E:
            return [e.args[1]]
        return [e.args[0]] if _numeric_exponent(e) is not None else list(e.args)
    return list(e.args)


def _children_of_product(e: se.Basic) -> list[se.Basic]:
    out = []
    for factor in e.args if isinstance(e, se.Mul) else (e,):
        if isinstance(factor, se.Number):
            continue
        if isinstance(factor, se.Pow) and _numeric_exponent(factor) is not None:
            out.append(factor.args[0])
        else:
            out.append(factor)
    return out


def _float(n: se.Basic) -> float:
    if isinstance(n, se.Integer):
        return float(int(n))
    if isinstance(n, se.Rational):
        return float(Fraction(int(n.p), int(n.q)))
    try:
        return float(n)
    except (TypeError, RuntimeError) as err:
        raise UnsupportedError(f"non-real number {n}") from err


#: constant folding of instructions on numbers: op → f(*operands, c) (see Instr in program.py)
_FOLD = {
    "mul": lambda a, b, c: a * b,
    "div": lambda a, b, c: a / b,
    "add": lambda a, b, c: a + b,
    "sub": lambda a, b, c: a - b,
    "scale": lambda a, c: c * a,
    "neg": lambda a, c: -a,
    "addc": lambda a, c: a + c,
    "rsubc": lambda a, c: c - a,
    "rdivc": lambda a, c: c / a,
    "rpowc": lambda a, c: c**a,
    "pow": lambda a, c: a**c,
    "powt": lambda a, b, c: a**b,
    "addcmul": lambda s, a, b, c: s + c * a * b,
    "addcdiv": lambda s, a, b, c: s + c * a / b,
    "axpy": lambda s, a, c: s + c * a,
    "sqrt": lambda a, c: math.sqrt(a),
    "rsqrt": lambda a, c: 1 / math.sqrt(a),
    "atan2": lambda a, b, c: math.atan2(a, b),
    **{
        name: (lambda fn: lambda a, c: fn(a))(getattr(math, name))
        for name in ("sin", "cos", "tan", "exp", "log", "tanh", "sinh", "cosh", "asin", "acos", "atan", "erf")
    },
}


def _float_literal(v: float) -> str:
    if not math.isfinite(v):
        raise UnsupportedError(f"non-finite constant {v} in the derived expressions")
    return f"({v!r})" if v < 0 else repr(v)


def _literal(e: se.Basic) -> str | None:
    """A Python literal for a numeric leaf (numbers, π, e), or None."""
    if isinstance(e, se.Number):
        return _float_literal(_float(e))
    if e == se.pi:
        return repr(math.pi)
    if e == se.E:
        return repr(math.e)
    return None
