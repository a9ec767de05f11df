"""Whole flights in lockstep: the companion core flying the bundled plant's core.

Every figure is computed from the plant's ground truth. Bounds: the goals of the
companion (radial and altitude RMS <= 1 cm on the paper's limit cycle at 1.4 m/s with
1 mm mocap noise at 120 Hz, 5 ms latency, 30 ms motor lag); measured about 3 mm.
"""

import math

import numpy as np
import pytest

import fields
from companion.config import Config, config_from_dict
from companion.lab.lockstep import LockstepSim, MocapModel
from companion.flight.values import FlightMode
from fields.paper import CENTRE, limit_cycle
from sitl_plant.airframe import AirframeConfig
from sitl_plant.vehicle import Vehicle

LC = fields.from_spec(limit_cycle(1.4))


def radial(r):
    return np.hypot(r.position[:, 0] - CENTRE[0], r.position[:, 1] - CENTRE[1]) - 1.0


def after_follow(r, settle: float):
    follow = np.array([m is FlightMode.FOLLOW for m in r.modes])
    assert follow.any(), [t.reason for t in r.transitions]
    return follow & (r.t > r.t[follow][0] + settle)


@pytest.fixture(scope="module")
def flights():
    """The limit cycle flown with and without the flatness feed-forward (one run each)."""
    out = {}
    for name, over in (("flatness", {}), ("pd_only", {"control": {"feedforward": "none"}})):
        sim = LockstepSim(config_from_dict(over), LC, start=(0.5, 0.0, 0.0), seed=1)
        out[name] = sim.run(32.0)
    return out


def test_limit_cycle_tracking_goal(flights):
    r = flights["flatness"]
    w = after_follow(r, 12.0)
    rad_rms = float(np.sqrt(np.mean(radial(r)[w] ** 2)))
    alt_rms = float(np.sqrt(np.mean((r.position[w, 2] - CENTRE[2]) ** 2)))
    print(f"radial RMS {rad_rms * 1000:.2f} mm, altitude RMS {alt_rms * 1000:.2f} mm")
    assert rad_rms <= 0.01 and alt_rms <= 0.01
    speed = np.linalg.norm(r.velocity[w, :2], axis=1)
    assert abs(np.mean(speed) - 1.4) < 0.05
    assert not any(t.failsafe for t in r.transitions)
    modes = [t.new for t in r.transitions]
    assert modes[:6] == [FlightMode.PREFLIGHT, FlightMode.ARMING, FlightMode.TAKEOFF,
                         FlightMode.HOVER, FlightMode.ENTRY, FlightMode.FOLLOW]


def test_feedforward_ablation_error_ratio(flights):
    ff, pd = flights["flatness"], flights["pd_only"]
    e_ff = np.sqrt(np.mean(radial(ff)[after_follow(ff, 12.0)] ** 2))
    e_pd = np.sqrt(np.mean(radial(pd)[after_follow(pd, 12.0)] ** 2))
    print(f"ablation: radial RMS {e_pd * 1000:.1f} mm without feed-forward, "
          f"{e_ff * 1000:.1f} mm with: ratio {e_pd / e_ff:.1f}")
    assert e_pd > 5 * e_ff


def test_entry_hand_over_is_smooth(flights):
    """The entry spline ends on the field's own derivatives: no jump at the hand-over."""
    r = flights["flatness"]
    i = next(k for k, m in enumerate(r.modes) if m is FlightMode.FOLLOW)
    acc = np.diff(r.velocity, axis=0) / np.diff(r.t)[:, None]
    jump = np.abs(acc[i - 20:i + 20]).max()
    assert jump < 4.0  # m/s^2: no more than the circle's own 1.96 plus tracking


def test_hover_thrust_converges_from_a_prior_30_percent_off():
    fraction = 0.37  # of the motors' full thrust that holds the weight
    frame = AirframeConfig(motor_thrust_max=0.8 * 9.80665 / (4 * fraction))
    plant = Vehicle(airframe=frame, position=(0.0, 0.0, 0.0))
    # The normalized thrust that hovers is what the autopilot turns into that fraction:
    # its thrust model (THR_MDL_FAC, not the motors' true curve) inverted to the command
    # that gives the fraction through the true curve.
    k, k_ap = frame.thrust_curve, plant.params["THR_MDL_FAC"]
    c = (-(1 - k) + math.sqrt((1 - k) ** 2 + 4 * k * fraction)) / (2 * k)
    true_hover = (1 - k_ap) * c + k_ap * c * c
    cfg = config_from_dict({"vehicle": {"hover_thrust": 0.5}, "flight": {"auto_follow": True}})
    sim = LockstepSim(cfg, None, plant=plant)
    r = sim.run(20.0)
    hover = r.hover_thrust
    print(f"hover estimate {hover[-1]:.3f} (true {true_hover}, prior 0.5)")
    assert abs(hover[-1] - true_hover) / true_hover < 0.05
    late = r.t > 12.0
    assert np.abs(r.position[late, 2] + 0.5).max() < 0.03  # holds its 0.5 m hover
    t_conv = r.t[np.argmax(np.abs(hover - true_hover) < 0.05 * true_hover)]
    print(f"within 5 % after {t_conv:.1f} s")


