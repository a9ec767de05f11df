"""SE(3) geometric tracking control (Lee, Leok & McClamroch 2010; Mellinger & Kumar 2011)
in NED, with the flatness feed-forward, producing SET_ATTITUDE_TARGET setpoints.

Per tick, from the estimate and the reference (fields.flatness):

1. commanded acceleration ``a_c = a_ref - kx e_x - kv e_v - ki int(e_x) + c v_ref,xy``
   (a_ref only with feed-forward, led by the actuation lag with the reference jerk and
   snap in full; the last term compensates rotor drag, companion.flight.drag);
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

The feed-forward is one of ``FEEDFORWARD``:

* ``full``: the whole flatness chain -- reference acceleration led by the lag with its
  jerk and snap, and the body rates of step 5;
* ``acceleration``: the reference acceleration alone (no lead, so no jerk or snap, and
  no body-rate feed-forward): what the flatness chain's higher derivatives add is the
  difference between this and ``full``;
* ``none``: the same loop tracks the field's position and velocity by PD only (the
  ablation of the paper's contribution).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.flight.values import Estimate, Reference, Setpoint, SetpointForm
from fields.flatness import G0
from fields.rotation import euler_to_quat_parts

__all__ = ["Gains", "VehicleModel", "ThrustModel", "SE3Controller", "ControlOutput",
           "attitude_from_thrust_vector", "FEEDFORWARD"]

FEEDFORWARD = ("full", "acceleration", "none")  # see the module's docstring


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


_Z3 = (0.0, 0.0, 0.0)


def _rows(q) -> tuple:
    """Rows of R (body-to-NED) from [w, x, y, z], plain floats (fields.rotation's
    formula; checked against it in the tests)."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _col(R, i: int) -> tuple:
    return (R[0][i], R[1][i], R[2][i])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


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
    Holds only the position integral.

    feedforward: one of FEEDFORWARD; True and False stand for ``full`` and ``none``."""

    def __init__(self, gains: Gains, vehicle: VehicleModel, thrust: ThrustModel,
                 form: SetpointForm = SetpointForm.ATTITUDE, feedforward: bool | str = "full",
                 lead: float = 0.0) -> None:
        self.gains = gains
        self.vehicle = vehicle
        self.thrust = thrust
        self.form = form
        if isinstance(feedforward, bool):
            feedforward = "full" if feedforward else "none"
        if feedforward not in FEEDFORWARD:
            raise ValueError(f"feedforward: one of {', '.join(FEEDFORWARD)}, got {feedforward!r}")
        self.feedforward = feedforward
        self._ff_accel = feedforward != "none"
        self._ff_full = feedforward == "full"
        self.lead = lead  # s
        self._kx = np.array(gains.kx)
        self._kv = np.array(gains.kv)
        self._ki = np.array(gains.ki)
        self._kr = np.array(gains.kr)
        self._rate_max = np.array(vehicle.max_rate)
        self._kx3, self._kv3, self._kr3 = (tuple(float(x) for x in k) for k in
                                           (gains.kx, gains.kv, gains.kr))
        self._rate_max3 = tuple(float(x) for x in vehicle.max_rate)
        self.integral = np.zeros(3)
        self._f_prev = vehicle.mass * vehicle.g  # N, last collective thrust commanded

    def reset(self) -> None:
        self.integral[:] = 0.0
        self._f_prev = self.vehicle.mass * self.vehicle.g

    def update(self, est: Estimate, ref: Reference, hover: float, dt: float,
               drag: float = 0.0) -> ControlOutput:
        """drag: rotor-drag coefficient (1/s, body x-y; companion.flight.drag), compensated at
        the reference velocity.

        Written on plain floats: this runs every tick, and numpy's per-call overhead on
        3-vectors would be most of its cost."""
        v = self.vehicle
        m, g = v.mass, v.g
        weight = m * g
        kx, kv = self._kx3, self._kv3
        P, Pr, V, Vr = est.position, ref.position, est.velocity, ref.velocity
        ex = (P[0] - Pr[0], P[1] - Pr[1], P[2] - Pr[2])
        ev = (V[0] - Vr[0], V[1] - Vr[1], V[2] - Vr[2])
        a_c = [-kx[i] * ex[i] - kv[i] * ev[i] for i in range(3)]
        if self._ff_accel:
            # Lead by the actuation lag: the thrust vector commanded now is realised
            # about `lead` s later (attitude loop, motor lag), so command the reference
            # acceleration of then, from the jerk and snap the flatness chain provides.
            tau = self.lead if self._ff_full else 0.0
            A, J, S = ref.acceleration, ref.jerk, ref.snap
            h = 0.5 * tau * tau
            for i in range(3):
                a_c[i] += A[i] + tau * J[i] + h * S[i]
        R = _rows(est.q)
        b1, b2, b3 = _col(R, 0), _col(R, 1), _col(R, 2)
        if drag > 0.0:
            c1, c2 = drag * _dot(b1, Vr), drag * _dot(b2, Vr)
            for i in range(3):
                a_c[i] += c1 * b1[i] + c2 * b2[i]
        if self._ki.any():
            self.integral = np.clip(self.integral + np.array(ex) * dt, -1e3, 1e3)
            a_i = np.clip(self._ki * self.integral, -self.gains.integral_limit,
                          self.gains.integral_limit)
            a_c = [a_c[i] - float(a_i[i]) for i in range(3)]
        F, saturated = self._saturate((-m * a_c[0], -m * a_c[1], m * (g - a_c[2])), weight, hover)
        phi, theta, psi = attitude_from_thrust_vector(F, ref.yaw)
        q_d = euler_to_quat_parts(phi, theta, psi, math)
        R_d = _rows(q_d)
        f = _dot(F, b3)  # thrust along the current body axis
        u = self.thrust.normalized(f, weight, hover)
        u_sat = min(max(u, self.thrust.min_thrust), self.thrust.max_thrust)
        saturated |= u_sat != u
        w_d = (self._rate_feedforward(F, R, R_d, ref, est, drag, saturated)
               if self._ff_full else (0.0, 0.0, 0.0))
        self._f_prev = f
        if self.form is SetpointForm.RATES:
            # w = R^T R_d w_d - k_R e_R, e_R = vee(R_d^T R - R^T R_d) / 2
            M = [[sum(R[k][i] * R_d[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
            e_R = (0.5 * (M[1][2] - M[2][1]), 0.5 * (M[2][0] - M[0][2]), 0.5 * (M[0][1] - M[1][0]))
            kr = self._kr3
            w_cmd = tuple(_dot(M[i], w_d) - kr[i] * e_R[i] for i in range(3))
        else:
            w_cmd = tuple(w_d)
        (l0, l1, l2), (c0, c1, c2) = self._rate_max3, w_cmd
        w_sat = (min(max(c0, -l0), l0), min(max(c1, -l1), l1), min(max(c2, -l2), l2))
        saturated |= w_sat != w_cmd
        sp = Setpoint(q=tuple(q_d), body_rates=w_sat, thrust=float(u_sat),
                      thrust_n=self.thrust.force(u_sat, weight, hover), form=self.form,
                      saturated=bool(saturated))
        nF = math.sqrt(_dot(F, F))
        return ControlOutput(sp, (-F[0] / m, -F[1] / m, g - F[2] / m),
                             math.acos(min(1.0, F[2] / max(nF, 1e-9))))

    def _rate_feedforward(self, F, R, R_d, ref: Reference, est: Estimate, drag: float,
                          saturated: bool) -> tuple:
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
        n_F = math.sqrt(_dot(F, F))
        if n_F < 1e-6:
            return (0.0, 0.0, 0.0)
        A, J, S = ref.acceleration, ref.jerk, ref.snap
        lead = self.lead
        j_c = [J[i] + lead * S[i] for i in range(3)]
        b1, b2, b3 = _col(R, 0), _col(R, 1), _col(R, 2)
        if drag > 0.0:  # the drag compensation turns too
            c1, c2 = drag * _dot(b1, A), drag * _dot(b2, A)
            for i in range(3):
                j_c[i] += c1 * b1[i] + c2 * b2[i]
        if not saturated:  # a clamped command does not move with its inputs
            V, Vr = est.velocity, ref.velocity
            c1, c2, k = drag * _dot(b1, V), drag * _dot(b2, V), self._f_prev / v.mass
            dp, dv, da = ref.drift if ref.drift is not None else (_Z3, _Z3, _Z3)
            kx, kv = self._kx3, self._kv3
            for i in range(3):
                a_now = (v.g if i == 2 else 0.0) - k * b3[i] - c1 * b1[i] - c2 * b2[i]
                # d/dt of e_x, e_v and a_ref along the vehicle's actual motion.
                j_c[i] += (da[i] - kx[i] * (V[i] - Vr[i] - dp[i])
                           - kv[i] * (a_now - A[i] - dv[i]))
        n = (F[0] / n_F, F[1] / n_F, F[2] / n_F)
        Fd = (-v.mass * j_c[0], -v.mass * j_c[1], -v.mass * j_c[2])
        nFd = _dot(n, Fd)
        nd = ((Fd[0] - n[0] * nFd) / n_F, (Fd[1] - n[1] * nFd) / n_F, (Fd[2] - n[2] * nFd) / n_F)
        Rr = _rows(ref.q)
        wb, wa = ref.body_rates, ref.body_accel
        wr = (wb[0] + lead * wa[0], wb[1] + lead * wa[1], wb[2] + lead * wa[2])
        w_ref = (_dot(Rr[0], wr), _dot(Rr[1], wr), _dot(Rr[2], wr))
        s_n = _dot(w_ref, n)
        c = _cross(n, nd)
        w_world = (c[0] + s_n * n[0], c[1] + s_n * n[1], c[2] + s_n * n[2])
        # R_d^T w_world: columns of R_d dotted with it.
        r0, r1, r2 = R_d
        x, y, z = w_world
        return (r0[0] * x + r1[0] * y + r2[0] * z, r0[1] * x + r1[1] * y + r2[1] * z,
                r0[2] * x + r1[2] * y + r2[2] * z)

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
            return (F[0] * k, F[1] * k, fz), True
        return (F[0], F[1], fz), sat
