"""The zenoh bridge over real zenoh sessions on 127.0.0.1 (multicast scouting off):
field updates (valid and hostile), state, commands, liveliness, neighbours, and
authentication with access control on a router run by the zenoh library."""
from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import os
import socket
import statistics
import threading
import time

import numpy as np
import pytest
import zenoh

from companion.adapters.bridge import (ActiveField, FieldDecision, MessageError, Neighbour,
                                       VehicleBridge, VehicleState, neighbour_field,
                                       validate_field_update)
from companion.config import ZenohConfig
from companion.ground.station import GroundStation, Unreachable
from companion.adapters.zenoh_session import (ZenohSetupError, open_session, router_config,
                                     session_config)
from fields import Box, Limits, certify, from_spec
from fields.paper import EXAMPLES

SPEC = EXAMPLES["limit_cycle"]()  # centre (0.9, 1.5, -0.5), radius 1, 1.4 m/s
# Where the vehicle certifies by default in these tests: the limit cycle's surroundings.
REGION = Box((-0.3, 0.3, -0.7), (2.1, 2.7, -0.3), 0.1)
VALIDATE = functools.partial(validate_field_update, limits=Limits(), default_region=REGION)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def wait_for(predicate, timeout: float = 5.0) -> bool:
    """Poll ``predicate`` until true (bounded wait, not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def fake_state(vid: str, position=(1.0, 2.0, -0.5)):
    return lambda: VehicleState(vid, time.monotonic(), position, (0.0, 1.0, 0.0),
                                mode="follow", field_version=1, health="fresh", link_age=0.1)


def refuse_arm(name: str) -> tuple[bool, str]:
    return (name != "arm", f"{name}: {'accepted' if name != 'arm' else 'already armed'}")


@contextlib.contextmanager
def running_vehicle(vid: str = "uav1", *, listen: str = "", connect: str = "",
                    mode: str = "peer", position=(1.0, 2.0, -0.5), **zcfg):
    """A started VehicleBridge flying SPEC as v1; yields (bridge, accepted updates)."""
    updates: list = []
    cfg = ZenohConfig(mode=mode, listen=listen, connect=connect, **zcfg)
    bridge = VehicleBridge(cfg, vid, validate=VALIDATE, on_command=refuse_arm,
                           state=fake_state(vid, position), on_field=updates.append,
                           active=ActiveField(1, SPEC))
    bridge.start()
    try:
        yield bridge, updates
    finally:
        bridge.close()


@pytest.fixture
def vehicle_and_ground():
    ep = endpoint()
    with running_vehicle(listen=ep) as (bridge, updates):
        ground = GroundStation(ZenohConfig(mode="client", connect=ep))
        try:
            yield bridge, updates, ground
        finally:
            ground.close()


# ------------------------------------------------------------------ field updates

def test_valid_field_is_accepted_as_version_2_and_handed_to_the_service(vehicle_and_ground):
    bridge, updates, ground = vehicle_and_ground
    spec = json.loads(json.dumps(SPEC))
    spec["terms"][0]["speed"] = 1.0
    t0 = time.perf_counter()
    decision = ground.push_field("uav1", spec, yaw="velocity")
    print(f"push round trip {1e3 * (time.perf_counter() - t0):.1f} ms "
          f"({decision.certified.points} points certified)")
    assert decision.accepted and decision.version == 2, decision
    assert len(updates) == 1 and updates[0].version == 2 and updates[0].yaw == "velocity"
    assert updates[0].field == from_spec(spec)
    # The figures sent back are the certificate's, over the vehicle's region.
    from fields.flatness import YawMode
    cert = certify(from_spec(spec), REGION, Limits(), YawMode("velocity"))
    assert decision.certified.max_speed == pytest.approx(cert.worst["speed"].value)
    assert decision.certified.max_tilt == pytest.approx(cert.worst["tilt"].value)
    shown = ground.show_field("uav1")
    assert shown.version == 2 and shown.spec == from_spec(spec).to_spec()
    assert shown.yaw == "velocity"


def _deep(n: int) -> dict:
    node: dict = {"type": "uniform", "velocity": [0.1, 0, 0]}
    for _ in range(n):
        node = {"type": "scale", "factor": 1.0, "field": node}
    return node


def _fast_cycle() -> dict:
    spec = json.loads(json.dumps(SPEC))
    spec["terms"][0]["speed"] = 30.0
    return spec


HOSTILE = {
    "malformed JSON": (b'{"spec": {"type": "uniform", ', "malformed JSON"),
    "NaN": (b'{"spec": {"type": "uniform", "velocity": [NaN, 0, 0]}}', "NaN"),
    "1 MB": (json.dumps({"spec": {"type": "uniform", "velocity": [0, 0, 0]},
                         "yaw": "fixed" + " " * 1_000_000}).encode(), "byte limit"),
    "infeasible": (json.dumps({"spec": _fast_cycle()}).encode(), "infeasible: speed"),
    "unknown type": (b'{"spec": {"type": "vortex", "strength": 1}}', "unknown type 'vortex'"),
    "nesting 100 deep": (json.dumps({"spec": _deep(100)}).encode(), "nested too deeply"),
    "not an object": (b'[1, 2, 3]', "must be a JSON object"),
    "region outside": (json.dumps({"spec": SPEC, "region": {"min": [-50, -50, -5],
                                                            "max": [50, 50, 0]}}).encode(),
                       "not inside"),
    "bad yaw": (json.dumps({"spec": SPEC, "yaw": "spin"}).encode(), "yaw"),
    "bad parameter": (b'{"spec": {"type": "repeller", "at": [0, 0, 0], "sigma": -1}}',
                      "repeller.sigma: must be > 0"),
}


def test_hostile_updates_are_rejected_with_their_reason_and_change_nothing(vehicle_and_ground):
    bridge, updates, ground = vehicle_and_ground
    # A raw session stands for a hostile ground station: it sends bytes, not a dict.
    with zenoh.open(zenoh.Config.from_json5(json.dumps(session_config(
            ZenohConfig(mode="client", connect=ground.cfg.connect))))) as raw:
        for name, (payload, expected) in HOSTILE.items():
            replies = list(raw.get("flatfield/uav1/field", payload=payload, timeout=10))
            assert len(replies) == 1 and replies[0].ok is not None, name
            d = FieldDecision.decode(replies[0].ok.payload.to_bytes())
            print(f"{name:>16}: {d.reason[:110]}")
            assert not d.accepted and d.version == 1, (name, d)
            assert expected in d.reason and "keeping field v1" in d.reason, (name, d.reason)
    assert updates == []
    shown = ground.show_field("uav1")
    assert shown.version == 1 and shown.spec == SPEC
    # After all that, a good update still goes through.
    assert ground.push_field("uav1", SPEC).version == 2


def test_validation_never_raises_on_garbage():
    for payload in (b"", b"\xff\xfe", b"null", b'{"spec": 1e999}', b'{"spec": {}}',
                    b'{"spec": {"type": "uniform", "velocity": [1e308, 1e308, 0]}}',
                    b'{"spec": {"type": "uniform", "velocity": [0,0,0]}, "extra": 1}',
                    b'{"spec": {"type": "expression", "vx": "log(x - 100)"}}',
                    b"[" * 100_000, ("1" * 5000).encode()):
        d = validate_field_update(payload, Limits(), REGION)
        assert not d.accepted and d.reason, payload[:40]


# -------------------------------------------------------------- state, commands

def test_state_is_published_at_the_configured_rate(vehicle_and_ground):
    bridge, _, ground = vehicle_and_ground

    async def collect(n: int) -> list[VehicleState]:
        out = []
        async for st in ground.watch():
            out.append(st)
            if len(out) == n:
                return out

    states = asyncio.run(asyncio.wait_for(collect(30), 10))
    intervals = np.diff([s.stamp for s in states])
    median = statistics.median(intervals)
    print(f"state: median interval {1e3 * median:.1f} ms ({1 / median:.1f} Hz), "
          f"max {1e3 * intervals.max():.1f} ms")
    assert all(s.vehicle_id == "uav1" and s.mode == "follow" for s in states)
    assert states[0].position == (1.0, 2.0, -0.5)
    assert median == pytest.approx(1 / 20, rel=0.2)


def test_command_round_trip(vehicle_and_ground):
    _, _, ground = vehicle_and_ground
    land = ground.command("uav1", "land")
    assert land.ok and "land" in land.text
    arm = ground.command("uav1", "arm")
    assert not arm.ok and "already armed" in arm.text
    with pytest.raises(ValueError):
        ground.command("uav1", "selfdestruct")
    with pytest.raises(Unreachable):
        ground.command("uav9", "land", timeout=0.5)


def test_liveliness_seen_and_lost_when_the_vehicle_closes():
    ep = endpoint()
    with running_vehicle("uav1", listen=ep):
        with GroundStation(ZenohConfig(mode="client", connect=ep)) as ground:
            with running_vehicle("uav2", connect=ep):
                assert wait_for(lambda: ground.alive() == ["uav1", "uav2"])
                events: list = []
                sub = ground.subscribe_alive(lambda vid, alive: events.append((vid, alive)))
                assert wait_for(lambda: ("uav2", True) in events)
            assert wait_for(lambda: ("uav2", False) in events)
            assert wait_for(lambda: ground.alive() == ["uav1"])  # a query may miss a re-route
            sub.undeclare()


# ----------------------------------------------------------------- neighbours

def test_neighbours_between_two_bridges():
    ep = endpoint()
    with running_vehicle("uav1", listen=ep, position=(0.0, 0.0, -1.0),
                         neighbour_timeout=0.3) as (a, _):
        with running_vehicle("uav2", connect=ep, position=(1.0, 0.5, -1.0)) as (b, _):
            assert wait_for(lambda: [n.vehicle_id for n in a.neighbours()] == ["uav2"])
            assert wait_for(lambda: [n.vehicle_id for n in b.neighbours()] == ["uav1"])
            n = a.neighbours()[0]
            assert n.position == (1.0, 0.5, -1.0) and n.velocity == (0.0, 1.0, 0.0)
            assert 0 <= n.age < 0.3
        # uav2 is gone: forgotten after the timeout.
        assert wait_for(lambda: a.neighbours() == [])


def test_neighbour_field_repels_and_stays_a_valid_spec():
    base = {"type": "uniform", "velocity": [1.0, 0.0, 0.0]}
    near = Neighbour("uav2", (1.02, 0.0, -1.0), (0.0, 0.0, 0.0), 0.1)
    far = Neighbour("uav3", (30.0, 0.0, -1.0), (0.0, 0.0, 0.0), 0.1)
    spec = neighbour_field(base, [near, far], radius=0.5, position=(0.0, 0.0, -1.0))
    assert [t["type"] for t in spec["terms"]] == ["uniform", "repeller", "expression"]
    assert spec["terms"][1]["at"] == [1.0, 0.0, -1.0]  # rounded to 5 cm
    f = from_spec(spec)
    # Just short of the neighbour, the field is slowed along the approach; beside it,
    # pushed sideways away from it.
    v_front = f.flow(np.array([0.5, 0.0, -1.0]), order=1)[0]
    v_side = f.flow(np.array([1.0, 0.4, -1.0]), order=1)[0]
    assert v_front[0] < 1.0 - 0.3 and v_side[1] > 0.3
    # The swirl turns every vehicle the same way round a neighbour (clockwise seen from
    # above, north up and east right: positive about NED z): west of it, pushed north;
    # north of it, pushed east.
    v_west = f.flow(np.array([1.0, -0.4, -1.0]), order=1)[0] - np.array([1.0, 0.0, 0.0])
    v_north = f.flow(np.array([1.4, 0.0, -1.0]), order=1)[0] - np.array([1.0, 0.0, 0.0])
    assert v_west[0] > 0.1 and v_north[1] > 0.1
    assert [t["type"] for t in neighbour_field(base, [near], radius=0.5, swirl=0.0)["terms"]] == \
        ["uniform", "repeller"]
    assert neighbour_field(base, [near], radius=0.0) is base
    # An existing sum is extended, not nested.
    assert len(neighbour_field(SPEC, [near], radius=0.5)["terms"]) == 4


# ------------------------------------------------------------ authentication, ACL

@pytest.fixture
def secured_fleet(tmp_path):
    """A router with usrpwd + ACL (ground user gcs, vehicles uav1 and uav2), uav1 flying."""
    users = tmp_path / "users.txt"
    users.write_text("gcs:ground-secret\nuav1:uav1-secret\nuav2:uav2-secret\n")
    ep = endpoint()
    conf = router_config([ep], dictionary_file=str(users), ground_users=["gcs"],
                         vehicles={"uav1": "uav1", "uav2": "uav2"})
    router = open_session(conf)

    def creds(user: str, password: str) -> ZenohConfig:
        pw = tmp_path / f"{user}.pw"
        pw.write_text(password + "\n")
        os.chmod(pw, 0o600)
        return ZenohConfig(mode="client", connect=ep, user=user, password_file=str(pw))

    try:
        cfg1 = creds("uav1", "uav1-secret")
        updates: list = []
        bridge = VehicleBridge(cfg1, "uav1", validate=VALIDATE, on_command=refuse_arm,
                               state=fake_state("uav1"), on_field=updates.append,
                               active=ActiveField(1, SPEC))
        bridge.start()
        try:
            yield ep, creds, bridge, updates
        finally:
            bridge.close()
    finally:
        router.close()


def test_router_refuses_unauthenticated_and_accepts_authenticated_pushes(secured_fleet):
    ep, creds, bridge, updates = secured_fleet
    # No credentials, or a wrong password: the router refuses the session itself.
    with pytest.raises(zenoh.ZError):
        GroundStation(ZenohConfig(mode="client", connect=ep))
    with pytest.raises(zenoh.ZError):
        GroundStation(creds("gcs", "guess"))
    # An authenticated vehicle user is not a ground station: its push reaches nobody.
    with GroundStation(creds("uav2", "uav2-secret")) as impostor:
        with pytest.raises(Unreachable):
            impostor.push_field("uav1", {"type": "uniform", "velocity": [0, 0, 0]}, timeout=1)
        with pytest.raises(Unreachable):
            impostor.command("uav1", "land", timeout=1)
    assert updates == []
    with GroundStation(creds("gcs", "ground-secret")) as gcs:
        assert gcs.show_field("uav1").version == 1  # flight went on with its field
        decision = gcs.push_field("uav1", SPEC)
        assert decision.accepted and decision.version == 2
        assert gcs.command("uav1", "land").ok
        assert gcs.alive() == ["uav1"]
    assert [u.version for u in updates] == [2]


def test_vehicles_publish_only_their_own_state(secured_fleet):
    ep, creds, bridge, _ = secured_fleet
    with GroundStation(creds("gcs", "ground-secret")) as gcs:
        seen: list[str] = []
        lock = threading.Lock()

        async def listen(duration: float):
            async def run():
                async for st in gcs.watch():
                    with lock:
                        seen.append(f"{st.vehicle_id}@{st.position[0]:g}")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(run(), duration)

        spoofer = open_session(session_config(creds("uav2", "uav2-secret")))
        try:
            fake = VehicleState("uav1", 0.0, (99.0, 0.0, 0.0), (0.0, 0.0, 0.0), stamp=1.0)
            own = VehicleState("uav2", 0.0, (7.0, 0.0, 0.0), (0.0, 0.0, 0.0), stamp=1.0)

            def spoof():
                for _ in range(20):
                    spoofer.put("flatfield/uav1/state", fake.encode())
                    spoofer.put("flatfield/uav2/state", own.encode())
                    time.sleep(0.03)
            t = threading.Thread(target=spoof)
            t.start()
            asyncio.run(listen(1.2))
            t.join()
        finally:
            spoofer.close()
    assert "uav1@1" in seen and "uav2@7" in seen  # the real uav1, and uav2 on its own key
    assert "uav1@99" not in seen  # uav2 writing as uav1: dropped by the router
    # and the vehicle bridge did not take the spoofed sample as a neighbour either
    assert all(n.position[0] != 99.0 for n in bridge.neighbours())


def test_session_config_refuses_insecure_combinations(tmp_path):
    pw = tmp_path / "pw"
    pw.write_text("secret")
    os.chmod(pw, 0o644)
    with pytest.raises(ZenohSetupError, match="readable by others"):
        session_config(ZenohConfig(connect="tcp/127.0.0.1:7447", user="u", password_file=str(pw)))
    with pytest.raises(ZenohSetupError, match="listen"):
        session_config(ZenohConfig(listen="tcp/127.0.0.1:7447", user="u", password_file=str(pw)))
    with pytest.raises(ZenohSetupError, match="PROTO/ADDRESS"):
        session_config(ZenohConfig(connect="127.0.0.1:7447"))
    with pytest.raises(ZenohSetupError, match="users file"):
        router_config(["tcp/127.0.0.1:7447"], ground_users=["gcs"])
    plain = session_config(ZenohConfig())
    assert plain["listen"]["endpoints"] == [] and not plain["scouting"]["multicast"]["enabled"]
    assert math.isinf(VehicleState.decode(VehicleState("a", 0, (0, 0, 0), (0, 0, 0)).encode()).link_age)


def test_state_carries_what_the_vehicle_identified_and_rejects_a_hostile_model():
    model = {"lag_forward_s": 0.15, "lag_lateral_s": 0.148, "wind_x_m_s2": 0.25}
    back = VehicleState.decode(VehicleState("a", 0, (0, 0, 0), (0, 0, 0), model=model).encode())
    assert back.model == model
    for bad in ({"lag": "slow"}, {"lag": float("nan")}, {f"k{i}": 1.0 for i in range(33)},
                {"x" * 40: 1.0}, [1.0]):
        payload = json.loads(VehicleState("a", 0, (0, 0, 0), (0, 0, 0)).encode())
        payload["model"] = bad
        with pytest.raises(MessageError):
            VehicleState.decode(json.dumps(payload).encode())
