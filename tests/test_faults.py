"""Faults injected through the real path (processes, signals, sockets), each with the
safe behaviour asserted; and bounded fuzzing of configuration input."""
from __future__ import annotations

import math
import random
import signal
import socket
import sys
import time
import traceback

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from companion.config import Config, ConfigError, config_from_dict
from companion.lab.demo import SERVICE_GRACE, _clock_offset, free_port, read_truth
from companion.adapters.flightlog import read_flight
from companion.lab.loopback import solo
from companion.lab.windows import SETTLE_S
from realtime import STALL_S, wait_for_mode

# Faults the test injects start once the service is on the limit cycle: 2 s after it
# starts following (the entry hands over about 1 s off the circle).
ON_CYCLE_S = 2.0
T_FAULT = 13.0  # s of plant time, for faults the plant schedules
# m/s down that only a fall reaches: the fastest descent either autopilot commands is
# PX4's MPC_Z_VEL_MAX_DN (1.5 m/s; its landing 0.7, ArduPilot's LAND_SPEED 0.5, ours
# 0.3), and a vehicle falling from the 0.5 m flight height passes it after 0.15 s. A
# landing's own transient was measured at 1.0 m/s.
FALL_VZ = 1.5


def _on_field(v) -> None:
    """Wait until the service of `v` (a loopback.Solo) follows the field and is on the
    cycle, still running. Start-up takes about 9 s on an idle machine; 60 s is the bound
    on a busy one."""
    wait_for_mode(v.flights, "follow", 60.0, alive=lambda: v.companion.poll() is None)
    time.sleep(ON_CYCLE_S)
    assert v.companion.poll() is None, (v.folder / "companion.log").read_text()[-2000:]


# s the restarted service is watched once it has the link: a wrong take-off from the
# ground would be under way by then (the offboard grace, 1.5 s, the arm, then the climb:
# about 3 s from the link to TAKEOFF), and an airborne vehicle is taken over in hold at
# the first fresh pose, a frame (8 ms) after the link.
RESTART_WATCH_S = 6.0


@pytest.mark.timeout(180)
def test_sigkill_mid_flight_then_restart_takes_over_in_hold(tmp_path):
    """The service is killed (SIGKILL: no clean-up) while following; the autopilot runs
    its offboard-loss failsafe; a restarted service finds the vehicle armed and airborne
    and takes over in hold, or landed and waits for a command -- never a second take-off,
    never a fall. The killed run's flight log reads back to within a second of the kill."""
    argv = [sys.executable, "-m", "companion", "companion", "--config", str(tmp_path / "uav1.toml")]
    with solo(tmp_path) as v:
        _on_field(v)
        v.companion.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        v.companion.wait(10)
        time.sleep(0.5)
        # Started last, stopped first on the way out of solo (SIGTERM: it lands).
        second = v.children.spawn("second", argv, tmp_path / "second.log", grace=SERVICE_GRACE)
        # The restarted run (the second folder) has the link, then is watched.
        wait_for_mode(v.flights, "preflight", 60.0, runs="uav1-*-2",
                      alive=lambda: second.poll() is None)
        time.sleep(RESTART_WATCH_S)
        assert second.poll() is None, (tmp_path / "second.log").read_text()[-2000:]
    runs = sorted((tmp_path / "flights").glob("uav1-*"), key=lambda d: int(d.name.rsplit("-", 1)[1]))
    assert len(runs) == 2
    killed, restarted = read_flight(runs[0]), read_flight(runs[1])
    assert "follow" in set(killed.mode)
    assert t_kill - killed.t[-1] < 1.0  # at most the last second lost
    reasons = [e.fields.get("reason", "") for e in restarted.events if e.kind == "transition"]
    assert "takeoff" not in set(restarted.mode)
    # The vision the autopilot fuses was forwarded by the killed service, so how long
    # the restart takes (a busy machine: longer) decides what PX4 does meanwhile: hold,
    # or land for want of a position. Still flying when the restarted service met it: it
    # takes over in hold; landed: it waits for a command (the killed run had no orderly
    # stop). Either way no fall, no second take-off.
    truth = read_truth(tmp_path / "truth.csv")
    t_plant0 = _clock_offset(truth, restarted, 0.0)
    met = restarted.t[0] - t_plant0  # plant time of the restarted service's first tick
    airborne = not truth.landed[np.searchsorted(truth.t, met)]
    if airborne:
        assert any("airborne" in r and "hold" in r for r in reasons), reasons
    else:
        starts = [e.text for e in restarted.events if e.kind == "start"]
        assert any("no take-off without a command" in x for x in starts), starts
    vz = np.diff(truth.position[:, 2]) / np.diff(truth.t)
    assert np.max(vz) < FALL_VZ
    print(f"killed run: last tick {t_kill - killed.t[-1]:.2f} s before the kill; restarted run "
          f"met the vehicle {'airborne' if airborne else 'landed'}: {reasons[:2]!r}")


