"""`flatfield bench tick`, `loop`, `cpu`, `soak`, `soak-realtime`, `fleet`: the
companion's own figures.

* tick: one control tick as the service runs it -- estimate predicted to now, the
  field's flow derivatives, the endogenous transform, the SE(3) controller, the
  autopilot encoding and the SET_ATTITUDE_TARGET bytes -- on a vehicle following the
  paper's limit cycle (brought there in lockstep), plus the cost of fusing one mocap pose.
  Goals: tick median <= 50 us, p99 <= 300 us; pose fused median <= 60 us.
* loop: the real UDP path. The bundled plant runs as its own process; the service runs
  here at ``control.rate_hz`` = 500 with NatNet mocap at 120 Hz, takes off and follows the
  limit cycle; the figures are the tick-start jitter (how late each tick started
  against its timer's deadline or the arrival of the pose that started it), late ticks,
  and the latency from a mocap pose's arrival to the first setpoint sent after it.
  Goal: p99 tick-start jitter <= 1 ms.
* soak: a 30-minute lockstep flight: memory and speed trends, tracking per 30 s.
  Tracking figures of both soaks are taken from FOLLOW + SETTLE_S on
  (companion.lab.windows): a chunk is clipped to that, one wholly before it has none.
* soak-realtime: a 10-minute flight of the service process on the plant process over
  UDP: the service's memory, its control rate and its logs' growth per 30 s (trends).
* cpu: the service process flying the plant in real time (zenoh and logs on) at 200 and
  500 Hz: its CPU in % of one core, tick-start jitter and pose-to-setpoint latency.
* fleet: N vehicles as real processes on loopback with a zenoh router
  (companion.lab.loopback): missed control ticks and zenoh state samples lost.
"""
from __future__ import annotations

import asyncio
import statistics
import time

import numpy as np

__all__ = ["measure", "format_table", "measure_tick", "measure_loop"]

GOALS = {"tick_median_us": 50.0, "tick_p99_us": 300.0, "pose_median_us": 60.0, "loop_jitter_p99_ms": 1.0,
         "cpu_pct": {"200": 8.0, "500": 15.0}, "cpu_jitter_p99_ms": 0.5, "cpu_latency_p99_ms": 1.0}


def _pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def measure_tick(seconds: float) -> dict:
    """Time the core's tick (plus autopilot encoding and MAVLink packing) and pose fusion
    while the lockstep plant flies the limit cycle: real poses, real states."""
    import fields
    from companion.config import Config
    from companion.lab.lockstep import LockstepSim
    from companion.flight.values import FlightMode
    from fields.paper import limit_cycle
    from companion.adapters.link import MavlinkLink

    cfg = Config()
    sim = LockstepSim(cfg, fields.from_spec(limit_cycle(1.4)), start=(0.5, 0.0, 0.0))
    sim.run(12.0)  # take off, enter, follow
    core = sim.core
    # The service's own encoder; a link never opened frames each setpoint as it would
    # send it and drops it (counted in its stats).
    link = MavlinkLink(cfg.link)
    flavour = sim.flavour
    tick_us, pose_us, modes = [], [], set()
    tick, on_pose, perf = core.tick, core.on_pose, time.perf_counter
    idle = [0.0]  # s slept before each timed call

    def timed_tick(t):
        if idle[0]:
            time.sleep(idle[0])
        a = perf()
        out = tick(t)
        mask, q, rates, thrust = flavour.wire(out.setpoint, out.log.estimate.q)
        link.send_attitude_target(mask, q, rates, thrust, int(t * 1000))
        tick_us.append((perf() - a) * 1e6)
        modes.add(out.log.mode)
        return out

    def timed_pose(pose):
        if idle[0]:
            time.sleep(idle[0])
        a = perf()
        v = on_pose(pose)
        pose_us.append((perf() - a) * 1e6)
        return v

    core.tick, core.on_pose = timed_tick, timed_pose
    sim.run(seconds)
    out = {"ticks": len(tick_us), "tick_median_us": statistics.median(tick_us),
           "tick_p99_us": _pct(tick_us, 99), "tick_max_us": max(tick_us),
           "pose_median_us": statistics.median(pose_us), "pose_p99_us": _pct(pose_us, 99)}
    # As in flight: the service sleeps between ticks, and the code and data a tick uses
    # are no longer in the caches when it wakes (measured here: 2-3 times the back to
    # back time for the Python of a tick). Each call after a sleep of about the idle
    # between two ticks at 200 Hz.
    tick_us.clear()
    pose_us.clear()
    idle[0] = FLIGHT_IDLE_S
    sim.run(min(seconds, 5.0))
    assert modes == {FlightMode.FOLLOW}, modes
    return {**out, "flight_tick_median_us": statistics.median(tick_us),
            "flight_pose_median_us": statistics.median(pose_us)}


