"""The plant's MAVLink endpoint over real loopback sockets, driven with raw pymavlink."""
from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from conftest import free_udp_port, plant_in_thread
from fields.rotation import euler_to_quat, quat_to_euler
from sitl_plant.runner import PlantConfig

pytestmark = pytest.mark.timeout(60)

GCS_SYSID, GCS_COMPID = 1, 195  # MAVSDK's companion defaults


class Client:
    """A minimal offboard client on its own UDP socket (blocking with short timeouts)."""

    def __init__(self, port: int | None = None, key: bytes | None = None, tcp_port=None):
        if tcp_port is not None:
            self.sock = socket.create_connection(("127.0.0.1", tcp_port), timeout=5)
            self.sock.settimeout(0.02)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", port))
            self.sock.settimeout(0.02)
        self.tcp = tcp_port is not None
        self.mav = mavlink.MAVLink(None, GCS_SYSID, GCS_COMPID)
        if key is not None:
            self.sign_with(key)
        self.parser = mavlink.MAVLink(None, GCS_SYSID, GCS_COMPID)
        self.plant = None
        self.last: dict[str, object] = {}
        self.received: list = []
        self.raw_sent: list[bytes] = []

    def sign_with(self, key: bytes, link_id: int = 1) -> None:
        self.mav.signing.secret_key = key
        self.mav.signing.sign_outgoing = True
        self.mav.signing.link_id = link_id
        self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)

    def close(self):
        self.sock.close()

    def send(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(buf)
        return buf

    def send_raw(self, buf: bytes) -> None:
        if self.tcp:
            self.sock.sendall(buf)
        else:
            assert self.plant is not None, "no datagram from the plant yet"
            self.sock.sendto(buf, self.plant)

    def poll(self) -> None:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (socket.timeout, BlockingIOError):
            return
        if not self.tcp:
            self.plant = addr
        for m in self.parser.parse_buffer(data) or []:
            self.last[m.get_type()] = m
            self.received.append(m)

    def wait(self, pred, timeout=5.0, every=None):
        """Poll until pred(msg) for a received message; every() is called at 50 Hz."""
        t_end = time.monotonic() + timeout
        nxt = 0.0
        start = len(self.received)
        while time.monotonic() < t_end:
            if every is not None and time.monotonic() >= nxt:
                nxt = time.monotonic() + 0.02
                every()
            self.poll()
            for m in self.received[start:]:
                if pred(m):
                    return m
            start = len(self.received)
        raise AssertionError("timed out waiting for a message")

    def pump(self, duration, every=None):
        t_end = time.monotonic() + duration
        nxt = 0.0
        while time.monotonic() < t_end:
            if every is not None and time.monotonic() >= nxt:
                nxt = time.monotonic() + 0.02
                every()
            self.poll()

    def command(self, cmd, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(target, 1, cmd, 0, *p))


def is_type(name, **fields):
    return lambda m: m.get_type() == name and all(getattr(m, k) == v for k, v in fields.items())


def vision_sender(client: Client, vehicle):
    def send():
        t = vehicle.truth()
        r, p, y = (float(a) for a in quat_to_euler(t.q))
        client.send(client.mav.vision_position_estimate_encode(int(time.time() * 1e6),
                                                               *t.position, r, p, y))
    return send


def setpoint_sender(client: Client, q, thrust, mask=7, rates=(0.0, 0.0, 0.0)):
    def send():
        client.send(client.mav.set_attitude_target_encode(0, 1, 1, mask, q, *rates, thrust))
    return send


def both(*fns):
    def call():
        for f in fns:
            f()
    return call


@pytest.fixture
def px4_plant():
    port = free_udp_port()
    cfg = PlantConfig(mavlink=f"udp://127.0.0.1:{port}?local={free_udp_port()}", natnet=None)
    with plant_in_thread(cfg) as plant:
        client = Client(port)
        try:
            yield plant, client
        finally:
            client.close()


def test_px4_telemetry_params_and_services(px4_plant):
    plant, c = px4_plant
    hb = c.wait(is_type("HEARTBEAT"))
    assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (12, 2, 1, 1)
    assert hb.custom_mode == (4 << 16) | (3 << 24) and hb.base_mode & 1  # AUTO.LOITER
    assert hb.get_header().incompat_flags == 0  # unsigned MAVLink 2
    c.pump(0.3)
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "SYS_STATUS",
                 "EXTENDED_SYS_STATE", "ATTITUDE_TARGET"):
        assert name in c.last, name
    assert "LOCAL_POSITION_NED" not in c.last  # no position without vision
    imu = c.last["HIGHRES_IMU"]
    assert imu.zacc == pytest.approx(-9.80665, abs=0.3) and imu.zacc != -9.80665  # noisy
    assert c.last["EXTENDED_SYS_STATE"].landed_state == 1

    c.command(512, 148)  # REQUEST_MESSAGE AUTOPILOT_VERSION
    av = c.wait(is_type("AUTOPILOT_VERSION"))
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE

    # SET_MESSAGE_INTERVAL: ATTITUDE at 10 Hz.
    c.command(511, 30, 100_000)
    assert c.wait(is_type("COMMAND_ACK", command=511)).result == 0
    c.pump(0.1)
    n0 = sum(m.get_type() == "ATTITUDE" for m in c.received)
    c.pump(1.0)
    n = sum(m.get_type() == "ATTITUDE" for m in c.received) - n0
    assert 8 <= n <= 12

    c.send(c.mav.timesync_encode(0, 123456789))
    ts = c.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 123456789)
    assert ts.tc1 > 0

    c.send(c.mav.param_request_read_encode(1, 1, b"MPC_THR_HOVER", -1))
    pv = c.wait(is_type("PARAM_VALUE", param_id="MPC_THR_HOVER"))
    assert pv.param_value == pytest.approx(plant.vehicles[0].params["MPC_THR_HOVER"], rel=1e-6)
    c.send(c.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    pv = c.wait(is_type("PARAM_VALUE", param_id="COM_OBL_RC_ACT"))
    assert pv.param_type == 6 and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, 9))
    assert c.wait(is_type("PARAM_VALUE", param_id="COM_OF_LOSS_T")).param_value == 0.5
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 99.0, 9))  # out of range: kept
    assert c.wait(is_type("PARAM_VALUE", param_id="COM_OF_LOSS_T")).param_value == 0.5
    c.send(c.mav.param_request_list_encode(1, 1))
    c.pump(0.3)
    names = {m.param_id for m in c.received if m.get_type() == "PARAM_VALUE"}
    assert {"EKF2_EV_CTRL", "COM_DISARM_LAND", "MC_YAW_WEIGHT"} <= names