_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
    | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4),
    max_leaves=10)
_sections = st.sampled_from([f for f in Config.__dataclass_fields__] + ["bogus"])


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(_sections, st.dictionaries(st.text(max_size=16) | st.sampled_from(
    ["rate_hz", "kx", "mass", "url", "geofence_min", "spec", "lead", "coast_after",
     "state_hz", "level"]), _values, max_size=4), max_size=4))
@pytest.mark.lockstep
def test_any_config_input_is_accepted_or_refused_with_the_key_named(data):
    try:
        cfg = config_from_dict(data)
    except ConfigError as exc:
        assert str(exc) and len(str(exc)) < 300
        first = str(exc).split(":")[0]
        assert first.split(".")[0] in data or first.startswith(("config", "vehicle", "estimator",
                                                                  "failsafe", "field"))
    else:
        assert isinstance(cfg, Config)


class _Relay:
    """A UDP relay between the plant and the companion that can cut the MAVLink link
    (both directions) while the mocap keeps streaming: a radio dropping out."""

    def __init__(self, companion_port: int) -> None:
        import threading

        self.to_companion = ("127.0.0.1", companion_port)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the plant talks to a
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the companion talks to b
        self.b.bind(("127.0.0.1", 0))
        for s in (self.a, self.b):
            s.settimeout(0.05)
        self.port = self.a.getsockname()[1]
        self.plant_addr = None
        self.cut = False
        self.loss = self.duplicate = self.reorder = 0.0  # probabilities per datagram
        self.dropped = self.duplicated = self.reordered = 0
        self._rng = random.Random(7)
        self._held = {True: None, False: None}
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._pump, args=(self.a, True), daemon=True),
                         threading.Thread(target=self._pump, args=(self.b, False), daemon=True)]
        for t in self._threads:
            t.start()

    def _pump(self, sock, from_plant: bool) -> None:
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            if from_plant:
                self.plant_addr = addr
            rng = self._rng
            if self.cut or rng.random() < self.loss:
                self.dropped += 1
                continue
            out = [data]
            if rng.random() < self.duplicate:
                out.append(data)
                self.duplicated += 1
            if self._held[from_plant] is not None:  # a held datagram goes out after this one
                out.append(self._held[from_plant])
                self._held[from_plant] = None
            elif rng.random() < self.reorder:
                self._held[from_plant] = out.pop(0)
                self.reordered += 1
            for d in out:
                if from_plant:
                    self.b.sendto(d, self.to_companion)
                elif self.plant_addr is not None:
                    self.a.sendto(d, self.plant_addr)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self.a.close()
        self.b.close()


class _Phases:
    """Faults injected in turn into one flight, so that the take-off and the landing are
    paid once: each phase's marks (service clock, counts) by name, or why it failed. A
    phase after a failed one does not run; a test asking for it is told which phase
    failed and how."""

    def __init__(self, folder) -> None:
        self.folder = folder
        self.marks: dict[str, dict] = {}
        self.failed: tuple[str, str] | None = None
        self.rec = self.truth = None

    def run(self, name: str, phase) -> None:
        if self.failed is not None:
            return
        try:
            self.marks[name] = phase() or {}
        except Exception:
            self.failed = (name, traceback.format_exc(limit=-3))

    def of(self, name: str) -> dict:
        """The marks of phase `name`; fails naming the phase that failed at or before it."""
        if name not in self.marks:
            where, why = self.failed or (name, "not run")
            log = (self.folder / "companion.log").read_text()[-1500:]
            raise AssertionError(f"the shared flight failed in the phase {where!r}, so "
                                 f"{name!r} has no result:\n{why}\ncompanion log:\n{log}")
        return self.marks[name]

    def read(self) -> None:
        runs = list((self.folder / "flights").glob("uav1-*"))
        if runs and (self.folder / "truth.csv").exists():
            self.rec, self.truth = read_flight(runs[0]), read_truth(self.folder / "truth.csv")


