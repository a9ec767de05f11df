"""The estimator's in-place EKF steps against filterpy's own ExtendedKalmanFilter: the
update (Cholesky solve, H as an index, Joseph form) and the gate computed from it, the
covariance prediction with F and Q written entry by entry, and a whole hostile stream
through the estimator with both kinds of filter. Each comparison is also shown to fail
on a perturbed input, so it is not one that passes whatever the numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from companion.flight.estimator import (_EKF, _H_POSE, _H_RATE, Estimator, EstimatorParams,
                                        PoseVerdict)
from companion.flight.values import MocapPose
from fields.rotation import axis_angle_to_quat, hat, quat_multiply, quat_to_matrix

RTOL = 1e-9


def close(a, b, rtol=RTOL) -> bool:
    """Equal to rtol of the larger array's magnitude (entries of P span decades)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and float(np.abs(a - b).max()) <= rtol * float(np.abs(b).max())


def random_covariance(rng) -> np.ndarray:
    """SPD, with the filter's scales: mm-level position, 0.1-1 m/s velocity, mrad to
    0.1 rad attitude, 0.01-1 rad/s rates, correlated."""
    scale = np.concatenate([10.0 ** rng.uniform(-3.5, -1.5, 3), 10.0 ** rng.uniform(-2, 0, 3),
                            10.0 ** rng.uniform(-3, -1, 3), 10.0 ** rng.uniform(-2, 0, 3)])
    A = rng.normal(size=(12, 12))
    C = A @ A.T / 12 + 0.05 * np.eye(12)
    d = np.sqrt(np.diag(C))
    return (C / np.outer(d, d)) * np.outer(scale, scale)


def filterpy_update(P, z, H, R):
    ref = ExtendedKalmanFilter(dim_x=12, dim_z=len(z))
    ref.P = P.copy()
    ref.update(z[:, None], lambda x: H, lambda x: H @ x, R=R)
    return ref


def innovation(rng, P, H, R, d2_target=None):
    """An innovation drawn from S, or scaled to a given Mahalanobis distance."""
    S = H @ P @ H.T + R
    z = np.linalg.cholesky(S) @ rng.normal(size=len(S))
    if d2_target is not None:
        z *= math.sqrt(d2_target / float(z @ np.linalg.solve(S, z)))
    return z


@pytest.mark.parametrize("kind", ["pose", "rate"])
def test_update_is_filterpys_update(kind):
    rng = np.random.default_rng(7 if kind == "pose" else 8)
    est = Estimator()
    m, H = (est._pose, _H_POSE) if kind == "pose" else (est._rate, _H_RATE)
    np.testing.assert_array_equal(m.H, H)  # the selection itself, 0s and 1s: no arithmetic
    gate = est.params.gate_chi2 if kind == "pose" else None
    for _ in range(300):
        P = random_covariance(rng)
        z = innovation(rng, P, H, m.R)
        kf = _EKF(m.R.copy())
        kf.P = P.copy()
        d2, dx = kf.update_selected(z, m, gate)
        ref = filterpy_update(P, z, H, m.R)
        assert dx is not None
        assert close(dx, ref.x.ravel()) and close(kf.P, ref.P)
        assert close(kf.K, ref.K) and close(kf.S, ref.S)
        if gate is not None:
            assert d2 == pytest.approx(float(z @ np.linalg.solve(ref.S, z)), rel=1e-12)
        # The check can fail: filterpy with R off by one part in a million differs.
        off = filterpy_update(P, z, H, m.R * (1 + 1e-6))
        assert not (close(dx, off.x.ravel()) and close(kf.P, off.P))


