"""Companion NatNet receiver: against the emulated plant's NatNet server over real sockets
(unicast and multicast, NatNet 3.1 and 4.1), its parser against an independent one (the
`natnet` package), hostile packets, and the axis conversion."""
from __future__ import annotations

import asyncio
import math
import os
import random
import socket
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import MocapConfig
from companion.adapters.natnet import (NAT_FRAMEOFDATA, NAT_SERVERINFO, MocapFrame, NatNetError,
                             NatNetReceiver, axes_matrix, connect_packet, frame_fields, parse_frame,
                             parse_modeldef, parse_server_info, to_ned)
from conftest import free_udp_port, plant_in_thread
from fields.rotation import euler_to_quat, matrix_to_quat, quat_normalize, quat_to_matrix
from sitl_plant.natnet import (MocapFrame as PlantFrame, NatNetConfig, RigidBodySample,
                               encode_frame, encode_modeldef, encode_server_info, ned_to_motive)
from sitl_plant.runner import PlantConfig

# The independent parser.
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.version import Version

pytestmark = pytest.mark.timeout(60)

VERSIONS = [(3, 1), (4, 1)]
YAW = math.radians(30.0)


def _plant(version, vehicles=2, **natnet):
    nn = NatNetConfig(command_port=0, version=version, position_noise=0.0, attitude_noise=0.0,
                      jitter=0.0, **natnet)
    return PlantConfig(vehicles=vehicles, mavlink="udp://127.0.0.1:9?local=0", natnet=nn)


def _receive(cfgs: list[MocapConfig], seconds: float, during=None):
    """Run one receiver per config for `seconds` on a fresh loop; returns (receivers, poses)."""
    async def main():
        poses = [[] for _ in cfgs]
        rx = [NatNetReceiver(c, p.append) for c, p in zip(cfgs, poses)]
        for r in rx:
            await r.start()
        try:
            for r in rx:
                assert await r.wait_connected(5.0), "no NAT_SERVERINFO"
            if during is not None:
                await during(rx)
            await asyncio.sleep(seconds)
        finally:
            for r in rx:
                await r.close()
        return rx, poses
    return asyncio.run(main())


def _assert_matches_truth(poses, truth):
    last = poses[-1]
    assert np.allclose(last.position, truth.position, atol=1e-6)
    assert np.allclose(last.q, truth.q, atol=1e-6)


@pytest.mark.parametrize("version", VERSIONS)
def test_unicast_poses_match_plant_truth_and_the_right_body_is_picked(version):
    with plant_in_thread(_plant(version)) as plant:
        v1, v2 = plant.vehicles
        v2.physics.set_state((0.5, 1.0, 0.0), q=tuple(euler_to_quat(0.0, 0.0, YAW)))
        host, port = plant.natnet.command_address
        base = MocapConfig(server=host, command_port=port, latency=0.004)
        t0 = time.monotonic()
        rx, (p1, p2) = _receive([base, MocapConfig(server=host, command_port=port,
                                                   rigid_body=2, latency=0.004)], 1.0)
        elapsed = time.monotonic() - t0
        t1, t2 = v1.truth(), v2.truth()
    for r in rx:
        assert r.version == version and r.server_info.application == "Motive"
        assert r.bodies == {1: "vehicle1", 2: "vehicle2"}  # NAT_MODELDEF answered
        assert r.counters.malformed == 0 and r.counters.missing_body == 0
    assert t1.landed and t2.landed
    _assert_matches_truth(p1, t1)
    _assert_matches_truth(p2, t2)
    assert p2[-1].position == pytest.approx((0.5, 1.0, 0.0), abs=1e-6)
    for poses in (p1, p2):
        seqs = [p.seq for p in poses]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, in order
        assert all(p.tracking_valid and p.mean_error > 0 for p in poses)
        # Timed by Motive's stamps on the least delayed arrival (FrameClock): never later
        # than arrival - latency, and spaced as the frames were exposed (120 Hz).
        # How late the host delivered a frame is the scheduler's, not the receiver's: what
        # holds whatever the machine's load is the clock's own rule. Each time is the
        # frame's stamp on the least (arrival - stamp) so far: the frame that set it is
        # timed at its arrival less the latency, and between two frames that set none the
        # offset is unchanged, so their times are their stamps' spacing (120 Hz, to the
        # plant's physics step), however their arrivals bunched.
        assert all(p.t <= p.t_arrival - 0.004 + 1e-9 for p in poses)
        lag = [p.t_arrival - 0.004 - p.t for p in poses]
        assert min(lag) == pytest.approx(0.0, abs=1e-9)
        steady = [b.t - a.t for a, b, d in zip(poses, poses[1:], lag[1:]) if d > 1e-9]
        assert len(steady) >= len(poses) // 2
        assert steady == pytest.approx([1 / 120] * len(steady), abs=2e-3)
        span = poses[-1].t_arrival - poses[0].t_arrival
        rate = (len(poses) - 1) / span
        print(f"NatNet {version}: {len(poses)} poses in {elapsed:.2f} s, {rate:.1f} Hz")
        assert 80.0 < rate < 160.0  # the plant streams at 120 Hz


