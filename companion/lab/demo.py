"""`flatfield demo`: a whole flight on the bundled plant, as real processes on loopback.

The plant (``python -m sitl_plant``: an emulated PX4 or ArduPilot autopilot over MAVLink
UDP, and a NatNet mocap server) and the companion (``flatfield companion`` with a
generated config) run as separate processes; this process is the ground station on a
zenoh session. It waits for the vehicle to take off and enter the paper's limit cycle
(centre [0.9, 1.5, -0.5], 1.4 m/s), pushes an infeasible field (to show it refused) and
then the log spiral mid-flight, commands the landing, stops both processes, and writes
into the output folder: a 3-D trajectory plot with the vehicle drawn at intervals
(Fig. 4 style), error and command plots, the flight log, the plant's ground truth and
``summary.json`` -- every error figure from the truth, never from the estimate. The
limit cycle's tracking figures are taken over FOLLOW + SETTLE_S to the push of the
spiral (companion.lab.windows); ``converged_s`` is reported beside them.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config import ZenohConfig, config_from_dict, describe
from companion.lab.processes import Children
from companion.lab.windows import SETTLE_S, tracking_figures
from fields import paper

__all__ = ["DemoOptions", "run_demo", "Truth", "read_truth", "free_port", "plant_command",
           "SERVICE_GRACE"]

START_TIMEOUT = 60.0  # s: to take off and reach the field
LAND_TIMEOUT = 30.0  # s


@dataclass(frozen=True)
class DemoOptions:
    out: Path = Path("demo")
    autopilot: str = "px4"
    field_spec: Path | None = None  # first field (default: the paper's limit cycle)
    duration: float = 40.0  # s of field following (limit cycle 60 %, then the spiral)
    headless: bool = False
    seed: int = 1


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Truth:
    """The plant's ground truth (sitl_plant.truth CSV), one vehicle: t in plant seconds."""

    t: np.ndarray
    position: np.ndarray
    q: np.ndarray
    landed: np.ndarray
    armed: np.ndarray


def read_truth(path: Path, sysid: int = 1) -> Truth:
    import csv

    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            try:
                if int(r["sysid"]) == sysid:
                    rows.append([float(r[k]) for k in ("t", "x", "y", "z", "qw", "qx", "qy",
                                                       "qz", "landed", "armed")])
            except (KeyError, TypeError, ValueError):
                continue  # a row cut short by the process stopping
    a = np.array(rows, dtype=float).reshape(-1, 10)
    return Truth(a[:, 0], a[:, 1:4], a[:, 4:8], a[:, 8] > 0.5, a[:, 9] > 0.5)


@dataclass
class Timeline:
    """Demo events on the shared monotonic clock (s)."""

    marks: list = field(default_factory=list)  # (t, text)
    updates: dict = field(default_factory=lambda: {"accepted": 0, "rejected": 0})

    def mark(self, text: str, at: float | None = None) -> float:
        t = time.monotonic() if at is None else at
        self.marks.append((t, text))
        return t


def _config(opts: DemoOptions, ports: dict, out: Path) -> dict:
    spec = str(opts.field_spec) if opts.field_spec else "limit_cycle"
    return {
        "vehicle": {"id": "uav1"},
        "link": {"url": f"udpin:127.0.0.1:{ports['mavlink']}", "autopilot": opts.autopilot,
                 "set_params": True},
        "mocap": {"server": "127.0.0.1", "command_port": ports["natnet"],
                  "data_port": ports["natnet_data"]},
        "zenoh": {"listen": f"tcp/127.0.0.1:{ports['zenoh']}"},
        "field": {"spec": spec},
        "log": {"dir": str(out / "flights"), "level": "info"},
    }


# The plant stands for an autopilot and a mocap system, hardware of their own that no
# load on the companion computer delays: it runs under SCHED_FIFO above the service's
# control loop (control.realtime_priority, 40 by default), where the host allows it.
# Below it, the real-time services beside it were served first, and ten of them on two
# cores starved the one plant process that flies their vehicles: every mocap stream
# paused 0.3 s at take-off and every vehicle coasted and landed (`bench fleet`).
PLANT_PRIORITY = 50