FLIGHT_IDLE_S = 0.004  # s: 200 Hz ticks less a tick's work


def measure_loop(follow_s: float, rate_hz: float = 500.0) -> dict:
    import tempfile
    from pathlib import Path

    from companion.config import config_from_dict
    from companion.lab.demo import free_port, plant_command
    from companion.lab.processes import Children
    from companion.service import CompanionService, run_service
    from companion.flight.values import FlightMode

    with tempfile.TemporaryDirectory() as tmp, Children() as children:
        p = {k: free_port() for k in ("mavlink", "local", "natnet", "data")}
        children.spawn("plant", plant_command(
            "--mavlink", f"udp://127.0.0.1:{p['mavlink']}?local={p['local']}",
            "--natnet", f"127.0.0.1:{p['natnet']}:{p['data']}"), Path(tmp) / "plant.log")
        cfg = config_from_dict({
            "control": {"rate_hz": rate_hz},
            "link": {"url": f"udpin:127.0.0.1:{p['mavlink']}"},
            "mocap": {"command_port": p["natnet"], "data_port": p["data"]},
            "zenoh": {"enabled": False}, "log": {"dir": tmp}})
        service = CompanionService(cfg)

        async def main():
            stop = asyncio.Event()
            task = asyncio.ensure_future(service.run(stop))
            t_end = None
            while not task.done():
                await asyncio.sleep(0.1)
                mode = service.core.supervisor.mode if service.core else None
                if mode is FlightMode.FOLLOW and t_end is None:
                    t_end = time.monotonic() + follow_s
                    service.stats.lateness.clear()
                    service.stats.pose_to_setpoint.clear()
                    service.stats.compute.clear()
                    ticks0 = service.stats.ticks
                if t_end is not None and time.monotonic() >= t_end:
                    stats = service.stats
                    snap = (list(stats.lateness), list(stats.pose_to_setpoint),
                            list(stats.compute), stats.ticks - ticks0, stats.overruns)
                    stop.set()
                    await task
                    return snap
            raise RuntimeError(f"the service stopped before following (exit {task.result()})")

        # The service runs here: a signal cancels it (run_service), then the plant stops.
        lateness, latency, compute, ticks, overruns = run_service(main())
    jitter = [x * 1e3 for x in lateness]
    return {"rate_hz": rate_hz, "follow_s": follow_s, "ticks": ticks,
            "achieved_hz": ticks / follow_s, "overruns": overruns,
            "jitter_p50_ms": _pct(jitter, 50), "jitter_p99_ms": _pct(jitter, 99),
            "jitter_max_ms": max(jitter) if jitter else float("nan"),
            "compute_p50_us": _pct(compute, 50) * 1e6, "compute_p99_us": _pct(compute, 99) * 1e6,
            "pose_to_setpoint_p50_ms": _pct(latency, 50) * 1e3,
            "pose_to_setpoint_p99_ms": _pct(latency, 99) * 1e3}


def measure(quick: bool = False, what: str = "tick") -> dict:
    if what == "soak":
        return {"quick": quick, "goals": GOALS, **measure_soak(2.0 if quick else 30.0)}
    if what == "soak_realtime":
        return {"quick": quick, "goals": GOALS,
                **measure_soak_realtime(0.5 if quick else 10.0, 10.0 if quick else 30.0)}
    if what == "fleet":
        return {"what": "fleet", "quick": quick, "goals": GOALS,
                **measure_fleet(3 if quick else 10, 10.0 if quick else 20.0)}
    if what == "cpu":
        return {"what": "cpu", "quick": quick, "goals": GOALS,
                **measure_cpu(20.0 if quick else 60.0)}
    if what == "tick":
        return {"what": "tick", "quick": quick, "goals": GOALS,
                **measure_tick(5.0 if quick else 30.0)}
    return {"what": "loop", "quick": quick, "goals": GOALS,
            **measure_loop(4.0 if quick else 15.0)}