def test_gate_verdict_is_the_general_solves_and_a_gated_pose_changes_nothing():
    rng = np.random.default_rng(11)
    est = Estimator()
    m, gate = est._pose, est.params.gate_chi2
    fused = gated = 0
    for k in range(400):
        P = random_covariance(rng)
        target = gate * (1 + rng.uniform(-1e-6, 1e-6)) if k % 2 else gate * rng.uniform(0.2, 5)
        z = innovation(rng, P, H=_H_POSE, R=m.R, d2_target=target)
        S = _H_POSE @ P @ _H_POSE.T + m.R
        d2_ref = float(z @ np.linalg.solve(S, z))
        kf = _EKF(m.R.copy())
        kf.P = P.copy()
        d2, dx = kf.update_selected(z, m, gate)
        assert d2 == pytest.approx(d2_ref, rel=1e-12)
        assert (dx is None) == (d2_ref > gate)
        if dx is None:
            gated += 1
            np.testing.assert_array_equal(kf.P, P)  # a gated pose writes nothing: P as it was
        else:
            fused += 1
    assert fused > 100 and gated > 100


def textbook_F_Q(params, q, w, f, dt):
    """F and Q as written out in the model (block by block, numpy products)."""
    I3 = np.eye(3)
    F = np.eye(12)
    F[0:3, 3:6] = I3 * dt
    F[3:6, 6:9] = (f / params.mass) * quat_to_matrix(q) @ hat([0.0, 0.0, 1.0]) * dt
    F[6:9, 6:9] -= hat(w) * dt
    F[6:9, 9:12] = I3 * dt
    qa, qw = params.accel_noise ** 2, params.rate_noise ** 2
    d2, d3 = dt * dt / 2, dt ** 3 / 3
    blk = np.array([[d3, d2], [d2, dt]])
    Q = np.zeros((12, 12))
    Q[0:6, 0:6] = qa * np.kron(blk, I3)
    Q[6:12, 6:12] = qw * np.kron(blk, I3)
    return F, Q


def _moving_filter(rng, params: EstimatorParams) -> tuple[Estimator, np.ndarray]:
    """An estimator just initialised, then turned to a random attitude q (returned) with
    random body rates and velocity."""
    est = Estimator(params)
    est.add_pose(MocapPose(0.0, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0), 1))
    kf = est.kf
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    kf.q, kf.w = tuple(q), tuple(rng.normal(0.0, 2.0, 3))
    kf.v = tuple(rng.normal(0.0, 1.0, 3))
    return est, q


def test_predict_is_filterpys_predict_with_the_models_F_and_Q():
    rng = np.random.default_rng(5)
    params = EstimatorParams()
    for _ in range(300):
        est, q = _moving_filter(rng, params)
        kf = est.kf
        P0 = random_covariance(rng)
        kf.P = P0.copy()
        f, dt = rng.uniform(0.0, 20.0), rng.uniform(1e-4, 0.05)
        est.set_thrust(0.0, f)
        est._predict_to(dt)
        F, Q = textbook_F_Q(params, q, np.array(kf.w), f, dt)
        assert close(kf.F, F) and close(kf.Q, Q)
        ref = ExtendedKalmanFilter(dim_x=12, dim_z=6)
        ref.P, ref.F, ref.Q = P0.copy(), F, Q
        ref.predict()
        assert close(kf.P, ref.P)
        # The check can fail: a Q off by one part in a million.
        ref.P, ref.Q = P0.copy(), Q * (1 + 1e-6)
        ref.predict()
        assert not close(kf.P, ref.P)


class FilterpyEKF(_EKF):
    """The estimator's filter with filterpy's own predict and update (general inverse,
    products with H), and the gate from a general solve."""

    def predict_covariance(self) -> None:
        self.predict()

    def update_selected(self, z, m, gate=None):
        d2 = None
        if gate is not None:
            d2 = float(z @ np.linalg.solve(m.H @ self.P @ m.H.T + m.R, z))
            if d2 > gate:
                return d2, None
        self.update(z[:, None], lambda x: m.H, lambda x: m.H @ x, R=m.R)
        dx = self.x.ravel().tolist()
        self.x = np.zeros((12, 1))
        return d2, dx