def plant_command(*args: str) -> list[str]:
    """The command line of a plant process (sitl_plant) with ``args``, real-time."""
    return [sys.executable, "-m", "sitl_plant", "--realtime", str(PLANT_PRIORITY), *args]


# s a service gets to end after SIGTERM before it is killed: its own landing
# (flight.land_timeout, 30 s by default), then the autopilot's LAND taking over
# (companion.service.HANDOVER_WAIT, 10 s).
SERVICE_GRACE = 40.0


async def _fly(opts: DemoOptions, ports: dict, procs: dict, tl: Timeline, log) -> str | None:
    """The ground-station side of the flight. Returns an error text, or None."""
    from companion.ground.station import GroundStation, Unreachable

    zc = ZenohConfig(mode="peer", connect=f"tcp/127.0.0.1:{ports['zenoh']}")
    gs = await asyncio.to_thread(GroundStation, zc)
    latest: dict = {}

    async def watch():
        async for st in gs.watch():
            if st.vehicle_id == "uav1":
                latest["st"] = st

    watcher = asyncio.ensure_future(watch())
    t_start = time.monotonic()

    def progress(phase: str) -> None:
        st = latest.get("st")
        if st is None:
            log(f"[{time.monotonic() - t_start:5.1f} s] {phase}: waiting for the vehicle")
            return
        c = paper.CENTRE
        r = math.hypot(st.position[0] - c[0], st.position[1] - c[1])
        log(f"[{time.monotonic() - t_start:5.1f} s] {phase:10s} mode {st.mode:9s} "
            f"field v{st.field_version}  pos [{st.position[0]:+.2f} {st.position[1]:+.2f} "
            f"{st.position[2]:+.2f}] m  r {r:.3f} m  speed {st.speed:.2f} m/s")

    async def wait_for(pred, timeout: float, phase: str) -> bool:
        end = time.monotonic() + timeout
        next_print = 0.0
        while time.monotonic() < end:
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"the {name} stopped (exit {p.returncode}); see "
                                       f"{name}.log in the output folder")
            if pred(latest.get("st")):
                return True
            if time.monotonic() >= next_print:
                progress(phase)
                next_print = time.monotonic() + 1.0
            await asyncio.sleep(0.05)
        return False

    async def push(spec: dict, what: str) -> bool:
        sent = time.monotonic()  # the field may change from here: its mark is the sending
        try:
            d = await asyncio.to_thread(gs.push_field, "uav1", spec, None, None, 15.0)
        except Unreachable as exc:
            log(f"field push ({what}): {exc}")
            return False
        tl.updates["accepted" if d.accepted else "rejected"] += 1
        tl.mark(f"{what}: {'accepted v%d' % d.version if d.accepted else 'rejected'}", sent)
        log(f"field push ({what}): " + (f"accepted as v{d.version}" if d.accepted
                                       else f"rejected: {d.reason}"))
        return d.accepted

    try:
        if not await wait_for(lambda s: s is not None and s.mode == "follow", START_TIMEOUT,
                              "take-off"):
            return "the vehicle did not reach the field in time"
        tl.mark("following the limit cycle")
        lc_time = 0.6 * opts.duration
        await wait_for(lambda s: False, lc_time, "limit cycle")
        # A field no vehicle can fly (the limit cycle at 8 m/s): refused, flight goes on.
        await push(paper.limit_cycle(8.0), "infeasible limit cycle at 8 m/s")
        # The log spiral, turning the same way as the cycle, centred on it.
        spiral = paper.log_spiral()
        spiral["terms"][0]["direction"] = -1
        await push(spiral, "log spiral")
        await wait_for(lambda s: False, opts.duration - lc_time, "log spiral")
        tl.mark("land commanded")
        reply = await asyncio.to_thread(gs.command, "uav1", "land")
        log(f"command land: {'accepted' if reply.ok else 'refused'}: {reply.text}")
        if not await wait_for(lambda s: s is not None and s.mode == "disarmed", LAND_TIMEOUT,
                              "landing"):
            return "the vehicle did not land and disarm in time"
        tl.mark("landed")
        return None
    finally:
        watcher.cancel()
        with contextlib.suppress(BaseException):
            await watcher
        await asyncio.to_thread(gs.close)


