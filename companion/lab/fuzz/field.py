"""The ``field`` target: the strategies for expression strings (the grammar, mutated and
mixed with hostile fragments) and for specs of every registered node type (parameters
from the registry's schema, deep and wide compositions), and :func:`field`, which builds,
evaluates and round-trips them and checks that no expression ran code. The spec
strategy (``_specs``) is also what the ``zenoh`` target sends as field updates."""
from __future__ import annotations

import builtins
import dataclasses
import functools
import os
from typing import Any

import numpy as np
from hypothesis import strategies as st

from companion.lab.fuzz.mutate import (COORD, HOSTILE, NUMBER, PWNED, SENTINEL, TEXT_PIECES,
                                       Defect, _message, mutated)
from fields import SpecError, from_spec
from fields.graph import Graph
from fields.paper import EXAMPLES
from fields.parse import ExpressionError, parse_expression
from fields.spec import REGISTRY


# ---- field -----------------------------------------------------------------------------
_FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh")
_ATOMS = (st.sampled_from(("x", "y", "z", "pi", "e", "0", "1", "2", "0.5", "9", "1e308", "1e-9"))
          | st.floats(-100, 100).map(repr) | st.integers(0, 99).map(str))


def _compose(children):
    binary = st.tuples(children, st.sampled_from(("+", "-", "*", "/", "**", "^")), children)
    return st.one_of(
        binary.map(lambda t: f"({t[0]} {t[1]} {t[2]})"), binary.map("".join),
        children.map(lambda a: f"-{a}"),
        st.tuples(st.sampled_from(_FUNCTIONS), children).map(lambda t: f"{t[0]}({t[1]})"),
        st.tuples(children, children).map(lambda t: f"atan2({t[0]}, {t[1]})"))


EXPRESSIONS = st.recursive(_ATOMS, _compose, max_leaves=12)


def _expressions() -> st.SearchStrategy:
    return mutated(EXPRESSIONS, TEXT_PIECES | EXPRESSIONS) | st.sampled_from(HOSTILE)


def _number_param(meta) -> st.SearchStrategy:
    lo = meta["gt"] if meta["gt"] is not None else meta["ge"]
    hi = meta["le"]
    if lo is None:
        return st.floats(-3, 3) | st.integers(-3, 3)
    valid = st.floats(lo, hi if hi is not None else lo + 5).filter(
        lambda v: meta["gt"] is None or v > meta["gt"])
    return st.one_of(valid, valid, valid, NUMBER)  # within bounds mostly


def _node(name: str, children: st.SearchStrategy) -> st.SearchStrategy:
    values = {"number": None, "sign": st.sampled_from((1, -1)), "bool": st.booleans(),
              "vec3": st.lists(COORD, min_size=3, max_size=3),
              "point": st.lists(COORD, min_size=2, max_size=3), "expr": EXPRESSIONS,
              "field": children, "fields": st.lists(children, min_size=1, max_size=3)}
    required, optional = {"type": st.just(name)}, {}
    for f in dataclasses.fields(REGISTRY[name]):
        s = values[f.metadata["kind"]]
        s = _number_param(f.metadata) if s is None else s
        (required if f.default is dataclasses.MISSING else optional)[f.name] = s
    return st.fixed_dictionaries(required, optional=optional)


@functools.cache
def _specs() -> st.SearchStrategy:
    """Valid specs of every registered node type (leaves, and combinators over them),
    the bundled examples, deep chains and wide sums."""
    combinator = {n for n, c in REGISTRY.items()
                  if any(f.metadata["kind"] in ("field", "fields") for f in dataclasses.fields(c))}
    leaves = st.one_of([_node(n, st.nothing()) for n in sorted(set(REGISTRY) - combinator)])
    tree = st.recursive(leaves, lambda ch: st.one_of([_node(n, ch) for n in sorted(combinator)]),
                        max_leaves=5)

    def chain(n):  # combinators nested n deep (MAX_DEPTH is 16)
        spec = {"type": "uniform", "velocity": [1, 0, 0]}
        for i in range(n):
            spec = [{"type": "scale", "factor": 1.01, "field": spec},
                    {"type": "speed_limit", "max_speed": 3, "field": spec},
                    {"type": "rotate", "yaw": 0.1, "field": spec}][i % 3]
        return spec

    wide = st.tuples(leaves, st.sampled_from((8, 64, 65, 300))).map(
        lambda t: {"type": "sum", "terms": [t[0]] * t[1]})
    return st.one_of(tree, tree, st.sampled_from([f() for f in EXAMPLES.values()]),
                     st.integers(0, 40).map(chain), wide)


POINTS = ((0.9, 1.5, -0.5), (0.0, 0.0, 0.0))  # NED m: the arena's centre, and the origin


def _no_trace() -> None:
    if os.path.exists(SENTINEL) or hasattr(builtins, PWNED):
        raise Defect("an expression executed code (sentinel created)")


def field(value: Any) -> str:
    try:
        if isinstance(value, str):
            g = Graph()
            parse_expression(value, g, {n: g.var(n) for n in "xyz"})
            value = {"type": "expression", "vx": value}
        f = from_spec(value)
    except ExpressionError as exc:
        return f"rejected: {_message(str(exc), 'ExpressionError')}"
    except SpecError as exc:
        if exc.path and not str(exc).startswith(exc.path):
            raise Defect(f"SpecError path {exc.path!r} missing from {str(exc)!r}") from None
        return f"rejected: {_message(str(exc), 'SpecError')}"
    finally:
        _no_trace()
    if from_spec(f.to_spec()) != f:
        raise Defect("to_spec does not round-trip")
    finite = True
    for p in POINTS:
        d = f.flow(p, order=4)
        if d.shape != (4, 3):
            raise Defect(f"flow shape {d.shape}")
        finite &= bool(np.all(np.isfinite(d)))
    _no_trace()
    return "accepted" if finite else "accepted: non-finite flow derivatives (reported as NaN)"
