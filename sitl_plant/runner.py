"""The real-time plant: vehicles stepped on the wall clock, their MAVLink links, the mocap.

Physics runs at ``physics_rate_hz`` on a plant clock that follows the wall clock times
``speedup``. The loop wakes every ``1 / tick_hz`` s of wall time, steps every vehicle up
to the current plant time (sampling mocap frames and truth rows at their exact plant
times on the way), then sends what is due. Inputs from sockets are applied when they
arrive, between ticks, at the current plant time; with the default 250 Hz tick that adds
at most 4 ms of transport delay, as a real link would.
"""
from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field

from .airframe import AirframeConfig
from .autopilot import CoreConfig
from .mavlink_endpoint import MavlinkEndpoint
from .natnet import MocapSampler, NatNetConfig, NatNetServer
from .transport import LinkSpec, open_link
from .truth import TruthRecorder
from .vehicle import Vehicle

log = logging.getLogger("sitl_plant")

MAX_CATCH_UP = 0.25  # s of plant time stepped in one tick before the plant gives up real time


@dataclass(frozen=True)
class PlantConfig:
    """Everything `flatfield plant` can set. Vehicle i (0-based) has sysid first_sysid + i,
    MAVLink ports offset by i, mocap rigid body id first_sysid + i, and starts spacing * i
    metres east of the origin."""

    autopilot: str = "px4"
    vehicles: int = 1
    mavlink: str = "udp://127.0.0.1:14540"
    natnet: NatNetConfig | None = field(default_factory=NatNetConfig)
    physics_rate_hz: float = 1000.0
    tick_hz: float = 250.0
    speedup: float = 1.0
    truth_path: str | None = None
    truth_rate_hz: float = 100.0
    signing_key: bytes | None = None
    airframe: AirframeConfig = field(default_factory=AirframeConfig)
    core: CoreConfig = field(default_factory=CoreConfig)
    first_sysid: int = 1
    spacing: float = 1.0
    status_log_interval: float = 10.0

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= 64:
            raise ValueError(f"--vehicles {self.vehicles}: 1..64")
        if not 500.0 <= self.physics_rate_hz <= 5000.0:
            raise ValueError(f"physics rate {self.physics_rate_hz} Hz outside [500, 5000]")
        if not 0.01 <= self.speedup <= 100.0:
            raise ValueError(f"--speedup {self.speedup} outside [0.01, 100]")
        LinkSpec.parse(self.mavlink)


