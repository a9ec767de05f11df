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

from companion.trajectory import Polynomial
from companion.values import Estimate, Reference
from fields.field import Field
from fields.flatness import YawMode, endogenous_point, velocity_yaw

__all__ = ["FieldGuidance", "reference_from_flat", "hold_reference", "trajectory_reference"]

_ZERO = (0.0, 0.0, 0.0)
_DRIFT_STEP = 1e-3  # s: small against the field's time scales, large against rounding


def reference_from_flat(position, flow: tuple, yaw: tuple, mass: float, inertia, g: float) -> Reference:
    """Reference from a position, the 12-tuple (v, a, jerk, snap) and (psi, psi', psi'')."""
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, yaw, mass, inertia, g)
    return Reference(tuple(position), flow[0:3], flow[3:6], flow[6:9], flow[9:12],
                     yaw[0], yaw[1], yaw[2], q, w, wd, thrust)


def hold_reference(position, yaw: float, mass: float, inertia, g: float) -> Reference:
    return reference_from_flat(position, (0.0,) * 12, (yaw, 0.0, 0.0), mass, inertia, g)


def trajectory_reference(poly: Polynomial, t: float, mass: float, inertia, g: float) -> Reference:
    s = poly.sample(t)
    d = s.derivs
    flow = tuple(d[1:5].ravel().tolist())
    return reference_from_flat(tuple(d[0].tolist()), flow, tuple(float(y) for y in s.yaw),
                               mass, inertia, g)


class FieldGuidance:
    """Field following for one field version."""

    def __init__(self, field: Field, yaw: YawMode, mass: float, inertia, g: float,
                 virtual: bool = False, leash: float = 0.3) -> None:
        self.field = field
        self.flow = field.evaluator(4)
        self.yaw = yaw
        self.mass, self.inertia, self.g = mass, inertia, g
        self.virtual = virtual
        self.leash = leash
        self.point: np.ndarray | None = None  # the virtual reference point
        self.held_yaw = yaw.psi

    def start(self, est: Estimate, heading: float) -> None:
        self.point = np.array(est.position, dtype=float)
        self.held_yaw = heading

    def reference(self, est: Estimate, dt: float) -> Reference | None:
        """None where the field is undefined (NaN) at the evaluation point."""
        if self.virtual:
            if self.point is None:
                self.point = np.array(est.position, dtype=float)
            p = self.point
        else:
            p = est.position
        flow = self.flow(float(p[0]), float(p[1]), float(p[2]))
        if not all(math.isfinite(v) for v in flow):
            return None
        yaw = self._yaw(flow)
        ref = reference_from_flat(tuple(float(c) for c in p), flow, yaw, self.mass,
                                  self.inertia, self.g)
        if self.virtual:
            self._advance(flow, est, dt)
            return ref
        return dataclasses.replace(ref, drift=self._drift(p, flow, est.velocity))

    def _drift(self, p, flow: tuple, velocity) -> tuple | None:
        """(e_v, DV e_v, DA e_v): the reference evaluated at the estimate moves with the
        vehicle, so where the vehicle is off the flow (e_v = v - V) its velocity and
        acceleration change at these extra rates; a directional difference over
        _DRIFT_STEP s of that motion gives them (the flow does not carry the Jacobian)."""
        ev = np.subtract(velocity, flow[0:3])
        q = np.asarray(p, dtype=float) + _DRIFT_STEP * ev
        f2 = self.flow(float(q[0]), float(q[1]), float(q[2]))
        if not all(math.isfinite(v) for v in f2):
            return None
        d = (np.subtract(f2[0:6], flow[0:6])) / _DRIFT_STEP
        return (tuple(ev.tolist()), tuple(d[0:3].tolist()), tuple(d[3:6].tolist()))

    def _yaw(self, flow: tuple) -> tuple:
        if self.yaw.kind == "fixed":
            return (self.yaw.psi, 0.0, 0.0)
        d = np.array(flow).reshape(4, 3)
        psi, psi_d, psi_dd = velocity_yaw(d, self.held_yaw, self.yaw.min_speed)
        self.held_yaw = float(psi)
        return (float(psi), float(psi_d), float(psi_dd))

    def _advance(self, flow: tuple, est: Estimate, dt: float) -> None:
        """Integrate the virtual point along the field (3rd-order Taylor step from the flow
        derivatives), slowed when it runs ahead of the vehicle by more than the leash."""
        lag = float(np.linalg.norm(self.point - np.asarray(est.position)))
        k = 1.0 if lag <= self.leash else max(0.0, 2.0 - lag / self.leash)
        h = k * dt
        v, a, j = np.array(flow[0:3]), np.array(flow[3:6]), np.array(flow[6:9])
        self.point = self.point + v * h + a * (h * h / 2) + j * (h ** 3 / 6)
