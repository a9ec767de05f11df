"""What both emulated flight stacks share: clocks, inner loops, arming, telemetry values.

An :class:`AutopilotCore` is pure: it owns no socket and no clock. It senses the physics
it is attached to (as an IMU + AHRS would), is handed decoded MAVLink inputs as typed
values, and writes motor commands back. A profile (px4.py, ardupilot.py) decides what
the inputs mean: modes, setpoint semantics, which poses are fused, failsafes.

Per call of :meth:`update` (once per physics step) the core runs its outer loop (mode
logic, position control) at ``outer_rate_hz`` and its inner loops (IMU sample and
attitude filter, attitude, rate, mixer) at ``control_rate_hz``, both on the physics
clock.

What the core knows is not the truth (``CoreConfig``): its attitude and body rates are
its own filter's estimate from a noisy, biased IMU (imu.py), and that estimate is what
it flies on and reports; its parameters (hover thrust, thrust curve) are those of a
vehicle before tuning (``Tuning``); its mixer and rate loop are configured for a nominal
airframe (``CoreConfig.model``), not the one flying. Its velocity is the truth (a
vision-aided EKF's velocity, modelled as exact) and its position the fused vision
(estimator.py).
"""
from __future__ import annotations

import abc
import logging
import math
import random
from dataclasses import dataclass

from fields.rotation import euler_to_quat

from .airframe import AirframeConfig
from .control import AttitudeController, Mixer, RateController, RateGains
from .estimator import VisionFusion
from .imu import Ahrs, FilterGains, ImuConfig
from .params import ParamStore
from .physics import QuadrotorPhysics
from .position_control import PositionController
from .values import (AttitudeSetpointEcho, AttitudeTarget, Command, CommandAck, Estimate,
                     ExternalPose, ImuSample, LandedState, MavResult, Severity, StatusText,
                     VehicleStatus, finite)

log = logging.getLogger("sitl_plant.autopilot")

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
ARM_FORCE_MAGIC = 21196  # param2 of ARM_DISARM that overrides checks (PX4 and ArduPilot)

MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class Tuning:
    """How far the autopilot's parameters are from the airframe's truth, as on a vehicle
    before tuning (PX4's hover-thrust estimator and a thrust-stand THR_MDL_FAC, or
    ArduPilot's MOT_HOVER_LEARN, not yet run).

    hover_error: MPC_THR_HOVER / MOT_THST_HOVER = true hover thrust x (1 + hover_error);
    thrust_curve_error: THR_MDL_FAC / MOT_THST_EXPO = true thrust curve + this. Both
    clipped to the parameter's range. ``Tuning.exact()``: a tuned vehicle."""

    hover_error: float = 0.10
    thrust_curve_error: float = -0.15

    @classmethod
    def exact(cls) -> "Tuning":
        return cls(0.0, 0.0)

    def values(self, airframe: AirframeConfig, hover_range: tuple[float, float],
               curve_range: tuple[float, float]) -> tuple[float, float]:
        """(hover thrust, thrust curve) parameter values for this airframe."""
        hover = airframe.hover_thrust * (1.0 + self.hover_error)
        curve = airframe.thrust_curve + self.thrust_curve_error
        return (min(hover_range[1], max(hover_range[0], hover)),
                min(curve_range[1], max(curve_range[0], curve)))


@dataclass(frozen=True)
class CoreConfig:
    """Loop rates (Hz), sensors and what the emulated flight controller is configured with.

    The inner loops (attitude, rate, mixer) run at 250 Hz: slower than PX4's usual rate
    loop (IMU_GYRO_RATEMAX 400 Hz) but, at a 22 rad/s rate-loop bandwidth, the sample
    delay costs under 3 deg of phase, and it keeps a lockstep flight cheap.

    imu / attitude_filter: the sensor errors and the filter the loops fly on (imu.py).
    tuning: the hover-thrust and thrust-curve parameters against the truth.
    model: the airframe the mixer and the rate loop's torque are configured for
    (geometry, motor thrust, inertia); None: the nominal ``AirframeConfig()``, whatever
    airframe flies.
    """

    control_rate_hz: float = 250.0
    outer_rate_hz: float = 50.0
    rate_gains: RateGains = RateGains()
    imu: ImuConfig = ImuConfig()
    attitude_filter: FilterGains = FilterGains()
    tuning: Tuning = Tuning()
    model: AirframeConfig | None = None
    seed: int = 0
    # (name, value) set at boot over the profile's defaults, as an owner's tuning would
    # be; names the profile does not have are ignored (a draw serves both profiles).
    params: tuple = ()
    land_detector: bool = True  # False: a fault, the land detector never fires in flight
    prearm_delay: float = 0.0  # s after boot that the pre-arm checks fail (EKF initialising)


