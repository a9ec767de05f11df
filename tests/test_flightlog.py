"""Flight log: exact round trip of ticks and events, retention, a SIGKILLed writer, the tlog
read by pymavlink, and `flatfield log summary|plot` on a recorded flight."""
from __future__ import annotations

import math
import re
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common

from companion.cli import main
from companion.adapters.flightlog import FlightLog, list_flights, read_flight
from companion.flight.values import (Estimate, FlightMode, Health, Reference, Setpoint, SetpointForm,
                              TickLog, Transition)
from fields.rotation import euler_to_quat

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]


def _v(rng, s=1.0):
    return tuple(float(x) for x in rng.normal(scale=s, size=3))


def _q(rng):
    q = rng.normal(size=4)
    return tuple(float(x) for x in q / np.linalg.norm(q))


def _tick(rng, i: int) -> TickLog:
    est = Estimate(0.005 * i + 1e-7 * rng.random(), _v(rng), _v(rng), _q(rng), _v(rng),
                   list(Health)[i % 3], float(rng.random()), float(rng.random()))
    ref = None if i % 7 == 0 else Reference(_v(rng), _v(rng), _v(rng), _v(rng), _v(rng),
                                            float(rng.normal()), q=_q(rng), body_rates=_v(rng),
                                            thrust=float(rng.random() * 10))
    sp = None if i % 5 == 0 else Setpoint(_q(rng), _v(rng), float(rng.random()),
                                          float(rng.random() * 10), list(SetpointForm)[i % 2],
                                          i % 3 == 0)
    extra = {"hover_thrust": float(rng.random()), "drag": float(rng.random())}
    if i % 11 == 0:
        extra["drag"] = math.nan  # an estimate not yet available
    return TickLog(est.t, list(FlightMode)[i % len(FlightMode)], i // 50, est, ref, sp, extra)


def test_round_trip_of_ticks_and_events(tmp_path):
    rng = np.random.default_rng(1)
    ticks = [_tick(rng, i) for i in range(400)]
    with FlightLog(tmp_path, "uav1", keep=5, meta={"autopilot": "px4"}) as flog:
        for tk in ticks:
            flog.tick(tk)
        flog.transition(Transition(1.0, FlightMode.HOVER, FlightMode.HOLD, "mocap coasting",
                                   failsafe=True))
        flog.event(1.5, "field", "field updated", version=3, spec={"type": "circle"},
                   at=(1.0, 2.0, 3.0))
        flog.tick(TickLog(9.0, FlightMode.HOLD, 0, ticks[0].estimate, None, None,
                          {"hover_thrust": 0.4, "surprise": 1.0}))
    rec = read_flight(flog.path)
    assert len(rec) == 401 and rec.skipped_rows == 0
    assert rec.meta["vehicle_id"] == "uav1" and rec.meta["autopilot"] == "px4"
    for k, tk in enumerate(ticks):  # the floats written, read back: to the bit
        e = tk.estimate
        assert rec.t[k] == tk.t and rec.mode[k] == tk.mode.value
        assert rec.field_version[k] == tk.field_version
        assert tuple(rec.est_position[k]) == e.position and tuple(rec.est_q[k]) == e.q
        assert tuple(rec.est_velocity[k]) == e.velocity and tuple(rec.est_rates[k]) == e.body_rates
        assert (rec.est_health[k], rec.est_sigma[k], rec.est_age[k]) == \
            (e.health.value, e.position_sigma, e.age)
        r = tk.reference
        assert rec.has_reference[k] == (r is not None)
        if r is None:
            assert np.isnan(rec.ref_position[k]).all() and np.isnan(rec.ref_thrust[k])
        else:
            assert tuple(rec.ref_position[k]) == r.position
            assert tuple(rec.ref_velocity[k]) == r.velocity
            assert tuple(rec.ref_acceleration[k]) == r.acceleration
            assert (rec.ref_yaw[k], rec.ref_thrust[k]) == (r.yaw, r.thrust)
            assert tuple(rec.ref_q[k]) == r.q and tuple(rec.ref_rates[k]) == r.body_rates
        s = tk.setpoint
        assert rec.has_setpoint[k] == (s is not None)
        if s is None:
            assert np.isnan(rec.sp_q[k]).all() and rec.sp_form[k] == ""
        else:
            assert tuple(rec.sp_q[k]) == s.q and tuple(rec.sp_rates[k]) == s.body_rates
            assert (rec.sp_thrust[k], rec.sp_thrust_n[k]) == (s.thrust, s.thrust_n)
            assert rec.sp_form[k] == s.form.value and rec.sp_saturated[k] == s.saturated
        assert rec.extra["hover_thrust"][k] == tk.extra["hover_thrust"]
        d = tk.extra["drag"]
        assert (math.isnan(d) and math.isnan(rec.extra["drag"][k])) or rec.extra["drag"][k] == d
    assert np.isnan(rec.extra["drag"][-1])  # key missing on that tick
    kinds = [(e.kind, e.t) for e in rec.events]
    assert ("transition", 1.0) in kinds and ("field", 1.5) in kinds
    tr = next(e for e in rec.events if e.kind == "transition")
    assert tr.fields == {"old": "hover", "new": "hold", "reason": "mocap coasting",
                         "failsafe": True}
    field = next(e for e in rec.events if e.kind == "field")
    assert field.fields == {"version": 3, "spec": {"type": "circle"}, "at": [1.0, 2.0, 3.0]}
    # A value with no column is not silently lost: it is named in the events.
    assert any(e.kind == "log" and e.fields.get("keys") == ["surprise"] for e in rec.events)


def test_folder_name_and_retention(tmp_path):
    t0 = 1_700_000_000.0  # 2023-11-14T22:13:20Z
    (tmp_path / "uav2-20230101T000000-1").mkdir()      # another vehicle: untouched
    (tmp_path / "notes").mkdir()                       # not a flight: untouched
    paths = []
    for k in range(5):
        with FlightLog(tmp_path, "uav1", keep=3, clock=lambda: t0 + k) as flog:
            flog.event(0.0, "message", f"flight {k}")
        paths.append(flog.path)
    assert paths[0].name == "uav1-20231114T221320-1" and paths[4].name.endswith("24-5")
    assert [n for n, _ in list_flights(tmp_path, "uav1")] == [3, 4, 5]
    assert not paths[0].exists() and not paths[1].exists() and paths[2].exists()
    assert (tmp_path / "uav2-20230101T000000-1").exists() and (tmp_path / "notes").exists()
    assert read_flight(paths[4]).events[0].text == "flight 4"


WRITER = textwrap.dedent("""
    import sys, time
    from pymavlink.dialects.v20 import common
    from companion.adapters.flightlog import FlightLog
    from companion.flight.values import Estimate, FlightMode, Health, Setpoint, TickLog
    mav = common.MAVLink(None, srcSystem=1, srcComponent=191)
    flog = FlightLog(sys.argv[1], "uav1", keep=3)
    print(flog.path, flush=True)
    t0 = time.monotonic()
    for i in range(100000):
        t = time.monotonic() - t0
        est = Estimate(t, (i * 1e-3, 0.0, -1.0), (0.1, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                       (0.0, 0.0, 0.0), Health.FRESH)
        sp = Setpoint((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5, 7.8)
        flog.tick(TickLog(t, FlightMode.FOLLOW, 1, est, None, sp, {"hover_thrust": 0.5}))
        msg = mav.set_attitude_target_encode(i, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
        flog.tlog(int(time.time() * 1e6), msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        if i % 40 == 0:
            flog.event(t, "message", "tick", i=i)
        print(i, repr(t), flush=True)
        time.sleep(max(0.0, (i + 1) * 0.005 - (time.monotonic() - t0)))
""")


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=ROOT)
    try:
        path = Path(proc.stdout.readline().strip())
        last = None
        for line in proc.stdout:
            i, t = line.split()
            last = (int(i), float(t))
            if last[1] >= 2.5:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    n_sent, t_sent = last
    rec = read_flight(path)
    assert len(rec) > 0 and rec.skipped_rows <= 1
    missing = t_sent - rec.t[-1]
    print(f"SIGKILL at t={t_sent:.3f} s after {n_sent + 1} ticks: {len(rec)} rows on disk, "
          f"last {missing * 1000:.0f} ms lost")
    assert 0.0 <= missing <= 1.0
    assert np.all(np.diff(rec.t) > 0) and rec.est_position[-1, 0] == pytest.approx(
        (len(rec) - 1) * 1e-3)  # rows are consecutive ticks from the first
    assert all(e.kind == "message" for e in rec.events) and rec.events
    assert t_sent - rec.events[-1].t <= 1.0 + 40 * 0.005
    # The tlog as pymavlink reads it: every complete record, stamps in UNIX seconds.
    conn = mavutil.mavlink_connection(str(path / "flight.tlog"))
    msgs = []
    while (m := conn.recv_match(type="SET_ATTITUDE_TARGET")) is not None:
        msgs.append(m)
    assert len(msgs) >= len(rec) - 1
    assert [m.time_boot_ms for m in msgs] == list(range(len(msgs)))
    assert abs(msgs[-1]._timestamp - time.time()) < 60