@pytest.mark.parametrize("version", VERSIONS)
def test_multicast_on_loopback(version):
    data_port = free_udp_port()
    group = "239.255.42.99"
    with plant_in_thread(_plant(version, vehicles=1, multicast=True, multicast_group=group,
                                data_port=data_port)) as plant:
        (v,) = plant.vehicles
        v.physics.set_state((-0.25, 0.75, 0.0), q=tuple(euler_to_quat(0.0, 0.0, -YAW)))
        host, port = plant.natnet.command_address
        cfg = MocapConfig(server=host, command_port=port, multicast=group, data_port=data_port)
        rx, (poses,) = _receive([cfg], 0.7)
        truth = v.truth()
    assert rx[0].version == version
    assert rx[0].counters.frames > 40 and rx[0].counters.malformed == 0
    _assert_matches_truth(poses, truth)


def test_hostile_datagrams_are_counted_and_the_stream_goes_on():
    frame = encode_frame(PlantFrame(7, 0.0, 0.0, (RigidBodySample(1, (0, 0, 0), (0, 0, 0, 1),
                                                                  0.0, True),)), (4, 1))
    rng = random.Random(5)
    junk = [os.urandom(rng.randrange(0, 300)) for _ in range(20)]
    junk += [frame[:n] for n in (0, 1, 3, 4, 20, len(frame) - 1)]
    junk += [struct.pack("<hH", NAT_FRAMEOFDATA, 2) + b"\xff\xff",
             struct.pack("<hH", NAT_SERVERINFO, 3) + b"abc"]
    fed_back = {"n": 0}

    def consumer_bug(pose):  # the consumer raising must not stop the receiver
        fed_back["n"] += 1
        if fed_back["n"] == 3:
            raise RuntimeError("consumer bug")

    async def attack(rx):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for data in junk:
                s.sendto(data, rx[0].local_address)
        await asyncio.sleep(0)

    with plant_in_thread(_plant((4, 1), vehicles=1)) as plant:
        host, port = plant.natnet.command_address
        cfg = MocapConfig(server=host, command_port=port)
        received = []

        async def main():
            r = NatNetReceiver(cfg, lambda p: (received.append(p), consumer_bug(p)))
            await r.start()
            assert await r.wait_connected(5.0)
            await asyncio.sleep(0.2)
            n_before = len(received)
            await attack([r])
            await asyncio.sleep(0.4)
            await r.close()
            return r, n_before
        rx, n_before = asyncio.run(main())
    c = rx.counters
    # Random bytes that happen to start like another message id are "other", never fatal.
    # The four that say NAT_FRAMEOFDATA (cut frames) come from an address other than the
    # stream's: ignored as foreign before they are parsed; the rest are malformed.
    assert c.malformed + c.other + c.foreign_source == len(junk)
    assert c.foreign_source == 4 and c.malformed >= 4
    assert c.callback_errors == 1
    assert len(received) > n_before + 20  # poses keep coming after the garbage


