"""Autopilot emulation through the lockstep API: arming, modes, setpoint semantics,
external-vision fusion and failsafes, for the PX4 and ArduPilot profiles."""
from __future__ import annotations

import math

import pytest

from fields.rotation import euler_to_quat, quat_to_euler
from sitl_plant.autopilot import CoreConfig, Tuning
from sitl_plant.imu import ImuConfig
from sitl_plant.values import AttitudeTarget, ExternalPose, LandedState, MavResult, PoseSource
from sitl_plant.vehicle import Vehicle, arm_command, mode_command, vision_pose

LEVEL = (1.0, 0.0, 0.0, 0.0)
# Setpoint semantics are checked on a tuned vehicle with a perfect IMU, so that what is
# measured is the semantics, not the sensing (tests/test_plant_sensors.py) or the tuning
# (tests/test_plant_variation.py).
EXACT = CoreConfig(imu=ImuConfig.perfect(), tuning=Tuning.exact())


def q_euler(roll=0.0, pitch=0.0, yaw=0.0):
    return tuple(float(x) for x in euler_to_quat(roll, pitch, yaw))


def fly(v: Vehicle, duration: float, sp: AttitudeTarget | None = None, vision: bool = True,
        rate_hz: float = 50.0):
    """Advance duration s at 1 kHz, streaming sp and perfect vision at rate_hz."""
    t_end = v.t + duration
    nxt = v.t
    while v.t < t_end - 1e-9:
        if v.t >= nxt - 1e-9:
            nxt += 1.0 / rate_hz
            if vision:
                v.external_pose(vision_pose(v.truth()))
            if sp is not None:
                v.set_attitude_target(sp)
        v.step(0.001)


def mode_name(v: Vehicle) -> str:
    return v.telemetry().status.mode_name


# ---- PX4 ---------------------------------------------------------------------------------
def test_px4_refuses_to_arm_until_a_vision_pose_is_fused():
    v = Vehicle("px4")
    ack = v.command(arm_command())
    assert ack.result == MavResult.TEMPORARILY_REJECTED and "vision" in ack.text
    t = v.truth()
    # Routed to vehicle_mocap_odometry, which EKF2 ignores: still refused.
    v.external_pose(ExternalPose(PoseSource.ATT_POS_MOCAP, 1, t.position, t.q))
    v.external_pose(ExternalPose(PoseSource.ODOMETRY, 2, t.position, t.q, estimator_type=6))
    assert v.command(arm_command()).result == MavResult.TEMPORARILY_REJECTED
    assert v.core.vision.count == 0 and v.core.vision.rejected == 2
    # ODOMETRY with a vision estimator type is fused.
    v.external_pose(ExternalPose(PoseSource.ODOMETRY, 3, t.position, t.q, estimator_type=2))
    assert v.command(arm_command()).result == MavResult.ACCEPTED
    assert v.telemetry().status.armed


def test_px4_without_ev_ctrl_position_bits_fuses_nothing():
    v = Vehicle("px4")
    assert v.set_param("EKF2_EV_CTRL", 8) is None  # yaw only
    v.external_pose(vision_pose(v.truth()))
    assert v.command(arm_command()).result == MavResult.TEMPORARILY_REJECTED
    assert v.set_param("EKF2_EV_CTRL", float("nan")) is not None
    assert v.set_param("EKF2_EV_CTRL", 99) is not None
    assert v.params["EKF2_EV_CTRL"] == 8


def test_px4_offboard_needs_a_second_of_setpoints_above_2hz():
    v = Vehicle("px4")
    sp = AttitudeTarget(7, LEVEL, (0, 0, 0), 0.2)
    fly(v, 0.5, sp)
    assert v.command(mode_command(6)).result == MavResult.TEMPORARILY_REJECTED
    fly(v, 2.0, sp, rate_hz=1.5)  # too slow: the stream never counts as alive for 1 s
    assert v.command(mode_command(6)).result == MavResult.TEMPORARILY_REJECTED
    fly(v, 1.3, sp, rate_hz=5.0)
    assert v.command(mode_command(6)).result == MavResult.ACCEPTED
    st = v.telemetry().status
    assert st.mode_name == "OFFBOARD" and st.custom_mode == 6 << 16