def test_px4_offboard_flight_failsafe_hold_then_land(px4_plant):
    plant, c = px4_plant
    v = plant.vehicles[0]
    c.wait(is_type("HEARTBEAT"))
    c.command(400, 1)
    ack = c.wait(is_type("COMMAND_ACK", command=400))
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert "vision" in c.wait(is_type("STATUSTEXT")).text

    # Bad input is ignored, counted, and does not stop the endpoint.
    c.send_raw(b"\xfd\x09garbage-not-mavlink")
    c.send(c.mav.set_attitude_target_encode(0, 1, 1, 7, [math.nan] * 4, 0, 0, 0, 0.5))
    c.send(c.mav.vision_position_estimate_encode(0, math.nan, 0, 0, 0, 0, 0))
    c.wait(is_type("HEARTBEAT"))
    assert plant.endpoints[0].counters["malformed"] >= 1
    assert v.core.rejected_inputs >= 1

    hover = v.params["MPC_THR_HOVER"]
    level = [1.0, 0.0, 0.0, 0.0]
    vision = vision_sender(c, v)
    c.wait(is_type("LOCAL_POSITION_NED"), every=vision)
    c.command(400, 1)
    assert c.wait(is_type("COMMAND_ACK", command=400), every=vision).result == 0
    c.pump(1.2, every=both(vision, setpoint_sender(c, level, 0.3)))
    c.command(176, 1, 6, 0)
    climb = both(vision, setpoint_sender(c, level, hover + 0.1))
    assert c.wait(is_type("COMMAND_ACK", command=176), every=climb).result == 0
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 6 << 16, every=climb)
    c.pump(1.2, every=climb)
    lp = c.last["LOCAL_POSITION_NED"]
    assert lp.z < -0.5 and lp.vz < -0.5  # climbing
    echo = c.last["ATTITUDE_TARGET"]
    assert echo.thrust == pytest.approx(hover + 0.1, abs=1e-6)
    pitch = math.radians(-8)
    q_tilt = [float(x) for x in euler_to_quat(0.0, pitch, 0.0)]
    # (a little under hover thrust, to end the climb)
    c.pump(1.5, every=both(vision, setpoint_sender(c, q_tilt, hover / math.cos(pitch) - 0.06)))
    assert c.last["LOCAL_POSITION_NED"].vx > 0.5  # nose down -> forward (north)
    assert c.last["ATTITUDE"].pitch == pytest.approx(pitch, abs=0.02)
    assert c.last["EXTENDED_SYS_STATE"].landed_state == 2  # in air

    # Setpoints stop: after COM_OF_LOSS_T, Hold (COM_OBL_RC_ACT 0, no RC).
    c.send(c.mav.param_set_encode(1, 1, b"EKF2_NOAID_TOUT", 0.5, 9))
    c.send(c.mav.param_set_encode(1, 1, b"MPC_LAND_SPEED", 2.0, 9))
    hb = c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode != 6 << 16,
                timeout=3.0, every=vision)
    assert hb.custom_mode == (4 << 16) | (3 << 24)
    c.pump(3.0, every=vision)
    p0 = v.truth().position
    c.pump(1.0, every=vision)
    assert math.dist(v.truth().position, p0) < 0.15  # holding
    # Vision stops too: position invalid after EKF2_NOAID_TOUT -> land -> disarm.
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == (4 << 16) | (6 << 24),
           timeout=3.0)
    c.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 1, timeout=12.0)
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, timeout=4.0)