def test_a_second_sender_is_ignored_while_the_stream_flows_and_taken_after_its_silence():
    """Well-formed frames of our rigid body from a second address (a spoofer at five
    times the frame rate, frame numbers far ahead, an absurd clock, a fixed point) are
    counted and ignored while the plant streams; during the plant's 1.2 s outage the
    second sender's frames are taken once the stream has been silent SOURCE_SILENCE s,
    and the plant's again only once the second sender has been as long silent."""
    from companion.adapters.natnet import SOURCE_SILENCE

    spoof_at = (2.0, -1.0, -1.5)  # NED, m: far from the landed plant vehicle at the origin
    mp, mq = ned_to_motive(spoof_at, (1.0, 0.0, 0.0, 0.0))
    poses: list = []

    def source(p):
        return "spoof" if np.allclose(p.position, spoof_at, atol=1e-3) else "plant"

    with plant_in_thread(_plant((4, 1), vehicles=1, outages=((1.5, 1.2),))) as plant:
        host, port = plant.natnet.command_address

        async def main():
            r = NatNetReceiver(MocapConfig(server=host, command_port=port), poses.append)
            await r.start()
            assert await r.wait_connected(5.0)
            while len(poses) < 20:  # the plant's stream first
                await asyncio.sleep(0.01)
            sent, k = 0, 0
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                deadline = time.monotonic() + 8.0
                # Until 20 of its poses were taken (the outage), then silent.
                while sum(source(p) == "spoof" for p in poses[-40:]) < 20:
                    assert time.monotonic() < deadline, "the second sender was never taken"
                    k += 1
                    frame = PlantFrame(10 ** 7 + k, 1e9, 1e9, (RigidBodySample(1, mp, mq, 0.0, True),))
                    s.sendto(encode_frame(frame, (4, 1)), r.local_address)
                    sent += 1
                    await asyncio.sleep(1 / 600)
            while source(poses[-1]) != "plant":  # the plant's stream back, taken again
                assert time.monotonic() < deadline + 5.0, "the plant's stream was never taken back"
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.2)
            await r.close()
            return r, sent
        rx, sent = asyncio.run(main())
    runs = []  # (source, first arrival, last arrival) of each run of poses
    for p in poses:
        if runs and runs[-1][0] == source(p):
            runs[-1][2] = p.t_arrival
        else:
            runs.append([source(p), p.t_arrival, p.t_arrival])
    print("runs", [(s, round(b - a, 3)) for s, a, b in runs], "ignored", rx.counters.foreign_source,
          "of", sent, "sent")
    assert [r[0] for r in runs] == ["plant", "spoof", "plant"], runs
    for before, after in zip(runs, runs[1:]):  # each source taken only after the other's silence
        assert after[1] - before[2] >= SOURCE_SILENCE, runs
    # Ignored: everything it sent before the take-over (at 600 Hz through 1.5 s of plant
    # time, at least a few hundred), and the plant's frames until it fell silent.
    assert rx.counters.foreign_source > 200 and rx.counters.malformed == 0


def test_the_stream_keeps_its_source_while_it_sends_frames_without_our_body():
    """Frames from the stream's address without our rigid body (Motive lost it, or
    streams others) still say the stream is there: a second sender's frames that carry
    the body are not taken until the stream has sent nothing for SOURCE_SILENCE s."""
    from companion.adapters.natnet import SOURCE_SILENCE

    now = [0.0]
    poses: list = []
    rx = NatNetReceiver(MocapConfig(), poses.append, clock=lambda: now[0])
    rx._on_packet(encode_server_info((4, 1), 1511, False, "0.0.0.0"))
    ours, other = ("10.0.0.1", 1511), ("10.0.0.9", 40000)

    def frame(n: int, rb_id: int) -> bytes:
        return encode_frame(PlantFrame(n, n / 120, n / 120, (RigidBodySample(rb_id, (0, 0, 0), (0, 0, 0, 1),
                                                                            0.0, True),)), (4, 1))

    for n in range(1, 241):  # 2 s at 120 Hz: 0.5 s with our body, then without it
        now[0] = n / 120
        rx._on_packet(frame(n, 1 if n <= 60 else 7), ours)
        rx._on_packet(frame(10 ** 6 + n, 1), other)
    assert len(poses) == 60 and rx.counters.foreign_source == 240
    assert rx.counters.missing_body == 180
    now[0] += SOURCE_SILENCE - 0.01  # still within the silence
    rx._on_packet(frame(10 ** 6 + 241, 1), other)
    assert len(poses) == 60
    now[0] += 0.02  # the stream silent for longer: the other sender is taken
    rx._on_packet(frame(10 ** 6 + 242, 1), other)
    assert len(poses) == 61 and poses[-1].seq == 10 ** 6 + 242


