"""A plant that does not share the service's numbers: autopilot parameters off the truth,
airframe variation (motor scatter, battery sag), random vehicles, wind and turbulence."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl_plant.air import DRAUGHTY_HALL, STILL_AIR, DrydenWind
from sitl_plant.airframe import AirframeConfig
from sitl_plant.autopilot import CoreConfig, Tuning
from sitl_plant.imu import ImuConfig
from sitl_plant.physics import QuadrotorPhysics
from sitl_plant.values import AttitudeTarget
from sitl_plant.variation import Ranges, draw_vehicle
from sitl_plant.vehicle import Vehicle, arm_command, mode_command, vision_pose


def _command_for_fraction(k: float, frac: float) -> float:
    """Motor command giving thrust fraction ``frac`` through the curve (1 - k) c + k c^2."""
    return (math.sqrt((1 - k) ** 2 + 4 * k * frac) - (1 - k)) / (2 * k)


# ---- autopilot parameters --------------------------------------------------------------
def test_the_autopilot_parameters_are_not_the_airframe_truth():
    af = AirframeConfig()
    px4, ap = Vehicle("px4"), Vehicle("ardupilot")
    for v, hover, curve in ((px4, "MPC_THR_HOVER", "THR_MDL_FAC"),
                            (ap, "MOT_THST_HOVER", "MOT_THST_EXPO")):
        assert v.params[hover] != pytest.approx(af.hover_thrust, rel=0.05)
        assert v.params[hover] == pytest.approx(af.hover_thrust * 1.10)  # the default error
        assert v.params[curve] == pytest.approx(af.thrust_curve - 0.15)
    tuned = Vehicle("px4", core_config=CoreConfig(tuning=Tuning.exact()))
    assert tuned.params["MPC_THR_HOVER"] == pytest.approx(af.hover_thrust)
    assert tuned.params["THR_MDL_FAC"] == pytest.approx(af.thrust_curve)
    # Clipped to the parameter's range, never refused.
    wild = Vehicle("ardupilot", core_config=CoreConfig(tuning=Tuning(5.0, -3.0)))
    assert wild.params["MOT_THST_HOVER"] == 0.6875 and wild.params["MOT_THST_EXPO"] == -1.0


def test_an_untuned_vehicle_does_not_hover_on_its_hover_parameter():
    """Offboard at MPC_THR_HOVER: the tuned vehicle holds its height, the untuned one
    (hover thrust 10 % high, thrust curve 0.15 low) climbs."""
    climb = {}
    for name, tuning in (("tuned", Tuning.exact()), ("untuned", Tuning())):
        v = Vehicle("px4", core_config=CoreConfig(tuning=tuning, imu=ImuConfig.perfect()))
        hover = v.params["MPC_THR_HOVER"]
        sp = AttitudeTarget(7, (1.0, 0.0, 0.0, 0.0), (0, 0, 0), hover)
        for _ in range(60):
            v.external_pose(vision_pose(v.truth()))
            v.set_attitude_target(sp)
            v.run(0.02)
        assert v.command(arm_command()).result == 0 and v.command(mode_command(6)).result == 0
        g = v.physics.cfg
        v.physics.set_state((0.0, 0.0, -2.0), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
        for _ in range(100):
            v.external_pose(vision_pose(v.truth()))
            v.set_attitude_target(sp)
            v.run(0.02)
        climb[name] = -v.truth().velocity[2]
    print(f"climb rate on MPC_THR_HOVER after 2 s: {climb}")
    assert abs(climb["tuned"]) < 0.05
    # The 10 % in MPC_THR_HOVER, less what the flatter assumed thrust curve gives back
    # (0.508 of full thrust where 0.490 hovers): 0.35 m/s^2 up.
    assert climb["untuned"] > 0.25


def test_the_autopilot_is_configured_for_the_nominal_airframe_not_the_true_one():
    heavy = AirframeConfig(mass=0.9, inertia=(0.006, 0.006, 0.010), arm_length=0.13)
    v = Vehicle("px4", airframe=heavy)
    assert v.core._j == AirframeConfig().inertia
    assert v.params["MPC_THR_HOVER"] == pytest.approx(heavy.hover_thrust * 1.10)
    own = Vehicle("px4", airframe=heavy, core_config=CoreConfig(model=heavy))
    assert own.core._j == heavy.inertia


# ---- airframe variation ----------------------------------------------------------------
def test_motor_scatter_scales_each_motor_thrust():
    scale = (0.97, 1.02, 1.0, 1.03)
    cfg = AirframeConfig(motor_thrust_scale=scale, drag_linear=(0, 0, 0), drag_quadratic=(0, 0, 0))
    p = QuadrotorPhysics(cfg, position=(0.0, 0.0, -100.0))
    p.set_motor_commands((0.5,) * 4)
    for _ in range(500):
        p.step(0.001)
    ratios = np.array(p.thrust) / p.thrust[2]
    np.testing.assert_allclose(ratios, scale, rtol=1e-6)
    assert cfg.hover_thrust == pytest.approx(cfg.mass * cfg.gravity / (sum(scale) * 4.0))
    with pytest.raises(ValueError):
        AirframeConfig(motor_thrust_scale=(1.0, 1.0, 1.0))


def test_battery_sag_takes_thrust_per_command_away_over_the_flight():
    """10 % sag over 20 s of hover: at the same commands the thrust falls by about 10 %
    after 20 s of hover-level thrust, and keeps that once the battery is drawn down."""
    cfg = AirframeConfig(battery_sag=0.10, battery_hover_time=20.0,
                         drag_linear=(0, 0, 0), drag_quadratic=(0, 0, 0))
    p = QuadrotorPhysics(cfg, position=(0.0, 0.0, -5000.0))
    c = _command_for_fraction(cfg.thrust_curve, cfg.hover_thrust)
    p.set_motor_commands((c,) * 4)
    factors, thrusts = [], []
    for i in range(30_000):
        p.step(0.001)
        if i % 1000 == 999:
            factors.append(p.battery_factor)
            thrusts.append(sum(p.thrust))
    print(f"battery factor after 1, 10, 20, 30 s: {factors[0]:.4f} {factors[9]:.4f} "
          f"{factors[19]:.4f} {factors[29]:.4f}")
    assert np.all(np.diff(factors) <= 0)
    # The thrust drawn falls with the sag, so 20 s of it draws a little under 20 s of hover.
    assert 0.900 < factors[19] < 0.91
    assert factors[-1] == pytest.approx(0.90, abs=1e-9)
    assert thrusts[-1] / thrusts[0] == pytest.approx(0.90 / factors[0], rel=2e-3)
    still = QuadrotorPhysics(AirframeConfig(), position=(0.0, 0.0, -100.0))
    still.set_motor_commands((c,) * 4)
    for _ in range(2000):
        still.step(0.001)
    assert still.battery_factor == 1.0


def test_random_vehicles_are_reproducible_and_within_their_ranges():
    r = Ranges()
    draws = [draw_vehicle(s, battery_hover_time=40.0) for s in range(60)]
    assert draw_vehicle(7).summary() == draw_vehicle(7).summary()
    assert draw_vehicle(7).summary() != draw_vehicle(8).summary()
    a = [d.airframe for d in draws]
    c = [d.core for d in draws]
    for x, (lo, hi) in ((np.array([f.mass for f in a]), r.mass),
                        (np.array([f.motor_time_constant for f in a]), r.motor_time_constant),
                        (np.array([f.battery_sag for f in a]), r.battery_sag),
                        (np.array([f.arm_length for f in a]), r.arm_length),
                        (np.array([d.mocap_latency for d in draws]), r.mocap_latency)):
        assert lo <= x.min() and x.max() <= hi
        assert np.ptp(x) > 0.5 * (hi - lo)  # spread over the range, not stuck
    scale = np.array([f.motor_thrust_scale for f in a])
    assert np.abs(scale - 1).max() <= r.motor_scatter and scale.std() > 0.01
    hover = np.array([t.tuning.hover_error for t in c])
    assert np.abs(hover).max() <= r.hover_error and hover.std() > 0.05
    assert len({t.seed for t in c}) == len(c)  # every vehicle its own noise and bias
    # The autopilot's hover parameter is off the drawn truth by the drawn error.
    d = draws[3]
    v = Vehicle("px4", airframe=d.airframe, core_config=d.core)
    assert v.params["MPC_THR_HOVER"] == pytest.approx(
        d.airframe.hover_thrust * (1 + d.core.tuning.hover_error))
    assert v.params["MPC_THR_HOVER"] != pytest.approx(d.airframe.hover_thrust, rel=1e-3)


# ---- wind and turbulence ---------------------------------------------------------------
def _autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_dryden_turbulence_has_the_configured_mean_spread_and_correlation():
    mean, sigma, length = (2.0, 0.0, 0.0), (0.4, 0.2), (2.0, 1.0)
    w = DrydenWind(mean, sigma, length, seed=5)
    x = np.array([w.sample() for _ in range(300_000)])  # 3000 s at 100 Hz
    tau_u, tau_w = length[0] / 2.0, length[1] / 2.0  # L / V with V = the mean wind, 2 m/s
    print(f"mean {x.mean(axis=0)}, std {x.std(axis=0)}")
    np.testing.assert_allclose(x.mean(axis=0), mean, atol=0.05)
    np.testing.assert_allclose(x.std(axis=0), (0.4, 0.4, 0.2), rtol=0.08)
    # Longitudinal (along the wind, north here): exp(-t / tau); lateral and vertical, the
    # Dryden lateral form: (1 - t / (2 tau)) exp(-t / tau).
    lag = int(round(tau_u / w.dt))
    assert _autocorrelation(x[:, 0], lag) == pytest.approx(math.exp(-1.0), abs=0.06)
    assert _autocorrelation(x[:, 1], lag) == pytest.approx(0.5 * math.exp(-1.0), abs=0.06)
    lag = int(round(tau_w / w.dt))
    assert _autocorrelation(x[:, 2], lag) == pytest.approx(0.5 * math.exp(-1.0), abs=0.06)
    assert abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.05
    # Seeded: the same gusts again (the same code twice: to the bit).
    again = DrydenWind(mean, sigma, length, seed=5)
    np.testing.assert_array_equal([again.sample() for _ in range(5)], x[:5])
    assert DrydenWind(mean, sigma, length, seed=6).sample() != tuple(x[0])


def test_the_physics_flies_in_the_turbulent_wind():
    """The airframe's wind and turbulence reach the drag: a vehicle left to fall in the
    draughty hall drifts downwind, with gusts on top."""
    d = draw_vehicle(1, air=DRAUGHTY_HALL)
    cfg = dataclasses.replace(d.airframe, battery_sag=0.0)
    p = QuadrotorPhysics(cfg, position=(0.0, 0.0, -1e5))
    winds = []
    for i in range(20_000):
        p.step(0.001)
        if i % 10 == 0:
            winds.append(p.wind)
    winds = np.array(winds)
    mean = np.array(cfg.wind_ned)
    assert np.linalg.norm(mean[:2]) == pytest.approx(2.0)
    assert np.all(winds.std(axis=0) > 0.05)  # gusts
    assert np.linalg.norm(winds.mean(axis=0) - mean) < 0.5
    assert np.dot(np.array((p.vx, p.vy)), mean[:2]) > 0  # blown downwind
    calm = QuadrotorPhysics(draw_vehicle(1, air=STILL_AIR).airframe)
    calm.step(0.001)
    assert calm.wind == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        AirframeConfig(turbulence_std=(-0.1, 0.0))