def _hostile_mocap(v, group: str) -> dict:
    """For 4 s a second sender floods the NatNet multicast group at 5x the frame rate
    with NaN and denormalised quaternions, a wrong rigid-body id, single 1 m jumps, a
    frozen (repeated) frame and absurd timestamps; 1 s after. Returns the window and
    what was sent, by kind."""
    from fields.paper import CENTRE, RADIUS
    from sitl_plant.natnet import MocapFrame, RigidBodySample, encode_frame, ned_to_motive

    sent: dict[str, int] = {}
    on_circle = ned_to_motive((CENTRE[0] + RADIUS, CENTRE[1], CENTRE[2]),
                              (1.0, 0.0, 0.0, 0.0))  # Motive position and quaternion
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 4.0:
            k += 1
            # Single 1 m jumps 10 times a second; the rest a flood of the other kinds.
            kind = "jump" if k % 60 == 0 else ("nan", "denormalised", "wrong_id", "frozen",
                                               "clock")[k % 5]
            pos, q = on_circle
            rb_id, frame_no, t_exp = 1, 10**7 + k, 0.0
            if kind == "nan":
                q = (math.nan, q[1], q[2], q[3])
            elif kind == "denormalised":
                q = (0.0, 0.0, 0.0, 2.0)
            elif kind == "wrong_id":
                rb_id = 7
            elif kind == "frozen":
                frame_no = 1
            elif kind == "clock":
                t_exp = 1e9
            elif kind == "jump":  # 1 m outside the circle
                pos = (pos[0] + 1.0, pos[1], pos[2])
            frame = MocapFrame(frame_no, t_exp, t_exp, (RigidBodySample(rb_id, pos, q, 0.0, True),))
            tx.sendto(encode_frame(frame), (group, v.ports["data"]))
            sent[kind] = sent.get(kind, 0) + 1
            time.sleep(1 / 600)
        t1 = time.monotonic()
    time.sleep(1.0)
    assert v.companion.poll() is None
    return {"t0": t0, "t1": t1, "sent": sent}


def _lossy(v, relay) -> dict:
    """20 % lost, 10 % duplicated, 10 % reordered each way for 8 s; 1 s clean after."""
    before = relay.dropped, relay.duplicated, relay.reordered
    relay.loss, relay.duplicate, relay.reorder = 0.2, 0.1, 0.1
    t0 = time.monotonic()
    time.sleep(8.0)
    t1 = time.monotonic()
    relay.loss = relay.duplicate = relay.reorder = 0.0
    time.sleep(1.0)
    assert v.companion.poll() is None
    counts = [a - b for a, b in zip((relay.dropped, relay.duplicated, relay.reordered), before)]
    return {"t0": t0, "t1": t1, "counts": counts}


def _link_cuts(v, relay) -> dict:
    """A 0.5 s cut, 5 s of link, a 5 s cut, 4 s of link; then the stop."""
    t_start = time.monotonic()
    before = relay.dropped
    relay.cut = True
    time.sleep(0.5)
    relay.cut = False
    time.sleep(5.0)
    relay.cut = True
    t_long = time.monotonic()
    time.sleep(5.0)
    relay.cut = False
    time.sleep(4.0)
    return {"t_start": t_start, "t_long": t_long, "dropped": relay.dropped - before}


@pytest.fixture(scope="module")
def relayed(tmp_path_factory):
    """One flight with a :class:`_Relay` in front of the service's MAVLink port, the
    faults in turn once it is on the field: hostile mocap frames, a lossy link, then the
    link cuts -- last, as the long one ends in the autopilot's failsafe. Each test looks
    at its own phase's window of the flight log and the truth; the pose counts, logged at
    the stop, are the flight's (the other phases send no bad frame). Mocap on a
    multicast group of its own, as the hostile sender needs. Returns the
    :class:`_Phases`, the flight log and truth read."""
    folder = tmp_path_factory.mktemp("relayed")
    port = free_port()
    relay = _Relay(port)
    group = f"239.255.{random.randint(1, 250)}.{random.randint(1, 250)}"
    f = _Phases(folder)
    try:
        with solo(folder, {"link": {"url": f"udpin:127.0.0.1:{port}"},
                           "mocap": {"multicast": group}},
                  ("--natnet-multicast", group), mavlink_port=relay.port) as v:
            f.run("take-off to the field", lambda: _on_field(v))
            f.run("hostile mocap", lambda: _hostile_mocap(v, group))
            f.run("lossy link", lambda: _lossy(v, relay))
            f.run("link cuts", lambda: _link_cuts(v, relay))
    finally:
        relay.close()
    f.read()
    return f