class FilterpyEstimator(Estimator):
    _filter = FilterpyEKF


def hostile_stream(seed: int = 3):
    """A flight's inputs in arrival order: on the ground, take-off, turning flight with
    noise, rates and changing thrust; glitches, a re-calibrated mocap frame, duplicates,
    late, invalid and untracked poses, a dropout; then landing."""
    rng = np.random.default_rng(seed)
    events, seq, shift = [], 0, np.zeros(3)
    latency = 0.008
    for k in range(1600):  # 8 s of 200 Hz ticks
        t = k * 0.005
        ground = t < 0.5 or t > 7.5
        events.append(("set_on_ground", (ground,)))
        f = 0.0 if t < 0.3 else 0.8 * 9.80665 * (1 + 0.2 * math.sin(3 * t)) + rng.normal(0, 0.1)
        events.append(("estimate", (t,)))
        events.append(("set_thrust", (t, f)))
        if k % 2 == 0:  # rates at 100 Hz, as they come
            events.append(("add_rates", (t, tuple(np.array([0.3 * math.sin(t), 0.2 * math.cos(2 * t),
                                                             0.5]) + rng.normal(0, 0.02, 3)))))
        if k % 2 == 1 and 4.2 < t < 4.5:
            events.append(("estimate", (t,)))  # asked twice (a control tick after an IMU sample)
        if k % 5 in (0, 2) and not 5.5 < t < 5.9:  # poses at 80 Hz but for a dropout
            seq += 1
            tp = t - latency
            if abs(tp - 3.0) < 1e-9:
                shift = np.array([0.3, 0.0, 0.0])  # the mocap frame moved: reset
            p = np.array([math.sin(0.5 * tp), 0.5 * math.cos(0.3 * tp), -1.0 + 0.1 * tp]) + shift
            p = p + rng.normal(0, 0.001, 3)
            q = quat_multiply(axis_angle_to_quat([0.1 * math.sin(tp), 0.05, 0.5 * tp]),
                              axis_angle_to_quat(rng.normal(0, 0.005, 3)))
            if seq % 37 == 0:
                p = p + [0.5, 0.0, 0.0]  # a glitch: an outlier
            pose = MocapPose(tp, tuple(p), tuple(q), seq, seq % 53 != 0, 0.0, t)
            if seq % 41 == 0:
                pose = MocapPose(tp, (math.nan, 0.0, 0.0), tuple(q), seq)
            events.append(("add_pose", (pose,)))
            if seq % 29 == 0:
                events.append(("add_pose", (pose,)))  # duplicate
            if seq % 31 == 0:
                events.append(("add_pose", (MocapPose(tp - 0.02, tuple(p), tuple(q), seq + 1000),)))
    return events


def replay(est: Estimator, events) -> list:
    out = []
    for name, args in events:
        r = getattr(est, name)(*args)
        if name == "estimate":
            out.append((r.position + r.velocity + r.q + r.body_rates + (r.position_sigma, r.age),
                        r.health))
        elif name in ("add_pose", "add_rates"):
            out.append(r)
    return out


def same_outputs(a: list, b: list) -> bool:
    for x, y in zip(a, b, strict=True):
        if isinstance(x, tuple):
            if x[1] != y[1] or not np.allclose(x[0], y[0], rtol=RTOL, atol=RTOL):
                return False
        elif x != y:
            return False
    return True


def test_a_hostile_stream_gives_what_filterpys_own_steps_give():
    events = hostile_stream()
    fast, ref = Estimator(), FilterpyEstimator()
    a, b = replay(fast, events), replay(ref, events)
    c = fast.counts
    assert c["fused"] > 400 and c["rates"] > 700
    for k in ("outlier", "reset", "duplicate", "out_of_order", "invalid", "not_tracked"):
        assert c[k] > 0, k
    assert c == ref.counts
    assert same_outputs(a, b)
    assert close(fast.kf.P, ref.kf.P)
    # The check can fail: the same stream with a mocap noise off by one part in a million.
    off = FilterpyEstimator(EstimatorParams(sigma_position=0.002 * (1 + 1e-6)))
    assert not same_outputs(a, replay(off, events))


