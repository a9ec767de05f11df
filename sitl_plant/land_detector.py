"""The autopilots' land detectors: when each reports ON_GROUND (and so may auto-disarm).

Physical contact is not "landed" to an autopilot: both decide from their own signals,
held for a while, and the thrust demand must be at its floor. A companion that keeps a
positive thrust on the ground is never reported landed by ArduPilot, and so is never
disarmed by it; these models let the plant show that.

* ArduCopter (ArduCopter/land_detector.cpp, update_land_detector): land_complete once,
  for LAND_DETECTOR_TRIGGER_SEC 1 s together, the motors are at their lower limit (the
  throttle demand after compensation <= 0, ``limit.throttle_lower``), the 1 Hz-filtered
  earth-frame acceleration is <= LAND_DETECTOR_ACCEL_MAX 1 m/s^2 and no roll/pitch
  target is above 15 deg (LAND_CHECK_LARGE_ANGLE_CD). Positive thrust on the ground
  takes off (clears it). Disarmed: landed.
* PX4 (src/modules/land_detector/MulticopterLandDetector.cpp), without climb-rate
  control (offboard attitude): ground contact = throttle <= MPC_THR_MIN + 0.3 (MPC_THR_HOVER
  - MPC_THR_MIN), |vz| <= LNDMC_Z_VEL_MAX (x2.5 once maybe-landed), |v_xy| <=
  LNDMC_XY_VEL_MAX; maybe landed = throttle <= MPC_MANTHR_MIN + 0.01, xy rotation <=
  LNDMC_ROT_MAX (x2.5 once maybe-landed), and ground contact held; landed = maybe landed
  held. Each stage must hold for LNDMC_TRIG_TIME / 3 to become true and drops at once.
  Disarmed: landed.
"""
from __future__ import annotations

import math

# ArduCopter/land_detector.cpp
AP_TRIGGER_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC
AP_ACCEL_MAX = 1.0  # LAND_DETECTOR_ACCEL_MAX, m/s^2
AP_ACCEL_LPF_HZ = 1.0  # land_accel_ef_filter cut-off
AP_LARGE_ANGLE = math.radians(15.0)  # LAND_CHECK_LARGE_ANGLE_CD 1500


class ArduCopterLandDetector:
    """ArduCopter's land_complete flag; one per vehicle, updated at the control rate."""

    def __init__(self) -> None:
        self.landed = True
        self._held = 0.0  # s the landing conditions have held
        self._accel = (0.0, 0.0, 0.0)  # filtered earth-frame acceleration, m/s^2 (NED)

    def update(self, dt: float, armed: bool, throttle: float, accel_ned, target_tilt: float) -> bool:
        """throttle: the motors' collective demand after compensation (0..1); accel_ned:
        kinematic acceleration (m/s^2, NED, gravity removed); target_tilt: the roll/pitch
        target's tilt (rad). Returns land_complete."""
        a = dt / (dt + 1.0 / (2.0 * math.pi * AP_ACCEL_LPF_HZ))
        self._accel = tuple(f + a * (x - f) for f, x in zip(self._accel, accel_ned))
        if not armed:
            self.landed, self._held = True, 0.0
            return True
        if self.landed:
            if throttle > 0.0:  # positive thrust on the ground: take-off
                self.landed, self._held = False, 0.0
            return self.landed
        still = math.sqrt(sum(x * x for x in self._accel)) <= AP_ACCEL_MAX
        if throttle <= 0.0 and still and target_tilt <= AP_LARGE_ANGLE:
            self._held += dt
            self.landed = self._held >= AP_TRIGGER_S
        else:
            self._held = 0.0
        return self.landed


class _Hysteresis:
    """PX4's systemlib::Hysteresis with a delay only for false -> true."""

    def __init__(self, state: bool) -> None:
        self.state = state
        self._since: float | None = None

    def update(self, t: float, want: bool, delay: float) -> bool:
        if not want:
            self.state, self._since = False, None
        elif not self.state:
            self._since = t if self._since is None else self._since
            self.state = t - self._since >= delay
        return self.state


class PX4LandDetector:
    """PX4's multicopter land detector (ground contact, maybe landed, landed)."""

    def __init__(self, params) -> None:
        self.params = params
        self._contact = _Hysteresis(True)
        self._maybe = _Hysteresis(True)
        self._landed = _Hysteresis(True)

    @property
    def landed(self) -> bool:
        return self._landed.state

    @property
    def ground_contact(self) -> bool:
        return self._contact.state

    def update(self, t: float, armed: bool, throttle: float, v_ned, rates_xy: float) -> bool:
        """throttle: collective demand (0..1); v_ned: velocity estimate (m/s, NED);
        rates_xy: |(p, q)| (rad/s). Returns landed."""
        p = self.params
        delay = p["LNDMC_TRIG_TIME"] / 3.0
        if not armed:
            for h in (self._contact, self._maybe, self._landed):
                h.state, h._since = True, None
            return True
        maybe = self._maybe.state
        thr_min, hover = p["MPC_THR_MIN"], p["MPC_THR_HOVER"]
        vz_max = p["LNDMC_Z_VEL_MAX"] * (2.5 if maybe else 1.0)
        contact = (throttle <= thr_min + (hover - thr_min) * 0.3
                   and abs(v_ned[2]) <= vz_max and math.hypot(v_ned[0], v_ned[1]) <= p["LNDMC_XY_VEL_MAX"])
        self._contact.update(t, contact, delay)
        rot_max = math.radians(p["LNDMC_ROT_MAX"]) * (2.5 if maybe else 1.0)
        maybe_now = (throttle <= p["MPC_MANTHR_MIN"] + 0.01 and rates_xy <= rot_max
                     and self._contact.state)
        self._maybe.update(t, maybe_now, delay)
        return self._landed.update(t, self._maybe.state, delay)