def _px4_in_offboard(altitude=2.0, core: CoreConfig | None = EXACT) -> Vehicle:
    v = Vehicle("px4", core_config=core)
    hover = v.params["MPC_THR_HOVER"]
    fly(v, 1.2, AttitudeTarget(7, LEVEL, (0, 0, 0), hover))
    assert v.command(arm_command()).result == MavResult.ACCEPTED
    assert v.command(mode_command(6)).result == MavResult.ACCEPTED
    g = v.physics.cfg
    v.physics.set_state((0.0, 0.0, -altitude), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
    fly(v, 0.02, AttitudeTarget(7, LEVEL, (0, 0, 0), hover))  # its land detector sees the flight
    return v


def test_px4_type_masks():
    v = _px4_in_offboard()
    hover = v.params["MPC_THR_HOVER"]
    # mask 7: attitude + thrust; body rates in the message are ignored.
    fly(v, 1.0, AttitudeTarget(7, q_euler(yaw=0.0), (3.0, 3.0, 3.0), hover))
    assert max(abs(r) for r in v.truth().rates) < 0.05
    # mask 3: the yaw rate is a feed-forward added to the attitude loop's rate setpoint
    # (with a fixed setpoint yaw the attitude error then winds it back, as on PX4).
    fly(v, 0.02, AttitudeTarget(3, q_euler(yaw=0.0), (0.0, 0.0, 1.0), hover))
    assert v.telemetry().attitude_target.body_rates[2] > 0.9
    # mask 128: body rates + thrust.
    fly(v, 1.0, AttitudeTarget(128, LEVEL, (0.0, 0.0, 0.8), hover))
    assert v.truth().rates[2] == pytest.approx(0.8, abs=0.05)
    # THROTTLE_IGNORE keeps the last thrust.
    before = v.core._thrust_sp
    v.set_attitude_target(AttitudeTarget(7 | 64, LEVEL, (0, 0, 0), 0.9))
    assert v.core._thrust_sp == before
    # NaN in a used field is refused and counted; NaN in an ignored field is fine.
    n = v.core.rejected_inputs
    v.set_attitude_target(AttitudeTarget(7, (math.nan,) * 4, (0, 0, 0), hover))
    v.set_attitude_target(AttitudeTarget(7, LEVEL, (math.nan,) * 3, hover))
    assert v.core.rejected_inputs == n + 1


def test_px4_tilt_moves_the_vehicle_forward():
    v = _px4_in_offboard()
    hover = v.params["MPC_THR_HOVER"]
    pitch = math.radians(-10)
    fly(v, 3.0, AttitudeTarget(7, q_euler(pitch=pitch), (0, 0, 0), hover / math.cos(pitch)))
    t = v.truth()
    assert t.velocity[0] > 1.0 and abs(t.velocity[1]) < 0.05
    assert float(quat_to_euler(t.q)[1]) == pytest.approx(pitch, abs=math.radians(0.5))


def test_px4_offboard_loss_holds_position_then_lands_when_vision_stops():
    v = _px4_in_offboard(altitude=3.0)
    hover = v.params["MPC_THR_HOVER"]
    fly(v, 1.0, AttitudeTarget(7, q_euler(pitch=math.radians(-5)), (0, 0, 0), hover))
    fly(v, 0.9, None)  # setpoints stop; vision continues
    assert mode_name(v) == "OFFBOARD"  # COM_OF_LOSS_T = 1 s not yet elapsed
    fly(v, 0.2, None)
    assert mode_name(v) == "AUTO.LOITER"
    texts = [s.text for s in v.status_texts()]
    assert any("offboard lost" in t for t in texts)
    fly(v, 6.0, None)
    p_hold = v.truth().position
    fly(v, 3.0, None)
    p = v.truth()
    assert math.dist(p.position, p_hold) < 0.1 and abs(p.velocity[0]) < 0.05
    # Vision stops: dead reckoning for EKF2_NOAID_TOUT, then the position is invalid -> land.
    fly(v, 5.5, None, vision=False)
    assert v.telemetry().estimate.position is None
    assert mode_name(v) == "AUTO.LAND"
    fly(v, 8.0, None, vision=False)
    assert v.truth().landed
    assert v.telemetry().status.landed_state == LandedState.ON_GROUND
    fly(v, 2.5, None, vision=False)
    assert not v.telemetry().status.armed  # COM_DISARM_LAND


def test_px4_offboard_loss_action_land():
    v = _px4_in_offboard()
    v.set_param("COM_OBL_RC_ACT", 4)
    fly(v, 1.1, None)
    assert mode_name(v) == "AUTO.LAND"
    z0 = v.truth().position[2]
    fly(v, 1.0, None)
    assert v.truth().position[2] - z0 == pytest.approx(v.params["MPC_LAND_SPEED"], abs=0.15)


def test_px4_disarm_in_air_is_refused_unless_forced():
    v = _px4_in_offboard()
    assert v.command(arm_command(False)).result == MavResult.DENIED
    assert v.command(arm_command(False, force=True)).result == MavResult.ACCEPTED


def test_px4_takeoff_command_climbs_and_holds():
    v = Vehicle("px4")
    fly(v, 0.2, None)
    assert v.command(arm_command()).result == MavResult.ACCEPTED
    from sitl_plant.values import Command
    ack = v.command(Command(22, (0, 0, 0, 0, 0, 0, 0)))
    assert ack.result == MavResult.ACCEPTED
    fly(v, 8.0, None)
    assert mode_name(v) == "AUTO.LOITER"
    assert v.truth().position[2] == pytest.approx(-2.5, abs=0.15)


# ---- ArduPilot ---------------------------------------------------------------------------
def _ap_guided(mode=4, altitude=2.0, options=0, core: CoreConfig | None = EXACT) -> Vehicle:
    v = Vehicle("ardupilot", core_config=core)
    v.set_param("GUID_OPTIONS", options)
    fly(v, 0.2, None)
    assert v.command(mode_command(mode)).result == MavResult.ACCEPTED
    assert v.command(arm_command()).result == MavResult.ACCEPTED
    if altitude:
        g = v.physics.cfg
        v.physics.set_state((0.0, 0.0, -altitude), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
    return v


def test_ardupilot_heartbeat_and_fusion():
    v = Vehicle("ardupilot")
    st = v.telemetry().status
    assert st.autopilot == 3 and st.custom_mode == 0  # STABILIZE
    t = v.truth()
    v.external_pose(ExternalPose(PoseSource.ATT_POS_MOCAP, 1, t.position, t.q))
    assert v.core.vision.count == 1  # EKF3 ExternalNav takes ATT_POS_MOCAP too
    assert v.command(mode_command(4)).result == MavResult.ACCEPTED
    assert v.telemetry().status.custom_mode == 4


def test_ardupilot_guided_needs_position_and_arming_reports_failed():
    v = Vehicle("ardupilot")
    assert v.command(mode_command(4)).result == MavResult.FAILED
    assert v.command(mode_command(20)).result == MavResult.ACCEPTED  # NOGPS: no position needed
    assert v.command(mode_command(5)).result == MavResult.FAILED     # LOITER


def test_ardupilot_thrust_is_a_climb_rate():
    v = _ap_guided()
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.5))
    z0 = v.truth().position[2]
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.5))
    assert abs(v.truth().position[2] - z0) < 0.03  # 0.5 holds altitude
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.6))
    # (0.6 - 0.5) * 2 * WPNAV_SPEED_UP (2.5 m/s) = 0.5 m/s up
    assert -v.truth().velocity[2] == pytest.approx(0.5, abs=0.05)
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.3))
    assert v.truth().velocity[2] == pytest.approx(0.6, abs=0.06)  # 0.2 * 2 * 1.5