def test_a_repeated_estimate_is_the_same_and_any_input_renews_it():
    est = Estimator()
    est.add_pose(MocapPose(0.0, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0), 1))
    est.set_thrust(0.0, 9.0)
    e1 = est.estimate(0.02)
    assert est.estimate(0.02) is e1  # the same estimate kept, not computed again
    est.set_thrust(0.01, 5.0)  # a command inside the predicted span changes the estimate
    e2 = est.estimate(0.02)
    assert e2 is not e1 and e2.velocity[2] > e1.velocity[2]
    est.set_on_ground(True)
    assert est.estimate(0.02).velocity == (0.0, 0.0, 0.0)
    assert est.add_rates(0.015, (0.0, 0.0, 1.0))
    assert est.estimate(0.02).body_rates == (0.0, 0.0, 1.0)
    assert est.add_pose(MocapPose(0.018, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0), 2)) == \
        PoseVerdict.FUSED
    assert est.estimate(0.02).age == pytest.approx(0.002)


@pytest.mark.parametrize("kind", ["pose", "rate"])
def test_the_covariance_update_is_josephs_for_any_gain(kind):
    """Joseph's form stays a covariance whatever the gain's rounding; the short form
    ``(I - K H) P`` agrees with it only at the optimal gain."""
    rng = np.random.default_rng(13)
    est = Estimator()
    m = est._pose if kind == "pose" else est._rate
    for _ in range(200):
        P = random_covariance(rng)
        K = rng.normal(size=(12, len(m.R))) * rng.uniform(0.01, 1.0)
        I_KH = np.eye(12) - K @ m.H
        assert close(m.joseph(P, K), I_KH @ P @ I_KH.T + K @ m.R @ K.T)
        assert not close(m.joseph(P, K), I_KH @ P)


def test_numpy_scalar_inputs_give_the_float_estimates_of_float_inputs():
    """A wind estimate's components are numpy scalars: the estimator keeps drag and the
    external acceleration as floats, so its state and estimates stay plain floats (the
    per-tick arithmetic is several times slower on numpy scalars) with the same values."""
    events = hostile_stream(seed=5)
    plain, scalars = Estimator(), Estimator()
    out_plain, out_scalars = [], []
    for k, (name, args) in enumerate(events):
        ext = (0.05 * math.sin(0.01 * k), -0.03)
        plain.drag, plain.external = 0.3, ext
        scalars.drag, scalars.external = np.float64(0.3), tuple(np.float64(x) for x in ext)
        out_plain += replay(plain, [(name, args)])
        out_scalars += replay(scalars, [(name, args)])
    assert out_plain == out_scalars  # the same code twice (the scalars made floats): to the bit
    assert type(scalars.drag) is float
    assert all(type(x) is float for x in scalars.external)
    e = scalars.estimate(8.0)
    values = e.position + e.velocity + e.q + e.body_rates
    assert all(type(x) is float for x in values), {type(x) for x in values}
    # The check can fail: a different external acceleration gives different estimates.
    other = Estimator()
    other.external = (0.05, -0.03)
    assert replay(other, events) != out_plain


@pytest.mark.parametrize("kind", ["pose", "rate"])
def test_an_update_with_a_broken_covariance_falls_back_to_the_general_solve(kind):
    """S not positive definite (a P that is no covariance): the Cholesky solve fails and
    the update is filterpy's, with its general inverse."""
    rng = np.random.default_rng(17)
    est = Estimator()
    m, H = (est._pose, _H_POSE) if kind == "pose" else (est._rate, _H_RATE)
    for _ in range(50):
        P = -random_covariance(rng)  # H P H^T + R negative definite
        z = rng.normal(0.0, 0.01, len(m.R))
        kf = _EKF(m.R.copy())
        kf.P = P.copy()
        _, dx = kf.update_selected(z, m)
        ref = filterpy_update(P, z, H, m.R)
        assert np.any(np.linalg.eigvalsh(ref.S) <= 0)
        assert close(dx, ref.x.ravel(), rtol=1e-7) and close(kf.P, ref.P, rtol=1e-7)
        off = filterpy_update(P, z * (1 + 1e-3), H, m.R)
        assert not close(dx, off.x.ravel(), rtol=1e-7)


