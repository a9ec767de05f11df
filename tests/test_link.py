"""companion.adapters.link and companion.adapters.preflight against the real plant over loopback UDP, and
against a pymavlink peer over a pty pair (serial) and TCP."""
from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import random
import socket
import struct
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.flight.autopilot import ARDUPILOT, PX4
from companion.config import LinkConfig
from companion.adapters.link import (BootClock, HeartbeatTimeout, LinkError, LinkUrl, MavlinkLink,
                                     load_signing_key, parse_url)
from companion.adapters.preflight import preflight
from companion.flight.values import MocapPose
from fields.rotation import quat_to_euler
from conftest import free_udp_port, plant_in_thread
from sitl_plant.runner import PlantConfig

pytestmark = pytest.mark.timeout(60)

FAST = dict(command_retries=3, command_timeout=0.3)  # a loopback answers in milliseconds


def plant_config(port: int, local: int, **kw) -> PlantConfig:
    """The plant sends from 127.0.0.1:local to 127.0.0.1:port."""
    return PlantConfig(mavlink=f"udp://127.0.0.1:{port}?local={local}", natnet=None, **kw)


async def until(pred, timeout: float = 5.0, what: str = "condition"):
    """Poll pred() on the loop until true (returns its value) or fail after timeout."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = pred()
        if value:
            return value
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


async def forward_mocap(link: MavlinkLink, vehicle, kind: str, hz: float = 50.0) -> None:
    """Forward the plant's true pose as a mocap system would, until cancelled."""
    seq = 0
    while True:
        t = vehicle.truth()
        seq += 1
        link.send_vision(MocapPose(time.monotonic(), t.position, t.q, seq), kind)
        await asyncio.sleep(1.0 / hz)


class Recorder:
    """A tlog sink: writes the .tlog and decodes every frame for the test to inspect."""

    def __init__(self, path):
        self.f = open(path, "wb")
        self.parser = mavlink.MAVLink(None, 255, 0)
        self.messages = []

    def __call__(self, t_usec: int, raw: bytes) -> None:
        self.f.write(struct.pack(">Q", t_usec) + raw)
        self.messages.extend(self.parser.parse_buffer(raw) or [])

    def close(self):
        self.f.close()


def read_tlog(path) -> list:
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while (m := conn.recv_msg()) is not None:
        out.append(m)
    conn.close()
    return out


# ---- URLs and keys ---------------------------------------------------------------------------
def test_parse_url_accepts_the_four_forms_and_names_what_is_wrong():
    assert parse_url("udpin:0.0.0.0:14540") == LinkUrl("udpin", "0.0.0.0", 14540)
    assert parse_url("udpout:[::1]:14580") == LinkUrl("udpout", "::1", 14580)
    assert parse_url("tcp:localhost:5760") == LinkUrl("tcp", "localhost", 5760)
    assert parse_url("serial:/dev/ttyAMA0:921600") == LinkUrl("serial", device="/dev/ttyAMA0",
                                                              baud=921600)
    for url, words in [("udp://127.0.0.1:14540", "unknown scheme"), ("14540", "unknown scheme"),
                       ("udpin:14540", "HOST:PORT"), ("tcp:host:0", "1..65535"),
                       ("udpout:host:port", "port 'port'"), ("serial:/dev/ttyS0", "DEVICE:BAUD"),
                       ("serial:/dev/ttyS0:fast", "baud rate 'fast'")]:
        with pytest.raises(LinkError, match=words):
            parse_url(url)


def test_signing_key_files(tmp_path):
    key = bytes(range(32))
    raw, hexed = tmp_path / "raw.key", tmp_path / "hex.key"
    raw.write_bytes(key)
    hexed.write_text(key.hex() + "\n")
    for p in (raw, hexed):
        p.chmod(0o600)
        assert load_signing_key(str(p)) == key
    loose = tmp_path / "loose.key"
    loose.write_bytes(key)
    loose.chmod(0o644)
    with pytest.raises(LinkError, match=f"{loose}.*mode 0644"):
        MavlinkLink(LinkConfig(url="udpin:127.0.0.1:14540", signing_key=str(loose)))
    short = tmp_path / "short.key"
    short.write_bytes(key[:31])
    short.chmod(0o600)
    with pytest.raises(LinkError, match=f"{short}.*32 raw bytes or 64 hex.*31 bytes"):
        load_signing_key(str(short))
    with pytest.raises(LinkError, match="No such file"):
        load_signing_key(str(tmp_path / "missing.key"))


def test_unusable_transports_are_clear_errors(tmp_path):
    async def run():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            url = f"udpin:127.0.0.1:{taken.getsockname()[1]}"
            with pytest.raises(LinkError, match=f"{url}: .*in use"):
                await MavlinkLink(LinkConfig(url=url)).open()
        missing = tmp_path / "ttyNONE"
        async with MavlinkLink(LinkConfig(url=f"serial:{missing}:57600")) as link:
            with pytest.raises(HeartbeatTimeout, match=f"last error: .*{missing}"):
                await link.wait_heartbeat(0.3)
            assert link.stats.connects == 0 and link.stats.tx_dropped >= 1

    asyncio.run(run())