class Plant:
    """Owns vehicles, links, endpoints, the NatNet server and the truth file."""

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.vehicles = [Vehicle(cfg.autopilot, cfg.airframe, cfg.core, sysid=cfg.first_sysid + i,
                                 position=(0.0, cfg.spacing * i, 0.0))
                         for i in range(cfg.vehicles)]
        self.links: list = []
        self.endpoints: list[MavlinkEndpoint] = []
        self.natnet: NatNetServer | None = None
        self.sampler = MocapSampler(cfg.natnet) if cfg.natnet is not None else None
        self.truth: TruthRecorder | None = None
        self.ticks = 0
        self.overruns = 0

    async def start(self) -> None:
        spec = LinkSpec.parse(self.cfg.mavlink)
        for i, v in enumerate(self.vehicles):
            link = await open_link(spec.offset(i))
            ep = MavlinkEndpoint(v, link.send, self.cfg.signing_key)
            link.receiver = ep.receive
            if hasattr(link, "on_disconnect"):
                link.on_disconnect = ep.forget_source
            self.links.append(link)
            self.endpoints.append(ep)
            where = (f"udp {link.local[0]}:{link.local[1]} -> {link.remote[0]}:{link.remote[1]}"
                     if spec.scheme == "udp" else f"tcp listening on {link.local[0]}:{link.local[1]}")
            log.info("vehicle %d (%s profile): MAVLink %s%s", v.sysid, v.profile, where,
                     ", signing required" if self.cfg.signing_key else "")
        if self.cfg.natnet is not None:
            self.natnet = NatNetServer(self.cfg.natnet,
                                       [(v.mocap_id, f"vehicle{v.sysid}") for v in self.vehicles])
            await self.natnet.start()
        if self.cfg.truth_path:
            self.truth = TruthRecorder(self.cfg.truth_path)
            log.info("recording ground truth at %g Hz to %s", self.cfg.truth_rate_hz,
                     self.cfg.truth_path)

    async def run(self, stop: asyncio.Event) -> None:
        """Run until stop is set."""
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        dt = 1.0 / cfg.physics_rate_hz
        tick = 1.0 / cfg.tick_hz
        frame_dt = 1.0 / cfg.natnet.rate_hz if cfg.natnet else math.inf
        truth_dt = 1.0 / cfg.truth_rate_hz
        wall0, sim0 = loop.time(), self.vehicles[0].t
        next_frame, next_truth = sim0 + frame_dt, sim0 + truth_dt
        next_status = sim0 + cfg.status_log_interval
        next_wake = wall0
        steps_done = 0
        while not stop.is_set():
            target = sim0 + (loop.time() - wall0) * cfg.speedup
            n = int((target - sim0) / dt) - steps_done
            if n * dt > MAX_CATCH_UP:
                # Starved of CPU: drop the backlog instead of stepping ever further behind.
                self.overruns += 1
                if self.overruns == 1 or self.overruns % 50 == 0:
                    log.warning("plant cannot keep up with %gx real time (%d overruns): %.2f s "
                                "behind, %.2f s dropped", cfg.speedup, self.overruns, n * dt,
                                n * dt - MAX_CATCH_UP)
                n = int(MAX_CATCH_UP / dt)
                steps_done += int((target - sim0) / dt) - steps_done - n
            for _ in range(n):
                for v in self.vehicles:
                    v.step(dt)
                t = self.vehicles[0].t
                if t + 1e-9 >= next_frame:
                    next_frame += frame_dt
                    self._capture(t)
                if self.truth is not None and t + 1e-9 >= next_truth:
                    next_truth += truth_dt
                    self.truth.record(self.vehicles)
            steps_done += n
            t = self.vehicles[0].t
            if self.natnet is not None:
                # Frames leave at their transmit time, not at the next tick.
                self.natnet.flush(t, tick * cfg.speedup,
                                  lambda d, fn, *a: loop.call_later(d / cfg.speedup, fn, *a))
            for ep in self.endpoints:
                ep.poll()
            if t >= next_status:
                next_status += cfg.status_log_interval
                self._log_status()
            self.ticks += 1
            next_wake += tick
            delay = next_wake - loop.time()
            if delay < -tick:
                next_wake = loop.time()  # late: do not burst to catch up ticks
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))  # stop is seen within one tick

    def _capture(self, t: float) -> None:
        if self.sampler is None or self.natnet is None:
            return
        frame = self.sampler.sample(t, [(v.mocap_id, v.physics.truth()) for v in self.vehicles])
        if frame is not None:
            self.natnet.queue(frame)

    def _log_status(self) -> None:
        for v, ep in zip(self.vehicles, self.endpoints):
            s = v.core.status()
            p = v.physics
            log.info("t=%.0f s vehicle %d: %s %s, alt %.2f m, rx %d tx %d msgs, %d malformed, "
                     "%d signing rejects", v.t, v.sysid, s.mode_name,
                     "armed" if s.armed else "disarmed", 0.0 - p.pz, ep.counters["received"],
                     ep.counters["sent"], ep.counters["malformed"], ep.counters["rejected_signing"])

    async def close(self) -> None:
        for link in self.links:
            link.close()
        if self.natnet is not None:
            self.natnet.close()
        if self.truth is not None:
            self.truth.close()
            log.info("ground truth: %d rows in %s", self.truth.rows, self.truth.path)
        await asyncio.sleep(0)  # let transports finish closing
