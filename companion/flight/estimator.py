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
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from companion.flight import _kalman
from companion.flight.values import Estimate, Health, MocapPose
from fields.flatness import G0

__all__ = ["EstimatorParams", "Estimator", "PoseVerdict"]

# Both measurements observe states directly: a pose the position and attitude error, the
# autopilot's rates the body rates. The filter indexes P with them (P H^T is P[:, idx])
# instead of multiplying by H.
_POSE_IDX = (0, 1, 2, 6, 7, 8)
_RATE_IDX = (9, 10, 11)
_H_POSE = np.eye(12)[list(_POSE_IDX)]
_H_RATE = np.eye(12)[list(_RATE_IDX)]


_INF = math.inf
# math's functions bound once: the per-tick float code calls them dozens of times.
_sqrt, _cos, _sin, _atan2 = math.sqrt, math.cos, math.sin, math.atan2
_isfinite = math.isfinite


class _Selection:
    """A measurement of states themselves: ``H = I[idx]`` and noise R, with the buffers
    its update writes (the innovation z, S and the gain K) allocated once."""

    def __init__(self, idx, R: np.ndarray) -> None:
        m = len(idx)
        self.idx = np.asarray(idx)
        self.idx_bytes = bytes(idx)  # as the compiled update takes them
        self.R = np.ascontiguousarray(R, dtype=float)
        self.H = np.eye(12)[self.idx]
        self.z = np.zeros(m)
        self.S = np.zeros((m, m))
        self.K = np.zeros((12, m))
        # Packed as doubles into the buffer: numpy's conversion of a tuple of floats
        # costs three times as much.
        self._pack_z = struct.Struct(f"{m}d").pack_into

    def set_innovation(self, *z: float) -> np.ndarray:
        """Write the innovation z (floats) where the update reads it; returns it."""
        self._pack_z(self.z, 0, *z)
        return self.z

    def joseph(self, P: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``(I - K H) P (I - K H)^T + K R K^T``, for any gain K (a new array)."""
        out = np.empty((12, 12))
        _kalman.joseph(P, self.idx_bytes, self.R, np.ascontiguousarray(K, dtype=float), out)
        return out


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
    """filterpy's EKF with the nonlinear propagation of the nominal state.

    The nominal state (p, v, q, w) is kept as tuples of floats: the per-tick prediction
    works on them, and numpy's per-call cost would dominate on 3-vectors. The error
    state ``x`` is zero outside an update (it is injected into the nominal and reset).
    :meth:`predict_covariance` and :meth:`update_selected` are filterpy's ``predict`` and
    ``update`` for this filter, their arithmetic compiled (companion/flight/_kalman.c):
    ``F`` and ``Q`` are written entry by entry into preallocated arrays, an update's
    ``S`` is solved by Cholesky, and ``H`` (which only selects states) becomes indexing.
    They leave ``x``, ``P``, ``F``, ``Q``, ``R``, ``S``, ``K`` and ``y`` as filterpy would
    (``S``, ``K`` and ``y`` are the measurement's buffers, rewritten by its next update),
    but not its prior/posterior snapshots. Both replace ``P`` by a new array, never write into
    it: :meth:`Estimator.estimate` keys a cached variance on the array.
    """

    def __init__(self, R: np.ndarray | None = None) -> None:
        super().__init__(dim_x=12, dim_z=6)
        self.p = (0.0, 0.0, 0.0)
        self.v = (0.0, 0.0, 0.0)
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.w = (0.0, 0.0, 0.0)
        if R is not None:
            self.R = R  # the pose noise, built once
        # Written in place by Estimator._predict_covariance: only the entries that change.
        self.F, self.Q = np.eye(12), np.zeros((12, 12))

    def predict_covariance(self) -> None:
        """``P = F P F^T + Q`` (filterpy's predict; the error state is zero)."""
        P = np.empty((12, 12))
        _kalman.predict(self.P, self.F, self.Q, P)
        self.P = P

    def update_selected(self, z: np.ndarray, m: _Selection, gate: float | None = None):
        """filterpy's update for the measurement m (``H = I[idx]``), with its Joseph-form
        covariance ``P = (I - K H) P (I - K H)^T + K R K^T``.

        Returns ``(d2, dx)``: with a gate, the innovation's squared Mahalanobis distance
        ``z^T S^-1 z`` (None without), and the error-state correction ``K z`` as a list,
        or None (and no change) when ``d2 > gate``. The gain and the distance come from
        one factorisation of S (Cholesky; a general elimination if S is not positive
        definite: a broken P) and one solve with both right-hand sides.
        """
        if z is not m.z:
            m.z[:] = z
        P = np.empty((12, 12))
        d2, dx = _kalman.update(self.P, m.idx_bytes, m.R, m.z, _INF if gate is None else gate,
                                P, m.S, m.K)
        self.S = m.S
        if dx is None:
            return d2, None
        self.P, self.K, self.y = P, m.K, m.z
        return (None if gate is None else d2), dx


class Estimator:
    """Pure estimator: feed it poses, rates and thrust commands with their times."""

    _filter = _EKF  # the filter class (a test swaps in filterpy's own update and predict)

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self.params = pz = params or EstimatorParams()
        self.kf: _EKF | None = None
        self.t = -math.inf  # filter time (newest fused measurement)
        self.last_pose_t = -math.inf
        self.last_seq: int | None = None
        self.thrust_n = pz.mass * pz.g  # hover until told otherwise
        self._thrust_log: deque[tuple[float, float]] = deque(maxlen=256)
        self._rates: deque[tuple[float, tuple]] = deque(maxlen=256)  # not yet fused
        self._rejected: deque[tuple[float, tuple]] = deque(maxlen=64)  # consecutive outliers
        self.on_ground = False
        # Rotor drag (1/s, body x-y; companion.flight.drag): in the motion model, or a
        # vehicle tilted against its drag would be predicted to speed up, and the
        # velocity estimate run ahead of the truth by as much as the mocap lets it
        # (measured: 7 mm inside the limit cycle at 1.4 m/s with 0.37 1/s). Known input:
        # its 0.2 % per tick on the velocity Jacobian is left out of F.
        self._drag = 0.0
        # The horizontal external acceleration (m/s^2, NED x y; companion.flight.wind),
        # for the same reason: a vehicle leaning into the wind is not speeding up.
        self._external = (0.0, 0.0)
        self.counts = {k: 0 for k in ("fused", "duplicate", "out_of_order", "invalid",
                                      "not_tracked", "outlier", "reset", "rates")}
        # The two measurements (H, R and the arrays of their update), built once.
        self._pose = _Selection(_POSE_IDX, np.diag([pz.sigma_position ** 2] * 3 +
                                                   [pz.sigma_attitude ** 2] * 3))
        self._rate = _Selection(_RATE_IDX, np.eye(3) * pz.sigma_rate ** 2)
        self._mass, self._g = pz.mass, pz.g
        self._qa, self._qw = pz.accel_noise ** 2, pz.rate_noise ** 2
        self._last: Estimate | None = None  # the latest estimate, until an input changes
        self._var_of, self._var = None, 0.0  # the largest position variance, and its P

    # -- inputs ------------------------------------------------------------------------
    # Drag and external acceleration are stored as plain floats: a numpy scalar here
    # (a wind estimate's components are) would make every prediction's arithmetic, and
    # the nominal state it writes, numpy's -- several times slower, the same values.
    @property
    def drag(self) -> float:
        """Rotor drag coefficient (1/s) on the body x-y velocity."""
        return self._drag

    @drag.setter
    def drag(self, c: float) -> None:
        self._drag = float(c)
        self._last = None  # a prediction under the old value is stale

    @property
    def external(self) -> tuple[float, float]:
        """Horizontal external acceleration (m/s^2, NED x, y)."""
        return self._external

    @external.setter
    def external(self, a) -> None:
        ax, ay = a
        self._external = (float(ax), float(ay))
        self._last = None

    def set_thrust(self, t: float, thrust_n: float) -> None:
        """The collective thrust (N) commanded from time t on (commands in time order)."""
        if _isfinite(thrust_n):
            self._last = None
            self._thrust_log.append((t, float(thrust_n)))

    def add_pose(self, pose: MocapPose) -> str:
        """Fuse one mocap pose; returns a :class:`PoseVerdict` value."""
        pz = self.params
        if not pose.tracking_valid:
            return self._count(PoseVerdict.NOT_TRACKED)
        x, y, z = pose.position
        x, y, z = float(x), float(y), float(z)
        qw, qx, qy, qz = pose.q
        qw, qx, qy, qz = float(qw), float(qx), float(qy), float(qz)
        n = _sqrt(qw * qw + qx * qx + qy * qy + qz * qz)  # NaN or inf for such parts
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)
                and _isfinite(pose.t) and abs(n - 1.0) <= pz.max_quat_norm_error):
            return self._count(PoseVerdict.INVALID)  # NaN, inf, or a denormalised q
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        if self.last_seq is not None and pose.seq == self.last_seq:
            return self._count(PoseVerdict.DUPLICATE)
        if pose.t <= self.last_pose_t or pose.t < self.t:
            return self._count(PoseVerdict.OUT_OF_ORDER)
        self._last = None
        if self.kf is None:
            self._initialise(pose.t, (x, y, z), (qw, qx, qy, qz))
            self.last_seq = pose.seq
            return self._count(PoseVerdict.FUSED)
        self._fuse_rates_until(pose.t)
        self._predict_to(pose.t)
        kf = self.kf
        # Innovation (the error state is zero): position, and Log(q_hat^-1 q_m).
        aw, ax, ay, az = kf.q
        ew = aw * qw + ax * qx + ay * qy + az * qz
        ex = aw * qx - ax * qw - ay * qz + az * qy
        ey = aw * qy + ax * qz - ay * qw - az * qx
        ez = aw * qz - ax * qy + ay * qx - az * qw
        m = _sqrt(ew * ew + ex * ex + ey * ey + ez * ez)
        if ew < 0:
            m = -m  # the shorter way round
        ew, ex, ey, ez = ew / m, ex / m, ey / m, ez / m
        s = _sqrt(ex * ex + ey * ey + ez * ez)
        k = 2.0 * _atan2(s, ew) / s if s > 1e-12 else 2.0
        p0, p1, p2 = kf.p
        pose_m = self._pose
        innovation = pose_m.set_innovation(x - p0, y - p1, z - p2, ex * k, ey * k, ez * k)
        _, dx = kf.update_selected(innovation, pose_m, pz.gate_chi2)
        if dx is None:
            return self._outlier(pose, (x, y, z), (qw, qx, qy, qz))
        self._rejected.clear()
        self._inject(dx)
        self.last_pose_t = pose.t
        self.last_seq = pose.seq
        return self._count(PoseVerdict.FUSED)

    def _outlier(self, pose: MocapPose, p: tuple, q: tuple) -> str:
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
        v = tuple((a - b) / span for a, b in zip(p, first_p))
        self._rejected.clear()
        self._initialise(pose.t, p, q)
        self.kf.v = v
        self.last_seq = pose.seq
        return self._count(PoseVerdict.RESET)

    def set_on_ground(self, on_ground: bool) -> None:
        """The autopilot's landed state: on the ground the ground holds the vehicle, so
        the thrust model must not predict it sinking (or sliding) below idle thrust."""
        on_ground = bool(on_ground)
        if on_ground != self.on_ground:
            self._last = None
            self.on_ground = on_ground

    def add_rates(self, t: float, rates) -> bool:
        """Queue autopilot-measured body rates (rad/s, FRD) valid at time t.

        Rates arrive with almost no latency, poses with the mocap's; fusing a rate
        sample at once would move the filter past the exposure time of the poses still
        in flight and drop them as out of order. So rates wait in time order and are
        fused just before the first pose later than them, or once they are older than
        ``rate_hold`` (a mocap dropout must not starve the filter of them)."""
        wx, wy, wz = rates
        w = (float(wx), float(wy), float(wz))
        if (self.kf is None or not (_isfinite(w[0]) and _isfinite(w[1])
                                    and _isfinite(w[2])) or t <= self.t):
            return False
        if self._rates and t <= self._rates[-1][0]:
            return False  # out of order, or the sample already queued
        self._last = None
        self._rates.append((t, w))
        self._fuse_rates_until(t - self.params.rate_hold)
        return True

    def _fuse_rates_until(self, t: float) -> None:
        rates = self._rates
        while rates and rates[0][0] <= t:
            ts, (wx, wy, wz) = rates.popleft()
            self._predict_to(ts)
            kf = self.kf
            w0, w1, w2 = kf.w
            rate_m = self._rate
            innovation = rate_m.set_innovation(wx - w0, wy - w1, wz - w2)
            _, dx = kf.update_selected(innovation, rate_m)
            self._inject(dx)
            self.counts["rates"] += 1

    # -- outputs -----------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate:
        """The state predicted to time t (no change to the filter)."""
        last = self._last
        if last is not None and last.t == t:
            return last  # asked again before any input: the same (immutable) estimate
        pz = self.params
        if self.kf is None:
            return Estimate(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), Health.LOST, math.inf, math.inf)
        kf = self.kf
        p, v, q = kf.p, kf.v, kf.q
        # Forward through the queued rate samples: the newest is the best rate for now.
        w = self._rates[-1][1] if self._rates else kf.w
        t0 = self.t
        if t > t0:
            p, v, q = self._propagate(p, v, q, w, self._segments(t0, t))
        age = t - self.last_pose_t
        P = kf.P
        if P is not self._var_of:  # P is replaced, never changed in place, by the filter
            self._var_of = P
            self._var = max(P.item(0, 0), P.item(1, 1), P.item(2, 2))
        var = self._var
        ahead = t - t0 if t > t0 else 0.0
        sigma = _sqrt(var + self._qa * ahead ** 3 / 3.0)
        if age <= pz.coast_after:
            health = Health.FRESH
        elif age <= pz.lost_after and sigma <= pz.lost_sigma:
            health = Health.COASTING
        else:
            health = Health.LOST
        self._last = e = Estimate(t, p, v, q, w, health, sigma, age)
        return e

    # -- internals ---------------------------------------------------------------------
    def _count(self, verdict: str) -> str:
        self.counts[verdict] += 1
        return verdict

    def _initialise(self, t: float, p: tuple, q: tuple) -> None:
        pz = self.params
        kf = self._filter(self._pose.R.copy())
        kf.p, kf.q = tuple(p), tuple(q)
        kf.P = np.diag([pz.sigma_position ** 2] * 3 + [0.5 ** 2] * 3 +
                       [pz.sigma_attitude ** 2] * 3 + [0.5 ** 2] * 3)
        self.kf = kf
        self.t = t
        self.last_pose_t = t

    def _segments(self, t0: float, t1: float) -> list[tuple[float, float]]:
        """(dt, thrust) pieces of [t0, t1] over which the commanded thrust is constant."""
        out = []
        f, a = self.thrust_n, t0
        for ts, value in self._thrust_log:  # in time order
            if ts <= t0:
                f = value
            elif ts < t1:
                out.append((ts - a, f))
                f, a = value, ts
            else:
                break
        out.append((t1 - a, f))
        return out

    def _propagate(self, p, v, q, w, segments) -> tuple:
        """The nominal state (p, v, q; body rates w held) stepped through the
        (dt, thrust) pieces of constant thrust: ``p' = v``, ``v' = g e3 - (f/m) R(q) e3``
        less the rotor drag on the body x-y velocity, plus the external horizontal
        acceleration; on the ground, thrust below the weight neither sinks nor slides
        the vehicle (the contact holds it; a wrong position is the poses' to fix) and
        lifting off is vertical only; ``q' = q (x) [0, w]/2`` exactly over each piece.
        Compiled (_kalman.c): it runs several times a tick."""
        ex, ey = self._external
        return _kalman.propagate(p, v, q, w, segments, self._mass, self._g, self._drag,
                                 ex, ey, self.on_ground)

    def _predict_to(self, t: float) -> None:
        """Advance the filter to time t: the nominal by constant-thrust steps, the
        covariance in one step over the whole interval, under its mean thrust (the same
        impulse, so the same first-order F), from the nominal at its start. Control ticks
        change the thrust once or twice between two measurements; a covariance step per
        change made a pose's fusion 9-20 % dearer (medians 85.7-103.6 against 78.3-82.5 us:
        one flight's inputs replayed on both, call by call in turn), and the one step
        tracks the limit cycle to the same tenth of a millimetre in lockstep."""
        t0 = self.t
        if t > t0:
            kf = self.kf
            segments = self._segments(t0, t)
            T = t - t0
            impulse = 0.0
            for dt, f in segments:
                impulse += f * dt
            self._predict_covariance(kf, T, impulse / T)
            kf.p, kf.v, kf.q = self._propagate(kf.p, kf.v, kf.q, kf.w, segments)
            self.t = t
        log = self._thrust_log
        while len(log) > 1 and log[1][0] <= self.t:
            self.thrust_n = log.popleft()[1]

    def _predict_covariance(self, kf: _EKF, dt: float, f: float) -> None:
        """The covariance over dt under thrust f: ``P = F P F^T + Q``. F = I + dp/dv = dt I,
        dv/dtheta = (f/m) R hat(e3) dt (columns R[:, 1], -R[:, 0] and 0), dtheta/dtheta =
        I - hat(w) dt and dtheta/dw = dt I, with R = R(q) of the nominal now; white
        acceleration / rate-change noise integrated over dt in Q (position and attitude
        pick up the dt^3/3 terms, the cross terms dt^2/2)."""
        _kalman.model(kf.F, kf.Q, kf.q, kf.w, f / self._mass * dt, dt, self._qa, self._qw)
        kf.predict_covariance()  # P = F P F^T + Q (the error state stays zero)

    def _inject(self, dx: list) -> None:
        """Move the error-state correction into the nominal (the error state stays zero)."""
        kf = self.kf
        dp0, dp1, dp2, dv0, dv1, dv2, x, y, z, dw0, dw1, dw2 = dx
        p0, p1, p2 = kf.p
        v0, v1, v2 = kf.v
        kf.p = (p0 + dp0, p1 + dp1, p2 + dp2)
        kf.v = (v0 + dv0, v1 + dv1, v2 + dv2)
        # q (x) Exp(dtheta), renormalised.
        angle = _sqrt(x * x + y * y + z * z)
        k = _sin(0.5 * angle) / angle if angle > 1e-8 else 0.5 - angle * angle / 48.0
        bw, bx, by, bz = _cos(0.5 * angle), x * k, y * k, z * k
        aw, ax, ay, az = kf.q
        nw = aw * bw - ax * bx - ay * by - az * bz
        nx = aw * bx + ax * bw + ay * bz - az * by
        ny = aw * by - ax * bz + ay * bw + az * bx
        nz = aw * bz + ax * by - ay * bx + az * bw
        n = _sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        kf.q = (nw / n, nx / n, ny / n, nz / n)
        w0, w1, w2 = kf.w
        kf.w = (w0 + dw0, w1 + dw1, w2 + dw2)
