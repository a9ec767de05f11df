"""Planned trajectories: take-off, field entry and landing, as minimum-order polynomials.

Each axis is a polynomial of degree 9 in normalised time, fixed by position, velocity,
acceleration, jerk and snap at both ends -- so a trajectory that ends on the field with
the field's own flow derivatives (fields.Field.flow) hands over with continuous
reference thrust, attitude, body rates and torque (the paper's planned entry spline).
Yaw is a degree-5 polynomial (angle, rate, acceleration at both ends). The duration is
the shortest, on a 10 % grid, whose flatness demands stay within a fraction of the
vehicle limits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from fields.certification import Limits, demands
from fields.flatness import YawMode

__all__ = ["Polynomial", "plan", "rest_to_rest", "entry", "FlatSample"]


@lru_cache(maxsize=8)
def _boundary_inverse(n: int) -> np.ndarray:
    """Inverse of the map from degree-(2n-1) coefficients to the n derivatives at tau=0
    and tau=1 (tau = t / T)."""
    deg = 2 * n - 1
    A = np.zeros((2 * n, 2 * n))
    for k in range(n):  # k-th derivative
        for i in range(k, deg + 1):
            coef = math.factorial(i) / math.factorial(i - k)
            A[k, i] = coef if i == k else 0.0
            A[n + k, i] = coef
    return np.linalg.inv(A)


@dataclass(frozen=True)
class FlatSample:
    derivs: np.ndarray  # (5, 3): position, v, a, jerk, snap (NED, SI)
    yaw: tuple  # (psi, psi', psi'')


class Polynomial:
    """A trajectory over [t0, t0 + T]: axes (3, 10) coefficients in tau, yaw (6,)."""

    def __init__(self, t0: float, T: float, axes: np.ndarray, yaw: np.ndarray) -> None:
        self.t0, self.T = t0, T
        self.axes = axes
        self.yaw_c = yaw

    @property
    def t_end(self) -> float:
        return self.t0 + self.T

    def sample(self, t: float) -> FlatSample:
        """Flat outputs at time t (clamped to the interval: before, the start state; after,
        the end state continued at its final derivatives)."""
        tau = min(max((t - self.t0) / self.T, 0.0), 1.0)
        return FlatSample(_eval(self.axes, tau, self.T, 5), tuple(_eval(self.yaw_c[None], tau, self.T, 3)[:, 0]))

    def samples(self, n: int = 60) -> np.ndarray:
        return np.stack([_eval(self.axes, tau, self.T, 5) for tau in np.linspace(0, 1, n)], axis=1)


def _eval(coefs: np.ndarray, tau: float, T: float, n: int) -> np.ndarray:
    """(n, axes) derivatives 0..n-1 w.r.t. time of polynomials in tau = t/T."""
    deg = coefs.shape[1] - 1
    out = np.zeros((n, coefs.shape[0]))
    for k in range(n):
        powers = np.array([math.factorial(i) / math.factorial(i - k) * tau ** (i - k) if i >= k else 0.0
                           for i in range(deg + 1)])
        out[k] = coefs @ powers / T ** k
    return out


def _solve(start: np.ndarray, end: np.ndarray, T: float) -> np.ndarray:
    """Coefficients (axes, 2n) with derivatives ``start``/``end`` ((n, axes), time units)."""
    n = start.shape[0]
    scale = np.array([T ** k for k in range(n)])[:, None]
    b = np.concatenate([start * scale, end * scale], axis=0)
    return (_boundary_inverse(n) @ b).T


def _yaw_poly(start: tuple, end: tuple, T: float) -> np.ndarray:
    end = list(end)
    end[0] = start[0] + math.remainder(end[0] - start[0], 2 * math.pi)  # shortest turn
    return _solve(np.array(start, dtype=float)[:, None], np.array(end, dtype=float)[:, None], T)[0]


def plan(t0: float, start: np.ndarray, end, yaw_start: tuple, yaw_end, limits: Limits,
         margin: float = 0.7, t_min: float = 1.0, t_max: float = 20.0) -> Polynomial | None:
    """Shortest polynomial (durations from t_min on a 15 % grid) from ``start`` to ``end``
    ((5, 3): position..snap) whose demands stay within ``margin`` of the limits (speed,
    tilt, thrust, body rate, angular acceleration); None if no duration up to t_max is.

    ``end`` and ``yaw_end`` may be callables of the duration, for an end state that
    depends on it (a field entry point further along the field for a slower entry). A
    longer duration is not always gentler: with the end derivatives fixed in time units,
    a long polynomial has to wander to meet them, hence the search rather than a formula."""
    start = np.asarray(start, dtype=float)
    T = t_min
    while T <= t_max * 1.0001:
        e = np.asarray(end(T) if callable(end) else end, dtype=float)
        ye = yaw_end(T) if callable(yaw_end) else yaw_end
        if np.all(np.isfinite(e)):
            poly = Polynomial(t0, T, _solve(start, e, T), _yaw_poly(yaw_start, ye, T))
            if _within(poly, limits, margin, _end_demands(e, limits)):
                return poly
        T *= 1.15
    return None


def _end_demands(end: np.ndarray, limits: Limits) -> dict:
    """What the end state itself demands (a field's state at the hand-over point)."""
    dem = demands(np.asarray(end, dtype=float)[1:5, None, :], limits, YawMode())
    return {k: float(v[0]) for k, v in dem.items()}


def _within(poly: Polynomial, limits: Limits, margin: float, end: dict | None = None) -> bool:
    """Demands within ``margin`` of the limits -- or, where the end state (a certified
    field's) already asks more, within what it asks (never beyond the limits): a fast
    field must still be enterable, and the polynomial need not be gentler than it."""
    d = poly.samples(60)[1:5]  # v, a, jerk, snap at 60 instants
    yaw = np.stack([_eval(poly.yaw_c[None], tau, poly.T, 3)[:, 0] for tau in np.linspace(0, 1, 60)], 1)
    dem = demands(d, limits, YawMode())
    end = end or {}

    def bound(key: str, limit: float, base: float = 0.0) -> float:
        return min(limit, max(base + margin * (limit - base), end.get(key, 0.0) * 1.02))

    # demands() takes a fixed yaw; a turning yaw adds its rate to |omega| at most.
    rate = dem["body_rate"] + np.abs(yaw[1])
    lo_tw = 1 - margin * (1 - limits.min_thrust_to_weight)
    return bool(np.all(dem["speed"] <= bound("speed", limits.max_speed))
                and np.all(dem["tilt"] <= bound("tilt", limits.max_tilt))
                and np.all(dem["thrust_to_weight"] <= bound("thrust_to_weight", limits.max_thrust_to_weight, 1.0))
                and np.all(dem["thrust_to_weight_min"] >= min(lo_tw, end.get("thrust_to_weight_min", 1.0) * 0.98))
                and np.all(rate <= bound("body_rate", limits.max_body_rate))
                and np.all(dem["body_accel"] <= bound("body_accel", limits.max_body_accel)))


def rest_to_rest(t0: float, p0, p1, yaw0: float, yaw1: float, limits: Limits,
                 mean_speed: float) -> Polynomial:
    """Hover-to-hover move (take-off, landing approach) at about ``mean_speed`` m/s."""
    start = np.zeros((5, 3))
    end = np.zeros((5, 3))
    start[0], end[0] = p0, p1
    dist = float(np.linalg.norm(np.subtract(p1, p0)))
    poly = plan(t0, start, end, (yaw0, 0.0, 0.0), (yaw1, 0.0, 0.0), limits,
                t_min=max(1.0, dist / mean_speed), t_max=max(20.0, 4 * dist / mean_speed))
    assert poly is not None  # rest to rest is always feasible slowly enough
    return poly


def entry(t0: float, p0, yaw0: float, field, yaw_of, limits: Limits, point=None) -> Polynomial | None:
    """The paper's entry spline: from hover at ``p0`` to a point of ``field`` with the
    field's own velocity, acceleration, jerk and snap there. ``point`` fixes the entry
    point; otherwise it lies ahead on the field's own integral curve through p0, T/2
    seconds of flow along it -- where a steady acceleration from rest to the field's
    speed over T would arrive -- so it stays in the region the field leads to.
    ``yaw_of(derivs)`` gives the (psi, psi', psi'') the field asks for there."""
    p0 = np.asarray(p0, dtype=float)

    def end_point(T: float) -> np.ndarray:
        if point is not None:
            return np.asarray(point, dtype=float)
        p, n = p0.copy(), max(4, int(T / 0.05))
        h = 0.5 * T / n
        for _ in range(n):  # RK4 along x' = V(x)
            k1 = field.velocity(p)
            k2 = field.velocity(p + 0.5 * h * k1)
            k3 = field.velocity(p + 0.5 * h * k2)
            k4 = field.velocity(p + h * k3)
            p = p + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return p

    cache: dict = {}

    def end(T: float) -> np.ndarray:
        p1 = end_point(T)
        cache[T] = d = field.flow(p1)
        return np.vstack([p1, d])

    start = np.zeros((5, 3))
    start[0] = p0
    return plan(t0, start, end, (yaw0, 0.0, 0.0), lambda T: yaw_of(cache[T]), limits)
