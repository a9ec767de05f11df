"""The service flown on a real autopilot's SITL: PX4 SIH or ArduCopter's built-in model.

One flight (``fly``): the SITL is started from its binary (or one already running is
used), with the parameters a vision-only companion flight needs; a truth link (a second
MAVLink connection, the ground station's port) asks for the simulator's state
(PX4 HIL_STATE_QUATERNION, ArduPilot SIM_STATE) at TRUTH_HZ and turns it into a
millimetre truth (``companion.lab.sitl_truth``); a NatNet server (the plant's,
``sitl_plant.natnet``) serves that truth as OptiTrack frames with the chosen latency,
jitter and noise; the service runs as its own process on the SITL's companion port,
takes off by itself, enters the field, follows it for ``seconds`` after FOLLOW, and on
SIGTERM lands and disarms. The summary's tracking figures are the demo's
(``companion.lab.windows``: FOLLOW + SETTLE_S to the end of the field, RMS and max) on
the smoothed truth.

Frames: the mocap's NED frame has its origin where the vehicle stood at the first
truth report. Times: this process's and the service's monotonic clock (s); PX4's
reports are integrated on the simulator's own clock (lockstep: it runs a percent or
two slower than the wall) and mapped to the monotonic one by a straight-line fit.
"""
from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# SIM_STATE's lat_int/lon_int are MAVLink 2 extension fields: pymavlink decodes them only
# with its MAVLink 2 dialect, chosen when mavutil is first imported.
os.environ.setdefault("MAVLINK20", "1")

from companion.config import config_from_dict, describe  # noqa: E402
from companion.lab.demo import SERVICE_GRACE, free_port  # noqa: E402
from companion.lab.sitl_truth import (ARDUPILOT_QUANT, PX4_QUANT, Projection,  # noqa: E402
                                      Quantization, TruthFilter, dequantize, from_hil_state,
                                      from_sim_state, smooth)
from companion.lab.windows import SETTLE_S, follow_time, tracking_figures  # noqa: E402
from fields import paper  # noqa: E402

__all__ = ["SitlOptions", "mocap_options", "SITLS", "fly", "sitl_binary", "take_realtime",
           "ENV_BINARY"]

TRUTH_HZ = 100.0  # Hz: the truth reports asked for (both SITLs step at 250-400 Hz)
FOLLOW_TIMEOUT = 150.0  # s: boot, ArduPilot's ~40 s of arming checks, take-off and entry
# Where a user's SITL binaries are found: these variables (the tests' `sitl` marker too).
ENV_BINARY = {"px4": "FLATFIELD_PX4_SITL", "ardupilot": "FLATFIELD_ARDUPILOT_SITL"}

# PX4's EKF2 on the mocap alone (parameter files of the SITL notes): vision position,
# height and yaw; no GPS, magnetometer or barometer; no RC; offboard-loss 1 s.
PX4_VISION = {"EKF2_EV_CTRL": 11, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_MAG_TYPE": 5,
              "EKF2_BARO_CTRL": 0, "COM_RC_IN_MODE": 4, "NAV_DLL_ACT": 0, "COM_OF_LOSS_T": 1.0,
              "COM_ARM_WO_GPS": 1}
# ArduCopter: SET_ATTITUDE_TARGET thrust as thrust, a 1 s guided timeout, EKF3 on
# ExternalNav for position, velocity and yaw.
ARDUPILOT_VISION = {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 1, "VISO_TYPE": 1, "EK3_SRC1_POSXY": 6,
                    "EK3_SRC1_VELXY": 6, "EK3_SRC1_POSZ": 6, "EK3_SRC1_VELZ": 6,
                    "EK3_SRC1_YAW": 6}
ARDUPILOT_HOME = "42.3898,-71.1476,14.0,270"  # lat, lon, alt AMSL m, heading deg


@dataclass(frozen=True)
class Sitl:
    """What the harness needs of one SITL: the service's link, the truth link and its
    message, the simulator's projection and quantization, the vision parameters."""

    name: str
    companion_url: str
    truth_url: str
    truth_message: str
    truth_id: int  # its MAVLink message id
    decode: Callable  # pymavlink message -> sitl_truth.Report
    quant: Quantization
    vision: dict


