"""Faults around the vehicle, through the real path: the autopilot (plant process)
restarted mid-flight, a flood of field updates and a slow ground station on zenoh.

One plant process, one companion process, a zenoh router process; the ground stations
are zenoh sessions in this process or (the slow one) a process of their own.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import ZenohConfig
from companion.lab.demo import _clock_offset, read_truth
from companion.adapters.flightlog import read_flight
from companion.ground.station import GroundStation
from companion.lab.loopback import fleet
from companion.service import CERT_NICE
from fields.paper import limit_cycle, radial_error
from realtime import RATE_FLOOR, STALL_S

ARENA = ((-0.2, 0.4, -1.0), (2.0, 2.6, -0.2))  # field.region (the paper's arena)


def _state_recorder(gs: GroundStation, vehicle: str) -> tuple[list, object]:
    """(arrival time, seq, mode, field_version) of each state sample, and the subscriber."""
    got: list = []

    def on_sample(sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        got.append((time.monotonic(), d["seq"], d["mode"], d["field_version"]))

    return got, gs._session.declare_subscriber(f"flatfield/{vehicle}/state", on_sample)


def _wait_mode(got: list, mode: str, timeout: float) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if got and got[-1][2] == mode:
            return got[-1][0]
        time.sleep(0.05)
    raise AssertionError(f"not {mode} within {timeout} s: last states {got[-3:]}")


@pytest.mark.timeout(180)
def test_autopilot_restarted_mid_flight_is_not_flown_until_commanded(tmp_path):
    """The plant (the autopilot and its vehicle) is SIGKILLed while following and comes
    back as a fresh boot on the ground. The service rides out the silence, sees the
    vehicle disarmed, re-acquires the mocap (a 1 m+ jump: the estimator resets), never
    arms by itself -- and flies again when a ground station commands take-off."""
    with fleet(tmp_path, [limit_cycle()], region=ARENA) as f:
        gs = GroundStation(ZenohConfig(mode="client", connect=f.router))
        got, sub = _state_recorder(gs, "uav1")
        try:
            _wait_mode(got, "follow", 40.0)
            time.sleep(2.0)
            plant = f.procs["plant"]
            argv = list(plant.args)
            plant.kill()
            plant.wait(10)
            t_kill = time.monotonic()
            time.sleep(2.0)
            argv[argv.index("--truth") + 1] = str(tmp_path / "truth2.csv")
            f.children.spawn("plant", argv, tmp_path / "plant2.log")
            t_disarmed = _wait_mode(got, "disarmed", 15.0)
            time.sleep(5.0)  # does anything arm it meanwhile?
            assert got[-1][2] == "disarmed"
            t_cmd = time.monotonic()
            reply = gs.command("uav1", "takeoff")
            assert reply.ok, reply.text
            t_follow = _wait_mode(got, "follow", 40.0)
            time.sleep(2.0)
            assert not f.dead(), {n: f.log(n)[-1500:] for n in f.dead()}
        finally:
            sub.undeclare()
            gs.close()
    truth2 = read_truth(tmp_path / "truth2.csv")
    rec = read_flight(next((tmp_path / "flights").glob("uav1-*")))
    # Never armed before the command (the restarted plant's clock starts at its boot).
    boot = t_kill + 2.0
    assert not truth2.armed[truth2.t < t_cmd - boot - 1.0].any()
    assert truth2.armed.any() and (~truth2.landed).any()
    reasons = [(e.t, e.fields.get("new"), e.fields.get("reason", "")) for e in rec.events
               if e.kind == "transition" and e.t > t_kill]
    # The mocap went with the plant: coasting -> hold, lost -> the autopilot is asked to
    # land; the rebooted one is on the ground and disarmed. Then nothing until the command.
    before_cmd = [x for x in reasons if x[0] < t_cmd]
    assert [x[1] for x in before_cmd] == ["hold", "land", "disarmed"], before_cmd
    # The estimate found the rebooted vehicle where it stands (the lost filter's grown
    # uncertainty takes the 1 m+ jump).
    at_cmd = np.searchsorted(rec.t, t_cmd)
    err = np.linalg.norm(rec.est_position[at_cmd] - truth2.position[0])
    assert err < 0.05, (rec.est_position[at_cmd], truth2.position[0])
    poses = [e.fields for e in rec.events if e.kind == "stop" and "poses" in e.fields][-1]["poses"]
    print(f"autopilot restart: disarmed seen {t_disarmed - t_kill:.1f} s after the kill "
          f"({before_cmd[-1][2]!r}); estimate {err * 1e3:.0f} mm from the rebooted vehicle, poses {poses}; after the take-off "
          f"command following again in {t_follow - t_cmd:.1f} s")


SLOW_GROUND_STATION = """
import os, signal, sys, time
from companion.config import ZenohConfig
from companion.adapters.zenoh_session import open_session, session_config
s = open_session(session_config(ZenohConfig(mode="client", connect=sys.argv[1])))
n = 0
def slow(sample):  # a ground station that takes half a second per sample
    global n
    n += 1
    time.sleep(0.5)
