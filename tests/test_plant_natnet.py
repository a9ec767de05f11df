"""NatNet mocap emitter: frames read by an independent parser (the `natnet` package) over a
real socket, the command channel, the axis convention, and the configured imperfections."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from conftest import plant_in_thread
from fields.rotation import euler_to_quat, quat_multiply, quat_to_rotvec
from sitl_plant.natnet import (MocapSampler, NatNetConfig, encode_frame, motive_to_ned,
                               ned_to_motive)
from sitl_plant.physics import TruthState
from sitl_plant.runner import PlantConfig

natnet = pytest.importorskip("natnet")
from natnet import NatNetClient  # noqa: E402
from natnet.data_frame import DataFrame  # noqa: E402
from natnet.packet_buffer import PacketBuffer  # noqa: E402
from natnet.version import Version  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def _truth(position=(1.0, 2.0, -3.0), q=(1.0, 0.0, 0.0, 0.0)) -> TruthState:
    return TruthState(0.0, position, (0, 0, 0), q, (0, 0, 0), (0, 0, 0), (0, 0, 0, 0), False)


@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
def test_independent_client_reads_frames_over_unicast(version):
    nn = NatNetConfig(command_port=0, version=version, position_noise=0.0, attitude_noise=0.0,
                      latency=0.004, jitter=0.0)
    cfg = PlantConfig(vehicles=2, mavlink="udp://127.0.0.1:9?local=0", natnet=nn)
    with plant_in_thread(cfg) as plant:
        v = plant.vehicles[1]
        yaw = math.radians(30)
        # Resting on the ground at a known pose (the ground contact keeps it there).
        v.physics.set_state((0.5, 1.0, 0.0), q=tuple(euler_to_quat(0.0, 0.0, yaw)))
        host, port = plant.natnet.command_address
        frames, descs = [], []
        client = NatNetClient(server_ip_address=host, local_ip_address="127.0.0.1",
                              command_port=port, use_multicast=False)
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.on_data_description_received_event.handlers.append(descs.append)
        client.connect(timeout=5.0)
        try:
            assert client.server_info.application_name == "Motive"
            assert client.protocol_version.truncate(2) == Version(*version)
            client.request_modeldef()
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                client.update_sync()
                time.sleep(0.01)
        finally:
            client.shutdown()
        assert descs and [(rb.id_num, rb.name) for rb in descs[0].rigid_bodies] == \
            [(1, "vehicle1"), (2, "vehicle2")]
        assert len(frames) > 60  # ~120 Hz over 1 s of polling
        numbers = [f.prefix.frame_number for f in frames]
        assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
        last = frames[-1]
        rb = {b.id_num: b for b in last.rigid_bodies}
        assert set(rb) == {1, 2} and all(b.tracking_valid for b in rb.values())
        assert rb[2].marker_error == pytest.approx(nn.mean_error, rel=0.5)
        truth = v.truth()
        assert truth.landed
        pos, q = motive_to_ned(rb[2].pos, rb[2].rot)
        assert np.allclose(pos, truth.position, atol=1e-6)
        assert np.allclose(q, euler_to_quat(0.0, 0.0, yaw), atol=1e-6)
        # Motive Y-up: 1 m east is Motive +z, north is +x, on the floor y = 0.
        assert rb[2].pos == pytest.approx((0.5, 0.0, 1.0), abs=1e-6)
        # Timestamps: exposure -> transmit is the configured latency.
        s = last.suffix
        latency = (s.stamp_transmit - s.stamp_camera_mid_exposure) / 10_000_000
        assert latency == pytest.approx(0.004, abs=2e-4)
        assert len(frames[0].rigid_bodies) == 2


def test_independent_client_reads_frames_over_multicast_on_loopback():
    from conftest import free_udp_port

    data_port = free_udp_port()
    nn = NatNetConfig(command_port=0, data_port=data_port, multicast=True)
    cfg = PlantConfig(mavlink="udp://127.0.0.1:9?local=0", natnet=nn)
    with plant_in_thread(cfg) as plant:
        host, port = plant.natnet.command_address
        frames = []
        client = NatNetClient(server_ip_address=host, local_ip_address="127.0.0.1",
                              command_port=port, data_port=data_port, use_multicast=True)
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.connect(timeout=5.0)
        try:
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                client.update_sync()
                time.sleep(0.01)
        finally:
            client.shutdown()
        assert len(frames) > 30 and frames[-1].rigid_bodies[0].id_num == 1


def test_axis_conversion_is_a_proper_rotation():
    q = euler_to_quat(0.1, -0.2, 0.3)
    p_m, q_m = ned_to_motive((1.0, 2.0, 3.0), q)
    assert p_m == (1.0, -3.0, 2.0)  # x = N, y = -D (up), z = E
    p, q2 = motive_to_ned(p_m, q_m)
    assert p == (1.0, 2.0, 3.0) and np.allclose(q2, q)
    # Yaw nose-right (about NED down) is a rotation about Motive's -y (down) axis.
    qy = euler_to_quat(0.0, 0.0, 0.5)
    _, (x, y, z, w) = ned_to_motive((0, 0, 0), qy)
    assert x == pytest.approx(0) and z == pytest.approx(0) and y < 0 and w > 0


def test_noise_dropouts_and_latency_statistics_match_the_config():
    cfg = NatNetConfig(position_noise=0.002, attitude_noise=0.01, latency=0.008, jitter=0.001,
                       dropout=0.05, burst_probability=0.005, burst_frames=12,
                       lost_tracking_probability=0.002, lost_tracking_duration=0.1, seed=7)
    s = MocapSampler(cfg)
    q = tuple(float(v) for v in euler_to_quat(0.2, 0.1, -0.4))
    truth = _truth(q=q)
    n = 20000
    frames = [s.sample(i / 120.0, [(1, truth)]) for i in range(n)]
    kept = [f for f in frames if f is not None]
    tracked = [f for f in kept if f.bodies[0].tracking_valid]
    lost = len(kept) - len(tracked)
    # Dropped fraction: singles (5 %) plus bursts (0.5 % x 12 frames, when not already lost).
    drop = 1 - len(kept) / n
    expected = 1 - (1 - 0.05) * (1 - 0.005) / (1 + 0.005 * 11)
    assert drop == pytest.approx(expected, abs=0.01)
    assert s.dropped == n - len(kept)
    # Lost tracking: about p * duration * rate frames per frame.
    assert lost / len(kept) == pytest.approx(0.002 * 0.1 * 120, rel=0.35)
    pos = np.array([motive_to_ned(f.bodies[0].position, f.bodies[0].q_xyzw)[0] for f in tracked])
    err = pos - np.array(truth.position)
    assert np.allclose(err.std(axis=0), 0.002, rtol=0.05)
    assert np.allclose(err.mean(axis=0), 0.0, atol=3 * 0.002 / math.sqrt(len(tracked)) * 1.5)
    qs = np.array([motive_to_ned(f.bodies[0].position, f.bodies[0].q_xyzw)[1] for f in tracked])
    conj = np.array(q) * np.array([1, -1, -1, -1])
    rot_err = quat_to_rotvec(quat_multiply(conj, qs))  # body-frame error rotation vectors
    assert np.allclose(rot_err.std(axis=0), 0.01, rtol=0.05)
    lat = np.array([f.t_transmit - f.t_exposure for f in kept])
    assert lat.mean() == pytest.approx(0.008, abs=1e-4)
    assert lat.std() == pytest.approx(0.001, rel=0.1)
    assert all(b.t_transmit >= a.t_transmit for a, b in zip(kept, kept[1:]))  # never reordered
    numbers = [f.frame_number for f in kept]
    assert numbers[-1] <= n and len(set(numbers)) == len(numbers)


def test_frame_layout_parses_with_the_independent_parser_in_every_version():
    s = MocapSampler(NatNetConfig(seed=3, position_noise=0.0, attitude_noise=0.0))
    frame = s.sample(1.25, [(5, _truth()), (6, _truth((0.0, 0.0, -1.0)))])
    for version in ((3, 0), (3, 1), (4, 0), (4, 1)):
        data = encode_frame(frame, version)
        buf = PacketBuffer(data)
        assert buf.read_uint16() == 7 and buf.read_uint16() == len(data) - 4
        df = DataFrame.read_from_buffer(buf, Version(*version))
        assert df.prefix.frame_number == frame.frame_number
        assert [b.id_num for b in df.rigid_bodies] == [5, 6]
        assert df.suffix.timestamp == 1.25
        # Everything but the trailing end-of-data tag has been consumed.
        assert buf.pointer == len(data) - 4 - (8 if version >= (4, 1) else 0)
