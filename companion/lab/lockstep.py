"""Lockstep simulation: the companion's FlightCore and the bundled plant's core stepped
together in one process, no sockets, faster than real time and deterministic.

The plant is the same `sitl_plant.Vehicle` the UDP tests fly; mocap poses are sampled
from its ground truth with noise, latency and jitter as a mocap system would deliver
them (a latency that is not the one the service's config assumes), stamped as the
service's NatNet receiver stamps them, the companion forwards them to the autopilot as
external vision, and every figure is taken from the plant's truth -- never from the
companion's own estimate.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.adapters.natnet import FrameClock
from companion.flight.autopilot import flavour
from companion.config import Config
from companion.flight.core import FlightCore
from companion.flight.values import MocapPose, VehicleTelemetry
from fields.field import Field
from fields.rotation import axis_angle_to_quat, quat_multiply
from sitl_plant.values import AttitudeTarget, Command, ExternalPose, LandedState, PoseSource
from sitl_plant.vehicle import Vehicle

__all__ = ["MocapModel", "LockstepSim", "SimResult"]


@dataclass(frozen=True)
class MocapModel:
    """The mocap as it delivers poses to the service, on the plant's clock.

    rate_hz: frames per second. sigma_position (m per axis) and sigma_attitude (rad per
    axis, a small random rotation): 1-sigma white noise. latency: s from exposure to
    arrival, the truth, which the service does not know (it assumes its config's
    ``mocap.latency``, 5 ms by default); jitter: s, 1 sigma, added to each frame's delay
    (never below zero, never reordering frames). dropouts: (start, end) intervals, s,
    with no frames.

    Each pose reaches the service at its arrival, stamped as
    ``companion.adapters.natnet.NatNetReceiver`` stamps it: the exposure time (Motive's
    timestamp) plus the least delay of the last 2 s (``FrameClock``), minus the config's
    latency. So its stamp is off its exposure by the latency's error and the jitter's
    spread, as on the vehicle.
    """

    rate_hz: float = 120.0
    sigma_position: float = 0.001  # m
    sigma_attitude: float = 0.002  # rad
    latency: float = 0.008  # s
    jitter: float = 0.001  # s
    dropouts: tuple = ()  # (start, end) intervals with no frames


@dataclass
class SimResult:
    t: np.ndarray  # truth sample times, s
    position: np.ndarray  # (N, 3) NED m, truth
    velocity: np.ndarray
    q: np.ndarray
    modes: list  # flight mode per truth sample
    transitions: list
    setpoints: int
    ticks: list = field(default_factory=list)  # TickLog per control tick (if kept)
    hover_thrust: np.ndarray | None = None


class LockstepSim:
    def __init__(self, cfg: Config, field_: Field | None, profile: str = "px4",
                 mocap: MocapModel | None = None, seed: int = 0, start=(0.0, 0.0, 0.0),
                 plant: Vehicle | None = None, keep_ticks: bool = False,
                 telemetry_hz: float = 100.0) -> None:
        self.cfg = cfg
        self.core = FlightCore(cfg, field_)
        self.plant = plant or Vehicle(profile=profile, position=tuple(start))
        # As the service's preflight reads them from the autopilot.
        gains = {n: self.plant.params[n] for n in flavour(profile).attitude_gains
                 if n in self.plant.params}
        self.flavour = flavour(profile).with_gains(gains)
        self.core.set_autopilot(self.flavour, gains)
        # What the service's preflight sets on the autopilot (e.g. ArduPilot's GUID_OPTIONS
        # 8, thrust as thrust): a range keeps the plant's value if inside, else its low end.
        for name, (want, _) in self.flavour.required_params.items():
            have = self.plant.params[name] if name in self.plant.params else None
            if isinstance(want, tuple):
                if have is None or not want[0] <= have <= want[1]:
                    self.plant.set_param(name, want[0])
            elif have != want:
                self.plant.set_param(name, want)
        self.mocap = mocap or MocapModel()
        self.rng = np.random.default_rng(seed)
        self.keep_ticks = keep_ticks
        self.forward_dt = 1.0 / cfg.mocap.forward_hz
        self.tick_dt = 1.0 / cfg.control.rate_hz
        self.telemetry_dt = 1.0 / telemetry_hz  # ATTITUDE and HIGHRES_IMU, as streamed
        self._queue: deque = deque()
        self.setpoints = 0
        self._seq = 0
        self._clock = FrameClock()
        self._last_arrival = -np.inf
        self.stamp_errors: list = []  # s: each pose's stamp minus its exposure time

    def _mocap_frame(self, t: float) -> None:
        if any(a <= t < b for a, b in self.mocap.dropouts):
            return
        tr = self.plant.truth()
        m = self.mocap
        p = np.array(tr.position) + self.rng.normal(0.0, m.sigma_position, 3)
        q = quat_multiply(np.array(tr.q), axis_angle_to_quat(self.rng.normal(0.0, m.sigma_attitude, 3)))
        delay = m.latency + (self.rng.normal(0.0, m.jitter) if m.jitter else 0.0)
        arrival = max(t + max(delay, 0.0), self._last_arrival)  # a stream never reorders
        self._last_arrival = arrival
        # Frames are stamped in arrival order, so the least-delay window sees what the
        # service's receiver would have seen by then.
        stamp = self._clock.arrival(t, arrival) - self.cfg.mocap.latency
        if len(self.stamp_errors) < 100_000:
            self.stamp_errors.append(stamp - t)
        self._seq += 1
        self._queue.append((arrival, MocapPose(stamp, tuple(p), tuple(q), self._seq, True, 0.0,
                                               arrival)))

    def _telemetry(self, t: float) -> VehicleTelemetry:
        tel = self.plant.telemetry()
        st = tel.status
        return VehicleTelemetry(t=t, armed=st.armed, in_offboard=self.flavour.in_offboard(st.custom_mode),
                                landed=st.landed_state == LandedState.ON_GROUND, mode_name=st.mode_name,
                                body_rates=tuple(tel.estimate.rates), rates_t=t, q=tuple(tel.estimate.q), q_t=t,
                                heartbeat_age=0.0)

    def _act(self, action: str) -> None:
        cmd, params = self.flavour.action_command(action)
        self.plant.command(Command(cmd, tuple(float(x) for x in params), target_system=self.plant.sysid))

    def run(self, duration: float, truth_hz: float = 100.0, on_tick=None) -> SimResult:
        """Fly for ``duration`` s; ``on_tick(sim, t)`` may inject commands or fields."""
        dt = 0.001
        plant, core = self.plant, self.core
        next_mocap = next_tick = next_fwd = next_tel = next_truth = plant.t
        ts, pos, vel, qs, modes, hover, ticks = [], [], [], [], [], [], []
        last_pose = None
        n = int(round(duration / dt))
        for _ in range(n):
            t = plant.t
            if t >= next_mocap:
                self._mocap_frame(t)
                next_mocap += 1.0 / self.mocap.rate_hz
            while self._queue and self._queue[0][0] <= t:
                _, pose = self._queue.popleft()
                core.on_pose(pose)
                last_pose = pose
            if last_pose is not None and t >= next_fwd:
                plant.external_pose(ExternalPose(PoseSource.VISION_POSITION_ESTIMATE,
                                                 int(last_pose.t * 1e6), last_pose.position, last_pose.q))
                next_fwd += self.forward_dt
            if t >= next_tel:
                core.on_telemetry(self._telemetry(t))
                core.on_imu(t, plant.imu().accel)
                next_tel += self.telemetry_dt
            if t >= next_tick:
                if on_tick is not None:
                    on_tick(self, t)
                out = core.tick(t)
                for a in out.actions:
                    self._act(a)
                sp = out.setpoint
                if sp is not None:
                    mask, q, rates, thrust = self.flavour.wire(sp, out.log.estimate.q)
                    plant.set_attitude_target(AttitudeTarget(mask, q, rates, thrust,
                                                             int(t * 1000), plant.sysid, 1))
                    self.setpoints += 1
                if self.keep_ticks:
                    ticks.append(out.log)
                next_tick += self.tick_dt
            if t >= next_truth:
                tr = plant.truth()
                ts.append(tr.t)
                pos.append(tr.position)
                vel.append(tr.velocity)
                qs.append(tr.q)
                modes.append(core.supervisor.mode)
                hover.append(core.hover.value)
                next_truth += 1.0 / truth_hz
            plant.step(dt)
        return SimResult(np.array(ts), np.array(pos), np.array(vel), np.array(qs), modes,
                         list(core.supervisor.transitions), self.setpoints, ticks, np.array(hover))
