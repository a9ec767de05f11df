"""Touchdown: when a landing has ended on the ground, and the spool-down after it.

The autopilot's land detector decides only from its own signals and only once the thrust
demand is at its floor (ArduCopter: the throttle demand at 0 for 1 s; PX4: below
MPC_MANTHR_MIN + 0.01 through three stages), so the service must decide touchdown itself
and then bring the thrust to 0; the autopilot then reports ON_GROUND and accepts the
disarm. Touchdown is either of, held for ``hold`` s (a bounce is not a touchdown):

* the autopilot reports ON_GROUND;
* the vehicle is commanded down (the landing's final descent) but its fresh estimate
  stays still: a floor holds it, at whatever height (the floor may be higher or lower
  than the take-off point; the service is not told).

"Still" is judged on the position (which the mocap corrects every frame), not the
estimated velocity: before touchdown is known the estimator's thrust model still
predicts a fall, and its velocity lags the contact by a good part of a second.

Heights are NED z (m, down positive), speeds m/s.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Touchdown:
    still: float = 0.05  # m/s: mean vertical speed over the window that counts as not moving
    hold: float = 0.3  # s the conditions must hold
    spool_s: float = 0.5  # s: thrust ramps from its touchdown value to 0
    t: float | None = None  # time of touchdown (s), None before
    thrust0: float = 0.0  # normalized thrust at touchdown
    position: tuple | None = None  # NED m, the estimate at touchdown
    _since: float | None = None
    _z0: float = 0.0  # height at the start of the current window

    def reset(self) -> None:
        self.t, self.position, self._since = None, None, None

    def update(self, t: float, position, thrust: float, descending: bool,
               autopilot_landed: bool) -> bool:
        """One control tick of a landing; returns whether touchdown has happened.
        position: the estimate (NED, m); thrust: the normalized thrust now (what the
        spool-down starts from); descending: commanded down with a fresh estimate."""
        if self.t is not None:
            return True
        if not (autopilot_landed or descending):
            self._since = None
            return False
        z = position[2]
        if self._since is None or (not autopilot_landed and abs(z - self._z0) > self.still * self.hold):
            self._since, self._z0 = t, z  # (re)start the window: it moved
        if t - self._since >= self.hold:
            self.t, self.thrust0, self.position = t, thrust, tuple(position)
        return self.t is not None

    def thrust(self, t: float) -> float:
        """The spool-down's normalized thrust at t (after touchdown)."""
        if self.t is None:
            raise RuntimeError("no touchdown yet")
        return self.thrust0 * max(0.0, 1.0 - (t - self.t) / self.spool_s)

    def spooled(self, t: float) -> bool:
        return self.t is not None and t - self.t >= self.spool_s
