"""The flight service: the asyncio shell that owns time and I/O around FlightCore.

One instance flies one vehicle. It opens the flight log, the MAVLink link (identifies
the autopilot from its HEARTBEAT, runs the preflight parameter check, asks for the
telemetry streams it needs), the mocap receiver and, when configured, the zenoh bridge;
then runs the control loop at ``control.rate_hz`` on absolute deadlines:

    telemetry -> core.tick(t) -> actions (COMMAND_LONG, retried, off the loop)
                              -> SET_ATTITUDE_TARGET (autopilot-specific encoding)
                              -> flight log, events, systemd status / watchdog

Mocap poses reach the core as they arrive and are forwarded to the autopilot as
external vision at ``mocap.forward_hz``. Field updates and operator commands are taken
between ticks. SIGTERM (``stop`` set) lands or holds per ``flight.on_stop`` and then
closes everything with the logs flushed. Nothing here blocks the loop: certification
runs in a worker thread, commands in tasks.
"""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import json
import logging
import math
import multiprocessing
import os
import selectors
import time
from collections.abc import Coroutine
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from companion.flight.autopilot import Flavour, flavour
from companion.config import Config
from companion.flight.core import FlightCore, limits_of
from companion.flight.guidance import FieldGuidance
from companion.adapters.flightlog import STOPPED
from companion.flight.supervisor import FLYING, Action
from companion.flight.values import Health, MocapPose, Transition
from companion.adapters.lifetime import pool_worker
from companion.adapters.pacing import LoopStats, TickPacer, realtime
from fields.certification import Box, certify
from fields.field import Field
from fields.flatness import YawMode
from fields.paper import EXAMPLES
from fields.spec import SpecError

__all__ = ["CompanionService", "ServiceError", "load_field", "certify_region"]

log = logging.getLogger("flatfield.companion")

EX_CONFIG = 78  # sysexits: a configuration (or vehicle set-up) the service cannot fly with
NEIGHBOUR_PERIOD = 0.2  # s: how often the neighbours' repellers are re-composed
LOOP_REPORT_S = 10.0  # s between the flight log's "loop" events (CPU, rate, jitter, latency)
REISSUE = 1.0  # s: an autopilot action still wanted is asked again after this
BACKOFF_MAX = 8.0  # s: a refused action is asked again after 1, 2, 4, then every 8 s
ORIGIN_WAIT = 1.0  # s for GPS_GLOBAL_ORIGIN after asking (the autopilots answer at once)
MAV_CMD_REQUEST_MESSAGE = 512
MSG_GPS_GLOBAL_ORIGIN = 49
HANDOVER_WAIT = 10.0  # s for the autopilot to take its LAND mode once asked
# How far below the service's priority the certifier runs (a nice increment; under the
# unit's Nice=-10, at nice 0). It shares the service's scheduling group (a session's
# autogroup, a systemd unit's cgroup), where at the service's priority each second it
# certifies would be taken from the control loop's share. Measured on 2 cores beside
# three busy processes, a 200 Hz loop of 25 % of a core while a process of its group
# spun: at nice 0 14 % of its periods missed and 3.0 ms late at the median; at nice 10
# none missed, 0.13 ms (0.11 with no such process).
CERT_NICE = 10
# Exit codes of a stop in flight: 0 the vehicle ended disarmed; the others leave it armed
# with the autopilot landing it, or (worse) not even that. systemd's TimeoutStopSec (60 s)
# covers flight.land_timeout (30 s) + HANDOVER_WAIT.
EXIT_HANDED_OVER = 3
EXIT_LEFT_ARMED = 4
HEARTBEAT_WAIT = 30.0  # s: for the autopilot's first HEARTBEAT at start