def test_signing_refuses_unsigned_forged_and_replayed_commands():
    key = bytes(range(32))
    port = free_udp_port()
    cfg = PlantConfig(mavlink=f"udp://127.0.0.1:{port}?local={free_udp_port()}", natnet=None,
                      signing_key=key)
    with plant_in_thread(cfg) as plant:
        ep = plant.endpoints[0]
        c = Client(port)
        try:
            hb = c.wait(is_type("HEARTBEAT"))
            assert hb.get_header().incompat_flags & 1  # the plant signs what it sends
            c.send(c.mav.heartbeat_encode(18, 8, 0, 0, 0))  # allow-listed unsigned
            c.command(520)  # unsigned: ignored
            c.pump(0.3)
            assert "COMMAND_ACK" not in c.last
            assert ep.verifier.counters.rejected_unsigned == 1
            assert ep.verifier.counters.accepted_unsigned == 1
            c.sign_with(bytes(32))  # wrong key
            c.command(520)
            c.pump(0.3)
            assert "COMMAND_ACK" not in c.last
            assert ep.verifier.counters.rejected_bad_signature == 1
            c.sign_with(key)
            c.command(520)
            assert c.wait(is_type("COMMAND_ACK", command=520)).result == 0
            replay = c.send(c.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            assert c.wait(is_type("COMMAND_ACK", command=400)).result == 1  # no vision yet
            c.received.clear()
            c.send_raw(replay)
            c.pump(0.3)
            assert not any(m.get_type() == "COMMAND_ACK" for m in c.received)
            assert ep.verifier.counters.rejected_replay == 1
            assert ep.counters["rejected_signing"] == 3
            # A signed SETUP_SIGNING with an all-zero key turns signing off.
            c.send(c.mav.setup_signing_encode(1, 1, [0] * 32, 0))
            c.pump(0.3)
            assert ep.verifier is None
            c.mav.signing.secret_key, c.mav.signing.sign_outgoing = None, False
            c.command(520)
            assert c.wait(is_type("COMMAND_ACK", command=520)).result == 0
        finally:
            c.close()


def test_tcp_transport_and_several_vehicles_with_their_own_ids():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
    cfg = PlantConfig(autopilot="ardupilot", vehicles=2, mavlink=f"tcp://127.0.0.1:{base}",
                      natnet=None)
    try:
        ctx = plant_in_thread(cfg)
        plant = ctx.__enter__()
    except OSError:
        pytest.skip("the TCP port pair was taken meanwhile")
    try:
        clients = [Client(tcp_port=base + i) for i in range(2)]
        for i, c in enumerate(clients):
            hb = c.wait(is_type("HEARTBEAT"))
            assert (hb.get_srcSystem(), hb.autopilot, hb.custom_mode) == (i + 1, 3, 0)
        c = clients[1]
        c.send(c.mav.param_request_read_encode(2, 1, b"GUID_TIMEOUT", -1))
        assert c.wait(is_type("PARAM_VALUE", param_id="GUID_TIMEOUT")).param_value == 3.0
        c.send(c.mav.param_request_read_encode(2, 1, b"GUID_OPTIONS", -1))
        pv = c.wait(is_type("PARAM_VALUE", param_id="GUID_OPTIONS"))
        assert pv.param_type == 6 and pv.param_value == 0.0  # ArduPilot casts integers
        c.send(c.mav.set_mode_encode(2, 1, 20))  # GUIDED_NOGPS via SET_MODE
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 20)
        assert plant.vehicles[0].core.mode == 0  # vehicle 1 untouched
        for c in clients:
            c.close()
    finally:
        ctx.__exit__(None, None, None)