def _tracking_lines(f: dict, per: str) -> list[str]:
    """The soaks' last lines: radial error per chunk, failsafes."""
    return [f"  radial RMS per {per}: first {f['radial_rms_mm_first']:.2f} mm, last "
            f"{f['radial_rms_mm_last']:.2f} mm, worst {f['radial_rms_mm_max']:.2f} mm; "
            f"largest radial error {f['radial_max_mm_max']:.2f} mm",
            f"  failsafes: {f['failsafes'] or 'none'}"]


def _chunk_tracking(t, position, t_follow: float, t0: float, t1: float) -> dict:
    """Radial and altitude figures (companion.lab.windows) of the truth samples in one
    chunk [t0, t1], clipped to start no earlier than FOLLOW + SETTLE_S (nan: no FOLLOW)."""
    from companion.lab.windows import SETTLE_S, figures_over
    from fields.paper import CENTRE, radial_error

    start = float(np.maximum(t_follow + SETTLE_S, t0))  # nan stays nan
    return figures_over(t, radial_error(position), position[:, 2] - CENTRE[2], start, t1)


def _tracking_summary(chunks: list[dict]) -> dict:
    """First, last and worst radial RMS (mm) and the largest radial error (mm) over the
    chunks; no chunk: nan (a check on them fails)."""
    rms = [c["radial_rms_m"] * 1e3 for c in chunks]
    top = [c["radial_max_m"] * 1e3 for c in chunks]
    nan = float("nan")
    return {"radial_rms_mm": rms, "radial_max_mm": top,
            "radial_rms_mm_first": rms[0] if rms else nan,
            "radial_rms_mm_last": rms[-1] if rms else nan,
            "radial_rms_mm_max": float(np.max(rms)) if rms else nan,  # nan if any is nan
            "radial_max_mm_max": float(np.max(top)) if top else nan}


