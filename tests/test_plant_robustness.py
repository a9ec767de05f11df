"""Bad input never crashes the plant: random bytes, wild or non-finite field values."""
from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_plant.mavlink_endpoint import MavlinkEndpoint
from sitl_plant.natnet import NatNetConfig, NatNetServer
from sitl_plant.vehicle import Vehicle

floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _finite_state(v: Vehicle) -> bool:
    p = v.physics
    return all(math.isfinite(x) for x in (p.px, p.py, p.pz, p.vx, p.vy, p.vz, p.qw, p.qx,
                                          p.qy, p.qz, p.wx, p.wy, p.wz))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), max_size=6), st.booleans())
def test_random_bytes_are_counted_not_fatal(chunks, as_stream):
    v = Vehicle("px4")
    sent = []
    ep = MavlinkEndpoint(v, sent.append)
    for c in chunks:
        ep.receive(b"\xfd" + c if c[:1] == b"x" else c, "peer", datagram=not as_stream)
    ep.poll()
    v.run(0.01)
    assert _finite_state(v) and sent  # still answering


@settings(max_examples=150, deadline=None)
@given(profile=st.sampled_from(["px4", "ardupilot"]), mask=st.integers(0, 255),
       q=st.lists(floats, min_size=4, max_size=4), rates=st.lists(floats, min_size=3, max_size=3),
       thrust=floats, pos=st.lists(floats, min_size=3, max_size=3),
       angles=st.lists(floats, min_size=3, max_size=3),
       cmd=st.sampled_from([400, 176, 511, 512, 520, 22, 21, 31000]),
       params=st.lists(floats, min_size=7, max_size=7))
def test_wild_field_values_are_ignored_or_clamped(profile, mask, q, rates, thrust, pos, angles,
                                                   cmd, params):
    v = Vehicle(profile)
    ep = MavlinkEndpoint(v, lambda b: None)
    mav = mavlink.MAVLink(None, 1, 195)
    msgs = [mav.vision_position_estimate_encode(0, *pos, *angles),
            mav.att_pos_mocap_encode(0, q, *pos),
            mav.odometry_encode(0, 1, 12, *pos, q, *rates, *angles, [math.nan] * 21,
                                [math.nan] * 21, 0, 2, 0),
            mav.command_long_encode(1, 1, cmd, 0, *params),
            mav.set_mode_encode(1, 1, 4),
            mav.set_attitude_target_encode(0, 1, 1, mask, q, *rates, thrust),
            mav.param_set_encode(1, 1, b"COM_OF_LOSS_T" if profile == "px4" else b"GUID_TIMEOUT",
                                 thrust, 9)]
    for m in msgs:
        ep.receive(m.pack(mav), "peer")
    v.run(0.2)
    assert _finite_state(v)
    assert all(math.isfinite(x) for x in v.telemetry().attitude_target.q)


def test_malformed_natnet_commands_are_counted():
    server = NatNetServer(NatNetConfig(), [(1, "vehicle1")])
    for junk in (b"", b"\x00", b"\x00\x00\xff\xff", b"\x02\x00\x05\x00ab", b"\x63\x00\x00\x00"):
        server._on_command(junk, ("127.0.0.1", 5))
    assert server.malformed == 4  # the last is well-formed but unknown: answered, not counted


def test_extreme_finite_values_keep_the_state_finite():
    for profile in ("px4", "ardupilot"):
        for mask, q, rates, thrust in [(7, (3e38, 3e38, 0.0, 0.0), (0, 0, 0), 0.5),
                                       (128, (1, 0, 0, 0), (3e38, -3e38, 3e38), 1e30),
                                       (0, (1, 0, 0, 0), (1e30, 1e30, 1e30), -1e30),
                                       (7, (1e-30, 0.0, 0.0, 0.0), (0, 0, 0), 0.5)]:
            v = Vehicle(profile)
            v.external_pose(__import__("sitl_plant").vision_pose(v.truth()))
            from sitl_plant.values import AttitudeTarget
            from sitl_plant.vehicle import arm_command, mode_command
            sp = AttitudeTarget(mask, q, rates, thrust)
            for _ in range(70):
                v.set_attitude_target(sp)
                v.run(0.02)
            v.command(arm_command())
            v.command(mode_command(6 if profile == "px4" else 20))
            for _ in range(25):
                v.set_attitude_target(sp)
                v.run(0.02)
            assert _finite_state(v), (profile, mask, q, rates, thrust)


def test_nan_in_arm_or_mode_parameters_is_denied_not_obeyed():
    from sitl_plant.values import Command, MavResult
    from sitl_plant.vehicle import vision_pose

    for profile in ("px4", "ardupilot"):
        v = Vehicle(profile)
        for cmd in (400, 176):
            ack = v.command(Command(cmd, (math.nan, 0, 0, 0, 0, 0, 0)))
            assert ack.result == MavResult.DENIED and "NaN" in ack.text
        # Unused parameters may be NaN (as MAVSDK sends them).
        nan = math.nan
        mode = 4 if profile == "px4" else 20  # PX4: AUTO (sub mode NaN -> LOITER)
        v.external_pose(vision_pose(v.truth()))
        ack = v.command(Command(176, (1.0, float(mode), nan, nan, nan, nan, nan)))
        assert ack.result == MavResult.ACCEPTED
        assert not v.telemetry().status.armed


def test_bad_command_line_values_are_reported():
    import argparse

    import pytest

    from sitl_plant import cli
    from sitl_plant.transport import LinkSpec

    with pytest.raises(ValueError, match="expected udp"):
        LinkSpec.parse("serial:///dev/ttyACM0")
    assert LinkSpec.parse("udp://127.0.0.1:14540").local_port == 14580
    assert LinkSpec.parse("udp://127.0.0.1:14540?local=0").offset(3).local_port == 0
    assert LinkSpec.parse("tcp://127.0.0.1:5760").offset(1).port == 5761
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--signing-key", "abcd"])
    args = parser.parse_args(["--vehicles", "0"])
    assert cli.run(args) == 2  # refused with a log line, not a traceback