def test_ardupilot_profile_flies_the_limit_cycle():
    sim = LockstepSim(Config(), LC, profile="ardupilot", start=(0.5, 0.0, 0.0))
    sim.plant.set_param("GUID_OPTIONS", 8)
    r = sim.run(25.0)
    w = after_follow(r, 10.0)
    rad_rms = float(np.sqrt(np.mean(radial(r)[w] ** 2)))
    print(f"ArduPilot profile: radial RMS {rad_rms * 1000:.2f} mm")
    assert rad_rms < 0.015


def test_mocap_dropout_holds_then_lost_lands():
    cfg = Config()
    mocap = MocapModel(dropouts=((10.0, 10.2), (14.0, 40.0)))
    sim = LockstepSim(cfg, LC, start=(0.5, 0.0, 0.0), mocap=mocap)
    r = sim.run(24.0)
    reasons = [(t.new, t.reason) for t in r.transitions if t.failsafe]
    assert reasons[0][0] is FlightMode.HOLD and "coasting" in reasons[0][1]
    assert any(m is FlightMode.LAND and "lost" in why for m, why in reasons)
    # The autopilot landed the vehicle: on the ground and disarmed at the end.
    assert r.position[-1, 2] > -0.05
    assert r.modes[-1] is FlightMode.DISARMED
    # While holding through the short dropout the vehicle stayed close.
    i = (r.t > 10.0) & (r.t < 10.6)
    assert np.ptp(r.position[i, :2], axis=0).max() < 0.5


def test_after_an_autopilot_landing_a_takeoff_command_flies_again():
    """The lost-estimate failsafe hands the landing to the autopilot; once it has landed
    and disarmed, a take-off command is the service's again (setpoints streamed, offboard,
    armed, airborne)."""
    def takeoff_at_20s(sim, t):
        if abs(t - 20.0) < 1e-4:
            assert sim.core.supervisor.mode is FlightMode.DISARMED
            assert sim.core.command(t, "takeoff")[0]

    sim = LockstepSim(Config(), LC, start=(0.5, 0.0, 0.0),
                      mocap=MocapModel(dropouts=((10.0, 11.0),)))
    r = sim.run(30.0, on_tick=takeoff_at_20s)
    modes = [t.new for t in r.transitions]
    assert modes.count(FlightMode.TAKEOFF) == 2, [t.reason for t in r.transitions]
    assert r.position[-1, 2] < -0.3


def test_geofence_breach_holds_inside():
    cfg = config_from_dict({"failsafe": {"geofence_min": [-3.0, 0.8, -2.5],
                                         "geofence_max": [5.0, 5.0, 0.2]}})
    sim = LockstepSim(cfg, LC, start=(0.5, 1.0, 0.0))
    r = sim.run(20.0)
    fs = [t for t in r.transitions if t.failsafe]
    assert fs and fs[0].new is FlightMode.HOLD and "geofence" in fs[0].reason
    i = r.t > fs[0].t + 3.0
    assert np.all(r.position[i, 1] > 0.8 - 0.3)  # back inside (hold point clamped in)


def test_unhealthy_estimator_refuses_arming():
    sim = LockstepSim(Config(), LC, mocap=MocapModel(dropouts=((0.0, 100.0),)))
    r = sim.run(4.0)
    assert all(m in (FlightMode.CONNECTING, FlightMode.PREFLIGHT) for m in r.modes)
    assert not sim.plant.telemetry().status.armed


def test_land_command_lands_and_disarms():
    def land_at_8s(sim, t):
        if abs(t - 8.0) < 1e-4:
            sim.core.command(t, "land")

    sim = LockstepSim(Config(), LC, start=(0.5, 0.0, 0.0))
    r = sim.run(16.0, on_tick=land_at_8s)
    assert FlightMode.LAND in [t.new for t in r.transitions]
    assert r.modes[-1] is FlightMode.DISARMED
    assert r.position[-1, 2] > -0.03 and not any(t.failsafe for t in r.transitions)


def test_restart_airborne_takes_over_in_hold():
    """A new core (a restarted service) meeting an armed, flying vehicle holds."""
    sim = LockstepSim(Config(), LC, start=(0.5, 0.0, 0.0))
    sim.run(9.0)
    flying_at = sim.plant.truth().position
    sim2 = LockstepSim(Config(), LC, plant=sim.plant)
    r = sim2.run(4.0)
    modes = [t.new for t in r.transitions]
    assert FlightMode.HOLD in modes and FlightMode.TAKEOFF not in modes
    assert "airborne" in r.transitions[1].reason
    assert np.linalg.norm(r.position[-1] - np.array(flying_at)) < 0.6
    assert r.position[-1, 2] < -0.3  # still flying