# ---- PX4 over udpin ---------------------------------------------------------------------------
def test_px4_heartbeat_telemetry_arming_params_offboard_and_tlog(tmp_path):
    port = free_udp_port()
    with plant_in_thread(plant_config(port, free_udp_port())) as plant:
        rec = Recorder(tmp_path / "flight.tlog")
        try:
            asyncio.run(_px4_session(plant, LinkConfig(url=f"udpin:127.0.0.1:{port}", **FAST), rec))
        finally:
            rec.close()
    # The tlog is what mavlogdump reads: our heartbeats and commands, the vehicle's telemetry.
    msgs = read_tlog(tmp_path / "flight.tlog")
    assert len(msgs) == len(rec.messages) > 200
    kinds = {(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in msgs}
    assert {("HEARTBEAT", 1, 191), ("HEARTBEAT", 1, 1), ("COMMAND_LONG", 1, 191),
            ("VISION_POSITION_ESTIMATE", 1, 191), ("ATTITUDE", 1, 1),
            ("PARAM_VALUE", 1, 1)} <= kinds
    ours = next(m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191)
    assert (ours.type, ours.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                           mavlink.MAV_AUTOPILOT_INVALID)
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 60


async def _px4_session(plant, cfg: LinkConfig, rec: Recorder) -> None:
    v = plant.vehicles[0]
    texts, imu = [], []
    async with MavlinkLink(cfg, tlog=rec) as link:
        link.on_status_text = lambda severity, text: texts.append((severity, text))
        link.on_imu = lambda t, accel: imu.append((t, accel))
        assert await link.wait_heartbeat(5.0) == mavlink.MAV_AUTOPILOT_PX4
        assert link.autopilot == 12 and link.flavour is PX4
        await until(lambda: link.telemetry.accel_body and link.telemetry.battery_v
                    and link.telemetry.q and link.telemetry.body_rates, what="telemetry")
        tel, truth = link.telemetry, v.truth()
        assert (tel.armed, tel.landed, tel.in_offboard, tel.mode_name) == (False, True, False,
                                                                          "LOITER")
        assert tel.q == pytest.approx(truth.q, abs=0.01)
        assert tel.body_rates == pytest.approx(truth.rates, abs=0.05)
        assert tel.accel_body == pytest.approx((0.0, 0.0, -9.80665), abs=0.3)
        assert tel.battery_v == pytest.approx(16.2)
        assert tel.position is None  # no position until vision is fused
        assert 0.0 <= tel.heartbeat_age < math.inf
        assert imu and imu[-1][1] == tel.accel_body

        # Arming is refused without vision, with PX4's reason; accepted once poses flow.
        refused = await link.command_long(400, (1,))
        assert (refused.result, refused.tries, refused.ok) == (
            mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 1, False)
        assert "TEMPORARILY_REJECTED" in refused.text and "no vision position" in refused.text
        assert any("no vision position" in t for _, t in texts)
        vision = asyncio.create_task(forward_mocap(link, v, "vision"))
        try:
            await until(lambda: link.telemetry.position, what="LOCAL_POSITION_NED")
            assert link.telemetry.position == pytest.approx(v.truth().position, abs=0.02)
            assert link.telemetry.velocity == pytest.approx((0, 0, 0), abs=0.05)
            assert v.core.vision.count > 0
            armed = await link.command_long(400, (1,))
            # The text also carries any STATUSTEXT the autopilot sent during the exchange.
            assert armed.ok and armed.text.split(";")[0] == "MAV_RESULT_ACCEPTED"
            await until(lambda: link.telemetry.armed, what="armed HEARTBEAT")

            # Parameters: floats, PX4's bytewise integers, unknown names, preflight.
            assert await link.param_get("MPC_THR_HOVER") == pytest.approx(
                v.params["MPC_THR_HOVER"], rel=1e-6)
            assert await link.param_get("EKF2_EV_CTRL") == 11.0
            assert await link.param_set("COM_OBL_RC_ACT", 4) == 4.0
            assert v.params["COM_OBL_RC_ACT"] == 4.0
            assert await link.param_set("COM_OF_LOSS_T", 0.5) == 0.5
            assert await link.param_set("COM_OF_LOSS_T", 99.0) == 0.5  # out of range: refused
            assert await link.param_get("NO_SUCH_PARAM") is None
            problems = await preflight(link, PX4, set_params=False)
            assert problems == ["COM_OF_LOSS_T = 0.5, needs 1: offboard-loss timeout, s "
                                "(our loop streams far faster)"]
            assert await link.param_set("EKF2_EV_CTRL", 7) == 7.0  # yaw bit cleared
            problems = await preflight(link, PX4, set_params=False)
            assert len(problems) == 2 and problems[1].startswith(
                "EKF2_EV_CTRL = 7, needs bits 0, 1, 3 (11): ")
            assert await preflight(link, PX4, set_params=True) == []
            assert v.params["EKF2_EV_CTRL"] == 15.0  # bit 2 kept: bits are added, not replaced
            assert v.params["COM_OF_LOSS_T"] == 1.0
            # A parameter the autopilot does not answer for is a problem, not a crash.
            asking_more = dataclasses.replace(PX4, required_params={
                **PX4.required_params, "EKF2_HGT_REF": (3, "height from the mocap")})
            assert await preflight(link, asking_more, set_params=True) == [
                "EKF2_HGT_REF: no answer from the autopilot, needs 3: height from the mocap"]

            # Offboard: stream setpoints, switch, and see them echoed in ATTITUDE_TARGET.
            async def stream():
                while True:
                    sent = link.send_attitude_target(7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                                     0.3, int(time.monotonic() * 1000))
                    assert len(sent) == 51  # 39-byte payload, unsigned MAVLink 2
                    await asyncio.sleep(0.02)

            setpoints = asyncio.create_task(stream())
            try:
                await asyncio.sleep(1.2)  # PX4 wants a second of proof-of-life first
                assert (await link.command_long(*PX4.set_offboard())).ok
                await until(lambda: link.telemetry.in_offboard, what="OFFBOARD HEARTBEAT")
                assert link.telemetry.mode_name == "OFFBOARD"
                n = len(rec.messages)
                echo = await until(lambda: next(
                    (m for m in rec.messages[n:] if m.get_type() == "ATTITUDE_TARGET"), None),
                    what="ATTITUDE_TARGET")
                assert echo.thrust == pytest.approx(0.3, abs=1e-6) and echo.type_mask == 0
            finally:
                setpoints.cancel()

            # Junk sent to our port is counted; the vehicle keeps its reply address.
            before = link.stats
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
                frame = mavlink.MAVLink(None, 1, 1).heartbeat_encode(2, 12, 0, 0, 0).pack(
                    mavlink.MAVLink(None, 1, 1))
                for payload in (b"\xfd\x09garbage-not-mavlink", os.urandom(300), frame[:-3],
                                frame[:-1] + bytes([frame[-1] ^ 0xFF])):
                    junk.sendto(payload, ("127.0.0.1", link.url.port))
                await asyncio.sleep(0.2)
            after = link.stats
            assert after.bad >= before.bad + 4
            assert (await link.command_long(400, (0, 21196))).ok  # forced disarm still answered
            await until(lambda: not link.telemetry.armed, what="disarmed HEARTBEAT")
            assert link.stats.rx > after.rx
        finally:
            vision.cancel()
        # At most the first heartbeat, sent before the vehicle was heard, had nowhere to go.
        assert link.stats.tx_dropped <= 1 and link.stats.callback_errors == 0


# ---- ArduPilot over udpout -------------------------------------------------------------------
def test_ardupilot_preflight_fixes_defaults_and_odometry_allows_guided_arming():
    local = free_udp_port()
    with plant_in_thread(plant_config(free_udp_port(), local, autopilot="ardupilot")) as plant:
        cfg = LinkConfig(url=f"udpout:127.0.0.1:{local}", autopilot="ardupilot", **FAST)
        asyncio.run(_ardupilot_session(plant, cfg))


async def _ardupilot_session(plant, cfg: LinkConfig) -> None:
    v = plant.vehicles[0]
    async with MavlinkLink(cfg) as link:
        assert await link.wait_heartbeat(5.0) == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert link.flavour is ARDUPILOT
        await until(lambda: link.telemetry.mode_name, what="HEARTBEAT decoded")
        assert link.telemetry.mode_name == "STABILIZE" and not link.telemetry.in_offboard

        problems = await preflight(link, ARDUPILOT, set_params=False)
        assert problems == [
            "GUID_OPTIONS = 0, needs bit 3 (8): bit 3: SET_ATTITUDE_TARGET thrust is thrust, "
            "not climb rate",
            "GUID_TIMEOUT = 3, needs 0.5..1: how long (s) the vehicle flies our last setpoint "
            "if we stop: short, yet above a scheduling hiccup"]
        assert v.params["GUID_OPTIONS"] == 0.0  # checking changes nothing
        assert await preflight(link, ARDUPILOT, set_params=True) == []
        assert (v.params["GUID_OPTIONS"], v.params["GUID_TIMEOUT"]) == (8.0, 1.0)
        # Bits are checked as bits: other options may be set too, and are kept when fixing.
        assert await link.param_set("GUID_OPTIONS", 4 + 8) == 12.0
        assert await preflight(link, ARDUPILOT, set_params=False) == []
        assert await link.param_set("GUID_OPTIONS", 4) == 4.0
        assert await preflight(link, ARDUPILOT, set_params=True) == []
        assert v.params["GUID_OPTIONS"] == 12.0
        # A parameter the autopilot refuses to change is reported, not assumed fixed.
        assert await link.param_set("VISO_TYPE", 0) == 0.0
        plant_set = v.set_param
        v.set_param = lambda name, value: "refused"  # an autopilot that keeps its value
        try:
            problems = await preflight(link, ARDUPILOT, set_params=True)
        finally:
            v.set_param = plant_set
        assert problems == ["VISO_TYPE = 0, needs 1..3: ArduPilot must accept the mocap poses "
                            "we forward; setting 1 failed: the autopilot reports 0"]
        assert await preflight(link, ARDUPILOT, set_params=True) == []

        guided = ARDUPILOT.set_offboard()[0], (1.0, 4.0)  # GUIDED needs a position
        refused = await link.command_long(*guided)
        assert refused.result == mavlink.MAV_RESULT_FAILED and "needs position" in refused.text
        odometry = asyncio.create_task(forward_mocap(link, v, "odometry", hz=30.0))
        try:
            await until(lambda: link.telemetry.position, what="LOCAL_POSITION_NED")
            assert link.telemetry.position == pytest.approx(v.truth().position, abs=0.02)
            assert (await link.command_long(*guided)).ok
            assert (await link.command_long(400, (1,))).ok
            await until(lambda: link.telemetry.armed and link.telemetry.in_offboard,
                        what="armed in GUIDED")
            assert link.telemetry.mode_name == "GUIDED"
            r = await link.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0)
            assert r.ok and plant.endpoints[0].intervals[30] == pytest.approx(0.1)
        finally:
            odometry.cancel()


