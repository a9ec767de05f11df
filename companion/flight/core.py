"""FlightCore: one vehicle's pure flight logic, stepped by the shell (or a lockstep sim).

Inputs (each stamped with companion time): mocap poses, autopilot telemetry, IMU
samples, operator commands, field changes. Output per control tick: the setpoint to
stream (or none), the actions to ask of the autopilot, and the tick's log record.
No sockets, clocks or threads: the same code runs under asyncio and in lockstep.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import Config
from companion.flight.adaptation import Adaptation
from companion.flight.control import Gains, SE3Controller, ThrustModel, VehicleModel
from companion.flight.estimator import Estimator, EstimatorParams, PoseVerdict
from companion.flight.guidance import (FieldGuidance, blend_references, hold_reference,
                                trajectory_reference)
from companion.flight.drag import DragEstimator
from companion.flight.hover import HoverThrustEstimator, ThrustCurveChoice
from companion.flight.supervisor import FLYING, Action, Supervisor
from companion.flight.touchdown import Touchdown
from companion.flight.wind import ExternalForce
from companion.flight.trajectory import Polynomial, entry, rest_to_rest
from companion.flight.values import (Estimate, FlightMode, Health, MocapPose, Reference, Setpoint,
                              SetpointForm, TickLog, VehicleTelemetry)
from fields.certification import Limits
from fields.field import Field
from fields.flatness import G0, YawMode
from fields.rotation import quat_to_euler, quat_to_rows

__all__ = ["FlightCore", "TickOutput"]

TOUCHDOWN_SPEED = 0.25  # m/s: final descent once the landing trajectory has ended
LAST_DECIMETRE = 0.1  # m above the ground: ground effect and contact, nothing is learnt
HOVER_SETTLE = 1.0  # s in hover before entering the field on its own
# The longest interval one IMU sample stands for (s): the hover, drag and wind filters
# step by the time since the previous sample, whatever rate the autopilot streams at
# (asked in companion.service.STREAMS; a slow link or the autopilot's own cap may give
# less), and a sample after a pause in the stream (a lost link, a restart) counts as this.
IMU_MAX_DT = 0.2
# Members as module globals for the tick's path: looking a member up on its enum class
# costs ~0.1 us each time.
_CONNECTING, _TAKEOFF, _HOVER = FlightMode.CONNECTING, FlightMode.TAKEOFF, FlightMode.HOVER
_ENTRY, _FOLLOW, _LAND = FlightMode.ENTRY, FlightMode.FOLLOW, FlightMode.LAND
_FRESH = Health.FRESH


@dataclass
class TickOutput:
    setpoint: Setpoint | None
    actions: list
    log: TickLog
    transitions: list = field(default_factory=list)
    notes: tuple = ()  # (kind, text, JSON-ready fields) for the flight log


def limits_of(cfg: Config) -> Limits:
    v = cfg.vehicle
    return Limits(mass=v.mass, inertia=v.inertia, g=G0, max_speed=v.max_speed,
                  max_thrust_to_weight=v.max_thrust_to_weight,
                  max_tilt=math.radians(v.max_tilt_deg), max_body_rate=min(v.max_rate),
                  max_body_accel=v.max_body_accel, max_torque=v.max_torque)


class FlightCore:
    def __init__(self, cfg: Config, field_: Field | None = None) -> None:
        self.cfg = cfg
        v, c, e = cfg.vehicle, cfg.control, cfg.estimator
        self.mass, self.inertia = v.mass, v.inertia
        self.limits = limits_of(cfg)
        self.estimator = Estimator(EstimatorParams(
            mass=v.mass, sigma_position=e.sigma_position, sigma_attitude=e.sigma_attitude,
            accel_noise=e.accel_noise, rate_noise=e.rate_noise, gate_chi2=e.gate_chi2,
            coast_after=e.coast_after, lost_after=e.lost_after, lost_sigma=e.lost_sigma))
        curve = "linear" if v.thrust_curve == "auto" else v.thrust_curve
        self.hover = (ThrustCurveChoice(v.hover_thrust, c.hover_noise, curve) if v.thrust_curve == "auto"
                      else HoverThrustEstimator(v.hover_thrust, curve, c.hover_noise))
        self.drag = DragEstimator(prior=v.drag)
        self.estimator.drag = v.drag
        self.wind = ExternalForce()
        self._notes: list = []
        self.controller = SE3Controller(
            Gains(c.kx, c.kv, c.ki, c.kr),
            VehicleModel(v.mass, math.radians(v.max_tilt_deg), v.max_rate),
            ThrustModel(curve, v.min_thrust, v.max_thrust),
            SetpointForm(c.form), c.feedforward, max(c.lead, 0.0))
        self.adapt = Adaptation(cfg, self.controller)
        f = cfg.failsafe
        self.supervisor = Supervisor(f.geofence_min, f.geofence_max, f.hold_on_coast,
                                     f.land_on_lost, cfg.link.heartbeat_timeout)
        self.yaw = YawMode(cfg.flight.yaw, cfg.flight.yaw_fixed)
        self.field = field_
        self.field_version = 1 if field_ is not None else 0
        self.guidance: FieldGuidance | None = None
        self.telemetry = VehicleTelemetry()
        self.want_flight = cfg.flight.auto_follow
        self.trajectory: Polynomial | None = None
        self.hold_point: tuple | None = None
        self.hold_yaw = 0.0
        self.ground_z: float | None = None
        self.touchdown = Touchdown()
        self._imu_t: float | None = None  # the previous IMU sample's time
        self._reported = 0  # supervisor transitions already handed out with a tick
        self._seen_z: float | None = None  # NED z (m) of the last pose fused
        self.last_t: float | None = None
        self.last_estimate: Estimate | None = None  # the last tick's
        self.last_setpoint: Setpoint | None = None
        self._blend: tuple | None = None  # (guidance of the previous field, start time)
        self._phase: FlightMode | None = None

    def set_autopilot(self, flavour, params: dict | None = None) -> None:
        """The autopilot is known (configured, or from its HEARTBEAT), with the values of
        its ``flavour.attitude_gains`` parameters where they were read (name -> value):
        what the adaptation starts from (companion.flight.adaptation)."""
        self.adapt.set_autopilot(flavour, params)

    # -- inputs ------------------------------------------------------------------------
    def on_pose(self, pose: MocapPose) -> str:
        verdict = self.estimator.add_pose(pose)
        if verdict in (PoseVerdict.FUSED, PoseVerdict.RESET):
            self._seen_z = pose.position[2]
        return verdict

    def on_telemetry(self, tel: VehicleTelemetry) -> None:
        self.telemetry = tel
        self.estimator.set_on_ground(tel.landed or self.touchdown.t is not None)
        if tel.body_rates is not None:
            self.estimator.add_rates(tel.rates_t, tel.body_rates)  # once per ATTITUDE
        self.adapt.on_telemetry(tel)

    def on_imu(self, t: float, accel_body) -> None:
        """Specific force (m/s^2, FRD) from the autopilot's IMU: the thrust path's
        response, and, flying with an unsaturated command off the ground, the hover
        thrust (and curve), the drag and the wind's push.

        The attitude and velocity these take are the last control tick's estimate, not
        one predicted to t: it is at most one control period old, and what it is used
        for hardly moves in one. It rotates the accelerometer's residual (the sample less
        the commanded thrust and the drag, a few 0.1 m/s^2) into NED for the wind, where
        a period's turn (~1 mrad on the limit cycle) is a 1e-3 part of it; the vertical
        sample and R[2, 2] for the hover thrust turn together (a tilt that changes by
        1e-3 of its cosine); and the body velocity for drag and wind changes by the
        acceleration times the period, across the velocity (a 0.2 % change, second order
        in the drag fit, 2 mm/s^2 in the wind). A prediction per sample cost more than
        all the rest of it."""
        last, self._imu_t = self._imu_t, t
        dt = 0.0 if last is None else min(max(t - last, 0.0), IMU_MAX_DT)
        self.adapt.on_specific_force(t, accel_body)
        sp = self.last_setpoint
        c = self.cfg.control
        if (sp is None or self.supervisor.mode not in FLYING or self.telemetry.landed
                or self.touchdown.t is not None):
            self.wind.decay(dt)  # on the ground: no wind force on a vehicle held there
            self.estimator.external = self.wind.value
            return
        if sp.saturated:
            return  # the real thrust is not the commanded one
        est = self.last_estimate  # a tick made sp, so there is one
        if self.supervisor.mode is _LAND and (
                (self.ground_z is not None and est.position[2] > self.ground_z - LAST_DECIMETRE)
                or (self.trajectory is not None and t > self.trajectory.t_end)):
            return  # the ground (here, or any moment now), not the model, carries weight
        s0, s1, s2 = accel_body
        s = (float(s0), float(s1), float(s2))
        R = quat_to_rows(est.q)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        if c.hover_estimation:
            a_z = (r20 * s[0] + r21 * s[1] + r22 * s[2]) + G0
            self.hover.update(dt, sp.thrust, r22, a_z)
            chosen = self.hover.curve  # a ThrustCurveChoice's may change; a fixed one never
            if chosen != self.controller.thrust.curve:
                self.controller.set_thrust_curve(chosen)
                self._notes.append(("thrust_curve", f"thrust curve: {chosen}, from "
                                    f"{self.hover.weighed} samples away from hover",
                                    {"curve": chosen, "samples": self.hover.weighed,
                                     "evidence": self.hover.evidence}))
        v0, v1, v2 = est.velocity
        v_body = (r00 * v0 + r10 * v1 + r20 * v2, r01 * v0 + r11 * v1 + r21 * v2,
                  r02 * v0 + r12 * v1 + r22 * v2)  # R^T v
        if c.drag_estimation:
            self.drag.update(dt, v_body, s)
            self.estimator.drag = self.drag.value
        if c.wind_estimation:
            self.wind.update(dt, R, s, sp.thrust_n / self.mass, v_body, self.drag.value)
            self.estimator.external = self.wind.value

    def command(self, t: float, name: str) -> tuple[bool, str]:
        if name in ("arm", "takeoff", "follow"):
            self.want_flight = True
        return self.supervisor.request(t, name)

    def set_field(self, field_: Field, version: int, blend: float | None = None) -> None:
        """Take a new (validated, certified) field; called between ticks. While following,
        the reference blends from the old field to the new over ``blend`` s (default
        flight.blend_time)."""
        old = self.guidance if self.supervisor.mode is FlightMode.FOLLOW else None
        self.field = field_
        self.field_version = version
        if old is not None:
            t = self.last_t or 0.0
            self._start_follow(self.estimator.estimate(t))
            T = self.cfg.flight.blend_time if blend is None else blend
            if T > 0:
                self._blend = (old, t, T)

    # -- the tick ----------------------------------------------------------------------
    def tick(self, t: float) -> TickOutput:
        dt = 0.0 if self.last_t is None else t - self.last_t
        dt = 0.0 if 0.0 > dt else dt  # max(dt, 0.0)
        self.last_t = t
        est = self.last_estimate = self.estimator.estimate(t)
        tel, sup = self.telemetry, self.supervisor
        if self.ground_z is None and est.health is _FRESH and tel.landed:
            self.ground_z = est.position[2]
        actions = sup.step(t, est, tel, self.want_flight)
        self._phase_logic(t, est, actions)
        mode = sup.mode
        ref = self._reference(t, est, dt)
        hover, drag = self.hover.value, self.drag.value
        controlled = None  # the controller's setpoint, if it made this tick's
        if sup.autopilot_landing or mode is _CONNECTING:
            sp = None  # the autopilot is in charge: our setpoints would not be trusted
        elif mode is _LAND and self.touchdown.t is not None and tel.armed:
            sp = self._spool_down(t, est)
        elif mode in FLYING and ref is not None and tel.armed:
            sp = controlled = self.controller.command(est, ref, hover, dt, drag,
                                                      self.wind.feedforward)
        else:
            sp = self._idle(est)
        self.adapt.command(t, None if tel.landed else controlled, ref, self.wind.value)
        if not tel.armed:
            self.estimator.set_thrust(t, 0.0)
        elif sp is not None:
            self.estimator.set_thrust(t, sp.thrust_n)
        else:  # the autopilot flies (its land): its thrust is about the weight, not our last
            self.estimator.set_thrust(t, self.mass * G0)
        self.last_setpoint = sp
        lead = self.controller.lead.l1
        log = TickLog(t, mode, self.field_version, est, ref, sp,
                      {"hover_thrust": hover, "drag": drag, "wind_x": self.wind.value[0],
                       "wind_y": self.wind.value[1], "lead_forward": lead[0],
                       "lead_lateral": lead[1], "lead_vertical": lead[2]})
        # Every transition since the last tick's: a command between ticks changes the
        # mode too, and its transition is reported with the next tick.
        done, self._reported = self._reported, len(sup.transitions)
        notes = ()
        if self._notes or self.adapt.notes:
            notes = tuple(self._notes) + self.adapt.take_notes()
            self._notes = []
        return TickOutput(sp, actions, log, sup.transitions[done:], notes)

    def model_summary(self) -> dict:
        """What is identified of the vehicle now (name -> number, SI), for the state topic."""
        wx, wy = self.wind.value
        return {**self.adapt.summary(), "drag_1_s": self.drag.value,
                "hover_thrust": self.hover.value, "wind_x_m_s2": wx, "wind_y_m_s2": wy}

    def tracking_report(self) -> dict:
        """What limits tracking now (companion.flight.adaptation.Adaptation.report), with
        the drag and hover-thrust estimates beside it."""
        return {**self.adapt.report(), "drag_1_s": self.drag.value, "hover_thrust": self.hover.value}

    # -- phases ------------------------------------------------------------------------
    def _phase_logic(self, t: float, est: Estimate, actions: list) -> None:
        sup = self.supervisor
        mode = sup.mode
        if mode is _FOLLOW and mode is self._phase:
            return  # following: no phase logic, no phase change (the common tick)
        if mode is _TAKEOFF and self.trajectory is not None and t >= self.trajectory.t_end:
            sup.go(t, _HOVER, "take-off complete")
        elif mode is _HOVER and self.want_flight and self.field is not None and (
                t - sup.since >= HOVER_SETTLE and self.cfg.flight.auto_follow):
            sup.go(t, _ENTRY, "hover settled: entering the field")
        elif mode is _ENTRY and self.trajectory is not None and t >= self.trajectory.t_end:
            sup.go(t, _FOLLOW, "on the field")
        elif mode is _LAND and not sup.autopilot_landing and self.trajectory is not None:
            self._land_end(t, est, actions)
        mode = sup.mode
        if mode is self._phase:
            return
        self._phase = mode
        heading = float(quat_to_euler(np.asarray(est.q))[2])
        if mode is FlightMode.TAKEOFF:
            self.controller.reset()
            self.touchdown.reset()
            p0 = np.array(est.position)
            p1 = p0 + [0.0, 0.0, -self.cfg.flight.takeoff_altitude]
            self.hold_yaw = heading
            self.trajectory = rest_to_rest(t, p0, p1, heading, heading, self.limits,
                                           self.cfg.flight.takeoff_speed)
        elif mode is FlightMode.HOVER:
            self.hold_point = tuple(self.trajectory.sample(t).derivs[0]) if self.trajectory else est.position
            self.hold_yaw = heading
        elif mode is FlightMode.ENTRY:
            self.trajectory = self._entry(t, est, heading)
            if self.trajectory is None:
                sup.go(t, FlightMode.HOLD, "no feasible entry into the field within the "
                                           "vehicle limits: hold", failsafe=True)
        elif mode is FlightMode.FOLLOW:
            self._start_follow(est)
        elif mode is FlightMode.HOLD:
            self.hold_point = sup.clamp_to_fence(est.position)
            self.hold_yaw = heading
        elif mode is FlightMode.LAND and not sup.autopilot_landing:
            p0 = np.array(est.position)
            p1 = np.array([p0[0], p0[1], self._floor() - LAST_DECIMETRE])
            self.trajectory = rest_to_rest(t, p0, p1, heading, heading, self.limits,
                                           self.cfg.flight.land_speed)
            self.hold_yaw = heading

    def _entry(self, t: float, est: Estimate, heading: float) -> Polynomial | None:
        if self.field is None:
            return None
        p0 = self.hold_point or est.position
        return entry(t, p0, heading, self.field, lambda d: self._field_yaw(d, heading),
                     self.limits, self.cfg.flight.entry_point or None)

    def _field_yaw(self, d: np.ndarray, heading: float) -> tuple:
        if self.yaw.kind == "fixed":
            return (self.yaw.psi, 0.0, 0.0)
        from fields.flatness import velocity_yaw

        return tuple(float(x) for x in velocity_yaw(d, heading, self.yaw.min_speed))

    def _start_follow(self, est: Estimate) -> None:
        self._blend = None
        heading = float(quat_to_euler(np.asarray(est.q))[2])
        c = self.cfg.control
        self.guidance = FieldGuidance(self.field, self.yaw, self.mass, self.inertia, G0,
                                      virtual=c.guidance == "virtual", leash=c.virtual_leash)
        self.guidance.start(est, heading)

    def _reference(self, t: float, est: Estimate, dt: float) -> Reference | None:
        mode = self.supervisor.mode
        if self.supervisor.autopilot_landing:
            return None  # the autopilot flies its own: no reference of ours to log
        m, J = self.mass, self.inertia
        if mode is _FOLLOW and self.guidance is not None:
            ref = (self.guidance.reference(est, dt) if self._blend is None
                   else self._follow_reference(t, est, dt))
            if ref is None:
                self.supervisor.go(t, FlightMode.HOLD, "field undefined at the vehicle: hold",
                                   failsafe=True)
                self._phase_logic(t, est, [])
                return hold_reference(self.hold_point, self.hold_yaw, m, J, G0)
            return ref
        if (mode is _TAKEOFF or mode is _ENTRY) and self.trajectory is not None:
            return trajectory_reference(self.trajectory, t, m, J, G0)
        if mode is _LAND and self.trajectory is not None:
            return self._land_reference(t, est)
        if mode in (FlightMode.HOVER, FlightMode.HOLD, FlightMode.YIELDED) and self.hold_point is not None:
            return hold_reference(self.hold_point, self.hold_yaw, m, J, G0)
        if mode in FLYING:
            return hold_reference(est.position, self.hold_yaw, m, J, G0)
        return None

    def _land_reference(self, t: float, est: Estimate) -> Reference:
        """The landing: the planned descent to a decimetre above the take-off ground, then
        a descent at TOUCHDOWN_SPEED until touchdown, wherever the floor is (the service
        is not told the floor it lands on: it may be higher or lower than the take-off
        point). The reference's height never goes below where the mocap last saw the
        vehicle: the descent is the velocity feed-forward, so a floor stops the vehicle
        with the reference on it, never under it (a reference under the floor would
        drive the integral and the thrust into the ground), and a coasting estimate's
        fall through a floor it cannot see is never followed. Coasting, it holds there
        (lost, the autopilot lands)."""
        m, J, tr = self.mass, self.inertia, self.trajectory
        seen = self._seen_z if self._seen_z is not None else est.position[2]
        if est.health is not Health.FRESH:
            p = tr.sample(min(t, tr.t_end)).derivs[0]
            return hold_reference((p[0], p[1], min(p[2], seen)), self.hold_yaw, m, J, G0)
        if t <= tr.t_end:
            ref = trajectory_reference(tr, t, m, J, G0)
            z = min(ref.position[2], est.position[2], seen)  # NED: the highest of them
        else:
            ref = dataclasses.replace(hold_reference(tr.sample(tr.t_end).derivs[0],
                                                     self.hold_yaw, m, J, G0),
                                      velocity=(0.0, 0.0, TOUCHDOWN_SPEED))
            z = min(est.position[2], seen)  # the descent is the velocity reference alone
        return dataclasses.replace(ref, position=(ref.position[0], ref.position[1], z))

    def _follow_reference(self, t: float, est: Estimate, dt: float) -> Reference | None:
        ref = self.guidance.reference(est, dt)
        if self._blend is None:
            return ref
        old, t0, T = self._blend
        ref_old = old.reference(est, dt) if t - t0 < T else None
        if ref is None or ref_old is None:
            self._blend = None  # blend over, or the old field undefined here: the new one
            return ref
        return blend_references(ref_old, ref, t - t0, T, self.mass, self.inertia, G0)

    def _floor(self) -> float:
        """The expected ground height (NED z, m): where the estimate last stood on the
        ground (before the take-off, or at the last touchdown), else the mocap's ground
        plane (z = 0; Motive's calibration puts it on the floor), for a service that took
        over a vehicle already flying."""
        return self.ground_z if self.ground_z is not None else 0.0

    def _land_end(self, t: float, est: Estimate, actions: list) -> None:
        """Our own landing: touchdown, spool-down, then the disarm. The autopilot's disarm
        once it reports ON_GROUND; forced (the autopilot's override) only when the mocap
        shows the vehicle sitting still on the ground for flight.force_disarm_after s."""
        sup, tel = self.supervisor, self.telemetry
        past = t >= self.trajectory.t_end  # descending at TOUCHDOWN_SPEED until a floor
        sp = self.last_setpoint
        if not self.touchdown.update(t, est.position, sp.thrust if sp is not None else 0.0,
                                     past and est.health is Health.FRESH, tel.landed and past):
            return
        if self.touchdown.t == t:
            self.ground_z = self.touchdown.position[2]  # the floor it stands on now
        self.estimator.set_on_ground(True)
        if not tel.armed:
            sup.go(t, FlightMode.DISARMED, "landed and disarmed")
            self.want_flight = False
            return
        if not self.touchdown.spooled(t):
            return
        if tel.landed:
            actions.append(Action.DISARM)
            return
        moved = float(np.linalg.norm(np.subtract(est.position, self.touchdown.position)))
        if (t - self.touchdown.t - self.touchdown.spool_s >= self.cfg.flight.force_disarm_after
                and est.health is Health.FRESH and moved < 0.02):
            actions.append(Action.FORCE_DISARM)

    def _spool_down(self, t: float, est: Estimate) -> Setpoint:
        """After touchdown: level at the current heading, no rates, the thrust ramping to 0."""
        from fields.rotation import euler_to_quat_parts

        heading = float(quat_to_euler(np.asarray(est.q))[2])
        return Setpoint(euler_to_quat_parts(0.0, 0.0, heading, math), (0.0, 0.0, 0.0),
                        self.touchdown.thrust(t), 0.0, self.controller.form)

    def _idle(self, est: Estimate) -> Setpoint:
        """On the ground (or before control): level at the current heading, idle thrust.
        Streaming it is also PX4's proof of life before the switch to offboard."""
        from fields.rotation import euler_to_quat_parts

        heading = float(quat_to_euler(np.asarray(est.q))[2])
        q = euler_to_quat_parts(0.0, 0.0, heading, math)
        u = self.cfg.vehicle.min_thrust if self.telemetry.armed else 0.0
        return Setpoint(q, (0.0, 0.0, 0.0), u, 0.0, self.controller.form)