def done(signum, frame):  # subscribed until the test's SIGTERM
    print("received", n, "in", round(time.monotonic() - t0, 1), flush=True)
    os._exit(0)  # samples still queued behind the slow callback would hold the exit
t0 = time.monotonic()
signal.signal(signal.SIGTERM, done)
sub = s.declare_subscriber("flatfield/**", slow)
print("subscribed", flush=True)
while True:
    time.sleep(1.0)
"""


def _busiest_child(pid: int) -> dict:
    """The child process of `pid` that has used the most CPU: its pid, CPU s and nice."""
    tick = os.sysconf("SC_CLK_TCK")
    best = {"pid": None, "cpu_s": -1.0, "nice": None}
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            stat = Path(f"/proc/{child}/stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        cpu = (int(stat[11]) + int(stat[12])) / tick  # utime, stime (fields 14, 15)
        if cpu > best["cpu_s"]:
            best = {"pid": int(child), "cpu_s": cpu, "nice": int(stat[16])}  # field 19
    return best


def _flood(gs: GroundStation, seconds: float, every: float) -> list[tuple[str, object]]:
    """Field updates fired every `every` s for `seconds`, none waited for: a third valid
    (the limit cycle, radius within 5 cm of 1 m), a third infeasible (9 m/s), a third
    junk. Returns (kind, zenoh reply handler) per request."""
    from companion.adapters.bridge import FieldRequest

    sent, k = [], 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        kind = ("valid", "infeasible", "junk")[k % 3]
        if kind == "valid":
            spec = limit_cycle()
            spec["terms"][0]["radius"] = 1.0 + 0.05 * np.sin(k)
            payload = FieldRequest(spec, None, None).encode()
        elif kind == "infeasible":
            payload = FieldRequest(limit_cycle(9.0), None, None).encode()
        else:
            payload = bytes([k % 256]) * (k % 50 + 1)
        sent.append((kind, gs._session.get("flatfield/uav1/field", payload=payload, timeout=30.0)))
        k += 1
        time.sleep(every)
    return sent


@pytest.mark.timeout(180)
def test_field_update_flood_and_a_slow_ground_station_leave_the_flight_alone(tmp_path):
    """While following: a ground station that takes 0.5 s per sample subscribes to
    everything, and another fires 20 field updates a second for 6 s (valid, infeasible
    and junk). Every request gets exactly one answer (accepted, refused with a reason,
    or busy), the versions count the acceptances, the control loop keeps its rate, no
    failsafe, and the state stream to the healthy ground station has no gap."""
    from companion.adapters.bridge import FieldDecision

    with fleet(tmp_path, [limit_cycle()], region=ARENA) as f:
        gs = GroundStation(ZenohConfig(mode="client", connect=f.router))
        got, sub = _state_recorder(gs, "uav1")
        slow_log = tmp_path / "slow.log"
        f.children.spawn("slow", [sys.executable, "-c", SLOW_GROUND_STATION, f.router], slow_log,
                         grace=30.0)
        try:
            _wait_mode(got, "follow", 40.0)
            deadline = time.monotonic() + 30.0
            while "subscribed" not in slow_log.read_text() and time.monotonic() < deadline:
                assert f.procs["slow"].poll() is None, slow_log.read_text()
                time.sleep(0.1)
            assert "subscribed" in slow_log.read_text()
            time.sleep(2.0)
            t0 = time.monotonic()
            sent = _flood(gs, 6.0, 0.05)
            t1 = time.monotonic()
            answers: list[tuple[str, FieldDecision | None]] = []
            for kind, handler in sent:
                replies = [r for r in handler if r.ok is not None]
                answers.append((kind, FieldDecision.decode(replies[0].ok.payload.to_bytes())
                                if len(replies) == 1 else None))
            t_answered = time.monotonic()
            certifier = _busiest_child(f.procs["uav1"].pid)
            service_nice = os.getpriority(os.PRIO_PROCESS, f.procs["uav1"].pid)
            time.sleep(2.0)
            final = gs.show_field("uav1")
            f.children.stop("slow")  # SIGTERM: it says what it received
            out = slow_log.read_text().split("subscribed", 1)[1]
            assert not [n for n in f.dead() if n != "slow"], {n: f.log(n)[-1500:] for n in f.dead()}
        finally:
            sub.undeclare()
            gs.close()
    assert all(d is not None for _, d in answers), "a request without exactly one answer"
    accepted = [d for _, d in answers if d.accepted]
    busy = [d for _, d in answers if not d.accepted and d.reason.startswith("busy")]
    refused = [(k, d) for k, d in answers if not d.accepted and not d.reason.startswith("busy")]
    assert accepted and all(k == "valid" for k, d in answers if d.accepted)
    assert all("keeping field v" in d.reason for _, d in refused)
    assert sorted(d.version for d in accepted) == list(range(2, 2 + len(accepted)))
    assert final.version == 1 + len(accepted)
    # The certifications ran below the control loop's priority.
    assert certifier["nice"] == min(19, service_nice + CERT_NICE), (service_nice, certifier)
    # The vehicle: following throughout, no failsafe, the loop on time.
    rec = read_flight(next((tmp_path / "flights").glob("uav1-*")))
    fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")]
    assert not fs, fs
    w = (rec.t >= t0) & (rec.t <= t_answered)
    assert set(rec.mode[w]) == {"follow"}
    # The loop at its rate (fleet(): 100 Hz) through the flood, never stalled: a
    # certification waited for on the loop (about 20 ms, 20 a second) would cost 40 %.
    period = np.diff(rec.t[w])
    held = len(period) / (rec.t[w][-1] - rec.t[w][0]) / 100.0
    assert held >= RATE_FLOOR and period.max() < STALL_S, (held, period.max())
    # The healthy ground station heard every state sample through it (20 Hz, seq gaps).
    seq = np.array([s for t, s, _, _ in got if t0 <= t <= t_answered])
    gaps = int(np.sum(np.diff(seq) - 1))
    assert gaps <= 2, gaps
    truth = read_truth(tmp_path / "truth.csv")
    t_plant0 = _clock_offset(truth, rec, 0.0)
    tw = (truth.t + t_plant0 >= t0) & (truth.t + t_plant0 <= t_answered)
    rad = radial_error(truth.position[tw])
    assert np.abs(rad).max() < 0.1
    _, slow_n, _, slow_s = out.split()
    print(f"field flood: {len(answers)} requests in {t1 - t0:.1f} s -> {len(accepted)} accepted "
          f"(v2..v{final.version}), {len(busy)} busy, {len(refused)} refused; all answered "
          f"{t_answered - t1:.1f} s after the last; control rate held {held * 100:.1f} % "
          f"(p99 period {np.percentile(period, 99) * 1e3:.1f} ms, max {period.max() * 1e3:.1f} ms); state samples lost to the "
          f"healthy ground station {gaps}; the slow one took {slow_n} in {slow_s} s; radial error "
          f"max {np.abs(rad).max() * 1e3:.0f} mm (radius changes of up to 5 cm included)")
