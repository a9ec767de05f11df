"""The field node types: their spec parameters and their maths, side by side.

Positions are NED metres, velocities m/s. Every node lowers itself into a
:class:`fields.graph.Graph` as three expressions ``(vx, vy, vz)`` of the position
expressions it is handed (a ``translate`` hands its child ``p - offset``), so
compositions nest without any special casing.

The paper's fields (Zhou & Schwager 2014, PAPER.md): ``limit_cycle`` is eq. (12),
``log_spiral`` eq. (13), ``attractor``/``repeller`` the Gaussian obstacle-avoidance pair.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fields.graph import Expr, Graph
from fields.parse import ExpressionError, parse_expression
from fields.schema import SpecNode, node_type, param

__all__ = ["KeepOut", "Vec"]

Vec = tuple[Expr, Expr, Expr]


@dataclass(frozen=True)
class KeepOut:
    """A region the field itself keeps the vehicle out of (a repeller's core): a ball,
    or with ``planar`` a vertical cylinder, of ``radius`` m around ``center`` (NED)."""

    center: tuple[float, float, float]
    radius: float
    planar: bool

    def contains(self, points):
        import numpy as np

        d = np.asarray(points, dtype=float) - np.asarray(self.center)
        if self.planar:
            d = d[..., :2]
        return np.einsum("...i,...i->...", d, d) < self.radius ** 2


class Primitive(SpecNode):
    def lower(self, g: Graph, p: Vec) -> Vec:
        raise NotImplementedError

    def keep_out(self) -> list[KeepOut]:
        return [k for c in self.children() for k in c.keep_out()]  # type: ignore[attr-defined]


def _zero(g: Graph) -> Expr:
    return g.const(0.0)


@node_type("limit_cycle")
@dataclass(frozen=True)
class LimitCycle(Primitive):
    """Converges to the horizontal circle of ``radius`` around ``center``, flown at
    ``speed`` (m/s). With u = (p - c)/radius in x-y:
    ``V = speed ([u2, -u1] direction - gain sin(|u|^2 - 1) u)``, vz = 0 (eq. 12 for
    radius 1, speed 1, centre 0: at [1, 0] the velocity is [0, -1])."""

    center: tuple = param("point", doc="circle centre, m (z unused)")
    radius: float = param("number", 1.0, gt=0, doc="m")
    speed: float = param("number", 1.0, gt=0, doc="m/s on the circle")
    gain: float = param("number", 0.5, ge=0, doc="radial convergence gain")
    direction: int = param("sign", 1, doc="+1 as eq. (12), -1 reversed")

    def lower(self, g, p):
        u1 = (p[0] - self.center[0]) * (1.0 / self.radius)
        u2 = (p[1] - self.center[1]) * (1.0 / self.radius)
        s = (u1 * u1 + u2 * u2 - 1.0).sin() * self.gain
        return ((u2 * self.direction - s * u1) * self.speed,
                (u1 * -self.direction - s * u2) * self.speed, _zero(g))


@node_type("log_spiral")
@dataclass(frozen=True)
class LogSpiral(Primitive):
    """Logarithmic-spiral field ``V = rate [-b u1 - d u2, d u1 - b u2]`` (u = p - c in
    x-y, d = direction); integral curves r = a e^(-b theta), converging to the centre for
    b > 0. vz = 0."""

    center: tuple = param("point", doc="m (z unused)")
    b: float = param("number", 0.2, doc="spiral rate, 1/rad")
    rate: float = param("number", 1.0, gt=0, doc="1/s")
    direction: int = param("sign", 1)

    def lower(self, g, p):
        u1 = p[0] - self.center[0]
        u2 = p[1] - self.center[1]
        d = float(self.direction)
        return ((u1 * -self.b - u2 * d) * self.rate, (u1 * d - u2 * self.b) * self.rate,
                _zero(g))


def _gaussian_offset(p: Vec, at, sigma: float, planar: bool, amplitude: float):
    """(d, G): offset p - at (z zeroed when planar) and A exp(-|d|^2 / (2 sigma^2))."""
    d = [p[0] - at[0], p[1] - at[1], p[2] - at[2]]
    r2 = d[0] * d[0] + d[1] * d[1] + (0.0 if planar else d[2] * d[2])
    gauss = (r2 * (-0.5 / sigma ** 2)).exp() * amplitude
    return d, r2, gauss


@node_type("attractor")
@dataclass(frozen=True)
class Attractor(Primitive):
    """Destination field ``v_a = G(p)/sigma^2 (at - p)``, G the Gaussian of amplitude A
    and width sigma centred on ``at``. ``planar``: distances in x-y only and vz = 0."""

    at: tuple = param("vec3", doc="destination, m NED")
    amplitude: float = param("number", 1.0, gt=0, doc="A, m^2/s (peak speed A/sigma e^-1/2)")
    sigma: float = param("number", 1.0, gt=0, doc="m")
    planar: bool = param("bool", False)

    def lower(self, g, p):
        d, _, gauss = _gaussian_offset(p, self.at, self.sigma, self.planar, self.amplitude)
        k = gauss * (-1.0 / self.sigma ** 2)
        return d[0] * k, d[1] * k, _zero(g) if self.planar else d[2] * k


@node_type("repeller")
@dataclass(frozen=True)
class Repeller(Primitive):
    """Obstacle field ``v_r = G(p)/|p - at| (p - at)``: speed G pointing away from the
    obstacle. Valid where |p - at| >= min_distance (r_ob): that core is a keep-out
    region, left out of certification. ``planar``: a vertical cylinder, vz = 0."""

    at: tuple = param("vec3", doc="obstacle, m NED")
    amplitude: float = param("number", 1.0, gt=0, doc="A, m/s")
    sigma: float = param("number", 1.0, gt=0, doc="m")
    min_distance: float = param("number", 0.1, gt=0, doc="r_ob, m")
    planar: bool = param("bool", False)

    def lower(self, g, p):
        d, r2, gauss = _gaussian_offset(p, self.at, self.sigma, self.planar, self.amplitude)
        k = gauss / r2.sqrt()
        return d[0] * k, d[1] * k, _zero(g) if self.planar else d[2] * k

    def keep_out(self):
        return [KeepOut(tuple(self.at), self.min_distance, self.planar)]


@node_type("uniform")
@dataclass(frozen=True)
class Uniform(Primitive):
    """Constant velocity (m/s, NED)."""

    velocity: tuple = param("vec3")

    def lower(self, g, p):
        return tuple(g.const(v) for v in self.velocity)  # type: ignore[return-value]


@node_type("altitude_hold")
@dataclass(frozen=True)
class AltitudeHold(Primitive):
    """Vertical convergence to the plane z = ``z`` (NED, so altitude -z):
    vz = -gain (z - z0)."""

    z: float = param("number", doc="target z, m NED (altitude is -z)")
    gain: float = param("number", 1.0, gt=0, doc="1/s")

    def lower(self, g, p):
        return _zero(g), _zero(g), (p[2] - self.z) * -self.gain


@node_type("expression")
@dataclass(frozen=True)
class Expression(Primitive):
    """Components as expression strings over x, y, z (m, NED) -- see :mod:`fields.parse`."""

    vx: str = param("expr", "0")
    vy: str = param("expr", "0")
    vz: str = param("expr", "0")

    def validate(self):
        for key in ("vx", "vy", "vz"):
            g = Graph()
            env = {n: g.var(n) for n in "xyz"}
            try:
                parse_expression(getattr(self, key), g, env)
            except ExpressionError as exc:
                return key, str(exc)
        return None

    def lower(self, g, p):
        env = {"x": p[0], "y": p[1], "z": p[2]}
        return tuple(parse_expression(getattr(self, k), g, env)  # type: ignore[return-value]
                     for k in ("vx", "vy", "vz"))


@node_type("sum")
@dataclass(frozen=True)
class Sum(Primitive):
    """Superposition of fields (e.g. attractor + repeller, limit cycle + altitude hold)."""

    terms: tuple = param("fields")

    def lower(self, g, p):
        parts = [t.lower(g, p) for t in self.terms]
        return tuple(_sum([v[i] for v in parts]) for i in range(3))  # type: ignore[return-value]


def _sum(xs: list[Expr]) -> Expr:
    total = xs[0]
    for x in xs[1:]:
        total = total + x
    return total


@node_type("scale")
@dataclass(frozen=True)
class Scale(Primitive):
    """``factor * field``: a speed scale s multiplies the k-th flow derivative by s^k."""

    factor: float = param("number")
    field: SpecNode = param("field")

    def lower(self, g, p):
        return tuple(v * self.factor for v in self.field.lower(g, p))  # type: ignore


@node_type("translate")
@dataclass(frozen=True)
class Translate(Primitive):
    """The field moved by ``offset`` (m, NED): V'(p) = V(p - offset)."""

    offset: tuple = param("vec3")
    field: SpecNode = param("field")

    def lower(self, g, p):
        return self.field.lower(g, tuple(p[i] - self.offset[i] for i in range(3)))  # type: ignore

    def keep_out(self):
        return [KeepOut(tuple(k.center[i] + self.offset[i] for i in range(3)), k.radius, k.planar)
                for k in self.field.keep_out()]  # type: ignore[attr-defined]


@node_type("rotate")
@dataclass(frozen=True)
class Rotate(Primitive):
    """The field turned by ``yaw`` (rad, about NED z, i.e. clockwise seen from above):
    V'(p) = Rz V(Rz^T p)."""

    yaw: float = param("number")
    field: SpecNode = param("field")

    def lower(self, g, p):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        v = self.field.lower(g, (p[0] * c + p[1] * s, p[1] * c - p[0] * s, p[2]))  # type: ignore
        return v[0] * c - v[1] * s, v[0] * s + v[1] * c, v[2]

    def keep_out(self):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return [KeepOut((k.center[0] * c - k.center[1] * s, k.center[0] * s + k.center[1] * c,
                         k.center[2]), k.radius, k.planar)
                for k in self.field.keep_out()]  # type: ignore[attr-defined]


@node_type("speed_limit")
@dataclass(frozen=True)
class SpeedLimit(Primitive):
    """Smooth speed cap: ``V / (1 + (|V|/m)^4)^(1/4)``. Never above ``max_speed`` m/s,
    within 1.6% of V below m/2, and analytic everywhere (no kink at the cap, so the flow
    derivatives stay finite)."""

    max_speed: float = param("number", gt=0, doc="m/s")
    field: SpecNode = param("field")

    def lower(self, g, p):
        v = self.field.lower(g, p)  # type: ignore[attr-defined]
        q = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) * (1.0 / self.max_speed ** 2)
        k = (q * q + 1.0) ** -0.25
        return v[0] * k, v[1] * k, v[2] * k
