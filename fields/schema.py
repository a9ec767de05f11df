"""The spec schema: the node base class, the parameter declaration and the registry.

Each field node type (:mod:`fields.primitives`) is a frozen dataclass registered with
:func:`node_type`; its fields carry their kind and bounds as metadata (:func:`param`), so
the schema is declared once, next to the maths that uses it. The parser
(:mod:`fields.spec`) reads this registry; neither it nor the node types import the other's
module for it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

__all__ = ["SpecError", "SpecNode", "param", "node_type", "REGISTRY"]


class SpecError(ValueError):
    """A spec that is not a valid field; ``path`` locates the bad part."""

    def __init__(self, path: str, problem: str) -> None:
        super().__init__(f"{path}: {problem}" if path else problem)
        self.path = path
        self.problem = problem


REGISTRY: dict[str, type[SpecNode]] = {}


def node_type(name: str):
    """Class decorator registering a spec node type under ``name``."""
    def register(cls):
        cls.TYPE = name
        REGISTRY[name] = cls
        return cls
    return register


def param(kind: str, default: Any = dataclasses.MISSING, *, gt: float | None = None,
          ge: float | None = None, le: float | None = None, doc: str = "") -> Any:
    """A spec parameter. Kinds: ``number``, ``sign`` (+1/-1), ``bool``, ``vec3``,
    ``point`` (x, y[, z]: z defaults to 0), ``expr`` (expression string), ``field``,
    ``fields`` (non-empty list of fields)."""
    meta = {"kind": kind, "gt": gt, "ge": ge, "le": le, "doc": doc}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SpecNode:
    """Base of all node types (see :mod:`fields.primitives`)."""

    TYPE: ClassVar[str] = ""

    def to_spec(self) -> dict:
        out: dict[str, Any] = {"type": self.TYPE}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kind = f.metadata["kind"]
            if kind == "field":
                v = v.to_spec()
            elif kind == "fields":
                v = [t.to_spec() for t in v]
            elif kind in ("vec3", "point"):
                v = list(v)
            out[f.name] = v
        return out

    def children(self) -> list[SpecNode]:
        kids: list[SpecNode] = []
        for f in dataclasses.fields(self):
            kind = f.metadata["kind"]
            if kind == "field":
                kids.append(getattr(self, f.name))
            elif kind == "fields":
                kids.extend(getattr(self, f.name))
        return kids
