"""The emulated flight controller's inertial sensing: an IMU and the attitude filter that
its inner loops and its telemetry run on (never the physics' truth).

IMU, body FRD, sampled once per inner-loop step (``CoreConfig.control_rate_hz``):

    gyro  = w + b + n_g            b: turn-on bias + random walk (rad/s)
    accel = R^T (a - g e3) + n_a   specific force (m/s^2), a the kinematic acceleration

with w, R and a the truth. The white noise of one sample is the noise density times
sqrt(rate / 2), the band up to the sample rate's Nyquist frequency. The filter integrates
the gyro as a delta-angle IMU delivers it (the truth's rotation over the sample interval,
plus the same bias and noise), so its integration adds no error of its own; the rate
loop and the telemetry get the rate at the sample instant.

Attitude filter: the nonlinear complementary filter of Mahony, Hamel and Pflimlin
(IEEE TAC 2008) in the form of PX4's ``attitude_estimator_q``
(``src/modules/attitude_estimator_q``), at the inner-loop rate:

    q-     = q (x) exp((gyro_da - bias) dt / 2)                          (to the sample's time)
    corr   = k_acc (f_meas x f_pred) + k_hdg (psi_ref - psi) R^T e3     (rad/s, body, at q-)
    bias  -= k_bias corr dt,  |bias_i| <= bias_max                      (ATT_BIAS_MAX)
    w_est  = gyro - bias                                                (rate loop, telemetry)
    q      = q- (x) exp(corr dt / 2)

f_pred = R_est^T (a_ned - g e3) is the specific force the estimate expects, with a_ned
the motion acceleration from the vision-aided velocity (PX4 ATT_ACC_COMP); psi_ref is the
heading of the last fused external-vision pose (ATT_EXT_HDG_M = 2, motion capture). The
gains default faster than attitude_estimator_q's (ATT_W_ACC 0.2, ATT_W_EXT_HDG 0.1,
ATT_W_GYRO_BIAS 0.1), as a vision-aided EKF2 converges in seconds: tilt and its bias
critically damped at 0.5 rad/s, heading at 0.35 rad/s with damping 0.7. As in EKF2, the
heading is fused at the time the autopilot believes it was measured (arrival minus
EKF2_EV_DELAY / VISO_DELAY_MS): carried to now by the gyro's own heading change since.

Scalar Python floats throughout (see physics.py for why): this runs 250 times per
simulated second.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_DEG = math.pi / 180.0
_G0 = 9.80665  # m/s^2 per g (datasheet units)


@dataclass(frozen=True)
class ImuConfig:
    """Gyro and accelerometer errors, per axis, body FRD.

    gyro_noise_density: rad/s/sqrt(Hz); default a Bosch BMI088's 0.014 deg/s/sqrt(Hz)
        (datasheet BST-BMI088-DS001, rate noise density), the IMU of many flight
        controllers (Pixhawk 6X, CubeOrange), about 5x an ICM-42688-P's 0.0028.
    accel_noise_density: m/s^2/sqrt(Hz); default the BMI088's 175 ug/sqrt(Hz) (vibration,
        which dominates on a real airframe, is not modelled).
    gyro_bias_std: rad/s, 1 sigma of the turn-on bias left after calibration ("a few
        mrad/s"); gyro_bias: that bias itself (rad/s, FRD) or None to draw it from the
        vehicle's seeded stream.
    gyro_bias_walk: rad/s/sqrt(s), the bias's random walk (thermal drift): about
        1.5 mrad/s per minute of flight at the default.
    """

    gyro_noise_density: float = 0.014 * _DEG
    accel_noise_density: float = 175e-6 * _G0
    gyro_bias_std: float = 0.003
    gyro_bias_walk: float = 2e-4
    gyro_bias: Vec3 | None = None

    def __post_init__(self) -> None:
        if min(self.gyro_noise_density, self.accel_noise_density, self.gyro_bias_std,
               self.gyro_bias_walk) < 0:
            raise ValueError("imu: noise densities, bias std and bias walk must be >= 0")

    @classmethod
    def perfect(cls) -> "ImuConfig":
        """No noise, no bias: the filter then follows the truth (tests of other effects)."""
        return cls(0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class FilterGains:
    """Complementary-filter gains: accel and heading in 1/s (rad/s of correction per rad
    of error), bias in 1/s (bias rate per rad/s of correction), bias_max in rad/s."""

    accel: float = 1.0
    heading: float = 0.5
    bias: float = 0.25
    bias_max: float = 0.05  # PX4 ATT_BIAS_MAX default


class Ahrs:
    """IMU + attitude filter of one emulated flight controller.

    After :meth:`update`: ``q`` (estimated attitude, body-to-NED), ``rates`` (estimated
    body rates, rad/s FRD), ``bias`` (estimated gyro bias, rad/s), ``gyro`` / ``accel``
    (the raw sample, rad/s and m/s^2 FRD) and ``t`` (its time, s); ``true_bias`` is the
    sensor's actual bias (truth, for tests and figures only).
    """

    __slots__ = ("cfg", "gains", "rng", "q", "rates", "bias", "gyro", "accel", "t",
                 "true_bias", "_gs", "_as", "_walk", "_prev_q", "_np", "_buf", "_psi", "_psi_hist")

    def __init__(self, cfg: ImuConfig, gains: FilterGains, rng: random.Random, rate_hz: float,
                 q: Quat, t: float = 0.0) -> None:
        self.cfg, self.gains, self.rng = cfg, gains, rng
        half_band = math.sqrt(0.5 * rate_hz)
        self._gs = cfg.gyro_noise_density * half_band
        self._as = cfg.accel_noise_density * half_band
        self._walk = cfg.gyro_bias_walk * math.sqrt(1.0 / rate_hz)  # per nominal sample
        if cfg.gyro_bias is not None:
            self.true_bias = tuple(float(v) for v in cfg.gyro_bias)
        else:
            s = cfg.gyro_bias_std
            self.true_bias = (rng.gauss(0.0, s), rng.gauss(0.0, s), rng.gauss(0.0, s))
        # The per-sample draws come in batches from a generator seeded off the vehicle's
        # stream: a Python-level gauss() costs about 0.5 us, nine of them half as much
        # again as the filter's own arithmetic.
        self._np = np.random.default_rng(rng.getrandbits(64))
        self._buf: list = []
        # The gyro's own heading change (rad, about NED z, no corrections) per sample over
        # the last ~0.5 s: a heading measured in the past is carried to now with it, as a
        # delayed-state fusion does.
        self._psi = 0.0
        self._psi_hist: deque = deque(maxlen=int(0.5 * rate_hz) + 1)
        self.rates = (0.0, 0.0, 0.0)
        self.bias = (0.0, 0.0, 0.0)
        self.gyro = self.true_bias
        self.accel = (0.0, 0.0, -_G0)
        self.t = t
        self.align(q)

    def align(self, q: Quat) -> None:
        """Start the estimate at attitude q (boot alignment, or after the vehicle was
        placed by a scenario); the bias estimate is kept."""
        self.q = tuple(float(v) for v in q)
        self._prev_q = self.q

    def update(self, t: float, dt: float, q_true: Quat, w_true: Vec3, a_ned: Vec3,
               gravity: float, a_motion: Vec3 | None, yaw_ref: float | None,
               yaw_ref_t: float = math.nan) -> None:
        """Sample the IMU at time t (s) from the truth (q_true body-to-NED, w_true rad/s
        FRD, a_ned kinematic acceleration m/s^2 NED) and run one filter step of dt s.

        a_motion: the motion acceleration (NED, m/s^2) the filter subtracts from the
        specific force, or None without a velocity estimate (the accelerometer is then
        taken for gravity alone). yaw_ref: heading (rad) of the external vision, or None;
        yaw_ref_t: the time (s) it was measured at, as the autopilot believes it (arrival
        minus its configured vision delay); nan: now."""
        k = self.gains
        buf = self._buf
        if not buf:
            # Reversed so that pop() hands them out in the generator's order.
            buf.extend(self._np.standard_normal(9 * 256)[::-1].tolist())
        pop = buf.pop
        # -- the sensor ---------------------------------------------------------------
        bx, by, bz = self.true_bias
        s = self._walk
        if s:
            bx, by, bz = bx + s * pop(), by + s * pop(), bz + s * pop()
            self.true_bias = (bx, by, bz)
        else:
            pop(), pop(), pop()
        gs, as_ = self._gs, self._as
        nx, ny, nz = gs * pop(), gs * pop(), gs * pop()
        self.gyro = (w_true[0] + bx + nx, w_true[1] + by + ny, w_true[2] + bz + nz)
        # Delta angle over the sample interval: the truth's rotation from the last sample.
        pw, px, py, pz = self._prev_q
        qw, qx, qy, qz = q_true
        dw = pw * qw + px * qx + py * qy + pz * qz
        dx = pw * qx - px * qw - py * qz + pz * qy
        dy = pw * qy + px * qz - py * qw - pz * qx
        dz = pw * qz - px * qy + py * qx - pz * qw
        if dw < 0.0:
            dw, dx, dy, dz = -dw, -dx, -dy, -dz
        sn = math.sqrt(dx * dx + dy * dy + dz * dz)
        f = 2.0 * math.atan2(sn, dw) / (sn * dt) if sn > 1e-12 else 2.0 / dt
        gx, gy, gz = dx * f + bx + nx, dy * f + by + ny, dz * f + bz + nz
        self._prev_q = q_true
        # Specific force in the body frame, R^T (a - g e3), plus noise.
        fx, fy, fz = a_ned[0], a_ned[1], a_ned[2] - gravity
        mx, my, mz = _rotate_to_body(qw, qx, qy, qz, fx, fy, fz)
        mx, my, mz = mx + as_ * pop(), my + as_ * pop(), mz + as_ * pop()
        self.accel = (mx, my, mz)
        self.t = t
        # -- the filter ---------------------------------------------------------------
        # Propagate to the sample's time first, so that the measurement is compared with
        # the estimate of the same instant (not with the one a sample earlier).
        ebx, eby, ebz = self.bias
        ew, ex, ey, ez = self.q
        rx, ry, rz = gx - ebx, gy - eby, gz - ebz
        self._psi += (2.0 * (ex * ez - ew * ey) * rx + 2.0 * (ey * ez + ew * ex) * ry
                      + (1.0 - 2.0 * (ex * ex + ey * ey)) * rz) * dt
        hist = self._psi_hist
        hist.append(self._psi)
        ew, ex, ey, ez = _exp_step(ew, ex, ey, ez, rx, ry, rz, dt)
        cx = cy = cz = 0.0
        am = a_motion or (0.0, 0.0, 0.0)
        px_, py_, pz_ = _rotate_to_body(ew, ex, ey, ez, am[0], am[1], am[2] - gravity)
        nm = math.sqrt(mx * mx + my * my + mz * mz)
        npred = math.sqrt(px_ * px_ + py_ * py_ + pz_ * pz_)
        if nm > 1.0 and npred > 1.0 and k.accel:
            # Measured x predicted direction: the rotation that brings the prediction onto
            # the measurement, as seen in the body frame.
            ux, uy, uz = mx / nm, my / nm, mz / nm
            vx, vy, vz = px_ / npred, py_ / npred, pz_ / npred
            ka = k.accel
            cx, cy, cz = (ka * (uy * vz - uz * vy), ka * (uz * vx - ux * vz),
                          ka * (ux * vy - uy * vx))
        if yaw_ref is not None and k.heading:
            yaw = math.atan2(2.0 * (ew * ez + ex * ey), 1.0 - 2.0 * (ey * ey + ez * ez))
            back = int((t - yaw_ref_t) / dt + 0.5) if yaw_ref_t == yaw_ref_t else 0
            if back > 0:
                yaw_ref += self._psi - hist[max(0, len(hist) - 1 - back)]
            e = math.remainder(yaw_ref - yaw, 2.0 * math.pi) * k.heading
            # About NED z, in body axes: the third row of R.
            cx += e * 2.0 * (ex * ez - ew * ey)
            cy += e * 2.0 * (ey * ez + ew * ex)
            cz += e * (1.0 - 2.0 * (ex * ex + ey * ey))
        kb, lim = k.bias * dt, k.bias_max
        v = ebx - kb * cx
        ebx = lim if v > lim else -lim if v < -lim else v
        v = eby - kb * cy
        eby = lim if v > lim else -lim if v < -lim else v
        v = ebz - kb * cz
        ebz = lim if v > lim else -lim if v < -lim else v
        self.bias = (ebx, eby, ebz)
        g = self.gyro
        self.rates = (g[0] - ebx, g[1] - eby, g[2] - ebz)
        # The correction, a small rotation (corr dt, well under a milliradian): first order.
        h = 0.5 * dt
        cx, cy, cz = cx * h, cy * h, cz * h
        w = ew - ex * cx - ey * cy - ez * cz
        x = ex + ew * cx + ey * cz - ez * cy
        y = ey - ex * cz + ew * cy + ez * cx
        z = ez + ex * cy - ey * cx + ew * cz
        m = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w * m, x * m, y * m, z * m)

    def error_angle(self, q_true: Quat) -> float:
        """Angle (rad) between the estimated and the true attitude."""
        ew, ex, ey, ez = self.q
        qw, qx, qy, qz = q_true
        d = abs(ew * qw + ex * qx + ey * qy + ez * qz)
        return 2.0 * math.acos(min(1.0, d))


def _rotate_to_body(qw: float, qx: float, qy: float, qz: float,
                    x: float, y: float, z: float) -> Vec3:
    """R(q)^T v: a NED vector in body axes."""
    return ((1 - 2 * (qy * qy + qz * qz)) * x + 2 * (qx * qy + qw * qz) * y + 2 * (qx * qz - qw * qy) * z,
            2 * (qx * qy - qw * qz) * x + (1 - 2 * (qx * qx + qz * qz)) * y + 2 * (qy * qz + qw * qx) * z,
            2 * (qx * qz + qw * qy) * x + 2 * (qy * qz - qw * qx) * y + (1 - 2 * (qx * qx + qy * qy)) * z)


def _exp_step(qw: float, qx: float, qy: float, qz: float,
              wx: float, wy: float, wz: float, h: float) -> Quat:
    """q (x) exp([0, w] h / 2), renormalised (the filter's floats drift otherwise)."""
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    a = 0.5 * n * h
    if a < 1e-9:
        c, s = 1.0, 0.5 * h
    else:
        c, s = math.cos(a), math.sin(a) / n
    ex, ey, ez = wx * s, wy * s, wz * s
    w = qw * c - qx * ex - qy * ey - qz * ez
    x = qw * ex + qx * c + qy * ez - qz * ey
    y = qw * ey - qx * ez + qy * c + qz * ex
    z = qw * ez + qx * ey - qy * ex + qz * c
    m = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * m, x * m, y * m, z * m)