def test_receiver_without_server_waits_and_closes_cleanly():
    async def main():
        r = NatNetReceiver(MocapConfig(command_port=free_udp_port()), lambda p: None)
        await r.start()
        ok = await r.wait_connected(0.3)
        await r.close()
        return ok, r
    ok, r = asyncio.run(main())
    assert not ok and r.counters.poses == 0 and r.version is None


# ---- the same bytes through the independent parser --------------------------------------
def _capture_raw(plant_cfg, n_frames: int) -> tuple[bytes, list[bytes]]:
    """NAT_SERVERINFO and n frames as the plant sends them, read by a bare socket."""
    with plant_in_thread(plant_cfg) as plant:
        plant.vehicles[1].physics.set_state((1.5, 1.0, 0.0), q=tuple(euler_to_quat(0, 0, 2.0)))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.settimeout(5.0)
            s.sendto(connect_packet(), plant.natnet.command_address)
            info, frames = None, []
            while len(frames) < n_frames:
                data = s.recv(65536)
                if data[:2] == struct.pack("<h", NAT_SERVERINFO):
                    info = data
                elif data[:2] == struct.pack("<h", NAT_FRAMEOFDATA):
                    frames.append(data)
    return info, frames


def _independent(data: bytes, version):
    buf = PacketBuffer(data)
    assert buf.read_uint16() == NAT_FRAMEOFDATA and buf.read_uint16() == len(data) - 4
    return DataFrame.read_from_buffer(buf, Version(*version))


def _assert_same(ours: MocapFrame, theirs, version):
    assert ours.frame_number == theirs.prefix.frame_number
    assert [b.id for b in ours.rigid_bodies] == [b.id_num for b in theirs.rigid_bodies]
    for a, b in zip(ours.rigid_bodies, theirs.rigid_bodies):
        assert a.position == tuple(b.pos) and a.q_xyzw == tuple(b.rot)
        assert a.mean_error == b.marker_error and a.tracking_valid == b.tracking_valid
    s = theirs.suffix
    assert ours.timestamp == s.timestamp
    assert (ours.stamp_camera_mid_exposure, ours.stamp_data_received, ours.stamp_transmit) == \
        (s.stamp_camera_mid_exposure, s.stamp_data_received, s.stamp_transmit)
    if version < (4, 1):  # natnet 0.3 does not know the 4.1 precision timestamp
        assert (ours.is_recording, ours.tracked_models_changed) == \
            (s.is_recording, s.tracked_models_changed)


@pytest.mark.parametrize("version", VERSIONS)
def test_plant_datagrams_parse_the_same_with_the_natnet_package(version):
    info, frames = _capture_raw(_plant(version), 10)
    si = parse_server_info(info)
    assert si.version == version and si.application == "Motive" and si.clock_hz == 10_000_000
    for data in frames:
        ours = parse_frame(data, version)
        _assert_same(ours, _independent(data, version), version)
        assert len(ours.rigid_bodies) == 2
    p, q = to_ned(ours.body(2).position, ours.body(2).q_xyzw)
    assert np.allclose(p, (1.5, 1.0, 0.0), atol=1e-6)
    assert np.allclose(q, euler_to_quat(0, 0, 2.0), atol=1e-6)


finite = st.floats(-1e6, 1e6, allow_nan=False, width=32)
body = st.builds(lambda i, p, q, e, ok: RigidBodySample(i, p, q, e, ok),
                 st.integers(0, 2**31 - 1), st.tuples(finite, finite, finite),
                 st.tuples(finite, finite, finite, finite), st.floats(0, 1, width=32),
                 st.booleans())