def test_ardupilot_guid_options_8_takes_thrust_as_thrust():
    v = _ap_guided(options=8)
    hover = v.params["MOT_THST_HOVER"]
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), hover))
    assert abs(v.truth().velocity[2]) < 0.1
    fly(v, 1.0, AttitudeTarget(0, LEVEL, (0, 0, 0), hover + 0.15))
    assert v.truth().velocity[2] < -1.0


def test_ardupilot_rejects_mixed_rate_bits_throttle_ignore_and_non_unit_quaternions():
    v = _ap_guided()
    fly(v, 0.5, AttitudeTarget(0, q_euler(pitch=-0.2), (0, 0, 0), 0.5))
    for sp in (AttitudeTarget(1, LEVEL, (0, 0, 0), 0.5),
               AttitudeTarget(64, LEVEL, (0, 0, 0), 0.5),
               AttitudeTarget(0, (1.002, 0.0, 0.0, 0.0), (0, 0, 0), 0.5)):
        n = v.core.rejected_targets
        v.set_attitude_target(sp)
        assert v.core.rejected_targets == n + 1
        assert v.core._sub == "hold"
    # A quaternion within 1e-3 of unit length is accepted.
    v.set_attitude_target(AttitudeTarget(0, (1.0005, 0.0, 0.0, 0.0), (0, 0, 0), 0.5))
    assert v.core._sub == "angle"
    # After a rejection GUIDED holds zero velocity.
    v.set_attitude_target(AttitudeTarget(2, LEVEL, (0, 0, 0), 0.5))
    fly(v, 4.0, None)
    assert math.hypot(*v.truth().velocity[:2]) < 0.1