# Telemetry the core needs, and the rates it asks for (Hz) with SET_MESSAGE_INTERVAL.
# Body rates and specific force at 50 Hz, not 100: the limit cycle in lockstep tracked
# as well with the same identified lags (PX4 profile radial RMS 2.9 -> 2.8 mm, max 10.5
# -> 10.9 mm; ArduPilot 1.9 -> 1.8 and 5.2 -> 4.8 mm), the hover, drag and wind filters
# step by the samples' own interval (FlightCore.on_imu), and the link carries 100
# messages a second less (HIGHRES_IMU alone at 100 Hz is 7.4 kB/s, more than a 57600
# baud telemetry radio moves). The service's CPU in `bench cpu` at 200 Hz: 1.1 points
# less of a core over three interleaved pairs of runs (-0.7, -3.2, +0.6), within this
# machine's spread between runs.
STREAMS = {30: 50.0,    # ATTITUDE: body rates for the estimator
           31: 50.0,    # ATTITUDE_QUATERNION
           105: 50.0,   # HIGHRES_IMU: specific force for hover-thrust and drag estimates
           245: 5.0,    # EXTENDED_SYS_STATE: landed state
           32: 20.0}    # LOCAL_POSITION_NED: shown in state, not used for control


class ServiceError(RuntimeError):
    """The service cannot start or fly: the message says why (exit code EX_CONFIG)."""