def format_table(f: dict) -> str:
    g = f["goals"]
    if f["what"] == "soak":
        return "\n".join([
            f"lockstep soak: {f['minutes']:.1f} min of the limit cycle",
            f"  resident memory {f['rss_mb_first']:.1f} -> {f['rss_mb_last']:.1f} MB "
            f"(slope {f['rss_slope_mb_per_min']:+.3f} MB/min)",
            f"  wall per 30 s of flight {f['wall_s_per_30s_first']:.2f} -> "
            f"{f['wall_s_per_30s_last']:.2f} s (slope {f['wall_slope_s_per_min']:+.4f} s/min)",
            *_tracking_lines(f, "30 s")])
    if f["what"] == "soak_realtime":
        return "\n".join([
            f"real-time soak: {f['minutes']:.1f} min of the limit cycle, service and plant "
            f"processes over UDP, {f['rate_hz']:.0f} Hz control ({f['chunk_s']:.0f} s chunks)",
            f"  service resident memory {f['rss_mb_first']:.1f} -> {f['rss_mb_last']:.1f} MB "
            f"(slope {f['rss_slope_mb_per_min']:+.3f} MB/min; second half "
            f"{f['rss_slope_second_half_mb_per_min']:+.3f} MB/min)",
            f"  control rate {f['tick_hz_first']:.1f} -> {f['tick_hz_last']:.1f} Hz (slope "
            f"{f['tick_hz_slope_per_min']:+.3f} Hz/min, lowest chunk {f['tick_hz_min']:.1f})",
            f"  logs {f['log_mb']:.1f} MB: {f['log_kb_per_min']:.0f} kB/min, "
            f"{f['log_bytes_per_tick_first']:.0f} -> {f['log_bytes_per_tick_last']:.0f} bytes "
            f"per tick (flight log + tlog)",
            *_tracking_lines(f, "chunk")])
    if f["what"] == "fleet":
        return "\n".join([
            f"fleet on loopback: {f['vehicles']} vehicles at {f['rate_hz']:.0f} Hz, "
            f"{f['following']} following, measured over {f['window_s']:.0f} s"
            + (f"; stopped: {', '.join(f['stopped_processes'])}" if f["stopped_processes"] else ""),
            f"  missed control ticks: mean {f['missed_ticks_mean'] * 100:.1f} %, "
            f"worst vehicle {f['missed_ticks_max'] * 100:.1f} %",
            f"  zenoh state samples lost: mean {f['state_loss_mean'] * 100:.2f} %, "
            f"worst vehicle {f['state_loss_max'] * 100:.2f} %"])
    if f["what"] == "cpu":
        lines = [f"service process CPU, flying the plant in real time ({f['seconds']:.0f} s of the "
                 "limit cycle, mocap 120 Hz, zenoh, flight log and tlog on)"]
        for rate, r in f["rates"].items():
            lines.append(
                f"  {float(rate):.0f} Hz: CPU {r['cpu_pct']:.1f} % of one core (worst 10 s "
                f"{r['cpu_pct_max']:.1f} %; goal <= {g['cpu_pct'][rate]:.0f}), {r['rate_hz']:.1f} Hz "
                f"achieved, {r['overruns']} late ticks; tick-start jitter p50 "
                f"{r['jitter_p50_ms']:.3f} ms, p99 {r['jitter_p99_ms']:.3f} ms (goal <= "
                f"{g['cpu_jitter_p99_ms']:.1f}); pose to setpoint p50 {r['latency_p50_ms']:.2f} ms, "
                f"p99 {r['latency_p99_ms']:.2f} ms (goal <= {g['cpu_latency_p99_ms']:.0f}); "
                f"tick work p50 {r['compute_p50_ms']:.3f} ms, p99 {r['compute_p99_ms']:.3f} ms; "
                f"control thread {'SCHED_FIFO' if r['realtime'] else 'normal scheduler'}"
                + (f"; stopped: {', '.join(r['stopped_processes'])}" if r["stopped_processes"] else ""))
        return "\n".join(lines)
    if f["what"] == "tick":
        return "\n".join([
            "companion control tick" + (" (quick)" if f["quick"] else ""),
            f"  estimate -> field -> flatness -> SE(3) -> MAVLink bytes, {f['ticks']} ticks:",
            f"    median {f['tick_median_us']:7.1f} us   (goal <= {g['tick_median_us']:.0f})",
            f"    p99    {f['tick_p99_us']:7.1f} us   (goal <= {g['tick_p99_us']:.0f})",
            f"    max    {f['tick_max_us']:7.1f} us",
            f"  mocap pose fused: median {f['pose_median_us']:.1f} us (goal <= {g['pose_median_us']:.0f}), "
            f"p99 {f['pose_p99_us']:.1f} us",
            f"  as in flight, each after {FLIGHT_IDLE_S * 1e3:.0f} ms asleep: tick median "
            f"{f['flight_tick_median_us']:.1f} us, pose fused median {f['flight_pose_median_us']:.1f} us"])
    return "\n".join([
        "companion loop over UDP" + (" (quick)" if f["quick"] else ""),
        f"  {f['rate_hz']:.0f} Hz for {f['follow_s']:.0f} s following the limit cycle: "
        f"{f['achieved_hz']:.1f} Hz achieved, {f['overruns']} late ticks",
        f"  tick-start jitter: p50 {f['jitter_p50_ms']:.3f} ms, p99 {f['jitter_p99_ms']:.3f} ms "
        f"(goal <= {g['loop_jitter_p99_ms']:.0f}), max {f['jitter_max_ms']:.2f} ms",
        f"  tick compute: p50 {f['compute_p50_us']:.0f} us, p99 {f['compute_p99_us']:.0f} us",
        f"  mocap arrival -> setpoint sent: p50 {f['pose_to_setpoint_p50_ms']:.2f} ms, "
        f"p99 {f['pose_to_setpoint_p99_ms']:.2f} ms"])