def test_ardupilot_uses_all_body_rates_as_feed_forward_and_rate_mode():
    v = _ap_guided()
    fly(v, 1.0, AttitudeTarget(128, LEVEL, (0.0, 0.0, 0.5), 0.5))
    assert v.truth().rates[2] == pytest.approx(0.5, abs=0.05)
    v.set_attitude_target(AttitudeTarget(0, LEVEL, (0.1, 0.2, 0.3), 0.5))
    assert v.core._ff == (0.1, 0.2, 0.3)


def test_ardupilot_guided_timeout_levels_and_holds_altitude():
    v = _ap_guided()
    fly(v, 1.0, AttitudeTarget(0, q_euler(roll=math.radians(10)), (0, 0, 0), 0.5))
    fly(v, 2.5, None)
    assert float(quat_to_euler(v.truth().q)[0]) == pytest.approx(math.radians(10), abs=0.02)
    fly(v, 2.0, None)  # past GUID_TIMEOUT = 3 s
    t = v.truth()
    assert abs(float(quat_to_euler(t.q)[0])) < 0.01
    assert abs(t.velocity[2]) < 0.05 and mode_name(v) == "GUIDED"


def test_ardupilot_positive_climb_rate_while_landed_takes_off():
    v = _ap_guided(altitude=0.0)
    fly(v, 1.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.5))
    assert v.truth().landed
    fly(v, 2.0, AttitudeTarget(0, LEVEL, (0, 0, 0), 0.7))
    assert not v.truth().landed and v.truth().position[2] < -0.5


def test_ardupilot_targets_ignored_outside_guided():
    v = Vehicle("ardupilot")
    fly(v, 0.2, None)
    v.set_attitude_target(AttitudeTarget(0, q_euler(roll=0.3), (0, 0, 0), 0.9))
    assert v.core._sub == "hold"


def test_px4_type_mask_0_publishes_both_branches_and_the_rates_fight_the_attitude():
    # PX4 >= 1.15 evaluates the attitude and the rate branch independently: with mask 0
    # each message also publishes a raw rate setpoint, which wins until the attitude
    # controller runs again. A roll-rate feed-forward therefore kicks the vehicle, where
    # mask 7 (attitude + thrust only) ignores it.
    def max_roll(mask):
        v = _px4_in_offboard()
        hover = v.params["MPC_THR_HOVER"]
        sp = AttitudeTarget(mask, LEVEL, (2.0, 0.0, 0.0), hover)
        peak, t_end = 0.0, v.t + 1.0
        while v.t < t_end:
            fly(v, 0.02, sp)
            peak = max(peak, abs(float(quat_to_euler(v.truth().q)[0])))
        return peak

    assert max_roll(7) < 1e-3
    assert max_roll(0) > 10 * max(max_roll(7), 1e-4)


def test_vision_delay_parameter_compensates_a_late_pose():
    # A pose that is 50 ms old on arrival, with EKF2_EV_DELAY = 50 ms, dead-reckons to the
    # true current position; with the default 0 ms it lags by velocity x 50 ms.
    for delay_ms, expected_lag in ((0.0, 0.05), (50.0, 0.0)):
        v = _px4_in_offboard()
        v.set_param("EKF2_EV_DELAY", delay_ms)
        v.physics.set_state((0.0, 0.0, -2.0), velocity=(1.0, 0.0, 0.0))
        v.external_pose(ExternalPose(PoseSource.VISION_POSITION_ESTIMATE, 0,
                                     (-0.05, 0.0, -2.0), LEVEL))
        x = v.telemetry().estimate.position[0]
        assert x == pytest.approx(-expected_lag, abs=1e-9)
