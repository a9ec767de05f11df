"""The air the vehicle flies in: a steady wind plus Dryden-form turbulence.

Turbulence (MIL-F-8785C / MIL-HDBK-1797 Dryden spectra), in the mean wind's axes
(longitudinal along its horizontal direction, or north in calm air; lateral to its
right; vertical down):

    longitudinal  H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u / V) s)
    lateral       H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v / V) s) / (1 + (L_v / V) s)^2
    vertical      H_w(s)   as H_v with sigma_w, L_w

driven by unit white noise. V is the speed at which the air is carried past the vehicle:
the mean wind's, and at least ``V_MIN`` (the vehicle's own motion in calm air; frozen
for a flight rather than following its airspeed, a simplification for a vehicle that
hovers or circles slowly). The filters are discretised exactly for a held input and
updated every ``dt`` (100 Hz, far above the gusts' bandwidth V / L), each scaled so that
its stationary standard deviation is sigma exactly.

Two cases are named: ``STILL_AIR`` (the paper's indoor runs, and the default) and
``DRAUGHTY_HALL`` (2 m/s of wind through a hall with turbulence of intensity 20 %
horizontally, length scales bounded by the hall: 2 m, and 1 m vertically near the
floor, as the low-altitude Dryden scale L_w = h gives). These are this plant's choices,
not a standard's.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]

V_MIN = 1.0  # m/s: the least speed the turbulence is carried past the vehicle at
_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class AirCase:
    """A kind of air: mean wind speed (m/s, horizontal, direction drawn per vehicle or
    given), turbulence 1-sigma (horizontal, vertical) in m/s and length scales
    (horizontal, vertical) in m."""

    name: str
    wind_speed: float = 0.0
    turbulence_std: tuple[float, float] = (0.0, 0.0)
    turbulence_length: tuple[float, float] = (2.0, 1.0)

    def wind_ned(self, direction: float) -> Vec3:
        """The mean wind (NED, m/s) blowing towards ``direction`` (rad from north, east
        positive)."""
        return (self.wind_speed * math.cos(direction), self.wind_speed * math.sin(direction), 0.0)


STILL_AIR = AirCase("still air")
DRAUGHTY_HALL = AirCase("draughty hall", 2.0, (0.4, 0.2), (2.0, 1.0))


class _FirstOrder:
    """Dryden longitudinal filter: an Ornstein-Uhlenbeck process of std sigma, time
    constant tau (s), sampled every dt."""

    __slots__ = ("a", "b", "x")

    def __init__(self, sigma: float, tau: float, dt: float) -> None:
        self.a = math.exp(-dt / tau)
        self.b = sigma * math.sqrt(1.0 - self.a * self.a)
        self.x = 0.0

    def step(self, n: float) -> float:
        self.x = self.a * self.x + self.b * n
        return self.x


class _SecondOrder:
    """Dryden lateral/vertical filter (1 + sqrt(3) tau s) / (1 + tau s)^2 as
    sqrt(3) / (1 + tau s) + (1 - sqrt(3)) / (1 + tau s)^2: two cascaded first-order
    stages, each exact for a held input; the output scaled to std sigma."""

    __slots__ = ("a", "b1", "x1", "x2", "scale")

    def __init__(self, sigma: float, tau: float, dt: float) -> None:
        a = math.exp(-dt / tau)
        self.a, self.b1 = a, math.sqrt(1.0 - a * a)
        self.x1 = self.x2 = 0.0
        # Stationary covariance of x = [x1, x2] for unit white input: P = A P A^T + B B^T.
        A = np.array([[a, 0.0], [1.0 - a, a]])
        B = np.array([self.b1, 0.0])
        P = np.linalg.solve(np.eye(4) - np.kron(A, A), np.outer(B, B).ravel()).reshape(2, 2)
        c = np.array([_SQRT3, 1.0 - _SQRT3])
        self.scale = sigma / math.sqrt(float(c @ P @ c))

    def step(self, n: float) -> float:
        a = self.a
        x1 = self.x1
        self.x2 = a * self.x2 + (1.0 - a) * x1
        self.x1 = a * x1 + self.b1 * n
        return self.scale * (_SQRT3 * self.x1 + (1.0 - _SQRT3) * self.x2)


class DrydenWind:
    """Mean wind plus Dryden turbulence, NED m/s. ``sample()`` advances by ``dt`` s and
    returns the wind for the next ``dt``; seeded, so a vehicle's gusts are reproducible.
    """

    def __init__(self, mean_ned: Vec3, sigma: tuple[float, float], length: tuple[float, float],
                 seed: int = 0, dt: float = 0.01) -> None:
        if min(sigma) < 0 or min(length) <= 0 or dt <= 0:
            raise ValueError(f"turbulence: need sigma >= 0 (got {sigma} m/s), length > 0 "
                             f"(got {length} m) and dt > 0")
        self.mean = tuple(float(v) for v in mean_ned)
        self.dt = dt
        speed_h = math.hypot(self.mean[0], self.mean[1])
        v = max(V_MIN, math.sqrt(speed_h ** 2 + self.mean[2] ** 2))
        heading = math.atan2(self.mean[1], self.mean[0]) if speed_h > 1e-6 else 0.0
        self._c, self._s = math.cos(heading), math.sin(heading)
        sh, sv = sigma
        lh, lv = length
        self.tau = (lh / v, lh / v, lv / v)  # s, per axis (u, v, w)
        self._u = _FirstOrder(sh, self.tau[0], dt)
        self._v = _SecondOrder(sh, self.tau[1], dt)
        self._w = _SecondOrder(sv, self.tau[2], dt)
        self._rng = random.Random(seed)
        # Start from the stationary distribution, not from calm: run the filters in.
        for _ in range(int(10.0 * max(self.tau) / dt)):
            self.sample()

    def sample(self) -> Vec3:
        g = self._rng.gauss
        u, v, w = self._u.step(g(0.0, 1.0)), self._v.step(g(0.0, 1.0)), self._w.step(g(0.0, 1.0))
        c, s = self._c, self._s
        return (self.mean[0] + c * u - s * v, self.mean[1] + s * u + c * v, self.mean[2] + w)