@pytest.mark.timeout(240)
def test_mavlink_link_cuts_short_is_ridden_out_long_yields_to_the_autopilot(relayed):
    """0.5 s without MAVLink: below PX4's COM_OF_LOSS_T (1 s), flight goes on in the
    field. 5 s: the autopilot's offboard-loss failsafe holds the vehicle; when the link
    comes back the service sees it out of offboard and yields -- it does not fight."""
    m = relayed.of("link cuts")
    rec, truth, t_long = relayed.rec, relayed.truth, m["t_long"]
    trans = [(e.t, e.fields.get("new"), e.fields.get("reason", "")) for e in rec.events
             if e.kind == "transition"]
    before_long = [x for x in trans if x[0] < t_long]
    assert [x[1] for x in before_long][-1] == "follow", before_long  # the short cut: nothing
    after = [x for x in trans if x[0] >= t_long]
    # While cut off, the service may see the vehicle cross the geofence and hold (its
    # setpoints reach nobody); once the link is back it sees the autopilot out of
    # offboard and yields, and that is the last word until the stop.
    yielded = [x for x in after if x[1] == "yielded"]
    assert yielded and "left offboard" in yielded[0][2], after
    assert {x[1] for x in after if x[0] < yielded[0][0]} <= {"hold"}, after
    assert not [x for x in after if yielded[0][0] < x[0] < t_long + 9.0], after
    # The forwarded vision rides the same link: in the long cut PX4 loses its position
    # too and its failsafe lands the vehicle without one (level, descending, drifting
    # with the speed it had). Whatever the autopilot chose, it came down gently.
    vz = np.diff(truth.position[:, 2]) / np.diff(truth.t)
    assert np.max(vz) < FALL_VZ  # no fall
    descent, drift = _descent_and_drift(truth, t_long - _clock_offset(truth, rec, 0.0))
    # The earlier phases had no failsafe (their tests say so): a failsafe mode in the
    # plant's log is the long cut's.
    plant_log = (relayed.folder / "plant.log").read_text()
    print(f"longest flight-log gap from the cuts on {_log_gap(rec, m['t_start']) * 1e3:.1f} ms; "
          f"dropped {m['dropped']} MAVLink datagrams; after the long cut: {after}; "
          f"max descent {descent:.2f} m/s; horizontal drift from the cut {drift:.2f} m")
    assert "Failsafe: offboard lost" in plant_log, plant_log[-1500:]


@pytest.mark.timeout(240)
def test_hostile_mocap_frames_in_flight_are_rejected_and_counted(relayed):
    """While the vehicle follows the limit cycle, a second sender floods the NatNet group
    (:func:`_hostile_mocap`): its frames, every kind, are ignored as not the stream's
    (whatever their frame numbers, timestamps and poses, they never reach the estimator:
    the estimator's own gates are the unit tests' of test_estimator); the flight goes on
    in the field, no failsafe, no re-initialisation, tracking held on the truth."""
    from fields.paper import radial_error

    m = relayed.of("hostile mocap")
    rec, truth, t0, t1, sent = relayed.rec, relayed.truth, m["t0"], m["t1"], m["sent"]
    fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")
          and e.t <= t1 + 1.0]
    assert not fs, fs
    assert set(rec.mode[(rec.t >= t0) & (rec.t <= t1)]) == {"follow"}
    counts = [e.fields for e in rec.events if e.kind == "stop" and "poses" in e.fields][-1]
    poses, mocap = counts["poses"], counts["mocap"]
    print("sent", sent, "estimator", poses, "receiver", {k: v for k, v in mocap.items() if v})
    # Each hostile frame counted as foreign (0.8: a datagram may be lost in a full socket
    # buffer on a busy machine), none fused, none taken for a frame without our body.
    assert mocap["foreign_source"] >= 0.8 * sum(sent.values()), (mocap, sent)
    assert mocap["foreign_source"] <= sum(sent.values())
    assert mocap["missing_body"] == 0 and poses["invalid"] == 0, (mocap, poses)
    # The filter was not re-initialised on them (the long link cut later may: the
    # estimate runs on without the autopilot's attitude).
    resets = [e.t for e in rec.events if e.kind == "estimator" and e.t <= t1 + 1.0]
    assert not resets, resets
    # Tracking on the truth through the flood (clock aligned on the take-off).
    t_plant0 = _clock_offset(truth, rec, 0.0)
    w = (truth.t + t_plant0 >= t0) & (truth.t + t_plant0 <= t1)
    rad = radial_error(truth.position[w])
    print(f"longest flight-log gap {_log_gap(rec, t0, t1) * 1e3:.1f} ms; "
          f"radial error during the flood: RMS {np.sqrt(np.mean(rad ** 2)) * 1e3:.1f} mm, "
          f"max {np.abs(rad).max() * 1e3:.1f} mm")
    assert np.abs(rad).max() < 0.05