frames = st.builds(lambda n, t, bodies: PlantFrame(n, t, t + 0.005, tuple(bodies)),
                   st.integers(0, 2**31 - 1), st.floats(0, 1e5), st.lists(body, max_size=6))
versions = st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)])


@pytest.mark.lockstep
@settings(max_examples=300, deadline=None)
@given(frames, versions)
def test_parser_agrees_with_the_independent_parser(frame, version):
    data = encode_frame(frame, version)
    ours = parse_frame(data, version)
    _assert_same(ours, _independent(data, version), version)


@pytest.mark.lockstep
@settings(max_examples=300, deadline=None)
@given(frames, versions, st.integers(0, 7))
def test_the_one_body_read_is_the_full_parse_s_first_of_that_id(frame, version, pick):
    """frame_fields(..., only=id), as the receiver reads a fleet's frames: the frame of the
    full parse, with its first body of that id alone (none where it has none)."""
    data = encode_frame(frame, version)
    full = parse_frame(data, version)
    ids = [b.id for b in full.rigid_bodies]
    want = ids[pick] if pick < len(ids) else (max(ids, default=0) + 1)
    one = frame_fields(data, version, want)
    body = full.body(want)
    assert one[1] == ((body,) if body is not None else ())
    assert MocapFrame(*one[:1], full.rigid_bodies, *one[2:]) == full


def _fix_header(payload: bytes) -> bytes:
    return struct.pack("<hH", NAT_FRAMEOFDATA, len(payload)) + payload


@pytest.mark.lockstep
@settings(max_examples=300, deadline=None)
@given(frames, versions, st.data())
def test_truncated_frames_raise_natnet_error(frame, version, data):
    packet = encode_frame(frame, version)
    payload = packet[4:]
    cut = data.draw(st.integers(0, len(payload) - 1))
    # With the header left alone, any cut is a size mismatch.
    with pytest.raises(NatNetError):
        parse_frame(packet[:4 + cut], version)
    # With the header fixed up, the inner layout must catch it; only dropping exactly the
    # optional end-of-data tag leaves a valid frame.
    if cut == len(payload) - 4:
        assert parse_frame(_fix_header(payload[:cut]), version) == parse_frame(packet, version)
    else:
        with pytest.raises(NatNetError):
            parse_frame(_fix_header(payload[:cut]), version)


@pytest.mark.lockstep
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=400), versions)
def test_random_bytes_parse_or_raise_natnet_error(blob, version):
    for data in (blob, _fix_header(blob)):
        try:
            assert isinstance(parse_frame(data, version), MocapFrame)
        except NatNetError:
            pass
        for fn in (parse_server_info, lambda d: parse_modeldef(d, version)):
            try:
                fn(data)
            except NatNetError:
                pass


@pytest.mark.lockstep
@settings(max_examples=200, deadline=None)
@given(frames, versions, st.data())
def test_corrupted_frames_parse_or_raise_natnet_error(frame, version, data):
    packet = bytearray(encode_frame(frame, version))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(4, len(packet) - 1))
        packet[i] = data.draw(st.integers(0, 255))
    try:
        parse_frame(bytes(packet), version)
    except NatNetError:
        pass


def test_server_info_and_model_definitions():
    si = parse_server_info(encode_server_info((4, 1), 1511, True, "239.255.42.99"))
    assert (si.application, si.version, si.data_port, si.multicast, si.multicast_group) == \
        ("Motive", (4, 1), 1511, True, "239.255.42.99")
    for version in ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2)):
        descs = parse_modeldef(encode_modeldef([(1, "a"), (7, "quad")], version), version)
        assert [(d.id, d.name) for d in descs] == [(1, "a"), (7, "quad")]
    with pytest.raises(NatNetError, match="3.0 and later"):
        parse_frame(encode_frame(PlantFrame(1, 0, 0, ()), (3, 0)), (2, 9))