def measure_fleet(n: int, seconds: float, rate_hz: float = 100.0) -> dict:
    """N vehicles on loopback (companion.lab.loopback), each holding its own point in the
    field (an attractor at its start, in FOLLOW): per companion the control ticks missed
    against rate_hz (from its flight log), and the zenoh state samples lost on the way to
    a ground station (gaps in each vehicle's state sequence numbers)."""
    import tempfile
    from pathlib import Path

    from companion.adapters.bridge import VehicleState
    from companion.config import ZenohConfig
    from companion.adapters.flightlog import read_flight
    from companion.lab.loopback import fleet
    from companion.adapters.zenoh_session import open_session, session_config

    def hold(i):
        return {"type": "sum", "terms": [
            {"type": "attractor", "at": [0.0, float(i), -0.5], "amplitude": 1.2, "sigma": 0.8,
             "planar": True}, {"type": "altitude_hold", "z": -0.5, "gain": 1.5}]}

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        region = ((-1.0, -1.0, -1.0), (1.0, float(n), -0.2))
        # The plant lines the vehicles up 1 m apart along y: the geofence holds them all
        # (the default's 5 m would put the sixth on, and the rest beyond, its edge).
        fence = {"failsafe": {"geofence_min": [-3.0, -3.0, -2.5],
                              "geofence_max": [3.0, float(n) + 2.0, 0.2]}}
        with fleet(folder, [hold(i) for i in range(n)], rate_hz=rate_hz, region=region,
                   physics_hz=500.0, config=fence) as f:
            gs = open_session(session_config(ZenohConfig(mode="client", connect=f.router)))
            seen: dict[str, list] = {}

            def on_state(sample):
                try:
                    st = VehicleState.decode(sample.payload.to_bytes())
                except Exception:  # noqa: BLE001 - counted as lost
                    return
                seen.setdefault(st.vehicle_id, []).append((st.seq, st.mode))

            sub = gs.declare_subscriber("flatfield/*/state", on_state)
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline:  # all following
                if len(seen) == n and all(v and v[-1][1] == "follow" for v in seen.values()):
                    break
                time.sleep(0.5)
            following = sum(bool(v) and v[-1][1] == "follow" for v in seen.values())
            mark = {k: len(v) for k, v in seen.items()}
            t0 = time.monotonic()
            time.sleep(seconds)
            window = time.monotonic() - t0
            sub.undeclare()
            gs.close()
            dead = f.dead()
        lost = []
        for vid, samples in seen.items():
            seqs = [s for s, _ in samples[mark.get(vid, 0):]]
            if len(seqs) > 1:
                lost.append(1.0 - len(set(seqs)) / (max(seqs) - min(seqs) + 1))
        missed = []
        for d in sorted((folder / "flights").glob("uav*")):
            rec = read_flight(d)
            w = rec.t[rec.mode == "follow"]
            if len(w) > 10:
                missed.append(_missed_periods(w, rate_hz))
    return {"vehicles": n, "rate_hz": rate_hz, "window_s": window, "following": following,
            "stopped_processes": dead,
            "missed_ticks_mean": float(np.mean(missed)) if missed else float("nan"),
            "missed_ticks_max": float(np.max(missed)) if missed else float("nan"),
            "state_loss_mean": float(np.mean(lost)) if lost else float("nan"),
            "state_loss_max": float(np.max(lost)) if lost else float("nan")}


def _missed_periods(t: np.ndarray, rate_hz: float) -> float:
    """The fraction of control periods over ``t`` (tick times, s) in which no tick came:
    a gap of k periods (rounded) between two ticks missed k - 1 of them. Counted from the
    gaps, not from the number of ticks, because poses start ticks of their own
    (companion.service): a vehicle can tick more often than rate_hz and still miss some."""
    gaps = np.diff(t) * rate_hz
    return float(np.sum(np.maximum(np.rint(gaps) - 1.0, 0.0)) / max((t[-1] - t[0]) * rate_hz, 1.0))


CPU_SETTLE_S = 5.0  # s after FOLLOW starts before the CPU window (the entry's compiles)