@pytest.mark.timeout(240)
def test_lossy_duplicating_reordering_link_does_not_disturb_the_flight(relayed):
    """20 % of MAVLink datagrams lost each way, 10 % duplicated, 10 % reordered, for 8 s
    while following: no failsafe, still following, tracking held (truth)."""
    from fields.paper import radial_error

    m = relayed.of("lossy link")
    rec, truth, t0, t1 = relayed.rec, relayed.truth, m["t0"], m["t1"]
    # No failsafe up to the end of this phase (the link cuts come later).
    fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")
          and e.t <= t1 + 1.0]
    assert not fs, fs
    assert set(rec.mode[(rec.t >= t0) & (rec.t <= t1)]) == {"follow"}
    t_plant0 = _clock_offset(truth, rec, 0.0)
    w = (truth.t + t_plant0 >= t0) & (truth.t + t_plant0 <= t1)
    rad = radial_error(truth.position[w])
    lost, duplicated, reordered = m["counts"]
    print(f"longest flight-log gap {_log_gap(rec, t0, t1) * 1e3:.1f} ms; "
          f"lossy link: {lost} lost, {duplicated} duplicated, {reordered} "
          f"reordered; radial RMS {np.sqrt(np.mean(rad ** 2)) * 1e3:.1f} mm, max "
          f"{np.abs(rad).max() * 1e3:.1f} mm")
    assert np.abs(rad).max() < 0.05


def _fly(tmp_path, plant_args=(), mocap=None, seconds=20.0, stall=None):
    """Plant + companion processes until `seconds` of plant time (faults the plant
    schedules are in plant time; a busy machine starts the processes later); returns
    (flight record, truth). ``stall`` (plant s, s): the companion process stopped
    (SIGSTOP) that long once the truth on disk (flushed once a second) reaches that
    time."""
    with solo(tmp_path, {"mocap": mocap} if mocap else None, plant_args) as v:
        deadline = time.monotonic() + seconds + 60.0
        while _plant_time(v.truth) < seconds and time.monotonic() < deadline:
            assert v.companion.poll() is None, (tmp_path / "companion.log").read_text()[-2000:]
            if stall is not None and _plant_time(v.truth) >= stall[0]:
                v.companion.send_signal(signal.SIGSTOP)
                time.sleep(stall[1])
                v.companion.send_signal(signal.SIGCONT)
                stall = None
            time.sleep(0.2)
        assert v.companion.poll() is None, (tmp_path / "companion.log").read_text()[-2000:]
    return read_flight(next(v.flights.glob("uav1-*"))), read_truth(v.truth)


