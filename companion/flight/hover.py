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

__all__ = ["HoverThrustEstimator", "ThrustCurveChoice", "CURVES"]

CURVES = ("linear", "quadratic")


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
        self.last_nll: float | None = None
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
        self.last_nll = None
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
        self.last_nll = 0.5 * (y * y / S + math.log(S))  # this sample's surprise
        K = self.var * H / S
        self.theta += K * y
        self.var *= 1.0 - K * H
        lo, hi = self.bounds
        self.theta = min(max(self.theta, 1.0 / hi), 1.0 / lo)
        self.samples += 1
        return self.value


@dataclass
class ThrustCurveChoice:
    """The thrust curve chosen from the data, when the configuration leaves it to the
    flight (``vehicle.thrust_curve = "auto"``): a hover-thrust filter per curve of
    CURVES on the same samples, and the evidence between them -- the sum of the two
    filters' log-likelihood differences over the samples where the thrust is away from
    hover (EXCURSION: at hover both curves agree by construction). ``curve`` is the
    current choice: ``start`` until the evidence passes DECISIVE (a likelihood ratio of
    e^10), then the likelier; the evidence is held within twice that, so a choice is
    undone only by three times as much against it (a vehicle changed in flight)."""

    hover: float = 0.5
    process_noise: float = 0.036
    start: str = "linear"

    EXCURSION = 0.05  # |u / u_hover - 1| above which a sample weighs the curves
    DECISIVE = 10.0

    def __post_init__(self) -> None:
        self.filters = {c: HoverThrustEstimator(self.hover, c, self.process_noise) for c in CURVES}
        self.curve = self.start
        self.evidence = 0.0  # log-likelihood of quadratic minus linear, from excursions
        self.weighed = 0  # samples that weighed

    @property
    def value(self) -> float:
        """The hover thrust under the chosen curve."""
        return self.filters[self.curve].value

    def update(self, dt: float, u: float, b3z: float, accel_z: float) -> float:
        lin, quad = self.filters["linear"], self.filters["quadratic"]
        away = abs(u / self.value - 1.0) > self.EXCURSION if self.value > 0 else False
        lin.update(dt, u, b3z, accel_z)
        quad.update(dt, u, b3z, accel_z)
        if away and lin.last_nll is not None and quad.last_nll is not None:
            self.evidence += lin.last_nll - quad.last_nll
            self.weighed += 1
            if self.evidence > self.DECISIVE:
                self.curve, self.evidence = "quadratic", min(self.evidence, 2 * self.DECISIVE)
            elif self.evidence < -self.DECISIVE:
                self.curve, self.evidence = "linear", max(self.evidence, -2 * self.DECISIVE)
        return self.value
