"""The horizontal force the thrust and the rotor drag do not explain: wind, mostly.

In a steady wind w the rotor drag acts on the airspeed, ``-c (v - w)``, not on the ground
speed the drag compensation (companion.flight.drag) answers: the difference ``c w`` is a
constant push that the PD loop alone holds off only as an error (``c w / kx``: 7 cm at
2 m/s of wind and 0.2 1/s of drag), and that an unmodelled motion model turns into a
velocity bias as well. The accelerometer measures it: the specific force (body FRD)
minus what the commanded thrust and the drag model give,

    d = R (s + (f/m) e3 + c P R^T v)        (NED, m/s^2; P keeps body x-y)

is the external acceleration, which two first-order low-passes of half TIME_CONSTANT_S
each (below the accelerometer's vibration and the motors' lag) turn into an estimate and
its rate of change, smooth enough for the body-rate feed-forward: an autopilot that
takes our rates (ArduPilot, the rate form) would otherwise see the attitude commanded
against the gusts turn without the rates that go with it, and lag it. Its horizontal
part is fed forward (the controller subtracts it from the acceleration it commands) and
into the estimator's motion model; the vertical part is the hover-thrust estimate's
(companion.flight.hover). Bounded to LIMIT; frozen where the ground carries the vehicle
or a limit clips the command, when the real thrust is not the commanded one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ExternalForce"]

TIME_CONSTANT_S = 0.1  # s: gusts of a hall are 1-2 s long; the motors lag 20-60 ms
LIMIT = 2.0  # m/s^2: 10 m/s of wind on a draggy airframe; beyond, it is not wind


@dataclass
class ExternalForce:
    """``update(dt, R, specific_force, specific_thrust, v_body, drag)``; ``value`` the
    NED (x, y) estimate (m/s^2), ``rate`` its rate of change (m/s^3)."""

    time_constant: float = TIME_CONSTANT_S
    limit: float = LIMIT

    def __post_init__(self) -> None:
        self._first = (0.0, 0.0)
        self.value = (0.0, 0.0)
        self.rate = (0.0, 0.0)
        self.samples = 0

    @property
    def feedforward(self) -> tuple:
        """(x, y, dx/dt, dy/dt): what the controller counters."""
        return self.value + self.rate

    def update(self, dt: float, R, specific_force, specific_thrust: float, v_body,
               drag: float) -> tuple[float, float]:
        """One accelerometer sample: R body-to-NED (3x3), specific force (m/s^2, FRD),
        the commanded thrust per unit mass (N/kg), the body velocity (m/s, FRD) and the
        drag coefficient (1/s)."""
        s0, s1, s2 = map(float, specific_force)
        v0, v1 = float(v_body[0]), float(v_body[1])
        # One sum is finite only if every term is (or it overflows: as unusable), and it
        # costs less than a test per term, every sample.
        if not math.isfinite(s0 + s1 + s2 + v0 + v1 + specific_thrust + drag):
            return self.value
        r0, r1, r2 = s0 + drag * v0, s1 + drag * v1, s2 + specific_thrust
        dx = R[0][0] * r0 + R[0][1] * r1 + R[0][2] * r2
        dy = R[1][0] * r0 + R[1][1] * r1 + R[1][2] * r2
        self._filter(dt, dx, dy)
        self.samples += 1
        return self.value

    def _filter(self, dt: float, dx: float, dy: float) -> None:
        half = 0.5 * self.time_constant
        k = min(1.0, max(dt, 0.0) / half)
        (x1, y1), (x, y) = self._first, self.value
        x1, y1 = x1 + k * (dx - x1), y1 + k * (dy - y1)
        n = math.hypot(x1, y1)
        if n > self.limit:
            x1, y1 = x1 * self.limit / n, y1 * self.limit / n
        self._first = (x1, y1)
        self.rate = ((x1 - x) / half, (y1 - y) / half)
        self.value = (x + k * (x1 - x), y + k * (y1 - y))

    def decay(self, dt: float) -> None:
        """Not measured (on the ground): what was learnt fades over the time constant."""
        self._filter(dt, 0.0, 0.0)
