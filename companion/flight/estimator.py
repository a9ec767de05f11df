"""Pose estimator: an error-state extended Kalman filter (filterpy) fusing mocap poses.

Model (NED, FRD; textbook names x, P, F, Q, H, R as in filterpy):

* nominal state: position p, velocity v, attitude quaternion q (body-to-NED), body
  rates w; the filter state ``x = [dp, dv, dtheta, dw]`` (12) is the error of the
  nominal, with dtheta a body-frame rotation vector (multiplicative attitude error,
  injected into q and reset after every update, so the covariance stays 12x12 and
  never sees the quaternion's unit-norm constraint);
* process: ``p' = v``, ``v' = g e3 - (f/m) R(q) e3`` -- driven by the commanded
  collective thrust f along the current attitude, so the model is nonlinear in q --,
  ``q' = q (x) [0, w]/2``, ``w' = noise``; white acceleration and rate-change noise;
* measurements: mocap pose ``[p, Log(q_hat^-1 q_m)]`` (6) and, when the autopilot
  streams them, measured body rates ``w`` (3).

Latency: a mocap pose is valid at its exposure time (arrival minus the configured
latency). The filter runs at the time of the newest fused measurement; an estimate for
the control time is the filter state propagated forward through the thrust commands
sent since (:meth:`Estimator.estimate`), so mocap latency is compensated without
rewinding the filter. Poses older than the filter time are out of order and dropped,
repeated frame numbers are duplicates and dropped, non-finite values and quaternions far
from unit norm are rejected, and a pose whose innovation fails the chi-square gate is
an outlier. Between poses the covariance grows, so after a long dropout a real jump is
accepted again once it fits the grown uncertainty.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from companion.flight.values import Estimate, Health, MocapPose
from fields.flatness import G0
from fields.rotation import axis_angle_to_quat, hat, quat_multiply, quat_to_matrix, quat_to_rotvec

__all__ = ["EstimatorParams", "Estimator", "PoseVerdict"]

_H_POSE = np.hstack([np.eye(6), np.zeros((6, 6))])
_H_POSE[3:6, 0:6] = 0.0
_H_POSE[3:6, 6:9] = np.eye(3)
_H_RATE = np.hstack([np.zeros((3, 9)), np.eye(3)])
_I3, _I12 = np.eye(3), np.eye(12)
_HAT_E3 = hat([0.0, 0.0, 1.0])


def _block(*pairs) -> np.ndarray:
    """12x12 with identity 3x3 blocks at the given (row block, column block) pairs."""
    m = np.zeros((12, 12))
    for i, j in pairs:
        m[3 * i:3 * i + 3, 3 * j:3 * j + 3] = _I3
    return m


# Process-noise structure: position/velocity from white acceleration, attitude/rate
# from white rate change (blocks 0 p, 1 v, 2 attitude, 3 rate).
_Q_PP, _Q_PV, _Q_VV = _block((0, 0)), _block((0, 1), (1, 0)), _block((1, 1))
_Q_AA, _Q_AW, _Q_WW = _block((2, 2)), _block((2, 3), (3, 2)), _block((3, 3))


@dataclass(frozen=True)
class EstimatorParams:
    mass: float = 0.8  # kg
    g: float = G0
    sigma_position: float = 0.002  # m
    sigma_attitude: float = 0.01  # rad
    sigma_rate: float = 0.02  # rad/s, autopilot-reported body rates
    accel_noise: float = 0.5  # m/s^2/sqrt(Hz)
    rate_noise: float = 5.0  # rad/s^2/sqrt(Hz)
    gate_chi2: float = 22.5  # 6 dof, 99.9 %
    coast_after: float = 0.15  # s
    lost_after: float = 0.5  # s
    lost_sigma: float = 0.25  # m
    max_quat_norm_error: float = 0.1  # |q| outside 1 +/- this: not a rotation
    rate_hold: float = 0.1  # s: body-rate samples wait this long for older poses
    reset_after: float = 0.1  # s of consecutive, mutually consistent outliers: re-initialise
    max_jump_speed: float = 10.0  # m/s: consecutive outliers further apart are scattered


class PoseVerdict:
    FUSED = "fused"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    INVALID = "invalid"
    NOT_TRACKED = "not_tracked"
    OUTLIER = "outlier"
    RESET = "reset"  # a run of consistent outliers: the filter was re-initialised on them


class _EKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear propagation of the nominal state."""

    def __init__(self) -> None:
        super().__init__(dim_x=12, dim_z=6)
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.w = np.zeros(3)