class AutopilotCore(abc.ABC):
    """Shared machinery; see the module docstring. Subclasses implement the hooks."""

    autopilot_type: int = 0  # MAV_AUTOPILOT

    def __init__(self, physics: QuadrotorPhysics, params: ParamStore,
                 config: CoreConfig | None = None, sysid: int = 1, compid: int = 1) -> None:
        self.phys = physics
        self.params = params
        self.cfg = config or CoreConfig()
        self.sysid, self.compid = sysid, compid
        af = physics.cfg
        model = self.cfg.model or AirframeConfig()
        self.att_ctrl = AttitudeController()
        self.rate_ctrl = RateController(self.cfg.rate_gains)
        self.mixer = Mixer(model, self._thrust_curve_param())
        self.pos_ctrl = PositionController(af.gravity)
        self.vision = VisionFusion()
        # One noise stream per vehicle, reproducible from the seed.
        self._rng = random.Random(self.cfg.seed * 1009 + sysid)
        self._ctrl_dt = 1.0 / self.cfg.control_rate_hz
        self._outer_dt = 1.0 / self.cfg.outer_rate_hz
        self._next_ctrl = self._next_outer = physics.t
        self.next_due = physics.t
        self._j = model.inertia
        # Aligned at boot on the truth (as the accelerometer levels it and the vision gives
        # the heading); from then on it runs on the IMU.
        self.ahrs = Ahrs(self.cfg.imu, self.cfg.attitude_filter, self._rng,
                         self.cfg.control_rate_hz, (physics.qw, physics.qx, physics.qy, physics.qz),
                         physics.t)
        self._placements = physics.placements
        self._acc_motion: tuple | None = None  # NED m/s^2 from the velocity estimate
        self._vel_prev: tuple | None = None  # (t, vx, vy, vz) at the last inner step
        self._aided = False  # a position estimate (vision) at the last outer step
        self.armed = False
        self._armed_at = 0.0
        self._has_flown = False
        self._landed_since: float | None = physics.t if physics.landed else None
        self.detected_landed = physics.landed  # the land detector's verdict, not the contact
        # The EKF's global origin (lat, lon deg; alt m): none on a vision-only vehicle
        # until SET_GPS_GLOBAL_ORIGIN gives one.
        self.origin: tuple | None = None
        # Inner-loop demand, written by the profile's guidance: an attitude (with body-rate
        # feed-forward) or, when _q_sp is None, a body-rate setpoint; collective thrust.
        self._q_sp: tuple | None = (physics.qw, physics.qx, physics.qy, physics.qz)
        self._ff = (0.0, 0.0, 0.0)
        self._rate_sp = (0.0, 0.0, 0.0)
        self._rate_override: tuple | None = None
        self._rate_sp_used = (0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self._texts: list[StatusText] = []
        self.rejected_inputs = 0
        self._pose_kinds_refused: set[tuple] = set()
        for name, value in self.cfg.params:
            if name in self.params:
                err = self.params.set(name, value)
                if err is not None:
                    raise ValueError(f"CoreConfig.params: {err}")
        self.apply_params()

    # ---- hooks for the profiles ----------------------------------------------------------
    @abc.abstractmethod
    def _thrust_curve_param(self) -> float: ...

    @abc.abstractmethod
    def apply_params(self) -> None:
        """Push parameter values into the controllers (after start-up or a PARAM_SET)."""

    @abc.abstractmethod
    def _guidance(self, t: float, dt: float) -> None:
        """Outer loop: mode logic and failsafes; sets the inner-loop demand."""

    @abc.abstractmethod
    def _accepts_pose(self, pose: ExternalPose) -> bool:
        """Whether the profile's estimator fuses this kind of pose message."""

    @abc.abstractmethod
    def _on_attitude_target(self, t: float, sp: AttitudeTarget) -> None: ...

    @abc.abstractmethod
    def _set_mode(self, t: float, cmd: Command) -> CommandAck: ...

    @abc.abstractmethod
    def _prearm_failure(self, t: float) -> str | None:
        """Why arming is refused now, or None."""

    @abc.abstractmethod
    def _arm_refused_result(self) -> MavResult: ...

    @abc.abstractmethod
    def _mode_status(self) -> tuple[int, int, str]:
        """(base mode flags without ARMED, custom_mode, human-readable mode name)."""

    @abc.abstractmethod
    def _land_detector(self, t: float, dt: float) -> bool:
        """The profile's land detector, run at the outer-loop rate: landed or not."""

    @abc.abstractmethod
    def _disarm_delays(self) -> tuple[float, float]:
        """(seconds landed after a flight, seconds armed without take-off); < 0 = never."""

    def _other_command(self, t: float, cmd: Command) -> CommandAck:
        return CommandAck(cmd.command, MavResult.UNSUPPORTED)

    def _on_disarm(self) -> None:
        """Profile hook: reset mode state on disarm."""

    # ---- inputs ------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.phys.t

    def set_attitude_target(self, sp: AttitudeTarget) -> None:
        """SET_ATTITUDE_TARGET as decoded by a shell. Non-finite fields are refused."""
        if sp.target_system not in (0, self.sysid) or sp.target_component not in (0, self.compid):
            return
        mask = sp.type_mask
        # Ignored fields may carry NaN (a sender's "not provided"); used ones must be finite.
        ok = ((not sp.attitude_used or finite(*sp.q))
              and all(math.isfinite(r) for r, bit in zip(sp.body_rates, (1, 2, 4))
                      if not mask & bit)
              and (mask & 64 or math.isfinite(sp.thrust)))
        if not ok:
            self.rejected_inputs += 1
            if self.rejected_inputs == 1 or self.rejected_inputs % 100 == 0:
                log.warning("vehicle %d: ignored SET_ATTITUDE_TARGET with non-finite used "
                            "fields (mask %d, q %s, rates %s, thrust %s); %d so far", self.sysid,
                            mask, sp.q, sp.body_rates, sp.thrust, self.rejected_inputs)
            return
        self._on_attitude_target(self.t, sp)

    def external_pose(self, pose: ExternalPose) -> None:
        """An external pose; fused if this profile's estimator takes that message."""
        if not self._accepts_pose(pose) or not finite(*pose.position):
            self.vision.rejected += 1
            kind = (pose.source.name, pose.estimator_type, finite(*pose.position))
            if kind not in self._pose_kinds_refused:  # once per kind: it usually repeats
                self._pose_kinds_refused.add(kind)
                log.warning("vehicle %d: external pose not fused: %s%s", self.sysid,
                            pose.source.name, " with non-finite position" if not kind[2] else
                            f" (estimator type {pose.estimator_type}, frame {pose.frame_id}) is "
                            f"not used by this autopilot's estimator")
            return
        yaw = None
        if finite(*pose.q) and any(pose.q):
            w, x, y, z = pose.q  # Z-Y-X yaw, as fields.rotation.quat_to_euler (scalar here)
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        # Stamped at arrival minus the configured sensor delay (PX4 without a converged
        # TIMESYNC uses the arrival time; EKF2_EV_DELAY / VISO_DELAY_MS then compensate).
        self.vision.fuse(self.t - self._vision_delay(), pose.position, yaw)

    def command(self, cmd: Command) -> CommandAck:
        """COMMAND_LONG/INT (or SET_MODE mapped to DO_SET_MODE); returns the ACK to send."""
        if cmd.target_system not in (0, self.sysid):
            return CommandAck(cmd.command, MavResult.DENIED)
        if not finite(*(p for p in cmd.params if p == p)):
            return CommandAck(cmd.command, MavResult.DENIED, "command with infinite parameter")
        needed = {MAV_CMD_COMPONENT_ARM_DISARM: 1, MAV_CMD_DO_SET_MODE: 2}.get(cmd.command, 0)
        if not finite(*cmd.params[:needed]):
            # NaN means "unset" in MAVLink (MAVSDK fills unused params with it), but arm/disarm
            # and the mode need their values.
            return CommandAck(cmd.command, MavResult.DENIED,
                              f"command {cmd.command}: NaN in params 1-{needed}")
        t = self.t
        if cmd.command == MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(t, cmd)
        if cmd.command == MAV_CMD_DO_SET_MODE:
            return self._set_mode(t, cmd)
        return self._other_command(t, cmd)

    def set_param(self, name: str, value: float) -> str | None:
        err = self.params.set(name, value)
        if err is None:
            self.apply_params()
        return err

    # ---- arming ------------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        """Why arming would be refused now (the pre-arm checks), or None."""
        t = self.phys.t
        if t < self.cfg.prearm_delay:
            return self.BOOT_PREARM_TEXT
        return self._prearm_failure(t)

    BOOT_PREARM_TEXT = "Arming denied: EKF still initialising"

    def _arm_disarm(self, t: float, cmd: Command) -> CommandAck:
        arm = cmd.params[0] > 0.5
        force = abs(cmd.params[1] - ARM_FORCE_MAGIC) < 0.5
        if arm:
            if self.armed:
                return CommandAck(cmd.command, MavResult.ACCEPTED)
            why = None if force else self.prearm_failure()
            if why is not None:
                return CommandAck(cmd.command, self._arm_refused_result(), why)
            self.armed, self._armed_at, self._has_flown = True, t, False
            self.rate_ctrl.reset()
            self.pos_ctrl.reset()
            self.say(Severity.INFO, "Armed")
            return CommandAck(cmd.command, MavResult.ACCEPTED)
        if not self.armed:
            return CommandAck(cmd.command, MavResult.ACCEPTED)
        if not self.detected_landed and not force:
            why = "Disarming denied: not landed"
            return CommandAck(cmd.command, MavResult.DENIED, why)
        self.disarm("commanded")
        return CommandAck(cmd.command, MavResult.ACCEPTED)

    def disarm(self, reason: str) -> None:
        self.armed = False
        self.phys.commands = (0.0, 0.0, 0.0, 0.0)
        self._on_disarm()
        self.say(Severity.INFO, f"Disarmed ({reason})")

    ORIGIN_TEXT = "EKF origin set"

    def set_origin(self, lat: float, lon: float, alt: float) -> bool:
        """SET_GPS_GLOBAL_ORIGIN; out-of-range values are ignored (False)."""
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
            return False
        first = self.origin is None
        self.origin = (lat, lon, alt)
        if first:
            self.say(Severity.INFO, self.ORIGIN_TEXT)
        return True

    def say(self, severity: Severity, text: str) -> None:
        self._texts.append(StatusText(severity, text[:50]))

    # ---- time --------------------------------------------------------------------------
    def update(self) -> None:
        """Run the loops that are due at the physics' current time; call before each step.

        ``next_due`` (plant time, s) lets a stepping loop skip the call when nothing is due.
        """
        t = self.phys.t
        if t + 1e-9 >= self._next_outer:
            self._next_outer = max(self._next_outer + self._outer_dt, t)
            self._aided = self.position_estimate() is not None
            self._landed_bookkeeping(t)
            self._guidance(t, self._outer_dt)
        if t + 1e-9 >= self._next_ctrl:
            self._next_ctrl = max(self._next_ctrl + self._ctrl_dt, t)
            self._inner(self._ctrl_dt)
        self.next_due = min(self._next_outer, self._next_ctrl) - 1e-9

    def _target_tilt(self) -> float:
        """Tilt (rad) of the attitude target; 0 in rate mode (no attitude target)."""
        q = self._q_sp
        if q is None:
            return 0.0
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))))

    def _landed_bookkeeping(self, t: float) -> None:
        if not self.phys.landed and self.armed:
            self._has_flown = True
        landed = self._land_detector(t, self._outer_dt)
        if not self.cfg.land_detector and self.armed and self._has_flown:
            landed = False
        self.detected_landed = landed
        if not landed:
            self._landed_since = None
        elif self._landed_since is None:
            self._landed_since = t
        if self.armed and landed:
            after_flight, preflight = self._disarm_delays()
            if self._has_flown and after_flight >= 0 and t - self._landed_since >= after_flight:
                self.disarm("landed")
            elif (not self._has_flown and preflight >= 0
                  and t - max(self._armed_at, self._landed_since) >= preflight):
                self.disarm("no take-off")

    def _motion_acceleration(self, t: float) -> None:
        """The acceleration the attitude filter takes out of the accelerometer (PX4
        ATT_ACC_COMP): the derivative of the velocity estimate over the last inner-loop
        step (half a step late); none without a position (the accelerometer is then taken
        for gravity alone). Whether there is a position is decided at the outer rate."""
        p = self.phys
        prev = self._vel_prev
        v = (p.t, p.vx, p.vy, p.vz)
        self._vel_prev = v
        if not self._aided or prev is None or v[0] - prev[0] < 1e-6:
            self._acc_motion = None
            return
        h = 1.0 / (v[0] - prev[0])
        self._acc_motion = ((v[1] - prev[1]) * h, (v[2] - prev[2]) * h, (v[3] - prev[3]) * h)

    def _inner(self, dt: float) -> None:
        p = self.phys
        ahrs = self.ahrs
        if p.placements != self._placements:
            self._placements = p.placements  # moved by a scenario: boot-align there
            ahrs.align((p.qw, p.qx, p.qy, p.qz))
        self._motion_acceleration(p.t)
        ahrs.update(p.t, dt, (p.qw, p.qx, p.qy, p.qz), (p.wx, p.wy, p.wz), p.accel,
                    p.cfg.gravity, self._acc_motion,
                    *self.vision.heading(p.t, self._position_timeout()))
        if not self.armed:
            p.commands = (0.0, 0.0, 0.0, 0.0)
            return
        wx, wy, wz = ahrs.rates
        if self._q_sp is not None:
            sp = self.att_ctrl.update(ahrs.q, self._q_sp, self._ff)
        else:
            sp = self._rate_sp
        if self._rate_override is not None:
            sp, self._rate_override = self._rate_override, None
        self._rate_sp_used = sp
        integrate = not p.landed and not self.mixer.saturated
        ax, ay, az = self.rate_ctrl.update((wx, wy, wz), sp, dt, integrate)
        jx, jy, jz = self._j
        # Torque = J alpha + w x J w (cancels the gyroscopic coupling).
        torque = (jx * ax + (jz - jy) * wy * wz, jy * ay + (jx - jz) * wz * wx,
                  jz * az + (jy - jx) * wx * wy)
        p.commands = self.mixer.mix(self._thrust_sp, torque, True)

    # ---- outputs -----------------------------------------------------------------------
    def drain_status_texts(self) -> list[StatusText]:
        out, self._texts = self._texts, []
        return out

    def landed_state(self) -> LandedState:
        if self.detected_landed:
            return LandedState.ON_GROUND
        return LandedState.IN_AIR

    def status(self) -> VehicleStatus:
        base, custom, name = self._mode_status()
        if self.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        return VehicleStatus(self.autopilot_type, base, custom,
                             MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY,
                             self.landed_state(), self.armed, name)

    def position_estimate(self) -> tuple[float, float, float] | None:
        """Local position estimate now (NED, m), or None while it is invalid."""
        p = self.phys
        return self.vision.position(p.t, (p.vx, p.vy, p.vz), self._position_timeout())

    def _position_timeout(self) -> float:
        return 5.0

    def _vision_delay(self) -> float:
        """Delay (s) the estimator assumes between a pose's measurement and its arrival."""
        return 0.0

    def estimate(self) -> Estimate:
        """What the telemetry reports: the attitude filter's attitude and body rates
        (ATTITUDE, ATTITUDE_QUATERNION), the fused position, the velocity estimate."""
        p = self.phys
        pos = self.position_estimate()
        vel = (p.vx, p.vy, p.vz) if pos is not None else None
        return Estimate(p.t, self.ahrs.q, self.ahrs.rates, pos, vel)

    def imu(self) -> ImuSample:
        """The last raw IMU sample (HIGHRES_IMU): specific force and rates in body FRD,
        with the sensor's noise and gyro bias, at its own sample time."""
        a = self.ahrs
        return ImuSample(a.t, a.accel, a.gyro)

    def attitude_target(self) -> AttitudeSetpointEcho:
        """ATTITUDE_TARGET echo of what the controllers are tracking."""
        rates = self._rate_sp_used
        if self._q_sp is not None:
            return AttitudeSetpointEcho(0, tuple(self._q_sp), rates, self._thrust_sp)
        return AttitudeSetpointEcho(128, (1.0, 0.0, 0.0, 0.0), rates, self._thrust_sp)

    # ---- helpers for profiles ----------------------------------------------------------
    def _yaw(self) -> float:
        """Heading (rad) of the attitude estimate."""
        qw, qx, qy, qz = self.ahrs.q
        return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))

    def _tilt_cos(self) -> float:
        """Cosine of the attitude estimate's tilt."""
        _, qx, qy, _ = self.ahrs.q
        return 1 - 2 * (qx * qx + qy * qy)

    def _hold_position(self, dt: float, target, yaw: float, hover: float, tilt_max: float,
                       velocity_ff=(0.0, 0.0, 0.0)) -> None:
        """Position/velocity control to target (NaN axes: velocity only) with the estimate."""
        p = self.phys
        pos = self.position_estimate()
        if pos is None:
            pos = (float("nan"),) * 3
            target = (float("nan"),) * 3
        q, thr = self.pos_ctrl.update(dt, pos, (p.vx, p.vy, p.vz), target, velocity_ff,
                                      yaw, hover, tilt_max)
        self._q_sp, self._ff, self._thrust_sp = q, (0.0, 0.0, 0.0), thr

    def _level(self, dt: float, climb: float, yaw: float, hover: float) -> None:
        """Level at heading yaw (rad) with a climb-rate demand (m/s up) flown on the
        inertial vertical velocity: what both stacks do without a position."""
        p = self.phys
        self._q_sp = tuple(float(v) for v in euler_to_quat(0.0, 0.0, yaw))
        self._ff = (0.0, 0.0, 0.0)
        self._thrust_sp = self.pos_ctrl.climb_thrust(dt, p.vz, climb, hover, self._tilt_cos())

    def _land(self, dt: float, speed: float, target, yaw: float, hover: float,
              tilt_max: float):
        """Descend at speed (m/s) over target's horizontal position (or where it is), or
        level without a position. Returns the horizontal target kept.

        On the ground the motors go to idle, as both autopilots' landing does once its
        first detector stage has fired (PX4 maybe-landed, ArduCopter land_complete_maybe);
        the land detector then sees the thrust at its floor and lands."""
        if self.phys.landed:
            self._idle_on_ground()
            return target
        pos = self.position_estimate()
        if pos is None:
            self._level(dt, -speed, yaw, hover)
            return target
        tgt = target or pos
        self._hold_position(dt, (tgt[0], tgt[1], float("nan")), yaw, hover, tilt_max,
                            (0.0, 0.0, speed))
        return tgt

    def stopping_point(self, decel: float = 3.0):
        """Where the vehicle comes to rest braking at decel m/s^2 horizontally from the
        estimate (PX4 Navigator::calculate_breaking_stop with MPC_ACC_HOR, ArduPilot
        get_stopping_point_xy); None without a position."""
        pos = self.position_estimate()
        if pos is None:
            return None
        p = self.phys
        k = math.hypot(p.vx, p.vy) / (2.0 * decel)
        return (pos[0] + p.vx * k, pos[1] + p.vy * k, pos[2])

    def _idle_on_ground(self) -> None:
        """Armed on the ground with no take-off demanded: level, idle thrust."""
        self._q_sp = tuple(float(v) for v in euler_to_quat(0.0, 0.0, self._yaw()))
        self._ff = (0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self.rate_ctrl.integral = [0.0, 0.0, 0.0]