def test_the_covariance_steps_once_over_thrust_changes_with_their_mean():
    """Between two measurements the commanded thrust changes at each control tick: the
    nominal steps through each constant-thrust piece, the covariance takes one step over
    the interval, with the textbook F and Q of the mean thrust at the interval's start
    (the same impulse). Fails on the thrust of either piece alone."""
    rng = np.random.default_rng(7)
    params = EstimatorParams()
    for _ in range(100):
        est, q = _moving_filter(rng, params)
        kf = est.kf
        p, v, qq, w = kf.p, kf.v, kf.q, kf.w
        f1, f2, dt = rng.uniform(0.0, 20.0), rng.uniform(0.0, 20.0), rng.uniform(1e-3, 0.05)
        est.set_thrust(0.0, f1)
        est.set_thrust(dt / 3, f2)
        est._predict_to(dt)
        F, Q = textbook_F_Q(params, q, np.array(w), (f1 + 2 * f2) / 3, dt)
        assert close(kf.F, F) and close(kf.Q, Q)
        assert not close(kf.F, textbook_F_Q(params, q, np.array(w), f1, dt)[0])
        assert not close(kf.F, textbook_F_Q(params, q, np.array(w), f2, dt)[0])
        p, v, qq = est._propagate(p, v, qq, w, [(dt / 3, f1)])
        p, v, qq = est._propagate(p, v, qq, w, [(dt - dt / 3, f2)])
        # The same code twice: the same compiled step on the same pieces and floats, to the bit.
        assert (kf.p, kf.v, kf.q) == (p, v, qq)


def textbook_step(params, p, v, q, w, f, dt, drag, external, on_ground):
    """One constant-thrust step of the motion model, in vectors: the thrust along body
    z, the rotor drag on the velocity across it, the external horizontal acceleration;
    the ground holds a vehicle whose thrust is below its weight, a lifting one rises
    vertically; the attitude turns by the rates held over dt."""
    b3 = quat_to_matrix(np.asarray(q))[:, 2]
    v = np.asarray(v, dtype=float)
    a = np.array([0.0, 0.0, params.g]) - f / params.mass * b3
    a -= drag * (v - b3 * (b3 @ v))
    a[:2] += external
    if on_ground:
        if a[2] >= 0.0:
            v, a = np.zeros(3), np.zeros(3)
        else:
            a[:2] = 0.0
    p = np.asarray(p) + v * dt + 0.5 * a * dt * dt
    q = quat_multiply(np.asarray(q), axis_angle_to_quat(np.asarray(w) * dt))
    return p, v + a * dt, q / np.linalg.norm(q)