# ---- axes -------------------------------------------------------------------------------
@pytest.mark.parametrize("axes", ["y_up", "z_up", "ned"])
def test_axes_are_proper_rotations_and_match_the_matrix_route(axes):
    c = np.array(axes_matrix(axes))
    assert np.allclose(c @ c.T, np.eye(3)) and np.linalg.det(c) == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q_wxyz = quat_normalize(rng.normal(size=4))
        p = rng.normal(size=3)
        p_ned, q_ned = to_ned(p, (*q_wxyz[1:], q_wxyz[0]), axes)
        assert np.allclose(p_ned, c @ p)
        # Rotation matrix route: R_ned = C R C^T.
        expected = matrix_to_quat(c @ quat_to_matrix(q_wxyz) @ c.T)
        assert np.allclose(quat_normalize(q_ned), expected, atol=1e-12)
        assert np.linalg.det(quat_to_matrix(np.array(q_ned))) == pytest.approx(1.0)


def test_axes_hand_computed_cases():
    s = math.sqrt(0.5)
    # Motive Y-up: north = +x, east = +z, up = +y.
    assert to_ned((1.0, 2.0, 3.0), (0, 0, 0, 1))[0] == (1.0, 3.0, -2.0)
    # Nose turned right (towards east) is a turn about Motive -y: yaw +90 deg in NED.
    _, q = to_ned((0, 0, 0), (0.0, -s, 0.0, s))
    assert np.allclose(q, euler_to_quat(0, 0, math.pi / 2))
    # Right side down (roll +) turns about the nose, Motive +x.
    _, q = to_ned((0, 0, 0), (math.sin(0.1), 0.0, 0.0, math.cos(0.1)))
    assert np.allclose(q, euler_to_quat(0.2, 0, 0))
    # Nose up (pitch +) turns about the right wing, Motive +z, nose towards +y.
    _, q = to_ned((0, 0, 0), (0.0, 0.0, math.sin(0.1), math.cos(0.1)))
    assert np.allclose(q, euler_to_quat(0, 0.2, 0))
    # Z-up: x north, y west, z up.
    assert to_ned((1.0, 2.0, 3.0), (0, 0, 0, 1), "z_up")[0] == (1.0, -2.0, -3.0)
    _, q = to_ned((0, 0, 0), (0.0, 0.0, -s, s), "z_up")  # nose right: about -z
    assert np.allclose(q, euler_to_quat(0, 0, math.pi / 2))
    assert to_ned((1.0, 2.0, 3.0), (0.1, 0.2, 0.3, 0.9), "ned") == ((1.0, 2.0, 3.0),
                                                                   (0.9, 0.1, 0.2, 0.3))
    with pytest.raises(ValueError):
        axes_matrix("x_up")