def load_field(spec: str) -> Field:
    """A bundled example by name (``limit_cycle``, ...) or a JSON spec file."""
    import fields

    if spec in EXAMPLES:
        return fields.from_spec(EXAMPLES[spec]())
    try:
        data = json.loads(Path(spec).read_text())
    except OSError as exc:
        raise ServiceError(f"field.spec: cannot read {spec}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ServiceError(f"field.spec: {spec} is not JSON: {exc}") from None
    try:
        return fields.from_spec(data)
    except SpecError as exc:
        raise ServiceError(f"field.spec: {spec}: {exc}") from None


def _xyz(v) -> str:
    """A position for the log: its components to the centimetre."""
    return ", ".join(f"{x:.2f}" for x in v)


def certify_region(cfg: Config) -> Box:
    """Where a field must be feasible: the configured certification box."""
    return Box(tuple(cfg.field.region_min), tuple(cfg.field.region_max), step=0.1)


def event_loop() -> asyncio.AbstractEventLoop:
    """The service's event loop: asyncio's selector loop on select(2), whose timeout is in
    microseconds. On epoll (asyncio's default on Linux) the timeout is in whole
    milliseconds, rounded up, so a control tick woken by it starts up to 1 ms late, and
    waking early to poll for the rest costs a spinning core. select's limit (descriptors
    below 1024) is far above the service's dozen sockets and files."""
    return asyncio.SelectorEventLoop(selectors.SelectSelector())


def run_service(main: Coroutine):
    """Run ``main`` to completion on a fresh :func:`event_loop` (as asyncio.run)."""
    with asyncio.Runner(loop_factory=event_loop) as runner:
        return runner.run(main)


class CompanionService:
    """One vehicle's service. ``await run(stop)`` returns the exit code."""

    def __init__(self, cfg: Config, *, field_: Field | None = None, notifier=None,
                 clock=time.monotonic) -> None:
        self.cfg = cfg
        self.clock = clock
        self.field = field_
        self.notifier = notifier
        self.core: FlightCore | None = None
        self.link = None
        self.mocap = None
        self.bridge = None
        self.flightlog = None
        self.flavour: Flavour | None = None
        self.stats = LoopStats()
        self.field_version = 1
        self.field_rejections = 0
        self._pending_fields: deque = deque()
        self._inbox: deque = deque(maxlen=1000)  # (kind, measurement) awaiting the next tick
        self._tasks: set[asyncio.Task] = set()
        self._last_pose: MocapPose | None = None
        self.pacer = TickPacer(cfg.control.rate_hz, self.stats, spin=cfg.control.spin_ms * 1e-3,
                               clock=clock)
        self._forwarded_seq: int | None = None
        self._boot = clock()
        self._next_state = 0.0
        self._next_report = 0.0  # the first report only marks its start
        self._latency_seq: int | None = None
        self._touchdown_seen: float | None = None
        self._ready = False
        self._composing = False
        self._state_seq = 0
        self._next_neighbours = 0.0
        self._active_spec: dict | None = None  # as the ground station set it
        self._effective_spec: dict | None = None  # plus the neighbours' repellers
        self._cert_pool: ProcessPoolExecutor | None = None
        self._inflight: set[str] = set()
        self._issued: dict[str, float] = {}
        self._backoff: dict[str, float] = {}  # action -> s before asking again (refused)
        self._refusal: dict[str, str] = {}  # action -> the last refusal logged
        self._prearm_ok: bool | None = None

    # -- start-up ---------------------------------------------------------------------
    async def _open(self) -> None:
        from companion.adapters.flightlog import FlightLog
        from companion.adapters.link import MavlinkLink
        from companion.adapters.preflight import preflight

        cfg = self.cfg
        if self.field is None:
            self.field = load_field(cfg.field.spec)
        cert = await asyncio.to_thread(certify, self.field, certify_region(cfg), limits_of(cfg))
        if not cert.feasible:
            raise ServiceError(f"field.spec {cfg.field.spec!r} is not flyable in the geofence: "
                               f"{cert.reason}")
        self.flightlog = FlightLog(Path(cfg.log.dir), cfg.vehicle.id, cfg.log.keep_flights)
        log.info("flight log in %s", self.flightlog.path)
        self.core = FlightCore(cfg, self.field)
        if self.flightlog.previous_unclean and self.core.want_flight:
            # systemd restarts a killed service; if the autopilot has landed the vehicle
            # meanwhile, taking off again by itself would surprise everyone near it.
            self.core.want_flight = False
            text = ("the previous run ended without an orderly stop (killed, crashed or "
                    "power lost): no take-off without a command")
            log.warning("%s", text)
            self.flightlog.event(self.clock(), "start", text, auto_follow=False)
        self._active_spec = self._effective_spec = self.field.to_spec()
        self.link = MavlinkLink(cfg.link, clock=self.clock, tlog=self.flightlog.tlog)
        self.link.on_imu = self._on_imu
        self.link.on_status_text = self._on_status_text
        await self.link.open()
        self._status("waiting for the autopilot")
        try:
            autopilot = await self.link.wait_heartbeat(HEARTBEAT_WAIT)
        except asyncio.TimeoutError:
            raise ServiceError(f"link.url {cfg.link.url}: no HEARTBEAT from system "
                               f"{cfg.link.system_id} within {HEARTBEAT_WAIT:.0f} s") from None
        name = cfg.link.autopilot if cfg.link.autopilot != "auto" else autopilot
        try:
            self.flavour = flavour(name)
        except ValueError as exc:
            raise ServiceError(f"link.autopilot: {exc}") from None
        self.core.set_autopilot(self.flavour)
        log.info("autopilot: %s (system %d)", self.flavour.name, cfg.link.system_id)
        problems = await preflight(self.link, self.flavour, cfg.link.set_params)
        if problems:
            raise ServiceError("preflight: " + "; ".join(problems))
        # The attitude gains the owner tuned seed the attitude response (unread: a
        # middling prior, left to the data).
        gains = {name: await self.link.param_get(name) for name in self.flavour.attitude_gains}
        gains = {k: v for k, v in gains.items() if v is not None}
        self.flavour = self.flavour.with_gains(gains)  # PX4: our rates folded in with them
        self.core.set_autopilot(self.flavour, gains)
        log.info("attitude response prior: %s", "; ".join(
            f"{m.axis} lag {m.lag * 1000:.0f} ms" for m in self.core.adapt.attitude.models))
        for msg_id, hz in STREAMS.items():
            self._spawn(self.link.set_message_interval(msg_id, hz))
        self._spawn(self._ensure_origin())
        await self._open_mocap()
        if cfg.zenoh.enabled:
            await self._open_bridge()
        self.flightlog.event(self.clock(), "start", "service started",
                             autopilot=self.flavour.name, field_version=self.field_version)

    async def _ensure_origin(self) -> None:
        """A vision-only vehicle has no global origin (no GPS): neither EKF2 nor EKF3
        uses the forwarded mocap position without one. Ask for GPS_GLOBAL_ORIGIN; if none
        comes within ORIGIN_WAIT, set the arena's (link.origin) and check it is echoed."""
        await self.link.command_long(MAV_CMD_REQUEST_MESSAGE, (MSG_GPS_GLOBAL_ORIGIN,))
        for _ in range(2):
            t_end = self.clock() + ORIGIN_WAIT
            while self.link.origin is None and self.clock() < t_end:
                await asyncio.sleep(0.05)
            if self.link.origin is not None:
                break
            lat, lon, alt = self.cfg.link.origin
            log.info("no EKF origin from the autopilot: setting link.origin %.7f, %.7f, %.1f m",
                     lat, lon, alt)
            self.link.send_gps_global_origin(lat, lon, alt)
            await self.link.command_long(MAV_CMD_REQUEST_MESSAGE, (MSG_GPS_GLOBAL_ORIGIN,))
        origin = self.link.origin
        if origin is None:
            log.warning("the autopilot has not confirmed an EKF origin (GPS_GLOBAL_ORIGIN)")
        self.flightlog.event(self.clock(), "origin",
                             "EKF origin " + (f"{origin[0]:.7f}, {origin[1]:.7f}, {origin[2]:.1f} m"
                                              if origin else "not confirmed"), origin=origin)

    async def _open_mocap(self) -> None:
        if self.cfg.mocap.source == "natnet":
            from companion.adapters.natnet import NatNetReceiver

            self.mocap = NatNetReceiver(self.cfg.mocap, self._on_pose, clock=self.clock)
        else:
            from companion.adapters.zenoh_pose import ZenohPoseReceiver

            self.mocap = ZenohPoseReceiver(self.cfg.zenoh, self.cfg.mocap, self.cfg.vehicle.id,
                                           self._on_pose, clock=self.clock)
        await self.mocap.start()

    async def _open_bridge(self) -> None:
        import functools

        from companion.adapters.bridge import ActiveField, VehicleBridge, validate_field_update

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        check = functools.partial(validate_field_update, limits=limits_of(cfg),
                                  default_region=certify_region(cfg), default_yaw=cfg.flight.yaw)

        # Certification is numpy-heavy Python (tens to hundreds of ms): in a thread it
        # would hold the GIL long enough to starve the control loop and the mocap socket
        # (measured: a 150 ms pose gap, a coasting failsafe, on a loaded 2-core machine),
        # so it runs in a process of its own, below the service's priority (CERT_NICE);
        # only compiling the accepted field's code (a few ms) is left to the bridge's
        # thread, so the loop never compiles. It ends with the service, a SIGKILL
        # included (adapters.lifetime; forked by the loop's thread, which lives as long).
        self._cert_pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                              initializer=pool_worker,
                                              initargs=(os.getpid(), CERT_NICE))
        await loop.run_in_executor(self._cert_pool, check, b"{}")  # start it now, not mid-flight

        def validate(payload: bytes):  # bridge worker thread
            decision = self._cert_pool.submit(check, payload).result()
            if decision.accepted and decision.update is not None:
                FieldGuidance.prepare(decision.update.field)  # not on the control loop
            else:
                loop.call_soon_threadsafe(self._rejected, decision.reason)
            return decision

        def on_field(update) -> None:  # bridge worker thread: hand over to the loop
            loop.call_soon_threadsafe(self._pending_fields.append, update)

        def on_command(name: str) -> tuple[bool, str]:  # bridge worker thread
            return asyncio.run_coroutine_threadsafe(self._command_async(name), loop).result(5.0)

        self.bridge = VehicleBridge(cfg.zenoh, cfg.vehicle.id, validate=validate,
                                    on_command=on_command, on_field=on_field,
                                    active=ActiveField(1, self._active_spec, cfg.flight.yaw))
        await asyncio.to_thread(self.bridge.start)
        log.info("zenoh: flatfield/%s/* (mode %s)", cfg.vehicle.id, cfg.zenoh.mode)

    def _rejected(self, reason: str) -> None:
        self.field_rejections += 1
        log.warning("field update rejected: %s", reason)
        self.flightlog.event(self.clock(), "field_rejected", reason)

    async def _command_async(self, name: str) -> tuple[bool, str]:
        return self.command(name)

    # -- inputs (called on the loop) ----------------------------------------------------
    # Measurements are queued as they arrive and fused at the start of the next tick, so a
    # fusion never lands on a timer tick's deadline. A pose starts that tick itself
    # (_loop): the setpoint that uses it leaves within the fusion and the tick's compute
    # of its arrival, instead of up to a control period later.
    def _on_pose(self, pose: MocapPose) -> None:
        self._inbox.append(("pose", pose))
        self.pacer.pose_arrived(pose.t_arrival)

    def _on_imu(self, t: float, accel_body) -> None:
        self._inbox.append(("imu", (t, accel_body)))

    def _fuse_inbox(self) -> None:
        core, inbox = self.core, self._inbox
        while inbox:
            kind, item = inbox.popleft()
            if kind == "pose":
                verdict = core.on_pose(item)
                if verdict in ("fused", "reset"):
                    self._last_pose = item
                if verdict == "reset":  # rare, and what a flight's review looks for
                    self.flightlog.event(item.t, "estimator", "estimator re-initialised on "
                                         "the mocap: a run of consistent outliers",
                                         position=item.position)
                    log.warning("estimator re-initialised on the mocap at [%s]",
                                _xyz(item.position))
            else:
                core.on_imu(*item)

    def _on_status_text(self, severity: int, text: str) -> None:
        log.info("autopilot: %s", text)
        self.flightlog.event(self.clock(), "autopilot", text, severity=severity)

    def command(self, name: str) -> tuple[bool, str]:
        ok, why = self.core.command(self.clock(), name)
        self.flightlog.event(self.clock(), "command", f"{name}: {why}", accepted=ok)
        return ok, why

    # -- the loop ------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> int:
        try:
            await self._open()
        except ServiceError as exc:
            log.error("%s", exc)
            await self._close()
            return EX_CONFIG
        # What start-up built (modules, the field, the certification) lives as long as the
        # service: kept out of the collector's generations, a full collection walks only
        # what flying allocates and no longer lands a pause of milliseconds on a tick.
        # Flying makes little cyclic garbage (a tick's values are freed by their counts),
        # so the collector runs after 20000 net allocations instead of 700 (measured:
        # bench cpu at 200 Hz 16.9 -> 14.8 % with the freeze, about 1 % less with this).
        gc.freeze()
        gc.set_threshold(20000, 20, 20)
        try:
            priority = self.cfg.control.realtime_priority
            with realtime(priority) as (granted, how):
                (log.warning if priority and not granted else log.info)("control loop: %s", how)
                self.flightlog.event(self.clock(), "scheduler", f"control loop: {how}",
                                     realtime=granted)
                await self._loop(stop)
                code = await self._orderly_stop() if self.core.supervisor.mode in FLYING else 0
        finally:
            await self._close()
        return code

    async def _loop(self, stop: asyncio.Event, until=None) -> None:
        """Ticks when the pacer starts them (adapters.pacing.TickPacer: each pose's arrival
        and a timer on absolute deadlines), each followed by the neighbours' refresh and
        the forwarding of the pose to the autopilot when those are due."""
        pacer = self.pacer
        fwd_period = 1.0 / self.cfg.mocap.forward_hz
        next_fwd = self.clock()
        while not stop.is_set() and (until is None or not until()):
            start = await pacer.next()
            self._tick(start)
            if self._neighbours_due(start):
                self._spawn(self._refresh_neighbours())
            if start >= next_fwd:
                self._forward_pose()
                next_fwd = max(next_fwd + fwd_period, start)
            self.stats.compute.append(self.clock() - start)

    def _tick(self, t: float) -> None:
        core = self.core
        while self._pending_fields:
            up = self._pending_fields.popleft()  # a bridge FieldUpdate, certified
            if up.yaw is not None:
                core.yaw = YawMode(up.yaw, self.cfg.flight.yaw_fixed)
            core.set_field(up.field, up.version)
            self.field_version = up.version
            self._active_spec = self._effective_spec = up.spec
            self.flightlog.event(t, "field", f"field v{up.version} active", version=up.version,
                                 spec=up.spec, certified=up.certified.to_dict())
            log.info("field v%d active (%s)", up.version, up.certified.summary())
        self._fuse_inbox()
        core.on_telemetry(self.link.telemetry)
        out = core.tick(t)
        td = core.touchdown
        if td.t is not None and td.t != self._touchdown_seen:
            self._touchdown_seen = td.t
            self.flightlog.event(td.t, "touchdown", "touchdown: spooling down, then the disarm",
                                 position=td.position, thrust=td.thrust0)
            log.info("touchdown at [%s]: spooling down", _xyz(td.position))
        self._watch_prearm()
        for action in out.actions:
            # The supervisor asks for an action on every tick until it sees the result;
            # one COMMAND_LONG exchange (with its retries) at a time, re-asked once a
            # second after it ended, or later with backoff after a refusal.
            wait = self._backoff.get(action, REISSUE)
            if action in self._inflight or t - self._issued.get(action, -math.inf) < wait:
                continue
            if action == Action.ARM and self._prearm_ok is False:
                continue  # the autopilot says it would refuse: wait for its pre-arm state
            self._inflight.add(action)
            self._issued[action] = t
            cmd, params = self.flavour.action_command(action)
            self._spawn(self._command(action, cmd, params))
        sp = out.setpoint
        if sp is not None:
            mask, q, rates, thrust = self.flavour.wire(sp, out.log.estimate.q)
            self.link.send_attitude_target(mask, q, rates, thrust, self._boot_ms(t))
            self.stats.setpoints += 1
            pose = self._last_pose
            if pose is not None and pose.seq != self._latency_seq:
                # Mocap arrival to the first setpoint that used it.
                self._latency_seq = pose.seq
                self.stats.pose_to_setpoint.append(self.clock() - pose.t_arrival)
                self.stats.poses_used += 1
        self.stats.ticks += 1
        if not self._ready and out.log.estimate.health is Health.FRESH:
            # Link and mocap are open since start-up; ready once the estimate is too.
            self._ready = True
            if self.notifier is not None:
                self.notifier.ready(f"{core.supervisor.mode.value}: link, mocap and estimator up")
        self.flightlog.tick(out.log)
        if self.bridge is not None and t >= self._next_state:
            self._next_state = max(self._next_state + 1.0 / self.cfg.zenoh.state_hz, t)
            self.bridge.publish_state(self._state(out.log))
        for tr in out.transitions:
            self._transition(tr)
        for kind, text, data in out.notes:
            log.info("%s", text)
            self.flightlog.event(t, kind, text, **data)
        if t >= self._next_report:
            self._next_report = t + LOOP_REPORT_S
            figures = self.stats.report(t)
            if figures is not None:
                self.flightlog.event(t, "loop", "loop: cpu {cpu_pct:.1f} %, {rate_hz:.1f} Hz, "
                                     "jitter p99 {jitter_p99_ms:.2f} ms, pose to setpoint p99 "
                                     "{latency_p99_ms:.2f} ms".format(**figures), **figures)
            track = core.tracking_report()
            if track["ticks"]:
                track["latency_p50_ms"] = (figures or {}).get("latency_p50_ms")
                lag = track["lag_s"]
                self.flightlog.event(
                    t, "tracking", f"tracking: limit {track['limit']}; attitude lag "
                    f"{lag['forward'] * 1000:.0f}/{lag['lateral'] * 1000:.0f} ms, wind "
                    f"{track.get('wind_m_s2', 0.0):.2f} m/s^2 (gusts {track.get('gusts_m_s2', 0.0):.2f}), "
                    f"saturated {track['saturated_pct']:.1f} %", **track)
        if self.notifier is not None:
            self.notifier.watchdog()

    def _neighbours_due(self, t: float) -> bool:
        if (self.bridge is None or self.cfg.zenoh.neighbour_radius <= 0 or self._composing
                or t < self._next_neighbours):
            return False
        self._next_neighbours = t + NEIGHBOUR_PERIOD
        return True

    async def _refresh_neighbours(self) -> None:
        """Fleet awareness: the active field plus a repeller around each neighbour heard
        on zenoh (companion.adapters.bridge.neighbour_field), re-composed at NEIGHBOUR_PERIOD and
        handed over like a field update (blended), when it changed. Built and compiled
        in a thread; the active field's version stays what the ground station set."""
        from companion.adapters.bridge import neighbour_field
        import fields

        self._composing = True
        try:
            est = self.core.estimator.estimate(self.clock())
            z = self.cfg.zenoh
            spec = neighbour_field(self._active_spec, self.bridge.neighbours(), z.neighbour_radius,
                                   amplitude=z.neighbour_amplitude, position=est.position)
            if spec == self._effective_spec:
                return

            field_ = await asyncio.to_thread(lambda: FieldGuidance.prepare(fields.from_spec(spec)))
            self.core.set_field(field_, self.field_version, blend=NEIGHBOUR_PERIOD)
            self._effective_spec = spec
            log.info("neighbours: field re-composed with %d neighbour(s) within %.1f m",
                     sum(t.get("type") == "repeller" for t in spec.get("terms", ()))
                     - sum(t.get("type") == "repeller" for t in self._active_spec.get("terms", ())),
                     4 * self.cfg.zenoh.neighbour_radius)
        finally:
            self._composing = False

    def _forward_pose(self) -> None:
        pose = self._last_pose
        kind = self.cfg.mocap.forward
        if pose is None or kind == "none" or pose.seq == self._forwarded_seq:
            return
        self._forwarded_seq = pose.seq
        self.link.send_vision(pose, kind)

    def _transition(self, tr: Transition) -> None:
        text = f"{tr.old.value} -> {tr.new.value}: {tr.reason}"
        (log.warning if tr.failsafe else log.info)("mode %s", text)
        self.flightlog.event(tr.t, "transition", text, old=tr.old.value, new=tr.new.value,
                             reason=tr.reason, failsafe=tr.failsafe)
        if self.bridge is not None:
            self.bridge.event("failsafe" if tr.failsafe else "mode", text)
        self._status(f"{tr.new.value}: {tr.reason}")

    async def _command(self, action: str, cmd: int, params: tuple) -> None:
        try:
            res = await self.link.command_long(cmd, params)
        finally:
            self._inflight.discard(action)
            self._issued[action] = self.clock()
        text = f"{action}: " + ("accepted" if res.ok else f"not accepted ({res.result}, {res.text})")
        if res.ok:
            self._backoff.pop(action, None)
            self._refusal.pop(action, None)
            log.info("command %s", text)
        else:
            self._backoff[action] = min(2.0 * self._backoff.get(action, REISSUE / 2), BACKOFF_MAX)
            # Once per change of reason, not once per retry.
            (log.debug if self._refusal.get(action) == res.text else log.warning)(
                "command %s; asking again in %g s", text, self._backoff[action])
            self._refusal[action] = res.text
        self.flightlog.event(self.clock(), "command", text, accepted=res.ok)

    def _watch_prearm(self) -> None:
        """The autopilot's pre-arm state (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK health,
        when it reports one): an arm is not asked while it fails, and at once when it
        passes."""
        ok = self.link.prearm_ok
        if ok == self._prearm_ok:
            return
        if ok is not None:
            log.info("autopilot pre-arm checks %s", "pass" if ok else "fail: waiting to arm")
            self.flightlog.event(self.clock(), "prearm", "pass" if ok else "fail", ok=ok)
        if ok:
            self._backoff.pop(Action.ARM, None)
            self._issued.pop(Action.ARM, None)
        self._prearm_ok = ok

    async def _orderly_stop(self) -> int:
        """SIGTERM in flight: land (or hold) as configured, then let go; the exit code.

        A landing that has not ended disarmed within flight.land_timeout hands the
        vehicle to the autopilot's own LAND mode: the service exits only once the vehicle
        is disarmed (0) or the autopilot has taken LAND (EXIT_HANDED_OVER); if it never
        does, EXIT_LEFT_ARMED, loudly."""
        t = self.clock()
        how = self.cfg.flight.on_stop
        ok, why = self.core.command(t, how)
        log.info("stopping: %s (%s)", how, why)
        self.flightlog.event(t, "stop", f"stop requested: {how}: {why}")
        if self.notifier is not None:
            self.notifier.stopping()
        if how != "land":
            return 0  # hold: the operator's choice; the autopilot's offboard loss follows
        tel = lambda: self.link.telemetry  # noqa: E731
        sup = self.core.supervisor
        deadline = t + self.cfg.flight.land_timeout
        await self._loop(asyncio.Event(), until=lambda: sup.mode not in FLYING
                         or self.clock() > deadline)
        if not tel().armed:
            return 0
        if not sup.autopilot_landing or tel().in_offboard:
            text = (f"landing not ended disarmed within {self.cfg.flight.land_timeout:g} s: "
                    "handing the vehicle to the autopilot's LAND")
            log.warning("%s", text)
            self.flightlog.event(self.clock(), "stop", text)
            self._status(text)
            self.core.supervisor.hand_over(self.clock(), text)
            wait = self.clock() + HANDOVER_WAIT
            await self._loop(asyncio.Event(), until=lambda: sup.mode not in FLYING
                             or not tel().in_offboard or self.clock() > wait)
        if not tel().armed:
            return 0
        if not tel().in_offboard:
            text = f"exiting with the vehicle armed in the autopilot's {tel().mode_name}: it lands it"
            log.warning("%s", text)
            self.flightlog.event(self.clock(), "stop", text, exit=EXIT_HANDED_OVER)
            self._status(text)
            return EXIT_HANDED_OVER
        text = "exiting with the vehicle ARMED: the autopilot did not take LAND"
        log.error("%s", text)
        self.flightlog.event(self.clock(), "stop", text, exit=EXIT_LEFT_ARMED)
        self._status(text)
        return EXIT_LEFT_ARMED

    # -- helpers -------------------------------------------------------------------------
    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("background task failed: %r", task.exception())

    def _state(self, tick) -> object:
        from companion.adapters.bridge import VehicleState

        e = tick.estimate
        self._state_seq += 1
        return VehicleState(self.cfg.vehicle.id, tick.t, e.position, e.velocity, e.q,
                            tick.mode.value, tick.field_version, e.health.value,
                            self.link.telemetry.heartbeat_age, stamp=time.time(),
                            seq=self._state_seq, model=self.core.model_summary())

    def _boot_ms(self, t: float) -> int:
        return int((t - self._boot) * 1000) & 0xFFFFFFFF

    def _status(self, text: str) -> None:
        if self.notifier is not None:
            self.notifier.status(text)

    async def _close(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(BaseException):
                await task
        if self.bridge is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self.bridge.close)
        if self._cert_pool is not None:
            self._cert_pool.shutdown(wait=False, cancel_futures=True)
        for part in (self.mocap, self.link):
            if part is not None:
                with contextlib.suppress(Exception):
                    await part.close()
        if self.flightlog is not None:
            if self.core is not None:
                self.flightlog.event(self.clock(), "stop", STOPPED,
                                     mode=self.core.supervisor.mode.value,
                                     poses=dict(self.core.estimator.counts),
                                     link=dataclasses.asdict(self.link.stats) if self.link else None,
                                     mocap=(dataclasses.asdict(self.mocap.counters)
                                            if hasattr(self.mocap, "counters") else None),
                                     ticks=self.stats.ticks, pose_ticks=self.stats.pose_ticks,
                                     overruns=self.stats.overruns)
            self.flightlog.close()
