"""The external force estimate (companion.flight.wind): from the accelerometer, against a
known wind; in flight, countered (the limit cycle in a steady wind) and reported."""
from __future__ import annotations

import math

import numpy as np
import pytest

import fields
from companion.config import config_from_dict
from companion.flight.values import FlightMode
from companion.flight.adaptation import LIMITS
from companion.flight.wind import LIMIT, ExternalForce
from companion.lab.lockstep import LockstepSim
from companion.lab.windows import tracking_figures
from fields import paper
from fields.rotation import euler_to_quat, quat_to_matrix
from sitl_plant.airframe import AirframeConfig
from sitl_plant.vehicle import Vehicle


def _sample(R, v, wind, c, thrust):
    """Specific force (body FRD) of a vehicle of rotor drag c (1/s) at ground velocity v
    in the wind (NED), thrust per unit mass ``thrust``: -thrust e3 - c P R^T (v - w)."""
    va = R.T @ (np.asarray(v) - np.asarray(wind))
    return np.array([-c * va[0], -c * va[1], -thrust])


def test_a_steady_wind_is_measured_as_drag_times_wind():
    rng = np.random.default_rng(0)
    c, wind = 0.3, np.array([1.5, -1.0, 0.0])
    est = ExternalForce()
    seen = []
    for k in range(1000):  # 10 s at 100 Hz, flying a circle, tilted, noisy accelerometer
        t = 0.01 * k
        R = quat_to_matrix(euler_to_quat(0.15 * math.sin(1.4 * t), 0.15 * math.cos(1.4 * t), 0.3))
        v = 1.4 * np.array([-math.sin(1.4 * t), math.cos(1.4 * t), 0.0])
        s = _sample(R, v, wind, c, 10.0) + rng.normal(0, 0.3, 3)
        seen.append(est.update(0.01, R, s, 10.0, R.T @ v, c))
    # Over the last 5 s (the noise averaged: 0.3 / sqrt(500) = 0.013 m/s^2), within
    # 0.03 m/s^2: the tilt's share of the wind along b3 is not drag (2 % at 0.15 rad).
    assert np.allclose(np.mean(seen[500:], axis=0), c * wind[:2], atol=0.03), np.mean(seen[500:], axis=0)
    # The same vehicle believed to have no drag reads its drag as a force too: not wind.
    wrong = ExternalForce()
    wrong.update(0.01, np.eye(3), _sample(np.eye(3), (1.4, 0, 0), (0, 0, 0), c, 10.0), 10.0,
                 (1.4, 0, 0), 0.0)
    assert abs(wrong.value[0]) > 0.0


def test_bounded_and_unmoved_by_garbage():
    est = ExternalForce()
    for _ in range(500):
        est.update(0.01, np.eye(3), (50.0, 0.0, -9.8), 9.8, (0.0, 0.0, 0.0), 0.0)
    assert math.hypot(*est.value) == pytest.approx(LIMIT)
    before = est.value
    est.update(0.01, np.eye(3), (math.nan, 0.0, -9.8), 9.8, (0.0, 0.0, 0.0), 0.0)
    assert est.value == before
    for _ in range(400):  # 4 s on the ground: ten time constants
        est.decay(0.01)
    assert math.hypot(*est.value) < 1e-3


def _circle_in_wind(wind_estimation: bool, seconds=30.0):
    af = AirframeConfig(wind_ned=(1.5, 0.0, 0.0))
    plant = Vehicle("px4", airframe=af, position=(0.5, 0.0, 0.0))
    sim = LockstepSim(config_from_dict({"control": {"wind_estimation": wind_estimation}}),
                      fields.from_spec(paper.limit_cycle(1.4)), profile="px4", plant=plant)
    r = sim.run(seconds)
    follow = np.array([m is FlightMode.FOLLOW for m in r.modes])
    t_follow = float(r.t[follow][0])
    figs = tracking_figures(r.t, paper.radial_error(r.position), r.position[:, 2] - paper.CENTRE[2],
                            t_follow, float(r.t[-1]))
    return figs, sim


def test_the_limit_cycle_in_a_steady_wind_is_flown_with_the_wind_countered():
    """1.5 m/s of wind on the nominal airframe (0.125 1/s of drag, plus its quadratic
    part): countered, the radial RMS over FOLLOW + SETTLE_S to the end stays under
    1 cm; not countered (the PD loop alone), it is over twice that -- the check tells
    the two apart. The tracking report names the force it measured."""
    on, sim = _circle_in_wind(True)
    off, _ = _circle_in_wind(False)
    assert on["radial_rms_m"] < 0.010, on
    assert off["radial_rms_m"] > 2 * on["radial_rms_m"], (on, off)
    report = sim.core.tracking_report()
    drag = AirframeConfig().drag_linear[0] / AirframeConfig().mass
    assert report["wind_m_s2"] > 0.8 * drag * 1.5  # at least the linear drag's share
    assert report["limit"] in LIMITS
    assert sim.core.model_summary()["wind_x_m_s2"] > 0.0  # blowing to +x (north)


def test_imu_samples_take_the_last_ticks_estimate_without_a_prediction():
    """Each IMU sample's hover, drag and wind updates rotate with the last control
    tick's estimate: no estimator prediction per sample."""
    sim = LockstepSim(config_from_dict({}), fields.from_spec(paper.limit_cycle(1.4)),
                      start=(0.5, 0.0, 0.0))
    sim.run(12.0)
    core = sim.core
    assert core.supervisor.mode is FlightMode.FOLLOW and not core.last_setpoint.saturated
    predicted = []
    estimate = core.estimator.estimate
    core.estimator.estimate = lambda t: predicted.append(t) or estimate(t)
    samples = core.wind.samples
    sim.run(0.5)
    assert core.wind.samples > samples + 40  # the samples were taken up
    assert len(predicted) == 100  # one per control tick (200 Hz), none per IMU sample


@pytest.mark.parametrize("imu_hz", [100.0, 50.0, 25.0])
def test_what_was_learnt_fades_over_its_time_constant_at_any_imu_rate(imu_hz):
    """On the ground the estimate fades by the time since the last IMU sample, not by a
    sample count: an autopilot that streams HIGHRES_IMU slower than asked (a slow link, its
    own cap) gives the same time constant. After 0.2 s (four half time constants) under a
    tenth is left at every rate; with each sample counted as 10 ms, 0.32 would be left at
    50 Hz and 0.66 at 25 Hz (measured)."""
    sim = LockstepSim(config_from_dict({"flight": {"auto_follow": False}}),
                      fields.from_spec(paper.limit_cycle(1.4)), telemetry_hz=imu_hz)
    sim.run(1.0)
    assert sim.core.supervisor.mode is FlightMode.PREFLIGHT  # on the ground
    wind = sim.core.wind
    wind._first = wind.value = (1.0, 0.0)
    sim.run(0.2)
    assert 0.0 <= wind.value[0] < 0.1, wind.value
