"""The endogenous transform: flat outputs and their derivatives -> state and inputs.

Theorem 1 of the paper, in NED with thrust along -b3 (``m a = m g e3 - f R e3``):

* ``b3 = (g e3 - a) / |g e3 - a|`` and ``f = m |g e3 - a|``;
* Z-Y-X yaw convention: ``b1 = (y_c x b3) / |y_c x b3|`` with ``y_c = [-sin psi,
  cos psi, 0]``, ``b2 = b3 x b1``, R = [b1 b2 b3] (this is exactly
  R = Rz(psi) Ry(theta) Rx(phi) with the paper's theta = atan2(beta_a, beta_b),
  phi = atan2(beta_c, sqrt(beta_a^2 + beta_b^2)));
* ``omega = vee(R^T R')``, ``omega' = vee(R'^T R' + R^T R'')`` (both skew by the paper's
  lemma), ``tau = J omega' + omega x J omega``.

R(t) is propagated as a Taylor series of degree 2 through these formulas by generated
code (:mod:`fields.taylor`) from the series of the acceleration (a, jerk, snap) and of
psi; so body rates need the 3rd flow derivative and torque the 4th, as in the paper.
Singular only where b3 is parallel to y_c (90 deg of roll) and in free fall (a = g e3).
``euler`` is the canonical Z-Y-X triple with theta in [-pi/2, pi/2]: in inverted flight
(downward acceleration beyond g) the paper's theta = atan2(beta_a, beta_b) exceeds
pi/2 and names the same rotation as (phi - pi, pi - theta, psi - pi).

Yaw: :class:`YawMode` ``fixed`` (the paper: psi constant) or ``velocity`` (psi follows
the horizontal velocity, psi' and psi'' from the same flow derivatives).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from fields.graph import Graph
from fields.rotation import euler_to_quat_parts
from fields.taylor import compile_jets

__all__ = ["endogenous", "endogenous_point", "endogenous_attitude", "FlatState", "YawMode",
           "velocity_yaw", "velocity_yaw_point", "G0"]

G0 = 9.80665  # standard gravity, m/s^2


@dataclass(frozen=True)
class FlatState:
    """Reference state and inputs at one point (arrays gain a leading N axis for many).

    euler (phi, theta, psi) rad, Z-Y-X; quaternion [w, x, y, z] body(FRD)-to-NED;
    rotation 3x3 body-to-NED; body_rates [p, q, r] rad/s (FRD); body_accel the body
    angular acceleration rad/s^2; thrust N (along -b3); torque N m (FRD)."""

    euler: np.ndarray
    quaternion: np.ndarray
    rotation: np.ndarray
    body_rates: np.ndarray
    body_accel: np.ndarray
    thrust: np.ndarray | float
    torque: np.ndarray


@dataclass(frozen=True)
class YawMode:
    """How psi is chosen along a field.

    ``fixed``: psi = ``psi`` (rad), psi' = psi'' = 0 (the paper).
    ``velocity``: psi = atan2(vy, vx), nose along the horizontal velocity. Undefined at
    zero horizontal speed: below ``min_speed`` (m/s) psi is held at ``psi`` with zero
    rates (the service passes its current heading, so the nose freezes where it was).
    Near ``min_speed`` the yaw rate is ~ |a| / v_h: certification reports it."""

    kind: str = "fixed"
    psi: float = 0.0
    min_speed: float = 0.2

    def __post_init__(self) -> None:
        if self.kind not in ("fixed", "velocity"):
            raise ValueError(f"yaw mode must be 'fixed' or 'velocity', got {self.kind!r}")
        if not (math.isfinite(self.psi) and self.min_speed > 0):
            raise ValueError("yaw psi must be finite and min_speed > 0")

    def reference(self, derivs) -> tuple:
        if self.kind == "fixed":
            return (self.psi, 0.0, 0.0)
        return velocity_yaw(derivs, self.psi, self.min_speed)


def velocity_yaw(derivs, fallback: float = 0.0, min_speed: float = 0.2) -> tuple:
    """(psi, psi', psi'') with the nose along the horizontal velocity.

    psi' = (vx ay - vy ax)/h, psi'' = ((vx jy - vy jx) h - (vx ay - vy ax) h')/h^2 with
    h = vx^2 + vy^2; where sqrt(h) < min_speed, (fallback, 0, 0)."""
    d = np.asarray(derivs, dtype=float)
    v, a, j = d[0], d[1], d[2]
    vx, vy, ax, ay, jx, jy = v[..., 0], v[..., 1], a[..., 0], a[..., 1], j[..., 0], j[..., 1]
    h = vx * vx + vy * vy
    ok = h >= min_speed * min_speed
    hs = np.where(ok, h, 1.0)
    cross = vx * ay - vy * ax
    psi_d = cross / hs
    psi_dd = ((vx * jy - vy * jx) * hs - cross * 2.0 * (vx * ax + vy * ay)) / (hs * hs)
    psi = np.where(ok, np.arctan2(vy, vx), fallback)
    return (psi, np.where(ok, psi_d, 0.0), np.where(ok, psi_dd, 0.0))


def velocity_yaw_point(flow, fallback: float = 0.0, min_speed: float = 0.2) -> tuple:
    """:func:`velocity_yaw` at one point, on plain floats (the per-tick form): flow the
    flat tuple of :meth:`fields.Field.evaluator` (v, a, jerk, ...); the same formulas,
    the same values."""
    vx, vy, _, ax, ay, _, jx, jy = flow[0:8]
    h = vx * vx + vy * vy
    if not h >= min_speed * min_speed:
        return (float(fallback), 0.0, 0.0)
    cross = vx * ay - vy * ax
    return (math.atan2(vy, vx), cross / h,
            ((vx * jy - vy * jx) * h - cross * 2.0 * (vx * ax + vy * ay)) / (h * h))


@functools.lru_cache(maxsize=2)
def _rotation_jets(backend: str):
    """Generated code: series of (t = g e3 - a, psi) -> series of b1, b2, b3, |t|."""
    g = Graph()
    t = [g.var("t1"), g.var("t2"), g.var("t3")]
    psi = g.var("P")
    n = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt()
    inv = 1.0 / n
    b3 = [ti * inv for ti in t]
    s, c = psi.sin(), psi.cos()
    cx = [c * b3[2], s * b3[2], -(s * b3[1]) - c * b3[0]]  # y_c x b3
    inv_c = 1.0 / (cx[0] * cx[0] + cx[1] * cx[1] + cx[2] * cx[2]).sqrt()
    b1 = [ci * inv_c for ci in cx]
    b2 = [b3[1] * b1[2] - b3[2] * b1[1], b3[2] * b1[0] - b3[0] * b1[2],
          b3[0] * b1[1] - b3[1] * b1[0]]
    outs = [e.id for e in b1 + b2 + b3] + [n.id]
    return compile_jets(g, ("t1", "t2", "t3", "P"), outs, 2, backend=backend)


def _transform(d, yaw, mass, J, grav, xp):
    """Core of :func:`endogenous` on components (floats with xp=math, arrays with np).

    Written out flat on purpose: this runs every control tick, where list-building and
    numpy calls on 3-vectors would cost more than the arithmetic."""
    (ax, ay, az), (jx, jy, jz), (sx, sy, sz) = d[1], d[2], d[3]
    psi, psi_d, psi_dd = yaw
    jets = _rotation_jets("scalar" if xp is math else "numpy")
    # Series of b1, b2, b3 (value, d/dt, (d2/dt2)/2 each), then |t|.
    (x0, x1, x2, y0, y1, y2, z0, z1, z2,  # b1 = R e1
     u0, u1, u2, v0, v1, v2, w0, w1, w2,  # b2 = R e2
     p0, p1, p2, q0, q1, q2, r0, r1, r2,  # b3 = R e3
     n0, _, _) = jets(-ax, -jx, -0.5 * sx, -ay, -jy, -0.5 * sy, grav - az, -jz, -0.5 * sz,
                      psi, psi_d, 0.5 * psi_dd)
    # omega = vee(R^T R'): (b3 . b2', b1 . b3', b2 . b1').
    wx = p0 * u1 + q0 * v1 + r0 * w1
    wy = x0 * p1 + y0 * q1 + z0 * r1
    wz = u0 * x1 + v0 * y1 + w0 * z1
    # omega' = vee(R'^T R' + R^T R''): the symmetric R'^T R' drops out of the skew part,
    # leaving b_i . b_j2 - b_j . b_i2 with b_k2 = b_k'' / 2.
    ax_ = (p0 * u2 + q0 * v2 + r0 * w2) - (u0 * p2 + v0 * q2 + w0 * r2)
    ay_ = (x0 * p2 + y0 * q2 + z0 * r2) - (p0 * x2 + q0 * y2 + r0 * z2)
    az_ = (u0 * x2 + v0 * y2 + w0 * z2) - (x0 * u2 + y0 * v2 + z0 * w2)
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
    hx = j00 * wx + j01 * wy + j02 * wz
    hy = j10 * wx + j11 * wy + j12 * wz
    hz = j20 * wx + j21 * wy + j22 * wz
    tau = (j00 * ax_ + j01 * ay_ + j02 * az_ + wy * hz - wz * hy,
           j10 * ax_ + j11 * ay_ + j12 * az_ + wz * hx - wx * hz,
           j20 * ax_ + j21 * ay_ + j22 * az_ + wx * hy - wy * hx)
    atan2 = math.atan2 if xp is math else np.arctan2
    # R = [b1 b2 b3]: R[2][1] = b2z, R[2][2] = b3z, R[2][0] = b1z, R[1][0] = b1y.
    phi = atan2(w0, r0)
    theta = atan2(-z0, xp.sqrt(w0 * w0 + r0 * r0))
    psi_out = atan2(y0, x0)
    quat = euler_to_quat_parts(phi, theta, psi_out, xp)
    rot = ((x0, u0, p0), (y0, v0, q0), (z0, w0, r0))
    return ((phi, theta, psi_out), quat, rot, (wx, wy, wz), (ax_, ay_, az_), mass * n0, tau)


@functools.lru_cache(maxsize=32)
def _inertia_matrix(key: tuple) -> tuple:
    J = np.asarray(key, dtype=float)
    if J.shape == (3,):
        J = np.diag(J)
    if J.shape != (3, 3) or not np.all(np.isfinite(J)):
        raise ValueError(f"inertia must be 3 diagonal values or a 3x3 matrix, got {J.shape}")
    return tuple(tuple(float(v) for v in row) for row in J)


def _inertia(inertia) -> tuple:
    """Inertia as a 3x3 tuple (cached: the per-tick caller passes the same value)."""
    try:
        return _inertia_matrix(inertia)  # the per-tick caller passes the same tuple
    except TypeError:  # unhashable: a list or an array
        pass
    if isinstance(inertia, np.ndarray):
        inertia = inertia.tolist()
    return _inertia_matrix(tuple(tuple(r) if isinstance(r, (list, tuple)) else r
                                 for r in inertia))


def endogenous_point(flow: tuple, yaw: tuple, mass: float, inertia, g: float = G0) -> tuple:
    """Per-tick form of :func:`endogenous` for one point, on plain floats.

    flow: the flat tuple of :meth:`fields.Field.evaluator` (v, a, jerk, snap; 12
    values); yaw: (psi, psi', psi''). Returns tuples ``(euler, quaternion, rotation rows,
    body_rates, body_accel, thrust, torque)`` -- no arrays, which at this size would cost
    more than the arithmetic."""
    d = (flow[0:3], flow[3:6], flow[6:9], flow[9:12])
    return _transform(d, yaw, mass, _inertia(inertia), g, math)


_scalar_jets = None  # _rotation_jets("scalar"), fetched on first use


def endogenous_attitude(flow: tuple, yaw: tuple, mass: float, g: float = G0) -> tuple:
    """The per-tick reference's part of :func:`endogenous_point`: ``(quaternion,
    body_rates, body_accel, thrust)``, the same values to the bit, without the torque,
    the Euler angles and the matrix (no inertia needed) and without the general form's
    argument handling -- a control tick wants only these.

    flow: the flat 12-tuple of :meth:`fields.Field.evaluator` (v, a, jerk, snap);
    yaw: (psi, psi', psi'')."""
    global _scalar_jets
    jets = _scalar_jets
    if jets is None:
        jets = _scalar_jets = _rotation_jets("scalar")
    psi, psi_d, psi_dd = yaw
    # As _transform: series of b1, b2, b3 (value, d/dt, (d2/dt2)/2 each), then |t|.
    (x0, x1, x2, y0, y1, y2, z0, z1, z2, u0, u1, u2, v0, v1, v2, w0, w1, w2,
     p0, p1, p2, q0, q1, q2, r0, r1, r2, n0, _, _) = jets(
        -flow[3], -flow[6], -0.5 * flow[9], -flow[4], -flow[7], -0.5 * flow[10],
        g - flow[5], -flow[8], -0.5 * flow[11], psi, psi_d, 0.5 * psi_dd)
    w = (p0 * u1 + q0 * v1 + r0 * w1, x0 * p1 + y0 * q1 + z0 * r1, u0 * x1 + v0 * y1 + w0 * z1)
    wd = ((p0 * u2 + q0 * v2 + r0 * w2) - (u0 * p2 + v0 * q2 + w0 * r2),
          (x0 * p2 + y0 * q2 + z0 * r2) - (p0 * x2 + q0 * y2 + r0 * z2),
          (u0 * x2 + v0 * y2 + w0 * z2) - (x0 * u2 + y0 * v2 + z0 * w2))
    # Z-Y-X angles of R = [b1 b2 b3], then q = qz(psi) qy(theta) qx(phi)
    # (fields.rotation.euler_to_quat_parts).
    h = 0.5 * math.atan2(w0, r0)
    cr, sr = math.cos(h), math.sin(h)
    h = 0.5 * math.atan2(-z0, math.sqrt(w0 * w0 + r0 * r0))
    cp, sp = math.cos(h), math.sin(h)
    h = 0.5 * math.atan2(y0, x0)
    cy, sy = math.cos(h), math.sin(h)
    yp, ys, cs, sc = cy * cp, sy * sp, cy * sp, sy * cp  # each product once
    q = (yp * cr + ys * sr, yp * sr - ys * cr, cs * cr + sc * sr, sc * cr - cs * sr)
    return q, w, wd, mass * n0


def endogenous(derivs, yaw=(0.0, 0.0, 0.0), mass=None, inertia=None, g: float = G0):
    """State and inputs that follow the flat-output derivatives ``derivs``.

    derivs: array (>=4, 3) or (>=4, N, 3) as returned by :meth:`fields.Field.flow`
    ([v, a, jerk, snap], NED). yaw: a :class:`YawMode`, or (psi, psi', psi'') in rad,
    rad/s, rad/s^2 (scalars or (N,) arrays). mass kg, inertia kg m^2 (3 diagonal values
    or 3x3, FRD), g m/s^2 (down). Returns a :class:`FlatState`."""
    if mass is None or inertia is None:
        raise TypeError("endogenous() needs mass (kg) and inertia (kg m^2)")
    J = _inertia(inertia)
    d = np.asarray(derivs, dtype=float)
    if d.ndim not in (2, 3) or d.shape[0] < 4 or d.shape[-1] != 3:
        raise ValueError(f"derivs must have shape (>=4, 3) or (>=4, N, 3), got {d.shape}")
    if isinstance(yaw, YawMode):
        yaw = yaw.reference(d)
    if d.ndim == 2 and all(np.ndim(y) == 0 for y in yaw):
        euler, quat, rot, w, wd, thrust, tau = _transform(
            d[:4].tolist(), tuple(float(y) for y in yaw), float(mass), J, float(g), math)
        return FlatState(np.array(euler), np.array(quat), np.array(rot), np.array(w),
                         np.array(wd), thrust, np.array(tau))
    comps = [[d[k][..., i] for i in range(3)] for k in range(4)]
    with np.errstate(all="ignore"):
        euler, quat, rot, w, wd, thrust, tau = _transform(
            comps, tuple(np.asarray(y, dtype=float) for y in yaw), float(mass), J, float(g), np)
    st = functools.partial(np.stack, axis=-1)
    shape = np.broadcast_shapes(d.shape[1:-1], *(np.shape(y) for y in yaw))
    full = functools.partial(np.broadcast_to, shape=shape)
    rmat = np.stack([st([full(v) for v in row]) for row in rot], axis=-2)
    return FlatState(st([full(e) for e in euler]), st([full(q) for q in quat]), rmat,
                     st([full(x) for x in w]), st([full(x) for x in wd]),
                     np.asarray(full(thrust)), st([full(x) for x in tau]))