def run_demo(opts: DemoOptions, log=print) -> dict:
    """Fly the demo; returns the summary (also written to summary.json)."""
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    # Each demo is a new session: an earlier demo's flights (one killed, say, which would
    # keep this service from taking off by itself) are not this one's.
    shutil.rmtree(out / "flights", ignore_errors=True)
    ports = {"mavlink": free_port(), "plant_local": free_port(), "natnet": free_port(),
             "natnet_data": free_port(), "zenoh": free_port(socket.SOCK_STREAM)}
    cfg = config_from_dict(_config(opts, ports, out))
    cfg_path = out / "companion.toml"
    cfg_path.write_text(describe(cfg))
    truth_path = out / "truth.csv"
    t0 = time.monotonic()
    tl = Timeline()
    error = None
    # On the way out, as on a signal (companion.lab.processes), the last started stops
    # first: the service lands, then the plant stops.
    with Children() as children:
        plant = children.spawn("plant", plant_command(
            "--autopilot", opts.autopilot,
            "--mavlink", f"udp://127.0.0.1:{ports['mavlink']}?local={ports['plant_local']}",
            "--natnet", f"127.0.0.1:{ports['natnet']}:{ports['natnet_data']}",
            "--truth", str(truth_path), "--seed", str(opts.seed)), out / "plant.log")
        plant_t0 = time.monotonic()
        companion = children.spawn("companion", [sys.executable, "-m", "companion", "companion",
                                                 "--config", str(cfg_path)],
                                   out / "companion.log", grace=SERVICE_GRACE)
        log(f"plant ({opts.autopilot}) pid {plant.pid}, companion pid {companion.pid}; "
            f"MAVLink udp 127.0.0.1:{ports['mavlink']}, NatNet 127.0.0.1:{ports['natnet']}, "
            f"zenoh tcp/127.0.0.1:{ports['zenoh']}")
        try:
            error = asyncio.run(_fly(opts, ports, dict(children.procs), tl, log))
        except RuntimeError as exc:
            error = str(exc)
    summary = summarise(opts, out, truth_path, tl, plant_t0, time.monotonic() - t0, error,
                        {"companion": companion.returncode, "plant": plant.returncode})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    figures(opts, out, truth_path, tl, plant_t0)
    log("")
    for k in ("radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m",
              "converged_s", "max_tilt_deg", "setpoint_rate_hz", "failsafes", "field_updates",
              "autopilot", "duration_s"):
        v = summary.get(k)
        log(f"  {k:17s} {v:.4f}" if isinstance(v, float) else f"  {k:17s} {v}")
    log(f"wrote {out}/summary.json, trajectory_3d.png, errors.png, truth.csv, flights/")
    if error:
        log(f"demo FAILED: {error}")
    return summary


def _clock_offset(truth: Truth, rec, fallback: float) -> float:
    """Monotonic time of the plant's t = 0, from the take-off as both saw it (the truth
    leaving the ground and the estimate doing so): good to a tick, where the process
    start time is off by the plant's start-up."""
    if rec is None or not len(truth.t) or not len(rec.t):
        return fallback
    up_truth = np.nonzero(truth.position[:, 2] < truth.position[0, 2] - 0.03)[0]
    z = rec.est_position[:, 2]
    up_log = np.nonzero(z < z[0] - 0.03)[0]
    if not len(up_truth) or not len(up_log):
        return fallback
    return float(rec.t[up_log[0]] - truth.t[up_truth[0]])


def _flight_dir(out: Path) -> Path | None:
    dirs = sorted((out / "flights").glob("uav1-*"))
    return dirs[-1] if dirs else None


