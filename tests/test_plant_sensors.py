"""The emulated autopilot senses and flies on its own estimate: a noisy, biased IMU under
its attitude filter (sitl_plant/imu.py), and that estimate is what its telemetry says."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_plant.autopilot import CoreConfig, Tuning
from sitl_plant.imu import FilterGains, ImuConfig
from sitl_plant.mavlink_endpoint import MavlinkEndpoint
from sitl_plant.values import AttitudeTarget
from sitl_plant.vehicle import Vehicle, arm_command, mode_command, vision_pose

LEVEL = (1.0, 0.0, 0.0, 0.0)


def _hovering(core: CoreConfig, altitude: float = 2.0, profile: str = "px4") -> Vehicle:
    """A tuned vehicle in OFFBOARD (PX4) at ``altitude`` m, perfect vision fused at 50 Hz."""
    v = Vehicle(profile, core_config=core)
    hover = _hover_param(v)
    t_end = v.t + 1.2
    while v.t < t_end:
        v.external_pose(vision_pose(v.truth()))
        v.set_attitude_target(AttitudeTarget(7, LEVEL, (0, 0, 0), hover))
        v.run(0.02)
    assert v.command(arm_command()).result == 0
    assert v.command(mode_command(6)).result == 0
    g = v.physics.cfg
    v.physics.set_state((0.0, 0.0, -altitude), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
    return v


def _hover_param(v: Vehicle) -> float:
    return v.params["MPC_THR_HOVER" if v.profile == "px4" else "MOT_THST_HOVER"]


def _fly(v: Vehicle, duration: float, on_sample=None, rate_hz: float = 50.0) -> None:
    hover = _hover_param(v)
    sp = AttitudeTarget(7, LEVEL, (0, 0, 0), hover)
    t_end, nxt = v.t + duration, v.t
    while v.t < t_end - 1e-9:
        if v.t >= nxt - 1e-9:
            nxt += 1.0 / rate_hz
            v.external_pose(vision_pose(v.truth()))
            v.set_attitude_target(sp)
            if on_sample is not None:
                on_sample(v)
        v.step(0.001)


def _angle(q1, q2) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q1, q2)))))


def test_telemetry_body_rates_differ_from_truth_by_the_configured_noise():
    bias = (0.004, -0.003, 0.002)
    imu = ImuConfig(gyro_bias=bias, gyro_bias_walk=0.0)
    v = _hovering(CoreConfig(imu=imu, tuning=Tuning.exact()))
    _fly(v, 10.0)  # the filter's bias estimate converges (time constant 2 s)
    diffs, gyro, angles = [], [], []

    def sample(v):
        est, imu_s, tr = v.telemetry().estimate, v.imu(), v.truth()
        diffs.append(np.subtract(est.rates, tr.rates))
        gyro.append(np.subtract(imu_s.gyro, tr.rates))
        angles.append(_angle(est.q, tr.q))

    _fly(v, 30.0, sample)
    diffs, gyro = np.array(diffs), np.array(gyro)
    sigma = imu.gyro_noise_density * math.sqrt(0.5 * v.core.cfg.control_rate_hz)
    print(f"rate error std {diffs.std(axis=0)} (sample sigma {sigma:.2e}), mean "
          f"{diffs.mean(axis=0)}; HIGHRES_IMU gyro - truth mean {gyro.mean(axis=0)}")
    # ATTITUDE's rates: the truth plus the sample noise and the bias left after the filter.
    assert np.all(np.abs(diffs.std(axis=0) / sigma - 1.0) < 0.15)
    assert np.all(np.abs(diffs.mean(axis=0)) < 1e-3)
    # HIGHRES_IMU is the raw sensor: the whole bias is in it.
    n = len(gyro)
    assert np.all(np.abs(gyro.mean(axis=0) - bias) < 4 * sigma / math.sqrt(n) + 2e-4)
    # ATTITUDE_QUATERNION is the filter's: not the truth, but close to it.
    assert 0.0 < np.median(angles) and max(angles) < math.radians(0.5)


def test_mavlink_attitude_and_highres_imu_carry_the_estimate_not_the_truth():
    v = _hovering(CoreConfig(tuning=Tuning.exact()))
    _fly(v, 2.0)
    sent = []
    ep = MavlinkEndpoint(v, sent.append)
    ep.poll()
    parser = mavlink.MAVLink(None, 255, 0)
    msgs = {}
    for buf in sent:
        for m in parser.parse_buffer(buf) or []:
            msgs[m.get_type()] = m
    est, imu_s, tr = v.core.estimate(), v.imu(), v.truth()
    att, aq, hi = msgs["ATTITUDE"], msgs["ATTITUDE_QUATERNION"], msgs["HIGHRES_IMU"]
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx(est.rates, abs=1e-6)
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(est.q, abs=1e-6)
    assert (hi.xgyro, hi.ygyro, hi.zgyro) == pytest.approx(imu_s.gyro, abs=1e-6)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) != pytest.approx(tr.rates, abs=1e-5)
    assert (aq.q1, aq.q2, aq.q3, aq.q4) != pytest.approx(tr.q, abs=1e-6)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_inner_loop_flies_on_the_estimate_with_a_gyro_bias(profile):
    """A 20 mrad/s gyro bias on every axis: the filter estimates it and the attitude error
    stays bounded, so the vehicle holds level. The same bias under a filter that never
    corrects (gains 0) shows that the loops fly on the estimate: the estimate stays level
    while the true attitude drifts at the bias."""
    bias = (0.02, -0.02, 0.015)
    imu = ImuConfig(gyro_bias=bias, gyro_bias_walk=0.0)
    core = CoreConfig(imu=imu, tuning=Tuning.exact())
    if profile == "px4":
        v = _hovering(core)
    else:  # GUIDED_NOGPS, SET_ATTITUDE_TARGET thrust taken as thrust (GUID_OPTIONS 8)
        v = Vehicle("ardupilot", core_config=core)
        v.set_param("GUID_OPTIONS", 8)
        v.run(0.2)
        v.external_pose(vision_pose(v.truth()))
        assert v.command(mode_command(20)).result == 0
        assert v.command(arm_command()).result == 0
        g = v.physics.cfg
        v.physics.set_state((0.0, 0.0, -2.0), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
    err, tilt = [], []
    _fly(v, 20.0, lambda v: (err.append(v.core.ahrs.error_angle(v.truth().q)),
                             tilt.append(_angle(v.truth().q, LEVEL))))
    late = slice(len(err) // 2, None)
    print(f"{profile}: attitude estimate error max {math.degrees(max(err)):.2f} deg, late "
          f"{math.degrees(max(err[late])):.3f} deg; bias estimate {v.core.ahrs.bias}")
    # Bounded through the transient: a bias step under the critically damped 0.5 rad/s
    # filter peaks at 2 b / (0.5 e) per axis, 0.85 deg here for roll and pitch together
    # (the heading's slower loop adds its own).
    assert max(err) < math.radians(2.0)
    assert max(err[late]) < math.radians(0.3)  # and small once the bias is estimated
    assert np.allclose(v.core.ahrs.bias, bias, atol=2e-3)
    assert max(tilt[late]) < math.radians(1.0)  # it holds level

    if profile != "px4":
        return
    blind = CoreConfig(imu=imu, tuning=Tuning.exact(), attitude_filter=FilterGains(0.0, 0.0, 0.0))
    v = _hovering(blind, altitude=50.0)
    _fly(v, 3.0)
    t, est = v.truth(), v.core.estimate()
    drift = _angle(t.q, LEVEL)
    print(f"uncorrected: true tilt {math.degrees(drift):.2f} deg, estimate's "
          f"{math.degrees(_angle(est.q, LEVEL)):.3f} deg")
    assert _angle(est.q, LEVEL) < math.radians(0.2)
    assert drift == pytest.approx(math.hypot(bias[0], bias[1]) * 3.0, rel=0.15)


def test_heading_follows_the_vision_with_a_yaw_bias_and_a_late_pose():
    """The yaw-rate bias is estimated from the vision heading; a heading fused with the
    delay the autopilot is told (EKF2_EV_DELAY) is compared at its measurement time, so a
    vehicle turning at a steady rate keeps no heading lag."""
    bias = (0.0, 0.0, 0.01)
    imu = ImuConfig(gyro_bias=bias, gyro_bias_walk=0.0)
    v = _hovering(CoreConfig(imu=imu, tuning=Tuning.exact()))
    v.set_param("EKF2_EV_DELAY", 40.0)
    hover = _hover_param(v)
    rate = 0.5  # rad/s about NED z
    errs, late = [], []
    t_end, nxt = v.t + 20.0, v.t
    while v.t < t_end:
        if v.t >= nxt - 1e-9:
            nxt += 0.02
            late.append(vision_pose(v.truth()))
            if len(late) > 2:  # delivered 40 ms after it was taken
                v.external_pose(late.pop(0))
            v.set_attitude_target(AttitudeTarget(128, LEVEL, (0.0, 0.0, rate), hover))
            errs.append(v.core.ahrs.error_angle(v.truth().q))
        v.step(0.001)
    tail = errs[len(errs) // 2:]
    print(f"heading: error max late {math.degrees(max(tail)):.3f} deg, z bias estimate "
          f"{v.core.ahrs.bias[2]:.4f} (true {bias[2]})")
    assert v.core.ahrs.bias[2] == pytest.approx(bias[2], abs=2e-3)
    assert max(tail) < math.radians(0.5)  # 40 ms at 0.5 rad/s would be 1.1 deg


def test_placing_the_vehicle_realigns_the_filter_but_physics_never_does():
    v = _hovering(CoreConfig())
    _fly(v, 1.0)
    q = (math.cos(0.3), math.sin(0.3), 0.0, 0.0)
    v.physics.set_state((0.0, 0.0, -2.0), q=q)
    v.run(0.01)
    assert _angle(v.core.estimate().q, v.truth().q) < math.radians(1.0)


def test_imu_config_is_validated_and_perfect_means_the_truth():
    with pytest.raises(ValueError):
        ImuConfig(gyro_noise_density=-1.0)
    v = _hovering(CoreConfig(imu=ImuConfig.perfect(), tuning=Tuning.exact()))
    _fly(v, 2.0)
    assert v.core.ahrs.error_angle(v.truth().q) < 1e-3