def test_frame_clock_takes_out_delivery_delays_and_follows_clock_steps():
    """Frames delayed by a busy host (0-40 ms, in bursts), or queued while this process
    stalled (0.8 s, 1.5 s) are timed as if undelayed; a Motive restart (timestamps back to
    0) or a host clock step re-anchors at once."""
    from companion.adapters.natnet import FrameClock

    rng = np.random.default_rng(3)
    fc = FrameClock()
    base = 100.0  # local clock - Motive clock, s
    err = []
    for k in range(1200):  # 10 s at 120 Hz
        stamp = k / 120.0
        delay = 0.004 + (rng.uniform(0.0, 0.04) if (k // 30) % 3 == 0 else 0.0)
        err.append(fc.arrival(stamp, stamp + base + delay) - (stamp + base + 0.004))
    err = np.array(err[120:])  # after the first second (the window filling)
    print(f"frame clock: error max {np.abs(err).max() * 1e3:.2f} ms against arrival delays up to 40 ms")
    assert np.abs(err).max() < 1e-9
    # A frame 40 ms late is timed as undelayed (by its arrival it would be 36 ms off).
    assert fc.arrival(10.0, 10.0 + base + 0.04) == pytest.approx(10.0 + base + 0.004, abs=1e-9)
    # This process stalled (0.8 s, and 1.5 s: past the autopilot's offboard timeout)
    # and reads the frames queued meanwhile at once: each timed by its stamp, as if
    # undelayed.
    k0 = 1201
    for stall in (0.8, 1.5):
        n = round(stall * 120)
        resumed = (k0 + n) / 120.0 + base + 0.004
        err = [fc.arrival(k / 120.0, resumed + 1e-5 * (k - k0)) - (k / 120.0 + base + 0.004)
               for k in range(k0, k0 + n)]
        assert np.abs(err).max() < 1e-9, (stall, np.abs(err).max())
        k0 += n  # then the stream again, on time
        assert fc.arrival(k0 / 120.0, k0 / 120.0 + base + 0.004) == pytest.approx(
            k0 / 120.0 + base + 0.004, abs=1e-9)
        k0 += 1
    # Motive restarted: timestamps from 0 again, the arrival goes on.
    t = fc.arrival(0.0, 10.0 + base + 0.004)
    assert t == pytest.approx(10.0 + base + 0.004, abs=1e-9)
    # Its host's clock stepped forward a day, and back again.
    assert fc.arrival(86400.0 + 0.01, 10.01 + base + 0.004) == pytest.approx(10.01 + base + 0.004)
    assert fc.arrival(0.02, 10.02 + base + 0.004) == pytest.approx(10.02 + base + 0.004)
    assert fc.arrival(math.nan, 123.0) == 123.0


def test_frames_queued_while_the_process_stalled_are_read_at_once_and_timed_by_their_stamps():
    """The loop blocked for 1 s (the process not scheduled) while the plant streams:
    the frames queued meanwhile, more than one drain's DRAIN, are all handed on in the
    first loop pass after it, each timed by its own timestamp on the stream's offset
    (0.9 s of motion over 0.9 s, not all at the arrival), the newest within a frame of
    its arrival; the stream goes on as before after them."""
    from companion.adapters.natnet import _Protocol

    poses: list = []  # (pose, loop pass)
    passes = 0
    with plant_in_thread(_plant((4, 1), vehicles=1)) as plant:
        host, port = plant.natnet.command_address

        async def main():
            async def count_passes():
                nonlocal passes
                while True:
                    passes += 1
                    await asyncio.sleep(0)

            r = NatNetReceiver(MocapConfig(server=host, command_port=port),
                               lambda p: poses.append((p, passes)))
            await r.start()
            assert await r.wait_connected(5.0)
            counter = asyncio.create_task(count_passes())
            while len(poses) < 60:  # half a second of the stream first
                await asyncio.sleep(0.01)
            n_before = len(poses)
            time.sleep(1.0)  # the loop blocked: nothing read, the plant's thread streams on
            # Frames the plant surely sent meanwhile (less the one its thread may be
            # sending now: counted first), so queued in the socket: loopback UDP queues a
            # datagram in the receiver's socket within sendto. No drops: frame n is seq n.
            queued = plant.natnet.frames_sent - 1
            await asyncio.sleep(0.3)
            counter.cancel()
            await r.close()
            return n_before, queued
        n_before, queued = asyncio.run(main())
    after = poses[n_before:]
    backlog = [p for p, k in after if p.seq <= queued]
    in_first_pass = [p for p, k in after if k == after[0][1]]
    live = [p for p, k in after if k != after[0][1]]
    span = backlog[-1].t - backlog[0].t
    print(f"stalled 1.0 s: {len(backlog)} frames queued, {len(in_first_pass)} handed on in the "
          f"first pass; their times span {span:.3f} s; newest {backlog[-1].t_arrival - backlog[-1].t:.4f} s "
          f"before its arrival; {len(live)} live poses after")
    assert len(backlog) > _Protocol.DRAIN + 1  # more than one drain's worth was queued
    assert in_first_pass[:len(backlog)] == backlog  # every one in the first pass
    # Timed by their stamps: one frame period apart (the plant's 120 Hz, within a
    # millisecond: its frames' stamps are its clock), not the arrival's microseconds;
    # and the stream after them goes on, none lost, its first frame a period on.
    stream = in_first_pass + live
    assert [p.seq for p in stream] == list(range(stream[0].seq, stream[0].seq + len(stream)))
    dt = np.diff([p.t for p in in_first_pass + live[:1]])
    assert np.all(np.abs(dt - 1 / 120) < 1e-3), dt
    assert all(p.t <= p.t_arrival + 1e-9 for p in stream)
    assert len(live) > 10  # 0.3 s of the 120 Hz stream went on after