# ---- signing ---------------------------------------------------------------------------------
def test_signing_end_to_end(tmp_path):
    key = os.urandom(32)
    good = tmp_path / "good.key"
    good.write_text(key.hex())
    good.chmod(0o600)
    wrong = tmp_path / "wrong.key"
    wrong.write_bytes(bytes(32))
    wrong.chmod(0o600)
    local = free_udp_port()
    with plant_in_thread(plant_config(free_udp_port(), local, signing_key=key)) as plant:
        asyncio.run(_signing_session(plant, local, str(good), str(wrong)))
    asyncio.run(_unsigned_input_rejected(key, str(good)))


async def _signing_session(plant, local: int, good: str, wrong: str) -> None:
    counters = plant.endpoints[0].verifier.counters
    url = f"udpout:127.0.0.1:{local}"
    async with MavlinkLink(LinkConfig(url=url, signing_key=good, **FAST)) as link:
        assert await link.wait_heartbeat(5.0) == 12  # the plant signs; we verified it
        assert (await link.command_long(520)).ok
        assert await link.param_get("MPC_THR_HOVER") is not None
        frame = link.send_attitude_target(7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.2, 0)
        assert frame[2] & 1 and len(frame) == 51 + 13  # signed: 13-byte trailer
        s = link.stats
        assert s.rx > 0 and (s.unsigned_rejected, s.bad_signature, s.replayed) == (0, 0, 0)
    assert counters.accepted_signed > 0
    assert counters.rejected_bad_signature == counters.rejected_unsigned == 0

    # A link with the wrong key: the plant drops our commands, we drop its telemetry.
    async with MavlinkLink(LinkConfig(url=url, signing_key=wrong, **FAST)) as link:
        r = await link.command_long(520)
        assert (r.result, r.tries) == (None, 3) and not r.ok and "no COMMAND_ACK" in r.text
        assert link.autopilot is None and link.stats.bad_signature > 0
        with pytest.raises(HeartbeatTimeout, match="bad signature") as exc:
            await link.wait_heartbeat(0.2)
        assert isinstance(exc.value, TimeoutError) and isinstance(exc.value, LinkError)
    assert counters.rejected_bad_signature >= 3