def test_ardupilot_guided_nogps_over_udp_climb_rate_semantics():
    port = free_udp_port()
    cfg = PlantConfig(autopilot="ardupilot",
                      mavlink=f"udp://127.0.0.1:{port}?local={free_udp_port()}", natnet=None)
    with plant_in_thread(cfg) as plant:
        v = plant.vehicles[0]
        c = Client(port)
        try:
            hb = c.wait(is_type("HEARTBEAT"))
            assert (hb.autopilot, hb.custom_mode) == (3, 0)
            vision = vision_sender(c, v)
            c.command(176, 1, 20)  # GUIDED_NOGPS
            assert c.wait(is_type("COMMAND_ACK", command=176), every=vision).result == 0
            c.command(400, 1)
            assert c.wait(is_type("COMMAND_ACK", command=400), every=vision).result == 0
            level = [1.0, 0.0, 0.0, 0.0]
            # 0.7 -> climb at (0.7 - 0.5) * 2 * 2.5 m/s = 1 m/s, taking off from the ground.
            c.pump(2.5, every=both(vision, setpoint_sender(c, level, 0.7, mask=0)))
            assert -v.truth().velocity[2] == pytest.approx(1.0, abs=0.1)
            # A mixed rate mask is rejected: back to level with climb rate 0.
            c.pump(1.5, every=both(vision, setpoint_sender(c, level, 0.7, mask=1)))
            assert abs(v.truth().velocity[2]) < 0.1
            assert v.core.rejected_targets > 10
            assert any(m.get_type() == "STATUSTEXT" and "rejected" in m.text for m in c.received)
        finally:
            c.close()


def test_odometry_in_enu_flu_is_converted_to_ned_frd():
    from sitl_plant.mavlink_endpoint import MavlinkEndpoint
    from sitl_plant.vehicle import Vehicle

    v = Vehicle("px4")
    ep = MavlinkEndpoint(v, lambda b: None)
    mav = mavlink.MAVLink(None, 1, 195)
    # ENU position (east 2, north 1, up 3); body FLU with its x axis along east (yaw 90 deg
    # in NED terms): the ENU quaternion is the identity.
    nan21 = [math.nan] * 21
    m = mav.odometry_encode(0, 4, 8, 2.0, 1.0, 3.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan21,
                            nan21, 0, 2, 0)
    ep.receive(m.pack(mav), "peer")
    assert v.core.vision.count == 1
    assert v.core.position_estimate() == pytest.approx((1.0, 2.0, -3.0))
    assert v.core.vision.yaw == pytest.approx(math.pi / 2)


def test_setup_signing_provisions_a_key_when_none_is_set():
    from sitl_plant.mavlink_endpoint import MavlinkEndpoint
    from sitl_plant.vehicle import Vehicle

    sent = []
    ep = MavlinkEndpoint(Vehicle("px4"), sent.append)
    mav = mavlink.MAVLink(None, 1, 195)
    key = bytes(range(100, 132))
    ep.receive(mav.setup_signing_encode(1, 1, list(key), 0).pack(mav), "peer")
    assert ep.verifier is not None and ep.verifier.key == key
    sent.clear()
    ep.receive(mav.command_long_encode(1, 1, 520, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav), "peer")
    assert not sent and ep.verifier.counters.rejected_unsigned == 1
