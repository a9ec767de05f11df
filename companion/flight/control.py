"""SE(3) geometric tracking control (Lee, Leok & McClamroch 2010; Mellinger & Kumar 2011)
in NED, with the flatness feed-forward, producing SET_ATTITUDE_TARGET setpoints.

Per tick, from the estimate and the reference (fields.flatness):

1. commanded acceleration ``a_c = a_ref - kx e_x - kv e_v - ki int(e_x) + c v_ref,xy``
   (a_ref only with feed-forward, led for the actuation's response with the reference
   jerk and snap in full, ``Lead``; the last term compensates rotor drag, companion.flight.drag);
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

import dataclasses
import math
from dataclasses import dataclass

from companion.flight.values import Estimate, Reference, Setpoint, SetpointForm, quick_init
from fields.flatness import G0
from fields.rotation import quat_to_rows

__all__ = ["Gains", "VehicleModel", "ThrustModel", "SE3Controller", "ControlOutput", "Lead",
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
class Lead:
    """How the reference acceleration is led for the actuation's response: the command
    is ``a + l1 j + l2 s`` per axis of the heading frame (reference yaw): forward,
    lateral, vertical; l1 in s, l2 in s^2. It inverts, to second order, a response
    ``G(s) = 1 + g1 s + g2 s^2`` from commanded to realised acceleration: ``l1 = -g1``,
    ``l2 = g1^2 - g2`` (companion.flight.response identifies G online)."""

    l1: tuple = (0.0, 0.0, 0.0)  # s
    l2: tuple = (0.0, 0.0, 0.0)  # s^2

    @staticmethod
    def delay(tau: float) -> "Lead":
        """The inverse of a pure delay tau (s) on every axis: a(t + tau) to second order."""
        return Lead((tau,) * 3, (0.5 * tau * tau,) * 3)


@quick_init
@dataclass(frozen=True)
class ControlOutput:
    setpoint: Setpoint
    accel_cmd: tuple  # m/s^2 NED, after saturation
    tilt: float  # rad, of the desired attitude


_Z3 = (0.0, 0.0, 0.0)
_RATES = SetpointForm.RATES  # an enum member's lookup costs more than a global's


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

    feedforward: one of FEEDFORWARD; True and False stand for ``full`` and ``none``.
    gains, vehicle and thrust are fixed at construction (their derived constants are
    computed here once); lead (a Lead, or a delay in s) and form may be changed between
    updates."""

    def __init__(self, gains: Gains, vehicle: VehicleModel, thrust: ThrustModel,
                 form: SetpointForm = SetpointForm.ATTITUDE, feedforward: bool | str = "full",
                 lead: "Lead | float" = 0.0) -> None:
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
        self.lead = lead
        self._kx3, self._kv3, self._ki3, self._kr3 = (tuple(float(x) for x in k) for k in
                                                      (gains.kx, gains.kv, gains.ki, gains.kr))
        self._integrate = any(k != 0.0 for k in self._ki3)
        self._rate_max3 = tuple(float(x) for x in vehicle.max_rate)
        self._tan_tilt = math.tan(vehicle.max_tilt)
        self._linear = thrust.curve == "linear"
        # (yaw, cos, sin, cos/2, sin/2) of the last reference yaw: constant along a field
        # with fixed yaw, so its trigonometry is not redone every tick.
        self._yaw_trig = (math.nan,) * 5
        self.integral = _Z3  # position integral (m s), NED
        self._f_prev = vehicle.mass * vehicle.g  # N, last collective thrust commanded

    @property
    def lead(self) -> Lead:
        return self._lead

    @lead.setter
    def lead(self, lead: "Lead | float") -> None:
        lead = lead if isinstance(lead, Lead) else Lead.delay(float(lead))
        self._lead = lead
        self._l1, self._l2 = tuple(map(float, lead.l1)), tuple(map(float, lead.l2))
        # The body rates turn with the horizontal tilt: led by its mean first-order lead.
        self._rate_lead = 0.5 * (self._l1[0] + self._l1[1])

    def set_thrust_curve(self, curve: str) -> None:
        """The thrust model's curve (ThrustModel.curve), from now on."""
        self.thrust = dataclasses.replace(self.thrust, curve=curve)
        self._linear = curve == "linear"

    def set_attitude_gain(self, kr: tuple) -> None:
        """The rate form's attitude gain (rad/s per rad, roll pitch yaw), from now on."""
        self._kr3 = tuple(float(x) for x in kr)

    @property
    def attitude_gain(self) -> tuple:
        return self._kr3

    def reset(self) -> None:
        self.integral = _Z3
        self._f_prev = self.vehicle.mass * self.vehicle.g

    def update(self, est: Estimate, ref: Reference, hover: float, dt: float,
               drag: float = 0.0, external: tuple = (0.0, 0.0, 0.0, 0.0)) -> ControlOutput:
        """drag: rotor-drag coefficient (1/s, body x-y; companion.flight.drag), compensated at
        the reference velocity; external: the horizontal acceleration neither thrust nor
        drag explain (companion.flight.wind), countered: (x, y) m/s^2 NED and its rate
        (dx/dt, dy/dt) m/s^3, which the body-rate feed-forward turns with."""
        sp, F0, F1, F2, n_F = self._control(est, ref, hover, dt, drag, external)
        m, g = self.vehicle.mass, self.vehicle.g
        return ControlOutput(sp, (-F0 / m, -F1 / m, g - F2 / m),
                             math.acos(min(1.0, F2 / max(n_F, 1e-9))))

    def command(self, est: Estimate, ref: Reference, hover: float, dt: float,
                drag: float = 0.0, external: tuple = (0.0, 0.0, 0.0, 0.0)) -> Setpoint:
        """The setpoint of :meth:`update` alone (the control tick's call: the commanded
        acceleration and tilt are not built)."""
        return self._control(est, ref, hover, dt, drag, external)[0]

    def _control(self, est: Estimate, ref: Reference, hover: float, dt: float,
                 drag: float, external: tuple) -> tuple:
        """(setpoint, F_x, F_y, F_z, |F|) with F the saturated thrust vector (N, NED).

        Written out on plain float locals, without small function calls or loops: this runs every
        tick, where numpy's per-call overhead on 3-vectors -- and even Python's call and
        tuple overheads -- would be most of its cost. R = [b1 b2 b3] is the current
        attitude (body-to-NED), R_d the desired one, entries ``r<row><col>`` and
        ``d<row><col>``."""
        v = self.vehicle
        m, g = v.mass, v.g
        weight = m * g
        (kx0, kx1, kx2), (kv0, kv1, kv2) = self._kx3, self._kv3
        P, Pr, V, Vr = est.position, ref.position, est.velocity, ref.velocity
        ex0, ex1, ex2 = P[0] - Pr[0], P[1] - Pr[1], P[2] - Pr[2]
        ev0, ev1, ev2 = V[0] - Vr[0], V[1] - Vr[1], V[2] - Vr[2]
        a0 = -kx0 * ex0 - kv0 * ev0
        a1 = -kx1 * ex1 - kv1 * ev1
        a2 = -kx2 * ex2 - kv2 * ev2
        A, J, S = ref.acceleration, ref.jerk, ref.snap
        yaw = ref.yaw
        yt = self._yaw_trig
        if yaw is not yt[0] and (yaw != yt[0] or yaw == 0.0):  # 0.0 and -0.0: recompute
            yt = self._yaw_trig = (yaw, math.cos(yaw), math.sin(yaw),
                                   math.cos(0.5 * yaw), math.sin(0.5 * yaw))
        _, c, s, cy, sy = yt
        if self._ff_accel:
            a0 += A[0]
            a1 += A[1]
            a2 += A[2]
        (p0, p1, p2), (h0, h1, h2) = (self._l1, self._l2) if self._ff_full else (_Z3, _Z3)
        if self._ff_full:
            # Lead for the actuation's response: the thrust vector commanded now is
            # realised through the autopilot's attitude loop and the motors, so command
            # what inverts that response (Lead), from the jerk and snap the flatness
            # chain provides, per axis of the heading frame (roll and pitch are tuned
            # apart).
            jf, jl = c * J[0] + s * J[1], c * J[1] - s * J[0]
            sf, sl = c * S[0] + s * S[1], c * S[1] - s * S[0]
            uf, ul = p0 * jf + h0 * sf, p1 * jl + h1 * sl
            a0 += c * uf - s * ul
            a1 += s * uf + c * ul
            a2 += p2 * J[2] + h2 * S[2]
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = quat_to_rows(est.q)
        if drag > 0.0:
            # drag (b1 . v_ref) b1 + drag (b2 . v_ref) b2; the force it answers turns
            # with the field as the reference acceleration does, so it is led alike
            # (its derivatives drag a_ref, drag j_ref; b1 ~ forward, b2 ~ lateral).
            u0, u1, u2 = Vr[0] + p0 * A[0] + h0 * J[0], Vr[1] + p0 * A[1] + h0 * J[1], Vr[2] + p0 * A[2] + h0 * J[2]
            c1 = drag * (r00 * u0 + r10 * u1 + r20 * u2)
            u0, u1, u2 = Vr[0] + p1 * A[0] + h1 * J[0], Vr[1] + p1 * A[1] + h1 * J[1], Vr[2] + p1 * A[2] + h1 * J[2]
            c2 = drag * (r01 * u0 + r11 * u1 + r21 * u2)
            a0 += c1 * r00 + c2 * r01
            a1 += c1 * r10 + c2 * r11
            a2 += c1 * r20 + c2 * r21
        # The external force countered, led as the reference is (its rate: the gusts
        # reach the vehicle through the same response).
        ef, el = c * external[2] + s * external[3], c * external[3] - s * external[2]
        ef, el = p0 * ef, p1 * el
        a0 -= external[0] + c * ef - s * el
        a1 -= external[1] + s * ef + c * el
        if self._integrate:
            lim = self.gains.integral_limit
            i0, i1, i2 = self.integral
            i0, i1, i2 = (min(max(i0 + ex0 * dt, -1e3), 1e3), min(max(i1 + ex1 * dt, -1e3), 1e3),
                          min(max(i2 + ex2 * dt, -1e3), 1e3))
            self.integral = (i0, i1, i2)
            k0, k1, k2 = self._ki3
            a0 -= min(max(k0 * i0, -lim), lim)
            a1 -= min(max(k1 * i1, -lim), lim)
            a2 -= min(max(k2 * i2, -lim), lim)
        # Thrust vector F = m (g e3 - a_c), clamped: the vertical component into the
        # thrust range first, then the horizontal part to the tilt limit and the thrust
        # ceiling (altitude before position).
        F0, F1, F2 = -m * a0, -m * a1, m * (g - a2)
        u_min, u_max = self.thrust.min_thrust, self.thrust.max_thrust
        linear = self._linear
        r = u_max / hover
        f_max = weight * (r if linear else r * r)
        r = u_min / hover
        f_min = weight * (r if linear else r * r)
        fz = f_min if f_min > F2 else F2
        if f_max < fz:
            fz = f_max
        h = math.hypot(F0, F1)
        d = f_max ** 2 - fz ** 2
        h_max = math.sqrt(0.0 if 0.0 > d else d)
        d = fz * self._tan_tilt
        if not h_max < d:
            h_max = d
        saturated = fz != F2
        if h > h_max:
            k = h_max / h
            F0, F1 = F0 * k, F1 * k
            saturated = True
        F2 = fz
        # Desired attitude: b3_d along F with the reference yaw, Z-Y-X (q_d from the
        # Euler angles, as fields.rotation.euler_to_quat_parts).
        w1 = c * F0 + s * F1  # Rz(-yaw) F
        w2 = -s * F0 + c * F1
        theta = math.atan2(w1, F2)
        phi = math.atan2(-w2, math.hypot(w1, F2))
        cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
        cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
        yp, ys, cs, sc = cy * cp, sy * sp, cy * sp, sy * cp
        q_d = (yp * cr + ys * sr, yp * sr - ys * cr, cs * cr + sc * sr, sc * cr - cs * sr)
        # Collective thrust along the current body axis b3, through the thrust model.
        f = F0 * r02 + F1 * r12 + F2 * r22
        r = (0.0 if 0.0 > f else f) / weight
        u = hover * (r if linear else math.sqrt(r))
        u_sat = u_min if u_min > u else u
        if u_max < u_sat:
            u_sat = u_max
        saturated |= u_sat != u
        n_F = math.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
        form = self.form
        if self._ff_full or form is _RATES:
            # b1_d and b2_d, R_d's first two columns (b3_d is n = F / |F|).
            dw, dx, dy, dz = q_d
            dxx, dyy, dzz, dxy, dxz, dyz = dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz
            dwx, dwy, dwz = dw * dx, dw * dy, dw * dz
            d00, d01 = 1.0 - 2.0 * (dyy + dzz), 2.0 * (dxy - dwz)
            d10, d11 = 2.0 * (dxy + dwz), 1.0 - 2.0 * (dxx + dzz)
            d20, d21 = 2.0 * (dxz - dwy), 2.0 * (dyz + dwx)
        if not self._ff_full or n_F < 1e-6:
            wd0 = wd1 = wd2 = 0.0
        else:
            # Body rates (desired frame) at which the *commanded* attitude turns.
            #
            # The reference's own rates are those of the ideal flat trajectory; the
            # attitude actually commanded also carries the feedback, which turns at a
            # different rate whenever the vehicle is off the reference. Fed the reference
            # rates, an attitude loop that honours rate feed-forward (ArduPilot, or the
            # rate form here) settles with a standing error against the commanded
            # attitude -- measured as a 6-8 cm bias inside the limit cycle. So
            # differentiate the command itself (Lee et al. 2010): ``dF/dt = -m j_c`` with
            # the commanded jerk ``j_c = j_ref + tau s_ref - kx e_v - kv (a - a_ref)``,
            # ``a`` the acceleration of the estimate under the last thrust, plus the
            # reference's own drift where it is re-evaluated at the estimate; the tilt
            # rate of ``n = F/|F|`` is ``n x dn/dt`` and the rotation about ``n`` (yaw)
            # is the reference's.
            lead = self._rate_lead
            j0, j1, j2 = (J[0] + lead * S[0] - external[2], J[1] + lead * S[1] - external[3],
                          J[2] + lead * S[2])
            if drag > 0.0:  # the drag compensation turns too
                c1 = drag * (r00 * A[0] + r10 * A[1] + r20 * A[2])
                c2 = drag * (r01 * A[0] + r11 * A[1] + r21 * A[2])
                j0 += c1 * r00 + c2 * r01
                j1 += c1 * r10 + c2 * r11
                j2 += c1 * r20 + c2 * r21
            if not saturated:  # a clamped command does not move with its inputs
                c1 = drag * (r00 * V[0] + r10 * V[1] + r20 * V[2])
                c2 = drag * (r01 * V[0] + r11 * V[1] + r21 * V[2])
                k = self._f_prev / m
                dp, dv, da = ref.drift if ref.drift is not None else (_Z3, _Z3, _Z3)
                # The estimate's acceleration under the last thrust, then d/dt of e_x,
                # e_v and a_ref along the vehicle's actual motion.
                an0 = external[0] - k * r02 - c1 * r00 - c2 * r01
                an1 = external[1] - k * r12 - c1 * r10 - c2 * r11
                an2 = g - k * r22 - c1 * r20 - c2 * r21
                j0 += (da[0] - kx0 * (ev0 - dp[0]) - kv0 * (an0 - A[0] - dv[0]))
                j1 += (da[1] - kx1 * (ev1 - dp[1]) - kv1 * (an1 - A[1] - dv[1]))
                j2 += (da[2] - kx2 * (ev2 - dp[2]) - kv2 * (an2 - A[2] - dv[2]))
            # The reference's body rates, led like its acceleration, in NED: R_ref w_r,
            # rotated by ref.q (v + qw t + u x t, t = 2 u x v: fewer products than R_ref).
            wb, wa = ref.body_rates, ref.body_accel
            wr0, wr1, wr2 = wb[0] + lead * wa[0], wb[1] + lead * wa[1], wb[2] + lead * wa[2]
            rw, rx, ry, rz = ref.q
            t0, t1, t2 = (2.0 * (ry * wr2 - rz * wr1), 2.0 * (rz * wr0 - rx * wr2),
                          2.0 * (rx * wr1 - ry * wr0))
            # w_d = R_d^T (n x dn/dt + s_n n), the tilt rate of n plus the reference's yaw
            # about it, with dn/dt = (dF/dt - n (n . dF/dt)) / |F| and dF/dt = -m j. As
            # R_d e3 = n, its components are b1_d . (n x dn/dt) = -b2_d . dn/dt,
            # b2_d . (n x dn/dt) = b1_d . dn/dt and s_n; b1_d and b2_d are normal to n,
            # so dn/dt's part along n drops out: each is -m j . b_d / |F|.
            k = m / n_F
            wd0 = k * (j0 * d01 + j1 * d11 + j2 * d21)
            wd1 = -k * (j0 * d00 + j1 * d10 + j2 * d20)
            wd2 = (F0 * (wr0 + rw * t0 + ry * t2 - rz * t1) + F1 * (wr1 + rw * t1 + rz * t0 - rx * t2)
                   + F2 * (wr2 + rw * t2 + rx * t1 - ry * t0)) / n_F
        self._f_prev = f
        if form is _RATES:
            # w = R^T R_d w_d - k_R e_R, e_R = vee(R_d^T R - R^T R_d) / 2; M = R^T R_d
            # (each entry summed from a zero start: an all-zero one is +0.0).
            d02, d12, d22 = 2.0 * (dxz + dwy), 2.0 * (dyz - dwx), 1.0 - 2.0 * (dxx + dyy)
            m00 = 0.0 + r00 * d00 + r10 * d10 + r20 * d20
            m01 = 0.0 + r00 * d01 + r10 * d11 + r20 * d21
            m02 = 0.0 + r00 * d02 + r10 * d12 + r20 * d22
            m10 = 0.0 + r01 * d00 + r11 * d10 + r21 * d20
            m11 = 0.0 + r01 * d01 + r11 * d11 + r21 * d21
            m12 = 0.0 + r01 * d02 + r11 * d12 + r21 * d22
            m20 = 0.0 + r02 * d00 + r12 * d10 + r22 * d20
            m21 = 0.0 + r02 * d01 + r12 * d11 + r22 * d21
            m22 = 0.0 + r02 * d02 + r12 * d12 + r22 * d22
            kr0, kr1, kr2 = self._kr3
            c0 = m00 * wd0 + m01 * wd1 + m02 * wd2 - kr0 * (0.5 * (m12 - m21))
            c1 = m10 * wd0 + m11 * wd1 + m12 * wd2 - kr1 * (0.5 * (m20 - m02))
            c2 = m20 * wd0 + m21 * wd1 + m22 * wd2 - kr2 * (0.5 * (m01 - m10))
        else:
            c0, c1, c2 = wd0, wd1, wd2
        # Each rate clamped to +/- its limit (min(max(c, -l), l)); a clamped one is the
        # limit, another object than the command, so `is not` flags exactly the rates a
        # comparison of the tuples would (a NaN passes through unflagged in both).
        l0, l1, l2 = self._rate_max3
        s0 = -l0 if -l0 > c0 else c0
        if l0 < s0:
            s0 = l0
        s1 = -l1 if -l1 > c1 else c1
        if l1 < s1:
            s1 = l1
        s2 = -l2 if -l2 > c2 else c2
        if l2 < s2:
            s2 = l2
        saturated |= s0 is not c0 or s1 is not c1 or s2 is not c2
        r = u_sat / hover
        sp = Setpoint(q_d, (s0, s1, s2), float(u_sat), weight * (r if linear else r * r), form,
                      bool(saturated))
        return sp, F0, F1, F2, n_F