async def _unsigned_input_rejected(key: bytes, good: str) -> None:
    """A signing link drops unsigned and replayed frames and keeps signed ones."""
    port = free_udp_port()
    async with MavlinkLink(LinkConfig(url=f"udpin:127.0.0.1:{port}", signing_key=good)) as link:
        vehicle = mavlink.MAVLink(None, 1, 1)
        hb = vehicle.heartbeat_encode(2, 12, 0, 0, 0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(hb.pack(vehicle), ("127.0.0.1", port))
            await until(lambda: link.stats.unsigned_rejected == 1, what="unsigned rejected")
            assert link.autopilot is None
            vehicle.signing.secret_key, vehicle.signing.sign_outgoing = key, True
            vehicle.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            signed = hb.pack(vehicle)
            s.sendto(signed, ("127.0.0.1", port))
            assert await link.wait_heartbeat(2.0) == 12
            s.sendto(signed, ("127.0.0.1", port))  # the same frame again
            await until(lambda: link.stats.replayed == 1, what="replay rejected")


# ---- a pymavlink autopilot on a pty (serial) and on TCP ---------------------------------------
class Peer:
    """A minimal autopilot (sysid 1, compid 1) on the far end of a byte stream: answers
    COMMAND_LONG from ``ack_from`` confirmation on, records all it receives."""

    def __init__(self, write, autopilot: int = 12, custom_mode: int = 4 << 16 | 3 << 24,
                 ack_from: int = 0):
        self.write = write
        self.autopilot = autopilot
        self.mav = mavlink.MAVLink(None, 1, 1)
        self.parser = mavlink.MAVLink(None, 1, 1)
        self.custom_mode = custom_mode
        self.ack_from = ack_from
        self.received: list = []

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.write(buf)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(2, self.autopilot, 1, self.custom_mode, 4))

    def feed(self, data: bytes) -> None:
        for m in self.parser.parse_buffer(data) or []:
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG" and m.confirmation >= self.ack_from:
                self.send(self.mav.command_ack_encode(m.command, 0, 0, 0, m.get_srcSystem(),
                                                      m.get_srcComponent()))

    def got(self, mtype: str) -> list:
        return [m for m in self.received if m.get_type() == mtype]


