"""PX4 profile: modes, arming, offboard and its failsafe, setpoint semantics, EV fusion.

Emulated from PX4-Autopilot (v1.15+/main):
* ``src/modules/mavlink/mavlink_receiver.cpp`` ``handle_message_set_attitude_target``:
  attitude branch if bit 128 clear (yaw feed-forward from body_yaw_rate unless bit 4;
  roll/pitch rates not used), rate branch if bits 1 and 2 clear, evaluated
  independently (type_mask 0 publishes both); every such message is offboard proof of
  life, in any mode; setpoints reach the controllers only in OFFBOARD.
  ``handle_message_vision_position_estimate`` / ``handle_message_odometry`` /
  ``handle_message_att_pos_mocap``: only vision-type odometry reaches EKF2.
* ``src/modules/commander``: arming refused while pre-flight checks fail (no local
  position here), answered TEMPORARILY_REJECTED; OFFBOARD only after the proof of life
  has been seen for more than a second at > 2 Hz (docs ``flight_modes/offboard.md``);
  loss after COM_OF_LOSS_T runs COM_OBL_RC_ACT; without RC a manual fallback is replaced
  by Hold (PX4 PR #26289); auto-disarm COM_DISARM_LAND / COM_DISARM_PRFLT.
* ``src/modules/mc_att_control/AttitudeControl`` gains MC_*_P, MC_YAW_WEIGHT.
Custom mode in HEARTBEAT: main mode in bits 16-23, sub mode in bits 24-31.
"""
from __future__ import annotations

import math

from .autopilot import (MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        MAV_MODE_FLAG_GUIDED_ENABLED, MAV_MODE_FLAG_STABILIZE_ENABLED,
                        AutopilotCore, CoreConfig)
from .land_detector import PX4LandDetector
from .params import ParamStore, px4_params
from .physics import QuadrotorPhysics
from .values import (ATTITUDE_IGNORE, BODY_PITCH_RATE_IGNORE, BODY_ROLL_RATE_IGNORE,
                     BODY_YAW_RATE_IGNORE, THROTTLE_IGNORE, AttitudeTarget, Command, CommandAck,
                     ExternalPose, LandedState, MavResult, PoseSource, Severity)

MAV_AUTOPILOT_PX4 = 12

# (main, sub) PX4 custom modes (px4_custom_mode.h) and their names (as QGC shows them).
POSCTL = (3, 0)
AUTO_TAKEOFF = (4, 2)
AUTO_LOITER = (4, 3)
AUTO_LAND = (4, 6)
OFFBOARD = (6, 0)
MODE_NAMES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", POSCTL: "POSCTL", AUTO_TAKEOFF: "AUTO.TAKEOFF",
              AUTO_LOITER: "AUTO.LOITER", AUTO_LAND: "AUTO.LAND", (5, 0): "ACRO",
              OFFBOARD: "OFFBOARD", (7, 0): "STABILIZED"}
NEEDS_POSITION = (POSCTL, AUTO_LOITER, AUTO_TAKEOFF)

# MAV_ESTIMATOR_TYPE values whose ODOMETRY PX4 routes to vehicle_visual_odometry.
VISION_ESTIMATORS = (0, 1, 2, 3)  # UNKNOWN, NAIVE, VISION, VIO
# ODOMETRY pose frames PX4 accepts: LOCAL_NED, LOCAL_ENU, LOCAL_FRD, LOCAL_FLU.
ODOMETRY_FRAMES = (1, 4, 20, 21)

STREAM_MIN_RATE_GAP = 0.5   # s between setpoints: "> 2 Hz"
STREAM_MIN_DURATION = 1.0   # s of proof of life before OFFBOARD is available
TAKEOFF_ALTITUDE = 2.5      # m, MIS_TAKEOFF_ALT default