@pytest.mark.parametrize("on_ground", [False, True])
def test_the_nominal_steps_through_each_piece_as_the_motion_model(on_ground):
    """The compiled nominal propagation against the model written in vectors, piece by
    piece, over random states, drags, winds and thrusts above and below the weight
    (on the ground both the held and the lifting case); pieces of no length are skipped.
    Fails with the drag, the wind or the ground's contact left out of the reference."""
    rng = np.random.default_rng(21 + on_ground)
    params = EstimatorParams()
    held = lifting = 0
    for _ in range(300):
        est, q = _moving_filter(rng, params)
        est.drag, est.external = rng.uniform(0.0, 0.6), tuple(rng.normal(0.0, 0.5, 2))
        est.set_on_ground(on_ground)
        kf = est.kf
        pieces = [(float(rng.uniform(1e-4, 0.01)), float(rng.uniform(0.0, 16.0)))
                  for _ in range(3)] + [(0.0, 99.0)]
        p, v, qq = est._propagate(kf.p, kf.v, kf.q, kf.w, pieces)
        rp, rv, rq = kf.p, kf.v, kf.q
        for dt, f in pieces[:3]:
            rp, rv, rq = textbook_step(params, rp, rv, rq, kf.w, f, dt, est.drag,
                                       est.external, on_ground)
            if on_ground:
                held += bool(np.all(rv == 0.0))
                lifting += bool(rv[2] < 0.0)
        assert np.allclose(p, rp, rtol=0, atol=1e-12) and np.allclose(v, rv, rtol=0, atol=1e-12)
        assert np.allclose(qq, rq, rtol=0, atol=1e-12)
        assert all(type(x) is float for x in p + v + qq)
        # The check can fail: the reference without the drag and the wind.
        dp, dv, _ = textbook_step(params, kf.p, kf.v, kf.q, kf.w, pieces[0][1], pieces[0][0],
                                  0.0, (0.0, 0.0), on_ground)
        fp, fv, _ = est._propagate(kf.p, kf.v, kf.q, kf.w, pieces[:1])
        assert not (np.allclose(fp, dp, rtol=0, atol=1e-12) and np.allclose(fv, dv, rtol=0, atol=1e-12)) \
            or (on_ground and np.all(dv == 0.0))
        if on_ground:  # and the reference without the ground's contact
            ap, av, _ = textbook_step(params, kf.p, kf.v, kf.q, kf.w, pieces[0][1],
                                      pieces[0][0], est.drag, est.external, False)
            assert not (np.allclose(fp, ap, rtol=0, atol=1e-12) and np.allclose(fv, av, rtol=0, atol=1e-12))
    if on_ground:
        assert held > 50 and lifting > 50



def test_the_compiled_steps_refuse_arrays_of_the_wrong_shape_and_a_singular_S():
    """The compiled arithmetic reads raw buffers: a wrong size or type, an index beyond
    the state, a non-contiguous array or a singular S is an error, not a read out of
    bounds or a silent result; the same call with proper arrays works."""
    from companion.flight import _kalman

    P, F, Q, out = np.eye(12), np.eye(12), np.zeros((12, 12)), np.empty((12, 12))
    R, z, S, K = np.eye(3) * 1e-4, np.array([0.01, 0.0, 0.0]), np.empty((3, 3)), np.empty((12, 3))
    idx = bytes((9, 10, 11))
    _kalman.predict(P, F, Q, out)
    # Exact, fused or not: F P F^T + Q of identities and zeros multiplies by 0 and 1 and adds 0.
    np.testing.assert_array_equal(out, P)
    d2, dx = _kalman.update(P, idx, R, z, math.inf, out, S, K)
    assert dx[9] == pytest.approx(0.01 / (1 + 1e-4)) and d2 == pytest.approx(1e-4 / (1 + 1e-4))
    with pytest.raises(ValueError, match="doubles"):
        _kalman.predict(P, F, np.zeros((12, 11)), out)
    with pytest.raises(ValueError, match="doubles"):
        _kalman.update(P, idx, np.eye(2), z, math.inf, out, S, K)
    with pytest.raises(ValueError, match="beyond"):
        _kalman.update(P, bytes((9, 10, 12)), R, z, math.inf, out, S, K)
    with pytest.raises(TypeError, match="float64"):
        _kalman.predict(P, F, np.zeros((12, 12), dtype=np.int64), out)
    with pytest.raises(ValueError, match="contiguous"):
        _kalman.predict(np.eye(24)[::2, ::2], F, Q, out)
    with pytest.raises(ArithmeticError, match="singular"):
        _kalman.update(np.zeros((12, 12)), idx, np.zeros((3, 3)), z, math.inf, out, S, K)
