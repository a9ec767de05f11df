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
import struct
from dataclasses import dataclass

from companion.flight import _se3
from companion.flight.values import Estimate, Reference, Setpoint, SetpointForm, quick_init
from fields.flatness import G0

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
_LAW = struct.Struct("32d")  # SE3Controller._pack_law, as _se3.c's struct law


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
        self._kx3, self._kv3, self._ki3, self._kr3 = (tuple(float(x) for x in k) for k in
                                                      (gains.kx, gains.kv, gains.ki, gains.kr))
        self._integrate = any(k != 0.0 for k in self._ki3)
        self._rate_max3 = tuple(float(x) for x in vehicle.max_rate)
        self._tan_tilt = math.tan(vehicle.max_tilt)
        self._linear = thrust.curve == "linear"
        self.integral = _Z3  # position integral (m s), NED
        self._f_prev = vehicle.mass * vehicle.g  # N, last collective thrust commanded
        self.lead = lead  # and the law's constants packed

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
        self._pack_law()

    def set_thrust_curve(self, curve: str) -> None:
        """The thrust model's curve (ThrustModel.curve), from now on."""
        self.thrust = dataclasses.replace(self.thrust, curve=curve)
        self._linear = curve == "linear"
        self._pack_law()

    def set_attitude_gain(self, kr: tuple) -> None:
        """The rate form's attitude gain (rad/s per rad, roll pitch yaw), from now on."""
        self._kr3 = tuple(float(x) for x in kr)
        self._pack_law()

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

        The law (steps 1-5 of the module's docstring) is compiled (_se3.c): it runs every
        tick, where Python's float arithmetic, call and tuple overheads were most of the
        tick's cost. tests/test_control_equivalence.py checks it against the same law on
        numpy matrices."""
        rates_form = self.form is _RATES
        (q_d, rates, u, thrust_n, saturated, F0, F1, F2, n_F, self.integral,
         self._f_prev) = _se3.control(
            self._law, rates_form, est.position, est.velocity, est.q, ref.position,
            ref.velocity, ref.acceleration, ref.jerk, ref.snap, ref.yaw, ref.drift,
            ref.body_rates, ref.body_accel, ref.q, hover, dt, drag, external, self.integral,
            self._f_prev)
        return Setpoint(q_d, rates, u, thrust_n, self.form, saturated), F0, F1, F2, n_F

    def _pack_law(self) -> None:
        """The law's constants as _se3.c reads them (its struct law, in order)."""
        g, v = self.gains, self.vehicle
        self._law = _LAW.pack(v.mass, v.g, *self._kx3, *self._kv3, *self._ki3, *self._kr3,
                              g.integral_limit, self.thrust.min_thrust, self.thrust.max_thrust,
                              self._tan_tilt, *self._rate_max3, self._linear, self._ff_accel,
                              self._ff_full, self._integrate, *self._l1, *self._l2,
                              self._rate_lead)
