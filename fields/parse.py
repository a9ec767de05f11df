"""Safe parsing of field expression strings (``"y - 0.5*sin(x^2 + y^2 - 1)*x"``).

The text is parsed by Python's :mod:`ast` and walked against a whitelist: numbers, the
variables ``x, y, z`` (NED metres), the constants ``pi`` and ``e``, ``+ - * / ** ^`` and
the functions of :data:`fields.graph.FUNCTIONS`. Nothing is ever evaluated by Python
(no eval/exec/sympify): the walk builds graph nodes directly. Length, node count and
nesting depth are bounded before and during the walk, so hostile text fails fast with a
message that names what was refused.
"""
from __future__ import annotations

import ast
import math

from fields.graph import FUNCTIONS, Expr, Graph, GraphError

__all__ = ["parse_expression", "ExpressionError", "MAX_LENGTH", "MAX_NODES", "MAX_DEPTH"]

MAX_LENGTH = 1000  # characters
MAX_NODES = 400  # syntax-tree nodes
MAX_DEPTH = 40  # nesting of parentheses / calls / operators

CONSTANTS = {"pi": math.pi, "e": math.e}
VARIABLES = ("x", "y", "z")
_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}


class ExpressionError(ValueError):
    """A refused expression; the message says what and where (column)."""


def _where(node: ast.AST) -> str:
    col = getattr(node, "col_offset", None)
    return f" at column {col + 1}" if col is not None else ""


def parse_expression(text: str, g: Graph, env: dict[str, Expr]) -> Expr:
    """Build ``text`` into graph ``g``; ``env`` maps variable names to expressions."""
    if not isinstance(text, str):
        raise ExpressionError(f"must be a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"too long: {len(text)} characters (max {MAX_LENGTH})")
    if not text.strip():
        raise ExpressionError("empty expression")
    depth = peak = 0
    for ch in text:  # ast.parse itself recurses: bound the nesting before calling it
        depth += ch == "("
        depth -= ch == ")"
        peak = max(peak, depth)
    if peak > MAX_DEPTH:
        raise ExpressionError(f"nested too deeply: {peak} levels (max {MAX_DEPTH})")
    # '^' means power here; Python would read it as xor with a lower precedence.
    src = text.replace("^", "**")
    try:
        tree = ast.parse(src.strip(), mode="eval")
    except SyntaxError as exc:
        where = f" at column {exc.offset}" if exc.offset is not None else ""
        raise ExpressionError(f"syntax error{where}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError) as exc:
        raise ExpressionError(f"cannot be parsed: {type(exc).__name__}") from None
    count = sum(1 for _ in ast.walk(tree))
    if count > MAX_NODES:
        raise ExpressionError(f"too large: {count} syntax nodes (max {MAX_NODES})")
    try:
        return _Walker(g, env).walk(tree.body, 0)
    except (GraphError, ArithmeticError) as exc:  # x / 0: a / c is folded to a * (1 / c)
        raise ExpressionError(str(exc)) from None


class _Walker:
    def __init__(self, g: Graph, env: dict[str, Expr]) -> None:
        self.g = g
        self.env = env

    def walk(self, node: ast.AST, depth: int) -> Expr:
        if depth > MAX_DEPTH:
            raise ExpressionError(f"nested too deeply (max {MAX_DEPTH}){_where(node)}")
        d = depth + 1
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ExpressionError(f"constant {v!r} is not a real number{_where(node)}")
            try:
                f = float(v)
            except OverflowError:
                raise ExpressionError(f"number too large{_where(node)}") from None
            if not math.isfinite(f):
                raise ExpressionError(f"number {v!r} is not finite{_where(node)}")
            return self.g.const(f)
        if isinstance(node, ast.Name):
            if node.id in self.env:
                return self.env[node.id]
            if node.id in CONSTANTS:
                return self.g.const(CONSTANTS[node.id])
            allowed = ", ".join(list(VARIABLES) + list(CONSTANTS))
            raise ExpressionError(f"unknown name {node.id!r}{_where(node)} (allowed: {allowed})")
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            operand = self.walk(node.operand, d)
            return -operand if isinstance(node.op, ast.USub) else operand
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            a = self.walk(node.left, d)
            b = self.walk(node.right, d)
            op = type(node.op)
            if op is ast.Add:
                return a + b
            if op is ast.Sub:
                return a - b
            if op is ast.Mult:
                return a * b
            if op is ast.Div:
                return a / b
            return a ** b
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                raise ExpressionError(f"calling {type(node.func).__name__} is not allowed"
                                      f"{_where(node)} (only {', '.join(FUNCTIONS)})")
            if node.func.id not in FUNCTIONS:
                raise ExpressionError(f"function {node.func.id!r} not allowed{_where(node)} "
                                      f"(allowed: {', '.join(FUNCTIONS)})")
            arity, build = FUNCTIONS[node.func.id]
            if node.keywords or len(node.args) != arity or any(
                    isinstance(a, ast.Starred) for a in node.args):
                raise ExpressionError(f"{node.func.id} takes {arity} positional "
                                      f"argument(s){_where(node)}")
            args = [self.walk(a, d) for a in node.args]
            return build(*args)
        raise ExpressionError(f"{type(node).__name__} is not allowed{_where(node)}")
