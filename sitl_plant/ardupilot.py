"""ArduPilot (Copter) profile: GUIDED / GUIDED_NOGPS attitude targets as ArduCopter takes them.

Emulated from ArduPilot ``ArduCopter/GCS_MAVLink_Copter.cpp``
(``handle_message_set_attitude_target``), ``ArduCopter/mode_guided.cpp`` (``set_angle``,
``angle_control_run``, ``get_timeout_ms``, ``set_attitude_target_provides_thrust``),
``ArduCopter/Parameters.cpp`` (GUID_OPTIONS, GUID_TIMEOUT), and from the behaviour of
ArduCopter 4.7 SITL measured against it:
* targets are used only in GUIDED (4) / GUIDED_NOGPS (20), dropped silently elsewhere;
* THROTTLE_IGNORE, mixed rate-ignore bits, or a quaternion whose norm is off by more than
  1e-3 are rejected: the mode re-initialises (GUIDED: zero-velocity hold; GUIDED_NOGPS:
  level, climb rate 0);
* the quaternion is the target and all three body rates are its feed-forward; with
  ATTITUDE_IGNORE the body rates alone are flown;
* thrust is a climb-rate demand (0.5 = hold; above to WPNAV_SPEED_UP, below to
  WPNAV_SPEED_DN) unless GUID_OPTIONS bit 3 (8): then throttle (-1..1, angle boosted);
* after GUID_TIMEOUT without a target: level at the current heading, climb rate 0;
* positive climb rate / thrust while armed and landed takes off;
* ODOMETRY, VISION_POSITION_ESTIMATE and ATT_POS_MOCAP all feed EKF3 (ExternalNav).
"""
from __future__ import annotations

import math

from .autopilot import (MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        MAV_MODE_FLAG_GUIDED_ENABLED, MAV_MODE_FLAG_STABILIZE_ENABLED,
                        AutopilotCore, CoreConfig)
from .land_detector import ArduCopterLandDetector
from .params import ParamStore, ardupilot_params
from .physics import QuadrotorPhysics
from .values import (ATTITUDE_IGNORE, THROTTLE_IGNORE, AttitudeTarget, Command, CommandAck,
                     ExternalPose, MavResult, Severity)

MAV_AUTOPILOT_ARDUPILOTMEGA = 3

STABILIZE, ALT_HOLD, GUIDED, LOITER, LAND, GUIDED_NOGPS = 0, 2, 4, 5, 9, 20
MODE_NAMES = {STABILIZE: "STABILIZE", ALT_HOLD: "ALT_HOLD", GUIDED: "GUIDED", LOITER: "LOITER",
              LAND: "LAND", GUIDED_NOGPS: "GUIDED_NOGPS"}
NEEDS_POSITION = (GUIDED, LOITER)
QUAT_UNIT_TOLERANCE = 1e-3
LAND_DISARM_DELAY = 1.0  # s: LAND disarms as soon as it has detected touch-down

# Guided sub-states.
_HOLD, _ANGLE, _TIMEOUT, _TAKEOFF = "hold", "angle", "timeout", "takeoff"