def _plant_time(truth_csv) -> float:
    """The plant time (s) of the last ground-truth row on disk (flushed once a second)."""
    try:
        with open(truth_csv, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().decode(errors="replace").splitlines()
        return float(lines[-2].split(",", 1)[0]) if len(lines) > 2 else 0.0
    except (OSError, ValueError):
        return 0.0


# The companion process stopped this long (s) in the dropped-frames flight: a companion
# computer starved of its cores (measured here: a fleet service's loop blocked 0.76 s on
# a busy machine). Below PX4's COM_OF_LOSS_T (1 s), so that the autopilot's own
# offboard-loss failsafe, which the plant emulates, stays out of it, by 0.3 s for the
# machine to schedule the process again after SIGCONT.
SERVICE_STALL = 0.7


@pytest.mark.timeout(120)
def test_dropped_frames_100ms_bursts_and_a_stalled_service_are_flown_through(tmp_path):
    """5 % of mocap frames dropped singly plus bursts of 12 frames (100 ms) starting at
    1 % a frame, the whole flight, and the service process stopped SERVICE_STALL s while
    following: the estimator coasts through each, no failsafe; after the stall the
    frames queued in the socket (84, more than one drain reads) are fused at once, each
    at its own time, so the first tick judges the mocap fresh and the estimate, never
    re-initialised, follows the truth."""
    from fields.paper import radial_error

    rec, truth = _fly(tmp_path, ("--mocap-dropout", "0.05", "0.01", "12"), seconds=20.0,
                      stall=(10.0, SERVICE_STALL))
    fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")]
    assert not fs, fs
    resets = [e.t for e in rec.events if e.kind == "estimator"]
    assert not resets, resets
    follow = rec.mode == "follow"
    assert follow.sum() > 200 * 8  # >= 8 s following at 200 Hz
    assert rec.est_age[follow].max() > 0.09  # bursts did happen while following
    # The stall: the longest gap between ticks, at least SERVICE_STALL less one period.
    k = int(np.argmax(np.diff(rec.t)))
    stalled = rec.t[k + 1] - rec.t[k]
    assert stalled > SERVICE_STALL - 0.005 and rec.mode[k] == "follow", (stalled, rec.mode[k])
    # The first tick after it fused the newest frame in the socket: its pose is younger
    # than coast_after (0.15 s; the 65 frames of one drain would leave it 0.16 s old).
    assert rec.est_age[k + 1] < 0.15, rec.est_age[k + 1]
    # Over the 1 s after the stall, the estimate against the truth, on the plant clock's
    # offset that fits the 1 s before it best: the offset from the take-off drifts as a
    # busy plant falls behind real time (measured: 2 cm of error at 1.4 m/s, all of it
    # alignment), and the stall must not move the estimate off the truth.
    # Only ticks with a fresh pose (at most one frame dropped: two periods at 120 Hz
    # plus delivery) are compared: a 100 ms burst's coasting grows the error to about
    # 8 mm whichever window it falls in (measured), the stall's effect is on the fusion.
    fresh = rec.est_age < 2 / 120 + 0.008
    before = (rec.t > rec.t[k] - 1.0) & (rec.t <= rec.t[k]) & fresh
    after = (rec.t > rec.t[k]) & (rec.t < rec.t[k + 1] + 1.0) & fresh

    def error(ticks, offset):
        return np.linalg.norm(rec.est_position[ticks] - np.column_stack(
            [np.interp(rec.t[ticks] - offset, truth.t, truth.position[:, i]) for i in range(3)]),
            axis=1)
    t0 = min(_clock_offset(truth, rec, 0.0) + np.arange(-0.1, 0.1, 0.001),
             key=lambda o: error(before, o).max())
    err, err_before = error(after, t0), error(before, t0)
    assert err.max() < err_before.max() + 0.005, (err.max(), err_before.max())
    late = truth.t > truth.t[-1] - 6.0
    rad = radial_error(truth.position[late])
    print(f"longest flight-log gap before the stall {_log_gap(rec, t1=rec.t[k]) * 1e3:.1f} ms, "
          f"after it {_log_gap(rec, rec.t[k + 1]) * 1e3:.1f} ms; "
          f"longest pose gap in follow {rec.est_age[follow].max() * 1e3:.0f} ms; stalled "
          f"{stalled:.3f} s: the first tick after it {rec.est_age[k + 1] * 1e3:.0f} ms after "
          f"the newest pose, estimate error over the next 1 s max {err.max() * 1e3:.1f} mm (1 s "
          f"before it {err_before.max() * 1e3:.1f} mm); "
          f"radial RMS (last 6 s of truth) {np.sqrt(np.mean(rad ** 2)) * 1e3:.1f} mm")
    assert np.sqrt(np.mean(rad ** 2)) < 0.02


@pytest.mark.timeout(120)
def test_wrong_rigid_body_id_never_arms(tmp_path):
    """Configured for a rigid body the mocap does not stream: no estimate, so the
    service never arms, and says why."""
    rec, truth = _fly(tmp_path, mocap={"rigid_body": 5}, seconds=8.0)
    assert not truth.armed.any() and truth.landed.all()
    assert set(rec.mode) <= {"connecting", "preflight"}
    stop = [e for e in rec.events if e.kind == "stop" and "mocap" in e.fields][-1]
    mocap = stop.fields["mocap"]
    # Every frame lacked the body; and the stream flowed (at least a second of its 120 Hz
    # over the 8 s: a count over the flight's time would read a busy machine's delays).
    assert mocap["frames"] >= 120 and mocap["missing_body"] == mocap["frames"], mocap
    assert stop.fields["poses"]["fused"] == 0


def _transitions_after(rec, t_from: float) -> list[tuple[float, str, str, bool]]:
    """(t, new mode, reason, failsafe) of the transitions at or after t_from (rec's clock)."""
    return [(e.t, e.fields.get("new"), e.fields.get("reason", ""), bool(e.fields.get("failsafe")))
            for e in rec.events if e.kind == "transition" and e.t >= t_from]


def _log_gap(rec, t0: float = -math.inf, t1: float = math.inf) -> float:
    """Longest interval (s) between consecutive flight-log ticks in [t0, t1]. The log
    lost nothing through a fault: it holds one row per control tick the service counted
    (its stop event), and the loop never paused longer than STALL_S."""
    stop = [e.fields for e in rec.events if e.kind == "stop" and "ticks" in e.fields]
    assert stop and len(rec.t) == stop[-1]["ticks"], (len(rec.t), stop)
    t = rec.t[(rec.t >= t0) & (rec.t <= t1)]
    gap = float(np.diff(t).max())
    assert gap < STALL_S, gap
    return gap


def _descent_and_drift(truth, t_from: float) -> tuple[float, float]:
    """Max descent rate (m/s) over the flight, and the largest horizontal distance (m)
    from where the vehicle was at plant time t_from to anywhere it went afterwards."""
    vz = np.diff(truth.position[:, 2]) / np.diff(truth.t)
    after = truth.t >= t_from
    p = truth.position[after]
    drift = np.hypot(p[:, 0] - p[0, 0], p[:, 1] - p[0, 1]).max()
    return float(np.max(vz)), float(drift)


@pytest.mark.timeout(120)
def test_one_second_mocap_outage_holds_lands_and_the_estimate_recovers(tmp_path):
    """No mocap frame for 1 s while following: coasting (0.15 s) -> hold on the estimate,
    lost (0.5 s) -> the autopilot lands; once frames are back the estimate is fresh
    again within a frame or two, and the landing finishes under control."""

    rec, truth = _fly(tmp_path, ("--mocap-outage", str(T_FAULT), "1"), seconds=T_FAULT + 8.0)
    t0 = _clock_offset(truth, rec, 0.0)  # companion time of plant t = 0
    tr = _transitions_after(rec, t0 + T_FAULT - 0.5)
    assert [x[1] for x in tr[:2]] == ["hold", "land"], tr
    assert "coasting" in tr[0][2] and tr[0][3] and "lost" in tr[1][2] and tr[1][3], tr
    # coast_after 0.15 s and lost_after 0.5 s, each seen at the next tick: within STALL_S.
    assert tr[0][0] - t0 < T_FAULT + 0.15 + STALL_S and tr[1][0] - t0 < T_FAULT + 0.5 + STALL_S, tr
    back = (rec.t - t0 > T_FAULT + 1.0) & (rec.est_age < 0.05)
    recovered = rec.t[back][0] - t0 - T_FAULT - 1.0
    assert recovered < 0.1
    descent, drift = _descent_and_drift(truth, T_FAULT)
    assert descent < FALL_VZ and drift < 1.0
    assert truth.landed[-1] and not truth.armed[-1]
    assert rec.mode[-1] == "disarmed"
    print(f"longest flight-log gap {_log_gap(rec) * 1e3:.1f} ms; 1 s mocap outage: hold after {tr[0][0] - t0 - T_FAULT:.3f} s, land after "
          f"{tr[1][0] - t0 - T_FAULT:.3f} s; estimate fresh {recovered * 1e3:.0f} ms after the "
          f"frames return; max horizontal travel from the outage point {drift:.2f} m; max "
          f"descent {descent:.2f} m/s; landed and disarmed")


# The mocap clock jumps (T_FAULT, T_FAULT + 3 s) and later the permanent mocap loss
# (T_LOSS) in one flight: the clock test's window ends at T_FAULT + 5 s and its flight
# used to end at T_FAULT + 7 s, where the loss now starts; the loss's flight is what the
# loss's own test had (the fault, then 8 s of plant time).
T_LOSS = T_FAULT + 7.0


@pytest.fixture(scope="module")
def clock_jumps_then_mocap_loss(tmp_path_factory):
    """(flight record, truth) of that flight, or the failure text of the flight itself
    (each test names its own fault when it reports it)."""
    folder = tmp_path_factory.mktemp("clock_then_loss")
    try:
        return _fly(folder, ("--mocap-clock-jump", str(T_FAULT), str(-T_FAULT),
                             "--mocap-clock-jump", str(T_FAULT + 3.0), "86400",
                             "--mocap-outage", str(T_LOSS), "inf"), seconds=T_LOSS + 8.0)
    except Exception:
        return traceback.format_exc(limit=-3)


def _flown(flight, fault: str):
    if isinstance(flight, str):
        raise AssertionError(f"the flight with {fault} failed before its checks:\n{flight}")
    return flight


@pytest.mark.timeout(180)
def test_permanent_mocap_loss_lands_blind_and_disarms(clock_jumps_then_mocap_loss):
    """The mocap goes away for good while following: hold, then the autopilot's land;
    PX4 descends without a position; touch-down, disarm, and the service stays up."""

    rec, truth = _flown(clock_jumps_then_mocap_loss, "the permanent mocap loss")
    t0 = _clock_offset(truth, rec, 0.0)
    tr = _transitions_after(rec, t0 + T_LOSS - 0.5)
    assert [x[1] for x in tr[:2]] == ["hold", "land"] and tr[1][3], tr
    assert rec.est_health[-1] == "lost"
    descent, drift = _descent_and_drift(truth, T_LOSS)
    assert descent < FALL_VZ and drift < 1.5
    assert truth.landed[-1] and not truth.armed[-1]
    down = truth.t[np.nonzero(~truth.armed & (truth.t > T_LOSS))[0][0]] - T_LOSS
    print(f"longest flight-log gap {_log_gap(rec) * 1e3:.1f} ms; permanent mocap loss: land after {tr[1][0] - t0 - T_LOSS:.3f} s, disarmed on the "
          f"ground {down:.1f} s after the loss; max horizontal drift {drift:.2f} m; max "
          f"descent {descent:.2f} m/s")


@pytest.mark.timeout(180)
def test_mocap_clock_jumps_and_frame_restart_do_not_disturb_the_flight(clock_jumps_then_mocap_loss):
    """Motive restarted (timestamps back to 0, frame numbers from 1) and later its host's
    clock stepped a day forward, while following: a clock step re-anchors the pose times on the arrival, so the
    flight goes on, no failsafe, no pose lost to either."""
    from fields.paper import radial_error

    rec, truth = _flown(clock_jumps_then_mocap_loss, "the mocap clock jumps")
    t0 = _clock_offset(truth, rec, 0.0)
    # No failsafe before the mocap loss that ends this flight (its own test above).
    fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")
          and e.t - t0 < T_LOSS]
    assert not fs, fs
    w = (rec.t - t0 > T_FAULT - 1.0) & (rec.t - t0 < T_FAULT + 5.0)
    assert set(rec.mode[w]) == {"follow"}
    # Not one frame was dropped as a duplicate: the estimate never went coasting (0.15 s).
    assert rec.est_age[w].max() < 0.15
    # Counted over the whole flight (reported at the stop); the loss sends no frame.
    poses = [e.fields for e in rec.events if e.kind == "stop" and "poses" in e.fields][-1]["poses"]
    assert poses["duplicate"] + poses["out_of_order"] < 5, poses
    # From FOLLOW + SETTLE_S at the earliest: on a loaded machine the start-up can take
    # the entry's transient past T_FAULT - 1 (measured: 62 mm and falling at 12 s).
    t_follow = min(e.t for e in rec.events if e.kind == "transition"
                   and e.fields.get("new") == "follow") - t0
    assert t_follow < T_FAULT, t_follow  # the jumps come while it follows
    tw = (truth.t > max(T_FAULT - 1.0, t_follow + SETTLE_S)) & (truth.t < T_FAULT + 5.0)
    rad = radial_error(truth.position[tw])
    print(f"longest flight-log gap {_log_gap(rec, -math.inf, t0 + T_LOSS) * 1e3:.1f} ms; mocap clock jumps: poses {poses}; radial max {np.abs(rad).max() * 1e3:.1f} mm, "
          f"longest pose gap {rec.est_age[w].max() * 1e3:.0f} ms")
    assert np.abs(rad).max() < 0.03