class Px4Core(AutopilotCore):
    """PX4-like multicopter autopilot (see the module docstring for what is emulated)."""

    autopilot_type = MAV_AUTOPILOT_PX4

    def __init__(self, physics: QuadrotorPhysics, config: CoreConfig | None = None,
                 sysid: int = 1, compid: int = 1) -> None:
        af = physics.cfg
        tuning = (config or CoreConfig()).tuning
        params = ParamStore(px4_params(*tuning.values(af, (0.1, 0.8), (0.0, 1.0))))
        self.mode = AUTO_LOITER  # PX4 without RC boots into Hold
        self._stream_start = -math.inf
        self._stream_last = -math.inf
        self._offboard_sp: AttitudeTarget | None = None
        self._hold_target: tuple | None = None
        self._hold_yaw = 0.0
        super().__init__(physics, params, config, sysid, compid)
        self._lander = PX4LandDetector(self.params)

    # ---- parameters ---------------------------------------------------------------------
    def _thrust_curve_param(self) -> float:
        return self.params["THR_MDL_FAC"]

    def apply_params(self) -> None:
        p = self.params
        self.att_ctrl.set_gains((p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"]), p["MC_YAW_WEIGHT"])
        self.att_ctrl.rate_limits = tuple(math.radians(p[n]) for n in
                                          ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX"))
        self.mixer.thrust_curve = p["THR_MDL_FAC"]

    def _position_timeout(self) -> float:
        return self.params["EKF2_NOAID_TOUT"]

    def _vision_delay(self) -> float:
        return self.params["EKF2_EV_DELAY"] / 1000.0

    def _land_detector(self, t: float, dt: float) -> bool:
        p = self.phys
        w = self.ahrs.rates
        return self._lander.update(t, self.armed, self._thrust_sp, (p.vx, p.vy, p.vz),
                                   math.hypot(w[0], w[1]))

    def _disarm_delays(self) -> tuple[float, float]:
        return self.params["COM_DISARM_LAND"], self.params["COM_DISARM_PRFLT"]

    # ---- external vision ----------------------------------------------------------------
    def _accepts_pose(self, pose: ExternalPose) -> bool:
        ev_ctrl = int(self.params["EKF2_EV_CTRL"])
        if not ev_ctrl & 3:  # neither horizontal nor vertical position aiding enabled
            return False
        if pose.source == PoseSource.VISION_POSITION_ESTIMATE:
            return True
        if pose.source == PoseSource.ODOMETRY:
            # MOCAP (6) goes to vehicle_mocap_odometry, which EKF2 does not subscribe to.
            return pose.estimator_type in VISION_ESTIMATORS and pose.frame_id in ODOMETRY_FRAMES
        return False  # ATT_POS_MOCAP -> vehicle_mocap_odometry

    # ---- setpoints ----------------------------------------------------------------------
    def _on_attitude_target(self, t: float, sp: AttitudeTarget) -> None:
        mask = sp.type_mask
        attitude = not mask & ATTITUDE_IGNORE
        rates = not mask & BODY_ROLL_RATE_IGNORE and not mask & BODY_PITCH_RATE_IGNORE
        if not (attitude or rates):
            return  # nothing PX4 would publish, so no proof of life either
        if attitude and not any(sp.q):
            return  # zero quaternion: PX4 would normalise into NaN; drop it
        if t - self._stream_last > STREAM_MIN_RATE_GAP:
            self._stream_start = t
        self._stream_last = t
        self._offboard_sp = sp
        if self.mode == OFFBOARD:
            self._apply_offboard(sp)

    def _apply_offboard(self, sp: AttitudeTarget) -> None:
        mask = sp.type_mask
        attitude = not mask & ATTITUDE_IGNORE
        rates = not mask & BODY_ROLL_RATE_IGNORE and not mask & BODY_PITCH_RATE_IGNORE
        thrust = None if mask & THROTTLE_IGNORE else min(1.0, max(0.0, sp.thrust))
        if attitude:
            w, x, y, z = sp.q
            n = math.hypot(w, x, y, z)  # hypot: no overflow for huge components
            if not 1e-6 < n < math.inf:
                return
            q = (w / n, x / n, y / n, z / n)  # AttitudeControl::setAttitudeSetpoint normalises
            yaw_rate = 0.0 if mask & BODY_YAW_RATE_IGNORE else sp.body_rates[2]
            # Yaw-rate feed-forward is about the NED z axis: body components = R^T e3.
            w, x, y, z = q
            self._ff = (2 * (x * z - w * y) * yaw_rate, 2 * (y * z + w * x) * yaw_rate,
                        (1 - 2 * (x * x + y * y)) * yaw_rate)
            self._q_sp = q
        if rates:
            yaw = 0.0 if mask & BODY_YAW_RATE_IGNORE else sp.body_rates[2]
            r = (sp.body_rates[0], sp.body_rates[1], yaw)
            if attitude:
                # Both branches published (PX4 >= 1.15, type_mask 0): the raw rates win
                # until the attitude controller publishes again.
                self._rate_override = r
            else:
                self._q_sp, self._rate_sp = None, r
        if thrust is not None:
            self._thrust_sp = thrust

    def offboard_available(self, t: float) -> bool:
        return (t - self._stream_last <= STREAM_MIN_RATE_GAP
                and self._stream_last - self._stream_start >= STREAM_MIN_DURATION)

    # ---- modes --------------------------------------------------------------------------
    def _enter(self, mode: tuple[int, int], why: str | None = None) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        pos = self.position_estimate()
        self._hold_yaw = self._yaw()
        self._hold_target = self.stopping_point()
        if mode == AUTO_TAKEOFF and pos is not None:
            self._hold_target = (pos[0], pos[1], pos[2] - TAKEOFF_ALTITUDE)
        if mode != OFFBOARD:
            self.pos_ctrl.reset()
        elif self._offboard_sp is not None:
            self._apply_offboard(self._offboard_sp)
        self.say(Severity.INFO if why is None else Severity.WARNING,
                 why or f"Mode {MODE_NAMES[mode]}")

    def _set_mode(self, t: float, cmd: Command) -> CommandAck:
        base = int(cmd.params[0])
        if not base & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandAck(cmd.command, MavResult.UNSUPPORTED, "only custom modes supported")
        sub = cmd.params[2]
        mode = (int(cmd.params[1]), int(sub) if math.isfinite(sub) else 0)
        if mode[0] == 4 and mode[1] == 0:
            mode = AUTO_LOITER
        return self._request_mode(t, cmd.command, mode)

    def _request_mode(self, t: float, command: int, mode: tuple[int, int]) -> CommandAck:
        if mode not in MODE_NAMES or mode not in (POSCTL, AUTO_TAKEOFF, AUTO_LOITER, AUTO_LAND,
                                                  OFFBOARD):
            why = f"Mode {MODE_NAMES.get(mode, mode)} not available (no RC)"
            return CommandAck(command, MavResult.DENIED, why)
        if mode == OFFBOARD and not self.offboard_available(t):
            why = "Switching to Offboard rejected: no setpoints"
            return CommandAck(command, MavResult.TEMPORARILY_REJECTED, why)
        if mode in NEEDS_POSITION and self.position_estimate() is None:
            why = f"{MODE_NAMES[mode]} rejected: no local position"
            return CommandAck(command, MavResult.TEMPORARILY_REJECTED, why)
        if mode == AUTO_TAKEOFF and not self.armed:
            return CommandAck(command, MavResult.TEMPORARILY_REJECTED, "Takeoff denied: disarmed")
        self._enter(mode)
        return CommandAck(command, MavResult.ACCEPTED)

    def _other_command(self, t: float, cmd: Command) -> CommandAck:
        if cmd.command == MAV_CMD_NAV_TAKEOFF:
            return self._request_mode(t, cmd.command, AUTO_TAKEOFF)
        if cmd.command == MAV_CMD_NAV_LAND:
            return self._request_mode(t, cmd.command, AUTO_LAND)
        return CommandAck(cmd.command, MavResult.UNSUPPORTED)

    def _mode_status(self) -> tuple[int, int, str]:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode != OFFBOARD:
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        main, sub = self.mode
        return base, (main << 16) | (sub << 24), MODE_NAMES[self.mode]

    def landed_state(self) -> LandedState:
        if self.detected_landed:
            return LandedState.ON_GROUND
        if self.mode == AUTO_LAND:
            return LandedState.LANDING
        if self.mode == AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    # ---- arming -------------------------------------------------------------------------
    def _prearm_failure(self, t: float) -> str | None:
        if self.position_estimate() is None:
            return "Arming denied: no vision position fused"
        if self.mode == OFFBOARD and not self.offboard_available(t):
            return "Arming denied: no offboard signal"
        return None

    def _arm_refused_result(self) -> MavResult:
        # Commander answers a denied arming transition with TEMPORARILY_REJECTED.
        return MavResult.TEMPORARILY_REJECTED

    def _on_disarm(self) -> None:
        if self.mode in (AUTO_LAND, AUTO_TAKEOFF):
            self._enter(AUTO_LOITER)

    # ---- outer loop ---------------------------------------------------------------------
    def _guidance(self, t: float, dt: float) -> None:
        if self.mode == OFFBOARD:
            if t - self._stream_last > self.params["COM_OF_LOSS_T"]:
                self._offboard_lost()
            else:
                return  # the setpoints drive the inner loops directly
        if not self.armed:
            self._idle_on_ground()
            return
        pos = self.position_estimate()
        if self.mode in NEEDS_POSITION and pos is None:
            self._enter(AUTO_LAND, "Failsafe: position lost, landing")
        hover = self.params["MPC_THR_HOVER"]
        tilt = math.radians(self.params["MPC_TILTMAX_AIR"])
        if self.mode == AUTO_LAND:
            self._hold_target = self._land(dt, self.params["MPC_LAND_SPEED"], self._hold_target,
                                           self._hold_yaw, hover, tilt)
            return
        if self.phys.landed and self.mode != AUTO_TAKEOFF:
            self._idle_on_ground()
            return
        if self._hold_target is None:
            self._hold_target = pos
        self._hold_position(dt, self._hold_target, self._hold_yaw, hover, tilt)
        if self.mode == AUTO_TAKEOFF and pos is not None and abs(pos[2] - self._hold_target[2]) < 0.1:
            self._enter(AUTO_LOITER)

    def _offboard_lost(self) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        if action in (6, 7):
            self.say(Severity.CRITICAL, "Failsafe: offboard lost, " +
                     ("terminating" if action == 6 else "disarming"))
            self.disarm("offboard loss")
            self._enter(AUTO_LOITER)
            return
        if action in (0, 1, 2, 5) and self.position_estimate() is not None:
            self._enter(AUTO_LOITER, "Failsafe: offboard lost, holding")
        else:
            self._enter(AUTO_LAND, "Failsafe: offboard lost, landing")
