"""The pose estimator (filterpy EKF) on synthetic mocap streams: what it fuses, what it
rejects and why, latency compensation, coasting and recovery."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.flight.estimator import Estimator, EstimatorParams, PoseVerdict
from companion.flight.values import Health, MocapPose

G = 9.80665
LEVEL = (1.0, 0.0, 0.0, 0.0)


def track(est: Estimator, t0: float, t1: float, v=(1.0, 0.5, 0.0), p0=(0.0, 0.0, -1.0),
          rate=120.0, latency=0.0, sigma=0.0, rng=None, seq0=0):
    """Constant-velocity level flight at hover thrust, poses valid `latency` s before they
    are given to the estimator. Returns the last seq."""
    n = int(round((t1 - t0) * rate))
    seq = seq0
    for k in range(n):
        t = t0 + k / rate
        p = np.add(p0, np.multiply(v, t))
        if sigma:
            p = p + rng.normal(0.0, sigma, 3)
        seq += 1
        est.set_thrust(t, 0.8 * G)
        est.add_pose(MocapPose(t, tuple(p), LEVEL, seq, True, 0.0, t + latency))
    return seq


def test_invalid_duplicate_and_out_of_order_poses_are_dropped_and_counted():
    est = Estimator()
    assert est.add_pose(MocapPose(0.0, (0, 0, -1), LEVEL, 1)) == PoseVerdict.FUSED
    assert est.add_pose(MocapPose(0.01, (math.nan, 0, -1), LEVEL, 2)) == PoseVerdict.INVALID
    assert est.add_pose(MocapPose(0.01, (0, 0, -1), (1.5, 0, 0, 0), 3)) == PoseVerdict.INVALID
    assert est.add_pose(MocapPose(0.01, (0, 0, -1), (math.inf, 0, 0, 0), 4)) == PoseVerdict.INVALID
    assert est.add_pose(MocapPose(0.02, (0, 0, -1), LEVEL, 1)) == PoseVerdict.DUPLICATE
    assert est.add_pose(MocapPose(0.03, (0, 0, -1), LEVEL, 6)) == PoseVerdict.FUSED
    assert est.add_pose(MocapPose(0.025, (0, 0, -1), LEVEL, 7)) == PoseVerdict.OUT_OF_ORDER
    assert est.add_pose(MocapPose(0.04, (0, 0, -1), LEVEL, 8, tracking_valid=False)) == \
        PoseVerdict.NOT_TRACKED
    c = est.counts
    assert (c["fused"], c["invalid"], c["duplicate"], c["out_of_order"], c["not_tracked"]) == \
        (2, 3, 1, 1, 1)
    e = est.estimate(0.04)
    assert all(math.isfinite(x) for x in e.position + e.velocity + e.q)


def test_velocity_converges_and_latency_is_compensated():
    rng = np.random.default_rng(3)
    est = Estimator()
    latency = 0.02
    track(est, 0.0, 3.0, latency=latency, sigma=0.001, rng=rng)
    t_now = 3.0 - 1 / 120 + latency  # the control time: the last pose is `latency` old
    e = est.estimate(t_now)
    truth = np.add((0.0, 0.0, -1.0), np.multiply((1.0, 0.5, 0.0), t_now))
    err = np.linalg.norm(np.subtract(e.position, truth))
    naive = np.linalg.norm(np.multiply((1.0, 0.5, 0.0), latency))  # last pose as is
    print(f"position error at the control time {err * 1e3:.2f} mm (last pose: {naive * 1e3:.1f} mm), "
          f"velocity error {np.linalg.norm(np.subtract(e.velocity, (1.0, 0.5, 0.0))) * 1e3:.1f} mm/s")
    assert err < 0.004 and err < naive / 4
    assert np.allclose(e.velocity, (1.0, 0.5, 0.0), atol=0.06)  # 1 mm noise at 120 Hz
    assert e.health is Health.FRESH


def test_a_single_jump_is_gated_as_an_outlier():
    est = Estimator()
    seq = track(est, 0.0, 1.0)
    before = est.estimate(1.0)
    v = est.add_pose(MocapPose(1.0, tuple(np.add(before.position, (1.0, 0.0, 0.0))), LEVEL, seq + 1))
    assert v == PoseVerdict.OUTLIER
    after = est.estimate(1.0)
    assert np.allclose(after.position, before.position, atol=1e-9)
    # The stream goes on and is fused again.
    track(est, 1.0 + 1 / 120, 1.2, seq0=seq + 1)
    assert est.counts["outlier"] == 1 and est.estimate(1.2).health is Health.FRESH


def test_a_persistent_consistent_shift_resets_the_filter():
    """The mocap frame moved by 0.5 m (re-calibrated): after reset_after s the filter
    re-initialises on the new poses instead of rejecting them until it is lost."""
    est = Estimator()
    seq = track(est, 0.0, 1.0)
    track(est, 1.0, 1.3, p0=(0.5, 0.0, -1.0), seq0=seq)
    assert est.counts["reset"] == 1
    e = est.estimate(1.3)
    assert np.allclose(e.position, np.add((0.5, 0.0, -1.0), np.multiply((1.0, 0.5, 0.0), 1.3)),
                       atol=0.02)
    assert np.allclose(e.velocity, (1.0, 0.5, 0.0), atol=0.1)
    assert e.health is Health.FRESH


def test_scattered_outliers_never_reset():
    rng = np.random.default_rng(0)
    est = Estimator()
    seq = track(est, 0.0, 1.0)
    for k in range(60):  # 0.5 s of wild poses
        t = 1.0 + k / 120
        seq += 1
        est.add_pose(MocapPose(t, tuple(rng.uniform(-5, 5, 3)), LEVEL, seq))
    assert est.counts["reset"] == 0 and est.counts["outlier"] >= 55


def test_coasting_grows_the_uncertainty_then_declares_lost():
    p = EstimatorParams()
    est = Estimator(p)
    track(est, 0.0, 1.0)
    fresh = est.estimate(1.0)
    coast = est.estimate(1.0 + p.coast_after + 0.05)
    lost = est.estimate(1.0 + p.lost_after + 0.05)
    assert fresh.health is Health.FRESH
    assert coast.health is Health.COASTING and coast.position_sigma > 3 * fresh.position_sigma
    assert lost.health is Health.LOST
    # Predicted along the last velocity while coasting.
    assert coast.position[0] == pytest.approx(1.0 + p.coast_after + 0.05, abs=0.02)


def test_on_the_ground_idle_thrust_does_not_sink_the_estimate():
    est = Estimator()
    est.set_on_ground(True)
    for k in range(120):
        t = k / 120
        est.set_thrust(t, 0.0)  # disarmed: no thrust
        est.add_pose(MocapPose(t, (0.0, 0.0, 0.0), LEVEL, k + 1))
    e = est.estimate(1.0 + 0.1)  # 100 ms after the last pose
    assert abs(e.position[2]) < 0.005 and abs(e.velocity[2]) < 0.05
