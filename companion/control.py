"""SE(3) geometric tracking control (Lee, Leok & McClamroch 2010; Mellinger & Kumar 2011)
in NED, with the flatness feed-forward, producing SET_ATTITUDE_TARGET setpoints.

Per tick, from the estimate and the reference (fields.flatness):

1. commanded acceleration ``a_c = a_ref - kx e_x - kv e_v - ki int(e_x) + c v_ref,xy``
   (a_ref only with feed-forward; the last term compensates rotor drag, companion.drag);
2. thrust vector ``F = m (g e3 - a_c)`` (the force the rotors must give along -b3, since
   ``m a = m g e3 - f R e3``), saturated with the vertical axis first: F_z is clamped to
   the thrust range, then the horizontal part shrinks to respect the tilt limit and the
   thrust ceiling (altitude is kept before position);
3. desired attitude: ``b3_d = F / |F|`` with the reference yaw, Z-Y-X as in the
   transform (``b1_d`` along ``y_c x b3_d``);
4. collective thrust ``f = F . b3`` (the current body axis, as Lee et al.), mapped to a
   normalized command through the thrust model and the (estimated) hover thrust;
5. body rates: the rate at which the commanded attitude turns -- the flatness rates of
   the reference corrected by the derivative of the feedback terms (see
   ``_rate_feedforward``), in the desired frame; for the rate form the attitude loop is
   closed here:
   ``w = R^T R_d w_d - k_R e_R``, ``e_R = vee(R_d^T R - R^T R_d) / 2``.

Without feed-forward the same loop tracks the field's position and velocity by PD only
(the ablation of the paper's contribution).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.values import Estimate, Reference, Setpoint, SetpointForm
from fields.flatness import G0
from fields.rotation import euler_to_quat_parts, quat_to_matrix

__all__ = ["Gains", "VehicleModel", "ThrustModel", "SE3Controller", "ControlOutput",
           "attitude_from_thrust_vector"]


@dataclass(frozen=True)
class Gains:
    kx: tuple = (6.0, 6.0, 8.0)  # 1/s^2
    kv: tuple = (4.0, 4.0, 5.0)  # 1/s
    ki: tuple = (0.0, 0.0, 0.0)  # 1/s^3
    kr: tuple = (8.0, 8.0, 4.0)  # rad/s per rad (rate form)
    integral_limit: float = 2.0  # m/s^2: most acceleration the integral may command


@dataclass(frozen=True)
class VehicleModel:
    mass: float = 0.8  # kg
    max_tilt: float = math.radians(35.0)  # rad
    max_rate: tuple = (3.5, 3.5, 2.0)  # rad/s, p q r
    g: float = G0


@dataclass(frozen=True)
class ThrustModel:
    """Normalized collective thrust u in [min, max] <-> force f (N).

    ``linear``: f = m g u / u_hover; ``quadratic``: f = m g (u / u_hover)^2 (thrust ~
    rotor speed^2 with u ~ speed). The hover value is supplied per call so that an online
    estimate can replace the configured one."""

    curve: str = "linear"
    min_thrust: float = 0.08
    max_thrust: float = 0.95

    def normalized(self, force: float, weight: float, hover: float) -> float:
        r = max(force, 0.0) / weight
        return hover * (r if self.curve == "linear" else math.sqrt(r))

    def force(self, u: float, weight: float, hover: float) -> float:
        r = u / hover
        return weight * (r if self.curve == "linear" else r * r)


@dataclass(frozen=True)
class ControlOutput:
    setpoint: Setpoint
    accel_cmd: tuple  # m/s^2 NED, after saturation
    tilt: float  # rad, of the desired attitude


def _cross(a, b) -> np.ndarray:
    # np.cross costs ~10 us on 3-vectors (axis handling); this is the per-tick path.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def attitude_from_thrust_vector(F, yaw: float) -> tuple:
    """(phi, theta, psi) of the Z-Y-X attitude whose body z axis points along F (NED)
    with heading ``yaw`` -- the same construction as fields.flatness."""
    c, s = math.cos(yaw), math.sin(yaw)
    w1 = c * F[0] + s * F[1]  # Rz(-yaw) F
    w2 = -s * F[0] + c * F[1]
    w3 = F[2]
    theta = math.atan2(w1, w3)
    phi = math.atan2(-w2, math.hypot(w1, w3))
    return phi, theta, yaw


class SE3Controller:
    """Pure controller: ``update(estimate, reference, hover, dt) -> ControlOutput``.
    Holds only the position integral."""

    def __init__(self, gains: Gains, vehicle: VehicleModel, thrust: ThrustModel,
                 form: SetpointForm = SetpointForm.ATTITUDE, feedforward: bool = True,
                 lead: float = 0.0) -> None:
        self.gains = gains
        self.vehicle = vehicle
        self.thrust = thrust
        self.form = form
        self.feedforward = feedforward
        self.lead = lead  # s
        self._kx = np.array(gains.kx)
        self._kv = np.array(gains.kv)
        self._ki = np.array(gains.ki)
        self._kr = np.array(gains.kr)
        self._rate_max = np.array(vehicle.max_rate)
        self.integral = np.zeros(3)
        self._f_prev = vehicle.mass * vehicle.g  # N, last collective thrust commanded

    def reset(self) -> None:
        self.integral[:] = 0.0
        self._f_prev = self.vehicle.mass * self.vehicle.g

    def update(self, est: Estimate, ref: Reference, hover: float, dt: float,
               drag: float = 0.0) -> ControlOutput:
        """drag: rotor-drag coefficient (1/s, body x-y; companion.drag), compensated at
        the reference velocity."""
        v = self.vehicle
        m, g = v.mass, v.g
        weight = m * g
        ex = np.subtract(est.position, ref.position)
        ev = np.subtract(est.velocity, ref.velocity)
        a_c = -self._kx * ex - self._kv * ev
        if self.feedforward:
            # Lead by the actuation lag: the thrust vector commanded now is realised
            # about `lead` s later (attitude loop, motor lag), so command the reference
            # acceleration of then, from the jerk and snap the flatness chain provides.
            tau = self.lead
            a_c += (np.asarray(ref.acceleration) + tau * np.asarray(ref.jerk)
                    + (0.5 * tau * tau) * np.asarray(ref.snap))
        R = quat_to_matrix(est.q)
        if drag > 0.0:
            vb = R.T @ np.asarray(ref.velocity)
            a_c += drag * (R[:, 0] * vb[0] + R[:, 1] * vb[1])
        if self._ki.any():
            self.integral = np.clip(self.integral + ex * dt, -1e3, 1e3)
            a_i = np.clip(self._ki * self.integral, -self.gains.integral_limit,
                          self.gains.integral_limit)
            a_c -= a_i
        F, saturated = self._saturate(m * (np.array([0.0, 0.0, g]) - a_c), weight, hover)
        phi, theta, psi = attitude_from_thrust_vector(F, ref.yaw)
        q_d = euler_to_quat_parts(phi, theta, psi, math)
        R_d = quat_to_matrix(q_d)
        f = float(F @ R[:, 2])  # thrust along the current body axis
        u = self.thrust.normalized(f, weight, hover)
        u_sat = min(max(u, self.thrust.min_thrust), self.thrust.max_thrust)
        saturated |= u_sat != u
        w_d = self._rate_feedforward(F, R, R_d, ref, est, drag, saturated) if self.feedforward else np.zeros(3)
        self._f_prev = f
        if self.form is SetpointForm.RATES:
            Rt_Rd = R.T @ R_d
            E = 0.5 * (Rt_Rd.T - Rt_Rd)  # = (R_d^T R - R^T R_d) / 2
            e_R = np.array([E[2, 1], E[0, 2], E[1, 0]])
            w_cmd = Rt_Rd @ w_d - self._kr * e_R
        else:
            w_cmd = w_d
        w_sat = np.minimum(np.maximum(w_cmd, -self._rate_max), self._rate_max)
        saturated |= bool(np.any(w_sat != w_cmd))
        a_out = g * np.array([0.0, 0.0, 1.0]) - F / m
        sp = Setpoint(q=tuple(float(x) for x in q_d), body_rates=tuple(float(x) for x in w_sat),
                      thrust=float(u_sat), thrust_n=self.thrust.force(u_sat, weight, hover),
                      form=self.form, saturated=bool(saturated))
        return ControlOutput(sp, tuple(float(x) for x in a_out),
                             math.acos(min(1.0, F[2] / max(math.sqrt(float(F @ F)), 1e-9))))

    def _rate_feedforward(self, F, R, R_d, ref: Reference, est: Estimate, drag: float,
                          saturated: bool) -> np.ndarray:
        """Body rates (desired frame) at which the *commanded* attitude turns.

        The reference's own rates are those of the ideal flat trajectory; the attitude
        actually commanded also carries the feedback, which turns at a different rate
        whenever the vehicle is off the reference. Fed the reference rates, an attitude
        loop that honours rate feed-forward (ArduPilot, or the rate form here) settles
        with a standing error against the commanded attitude -- measured as a 6-8 cm bias
        inside the limit cycle. So differentiate the command itself (Lee et al. 2010):
        ``dF/dt = -m j_c`` with the commanded jerk ``j_c = j_ref + tau s_ref - kx e_v -
        kv (a - a_ref)``, ``a`` the acceleration of the estimate under the last thrust,
        plus the reference's own drift where it is re-evaluated at the estimate;
        the tilt rate of ``n = F/|F|`` is ``n x dn/dt`` and the rotation about ``n`` (yaw)
        is the reference's."""
        v = self.vehicle
        n_F = math.sqrt(float(F @ F))
        if n_F < 1e-6:
            return np.zeros(3)
        a_ref = np.asarray(ref.acceleration)
        j_c = np.asarray(ref.jerk) + self.lead * np.asarray(ref.snap)
        Pxy = np.outer(R[:, 0], R[:, 0]) + np.outer(R[:, 1], R[:, 1])  # body x-y plane
        if drag > 0.0:
            j_c = j_c + drag * (Pxy @ a_ref)  # the drag compensation turns too
        if not saturated:  # a clamped command does not move with its inputs
            ev = np.subtract(est.velocity, ref.velocity)
            a_now = (np.array([0.0, 0.0, v.g]) - (self._f_prev / v.mass) * R[:, 2]
                     - drag * (Pxy @ np.asarray(est.velocity)))
            dp, dv, da = ref.drift if ref.drift is not None else (0.0, 0.0, 0.0)
            # d/dt of e_x, e_v and a_ref along the vehicle's actual motion.
            j_c = (j_c + np.asarray(da) - self._kx * (ev - np.asarray(dp))
                   - self._kv * (a_now - a_ref - np.asarray(dv)))
        n = F / n_F
        F_dot = -v.mass * j_c
        n_dot = (F_dot - n * float(n @ F_dot)) / n_F
        w_ref = quat_to_matrix(ref.q) @ (np.asarray(ref.body_rates) + self.lead * np.asarray(ref.body_accel))
        w_world = _cross(n, n_dot) + float(w_ref @ n) * n
        return R_d.T @ w_world

    def _saturate(self, F: np.ndarray, weight: float, hover: float) -> tuple[np.ndarray, bool]:
        """Clamp F: vertical component into the thrust range first, then the horizontal
        part to the tilt limit and the thrust ceiling (altitude before position)."""
        f_max = self.thrust.force(self.thrust.max_thrust, weight, hover)
        f_min = self.thrust.force(self.thrust.min_thrust, weight, hover)
        fz = min(max(F[2], f_min), f_max)
        h = math.hypot(F[0], F[1])
        h_max = min(fz * math.tan(self.vehicle.max_tilt), math.sqrt(max(f_max ** 2 - fz ** 2, 0.0)))
        sat = fz != F[2]
        if h > h_max:
            k = h_max / h
            return np.array([F[0] * k, F[1] * k, fz]), True
        return np.array([F[0], F[1], fz]), sat