SITLS = {
    "px4": Sitl("px4", "udpin:127.0.0.1:14540", "udpin:127.0.0.1:14550",
                "HIL_STATE_QUATERNION", 115, from_hil_state, PX4_QUANT, PX4_VISION),
    "ardupilot": Sitl("ardupilot", "tcp:127.0.0.1:5760", "tcp:127.0.0.1:5762", "SIM_STATE",
                      108, from_sim_state, ARDUPILOT_QUANT, ARDUPILOT_VISION),
}


def mocap_options(latency: float = 0.005, jitter: float = 0.0005, noise: float = 0.0005):
    """The mocap the harness serves (sitl_plant.natnet.NatNetConfig; its ports are chosen
    at each flight): latency s (exposure to transmit), jitter s and position noise m (1
    sigma), attitude noise 4 mrad per mm of it, 120 Hz."""
    from sitl_plant.natnet import NatNetConfig

    return NatNetConfig(latency=latency, jitter=jitter, position_noise=noise,
                        attitude_noise=4.0 * noise)


@dataclass(frozen=True)
class SitlOptions:
    autopilot: str  # px4 | ardupilot
    binary: Path | None  # the SITL executable; None: use the one already running
    out: Path
    seconds: float = 60.0  # of field following, from FOLLOW
    form: str = "attitude"  # the service's setpoint form
    params: tuple = ()  # (NAME, value) set on the autopilot beyond the vision ones
    mocap: object = field(default_factory=mocap_options)  # a NatNetConfig
    companion: dict = field(default_factory=dict)  # config sections laid over the harness's
    mocap_outage: tuple | None = None  # (s after FOLLOW, duration s): no frame at all
    ardupilot_defaults: Path | None = None  # copter.parm (default: beside the binary's tree)


def take_realtime() -> bool:
    """This process (the truth link and the mocap: hardware of their own on a vehicle)
    under SCHED_FIFO above the service's control loop, as the bundled plant runs."""
    from companion.lab.demo import PLANT_PRIORITY
    from sitl_plant.cli import take_realtime as fifo

    return fifo(PLANT_PRIORITY)


def sitl_binary(autopilot: str) -> Path | None:
    """The SITL binary the environment names (ENV_BINARY), if it is an executable."""
    v = os.environ.get(ENV_BINARY[autopilot], "")
    return Path(v) if v and os.access(v, os.X_OK) else None