@pytest.mark.timeout(120)
def test_pilot_mode_switch_from_a_ground_station_is_not_fought(tmp_path):
    """A ground station on the autopilot's port switches it to AUTO.LOITER while the
    service follows (a pilot taking over): the service yields at once and never asks for
    offboard again; the autopilot holds the vehicle where it took over."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink


    gcs = mavlink.MAVLink(None, 255, 190)
    loiter = gcs.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                     1, 4, 3, 0, 0, 0, 0).pack(gcs)  # custom: AUTO (4) LOITER (3)
    with solo(tmp_path) as v, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        _on_field(v)
        s.sendto(loiter, ("127.0.0.1", v.ports["local"]))
        t_switch = time.monotonic()
        time.sleep(6.0)
        assert v.companion.poll() is None
        plant_log_before_stop = (tmp_path / "plant.log").read_text()
    rec, truth = read_flight(next(v.flights.glob("uav1-*"))), read_truth(v.truth)
    tr = _transitions_after(rec, t_switch)
    assert tr and tr[0][1] == "yielded" and "LOITER" in tr[0][2], tr
    assert tr[0][0] - t_switch < 1.0 + STALL_S  # seen in the autopilot's 1 Hz HEARTBEAT
    assert not [x for x in tr[1:] if x[0] < t_switch + 6.0], tr  # nothing until the stop
    after = plant_log_before_stop.split("Mode AUTO.LOITER")[-1]
    assert "Mode OFFBOARD" not in after  # the service did not take it back
    t0 = _clock_offset(truth, rec, 0.0)
    w = (truth.t + t0 > t_switch + 2.0) & (truth.t + t0 < t_switch + 6.0)
    held = np.ptp(truth.position[w, :2], axis=0).max()
    assert held < 0.5 and not truth.landed[w].any()
    print(f"longest flight-log gap {_log_gap(rec) * 1e3:.1f} ms; "
          f"pilot switch to AUTO.LOITER: yielded after {(tr[0][0] - t_switch) * 1e3:.0f} ms "
          f"({tr[0][2]!r}); offboard not requested again; the autopilot held within "
          f"{held * 1e3:.0f} mm over 4 s")