def test_serial_link_over_a_pty_pair_answers_timesync_and_retries_commands():
    master, slave = os.openpty()
    try:
        asyncio.run(_serial_session(master, os.ttyname(slave)))
    finally:
        os.close(master)
        os.close(slave)


async def _serial_session(master: int, device: str) -> None:
    loop = asyncio.get_running_loop()
    os.set_blocking(master, False)
    peer = Peer(lambda b: os.write(master, b), ack_from=1)  # ignores the first try
    loop.add_reader(master, lambda: peer.feed(os.read(master, 4096)))
    now = [100.0]  # the link's clock, stepped by hand
    cfg = LinkConfig(url=f"serial:{device}:115200", **FAST)
    try:
        async with MavlinkLink(cfg, clock=lambda: now[0]) as link:
            await until(lambda: peer.got("HEARTBEAT"), what="our HEARTBEAT on the pty")
            ours = peer.got("HEARTBEAT")[0]
            assert (ours.type, ours.autopilot, ours.get_srcSystem(), ours.get_srcComponent()) == (
                18, 8, 1, 191)
            peer.heartbeat()
            assert await link.wait_heartbeat(2.0) == 12
            now[0] = 102.5
            assert link.telemetry.heartbeat_age == pytest.approx(2.5)
            assert link.telemetry.t == 100.0 and link.telemetry.mode_name == "LOITER"

            peer.send(peer.mav.timesync_encode(0, 777_000))
            reply = await until(lambda: peer.got("TIMESYNC"), what="TIMESYNC reply")
            assert (reply[0].tc1, reply[0].ts1) == (102_500_000_000, 777_000)

            r = await link.command_long(520, (1,))
            assert (r.ok, r.tries) == (True, 2)
            assert [m.confirmation for m in peer.got("COMMAND_LONG")] == [0, 1]

            # Junk on the line between frames: counted, the stream resynchronises.
            os.write(master, b"\x00\xff\xfe junk \xfd\x01")
            peer.custom_mode = 6 << 16
            for _ in range(3):  # a false frame start swallows the bytes after it
                peer.heartbeat()
            await until(lambda: link.telemetry.in_offboard, what="HEARTBEAT after junk")
            assert link.stats.bad > 0 and link.stats.connects == 1
    finally:
        loop.remove_reader(master)


def test_tcp_link_reconnects_after_the_peer_drops_it():
    asyncio.run(_tcp_session())


async def _tcp_session() -> None:
    connections: list[tuple[Peer, asyncio.StreamWriter]] = []

    async def serve(reader, writer):
        # ArduCopter ACRO (1), then ALT_HOLD (2): tells the connections apart.
        peer = Peer(writer.write, autopilot=3, custom_mode=len(connections) + 1)
        connections.append((peer, writer))
        peer.heartbeat()
        while data := await reader.read(4096):
            peer.feed(data)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        async with MavlinkLink(LinkConfig(url=f"tcp:127.0.0.1:{port}", autopilot="ardupilot",
                                          **FAST)) as link:
            assert await link.wait_heartbeat(5.0) == 3
            await until(lambda: link.telemetry.mode_name == "ACRO", what="first connection")
            connections[0][1].close()  # the vehicle side drops the connection
            await until(lambda: link.stats.connects == 2, what="reconnect")
            await until(lambda: link.telemetry.mode_name == "ALT_HOLD", what="second HEARTBEAT")
            assert (await link.command_long(520)).ok
            assert connections[1][0].got("COMMAND_LONG")
    finally:
        server.close()
        await server.wait_closed()


# ---- the codec against pymavlink's -------------------------------------------------------------
_INT_BITS = {"int8_t": (8, True), "uint8_t": (8, False), "int16_t": (16, True),
             "uint16_t": (16, False), "int32_t": (32, True), "uint32_t": (32, False),
             "int64_t": (64, True), "uint64_t": (64, False)}


def _random_value(rng, ftype: str):
    if rng.random() < 0.3:  # zeros: MAVLink 2 drops a payload's trailing zero bytes
        return 0.0 if ftype in ("float", "double") else 0
    if ftype in ("float", "double"):
        return rng.uniform(-1e4, 1e4)
    bits, signed = _INT_BITS[ftype]
    return rng.randrange(-2 ** (bits - 1), 2 ** (bits - 1)) if signed else rng.randrange(2 ** bits)


def _random_args(rng, cls) -> list:
    """Constructor arguments of pymavlink message class cls, over their whole range."""
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if ftype == "char":
            args.append(bytes(rng.choice(b"\0AZaz09_") for _ in range(rng.randrange(n + 1))))
        elif n:
            args.append([_random_value(rng, ftype) for _ in range(n)])
        else:
            args.append(_random_value(rng, ftype))
    return args


def _signed_link(tmp_path, key: bytes, **kw) -> MavlinkLink:
    path = tmp_path / "link.key"
    path.write_bytes(key)
    path.chmod(0o600)
    return MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", signing_key=str(path)), **kw)


