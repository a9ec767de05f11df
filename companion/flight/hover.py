"""Online hover-thrust estimate, in the manner of PX4's mc_hover_thrust_estimator.

A one-state Kalman filter on theta = 1 / u_hover. With the thrust model
f = m g c(u theta) (c(r) = r, or r^2 for a quadratic curve) the vertical acceleration
(NED) is ``a_z = g - g c(u theta) b3z`` (b3z = R[2,2], the cosine of the tilt), so each
accelerometer sample is a scalar measurement of theta (linearised for the quadratic
curve). theta follows a random walk, so a battery sagging or a payload added is
tracked; the estimate starts at the configured hover thrust.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fields.flatness import G0

__all__ = ["HoverThrustEstimator"]


@dataclass
class HoverThrustEstimator:
    hover: float = 0.5  # prior, normalized
    curve: str = "linear"
    process_noise: float = 0.036  # 1/s, on theta (per sqrt(s))
    accel_noise: float = 1.5  # m/s^2, accelerometer + unmodelled dynamics (1 sigma)
    prior_sigma: float = 0.3  # relative uncertainty of the prior
    bounds: tuple = (0.1, 0.9)
    g: float = G0

    def __post_init__(self) -> None:
        self.theta = 1.0 / self.hover
        self.var = (self.prior_sigma * self.theta) ** 2
        self.samples = 0

    @property
    def value(self) -> float:
        v = 1.0 / self.theta
        lo, hi = self.bounds
        v = lo if lo > v else v  # min(max(v, lo), hi), read every tick
        return hi if hi < v else v

    def update(self, dt: float, u: float, b3z: float, accel_z: float) -> float:
        """One sample: normalized thrust u applied, tilt cosine b3z, measured NED vertical
        acceleration accel_z (m/s^2). Returns the hover-thrust estimate."""
        if not (math.isfinite(u) and math.isfinite(b3z) and math.isfinite(accel_z)) or u <= 0:
            return self.value
        self.var += (self.process_noise * self.theta) ** 2 * max(dt, 0.0)
        r = u * self.theta
        c, dc = (r, 1.0) if self.curve == "linear" else (r * r, 2.0 * r)
        h = self.g - self.g * c * b3z
        H = -self.g * b3z * dc * u
        S = H * self.var * H + self.accel_noise ** 2
        y = accel_z - h
        if y * y > 25.0 * S:  # a shock (touch-down, gust): not a thrust measurement
            return self.value
        K = self.var * H / S
        self.theta += K * y
        self.var *= 1.0 - K * H
        lo, hi = self.bounds
        self.theta = min(max(self.theta, 1.0 / hi), 1.0 / lo)
        self.samples += 1
        return self.value