def measure_cpu(seconds: float, rates=(200.0, 500.0)) -> dict:
    """The service process as it flies: the plant, a zenoh router and the service each a
    process of their own (companion.lab.loopback, one vehicle), mocap at 120 Hz, zenoh,
    the flight log and the tlog on. Per control rate, the service's own "loop" events
    (companion.adapters.pacing.LoopStats.report, every LOOP_REPORT_S) over ``seconds``
    of the limit cycle from FOLLOW + CPU_SETTLE_S: CPU in % of one core (its own
    rusage, all its threads), tick-start jitter and mocap-arrival-to-setpoint latency
    (p50 as the median of the reports', p99 as the worst report's)."""
    import tempfile
    from pathlib import Path

    from companion.lab.loopback import fleet
    from companion.lab.windows import follow_time
    from companion.service import LOOP_REPORT_S
    from fields.paper import limit_cycle

    arena = ((-0.2, 0.4, -1.0), (2.0, 2.6, -0.2))
    out = {"seconds": seconds, "rates": {}}
    for rate in rates:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            with fleet(folder, [limit_cycle()], rate_hz=rate, region=arena,
                       physics_hz=1000.0) as f:
                t_follow, deadline = None, time.monotonic() + 90.0
                while t_follow is None and time.monotonic() < deadline and not f.dead():
                    time.sleep(0.5)
                    t_follow = follow_time(folder / "flights")
                if t_follow is None:
                    raise RuntimeError(f"the service never followed the field: {f.dead()}")
                t0 = t_follow + CPU_SETTLE_S
                need = max(1, round(seconds / LOOP_REPORT_S))
                w: list[dict] = []
                while not f.dead() and len(w) < need:
                    time.sleep(1.0)
                    # Whole reports after t0 (each covers the window_s before its t).
                    w = [e for e in _events(folder / "flights", "loop")
                         if e["t"] - e["window_s"] >= t0 - 1e-6][:need]
                dead = f.dead()
                sched = _events(folder / "flights", "scheduler")

        def over(key: str, how) -> float:
            return float(how([e[key] for e in w])) if w else float("nan")

        out["rates"][f"{rate:g}"] = {
            "reports": len(w), "stopped_processes": dead,
            "realtime": bool(sched and sched[0]["realtime"]),  # pacing.realtime granted
            "cpu_pct": over("cpu_pct", np.mean), "cpu_pct_max": over("cpu_pct", np.max),
            "rate_hz": over("rate_hz", np.mean),
            "overruns": int(sum(e["overruns"] for e in w)),
            **{f"{k}_{p}_ms": over(f"{k}_{p}_ms", np.median if p == "p50" else np.max)
               for k in ("jitter", "latency", "compute") for p in ("p50", "p99")}}
    return out


def _events(flights, kind: str) -> list[dict]:
    """The events of one kind from the (one) flight under ``flights``, as dicts."""
    from companion.adapters.flightlog import read_events

    return [{"t": e.t, **e.fields} for path in sorted(flights.glob("*/events.jsonl"))
            for e in read_events(path) if e.kind == kind]


def _rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6  # resident pages


def measure_soak(minutes: float) -> dict:
    """A long lockstep flight of the limit cycle in 30 s chunks: resident memory and wall
    time per chunk (their slopes: a leak or a slow-down shows as a trend), and the
    tracking error per chunk (from the plant's truth, from FOLLOW + SETTLE_S on)."""
    import fields
    from companion.config import Config
    from companion.flight.values import FlightMode
    from companion.lab.lockstep import LockstepSim
    from fields.paper import limit_cycle

    sim = LockstepSim(Config(), fields.from_spec(limit_cycle(1.4)), start=(0.5, 0.0, 0.0))
    r = sim.run(15.0)  # take off, entry, on the cycle
    t_follow = next((t for t, m in zip(r.t, r.modes) if m is FlightMode.FOLLOW), float("nan"))
    chunks = max(2, int(minutes * 2))
    rss, wall, track = [], [], []
    for _ in range(chunks):
        a = time.perf_counter()
        r = sim.run(30.0, truth_hz=20.0)
        wall.append(time.perf_counter() - a)
        rss.append(_rss_mb())
        track.append(_chunk_tracking(r.t, r.position, t_follow, r.t[0], r.t[-1]))
    m = np.arange(chunks) * 0.5  # minutes of flight
    return {"what": "soak", "minutes": chunks * 0.5, "rss_mb_first": rss[0], "rss_mb_last": rss[-1],
            "rss_slope_mb_per_min": float(np.polyfit(m, rss, 1)[0]),
            "wall_s_per_30s_first": wall[0], "wall_s_per_30s_last": wall[-1],
            "wall_slope_s_per_min": float(np.polyfit(m, wall, 1)[0]),
            **_tracking_summary(track),
            "failsafes": [t.reason for t in sim.core.supervisor.transitions if t.failsafe]}