class Estimator:
    """Pure estimator: feed it poses, rates and thrust commands with their times."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self.params = params or EstimatorParams()
        self.kf: _EKF | None = None
        self.t = -math.inf  # filter time (newest fused measurement)
        self.last_pose_t = -math.inf
        self.last_seq: int | None = None
        self.thrust_n = self.params.mass * self.params.g  # hover until told otherwise
        self._thrust_log: deque[tuple[float, float]] = deque(maxlen=256)
        self._rates: deque[tuple[float, np.ndarray]] = deque(maxlen=256)  # not yet fused
        self._rejected: deque[tuple[float, np.ndarray]] = deque(maxlen=64)  # consecutive outliers
        self.on_ground = False
        self.counts = {k: 0 for k in ("fused", "duplicate", "out_of_order", "invalid",
                                      "not_tracked", "outlier", "reset", "rates")}

    # -- inputs ------------------------------------------------------------------------
    def set_thrust(self, t: float, thrust_n: float) -> None:
        """The collective thrust (N) commanded from time t on."""
        if math.isfinite(thrust_n):
            self._thrust_log.append((t, thrust_n))

    def add_pose(self, pose: MocapPose) -> str:
        """Fuse one mocap pose; returns a :class:`PoseVerdict` value."""
        pz = self.params
        if not pose.tracking_valid:
            return self._count(PoseVerdict.NOT_TRACKED)
        p = np.asarray(pose.position, dtype=float)
        q = np.asarray(pose.q, dtype=float)
        n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else math.nan
        if not (np.all(np.isfinite(p)) and math.isfinite(pose.t)
                and abs(n - 1.0) <= pz.max_quat_norm_error):
            return self._count(PoseVerdict.INVALID)  # NaN, inf, or a denormalised q
        q = q / n
        if self.last_seq is not None and pose.seq == self.last_seq:
            return self._count(PoseVerdict.DUPLICATE)
        if pose.t <= self.last_pose_t or pose.t < self.t:
            return self._count(PoseVerdict.OUT_OF_ORDER)
        if self.kf is None:
            self._initialise(pose.t, p, q)
            self.last_seq = pose.seq
            return self._count(PoseVerdict.FUSED)
        self._fuse_rates_until(pose.t)
        self._predict_to(pose.t)
        kf = self.kf
        dtheta = quat_to_rotvec(quat_multiply(kf.q * [1, -1, -1, -1], q))
        z = np.concatenate([p - kf.p, dtheta])  # innovation (the error state is zero)
        R = np.diag([pz.sigma_position ** 2] * 3 + [pz.sigma_attitude ** 2] * 3)
        S = _H_POSE @ kf.P @ _H_POSE.T + R
        d2 = float(z @ np.linalg.solve(S, z))
        if d2 > pz.gate_chi2:
            return self._outlier(pose, p, q)
        self._rejected.clear()
        kf.x[:] = 0.0
        kf.update(z[:, None], lambda x: _H_POSE, lambda x: _H_POSE @ x, R=R)
        self._inject()
        self.last_pose_t = pose.t
        self.last_seq = pose.seq
        return self._count(PoseVerdict.FUSED)

    def _outlier(self, pose: MocapPose, p: np.ndarray, q: np.ndarray) -> str:
        """A gated pose. One is a glitch; a run of them lasting ``reset_after`` s that
        agree with each other means the filter, not the mocap, is wrong (an unmodelled
        force, a thrust model far off): re-initialise on the poses, as EKF2 resets on
        external vision after its innovation test has failed for a while."""
        self._rejected.append((pose.t, p))
        first_t, first_p = self._rejected[0]
        if pose.t - first_t < self.params.reset_after or len(self._rejected) < 3:
            return self._count(PoseVerdict.OUTLIER)
        span = pose.t - first_t
        steps = np.linalg.norm(np.diff([x for _, x in self._rejected], axis=0), axis=1)
        if steps.max() > self.params.max_jump_speed * span:  # scattered: keep rejecting
            return self._count(PoseVerdict.OUTLIER)
        v = (p - first_p) / span
        self._rejected.clear()
        self._initialise(pose.t, p, q)
        self.kf.v = v
        self.last_seq = pose.seq
        return self._count(PoseVerdict.RESET)

    def set_on_ground(self, on_ground: bool) -> None:
        """The autopilot's landed state: on the ground the ground holds the vehicle, so
        the thrust model must not predict it sinking (or sliding) below idle thrust."""
        self.on_ground = bool(on_ground)

    def add_rates(self, t: float, rates) -> bool:
        """Queue autopilot-measured body rates (rad/s, FRD) valid at time t.

        Rates arrive with almost no latency, poses with the mocap's; fusing a rate
        sample at once would move the filter past the exposure time of the poses still
        in flight and drop them as out of order. So rates wait in time order and are
        fused just before the first pose later than them, or once they are older than
        ``rate_hold`` (a mocap dropout must not starve the filter of them)."""
        w = np.asarray(rates, dtype=float)
        if self.kf is None or not np.all(np.isfinite(w)) or t <= self.t:
            return False
        if self._rates and t <= self._rates[-1][0]:
            return False  # out of order, or the sample already queued
        self._rates.append((t, w))
        self._fuse_rates_until(t - self.params.rate_hold)
        return True

    def _fuse_rates_until(self, t: float) -> None:
        while self._rates and self._rates[0][0] <= t:
            ts, w = self._rates.popleft()
            self._predict_to(ts)
            kf = self.kf
            kf.x[:] = 0.0
            kf.update((w - kf.w)[:, None], lambda x: _H_RATE, lambda x: _H_RATE @ x,
                      R=np.eye(3) * self.params.sigma_rate ** 2)
            self._inject()
            self.counts["rates"] += 1

    # -- outputs -----------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate:
        """The state predicted to time t (no change to the filter)."""
        pz = self.params
        if self.kf is None:
            return Estimate(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), Health.LOST, math.inf, math.inf)
        kf = self.kf
        p, v, q = tuple(kf.p.tolist()), tuple(kf.v.tolist()), tuple(kf.q.tolist())
        # Forward through the queued rate samples: the newest is the best rate for now.
        w = tuple((self._rates[-1][1] if self._rates else kf.w).tolist())
        for dt, f in self._segments(self.t, t):
            if dt > 0:
                p, v, q = self._step(p, v, q, w, f, dt)
        age = t - self.last_pose_t
        var = float(max(kf.P[0, 0], kf.P[1, 1], kf.P[2, 2]))
        ahead = max(t - self.t, 0.0)
        sigma = math.sqrt(var + (pz.accel_noise ** 2) * ahead ** 3 / 3.0)
        if age <= pz.coast_after:
            health = Health.FRESH
        elif age <= pz.lost_after and sigma <= pz.lost_sigma:
            health = Health.COASTING
        else:
            health = Health.LOST
        return Estimate(t, p, v, q, w, health, sigma, age)

    # -- internals ---------------------------------------------------------------------
    def _count(self, verdict: str) -> str:
        self.counts[verdict] += 1
        return verdict

    def _initialise(self, t: float, p: np.ndarray, q: np.ndarray) -> None:
        pz = self.params
        kf = _EKF()
        kf.p, kf.q = p.copy(), q.copy()
        kf.P = np.diag([pz.sigma_position ** 2] * 3 + [0.5 ** 2] * 3 +
                       [pz.sigma_attitude ** 2] * 3 + [0.5 ** 2] * 3)
        self.kf = kf
        self.t = t
        self.last_pose_t = t

    def _thrust_at(self, t: float) -> float:
        f = self.thrust_n
        for ts, value in self._thrust_log:
            if ts <= t:
                f = value
            else:
                break
        return f

    def _segments(self, t0: float, t1: float):
        """(dt, thrust) pieces of [t0, t1] over which the commanded thrust is constant."""
        cuts = [t0] + [ts for ts, _ in self._thrust_log if t0 < ts < t1] + [t1]
        for a, b in zip(cuts[:-1], cuts[1:]):
            yield b - a, self._thrust_at(a)

    def _step(self, p, v, q, w, f: float, dt: float) -> tuple:
        """One constant-thrust step of the nominal state, on plain float tuples (the
        per-tick prediction; numpy's per-call cost would dominate on 3-vectors)."""
        qw, qx, qy, qz = q
        k = f / self.params.mass
        a0, a1 = -k * 2 * (qx * qz + qw * qy), -k * 2 * (qy * qz - qw * qx)
        a2 = self.params.g - k * (1 - 2 * (qx * qx + qy * qy))
        if self.on_ground and a2 >= 0.0:
            # Thrust below the weight on the ground: the contact holds the vehicle (normal
            # force and friction), no fall, no slide; a wrong position is the poses' to fix.
            v, a0, a1, a2 = (0.0, 0.0, 0.0), 0.0, 0.0, 0.0
        elif self.on_ground:
            a0, a1 = 0.0, 0.0  # lifting off: vertical only until it leaves the ground
        h = 0.5 * dt * dt
        p = (p[0] + v[0] * dt + a0 * h, p[1] + v[1] * dt + a1 * h, p[2] + v[2] * dt + a2 * h)
        v = (v[0] + a0 * dt, v[1] + a1 * dt, v[2] + a2 * dt)
        # q (x) exp(w dt / 2), renormalised.
        rx, ry, rz = w[0] * dt, w[1] * dt, w[2] * dt
        ang = math.sqrt(rx * rx + ry * ry + rz * rz)
        c, sn = (math.cos(ang / 2), math.sin(ang / 2) / ang) if ang > 1e-12 else (1.0, 0.5)
        dw, dx, dy, dz = c, rx * sn, ry * sn, rz * sn
        nw = qw * dw - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * dw + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * dw + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * dw
        n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        return p, v, (nw / n, nx / n, ny / n, nz / n)

    def _predict_to(self, t: float) -> None:
        """Advance the filter (nominal and covariance) to time t."""
        kf, pz = self.kf, self.params
        qa, qw = pz.accel_noise ** 2, pz.rate_noise ** 2
        for dt, f in self._segments(self.t, t):
            if dt <= 0:
                continue
            R = quat_to_matrix(kf.q)
            p, v, q_new = self._step(tuple(kf.p.tolist()), tuple(kf.v.tolist()),
                                     tuple(kf.q.tolist()), tuple(kf.w.tolist()), f, dt)
            kf.p[:], kf.v[:] = p, v
            F = _I12.copy()
            F[0:3, 3:6] = _I3 * dt
            F[3:6, 6:9] = (f / pz.mass) * R @ _HAT_E3 * dt
            F[6:9, 6:9] -= hat(kf.w) * dt
            F[6:9, 9:12] = _I3 * dt
            # White acceleration / rate-change noise integrated over dt (position and
            # attitude pick up the dt^3/3 terms).
            d2, d3 = dt * dt / 2, dt ** 3 / 3
            Q = (qa * d3) * _Q_PP + (qa * d2) * _Q_PV + (qa * dt) * _Q_VV + \
                (qw * d3) * _Q_AA + (qw * d2) * _Q_AW + (qw * dt) * _Q_WW
            kf.F, kf.Q = F, Q
            kf.x[:] = 0.0
            kf.predict()  # P = F P F^T + Q (the error state stays zero)
            kf.q = np.array(q_new)
        self.t = max(self.t, t)
        while len(self._thrust_log) > 1 and self._thrust_log[1][0] <= self.t:
            self.thrust_n = self._thrust_log.popleft()[1]

    def _inject(self) -> None:
        """Move the updated error state into the nominal and reset it."""
        kf = self.kf
        dx = np.asarray(kf.x).ravel()
        kf.p += dx[0:3]
        kf.v += dx[3:6]
        kf.q = quat_multiply(kf.q, axis_angle_to_quat(dx[6:9]))
        kf.q /= np.linalg.norm(kf.q)
        kf.w += dx[9:12]
        kf.x[:] = 0.0
