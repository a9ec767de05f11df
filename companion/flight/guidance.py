"""Guidance: the reference the controller tracks, per flight phase.

* field following (Theorem 2): the field's flow derivatives at the estimated position
  -- the vehicle follows the field from wherever it is, as in the paper -- or, as an
  option, at a virtual reference point integrated along the field (trajectory tracking
  with full position feedback; the point waits when the vehicle falls behind by more
  than a leash);
* planned trajectories (take-off, entry, landing): the polynomial's flat outputs;
* hold: a fixed point, level, the heading kept.

Every reference goes through the endogenous transform (fields.flatness), so attitude,
body-rate and thrust feed-forward are consistent with the flat outputs.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion.flight.trajectory import Polynomial
from companion.flight.values import Estimate, Reference
from fields.field import Field
from fields.flatness import YawMode, endogenous_attitude, velocity_yaw_point

__all__ = ["FieldGuidance", "reference_from_flat", "hold_reference", "trajectory_reference",
           "blend_references"]

_ZERO = (0.0, 0.0, 0.0)
_DRIFT_STEP = 1e-3  # s: small against the field's time scales, large against rounding


def reference_from_flat(position, flow: tuple, yaw: tuple, mass: float, inertia, g: float,
                        drift: tuple | None = None) -> Reference:
    """Reference from a position, the 12-tuple (v, a, jerk, snap) and (psi, psi', psi'').
    The inertia is not needed for it (a reference carries no torque): kept in the
    signature for its callers."""
    q, w, wd, thrust = endogenous_attitude(flow, yaw, mass, g)
    return Reference(tuple(position), flow[0:3], flow[3:6], flow[6:9], flow[9:12],
                     yaw[0], yaw[1], yaw[2], q, w, wd, thrust, drift)


def _finite(values) -> bool:
    # A sum is NaN/inf if any term is (or if it overflows: as unusable), in one pass.
    return math.isfinite(math.fsum(values))


def hold_reference(position, yaw: float, mass: float, inertia, g: float) -> Reference:
    return reference_from_flat(position, (0.0,) * 12, (yaw, 0.0, 0.0), mass, inertia, g)


def trajectory_reference(poly: Polynomial, t: float, mass: float, inertia, g: float) -> Reference:
    s = poly.sample(t)
    d = s.derivs
    flow = tuple(d[1:5].ravel().tolist())
    return reference_from_flat(tuple(d[0].tolist()), flow, tuple(float(y) for y in s.yaw),
                               mass, inertia, g)


def _smoothstep(s: float, T: float) -> tuple:
    """w(s) = 35 s^4 - 84 s^5 + 70 s^6 - 20 s^7 on s = tau / T and its first four time
    derivatives: 0 -> 1 with zero 1st to 3rd derivatives at both ends, so that the
    blended jerk *and snap* are continuous at the start and the end of a hand-over (the
    controller leads with the snap; the jump in a quintic's third derivative shows up
    there as a tilt step)."""
    s = min(max(s, 0.0), 1.0)
    return (s ** 4 * (35 - 84 * s + 70 * s * s - 20 * s ** 3),
            140 * s ** 3 * (1 - s) ** 3 / T,
            420 * s * s * (1 - s) ** 2 * (1 - 2 * s) / T ** 2,
            840 * s * (1 - s) * (5 * s * s - 5 * s + 1) / T ** 3,
            -840 * (2 * s - 1) * (10 * s * s - 10 * s + 1) / T ** 4)


_BINOMIAL = ((1,), (1, 1), (1, 2, 1), (1, 3, 3, 1), (1, 4, 6, 4, 1))


def blend_references(old: Reference, new: Reference, tau: float, T: float,
                     mass: float, inertia, g: float) -> Reference:
    """Hand-over from ``old`` to ``new`` ``tau`` s into a blend of ``T`` s.

    The flat outputs are blended as y = a + w(t) (b - a) with a smooth step w, and every
    derivative up to snap carries the product-rule terms (d^k y = d^k a + sum_i C(k,i)
    w^(i) d^(k-i)(b - a)), so the blended reference is itself a smooth flat trajectory;
    attitude, body rates and thrust then come from the endogenous transform of it. A
    switch is therefore bumpless up to the snap, instead of stepping the attitude."""
    w = _smoothstep(tau / T if T > 0 else 1.0, T if T > 0 else 1.0)
    A = np.array([old.position, old.velocity, old.acceleration, old.jerk, old.snap])
    B = np.array([new.position, new.velocity, new.acceleration, new.jerk, new.snap])
    D = B - A
    Y = np.array([A[k] + sum(_BINOMIAL[k][i] * w[i] * D[k - i] for i in range(k + 1))
                  for k in range(5)])
    dpsi = math.remainder(new.yaw - old.yaw, 2 * math.pi)
    yd = (0.0, new.yaw_rate - old.yaw_rate, new.yaw_accel - old.yaw_accel)
    yd = (dpsi,) + yd[1:]
    ya = (old.yaw, old.yaw_rate, old.yaw_accel)
    yaw = tuple(ya[k] + sum(_BINOMIAL[k][i] * w[i] * yd[k - i] for i in range(k + 1))
                for k in range(3))
    ref = reference_from_flat(tuple(Y[0].tolist()), tuple(Y[1:].ravel().tolist()), yaw,
                              mass, inertia, g)
    if old.drift is not None and new.drift is not None:
        drift = tuple(tuple((np.asarray(a) + w[0] * (np.asarray(b) - np.asarray(a))).tolist())
                      for a, b in zip(old.drift, new.drift))
        ref = dataclasses.replace(ref, drift=drift)
    return ref


class FieldGuidance:
    """Field following for one field version."""

    # The flow derivative orders flown: 4 for the flatness chain; 2 for the drift's second
    # evaluation, which needs velocity and acceleration only (the order-2 code computes
    # them as the order-4 code does, its first two passes, at a third of the cost).
    ORDERS = (4, 2)

    @classmethod
    def prepare(cls, field: Field) -> Field:
        """Compile the field's code for every order flown (cached per spec), so that a
        guidance built on the control loop compiles nothing there: 1.3 ms for order 2
        of a fleet's field, once per re-composition. Call it where the field is built."""
        for order in cls.ORDERS:
            field.evaluator(order)
        return field

    def __init__(self, field: Field, yaw: YawMode, mass: float, inertia, g: float,
                 virtual: bool = False, leash: float = 0.3) -> None:
        self.field = field
        self.flow, self._flow2 = (field.evaluator(order) for order in self.ORDERS)
        self.yaw = yaw
        self._fixed_yaw = (yaw.psi, 0.0, 0.0) if yaw.kind == "fixed" else None
        self.mass, self.inertia, self.g = mass, inertia, g
        self.virtual = virtual
        self.leash = leash
        self.point: tuple | None = None  # the virtual reference point (NED, m)
        self.held_yaw = yaw.psi

    def start(self, est: Estimate, heading: float) -> None:
        self.point = tuple(float(x) for x in est.position)
        self.held_yaw = heading

    def reference(self, est: Estimate, dt: float) -> Reference | None:
        """None where the field is undefined (NaN) at the evaluation point."""
        if self.virtual:
            if self.point is None:
                self.point = tuple(float(x) for x in est.position)
            p = self.point
        else:
            p = est.position
        p = (float(p[0]), float(p[1]), float(p[2]))
        flow = self.flow(*p)
        if not _finite(flow):
            return None
        yaw = self._fixed_yaw or self._yaw(flow)
        if self.virtual:
            ref = reference_from_flat(p, flow, yaw, self.mass, self.inertia, self.g)
            self._advance(flow, est, dt)
            return ref
        # reference_from_flat, written out: this is the following tick's path.
        q, w, wd, thrust = endogenous_attitude(flow, yaw, self.mass, self.g)
        return Reference(p, flow[0:3], flow[3:6], flow[6:9], flow[9:12], yaw[0], yaw[1],
                         yaw[2], q, w, wd, thrust, self._drift(p, flow, est.velocity))

    def _drift(self, p, flow: tuple, velocity) -> tuple | None:
        """(e_v, DV e_v, DA e_v): the reference evaluated at the estimate moves with the
        vehicle, so where the vehicle is off the flow (e_v = v - V) its velocity and
        acceleration change at these extra rates; a directional difference over
        _DRIFT_STEP s of that motion gives them (the flow does not carry the Jacobian)."""
        e0, e1, e2 = velocity[0] - flow[0], velocity[1] - flow[1], velocity[2] - flow[2]
        h = _DRIFT_STEP
        f2 = self._flow2(p[0] + h * e0, p[1] + h * e1, p[2] + h * e2)
        if not _finite(f2):
            return None
        return ((e0, e1, e2),
                ((f2[0] - flow[0]) / h, (f2[1] - flow[1]) / h, (f2[2] - flow[2]) / h),
                ((f2[3] - flow[3]) / h, (f2[4] - flow[4]) / h, (f2[5] - flow[5]) / h))

    def _yaw(self, flow: tuple) -> tuple:
        if self._fixed_yaw is not None:
            return self._fixed_yaw
        yaw = velocity_yaw_point(flow, self.held_yaw, self.yaw.min_speed)
        self.held_yaw = yaw[0]
        return yaw

    def _advance(self, flow: tuple, est: Estimate, dt: float) -> None:
        """Integrate the virtual point along the field (3rd-order Taylor step from the flow
        derivatives), slowed when it runs ahead of the vehicle by more than the leash."""
        (px, py, pz), (qx, qy, qz) = self.point, est.position
        dx, dy, dz = px - qx, py - qy, pz - qz
        lag = math.sqrt(dx * dx + dy * dy + dz * dz)
        k = 1.0 if lag <= self.leash else max(0.0, 2.0 - lag / self.leash)
        h = k * dt
        h2, h3 = h * h / 2, h ** 3 / 6
        self.point = (px + flow[0] * h + flow[3] * h2 + flow[6] * h3,
                      py + flow[1] * h + flow[4] * h2 + flow[7] * h3,
                      pz + flow[2] * h + flow[5] * h2 + flow[8] * h3)
