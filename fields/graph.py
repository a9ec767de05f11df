"""Expression graphs: the one intermediate form every field is lowered to.

A :class:`Graph` holds scalar expressions over named variables as a hash-consed DAG
(identical sub-expressions are stored once, so common subexpressions are shared by
construction). :class:`Expr` wraps a node with Python operators so that primitives read
like the formulas they implement. The graph is consumed by :mod:`fields.taylor` (exact
Taylor-mode derivative code) and by :mod:`fields.symbolic` (sympy, for baselines).

Operations: ``const``, ``var``, ``add``, ``sub``, ``mul``, ``div``, ``neg``, ``powf``
(real constant exponent), ``sqrt``, ``exp``, ``log``, ``sin``, ``cos``, ``tan``,
``tanh``, ``atan2``. Integer powers are expanded into products; a general power
``a ** b`` becomes ``exp(b * log(a))``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Graph", "Expr", "GraphError", "MAX_INT_POWER", "FUNCTIONS"]

#: |n| above which ``a ** n`` is refused: such a power overflows for any |a| > 2 and is
#: never what a velocity field means.
MAX_INT_POWER = 64

UNARY = ("neg", "sqrt", "exp", "log", "sin", "cos", "tan", "tanh")
COMMUTATIVE = ("add", "mul")


class GraphError(ValueError):
    """An expression that cannot be built (domain error in a constant, huge power)."""


@dataclass(frozen=True)
class Node:
    op: str
    args: tuple[int, ...] = ()
    value: float | str | None = None


def _fold(op: str, vals: list[float], value) -> float:
    """Evaluate an operation on constants, refusing non-finite results."""
    try:
        if op == "add":
            r = vals[0] + vals[1]
        elif op == "sub":
            r = vals[0] - vals[1]
        elif op == "mul":
            r = vals[0] * vals[1]
        elif op == "div":
            r = vals[0] / vals[1]
        elif op == "neg":
            r = -vals[0]
        elif op == "powf":
            r = math.pow(vals[0], value)
        elif op == "atan2":
            r = math.atan2(vals[0], vals[1])
        else:
            r = getattr(math, op)(vals[0])
    except (ArithmeticError, ValueError) as exc:
        raise GraphError(f"{op} of constant {vals}: {exc}") from None
    if not math.isfinite(r):
        raise GraphError(f"{op} of constant {vals} is not finite")
    return float(r)


class Graph:
    """A hash-consed expression DAG. Node ids are topologically ordered."""

    def __init__(self) -> None:
        self.nodes: list[Node] = []
        self._ids: dict[Node, int] = {}

    # -- construction -------------------------------------------------------------
    def _add(self, node: Node) -> int:
        found = self._ids.get(node)
        if found is not None:
            return found
        self.nodes.append(node)
        self._ids[node] = len(self.nodes) - 1
        return len(self.nodes) - 1

    def const_value(self, i: int) -> float | None:
        n = self.nodes[i]
        return n.value if n.op == "const" else None  # type: ignore[return-value]

    def const(self, value: float) -> Expr:
        value = float(value)
        if not math.isfinite(value):
            raise GraphError(f"constant {value} is not finite")
        return Expr(self, self._add(Node("const", (), value + 0.0)))  # -0.0 -> 0.0

    def var(self, name: str) -> Expr:
        return Expr(self, self._add(Node("var", (), name)))

    def op(self, op: str, *args: int, value: float | None = None) -> int:
        """Add ``op(args)``, folding constants and trivial identities."""
        consts = [self.const_value(a) for a in args]
        if all(c is not None for c in consts):
            return self.const(_fold(op, consts, value)).id  # type: ignore[arg-type]
        a = args[0]
        ca = consts[0]
        cb = consts[1] if len(args) > 1 else None
        if op == "add":
            if ca == 0.0:
                return args[1]
            if cb == 0.0:
                return a
        elif op == "sub":
            if cb == 0.0:
                return a
            if ca == 0.0:
                return self.op("neg", args[1])
            if a == args[1]:
                return self.const(0.0).id
        elif op == "mul":
            if ca == 1.0:
                return args[1]
            if cb == 1.0:
                return a
            if ca == 0.0 or cb == 0.0:
                return self.const(0.0).id
            if ca == -1.0:
                return self.op("neg", args[1])
            if cb == -1.0:
                return self.op("neg", a)
        elif op == "div":
            if cb == 1.0:
                return a
            if ca == 0.0:
                return self.const(0.0).id
            if cb is not None:  # a / c == a * (1/c): cheaper in generated code
                return self.op("mul", a, self.const(1.0 / cb).id)
        elif op == "neg" and self.nodes[a].op == "neg":
            return self.nodes[a].args[0]
        elif op == "powf":
            if value == 1.0:
                return a
            if value == 0.0:
                return self.const(1.0).id
        if op in COMMUTATIVE:
            args = tuple(sorted(args))
        return self._add(Node(op, tuple(args), value))

    def power(self, base: int, exponent: float) -> int:
        """``base ** exponent`` for a constant exponent: integer powers become products."""
        if not math.isfinite(exponent) or abs(exponent) > MAX_INT_POWER:
            raise GraphError(f"exponent {exponent} out of range (|n| <= {MAX_INT_POWER})")
        if exponent == int(exponent):
            n = int(exponent)
            if n == 0:
                return self.const(1.0).id
            result, sq, k = None, base, abs(n)
            while k:  # binary exponentiation keeps the product count at O(log n)
                if k & 1:
                    result = sq if result is None else self.op("mul", result, sq)
                k >>= 1
                if k:
                    sq = self.op("mul", sq, sq)
            return result if n > 0 else self.op("div", self.const(1.0).id, result)
        if exponent == 0.5:
            return self.op("sqrt", base)
        return self.op("powf", base, value=float(exponent))

    # -- inspection ---------------------------------------------------------------
    def reachable(self, outputs: list[int]) -> list[int]:
        """Ids needed for ``outputs``, in topological order (sin pulls in its cos twin)."""
        seen: set[int] = set()
        stack = list(outputs)
        while stack:
            i = stack.pop()
            if i in seen:
                continue
            seen.add(i)
            stack.extend(self.nodes[i].args)
            twin = self.trig_twin(i)
            if twin is not None:
                stack.append(twin)
        return sorted(seen)

    def trig_twin(self, i: int) -> int | None:
        """For sin(a) the id of cos(a) and vice versa (their Taylor series are coupled)."""
        n = self.nodes[i]
        if n.op not in ("sin", "cos"):
            return None
        other = "cos" if n.op == "sin" else "sin"
        return self._add(Node(other, n.args))

    def size(self) -> int:
        return len(self.nodes)


class Expr:
    """A node of a :class:`Graph` with arithmetic operators."""

    __slots__ = ("g", "id")

    def __init__(self, g: Graph, i: int) -> None:
        self.g = g
        self.id = i

    def _lift(self, other) -> int:
        if isinstance(other, Expr):
            if other.g is not self.g:
                raise GraphError("expressions from different graphs")
            return other.id
        return self.g.const(other).id

    def _new(self, op: str, *args: int, value=None) -> Expr:
        return Expr(self.g, self.g.op(op, *args, value=value))

    def __add__(self, o):
        return self._new("add", self.id, self._lift(o))

    def __radd__(self, o):
        return self._new("add", self._lift(o), self.id)

    def __sub__(self, o):
        return self._new("sub", self.id, self._lift(o))

    def __rsub__(self, o):
        return self._new("sub", self._lift(o), self.id)

    def __mul__(self, o):
        return self._new("mul", self.id, self._lift(o))

    def __rmul__(self, o):
        return self._new("mul", self._lift(o), self.id)

    def __truediv__(self, o):
        return self._new("div", self.id, self._lift(o))

    def __rtruediv__(self, o):
        return self._new("div", self._lift(o), self.id)

    def __neg__(self):
        return self._new("neg", self.id)

    def __pos__(self):
        return self

    def __pow__(self, o):
        c = o if not isinstance(o, Expr) else self.g.const_value(o.id)
        if c is not None:
            return Expr(self.g, self.g.power(self.id, float(c)))
        # A variable exponent: a ** b = exp(b log a), defined for a > 0 only.
        return (Expr(self.g, self._lift(o)) * self.log()).exp()

    def __rpow__(self, o):
        base = Expr(self.g, self._lift(o))
        return base ** self

    @property
    def const(self) -> float | None:
        return self.g.const_value(self.id)

    def sqrt(self):
        return self._new("sqrt", self.id)

    def exp(self):
        return self._new("exp", self.id)

    def log(self):
        return self._new("log", self.id)

    def sin(self):
        return self._new("sin", self.id)

    def cos(self):
        return self._new("cos", self.id)

    def tan(self):
        return self._new("tan", self.id)

    def tanh(self):
        return self._new("tanh", self.id)

    def atan2(self, x):
        """``atan2(self, x)``: the angle of the point (x, self)."""
        return self._new("atan2", self.id, self._lift(x))


#: Functions allowed in field expressions: name -> (arity, builder).
FUNCTIONS = {
    "sin": (1, Expr.sin), "cos": (1, Expr.cos), "tan": (1, Expr.tan),
    "exp": (1, Expr.exp), "log": (1, Expr.log), "sqrt": (1, Expr.sqrt),
    "tanh": (1, Expr.tanh), "atan2": (2, Expr.atan2),
}
