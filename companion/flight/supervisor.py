"""The flight-mode state machine, with failsafes. Pure: driven by values and times.

Modes (companion.flight.values.FlightMode)::

    CONNECTING -> PREFLIGHT -> ARMING -> TAKEOFF -> HOVER -> ENTRY -> FOLLOW
                                                        HOLD <-> (any flying mode)
    LAND -> DISARMED;  YIELDED when the autopilot or a pilot takes over.

Failsafes, checked every tick while flying: mocap coasting -> HOLD on the estimate;
estimate lost -> autopilot LAND (our setpoints are no longer trusted); geofence breach
-> HOLD at the nearest point inside the fence. Before arming an unhealthy estimator
refuses the arm. A service that starts and finds the vehicle armed and airborne takes
over in HOLD: it never runs take-off in the air. If the autopilot leaves offboard/guided
by itself (a pilot's switch, its own failsafe) the service YIELDS: it stops asking for
the mode and does not fight; a command re-engages it.

Every transition is recorded with its reason (``transitions``, and the caller logs).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from companion.flight.values import Estimate, FlightMode, Health, Transition, VehicleTelemetry

__all__ = ["Supervisor", "Action", "FLYING"]

FLYING = (FlightMode.TAKEOFF, FlightMode.HOVER, FlightMode.ENTRY, FlightMode.FOLLOW,
          FlightMode.HOLD, FlightMode.LAND)
# Members as module globals for step(), which runs every control tick: looking a member
# up on its enum class costs ~0.1 us each time.
_CONNECTING, _PREFLIGHT, _ARMING = FlightMode.CONNECTING, FlightMode.PREFLIGHT, FlightMode.ARMING
_HOLD, _LAND = FlightMode.HOLD, FlightMode.LAND
_FRESH, _COASTING, _LOST = Health.FRESH, Health.COASTING, Health.LOST


class Action:
    """What the shell must ask of the autopilot (it retries until acknowledged)."""

    START_OFFBOARD = "start_offboard"
    ARM = "arm"
    DISARM = "disarm"
    FORCE_DISARM = "force_disarm"  # the autopilots' override (param2 21196): sitting still on the ground
    AUTOPILOT_LAND = "autopilot_land"


@dataclass
class Supervisor:
    geofence_min: tuple = (-3.0, -3.0, -2.5)
    geofence_max: tuple = (5.0, 5.0, 0.2)
    hold_on_coast: bool = True
    land_on_lost: bool = True
    link_timeout: float = 1.5
    offboard_grace: float = 1.5  # s of setpoint streaming before asking for offboard
    mode: FlightMode = FlightMode.CONNECTING
    transitions: list = field(default_factory=list)
    failsafes: list = field(default_factory=list)
    autopilot_landing: bool = False
    since: float = 0.0  # time of the last transition
    _engaged: bool = False  # we hold offboard control (seen in offboard while flying)

    def go(self, t: float, new: FlightMode, reason: str, failsafe: bool = False) -> Transition | None:
        if new is self.mode:
            return None
        tr = Transition(t, self.mode, new, reason, failsafe)
        self.transitions.append(tr)
        if failsafe:
            self.failsafes.append(reason)
        self.mode = new
        self.since = t
        if new not in FLYING:  # the autopilot's landing is over (or no longer ours to await)
            self.autopilot_landing = False
        return tr

    def inside_fence(self, p) -> bool:
        lo, hi = self.geofence_min, self.geofence_max
        return lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]

    def clamp_to_fence(self, p, margin: float = 0.2) -> tuple:
        return tuple(min(max(x, lo + margin), hi - margin)
                     for x, lo, hi in zip(p, self.geofence_min, self.geofence_max))

    def step(self, t: float, est: Estimate, tel: VehicleTelemetry, want_flight: bool) -> list[str]:
        """Advance the machine; returns the actions the shell should take now."""
        m = self.mode
        actions: list[str] = []
        link_ok = tel.heartbeat_age <= self.link_timeout
        if m is _CONNECTING:
            if link_ok:
                self.go(t, _PREFLIGHT, f"autopilot heartbeat ({tel.mode_name or 'unknown mode'})")
            return actions
        if m is _PREFLIGHT:
            if tel.armed and not tel.landed:
                # Hold where it is, so not before the mocap says where that is (the
                # autopilot flies on meanwhile).
                if est.health is _FRESH:
                    self.go(t, _HOLD, "vehicle already armed and airborne: taking over in hold")
                    self._engaged = False
                    actions.append(Action.START_OFFBOARD)
            elif want_flight and est.health is _FRESH:
                self.go(t, _ARMING, "take-off requested, estimator healthy")
            return actions
        if m is _ARMING:
            if est.health is not _FRESH:
                self.go(t, _PREFLIGHT, f"arming refused: estimator {est.health.value}")
                return actions
            if t - self.since >= self.offboard_grace and not tel.in_offboard:
                actions.append(Action.START_OFFBOARD)
            if tel.in_offboard and not tel.armed:
                actions.append(Action.ARM)
            if tel.in_offboard and tel.armed:
                self._engaged = True
                self.go(t, FlightMode.TAKEOFF, "armed in offboard")
            return actions
        if m in FLYING:
            if self.autopilot_landing:
                if not tel.armed:
                    self.go(t, FlightMode.DISARMED, "autopilot landed and disarmed")
                elif tel.in_offboard:
                    actions.append(Action.AUTOPILOT_LAND)  # not taken yet: ask again
                return actions
            if tel.in_offboard:
                self._engaged = True
            elif self._engaged and tel.armed:
                self.go(t, FlightMode.YIELDED,
                        f"autopilot left offboard ({tel.mode_name}): yielding control", failsafe=True)
                return actions
            elif not self._engaged:
                actions.append(Action.START_OFFBOARD)
            if not tel.armed and t - self.since > 1.0 and self._engaged:
                self.go(t, FlightMode.DISARMED, "vehicle disarmed")
                return actions
            self._failsafes(t, est, actions)
        return actions

    def _failsafes(self, t: float, est: Estimate, actions: list[str]) -> None:
        if est.health is _LOST and self.land_on_lost:
            self.autopilot_landing = True
            actions.append(Action.AUTOPILOT_LAND)
            self.go(t, _LAND, f"estimate lost (no pose for {est.age:.2f} s): autopilot land",
                    failsafe=True)
            return
        if self.mode in (_HOLD, _LAND):
            return
        if est.health is _COASTING and self.hold_on_coast:
            self.go(t, _HOLD, f"mocap coasting ({est.age:.2f} s): hold on the estimate",
                    failsafe=True)
        elif not self.inside_fence(est.position):
            p = ", ".join(f"{c:.2f}" for c in est.position)
            self.go(t, _HOLD, f"geofence breach at [{p}]: hold", failsafe=True)

    def hand_over(self, t: float, why: str) -> None:
        """Give the landing to the autopilot's own LAND mode (it is asked for until the
        autopilot leaves offboard); the machine then only waits for the disarm."""
        self.go(t, FlightMode.LAND, why, failsafe=True)  # no transition if landing already
        self.autopilot_landing = True

    def request(self, t: float, command: str) -> tuple[bool, str]:
        """An operator command (arm/takeoff, follow, hold, land). Returns (accepted, why).
        From YIELDED, land/hold/follow take control back: offboard is asked for again."""
        m = self.mode
        if command in ("land", "hold", "follow"):
            allowed = ((FlightMode.HOVER, FlightMode.HOLD, FlightMode.YIELDED) if command == "follow"
                       else FLYING + (FlightMode.YIELDED,))
            if m not in allowed:
                return False, (f"cannot follow from {m.value}" if command == "follow"
                               else f"not flying ({m.value})")
            new, reply = {"land": (FlightMode.LAND, "landing"),
                          "hold": (FlightMode.HOLD, "holding"),
                          "follow": (FlightMode.ENTRY, "entering the field")}[command]
            self.go(t, new, f"{command} commanded")
            if m is FlightMode.YIELDED:
                self._engaged = False
            return True, reply
        if command in ("arm", "takeoff"):
            if m in (FlightMode.PREFLIGHT, FlightMode.DISARMED):
                self.go(t, FlightMode.PREFLIGHT, f"{command} commanded")
                return True, "taking off when the estimator is healthy"
            return False, f"cannot take off from {m.value}"
        return False, f"unknown command {command!r}"
