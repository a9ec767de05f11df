"""`flatfield plant` / `python -m sitl_plant`: run emulated vehicles and a NatNet mocap server.

With no arguments: one PX4-profile vehicle (sysid 1) talking MAVLink 2 over UDP from
127.0.0.1:14580 to 127.0.0.1:14540 (where an offboard client listens, as with PX4 SITL),
and a NatNet 4.1 server on 127.0.0.1 (command port 1510, data 1511, unicast to clients
that connect) streaming the vehicles as rigid bodies at 120 Hz. Runs until SIGINT or
SIGTERM.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import logging
import os
import signal

from .airframe import AirframeConfig
from .autopilot import CoreConfig, Tuning
from .natnet import NatNetConfig
from .runner import Plant, PlantConfig
from .variation import draw_vehicle

log = logging.getLogger("sitl_plant")


def _version(text: str) -> tuple[int, int]:
    try:
        major, minor = (int(v) for v in text.split("."))
    except ValueError:
        raise argparse.ArgumentTypeError(f"NatNet version {text!r}: expected MAJOR.MINOR")
    return major, minor


def _key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise argparse.ArgumentTypeError("signing key: 64 hex digits (32 bytes)")
    return key


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n")[0]
    a = parser.add_argument
    a("--autopilot", choices=("px4", "ardupilot"), default="px4",
      help="autopilot profile to emulate (default px4)")
    a("--vehicles", type=int, default=1, metavar="N",
      help="number of vehicles; vehicle i gets sysid 1+i, MAVLink ports +i, mocap id 1+i")
    a("--mavlink", default="udp://127.0.0.1:14540", metavar="URL",
      help="udp://HOST:PORT[?local=LPORT] (send to PORT from LPORT, default PORT+40) or "
           "tcp://HOST:PORT (listen); default udp://127.0.0.1:14540")
    a("--signing-key", type=_key, metavar="HEX",
      help="MAVLink 2 signing key (64 hex digits): sign everything, refuse unsigned input")
    a("--natnet", default="127.0.0.1:1510:1511", metavar="HOST:CMD:DATA",
      help="NatNet server address and ports (default 127.0.0.1:1510:1511); 'off' disables")
    a("--natnet-multicast", nargs="?", const="239.255.42.99", metavar="GROUP",
      help="also stream frames to a multicast group (default 239.255.42.99)")
    a("--natnet-version", type=_version, default=(4, 1), metavar="M.m",
      help="NatNet bitstream version: 3.0, 3.1, 4.0 or 4.1 (default 4.1)")
    a("--mocap-rate", type=float, default=120.0, metavar="HZ", help="mocap frame rate (120)")
    a("--mocap-noise", type=float, nargs=2, default=(0.0002, 0.001), metavar=("M", "RAD"),
      help="1-sigma position (m) and attitude (rad) noise (default 0.0002 0.001)")
    a("--mocap-latency", type=float, nargs=2, default=(0.008, 0.001), metavar=("S", "JITTER"),
      help="exposure-to-transmit latency and its 1-sigma jitter, s (default 0.008 0.001)")
    a("--mocap-dropout", type=float, nargs=3, default=(0.0, 0.0, 10), metavar=("P", "PBURST", "N"),
      help="per-frame drop probability, burst start probability, burst length in frames")
    a("--mocap-lost", type=float, nargs=2, default=(0.0, 0.5), metavar=("P", "S"),
      help="per-frame probability that a body loses tracking, and for how long (s)")
    a("--mocap-outage", type=float, nargs=2, action="append", default=[],
      metavar=("START", "S"), help="no mocap frames from plant time START for S seconds "
      "(inf: never back); repeatable")
    a("--mocap-clock-jump", type=float, nargs=2, action="append", default=[],
      metavar=("AT", "STEP"), help="from plant time AT the mocap server's timestamps read STEP "
      "seconds off and frame numbers restart; repeatable")
    a("--mocap-outage-below", type=float, nargs=2, metavar=("HEIGHT", "S"),
      help="no mocap frames for S seconds (inf: never back) from the first time the vehicle "
      "descends through HEIGHT m above the ground plane")
    a("--platform", type=float, nargs=5, action="append", default=[],
      metavar=("N0", "N1", "E0", "E1", "HEIGHT"), help="a raised flat floor (a pad, a table) "
      "over north N0..N1, east E0..E1 (m), its top HEIGHT m above the ground plane; repeatable")
    a("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("N", "E", "D"),
      help="mean wind, NED m/s (default calm)")
    a("--turbulence", type=float, nargs=2, default=(0.0, 0.0), metavar=("H", "V"),
      help="Dryden turbulence, 1-sigma horizontal and vertical, m/s (default none; a draughty "
           "hall: 0.4 0.2 with --wind 2 0 0)")
    a("--random-vehicle", type=int, metavar="SEED",
      help="fly a random vehicle drawn from SEED (mass, inertia, motors, drag, battery, the "
           "autopilot's hover thrust and thrust curve; sitl_plant.variation)")
    a("--tuned", action="store_true",
      help="the autopilot's hover thrust and thrust curve are the airframe's truth (default: "
           "off it, as before tuning)")
    a("--prearm-delay", type=float, default=0.0, metavar="S",
      help="the pre-arm checks fail for the first S seconds of plant time (an EKF initialising)")
    a("--no-land-detector", action="store_true",
      help="fault: the autopilot's land detector never fires once the vehicle has flown")
    a("--speedup", type=float, default=1.0, metavar="X",
      help="plant time runs X times faster than the wall clock (default 1)")
    a("--physics-rate", type=float, default=1000.0, metavar="HZ", help="physics rate (1000)")
    a("--truth", metavar="FILE", help="record ground truth (CSV, 100 Hz) to FILE")
    a("--truth-rate", type=float, default=100.0, metavar="HZ", help="truth sample rate (100)")
    a("--seed", type=int, default=1, help="seed of the sensor and mocap noise")
    a("--realtime", type=int, default=0, metavar="PRIORITY",
      help="run the plant under SCHED_FIFO at PRIORITY (1-99) where the host allows it, so "
           "that the processes it flies beside cannot delay it (default 0: the normal "
           "scheduler)")
    a("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def config_from_args(args: argparse.Namespace) -> PlantConfig:
    natnet = None
    if args.natnet != "off":
        try:
            host, cmd, data = args.natnet.rsplit(":", 2)
            cmd_port, data_port = int(cmd), int(data)
        except ValueError:
            raise SystemExit(f"--natnet {args.natnet!r}: expected HOST:CMD_PORT:DATA_PORT or off")
        natnet = NatNetConfig(
            host=host, command_port=cmd_port, data_port=data_port,
            multicast=args.natnet_multicast is not None,
            multicast_group=args.natnet_multicast or "239.255.42.99",
            version=args.natnet_version, rate_hz=args.mocap_rate,
            position_noise=args.mocap_noise[0], attitude_noise=args.mocap_noise[1],
            latency=args.mocap_latency[0], jitter=args.mocap_latency[1],
            dropout=args.mocap_dropout[0], burst_probability=args.mocap_dropout[1],
            burst_frames=int(args.mocap_dropout[2]), lost_tracking_probability=args.mocap_lost[0],
            lost_tracking_duration=args.mocap_lost[1], seed=args.seed,
            outages=tuple(map(tuple, args.mocap_outage)),
            clock_jumps=tuple(map(tuple, args.mocap_clock_jump)),
            outage_below=tuple(args.mocap_outage_below) if args.mocap_outage_below else None)
    air = dict(wind_ned=tuple(args.wind), turbulence_std=tuple(args.turbulence),
               turbulence_seed=args.seed)
    airframe = AirframeConfig(platforms=tuple(map(tuple, args.platform)), **air)
    core = CoreConfig(seed=args.seed, prearm_delay=args.prearm_delay,
                      land_detector=not args.no_land_detector)
    if args.random_vehicle is not None:
        draw = draw_vehicle(args.random_vehicle, base=airframe, core=core)
        airframe, core = dataclasses.replace(draw.airframe, **air), draw.core
    if args.tuned:
        core = dataclasses.replace(core, tuning=Tuning.exact())
    return PlantConfig(airframe=airframe,
                       autopilot=args.autopilot, vehicles=args.vehicles, mavlink=args.mavlink,
                       natnet=natnet, physics_rate_hz=args.physics_rate, speedup=args.speedup,
                       truth_path=args.truth, truth_rate_hz=args.truth_rate,
                       signing_key=args.signing_key, core=core)


async def _main(cfg: PlantConfig) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, lambda s=sig: (log.info("%s: stopping", s.name), stop.set()))
    plant = Plant(cfg)
    try:
        await plant.start()
        # What start-up built (pymavlink's dialect, numpy, the vehicles) lives as long as
        # the plant: kept out of the collector's generations, a full collection walks
        # only what stepping allocates, instead of pausing the real-time loop (measured
        # in flight: 42 and 53 ms, on an idle machine).
        gc.freeze()
        log.info("plant running (%d x %s, physics %g Hz, %gx real time); Ctrl-C stops",
                 cfg.vehicles, cfg.autopilot, cfg.physics_rate_hz, cfg.speedup)
        await plant.run(stop)
    finally:
        await plant.close()
        log.info("plant stopped")


def take_realtime(priority: int) -> bool:
    """The whole plant process under SCHED_FIFO at ``priority`` (0: left as it is): every
    thread it has (numpy's and scipy's BLAS start theirs at import), and so the threads it
    starts later, which inherit it. The plant stands for an autopilot and a mocap system,
    each on hardware of its own: on a shared host, the services it flies beside (whose
    control loops are real-time too) must not delay its physics or its frames. Refused
    (no CAP_SYS_NICE, no RLIMIT_RTPRIO, a kernel that refuses it): a warning, and the
    plant runs under the normal scheduler."""
    if priority <= 0:
        return False
    fifo = os.sched_param(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, fifo)
    except OSError as exc:
        log.warning("real-time scheduling (SCHED_FIFO %d) refused: %s; the plant runs under "
                    "the normal scheduler", priority, exc)
        return False
    for tid in map(int, os.listdir("/proc/self/task")):
        with contextlib.suppress(ProcessLookupError):  # a thread that has just ended
            os.sched_setscheduler(tid, os.SCHED_FIFO, fifo)
    log.info("the plant runs under SCHED_FIFO %d", priority)
    return True


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not 0 <= args.realtime <= 99:
        log.error("--realtime %d: a SCHED_FIFO priority is 1-99 (0: off)", args.realtime)
        return 2
    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    take_realtime(args.realtime)
    try:
        asyncio.run(_main(cfg))
    except OSError as exc:
        log.error("cannot open a socket: %s", exc)
        return 1
    return 0
