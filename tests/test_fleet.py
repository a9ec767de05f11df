"""Fleet awareness: vehicles repel (and swirl around) the neighbours they hear on zenoh.

* lockstep: two vehicles whose fields cross through one point, with and without the
  neighbour terms (companion.adapters.bridge.neighbour_field, re-composed every 0.5 s as the
  service does);
* real time: one plant process with 3 vehicles, 3 companion processes, a zenoh router
  process and a ground station on 127.0.0.1; uav1 and uav2 cross, uav3 flies its own
  field; separation from the plant's truth; `flatfield fleet watch --once` lists all.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

import fields
from companion.adapters.bridge import Neighbour, neighbour_field
from companion.config import config_from_dict
from companion.lab.loopback import fleet
from companion.lab.lockstep import LockstepSim
from companion.flight.values import FlightMode
from realtime import wait_for_mode

RADIUS = 0.6  # m, zenoh.neighbour_radius
AMPLITUDE = 2.0  # m/s, zenoh.neighbour_amplitude
# A router, one plant stepping every vehicle and a service per vehicle, in real time
# beside the other lane's flights: on a busy 2-core machine all of them were measured
# stalled 0.3 s at once (the three services noticed their mocap coasting in the same
# millisecond, at 0.30 s of age), which the default coasting threshold (0.15 s) turns
# into a hold. What these
# tests show is the fleet's (separation, the neighbours' fields, zenoh out of the control
# path); coasting is the fault tests' (test_faults.py), so here it starts at 0.4 s.
FLEET_CONFIG = {"estimator": {"coast_after": 0.4, "lost_after": 0.8}}


def destination(at) -> dict:
    return {"type": "sum", "terms": [
        {"type": "attractor", "at": list(at), "amplitude": 2.5, "sigma": 1.5, "planar": True},
        {"type": "altitude_hold", "z": -0.5, "gain": 1.5}]}


# uav1 starts at (0, 0), uav2 at (0, 1) (the plant's 1 m spacing): straight paths to these
# destinations cross at about (0.8, 0.5) at the same time.
CROSSING = (destination((1.6, 1.6, -0.5)), destination((1.6, -0.6, -0.5)))


def _lockstep_crossing(radius: float) -> float:
    sims = [LockstepSim(config_from_dict({}), fields.from_spec(spec), start=start)
            for spec, start in zip(CROSSING, ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))]
    effective = [None, None]
    closest = np.inf
    for _ in range(int(16.0 / 0.5)):
        for s in sims:
            s.run(0.5)
        P = [np.array(s.plant.truth().position) for s in sims]
        if all(s.core.supervisor.mode is FlightMode.FOLLOW for s in sims):
            closest = min(closest, float(np.hypot(*(P[0] - P[1])[:2])))
        for i in (0, 1):
            spec = neighbour_field(CROSSING[i], [Neighbour("other", tuple(P[1 - i]), (0, 0, 0), 0.0)],
                                   radius, amplitude=AMPLITUDE, position=tuple(P[i]))
            if radius > 0 and spec != effective[i]:
                effective[i] = spec
                sims[i].core.set_field(fields.from_spec(spec), 1, blend=0.5)
    return closest


@pytest.mark.lockstep
def test_lockstep_crossing_keeps_the_separation_only_with_neighbour_terms():
    without, with_terms = _lockstep_crossing(0.0), _lockstep_crossing(RADIUS)
    print(f"closest approach: {without:.3f} m without neighbour terms, {with_terms:.3f} m with")
    assert without < 0.3 and with_terms >= RADIUS


HOSTILE = {
    "malformed JSON": b'{"spec": {"type": "uniform", "velocity": [1, 0',
    "NaN": b'{"spec": {"type": "uniform", "velocity": [NaN, 0, 0]}}',
    "huge": b'{"spec": {"type": "uniform", "velocity": [0, 0, 0]}, "pad": "' + b"x" * 200_000 + b'"}',
    "infeasible": json.dumps({"spec": {"type": "uniform", "velocity": [9.0, 0.0, 0.0]}}).encode(),
    "unknown type": b'{"spec": {"type": "vortex", "strength": 1}}',
    "deep nesting": json.dumps({"spec": json.loads(
        '{"type": "scale", "factor": 1, "field": ' * 60 + '{"type": "uniform", "velocity": [0, 0, 0]}'
        + "}" * 60)}).encode(),
}


def _hostile_and_valid_pushes_to_uav3(router_ep: str) -> None:
    """While the fleet flies: every hostile update is refused with its reason and the
    active version stays; then valid updates, timed (round trip, and acceptance to the
    vehicle's state reporting the new version)."""
    from companion.adapters.bridge import FieldDecision
    from companion.config import ZenohConfig
    from companion.ground.station import GroundStation

    gs = GroundStation(ZenohConfig(mode="client", connect=router_ep))
    try:
        for name, payload in HOSTILE.items():
            replies = list(gs._session.get("flatfield/uav3/field", payload=payload, timeout=10.0))
            d = FieldDecision.decode(replies[0].ok.payload.to_bytes())
            print(f"hostile {name}: rejected: {d.reason[:90]}")
            assert not d.accepted and "keeping field v1" in d.reason, (name, d.reason)
        assert gs.show_field("uav3").version == 1
        trips, in_force = [], []
        states: list = []
        sub = gs._session.declare_subscriber("flatfield/uav3/state", lambda s: states.append(
            (time.monotonic(), json.loads(s.payload.to_bytes())["field_version"])))
        for k in range(6):
            dest = (-0.8 + 0.1 * (k % 2), 2.6, -0.5)
            t0 = time.monotonic()
            d = gs.push_field("uav3", destination(dest))
            t1 = time.monotonic()
            assert d.accepted, d.reason
            trips.append(t1 - t0)
            while time.monotonic() < t1 + 3.0 and not any(v >= d.version for _, v in states):
                time.sleep(0.01)
            t2 = next(t for t, v in states if v >= d.version)
            in_force.append(t2 - t1)
        sub.undeclare()
        print(f"field update round trip: p50 {np.median(trips) * 1e3:.0f} ms, max "
              f"{max(trips) * 1e3:.0f} ms; acceptance -> in force (seen in state at 20 Hz): "
              f"p50 {np.median(in_force) * 1e3:.0f} ms, max {max(in_force) * 1e3:.0f} ms")
        assert max(in_force) < 1.0
    finally:
        gs.close()


def _all_following(f, n: int, timeout: float = 60.0) -> None:
    """Wait until each of uav1..uav<n> has logged its transition to FOLLOW, all alive."""
    for i in range(1, n + 1):
        wait_for_mode(f.folder / "flights", "follow", timeout, runs=f"uav{i}-*",
                      alive=lambda: not f.dead())


def _wait_near(f, dests, within: float, timeout: float) -> None:
    """Wait until the plant's truth (flushed once a second) has vehicle k (sysid k + 1)
    within `within` m (horizontally) of dests[k], every k at once; then return. The
    timeout passing returns too: the test's own bound on the final positions decides."""
    from companion.lab.demo import read_truth

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            last = [read_truth(f.truth, k + 1).position[-1] for k in range(len(dests))]
        except (ValueError, IndexError, OSError):  # a row being written, or none yet
            last = None
        if last is not None and all(np.hypot(p[0] - d[0], p[1] - d[1]) < within
                                    for p, d in zip(last, dests)):
            return
        assert not f.dead(), {n: f.log(n)[-1500:] for n in f.dead()}
        time.sleep(0.5)


DESTINATIONS = ((1.6, 1.6), (1.6, -0.6), (-0.8, 2.6))


@pytest.mark.timeout(180)
def test_three_vehicles_on_loopback_keep_their_separation(tmp_path):
    specs = list(CROSSING) + [destination((-0.8, 2.6, -0.5))]
    with fleet(tmp_path, specs, zenoh={"neighbour_radius": RADIUS,
                                       "neighbour_amplitude": AMPLITUDE},
               config=FLEET_CONFIG) as f:
        _all_following(f, 3)
        _hostile_and_valid_pushes_to_uav3(f.router)
        # uav1 and uav2 have crossed once both are at their destinations (the crossing
        # point is on their way there); 0.2 m: inside the bound the end is held to below.
        _wait_near(f, DESTINATIONS, 0.2, 20.0)
        assert not f.dead(), {n: f.log(n)[-1500:] for n in f.dead()}
        watch = subprocess.run([sys.executable, "-m", "companion", "fleet", "watch", "--once",
                                "--connect", f.router], capture_output=True, text=True, timeout=30)
        print(watch.stdout)
        for i in (1, 2, 3):
            assert f"uav{i}" in watch.stdout
        assert watch.stdout.count("follow") >= 3
    from companion.lab.demo import read_truth

    tr = [read_truth(f.truth, sysid) for sysid in (1, 2, 3)]
    n = min(len(t.t) for t in tr)
    P = [t.position[:n] for t in tr]
    airborne = ~tr[0].landed[:n] & ~tr[1].landed[:n]
    d12 = np.hypot(P[0][:, 0] - P[1][:, 0], P[0][:, 1] - P[1][:, 1])
    closest = float(d12[airborne].min())
    print(f"uav1-uav2 closest approach airborne: {closest:.3f} m (radius {RADIUS} m)")
    # In real time the neighbour terms act on positions up to a state period, a
    # re-composition period and a blend old (0.05 + 0.2 + 0.2 s: companion.service
    # NEIGHBOUR_PERIOD), so what the service promises here is the repellers' keep-out core,
    # half the radius (companion.adapters.bridge.neighbour_field); the full radius is the
    # lockstep check's above. Without neighbour terms the two cross (< 0.3 m, above).
    # Measured: 0.54 m on a 2-core machine with one core kept busy.
    assert closest >= RADIUS / 2
    # Each reached (near) its own destination before the stop.
    for k, dest in enumerate(DESTINATIONS):
        i = np.nonzero(~tr[k].landed[:n])[0][-1]  # last airborne sample
        assert np.hypot(P[k][i, 0] - dest[0], P[k][i, 1] - dest[1]) < 0.35, (k, P[k][i])


@pytest.mark.timeout(180)
def test_router_down_and_back_the_fleet_flies_on_and_reconnects(tmp_path):
    """zenoh is not in the control path: with the router killed the vehicles keep
    following; once it is back, ground stations see them and reach them again."""
    from companion.config import ZenohConfig
    from companion.ground.station import GroundStation

    specs = [destination((0.6, 0.0, -0.5)), destination((0.6, 1.4, -0.5))]
    with fleet(tmp_path, specs, config=FLEET_CONFIG) as f:
        _all_following(f, 2)
        router = f.procs["router"]
        router.kill()
        router.wait(10)
        time.sleep(4.0)
        f.children.spawn("router", [sys.executable, "-m", "companion", "router", "--listen",
                                    f.router], tmp_path / "router2.log")
        assert not [n for n in f.dead() if n != "router"]
        # A ground station connects once the new router listens (its start-up: a
        # process and its imports), then sees the vehicles reconnect.
        deadline = time.monotonic() + 20.0
        while True:
            try:
                gs = GroundStation(ZenohConfig(mode="client", connect=f.router))
                break
            except Exception:  # zenoh.ZError: nothing listening yet
                assert f.procs["router"].poll() is None, (tmp_path / "router2.log").read_text()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        try:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and sorted(gs.alive()) != ["uav1", "uav2"]:
                time.sleep(0.5)
            assert sorted(gs.alive()) == ["uav1", "uav2"]
            d = gs.push_field("uav1", destination((0.7, 0.0, -0.5)))
            assert d.accepted and d.version == 2, d.reason
        finally:
            gs.close()
    from companion.adapters.flightlog import read_flight

    for run in sorted((tmp_path / "flights").glob("uav*")):
        rec = read_flight(run)
        fs = [e.text for e in rec.events if e.kind == "transition" and e.fields.get("failsafe")]
        assert not fs, (run.name, fs)
        assert "follow" in set(rec.mode)
