"""Field specs: JSON-ready dicts <-> validated, typed nodes.

Every node is ``{"type": NAME, ...params}``. Each type is a frozen dataclass registered
with :func:`node_type`; its fields carry their kind and bounds as metadata, so the schema
is declared once, next to the maths that uses it (:mod:`fields.primitives`).
Validation errors name the path and the problem, e.g.
``sum.terms[1].repeller.sigma: must be > 0, got -1``; nothing partially valid is ever
returned.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import fields.primitives  # noqa: F401  (registers the node types)
from fields.schema import REGISTRY, SpecError, SpecNode, node_type, param

__all__ = ["SpecError", "SpecNode", "param", "node_type", "parse_spec", "REGISTRY",
           "MAX_DEPTH", "MAX_NODES", "MAX_TERMS"]

MAX_DEPTH = 16  # nesting of combinators
MAX_NODES = 256  # nodes in one spec
MAX_TERMS = 64  # terms of one sum


def _number(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(path, f"must be a number, got {_show(v)}")
    try:
        f = float(v)
    except OverflowError:
        raise SpecError(path, "number too large") from None
    if not math.isfinite(f):
        raise SpecError(path, f"must be finite, got {v!r}")
    return f


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _vector(v: Any, path: str, sizes: tuple[int, ...]) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)):
        raise SpecError(path, f"must be a list of {' or '.join(map(str, sizes))} numbers, "
                              f"got {_show(v)}")
    if len(v) not in sizes:
        raise SpecError(path, f"must have {' or '.join(map(str, sizes))} elements, "
                              f"got {len(v)}")
    out = tuple(_number(c, f"{path}[{i}]") for i, c in enumerate(v))
    return out + (0.0,) * (3 - len(out))


class _Budget:
    def __init__(self) -> None:
        self.nodes = 0


def _parse(spec: Any, path: str, depth: int, budget: _Budget) -> SpecNode:
    if depth > MAX_DEPTH:
        raise SpecError(path, f"nested too deeply (max depth {MAX_DEPTH})")
    budget.nodes += 1
    if budget.nodes > MAX_NODES:
        raise SpecError(path, f"spec too large (max {MAX_NODES} nodes)")
    if not isinstance(spec, dict):
        raise SpecError(path, f"must be an object with a 'type', got {_show(spec)}")
    kind = spec.get("type")
    if not isinstance(kind, str):
        raise SpecError(path, f"missing 'type' (one of {', '.join(sorted(REGISTRY))})")
    cls = REGISTRY.get(kind)
    if cls is None:
        raise SpecError(path, f"unknown type {kind!r} (one of {', '.join(sorted(REGISTRY))})")
    here = f"{path}.{kind}" if path else kind
    fields = {f.name: f for f in dataclasses.fields(cls)}
    extra = sorted(set(spec) - set(fields) - {"type"}, key=str)
    if extra:
        raise SpecError(f"{here}.{extra[0]}", f"unknown key (allowed: {', '.join(fields)})")
    values = {}
    for name, f in fields.items():
        p = f"{here}.{name}"
        if name not in spec:
            if f.default is dataclasses.MISSING:
                raise SpecError(p, "required")
            values[name] = f.default
            continue
        values[name] = _value(spec[name], f.metadata, p, depth, budget)
    node = cls(**values)
    check = getattr(node, "validate", None)
    if check is not None:
        problem = check()
        if problem:
            raise SpecError(here + (f".{problem[0]}" if problem[0] else ""), problem[1])
    return node


def _value(v: Any, meta: dict, path: str, depth: int, budget: _Budget) -> Any:
    kind = meta["kind"]
    if kind == "number":
        x = _number(v, path)
        for bound, ok, text in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                                ("le", lambda a, b: a <= b, "<=")):
            b = meta[bound]
            if b is not None and not ok(x, b):
                raise SpecError(path, f"must be {text} {b:g}, got {v!r}")
        return x
    if kind == "sign":
        if isinstance(v, bool) or v not in (1, -1):
            raise SpecError(path, f"must be +1 or -1, got {_show(v)}")
        return int(v)
    if kind == "bool":
        if not isinstance(v, bool):
            raise SpecError(path, f"must be true or false, got {_show(v)}")
        return v
    if kind == "vec3":
        return _vector(v, path, (3,))
    if kind == "point":
        return _vector(v, path, (2, 3))
    if kind == "expr":
        if not isinstance(v, str):
            raise SpecError(path, f"must be an expression string, got {_show(v)}")
        return v
    if kind == "field":
        return _parse(v, path, depth + 1, budget)
    if kind == "fields":
        if not isinstance(v, list) or not v:
            raise SpecError(path, "must be a non-empty list of fields")
        if len(v) > MAX_TERMS:
            raise SpecError(path, f"too many terms: {len(v)} (max {MAX_TERMS})")
        return tuple(_parse(t, f"{path}[{i}]", depth + 1, budget) for i, t in enumerate(v))
    raise AssertionError(kind)


def parse_spec(spec: Any) -> SpecNode:
    """Validate a JSON-ready spec and return its typed tree (raises :class:`SpecError`)."""
    try:
        return _parse(spec, "", 0, _Budget())
    except RecursionError:
        raise SpecError("", "spec nested too deeply") from None