def test_pilot_takeover_is_not_fought():
    def switch_to_position_mode(sim, t):
        if abs(t - 9.0) < 1e-4:  # a pilot flips the mode switch to POSCTL
            from sitl_plant.vehicle import mode_command
            sim.plant.command(mode_command(3))

    sim = LockstepSim(Config(), LC, start=(0.5, 0.0, 0.0))
    r = sim.run(13.0, on_tick=switch_to_position_mode)
    assert r.modes[-1] is FlightMode.YIELDED
    assert "left offboard" in [t for t in r.transitions if t.new is FlightMode.YIELDED][0].reason
    assert sim.plant.telemetry().status.mode_name != "OFFBOARD"  # it stayed with the pilot


@pytest.mark.parametrize("command, mode", [("follow", FlightMode.FOLLOW),
                                           ("hold", FlightMode.HOLD),
                                           ("land", FlightMode.DISARMED)])
def test_a_command_after_a_pilot_takeover_takes_control_back(command, mode):
    """Once yielded, an operator's command is consent to take control back: offboard
    is asked for again and the command is flown (not yielded straight away)."""
    from sitl_plant.vehicle import mode_command

    done = []

    def script(sim, t):
        if abs(t - 9.0) < 1e-4:
            sim.plant.command(mode_command(3))
        elif t >= 12.0 and not done:
            done.append(sim.core.supervisor.mode)
            assert sim.core.command(t, command)[0]

    sim = LockstepSim(Config(), LC, start=(0.5, 0.0, 0.0))
    r = sim.run(22.0, on_tick=script)
    assert done == [FlightMode.YIELDED]
    after = [t.new for t in r.transitions if t.t > 12.0]
    assert FlightMode.YIELDED not in after, [t.reason for t in r.transitions]
    assert r.modes[-1] is mode
    assert mode is FlightMode.DISARMED or sim.plant.telemetry().status.mode_name == "OFFBOARD"


def _switch_steps(blend_time: float, new_spec: dict, at: float = 14.0):
    """Fly the limit cycle, switch to new_spec at `at` s; the largest tick-to-tick step
    of the setpoint thrust and of the commanded thrust direction (deg) around it."""
    from fields.rotation import quat_to_matrix

    cfg = config_from_dict({"flight": {"blend_time": blend_time}})
    sim = LockstepSim(cfg, LC, start=(0.5, 0.0, 0.0), keep_ticks=True)
    switched = {}

    def switch(s, t):
        if not switched and t >= at and s.core.supervisor.mode is FlightMode.FOLLOW:
            switched["t"] = t
            s.core.set_field(fields.from_spec(new_spec), 2)

    r = sim.run(at + 6.0, on_tick=switch)
    t0 = switched["t"]
    tk = [x for x in r.ticks if x.setpoint is not None and t0 - 0.05 <= x.t <= t0 + blend_time + 0.5]
    assert all(x.mode is FlightMode.FOLLOW for x in tk)
    thrust = np.array([x.setpoint.thrust for x in tk])
    b3 = np.array([quat_to_matrix(x.setpoint.q)[:, 2] for x in tk])
    tilt_step = np.degrees(np.arccos(np.clip(np.sum(b3[1:] * b3[:-1], axis=1), -1, 1)))
    return float(np.abs(np.diff(thrust)).max()), float(tilt_step.max()), r


def test_field_switch_is_bumpless_against_an_instant_switch():
    # A wider, slower cycle around another centre: a change a ground station would make.
    spec = {"type": "sum", "terms": [
        {"type": "limit_cycle", "center": [1.2, 1.2, -0.5], "radius": 1.4, "speed": 1.0},
        {"type": "altitude_hold", "z": -0.8, "gain": 1.5}]}
    du_i, dtilt_i, _ = _switch_steps(0.0, spec)
    du_b, dtilt_b, r = _switch_steps(1.0, spec)
    print(f"field switch: instant thrust step {du_i:.4f}, tilt step {dtilt_i:.2f} deg; "
          f"1 s blend {du_b:.4f}, {dtilt_b:.2f} deg")
    assert dtilt_b < 0.5 * dtilt_i and du_b <= du_i
    # And the vehicle ends up on the new cycle.
    late = r.t > r.t[-1] - 1.0
    rad = np.hypot(r.position[late, 0] - 1.2, r.position[late, 1] - 1.2)
    assert np.all(np.abs(rad - 1.4) < 0.2)


def test_px4_attitude_form_against_rate_form():
    """PX4 takes quaternion + thrust (no roll/pitch rate feed-forward) or body rates +
    thrust; the rate form closes the attitude loop here with the flatness body rates.
    Both must meet the goal on the limit cycle; the figures are the comparison."""
    out = {}
    for form in ("attitude", "rates"):
        sim = LockstepSim(config_from_dict({"control": {"form": form}}), LC,
                          start=(0.5, 0.0, 0.0), seed=2)
        r = sim.run(25.0)
        w = after_follow(r, 10.0)
        out[form] = float(np.sqrt(np.mean(radial(r)[w] ** 2)))
        assert not any(t.failsafe for t in r.transitions)
    print(f"PX4 attitude form radial RMS {out['attitude'] * 1e3:.2f} mm, "
          f"rate form {out['rates'] * 1e3:.2f} mm")
    assert out["attitude"] <= 0.01 and out["rates"] <= 0.01
