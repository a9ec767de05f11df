"""Taylor-mode differentiation compiled to straight-line Python.

Given a :class:`fields.graph.Graph`, this module writes the source of a function that
propagates truncated Taylor series (coefficients ``c_k = f^(k)(t0) / k!``) through every
node with the classical recurrences (Griewank & Walther, *Evaluating Derivatives*, ch.
13): products are Cauchy sums, quotients, roots, powers, exp/log, sin/cos, tan/tanh and
atan2 come from the linear ODEs they satisfy. The cost is O(nodes * degree^2) and the
result is exact up to rounding: no finite differences and no expression swell.

Two uses:

* **flow mode** (``ode=("x", "y", "z")``): the state variables follow ``x' = V(x)``, so
  their coefficient k+1 is ``V_k / (k+1)``. One pass per degree yields the time
  derivatives of the field's integral curve through the point -- exactly the flat-output
  derivatives of Theorem 2 (sigma' = V, sigma'' = J(V) V, ...), with every Jacobian of
  the composed function.
* **jet mode**: the input coefficients are given; the outputs' coefficients are
  returned (used by the endogenous transform).

The same source is compiled against ``math`` (one point, Python floats: no numpy
overhead) or ``numpy`` (arrays of points). Coefficients known to be zero or constant are
folded while the code is written, so constant sub-expressions cost nothing.
"""
from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence

import numpy as np

from fields.graph import Graph

__all__ = ["compile_flow", "compile_jets", "SCALAR", "VECTOR"]

Rep = None | float | str  # exact zero | known constant | name of a local variable

SCALAR = {"SQRT": math.sqrt, "EXP": math.exp, "LOG": math.log, "SIN": math.sin,
          "COS": math.cos, "TAN": math.tan, "TANH": math.tanh, "ATAN2": math.atan2,
          "POW": math.pow, "NAN": math.nan}
VECTOR = {"SQRT": np.sqrt, "EXP": np.exp, "LOG": np.log, "SIN": np.sin, "COS": np.cos,
          "TAN": np.tan, "TANH": np.tanh, "ATAN2": np.arctan2, "POW": np.power,
          "NAN": math.nan}
_CALL = {"sqrt": "SQRT", "exp": "EXP", "log": "LOG", "sin": "SIN", "cos": "COS",
         "tan": "TAN", "tanh": "TANH"}


def _atom(r: Rep) -> str:
    if isinstance(r, float):
        return f"({r!r})" if r < 0 else repr(r)
    return r  # type: ignore[return-value]