def test_tlog_is_read_by_pymavlink(tmp_path):
    mav = common.MAVLink(None, srcSystem=1, srcComponent=191)
    t_unix = 1_700_000_000.0
    with FlightLog(tmp_path, "uav1", keep=1) as flog:
        for i in range(50):
            msg = mav.heartbeat_encode(18, 8, 0, i, 4) if i % 2 else \
                mav.att_pos_mocap_encode(i, [1, 0, 0, 0], 0.1 * i, 0.0, -1.0)
            flog.tlog(int(t_unix * 1e6) + 10_000 * i, msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256
    conn = mavutil.mavlink_connection(str(flog.path / "flight.tlog"))
    msgs = []
    while (m := conn.recv_match()) is not None:
        msgs.append(m)
    assert [m.get_type() for m in msgs] == ["ATT_POS_MOCAP", "HEARTBEAT"] * 25
    assert [round(m._timestamp, 3) for m in msgs] == [round(t_unix + 0.01 * i, 3)
                                                       for i in range(50)]
    assert msgs[3].custom_mode == 3 and msgs[4].x == pytest.approx(0.4)


def _recorded_flight(root: Path) -> Path:
    """A 200 Hz flight: 1 s hover, 2 s follow 0.1 m off the reference with setpoints tilted
    20 deg, then a failsafe hold."""
    tilted = tuple(float(x) for x in euler_to_quat(math.radians(20.0), 0.0, 0.3))
    level = (1.0, 0.0, 0.0, 0.0)
    with FlightLog(root, "uav7", keep=2) as flog:
        for i in range(800):
            t = 10.0 + 0.005 * i
            mode = FlightMode.HOVER if i < 200 else FlightMode.FOLLOW if i < 600 else FlightMode.HOLD
            if i in (200, 600):
                flog.transition(Transition(t, old, mode, "field entered" if i == 200 else
                                           "mocap coasting", failsafe=i == 600))
            old = mode
            ref_p = (math.cos(t), math.sin(t), -1.0)
            est_p = (ref_p[0] + 0.1, ref_p[1], ref_p[2]) if mode is FlightMode.FOLLOW else ref_p
            est = Estimate(t, est_p, (0.0, 0.0, 0.0), level, (0.0, 0.0, 0.0), Health.FRESH)
            ref = Reference(ref_p, (-math.sin(t), math.cos(t), 0.0), (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3, thrust=7.8)
            q = tilted if mode is FlightMode.FOLLOW else level
            sp = None if i % 4 == 3 else Setpoint(q, (0.0, 0.0, 0.0), 0.5, 7.8)
            flog.tick(TickLog(t, mode, 1, est, ref, sp, {"hover_thrust": 0.5, "drag": 0.1}))
    return flog.path


def test_log_summary_and_plot_on_a_recorded_flight(tmp_path, capsys):
    path = _recorded_flight(tmp_path)
    assert main(["log", "summary", str(path)]) == 0
    out = capsys.readouterr().out
    print(out)
    assert "vehicle uav7" in out
    assert "duration 4.00 s, 800 ticks at 200.0 Hz" in out
    assert "setpoints at 150.0 Hz" in out
    assert re.search(r"hover +1\.00 s", out) and re.search(r"follow +2\.00 s", out)
    assert "transitions: 2 (1 failsafe)" in out and "mocap coasting  [FAILSAFE]" in out
    assert "RMS 0.100 m" in out and "max tilt 20.0 deg" in out
    png = tmp_path / "flight.png"
    assert main(["log", "plot", str(path), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert main(["log", "summary", str(tmp_path)]) == 1  # not a flight folder


def test_csv_export_reads_back_as_the_same_flight_and_a_cut_record_is_dropped(tmp_path):
    """`flatfield log csv` writes what the binary records hold; a folder with that CSV
    as its ticks.csv (as flights were logged before the binary records) reads back the
    same; a record cut short by a kill is dropped, not misread."""
    import shutil

    rng = np.random.default_rng(2)
    with FlightLog(tmp_path / "a", "uav1", keep=5) as flog:
        for i in range(300):
            flog.tick(_tick(rng, i))
    rec = read_flight(flog.path)
    old = tmp_path / "old" / flog.path.name
    old.mkdir(parents=True)
    shutil.copy(flog.path / "meta.json", old / "meta.json")
    assert main(["log", "csv", str(flog.path), "-o", str(old / "ticks.csv")]) == 0
    back = read_flight(old)
    assert len(back) == len(rec) == 300 and back.skipped_rows == 0
    for name in ("t", "est_position", "est_q", "ref_position", "ref_thrust", "sp_q", "sp_thrust_n"):
        # The floats as the CSV's shortest round-trip text: the same bits again.
        assert np.array_equal(getattr(back, name), getattr(rec, name), equal_nan=True), name
    for name in ("mode", "est_health", "sp_form"):
        assert list(getattr(back, name)) == list(getattr(rec, name)), name
    assert np.array_equal(back.sp_saturated, rec.sp_saturated)
    assert np.array_equal(back.extra["drag"], rec.extra["drag"], equal_nan=True)
    with open(flog.path / "ticks.f64", "ab") as f:
        f.write(b"\x00" * 13)  # the first bytes of a record, then the kill
    cut = read_flight(flog.path)
    assert len(cut) == 300 and cut.skipped_rows == 1
    assert np.array_equal(cut.t, rec.t)