def summarise(opts: DemoOptions, out: Path, truth_path: Path, tl: Timeline, plant_t0: float,
              wall: float, error: str | None, exit_codes: dict) -> dict:
    from companion.adapters.flightlog import read_flight

    s: dict = {"autopilot": opts.autopilot, "duration_s": round(wall, 2), "error": error,
               "exit_codes": exit_codes, "field_updates": tl.updates}
    truth = read_truth(truth_path) if truth_path.exists() else None
    flight = _flight_dir(out)
    rec = read_flight(flight) if flight else None
    if rec is not None:
        s["failsafes"] = [e.text for e in rec.events
                          if e.kind == "transition" and e.fields.get("failsafe")]
        flying = rec.has_setpoint & np.isin(rec.mode, ["takeoff", "hover", "entry", "follow",
                                                        "hold", "land"])
        span = rec.t[flying][-1] - rec.t[flying][0] if flying.sum() > 1 else math.nan
        s["setpoint_rate_hz"] = float(flying.sum() / span) if span > 0 else math.nan
    else:
        s["failsafes"], s["setpoint_rate_hz"] = ["no flight log"], math.nan
    if truth is not None:
        plant_t0 = _clock_offset(truth, rec, plant_t0)
    s["events"] = [(round(t - plant_t0, 2), text) for t, text in tl.marks]
    marks = {text: t - plant_t0 for t, text in tl.marks}
    t_follow = marks.get("following the limit cycle")
    t_push = next((t for text, t in marks.items() if text.startswith("log spiral")), None)
    s.update(tracking_figures([], [], [], math.nan, math.nan))
    s["max_tilt_deg"] = math.nan
    if truth is not None and len(truth.t):
        b3z = 1 - 2 * (truth.q[:, 1] ** 2 + truth.q[:, 2] ** 2)
        s["max_tilt_deg"] = float(np.degrees(np.arccos(np.clip(b3z, -1, 1))).max())
        if t_follow is not None:
            # The limit cycle's figures, from FOLLOW + SETTLE_S to the spiral's push.
            end = t_push if t_push is not None else float(truth.t[-1])
            s.update(tracking_figures(truth.t, paper.radial_error(truth.position),
                                      truth.position[:, 2] - paper.CENTRE[2], t_follow, end))
            s["tracking_window_s"] = [round(t_follow + SETTLE_S, 2), round(end, 2)]
    return s


def figures(opts: DemoOptions, out: Path, truth_path: Path, tl: Timeline, plant_t0: float) -> None:
    from companion.lab.plots import error_figure, pyplot, trajectory_3d

    if not truth_path.exists():
        return
    truth = read_truth(truth_path)
    if len(truth.t) < 10:
        return
    plt = pyplot()
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    a = np.linspace(0, 2 * np.pi, 200)
    c = paper.CENTRE
    circle = np.stack([c[0] + np.cos(a), c[1] + np.sin(a), np.full_like(a, c[2])], axis=1)
    airborne = ~truth.landed
    trajectory_3d(ax, truth.position[airborne], truth.q[airborne], truth.t[airborne], every=2.0,
                  label="flown (plant truth)", reference=circle, reference_label="limit cycle")
    ax.set_title(f"flatfield demo ({opts.autopilot}): limit cycle, then the log spiral")
    fig.tight_layout()
    fig.savefig(out / "trajectory_3d.png", dpi=110)
    plt.close(fig)

    rad = paper.radial_error(truth.position)
    b3z = 1 - 2 * (truth.q[:, 1] ** 2 + truth.q[:, 2] ** 2)
    series = {"radial error, mm": {"|x-c| - 1 (truth)": rad * 1e3},
              "altitude -z, m": {"truth": -truth.position[:, 2], "field": np.full_like(rad, -c[2])},
              "tilt, deg": {"truth": np.degrees(np.arccos(np.clip(b3z, -1, 1)))}}
    flight = _flight_dir(out)
    if flight is not None:
        from companion.adapters.flightlog import read_flight

        rec = read_flight(flight)
        # The flight log runs on the monotonic clock; truth on plant time from its start.
        plant_t0 = _clock_offset(truth, rec, plant_t0)
        t_sp = rec.t - plant_t0
        thrust = np.interp(truth.t, t_sp, np.where(rec.has_setpoint, rec.sp_thrust, np.nan))
        series["thrust command (normalized)"] = {"setpoint": thrust}
    fig = error_figure(truth.t, series, "errors and commands (plant ground truth)",
                       events=[(t - plant_t0, text) for t, text in tl.marks])
    ax0 = fig.axes[0]
    ax0.set_ylim(-100, 100)
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)
    if not opts.headless and (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        _open_viewer(out / "trajectory_3d.png")


def _open_viewer(path: Path) -> None:
    # Not a child of the demo's (companion.lab.processes): the viewer is the user's, left
    # open as the demo ends.
    with contextlib.suppress(OSError):
        subprocess.Popen(["xdg-open", str(path)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