# ---- the SITL process ------------------------------------------------------------------
def sitl_command(opts: SitlOptions, run_dir: Path) -> tuple[list[str], dict]:
    """(argv, environment) that start the SITL of ``opts`` in ``run_dir``, fresh."""
    sitl = SITLS[opts.autopilot]
    binary = Path(opts.binary).resolve()
    env = dict(os.environ)
    if sitl.name == "px4":
        # rcS sets each PX4_PARAM_<NAME> before the airframe's defaults: boot-time values,
        # reboot-required ones (EKF2_HGT_REF, EKF2_MAG_TYPE) included.
        for k, v in {**sitl.vision, **dict(opts.params)}.items():
            env[f"PX4_PARAM_{k}"] = str(v)
        env.update(PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx")
        etc = binary.parent.parent / "etc"
        return [str(binary), "-d", "-w", str(run_dir), str(etc)], env
    defaults = opts.ardupilot_defaults or (
        binary.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm")
    ours = run_dir / "companion.parm"
    ours.write_text("".join(f"{k} {v}\n" for k, v in {**sitl.vision, **dict(opts.params)}.items()))
    return [str(binary), "--model", "+", "--speedup", "1", "--slave", "0",
            "--defaults", f"{defaults},{ours}", "--sim-address=127.0.0.1", "-I", "0",
            "--home", ARDUPILOT_HOME], env


# ---- the truth link --------------------------------------------------------------------
CLOCK_FIT_S = 20.0  # s of (arrival, autopilot clock) pairs the running clock rate is fit on


def clock_rate(pairs: np.ndarray) -> float:
    """d(autopilot clock)/d(our clock) from (arrival s, time_boot s) pairs: a lockstep PX4
    runs a percent or two slower than the wall, a loaded ArduPilot too. 1 with too few."""
    if len(pairs) < 20 or np.ptp(pairs[:, 0]) < 2.0:
        return 1.0
    rate = float(np.polyfit(pairs[:, 0], pairs[:, 1], 1)[0])
    return min(max(rate, 0.5), 1.5)


class TruthLink:
    """The simulator's state, read on its own MAVLink connection in a thread of its own.

    Neither truth message has a usable clock (PX4 leaves HIL_STATE_QUATERNION.time_usec
    0; SIM_STATE has none), so each report is stamped on arrival (monotonic s), and the
    simulator's velocities, in its seconds, are scaled to ours by the clock rate fit on
    the autopilot's time_boot_ms against arrival. ``state(now)`` is the forward filter's
    position, velocity and attitude at monotonic ``now``, for the mocap."""

    def __init__(self, sitl: Sitl) -> None:
        self.sitl = sitl
        self.conn = None  # connected by the thread: ArduPilot opens 5762 only once booted
        self.rows: list = []  # (arrival, Report)
        self.clock: list = []  # (arrival, time_boot s)
        self.rate = 1.0
        self.projection: Projection | None = None
        self.filter: TruthFilter | None = None
        self._q: tuple | None = None  # the last report's attitude
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        if self.conn is not None:
            self.conn.close()

    def _connect(self) -> bool:
        from pymavlink import mavutil

        try:
            self.conn = mavutil.mavlink_connection(self.sitl.truth_url, source_system=245,
                                                   source_component=190, retries=0)
            return True
        except OSError:
            return False

    def _ask(self) -> None:
        # MAV_CMD_SET_MESSAGE_INTERVAL (511): the reports on this link, at TRUTH_HZ.
        self.conn.mav.command_long_send(self.conn.target_system or 1, self.conn.target_component or 1,
                                        511, 0, self.sitl.truth_id, 1e6 / TRUTH_HZ, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        want = self.sitl.truth_message
        asked = next_fit = 0.0
        while not self._stop.is_set():
            if self.conn is None and not self._connect():
                self._stop.wait(0.5)  # the SITL not up yet
                continue
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.2)
            except OSError:
                self.conn.close()  # the SITL went away: connect again
                self.conn = None
                continue
            now = time.monotonic()
            if m is None:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.autopilot in (3, 12):
                if now - asked > 2.0 and (not self.rows or now - self.rows[-1][0] > 1.0):
                    self._ask()  # again while no report flows (a boot resets it)
                    asked = now
            elif kind in ("ATTITUDE", "SYSTEM_TIME") and m.time_boot_ms:
                self.clock.append((now, m.time_boot_ms * 1e-3))
                if now >= next_fit:
                    recent = np.array([c for c in self.clock[-2000:] if now - c[0] < CLOCK_FIT_S])
                    self.rate = clock_rate(recent)
                    next_fit = now + 1.0
            elif kind == want:
                self._take(now, self.sitl.decode(m))

    def _take(self, now: float, r) -> None:
        if r.lat_e7 == 0 and r.lon_e7 == 0:
            return  # the simulator has no position yet
        q = self.sitl.quant
        with self._lock:
            self.rows.append((now, r))
            if self.projection is None:
                self.projection = Projection(self.sitl.name, r.lat_e7, r.lon_e7, r.alt)
                self.filter = TruthFilter(q.position_sigma(self.projection),
                                          q.velocity_sigma() * self.rate)
            p, v = dequantize(r.lat_e7, r.lon_e7, r.alt, r.v, self.projection, q)
            self.filter.update(now, p, v * self.rate)
            self._q = r.q

    def state(self, now: float):
        """(position m NED, velocity m/s NED, q [w, x, y, z]) at monotonic now, or None."""
        with self._lock:
            if self._q is None:
                return None
            p, v = self.filter.predict_to(now)
            return p, v, self._q

    def raw(self) -> dict:
        """Every report as received, as arrays: arrival (s monotonic), lat_e7, lon_e7,
        alt (m), v (m/s NED, the simulator's seconds), q, rates; clock: (arrival,
        time_boot s) pairs."""
        with self._lock:
            rows, clock = list(self.rows), list(self.clock)
        reps = [r[1] for r in rows]
        return {"arrival": np.array([r[0] for r in rows]),
                "lat_e7": np.array([r.lat_e7 for r in reps], dtype=np.int64),
                "lon_e7": np.array([r.lon_e7 for r in reps], dtype=np.int64),
                "alt": np.array([r.alt for r in reps]), "v": np.array([r.v for r in reps]).reshape(-1, 3),
                "q": np.array([r.q for r in reps]).reshape(-1, 4),
                "rates": np.array([r.rates for r in reps]).reshape(-1, 3),
                "clock": np.array(clock).reshape(-1, 2)}


def reconstruct(sitl: Sitl, raw: dict) -> dict:
    """The recorded truth from ``TruthLink.raw()``: t (s monotonic), position and velocity
    (m, m/s NED about the first report, smoothed), q, rates, and the simulator's clock
    rate against ours over the flight."""
    if len(raw["arrival"]) < 2:
        return {}
    proj = Projection(sitl.name, int(raw["lat_e7"][0]), int(raw["lon_e7"][0]), float(raw["alt"][0]))
    q = sitl.quant
    P, V = (np.array(a) for a in zip(*(
        dequantize(int(lat), int(lon), float(alt), v, proj, q)
        for lat, lon, alt, v in zip(raw["lat_e7"], raw["lon_e7"], raw["alt"], raw["v"]))))
    rate = clock_rate(raw["clock"])
    t = raw["arrival"]
    ps, vs = smooth(t, P, V * rate, q.position_sigma(proj), q.velocity_sigma() * rate)
    return {"t": t, "position": ps, "velocity": vs, "q": raw["q"], "rates": raw["rates"],
            "sim_rate": rate}


# ---- the mocap -------------------------------------------------------------------------
class Mocap:
    """NatNet frames of the truth link's state, on a thread with its own event loop."""

    def __init__(self, truth: TruthLink, cfg) -> None:
        self.truth = truth
        self.cfg = dataclasses.replace(cfg, host="127.0.0.1", command_port=free_port(),
                                       data_port=free_port())
        self.paused_until = -math.inf
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()),
                                        name="mocap", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def pause(self, seconds: float) -> None:
        """No frame for ``seconds`` from now (an occlusion, a stalled Motive)."""
        self.paused_until = time.monotonic() + seconds

    async def _serve(self) -> None:
        from sitl_plant.natnet import MocapSampler, NatNetServer
        from sitl_plant.physics import TruthState

        server = NatNetServer(self.cfg, [(1, "uav1")])
        await server.start()
        sampler = MocapSampler(self.cfg)
        loop = asyncio.get_running_loop()
        dt = 1.0 / self.cfg.rate_hz
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                s = self.truth.state(now)
                if s is not None and now >= self.paused_until:
                    p, v, q = s
                    ts = TruthState(now, tuple(p), tuple(v), tuple(q), (0.0, 0.0, 0.0),
                                    (0.0, 0.0, 0.0), (0.0,) * 4, False)
                    frame = sampler.sample(now, [(1, ts)])
                    if frame is not None:
                        server.queue(frame)
                        self.frames += 1
                server.flush(now, dt, loop.call_later)
                next_t += dt
                if next_t < now - 0.1:
                    next_t = now  # a long stall: no burst of catch-up frames
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        finally:
            server.close()


# ---- one flight ------------------------------------------------------------------------
def _companion_config(opts: SitlOptions, mocap: Mocap, out: Path) -> dict:
    sitl = SITLS[opts.autopilot]
    base = {"vehicle": {"id": "uav1"},
            "link": {"url": sitl.companion_url, "autopilot": opts.autopilot, "set_params": True},
            "mocap": {"server": "127.0.0.1", "command_port": mocap.cfg.command_port,
                      "data_port": mocap.cfg.data_port, "latency": opts.mocap.latency},
            "control": {"form": opts.form},
            "zenoh": {"enabled": False},
            "log": {"dir": str(out / "flights"), "level": "info"}}
    for section, values in opts.companion.items():
        base[section] = {**base.get(section, {}), **values}
    return base


def _events(out: Path) -> list:
    from companion.adapters.flightlog import read_events

    return [e for path in sorted((out / "flights").glob("*/events.jsonl")) for e in read_events(path)]


def fly(opts: SitlOptions, children, log=print) -> dict:
    """One flight on the SITL of ``opts``; the processes go through ``children``
    (``companion.lab.processes.Children``). Returns the summary (also summary.json).
    Call :func:`take_realtime` first where the host allows it."""
    sitl = SITLS[opts.autopilot]
    out = opts.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    run_dir = out / "sitl"
    run_dir.mkdir()
    t0 = time.monotonic()
    sitl_proc = None
    if opts.binary is not None:
        argv, env = sitl_command(opts, run_dir)
        sitl_proc = children.spawn(f"{opts.autopilot}-sitl", argv, out / "sitl.log", env=env,
                                   cwd=run_dir, grace=10.0)
        log(f"{opts.autopilot} SITL pid {sitl_proc.pid}: {' '.join(argv[:2])} ...")
    truth = TruthLink(sitl)
    truth.start()
    mocap = Mocap(truth, opts.mocap)
    mocap.start()
    cfg = config_from_dict(_companion_config(opts, mocap, out))
    (out / "companion.toml").write_text(describe(cfg))
    comp = children.spawn("companion", [os.sys.executable, "-m", "companion", "companion",
                                        "--config", str(out / "companion.toml")],
                          out / "companion.log", grace=SERVICE_GRACE)
    error = None
    t_follow = t_end = None
    rc = stopped = None
    try:
        while time.monotonic() - t0 < FOLLOW_TIMEOUT:
            for name, p in (("companion", comp), ("SITL", sitl_proc)):
                if p is not None and p.poll() is not None:
                    raise RuntimeError(f"the {name} stopped (exit {p.returncode})")
            t_follow = follow_time(out / "flights")
            if t_follow is not None:
                break
            time.sleep(0.5)
        if t_follow is None:
            raise RuntimeError(f"no FOLLOW within {FOLLOW_TIMEOUT:.0f} s")
        log(f"following from {t_follow - t0:.1f} s; {opts.seconds:.0f} s of field")
        outage_done = opts.mocap_outage is None
        while time.monotonic() < t_follow + opts.seconds:
            if not outage_done and time.monotonic() >= t_follow + opts.mocap_outage[0]:
                mocap.pause(opts.mocap_outage[1])
                log(f"mocap outage of {opts.mocap_outage[1]:.2f} s")
                outage_done = True
            if comp.poll() is not None:
                raise RuntimeError(f"the companion stopped (exit {comp.returncode})")
            time.sleep(0.2)
        t_end = time.monotonic()
    except RuntimeError as exc:
        error = str(exc)
        log(f"flight FAILED: {error}")
    except KeyboardInterrupt as exc:  # a signal (processes.Stopped): what flew is kept
        error, stopped = f"stopped by {exc}", exc
    finally:
        children.stop(comp)  # SIGTERM: the service lands and disarms
        rc = comp.returncode
        mocap.close()
        truth.close()
        if sitl_proc is not None:
            children.stop(sitl_proc)
    raw = truth.raw()
    np.savez_compressed(out / "reports.npz", **raw)  # as received: the flight's evidence
    rec = reconstruct(sitl, raw)
    if rec:
        np.savez_compressed(out / "truth.npz", **rec)
    s = summarise(opts, rec, out, t_follow, t_end, error, rc, time.monotonic() - t0)
    (out / "summary.json").write_text(json.dumps(s, indent=2, default=float))
    if stopped is not None:
        raise stopped
    return s


def summarise(opts: SitlOptions, rec: dict, out: Path, t_follow, t_end, error, rc,
              wall: float) -> dict:
    s: dict = {"autopilot": opts.autopilot, "form": opts.form, "params": dict(opts.params),
               "error": error, "companion_exit": rc, "duration_s": round(wall, 1)}
    s.update(tracking_figures([], [], [], math.nan, math.nan))
    events = _events(out)
    s["failsafes"] = [e.text for e in events if e.kind == "transition" and e.fields.get("failsafe")]
    s["disarmed"] = any("disarm" in e.text.lower() for e in events)
    track = [e.fields for e in events if e.kind == "tracking"]
    if track:
        last = track[-1]
        s["identified_lag_s"] = last.get("lag_s")
        s["saturated_pct"] = last.get("saturated_pct")
    if rec and t_follow is not None and t_end is not None:
        pos = rec["position"]
        s.update(tracking_figures(rec["t"], paper.radial_error(pos), pos[:, 2] - paper.CENTRE[2],
                                  t_follow, t_end))
        s["tracking_window_s"] = [round(t_follow + SETTLE_S - rec["t"][0], 2),
                                  round(t_end - rec["t"][0], 2)]
        w = (rec["t"] >= t_follow + SETTLE_S) & (rec["t"] <= t_end)
        if w.any():
            s["radial_mean_m"] = float(np.mean(paper.radial_error(pos[w])))
            s["altitude_mean_m"] = float(np.mean(pos[w, 2] - paper.CENTRE[2]))
        s["sim_clock_rate"] = float(rec["sim_rate"])
    return s
