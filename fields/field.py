"""`Field`: a validated spec with its compiled flow evaluators.

``Field.flow(points, order)`` returns the time derivatives of the field's integral curve
through each point, ``[velocity, acceleration, jerk, snap]`` (Theorem 2 of the paper,
computed exactly by Taylor-mode code, :mod:`fields.taylor`). The code for a spec is
generated once and cached by the spec's canonical JSON, so re-loading the same field
(e.g. a ground station re-sending it) costs nothing.
"""
from __future__ import annotations

import functools
import json
from collections.abc import Callable

import numpy as np

from fields.graph import Graph, GraphError
from fields.parse import ExpressionError
from fields.primitives import KeepOut
from fields.spec import SpecError, SpecNode, parse_spec
from fields.taylor import compile_flow

__all__ = ["Field", "from_spec", "MAX_GRAPH_NODES", "MAX_ORDER"]

MAX_GRAPH_NODES = 20_000  # bounds code-generation time for hostile but valid specs
MAX_ORDER = 6
CHUNK = 4096  # points per vectorised block: temporaries stay cache-resident (measured best)


class Field:
    """A velocity field V(p) over NED positions (m) -> m/s."""

    def __init__(self, node: SpecNode) -> None:
        self.node = node
        self._key = json.dumps(node.to_spec(), sort_keys=True)
        self.keep_out: list[KeepOut] = node.keep_out()  # type: ignore[attr-defined]
        _lowered(self._key)  # build the graph now: errors surface at load time

    def to_spec(self) -> dict:
        return self.node.to_spec()

    def __repr__(self) -> str:
        return f"Field({self._key})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Field) and other._key == self._key

    def __hash__(self) -> int:
        return hash(self._key)

    def evaluator(self, order: int = 4, vectorised: bool = False) -> Callable:
        """The raw generated function: ``f(x, y, z) -> flat tuple`` (derivative-major,
        order*3 values). For the per-tick path, where a numpy array is overhead."""
        if not 1 <= order <= MAX_ORDER:
            raise ValueError(f"order must be 1..{MAX_ORDER}, got {order}")
        return _compiled(self._key, order, "numpy" if vectorised else "scalar")

    def flow(self, points, order: int = 4) -> np.ndarray:
        """Flow derivatives at ``points`` ((3,) or (N, 3), NED m).

        Returns shape (order, 3) or (order, N, 3): row k is d^(k+1)p/dt^(k+1) along the
        integral curve (m/s, m/s^2, m/s^3, m/s^4). NaN where the field is undefined
        (e.g. a log of a negative number)."""
        pts = np.asarray(points, dtype=float)
        if pts.shape == (3,):
            f = self.evaluator(order)
            # Python floats, not numpy scalars: faster, and a pole raises (-> all NaN)
            # instead of giving a silent inf.
            x, y, z = pts.tolist()
            return np.array(f(x, y, z)).reshape(order, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (3,) or (N, 3), got {pts.shape}")
        f = self.evaluator(order, vectorised=True)
        n = pts.shape[0]
        out = np.empty((order * 3, n))
        with np.errstate(all="ignore"):
            for lo in range(0, n, CHUNK):
                hi = min(lo + CHUNK, n)
                block = pts[lo:hi].T
                for row, value in zip(out, f(block[0], block[1], block[2])):
                    row[lo:hi] = value
        return out.reshape(order, 3, n).transpose(0, 2, 1)

    def velocity(self, points) -> np.ndarray:
        """V at points: shape (3,) or (N, 3)."""
        return self.flow(points, order=1)[0]


def from_spec(spec: dict) -> Field:
    """Validate ``spec`` and return its :class:`Field` (raises :class:`SpecError`)."""
    return Field(parse_spec(spec))


@functools.lru_cache(maxsize=64)
def _lowered(key: str) -> tuple[Graph, tuple[int, int, int]]:
    node = parse_spec(json.loads(key))
    g = Graph()
    try:
        v = node.lower(g, (g.var("x"), g.var("y"), g.var("z")))  # type: ignore[attr-defined]
    except (GraphError, ExpressionError, ArithmeticError) as exc:  # sigma ** 2 over/underflow
        raise SpecError(node.TYPE, str(exc)) from None
    if g.size() > MAX_GRAPH_NODES:
        raise SpecError(node.TYPE, f"too large once expanded: {g.size()} operations "
                                   f"(max {MAX_GRAPH_NODES})")
    return g, (v[0].id, v[1].id, v[2].id)


@functools.lru_cache(maxsize=256)
def _compiled(key: str, order: int, backend: str) -> Callable:
    g, vel = _lowered(key)
    return compile_flow(g, vel, order, backend=backend)
