"""Inner loops of the emulated flight stack: attitude -> body rate -> torque -> motors.

Structure as in PX4 (``src/modules/mc_att_control/AttitudeControl/AttitudeControl.cpp``,
``src/lib/rate_control/rate_control.cpp``, ``src/modules/control_allocator``) and in
ArduPilot's ``AC_AttitudeControl::input_quaternion`` + rate PIDs:

* attitude: quaternion error with reduced-attitude (thrust-axis) priority and yaw
  weighting (PX4 MC_YAW_WEIGHT), proportional gains, rate feed-forward, rate limits;
* rate: PID with feed-forward on the body-rate error; the output is an angular
  acceleration (rad/s^2) turned into torque through the airframe inertia, so the
  configured gain *is* the rate-loop bandwidth (rad/s) whatever the airframe;
* mixer: X-quad allocation, thrust priority on saturation (collective first, then
  roll/pitch, then yaw), idle thrust while armed, and the inverse of the motor thrust
  curve (PX4 THR_MDL_FAC) so that normalized thrust is linear in force.

Hot-path code is scalar (see physics.py for why); the quaternion algebra written inline
here is checked against fields.rotation in the tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .airframe import AirframeConfig

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class RateGains:
    """Body-rate PID per axis (roll, pitch, yaw), output in rad/s^2 of angular acceleration.

    p: 1/s (the loop bandwidth); i: 1/s^2; d: s x 1/s (times the measured angular
    acceleration, PX4's D on measurement); ff: 1/s (times the rate setpoint, PX4
    MC_*RATE_FF); int_limit: rad/s^2; dterm_cutoff_hz: low-pass of the D term."""

    p: Vec3 = (22.0, 22.0, 12.0)
    i: Vec3 = (30.0, 30.0, 10.0)
    d: Vec3 = (0.0, 0.0, 0.0)
    ff: Vec3 = (0.0, 0.0, 0.0)
    int_limit: Vec3 = (20.0, 20.0, 10.0)
    dterm_cutoff_hz: float = 30.0
    # Setpoints beyond this are clipped (PX4's largest MC_*RATE_MAX is 1800 deg/s), so a
    # wild offboard value saturates the vehicle instead of the arithmetic.
    max_rate: float = math.radians(1800.0)


class AttitudeController:
    """PX4 AttitudeControl::update, scalar. Gains in 1/s, rate limits in rad/s."""

    def __init__(self, gains: Vec3 = (6.5, 6.5, 2.8), yaw_weight: float = 0.4,
                 rate_limits: Vec3 = (math.radians(220), math.radians(220), math.radians(200))):
        self.set_gains(gains, yaw_weight)
        self.rate_limits = rate_limits

    def set_gains(self, gains: Vec3, yaw_weight: float) -> None:
        # PX4 AttitudeControl::setProportionalGain: the yaw gain is rescaled by the yaw
        # weight, which is applied to the yaw part of the error instead.
        self.yaw_w = min(1.0, max(0.0, yaw_weight))
        kz = gains[2] / self.yaw_w if self.yaw_w > 1e-4 else gains[2]
        self.gains = (gains[0], gains[1], kz)

    def update(self, q: Quat, qd: Quat, ff: Vec3 = (0.0, 0.0, 0.0)) -> Vec3:
        """Body-rate setpoint (rad/s, FRD) to bring attitude q to qd (both body-to-NED);
        ff is added as body-rate feed-forward before limiting."""
        qw, qx, qy, qz = q
        dw, dx, dy, dz = qd
        # Body z axes in NED (third columns of R).
        ex, ey, ez = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)
        fx, fy, fz = 2 * (dx * dz + dw * dy), 2 * (dy * dz - dw * dx), 1 - 2 * (dx * dx + dy * dy)
        # Shortest rotation taking e_z onto e_z_d (world frame), then applied to q: the
        # "reduced" setpoint that only corrects the thrust axis.
        cx, cy, cz = ey * fz - ez * fy, ez * fx - ex * fz, ex * fy - ey * fx
        dot = ex * fx + ey * fy + ez * fz
        rw = dot + 1.0  # |e_z| = |e_z_d| = 1
        n = math.sqrt(rw * rw + cx * cx + cy * cy + cz * cz)
        if n < 1e-6 or abs(cx / n) > 1 - 1e-5 or abs(cy / n) > 1 - 1e-5:
            # Thrust axis flipped by ~180 deg: no unique shortest arc; use the full setpoint.
            rw, rx, ry, rz = dw, dx, dy, dz
        else:
            aw, ax, ay, az = rw / n, cx / n, cy / n, cz / n
            rw = aw * qw - ax * qx - ay * qy - az * qz
            rx = aw * qx + ax * qw + ay * qz - az * qy
            ry = aw * qy - ax * qz + ay * qw + az * qx
            rz = aw * qz + ax * qy - ay * qx + az * qw
        # q_mix = qd_red^-1 * qd: the remaining (yaw) rotation, scaled by the yaw weight.
        mw = rw * dw + rx * dx + ry * dy + rz * dz
        mz = rw * dz - rx * dy + ry * dx - rz * dw
        if mw < 0:
            mw, mz = -mw, -mz
        mw = 1.0 if mw > 1.0 else mw
        mz = 1.0 if mz > 1.0 else -1.0 if mz < -1.0 else mz
        yw, yz = math.cos(self.yaw_w * math.acos(mw)), math.sin(self.yaw_w * math.asin(mz))
        tw, tx, ty, tz = (rw * yw - rz * yz, rx * yw + ry * yz, ry * yw - rx * yz,
                          rz * yw + rw * yz)
        # qe = q^-1 * qd_mixed; error vector 2 * sign(w) * imag.
        ew = qw * tw + qx * tx + qy * ty + qz * tz
        e1 = qw * tx - qx * tw - qy * tz + qz * ty
        e2 = qw * ty + qx * tz - qy * tw - qz * tx
        e3 = qw * tz - qx * ty + qy * tx - qz * tw
        s = 2.0 if ew >= 0 else -2.0
        kx, ky, kz = self.gains
        lx, ly, lz = self.rate_limits
        px, py, pz = kx * s * e1 + ff[0], ky * s * e2 + ff[1], kz * s * e3 + ff[2]
        return (lx if px > lx else -lx if px < -lx else px,
                ly if py > ly else -ly if py < -ly else py,
                lz if pz > lz else -lz if pz < -lz else pz)


class RateController:
    """Body-rate PID with feed-forward; output angular acceleration demand (rad/s^2, FRD)."""

    def __init__(self, gains: RateGains | None = None) -> None:
        self.gains = gains or RateGains()
        self.reset()

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._prev = None
        self._dfilt = [0.0, 0.0, 0.0]

    def update(self, rates: Vec3, setpoint: Vec3, dt: float, integrate: bool) -> Vec3:
        """integrate=False freezes the integrator (on the ground, or saturated motors)."""
        g = self.gains
        out = [0.0, 0.0, 0.0]
        prev = self._prev
        alpha = dt / (dt + 1.0 / (2 * math.pi * g.dterm_cutoff_hz))
        m = g.max_rate
        for i in range(3):
            sp = setpoint[i]
            sp = m if sp > m else -m if sp < -m else sp
            err = sp - rates[i]
            if integrate:
                lim = g.int_limit[i]
                v = self.integral[i] + g.i[i] * err * dt
                self.integral[i] = lim if v > lim else -lim if v < -lim else v
            deriv = 0.0
            if g.d[i] and prev is not None:
                # D on measurement (PX4: -D * angular acceleration), low-passed.
                self._dfilt[i] += alpha * ((rates[i] - prev[i]) / dt - self._dfilt[i])
                deriv = self._dfilt[i]
            out[i] = g.p[i] * err + self.integral[i] - g.d[i] * deriv + g.ff[i] * sp
        self._prev = rates
        return out[0], out[1], out[2]


class Mixer:
    """X-quad control allocation with thrust-priority desaturation.

    Inputs: collective normalized thrust (fraction of 4 x max motor thrust) and a body
    torque demand (N m). Output: per-motor commands in [0, 1] through the inverse of the
    configured thrust curve. ``saturated`` tells whether the torque demand was cut.
    """

    def __init__(self, cfg: AirframeConfig, thrust_curve: float, idle: float = 0.05) -> None:
        layout = np.array(cfg.motor_layout, dtype=float)
        # Effectiveness: rows (F, tau_x, tau_y, tau_z) per unit motor thrust (N).
        b = np.vstack([np.ones(4), -layout[:, 1], layout[:, 0], layout[:, 2] * cfg.drag_torque_coeff])
        pinv = np.linalg.pinv(b) / cfg.motor_thrust_max  # torque (N m) -> motor fraction
        self._alloc = tuple(tuple(float(v) for v in row[1:]) for row in pinv)
        self.thrust_curve = thrust_curve
        self.idle = idle
        self.saturated = False

    def mix(self, thrust: float, torque: Vec3, armed: bool) -> tuple[float, float, float, float]:
        if not armed:
            self.saturated = False
            return (0.0, 0.0, 0.0, 0.0)
        lo = self.idle
        u = min(1.0, max(lo, thrust))
        tx, ty, tz = torque
        (a1, b1, c1), (a2, b2, c2), (a3, b3, c3), (a4, b4, c4) = self._alloc
        rp = (a1 * tx + b1 * ty, a2 * tx + b2 * ty, a3 * tx + b3 * ty, a4 * tx + b4 * ty)
        # Roll/pitch get the room left around the collective, scaled down together.
        k = _room(1.0, rp, (u, u, u, u), lo)
        n = (u + k * rp[0], u + k * rp[1], u + k * rp[2], u + k * rp[3])
        # Yaw is last: only what still fits.
        yw = (c1 * tz, c2 * tz, c3 * tz, c4 * tz)
        ky = max(0.0, _room(1.0, yw, n, lo))
        self.saturated = k < 1.0 or ky < 1.0
        c = self.thrust_curve
        out = [ni + ky * d for ni, d in zip(n, yw)]  # within [idle, 1] by construction
        if c > 1e-6:
            # Invert thrust fraction = (1 - c) x + c x^2 (PX4 THR_MDL_FAC).
            b, r = 1.0 - c, 0.5 / c
            out = [(math.sqrt(b * b + 4.0 * c * v) - b) * r for v in out]
        return out[0], out[1], out[2], out[3]


def _room(k: float, delta, base, lo: float) -> float:
    """Largest scale <= k of delta keeping every base + scale * delta within [lo, 1]."""
    for d, b in zip(delta, base):
        if d > 1e-12:
            if (1.0 - b) < k * d:
                k = (1.0 - b) / d
        elif d < -1e-12:
            if (lo - b) > k * d:
                k = (lo - b) / d
    return k