@pytest.mark.parametrize("signed", [False, True])
def test_sent_frames_are_byte_for_byte_what_pymavlink_packs(tmp_path, monkeypatch, signed):
    """Every message of the dialect, several hundred sends (the sequence wraps), with and
    without signing: our frames against pymavlink's ``pack`` of the same message."""
    from companion.adapters import link as link_module
    from companion.adapters.link import _MESSAGES, _codec

    # A wall clock standing still: each signed message must still get a new stamp.
    now = int((time.time() - 1420070400) * 100_000)
    monkeypatch.setattr(link_module, "_signing_now", lambda: now)
    rng = random.Random(5)
    key = bytes(range(32))
    link = (_signed_link(tmp_path, key) if signed
            else MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9")))
    ref = mavlink.MAVLink(None, link.cfg.own_system_id, link.cfg.own_component_id)
    if signed:
        ref.signing.secret_key, ref.signing.sign_outgoing = key, True
    classes = sorted(_MESSAGES.values(), key=lambda c: c.id)
    stamps = []

    def expect(frame: bytes, msg) -> None:
        if signed:  # ours also follows the wall clock: give pymavlink the stamp we used
            lo, hi = struct.unpack("<IH", frame[-12:-6])
            stamps.append(lo | hi << 32)
            ref.signing.timestamp = stamps[-1]
        assert frame == msg.pack(ref), msg.get_type()
        ref.seq = (ref.seq + 1) % 256

    for i in range(700):
        if i % 2:  # the control loop's setpoint through the public call
            q = [rng.uniform(-1, 1) for _ in range(4)]
            rates = (rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0 if i % 3 else rng.uniform(-3, 3))
            mask, thrust, ms = rng.choice((0, 7, 128)), rng.uniform(0, 1), rng.randrange(2 ** 32)
            frame = link.send_attitude_target(mask, q, rates, thrust, ms)
            expect(frame, ref.set_attitude_target_encode(ms, 1, 1, mask, q, *rates, thrust))
        else:
            cls = classes[(i // 2) % len(classes)]
            args = _random_args(rng, cls)
            expect(link._send(_codec(cls.msgname), *args), cls(*args))
    pose = MocapPose(12.345678, (0.9, 1.5, -0.5), (0.9990482, 0.0174524, -0.0348995, 0.0130896), 1)
    frame = link.send_vision(pose, "vision")
    roll, pitch, yaw = quat_to_euler(pose.q)
    cov = [0.0] * 21
    for i in (0, 6, 11):
        cov[i] = 0.01 ** 2
    for i in (15, 18, 20):
        cov[i] = 0.02 ** 2
    expect(frame, ref.vision_position_estimate_encode(12345678, 0.9, 1.5, -0.5, roll, pitch,
                                                      yaw, covariance=cov))
    frame = link.send_vision(pose, "odometry")
    nan = math.nan
    expect(frame, ref.odometry_encode(12345678, 20, 12, 0.9, 1.5, -0.5, pose.q, nan, nan, nan,
                                      nan, nan, nan, cov, [nan] + [0.0] * 20, 0, 2, 100))
    assert ref.seq == link._seq and link.stats.tx_dropped == 702  # never opened: none sent
    if signed:
        assert stamps == sorted(set(stamps))  # strictly increasing: never a replay to the peer
        assert stamps[0] >= now


def test_received_fields_are_what_pymavlink_decodes():
    """Every message of the dialect, MAVLink 1 and 2, extension fields and arrays: the
    codec's fields against pymavlink's decode of the same frame."""
    from companion.adapters.link import _MESSAGES, _codec

    rng = random.Random(6)
    sender = mavlink.MAVLink(None, 1, 1)
    parser = mavlink.MAVLink(None, 255, 0)
    checked = 0
    for cls in sorted(_MESSAGES.values(), key=lambda c: c.id):
        codec = _codec(cls.msgname)
        for v1 in (False, True):
            if v1 and cls.id > 255:
                continue
            frame = bytes(cls(*_random_args(rng, cls)).pack(sender, force_mavlink1=v1))
            (ref,) = parser.parse_buffer(frame)
            start = 6 if v1 else 10
            got = codec.decode(frame, start, frame[1])
            assert got.get_type() == ref.get_type() == cls.msgname
            for name in cls.fieldnames:
                assert getattr(got, name) == getattr(ref, name), (cls.msgname, v1, name)
            checked += 1
    assert checked > 400


def _frame(msg, sender=None) -> bytes:
    sender = sender or mavlink.MAVLink(None, 1, 1)
    return bytes(msg.pack(sender))


def test_received_frames_are_checked_and_only_handled_ones_unpacked(monkeypatch):
    from companion.adapters import link as link_module

    decoded = []
    real_decode = link_module._Codec.decode
    monkeypatch.setattr(link_module._Codec, "decode",
                        lambda self, *a: decoded.append(self.name) or real_decode(self, *a))
    tlog = []
    link = MavlinkLink(LinkConfig(url="udpin:127.0.0.1:14540"), clock=lambda: 50.0,
                       tlog=lambda t, raw: tlog.append(bytes(raw)))
    m = mavlink.MAVLink(None, 1, 1)
    unhandled = _frame(m.attitude_target_encode(10, 7, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.5))
    assert link._feed(unhandled, datagram=True)
    assert (link.stats.rx, link.stats.bad, decoded, tlog) == (1, 0, [], [unhandled])

    attitude = _frame(m.attitude_encode(20, 0.1, 0.2, 0.3, 1.5, -2.5, 0.25))
    imu = _frame(m.highres_imu_encode(7, 0.5, -0.25, -9.75, *[0.0] * 10, 0))
    assert link._feed(attitude + imu, datagram=True)  # two frames in one datagram
    assert decoded == ["ATTITUDE", "HIGHRES_IMU"] and tlog[1:] == [attitude, imu]
    tel = link.telemetry
    assert (tel.body_rates, tel.rates_t, tel.accel_body, tel.t) == (
        (1.5, -2.5, 0.25), 50.0, (0.5, -0.25, -9.75), 50.0)
    assert set(link._tel) == {f.name for f in dataclasses.fields(tel)}

    # A corrupted frame, handled or not, is malformed: not counted as received, not logged.
    for good in (unhandled, attitude):
        bad = bytearray(good)
        bad[12] ^= 0x01
        assert not link._feed(bytes(bad), datagram=True)
    assert (link.stats.rx, link.stats.bad, len(tlog), len(decoded)) == (3, 2, 3, 2)
    assert link.telemetry.body_rates == (1.5, -2.5, 0.25)
    # An incompat flag we do not know (only "signed" exists) makes the frame unreadable,
    # even with a good CRC.
    flagged = bytearray(attitude)
    flagged[2] = 0x02
    flagged[-2:] = struct.pack("<H", mavlink.x25crc(bytes(flagged[1:-2]) + bytes(
        [mavlink.MAVLink_attitude_message.crc_extra])).crc)
    assert not link._feed(bytes(flagged), datagram=True)
    assert (link.stats.rx, link.stats.bad) == (3, 3)
    # Junk before a frame is one piece; the frame after it still counts.
    assert link._feed(b"\x00junk" + attitude, datagram=True)
    assert (link.stats.rx, link.stats.bad) == (4, 4)
    # A datagram cut short is malformed; a stream holds the part for the next chunk.
    assert not link._feed(attitude[:-4], datagram=True)
    assert link.stats.bad == 5 and link._parser.buf_len() == 0
    assert not link._feed(attitude[:-4], datagram=False)
    assert link._parser.buf_len() == len(attitude) - 4
    assert link._feed(attitude[-4:], datagram=False) and link.stats.bad == 5
    # MAVLink 1 is read too.
    v1 = bytes(m.attitude_encode(30, 0, 0, 0, 0.5, 0.5, 0.5).pack(m, force_mavlink1=True))
    assert v1[0] == mavlink.PROTOCOL_MARKER_V1 and link._feed(v1, datagram=True)
    assert link.telemetry.body_rates == (0.5, 0.5, 0.5)
    # An id outside the dialect cannot be CRC-checked: logged, but nobody's.
    unknown = bytes([0xFD, 1, 0, 0, 0, 1, 1, 3, 0, 0, 42, 0, 0])
    assert not link._feed(unknown, datagram=True)
    assert link.stats.foreign == 1 and tlog[-1] == unknown
    # Another system's message is checked and logged, never handled.
    elsewhere = mavlink.MAVLink(None, 2, 1)
    other = _frame(elsewhere.attitude_encode(0, 0, 0, 0, 9.0, 9.0, 9.0), elsewhere)
    n = len(decoded)
    assert not link._feed(other, datagram=True)
    assert link.stats.foreign == 2 and len(decoded) == n and tlog[-1] == other


def test_a_signing_link_verifies_every_frame_before_it_counts(tmp_path):
    key = bytes(range(32))
    link = _signed_link(tmp_path, key)
    vehicle = mavlink.MAVLink(None, 1, 1)
    forger = mavlink.MAVLink(None, 1, 1)
    now = int((time.time() - 1420070400) * 100_000)
    for mav, k in ((vehicle, key), (forger, bytes(32))):
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = k, True, now
    unsigned = _frame(mavlink.MAVLink(None, 1, 1).attitude_target_encode(
        0, 0, [1, 0, 0, 0], 0, 0, 0, 0))
    forged = _frame(forger.attitude_encode(0, 0, 0, 0, 7.0, 7.0, 7.0), forger)
    signed = _frame(vehicle.attitude_encode(0, 0, 0, 0, 1.0, 2.0, 3.0), vehicle)
    corrupt = bytearray(_frame(vehicle.attitude_encode(0, 0, 0, 0, 4.0, 4.0, 4.0), vehicle))
    corrupt[14] ^= 0x10
    for frame in (unsigned, forged, bytes(corrupt)):
        assert not link._feed(frame, datagram=True)
    s = link.stats
    assert (s.rx, s.unsigned_rejected, s.bad_signature, s.bad) == (0, 1, 1, 1)
    assert link._feed(signed, datagram=True) and link.telemetry.body_rates == (1.0, 2.0, 3.0)
    assert not link._feed(signed, datagram=True) and link.stats.replayed == 1
    assert link.stats.rx == 1


def test_body_rates_are_timed_by_the_autopilot_stamp_so_a_queued_backlog_stays_old():
    """ATTITUDE every 20 ms, each read 1-3 ms after its stamp; then the process held
    0.7 s, and the 35 messages queued meanwhile read in one burst at its end: each
    sample's rates_t is its own stamp on the fastest message's offset, so the burst spans
    the 0.7 s it was sampled over instead of all being 'now' (the estimator then drops
    the ones older than its filter instead of fusing them as the vehicle's rates now)."""
    now = [100.0]
    link = MavlinkLink(LinkConfig(url="udpin:127.0.0.1:14540"), clock=lambda: now[0])
    m = mavlink.MAVLink(None, 1, 1)
    offset = 100.0  # the companion clock at the autopilot's boot
    rng = random.Random(3)

    def attitude(k):
        rate = 0.01 * k
        return _frame(m.attitude_encode(20 * k, 0.0, 0.0, 0.0, rate, 0.0, 0.0))

    for k in range(1, 51):  # one second of the stream, delays 1-3 ms
        now[0] = offset + 0.02 * k + 0.001 + 0.002 * rng.random()
        assert link._feed(attitude(k), datagram=True)
        tel = link.telemetry
        assert tel.rates_t <= now[0] and tel.body_rates[0] == pytest.approx(0.01 * k)
    fastest = link.telemetry.rates_t - (offset + 1.0)
    assert 0.001 <= fastest <= 0.003
    now[0] = offset + 1.7 + 0.002  # held: 35 samples queued, all read now
    times = []
    for k in range(51, 86):
        assert link._feed(attitude(k), datagram=True)
        times.append(link.telemetry.rates_t)
    expected = [offset + 0.02 * k + fastest for k in range(51, 86)]
    # The offset may grow by the clocks' drift allowance over the 0.7 s held.
    assert times == pytest.approx(expected, abs=BootClock.DRIFT * 0.7 + 1e-9)
    assert now[0] - times[0] > 0.65  # the first of the burst is 0.68 s old, not 'now'


def test_datagrams_queued_while_the_loop_was_held_are_all_read_in_its_next_pass():
    """A burst queued in the socket (streams due at one instant, or what arrived while
    the process was not scheduled) is read in the pass after it, not one datagram per
    loop pass: a tick there sees the newest telemetry. At most _Datagrams.DRAIN + 1 per
    wake-up, so a flood cannot hold the loop."""
    from companion.adapters.link import _Datagrams

    m = mavlink.MAVLink(None, 1, 1)
    burst = [_frame(m.attitude_encode(20 * k, 0.0, 0.0, 0.0, 0.01 * k, 0.0, 0.0))
             for k in range(1, 41)]

    async def main():
        host, port = "127.0.0.1", free_udp_port()
        link = MavlinkLink(LinkConfig(url=f"udpin:{host}:{port}"))
        await link.open()
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for frame in burst:  # loopback: in the link's socket when sendto returns
                    s.sendto(frame, (host, port))
                await asyncio.sleep(0)  # the pass whose select sees the socket readable
                await asyncio.sleep(0)
                first, rates = link.stats.rx, link.telemetry.body_rates
                for _ in range(200):  # a flood: DRAIN + 1 per pass at most
                    s.sendto(burst[0], (host, port))
                await asyncio.sleep(0)
                await asyncio.sleep(0)
                second = link.stats.rx - first
            return first, second, rates
        finally:
            await link.close()

    first, second, rates = asyncio.run(main())
    assert first == len(burst) and rates[0] == pytest.approx(0.4)
    assert 0 < second <= _Datagrams.DRAIN + 1


@pytest.mark.parametrize("rate", [0.985, 0.991, 1.0, 1.0 + 1e-4, 1.02])
def test_boot_clock_follows_an_autopilot_clock_that_runs_at_its_own_pace(rate):
    """A simulated autopilot keeps its own time: PX4 SIH in lockstep ran at 0.985-0.991
    of the wall. Its attitude stream (50 Hz, link delays 1-4 ms) is mapped to the time
    each report was sent, to within the fastest delay's 1 ms plus the jitter of the
    buckets' minima, after the skew is measured (MIN_BUCKETS + 1 s), for two minutes.
    Held to 100 ppm of drift, the mapping fell behind by 9-15 ms a second: 1.1-1.8 s after
    two minutes."""
    clock = BootClock()
    rng = random.Random(7)
    offset = 50.0  # the companion clock at the autopilot's boot
    worst = 0.0
    for k in range(6000):
        stamp = 0.02 * k  # autopilot s
        sent = offset + stamp / rate  # companion s
        got = clock.local(stamp, sent + 0.001 + 0.003 * rng.random())
        assert got <= sent + 0.004 + 1e-9  # never after it arrived
        if stamp > BootClock.MIN_BUCKETS + 1.0:
            worst = max(worst, abs(got - sent - 0.001))
    assert worst < 0.002, worst
    assert clock.skew == pytest.approx(1.0 / rate - 1.0, abs=2e-4)