class ArduPilotCore(AutopilotCore):
    """ArduCopter-like autopilot (see the module docstring for what is emulated)."""

    autopilot_type = MAV_AUTOPILOT_ARDUPILOTMEGA

    def __init__(self, physics: QuadrotorPhysics, config: CoreConfig | None = None,
                 sysid: int = 1, compid: int = 1) -> None:
        af = physics.cfg
        tuning = (config or CoreConfig()).tuning
        params = ParamStore(ardupilot_params(*tuning.values(af, (0.125, 0.6875), (-1.0, 1.0))))
        self.mode = STABILIZE
        self._sub = _HOLD
        self._target_t = -math.inf
        self._climb = 0.0          # m/s up, or throttle when _use_thrust
        self._use_thrust = False
        self._hold_target: tuple | None = None
        self._hold_yaw = 0.0
        self._level_yaw = 0.0
        self.rejected_targets = 0
        self._rejecting = False
        self._lander = ArduCopterLandDetector()
        super().__init__(physics, params, config, sysid, compid)

    # ---- parameters ---------------------------------------------------------------------
    def _thrust_curve_param(self) -> float:
        return self.params["MOT_THST_EXPO"]

    def apply_params(self) -> None:
        p = self.params
        self.att_ctrl.set_gains((p["ATC_ANG_RLL_P"], p["ATC_ANG_PIT_P"], p["ATC_ANG_YAW_P"]), 1.0)
        self.mixer.thrust_curve = p["MOT_THST_EXPO"]

    ORIGIN_TEXT = "EKF3 IMU0 origin set"  # AP_NavEKF3 on SET_GPS_GLOBAL_ORIGIN
    BOOT_PREARM_TEXT = "PreArm: AHRS: EKF3 still initialising"

    def _land_detector(self, t: float, dt: float) -> bool:
        return self._lander.update(dt, self.armed, self._thrust_sp, self.phys.accel,
                                   self._target_tilt())

    def _disarm_delays(self) -> tuple[float, float]:
        d = self.params["DISARM_DELAY"]
        if d <= 0:
            return -1.0, -1.0
        return (LAND_DISARM_DELAY if self.mode == LAND else d), d

    def _vision_delay(self) -> float:
        return self.params["VISO_DELAY_MS"] / 1000.0

    def _accepts_pose(self, pose: ExternalPose) -> bool:
        # AP_VisualOdom takes all three (VISO_TYPE = MAVLink); ODOMETRY's estimator type unused.
        return int(self.params["VISO_TYPE"]) != 0

    # ---- setpoints ----------------------------------------------------------------------
    def _on_attitude_target(self, t: float, sp: AttitudeTarget) -> None:
        if self.mode not in (GUIDED, GUIDED_NOGPS):
            return  # dropped silently, never acknowledged
        mask = sp.type_mask
        rate_bits = mask & 7
        if mask & THROTTLE_IGNORE or rate_bits not in (0, 7):
            self._reject("Guided: rejected attitude target (type_mask %d)" % mask)
            return
        use_thrust = bool(int(self.params["GUID_OPTIONS"]) & 8)
        if use_thrust:
            climb = min(1.0, max(-1.0, sp.thrust))
        else:
            th = min(1.0, max(0.0, sp.thrust))
            up = self.params["WPNAV_SPEED_UP"] / 100.0
            dn = self.params["WPNAV_SPEED_DN"] / 100.0
            climb = (th - 0.5) * 2.0 * (up if th >= 0.5 else dn)
        rates = (0.0, 0.0, 0.0) if rate_bits == 7 else tuple(sp.body_rates)
        if mask & ATTITUDE_IGNORE:
            self._q_sp, self._rate_sp = None, rates
        else:
            w, x, y, z = sp.q
            n = math.hypot(w, x, y, z)
            if abs(n - 1.0) > QUAT_UNIT_TOLERANCE:
                self._reject(f"Guided: rejected non-unit quaternion |q|={n:.4f}")
                return
            self._q_sp, self._ff = (w / n, x / n, y / n, z / n), rates
        self._sub, self._target_t = _ANGLE, t
        self._climb, self._use_thrust = climb, use_thrust
        self._rejecting = False

    def _reject(self, why: str) -> None:
        # mode_guided.init(true): back to a zero-velocity hold / level, climb 0. Said once
        # per run of rejections, not for each of a 50 Hz stream.
        self.rejected_targets += 1
        if not self._rejecting:
            self.say(Severity.WARNING, why)
            self._rejecting = True
        self._start_hold()

    def _start_hold(self) -> None:
        self._sub = _HOLD
        self._hold_yaw = self._level_yaw = self._yaw()
        self._hold_target = self.stopping_point()  # zero velocity: hold where it stops
        self._climb, self._use_thrust = 0.0, False
        self.pos_ctrl.reset()

    # ---- modes --------------------------------------------------------------------------
    def _set_mode(self, t: float, cmd: Command) -> CommandAck:
        if not int(cmd.params[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandAck(cmd.command, MavResult.UNSUPPORTED)
        return self._request_mode(cmd.command, int(cmd.params[1]))

    def _request_mode(self, command: int, mode: int) -> CommandAck:
        if mode not in MODE_NAMES:
            why = f"Flight mode change failed: mode {mode} not emulated"
            return CommandAck(command, MavResult.FAILED, why)
        if mode in NEEDS_POSITION and self.position_estimate() is None:
            why = f"Flight mode change failed: {MODE_NAMES[mode]} needs position"
            return CommandAck(command, MavResult.FAILED, why)
        if mode != self.mode:
            self.mode = mode
            self._start_hold()
            self.say(Severity.INFO, f"Mode {MODE_NAMES[mode]}")
        return CommandAck(command, MavResult.ACCEPTED)

    def _other_command(self, t: float, cmd: Command) -> CommandAck:
        if cmd.command == MAV_CMD_NAV_TAKEOFF:
            pos = self.position_estimate()
            if self.mode != GUIDED or not self.armed or pos is None or not self.phys.landed:
                return CommandAck(cmd.command, MavResult.FAILED, "Takeoff: not armed in GUIDED")
            alt = cmd.params[6] if cmd.params[6] > 0 else 1.0
            self._sub, self._hold_target = _TAKEOFF, (pos[0], pos[1], pos[2] - alt)
            return CommandAck(cmd.command, MavResult.ACCEPTED)
        if cmd.command == MAV_CMD_NAV_LAND:
            return self._request_mode(cmd.command, LAND)
        return CommandAck(cmd.command, MavResult.UNSUPPORTED)

    def _mode_status(self) -> tuple[int, int, str]:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (GUIDED, GUIDED_NOGPS):
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        return base, self.mode, MODE_NAMES[self.mode]

    # ---- arming -------------------------------------------------------------------------
    def _prearm_failure(self, t: float) -> str | None:
        if self.mode in NEEDS_POSITION and self.position_estimate() is None:
            return "PreArm: Need Position Estimate"
        return None

    def _arm_refused_result(self) -> MavResult:
        return MavResult.FAILED  # AP_Arming failure -> MAV_RESULT_FAILED

    def _on_disarm(self) -> None:
        self._start_hold()

    # ---- outer loop ---------------------------------------------------------------------
    def _guidance(self, t: float, dt: float) -> None:
        if not self.armed:
            self._idle_on_ground()
            return
        p = self.phys
        hover = self.params["MOT_THST_HOVER"]
        tilt = math.radians(self.params["ANGLE_MAX"] / 100.0)
        pos = self.position_estimate()
        if self.mode in NEEDS_POSITION and pos is None:
            self.mode = LAND
            self.say(Severity.WARNING, "EKF failsafe: position lost, LAND")
        if self.mode == LAND:
            self._hold_target = self._land(dt, self.params["LAND_SPEED"] / 100.0,
                                           self._hold_target, self._hold_yaw, hover, tilt)
            return
        if self.mode in (GUIDED, GUIDED_NOGPS):
            self._guided(t, dt, pos, hover, tilt)
            return
        # STABILIZE / ALT_HOLD without RC: sit on the ground, or hold altitude level.
        if p.landed:
            self._idle_on_ground()
        else:
            self._level(dt, 0.0, self._level_yaw, hover)

    def _guided(self, t: float, dt: float, pos, hover: float, tilt: float) -> None:
        p = self.phys
        if self._sub == _ANGLE and t - self._target_t > self.params["GUID_TIMEOUT"]:
            # Timeout: level at the current heading, climb rate 0, thrust mode reverts.
            self._sub, self._level_yaw = _TIMEOUT, self._yaw()
            self._climb, self._use_thrust = 0.0, False
            self.pos_ctrl.reset()
        if self._sub == _ANGLE:
            if p.landed and self._climb <= 0.0:
                self._idle_on_ground()
                return
            if self._use_thrust:
                # set_throttle_out(thrust, apply_angle_boost=true): ArduPilot's
                # get_throttle_boosted divides by cos(lean) clamped to [0.1, 1] and fades
                # the output out between 84 and 90 deg (inverted_factor).
                c = self._tilt_cos()
                boost = min(1.0, max(0.0, 10.0 * c)) / min(1.0, max(c, 0.1))
                self._thrust_sp = min(1.0, max(0.0, self._climb) * boost)
            else:
                self._thrust_sp = self.pos_ctrl.climb_thrust(dt, p.vz, self._climb, hover,
                                                             self._tilt_cos())
            return
        if p.landed and self._sub != _TAKEOFF:
            self._idle_on_ground()
            return
        if self._sub == _TIMEOUT or self.mode == GUIDED_NOGPS or pos is None:
            self._level(dt, 0.0, self._level_yaw, hover)
            return
        # GUIDED hold (entry, rejection) or take-off: position control.
        if self._hold_target is None:
            self._hold_target = pos
        self._hold_position(dt, self._hold_target, self._hold_yaw, hover, tilt)
        if self._sub == _TAKEOFF and abs(pos[2] - self._hold_target[2]) < 0.1:
            self._sub = _HOLD