def measure_soak_realtime(minutes: float, chunk_s: float = 30.0, rate_hz: float = 200.0,
                          settle: float = 15.0) -> dict:
    """The service as a real process flying the plant process (companion.lab.loopback.solo)
    for ``minutes`` of the limit cycle after take-off and entry (the chunks start
    ``settle`` s after the processes do), in chunks of chunk_s: the
    service's resident memory and its logs' size at each chunk's end, then from the
    flight log the ticks per chunk (the control rate: a drift shows as a slope) and from
    the plant's truth the radial error per chunk, from FOLLOW + SETTLE_S on (as the flight
    log times FOLLOW; ``settle`` does not choose the tracking window). Bytes per tick stay
    flat if the logs hold what they should and nothing else grows."""
    import tempfile
    from pathlib import Path

    from companion.lab.demo import _clock_offset, read_truth
    from companion.adapters.flightlog import read_flight
    from companion.lab.loopback import solo
    from companion.lab.windows import SETTLE_S

    chunks = max(2, int(round(minutes * 60.0 / chunk_s)))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with solo(folder, {"control": {"rate_hz": rate_hz}}) as v:
            def mark() -> tuple[float, float, int]:  # (monotonic s, service RSS MB, log bytes)
                size = sum(p.stat().st_size for p in v.flights.rglob("*") if p.is_file())
                return time.monotonic(), _rss_mb(v.companion.pid), size

            time.sleep(settle)  # take-off, entry, on the cycle
            marks = [mark()]
            for _ in range(chunks):
                time.sleep(chunk_s)
                marks.append(mark())
            if v.companion.poll() is not None:
                raise RuntimeError((folder / "companion.log").read_text()[-2000:])
        rec = read_flight(next(v.flights.glob("uav1-*")))
        truth = read_truth(v.truth)
    t_plant0 = _clock_offset(truth, rec, 0.0)
    following = rec.t[rec.mode == "follow"]
    t_follow = float(following[0]) if len(following) else float("nan")  # monotonic s
    hz, per_tick, track = [], [], []
    for (ta, _, sa), (tb, _, sb) in zip(marks, marks[1:]):
        n = int(np.count_nonzero((rec.t >= ta) & (rec.t < tb)))
        hz.append(n / (tb - ta))
        per_tick.append((sb - sa) / max(n, 1))
        if tb > t_follow + SETTLE_S:  # a chunk wholly before the window has no figures
            track.append(_chunk_tracking(truth.t + t_plant0, truth.position, t_follow, ta, tb))
    m = np.array([t for t, _, _ in marks]) - marks[0][0]
    m /= 60.0
    rss = [r for _, r, _ in marks]
    return {"what": "soak_realtime", "minutes": float(m[-1]), "chunk_s": chunk_s,
            "rate_hz": rate_hz, "rss_mb_first": rss[0], "rss_mb_last": rss[-1],
            "rss_slope_mb_per_min": float(np.polyfit(m, rss, 1)[0]),
            "rss_slope_second_half_mb_per_min": float(np.polyfit(m[len(m) // 2:],
                                                                 rss[len(m) // 2:], 1)[0]),
            "rss_mb": rss, "tick_hz": hz,
            "tick_hz_first": hz[0], "tick_hz_last": hz[-1], "tick_hz_min": min(hz),
            "tick_hz_slope_per_min": float(np.polyfit(m[1:], hz, 1)[0]),
            "log_mb": marks[-1][2] / 1e6,
            "log_kb_per_min": (marks[-1][2] - marks[0][2]) / 1e3 / m[-1],
            "log_bytes_per_tick_first": per_tick[0], "log_bytes_per_tick_last": per_tick[-1],
            **_tracking_summary(track),
            "failsafes": [e.text for e in rec.events
                          if e.kind == "transition" and e.fields.get("failsafe")]}
