"""Online rotor-drag estimate from the autopilot's accelerometer.

A quadrotor moving through air feels a drag force in its body x-y plane roughly
proportional to its airspeed there (rotor blade flapping and induced drag; Faessler,
Franchi & Scaramuzza 2018). Thrust acts along body z only, so the accelerometer's x and
y specific force *is* that drag: ``s_xy = -c v_xy`` (body frame, per unit mass), and a
scalar Kalman filter on c (1/s, a random walk so a payload or a prop change is tracked)
learns it whenever the vehicle moves.

Why it matters: following a field from the estimated position, an unmodelled drag is
answered only by the velocity gain (``e_v = drag / k_v``), and a vehicle slower than the
field on a limit cycle spirals to a smaller circle -- measured 5 cm inside at 1.4 m/s
with 0.16 1/s of drag. The controller adds ``c v_ref`` (body x-y) to its command.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DragEstimator"]


@dataclass
class DragEstimator:
    prior: float = 0.0  # 1/s
    prior_sigma: float = 0.3  # 1/s
    process_noise: float = 0.01  # 1/s per sqrt(s)
    accel_noise: float = 0.5  # m/s^2 (1 sigma): vibration, gusts, body-rate effects
    min_speed: float = 0.3  # m/s: below this the sample says little about c
    bounds: tuple = (0.0, 2.0)  # 1/s

    def __post_init__(self) -> None:
        self.c = self.prior
        self.var = self.prior_sigma ** 2
        self.samples = 0

    @property
    def value(self) -> float:
        return self.c

    def update(self, dt: float, v_body, accel_body) -> float:
        """One sample: velocity (m/s) and specific force (m/s^2), both body FRD."""
        vx, vy = float(v_body[0]), float(v_body[1])
        sx, sy = float(accel_body[0]), float(accel_body[1])
        if not math.isfinite(vx + vy + sx + sy):  # finite only if each is (or an overflow)
            return self.c
        self.var += self.process_noise ** 2 * max(dt, 0.0)
        if math.hypot(vx, vy) < self.min_speed:
            return self.c
        # Two scalar measurements s_i = -c v_i, fused at once (H = -v).
        r = self.accel_noise ** 2
        hh = vx * vx + vy * vy
        y = (-(sx * vx + sy * vy)) - self.c * hh  # H^T (z - H c)
        if y * y > 25.0 * hh * (hh * self.var + r):  # a shock, not drag
            return self.c
        k = self.var / (hh * self.var + r)
        self.c += k * y
        self.var *= r / (hh * self.var + r)
        self.c = min(max(self.c, self.bounds[0]), self.bounds[1])
        self.samples += 1
        return self.c