class _Writer:
    """Accumulates source lines and folds constants in the terms it is given."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.n = 0
        # name -> (k, atom) for locals that are a constant times another local: later
        # products fold k in (the chains k1*(k2*(k3*a)) of the recurrences collapse).
        self.scaled: dict[str, tuple[float, str]] = {}
        self._scaled_exprs: dict[str, tuple[float, str]] = {}

    def bind(self, expr: Rep, hint: str) -> Rep:
        """A local holding ``expr`` (or the constant itself: no line for those)."""
        if expr is None or isinstance(expr, float):
            return expr
        if expr.isidentifier():
            return expr
        self.n += 1
        name = f"{hint}_{self.n}"
        self.lines.append(f"{name} = {expr}")
        if expr in self._scaled_exprs:
            self.scaled[name] = self._scaled_exprs[expr]
        return name

    def prod(self, w: float, *factors: Rep) -> Rep:
        """``w * prod(factors)`` as an expression string, folding zeros and constants."""
        atoms = []
        for f in factors:
            if f is None:
                return None
            if isinstance(f, float):
                w *= f
            else:
                k, f = self.scaled.get(f, (1.0, f))
                w *= k
                atoms.append(f)
        if w == 0.0:
            return None
        if not atoms:
            return w
        if w == 1.0:
            return "*".join(atoms)
        if w == -1.0:
            expr = "-" + "*".join(atoms)
        else:
            expr = "*".join([_atom(w)] + atoms)
        if len(atoms) == 1:
            self._scaled_exprs[expr] = (w, atoms[0])
        return expr

    @staticmethod
    def total(terms: Sequence[Rep]) -> Rep:
        """Sum of terms (each None, float or a product string)."""
        const = 0.0
        parts: list[str] = []
        for t in terms:
            if t is None:
                continue
            if isinstance(t, float):
                const += t
                continue
            if parts and not t.startswith("-"):
                parts.append("+" + t)
            else:
                parts.append(t)
        if not parts:
            return const
        if const != 0.0:
            parts.append(("+" if const > 0 else "") + repr(const))
        s = "".join(parts)
        return f"({s})" if len(parts) > 1 else s


class _Compiler:
    def __init__(self, graph: Graph, outputs: Sequence[int]) -> None:
        self.g = graph
        self.order = graph.reachable(list(outputs))
        self.c: dict[int, list[Rep]] = {i: [] for i in self.order}
        self.aux: dict[tuple[int, str], list[Rep] | Rep] = {}
        self.w = _Writer()

    # Each step appends coefficient k of node i (all arguments already hold k).
    def step(self, i: int, k: int) -> None:
        node = self.g.nodes[i]
        op, w, C = node.op, self.w, self.c[i]
        A = self.c[node.args[0]] if node.args else None
        B = self.c[node.args[1]] if len(node.args) > 1 else None
        h = f"c{i}"
        if op == "const":
            C.append(node.value if k == 0 else None)
            return
        if op == "var":
            raise AssertionError("variables are set by the caller")
        if op == "add":
            C.append(w.bind(w.total([A[k], B[k]]), h))
        elif op == "sub":
            C.append(w.bind(w.total([A[k], w.prod(-1.0, B[k])]), h))
        elif op == "neg":
            C.append(w.bind(w.prod(-1.0, A[k]), h))
        elif op == "mul":
            if A is B:  # a square: the Cauchy sum is symmetric, take each pair once
                terms = [w.prod(2.0, A[j], A[k - j]) for j in range((k + 1) // 2)]
                if k % 2 == 0:
                    terms.append(w.prod(1.0, A[k // 2], A[k // 2]))
            else:
                terms = [w.prod(1.0, A[j], B[k - j]) for j in range(k + 1)]
            C.append(w.bind(w.total(terms), h))
        elif op == "div":
            if k == 0:
                inv = w.bind(self._call1("1.0/", B[0]), h + "i")
                self.aux[(i, "inv")] = inv
            inv = self.aux[(i, "inv")]
            rest = [w.prod(-1.0, C[j], B[k - j]) for j in range(k)]
            C.append(w.bind(w.prod(1.0, w.bind(w.total([A[k]] + rest), h + "n"), inv), h))
        elif op == "sqrt":
            if k == 0:
                C.append(w.bind(self._fn("SQRT", A[0]), h))
                self.aux[(i, "inv")] = w.bind(self._call1("0.5/", C[0]), h + "i")
            else:
                rest = [w.prod(-1.0, C[j], C[k - j]) for j in range(1, k)]
                num = w.bind(w.total([A[k]] + rest), h + "n")
                C.append(w.bind(w.prod(1.0, num, self.aux[(i, "inv")]), h))
        elif op == "powf":
            p = float(node.value)  # type: ignore[arg-type]
            if k == 0:
                C.append(w.bind(f"POW({_atom(A[0])},{p!r})" if not isinstance(A[0], float)
                                else math.pow(A[0], p), h))
                self.aux[(i, "inv")] = w.bind(self._call1("1.0/", A[0]), h + "i")
            else:
                terms = [w.prod((p * j - (k - j)) / k, A[j], C[k - j]) for j in range(1, k + 1)]
                num = w.bind(w.total(terms), h + "n")
                C.append(w.bind(w.prod(1.0, num, self.aux[(i, "inv")]), h))
        elif op == "exp":
            if k == 0:
                C.append(w.bind(self._fn("EXP", A[0]), h))
            else:
                C.append(w.bind(w.total([w.prod(j / k, A[j], C[k - j])
                                         for j in range(1, k + 1)]), h))
        elif op == "log":
            if k == 0:
                C.append(w.bind(self._fn("LOG", A[0]), h))
                self.aux[(i, "inv")] = w.bind(self._call1("1.0/", A[0]), h + "i")
            else:
                rest = [w.prod(-j / k, C[j], A[k - j]) for j in range(1, k)]
                num = w.bind(w.total([A[k]] + rest), h + "n")
                C.append(w.bind(w.prod(1.0, num, self.aux[(i, "inv")]), h))
        elif op in ("sin", "cos"):
            if k == 0:
                C.append(w.bind(self._fn(_CALL[op], A[0]), h))
            else:
                twin = self.c[self.g.trig_twin(i)]  # type: ignore[index]
                sign = 1.0 if op == "sin" else -1.0
                C.append(w.bind(w.total([w.prod(sign * j / k, A[j], twin[k - j])
                                         for j in range(1, k + 1)]), h))
        elif op in ("tan", "tanh"):
            # t' = (1 +/- t^2) a'; the aux series W = 1 +/- t^2 is built alongside.
            sign = 1.0 if op == "tan" else -1.0
            W = self.aux.setdefault((i, "w"), [])
            if k == 0:
                C.append(w.bind(self._fn(_CALL[op], A[0]), h))
            else:
                C.append(w.bind(w.total([w.prod(j / k, A[j], W[k - j])
                                         for j in range(1, k + 1)]), h))
            sq = w.total([w.prod(sign, C[j], C[k - j]) for j in range(k + 1)])
            W.append(w.bind(w.total([1.0 if k == 0 else None, sq]), h + "w"))
        elif op == "atan2":
            self._atan2(i, k, A, B, C)
        else:
            raise AssertionError(f"unknown op {op}")

    def _atan2(self, i: int, k: int, Y: list[Rep], X: list[Rep], C: list[Rep]) -> None:
        # theta' = (x y' - y x') / d with d = x^2 + y^2: theta_k = q_{k-1} / k where
        # q = u / d is built one coefficient per pass.
        w, h = self.w, f"c{i}"
        D = self.aux.setdefault((i, "d"), [])
        Q = self.aux.setdefault((i, "q"), [])
        if k == 0:
            C.append(w.bind(f"ATAN2({_atom(Y[0])},{_atom(X[0])})"
                            if not (isinstance(Y[0], float) and isinstance(X[0], float))
                            else math.atan2(Y[0], X[0]), h))
            D.append(w.bind(w.total([w.prod(1.0, X[0], X[0]), w.prod(1.0, Y[0], Y[0])]), h + "d"))
            self.aux[(i, "inv")] = w.bind(self._call1("1.0/", D[0]), h + "i")
            return
        m = k - 1
        if m >= 1:
            D.append(w.bind(w.total([w.prod(1.0, X[j], X[m - j]) for j in range(m + 1)]
                                    + [w.prod(1.0, Y[j], Y[m - j]) for j in range(m + 1)]),
                            h + "d"))
        u = [w.prod(float(m - j + 1), X[j], Y[m - j + 1]) for j in range(m + 1)]
        u += [w.prod(-float(m - j + 1), Y[j], X[m - j + 1]) for j in range(m + 1)]
        u += [w.prod(-1.0, Q[j], D[m - j]) for j in range(m)]
        Q.append(w.bind(w.prod(1.0, w.bind(w.total(u), h + "n"), self.aux[(i, "inv")]), h + "q"))
        C.append(w.bind(w.prod(1.0 / k, Q[m]), h))

    def _fn(self, name: str, a: Rep) -> Rep:
        if a is None:
            a = 0.0
        if isinstance(a, float):
            return float(SCALAR[name](a))
        return f"{name}({a})"

    def _call1(self, prefix: str, a: Rep) -> Rep:
        """``prefix + a`` for a reciprocal such as ``1.0/b0`` (constants folded)."""
        num = float(prefix[:-1])
        if a is None:
            return f"{num!r}/0.0"  # raises (scalar) or gives inf (numpy): a true pole
        if isinstance(a, float):
            return num / a if a != 0.0 else f"{num!r}/0.0"
        return f"{num!r}/{a}"

    def run_pass(self, k: int) -> None:
        for i in self.order:
            if self.g.nodes[i].op != "var":
                self.step(i, k)


_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _live(lines: list[str], rets: list[Rep]) -> list[str]:
    """Drop assignments nothing reads (e.g. a sin/cos twin's last coefficient)."""
    used = {r for r in rets if isinstance(r, str)}
    keep = []
    for ln in reversed(lines):
        target, expr = ln.split(" = ", 1)
        if target in used:
            keep.append(ln)
            used.update(_NAME.findall(expr))
    return keep[::-1]


def _inline(lines: list[str], rets: list[Rep]) -> list[str]:
    """Substitute locals read exactly once into their reader: fewer stores and loads
    in the interpreter, the same arithmetic."""
    uses: dict[str, int] = {}
    for ln in lines:
        for nm in _NAME.findall(ln.split(" = ", 1)[1]):
            uses[nm] = uses.get(nm, 0) + 1
    keep_names = {r for r in rets if isinstance(r, str)}
    exprs: dict[str, str] = {}
    out = []
    for ln in lines:
        target, expr = ln.split(" = ", 1)
        expr = _NAME.sub(lambda m: f"({exprs[m.group(0)]})" if m.group(0) in exprs
                         else m.group(0), expr)
        if uses.get(target, 0) == 1 and target not in keep_names:
            exprs[target] = expr
        else:
            out.append(f"{target} = {expr}")
    return out


def _build(src_lines: list[str], args: list[str], rets: list[Rep], backend: str,
           name: str) -> Callable:
    ns = dict(SCALAR if backend == "scalar" else VECTOR, inf=math.inf, nan=math.nan)  # repr(inf)
    src_lines = _inline(_live(src_lines, rets), rets)
    ret = ", ".join(_atom(r) if r is not None else "0.0" for r in rets)
    body = "\n".join("        " + ln for ln in src_lines)
    if backend == "scalar":
        # Domain errors (log of a negative, a pole) make the whole result NaN, as numpy
        # would; the caller decides what a NaN means.
        src = (f"def {name}({', '.join(args)}):\n    try:\n{body}\n"
               f"        return ({ret},)\n"
               f"    except (ArithmeticError, ValueError):\n"
               f"        return ({', '.join(['NAN'] * len(rets))},)\n")
    else:
        src = f"def {name}({', '.join(args)}):\n    if True:\n{body}\n        return ({ret},)\n"
    code = compile(src, f"<flatfield {name}>", "exec")
    exec(code, ns)  # source generated above from a validated graph, never from user text
    fn = ns[name]
    fn.__source__ = src  # type: ignore[attr-defined]
    return fn


def compile_flow(graph: Graph, velocity: Sequence[int], order: int,
                 state: Sequence[str] = ("x", "y", "z"),
                 backend: str = "scalar") -> Callable:
    """Function ``f(x, y, z) -> tuple`` of the first ``order`` time derivatives of the
    integral curve of ``x' = V(x)`` through the point, flattened derivative-major:
    ``(v_x, v_y, v_z, a_x, ..., snap_z)``. ``velocity`` are the node ids of V."""
    comp = _Compiler(graph, list(velocity))
    var_ids = {graph.nodes[i].value: i for i in comp.order if graph.nodes[i].op == "var"}
    unknown = set(var_ids) - set(state)
    if unknown:
        raise ValueError(f"field uses unknown variables {sorted(unknown)}")
    args = [f"{s}_0" for s in state]
    for s in state:
        if s in var_ids:
            comp.c[var_ids[s]].append(f"{s}_0")
    rets: list[list[Rep]] = [[None] * len(state) for _ in range(order)]
    for k in range(order):
        comp.run_pass(k)
        for d, (s, vid) in enumerate(zip(state, velocity)):
            vk = comp.c[vid][k]
            # d^(k+1) x / dt^(k+1) = (k+1)! x_(k+1) = k! V_k
            rets[k][d] = comp.w.bind(comp.w.prod(float(math.factorial(k)), vk), f"o{k}{d}")
            if s in var_ids and k + 1 < order:
                comp.c[var_ids[s]].append(comp.w.bind(comp.w.prod(1.0 / (k + 1), vk), f"{s}"))
    return _build(comp.w.lines, args, [r for row in rets for r in row], backend, "flow")


def compile_jets(graph: Graph, inputs: Sequence[str], outputs: Sequence[int], degree: int,
                 backend: str = "scalar") -> Callable:
    """Function of the inputs' Taylor coefficients (``name_0 .. name_degree`` for each
    input in order) returning every output's coefficients 0..degree (output-major)."""
    comp = _Compiler(graph, list(outputs))
    var_ids = {graph.nodes[i].value: i for i in comp.order if graph.nodes[i].op == "var"}
    args = [f"{s}_{k}" for s in inputs for k in range(degree + 1)]
    for k in range(degree + 1):
        for s in inputs:
            if s in var_ids:
                comp.c[var_ids[s]].append(f"{s}_{k}")
        comp.run_pass(k)
    rets = [comp.c[o][k] for o in outputs for k in range(degree + 1)]
    return _build(comp.w.lines, args, rets, backend, "jets")
