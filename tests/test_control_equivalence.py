"""The SE(3) controller's per-tick float code against the same control law written with
numpy matrices (the steps of companion.flight.control's docstring): the same setpoints,
commanded accelerations and tilts on random estimates and references, saturated or
not, for every feed-forward level, both setpoint forms, both thrust curves and with
the integral on, the controller's state (integral, last thrust) carried from update to
update."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.flight.control import FEEDFORWARD, Gains, Lead, SE3Controller, ThrustModel, VehicleModel
from companion.flight.values import Estimate, Health, Reference, SetpointForm
from fields.rotation import euler_to_quat, quat_to_matrix, vee
from ulps import assert_ulps

E3 = np.array([0.0, 0.0, 1.0])
TOL = 1e-12


class MatrixSE3:
    """The control law on numpy arrays, step by step."""

    def __init__(self, gains: Gains, vehicle: VehicleModel, thrust: ThrustModel,
                 form: SetpointForm, feedforward: str, lead: Lead) -> None:
        self.kx, self.kv, self.ki, self.kr = (np.array(k, dtype=float) for k in
                                              (gains.kx, gains.kv, gains.ki, gains.kr))
        self.limit = gains.integral_limit
        self.vehicle, self.thrust, self.form = vehicle, thrust, form
        self.feedforward = feedforward
        self.l1, self.l2 = np.array(lead.l1), np.array(lead.l2)
        self.integral = np.zeros(3)
        self.f_prev = vehicle.mass * vehicle.g

    def update(self, est: Estimate, ref: Reference, hover: float, dt: float, drag: float,
               external) -> dict:
        m, g = self.vehicle.mass, self.vehicle.g
        weight = m * g
        P, V = np.array(est.position), np.array(est.velocity)
        Pr, Vr = np.array(ref.position), np.array(ref.velocity)
        A, J, S = np.array(ref.acceleration), np.array(ref.jerk), np.array(ref.snap)
        ex, ev = P - Pr, V - Vr
        # 1. commanded acceleration
        a_c = -self.kx * ex - self.kv * ev
        c, s = math.cos(ref.yaw), math.sin(ref.yaw)
        H = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # NED -> heading frame
        l1, l2 = (self.l1, self.l2) if self.feedforward == "full" else (np.zeros(3), np.zeros(3))
        if self.feedforward != "none":
            a_c = a_c + A + H.T @ (l1 * (H @ J) + l2 * (H @ S))
        R = quat_to_matrix(est.q)
        b1, b2, b3 = R[:, 0], R[:, 1], R[:, 2]
        if drag > 0.0:  # the drag term led as the acceleration is, b1 forward, b2 lateral
            a_c = (a_c + drag * (b1 @ (Vr + l1[0] * A + l2[0] * J)) * b1
                   + drag * (b2 @ (Vr + l1[1] * A + l2[1] * J)) * b2)
        rate = np.array([external[2], external[3], 0.0])
        a_c = a_c - np.array([external[0], external[1], 0.0]) - H.T @ (l1 * np.array([1.0, 1.0, 0.0]) * (H @ rate))
        if self.ki.any():
            self.integral = np.clip(self.integral + ex * dt, -1e3, 1e3)
            a_c = a_c - np.clip(self.ki * self.integral, -self.limit, self.limit)
        # 2. thrust vector, saturated: vertical first, then tilt and ceiling
        F = m * (g * E3 - a_c)
        f_max = self.thrust.force(self.thrust.max_thrust, weight, hover)
        f_min = self.thrust.force(self.thrust.min_thrust, weight, hover)
        fz = min(max(F[2], f_min), f_max)
        h = math.hypot(F[0], F[1])
        h_max = min(fz * math.tan(self.vehicle.max_tilt), math.sqrt(max(f_max ** 2 - fz ** 2, 0.0)))
        saturated = fz != F[2]
        if h > h_max:
            F[:2] *= h_max / h
            saturated = True
        F[2] = fz
        # 3. desired attitude: b3 along F, the reference yaw (Z-Y-X)
        w = H @ F
        theta = math.atan2(w[0], w[2])
        phi = math.atan2(-w[1], math.hypot(w[0], w[2]))
        q_d = euler_to_quat(phi, theta, ref.yaw)
        R_d = quat_to_matrix(q_d)
        # 4. collective thrust along the current b3
        f = float(F @ b3)
        u = self.thrust.normalized(f, weight, hover)
        u_sat = min(max(u, self.thrust.min_thrust), self.thrust.max_thrust)
        saturated |= u_sat != u
        # 5. body rates at which the commanded attitude turns
        nF = float(np.linalg.norm(F))
        w_d = np.zeros(3)
        if self.feedforward == "full" and nF >= 1e-6:
            lead = 0.5 * (self.l1[0] + self.l1[1])  # the body rates' lead
            j_c = J + lead * S - np.array([external[2], external[3], 0.0])
            if drag > 0.0:
                j_c = j_c + drag * (b1 @ A) * b1 + drag * (b2 @ A) * b2
            if not saturated:
                dp, dv, da = (np.array(x) for x in ref.drift) if ref.drift is not None else (
                    np.zeros(3), np.zeros(3), np.zeros(3))
                a_now = (g * E3 - (self.f_prev / m) * b3 - drag * (b1 @ V) * b1 - drag * (b2 @ V) * b2
                         + np.array([external[0], external[1], 0.0]))
                j_c = j_c + da - self.kx * (V - Vr - dp) - self.kv * (a_now - A - dv)
            n = F / nF
            Fd = -m * j_c
            nd = (Fd - n * (n @ Fd)) / nF
            w_ref = quat_to_matrix(ref.q) @ (np.array(ref.body_rates) + lead * np.array(ref.body_accel))
            w_d = R_d.T @ (np.cross(n, nd) + (w_ref @ n) * n)
        self.f_prev = f
        if self.form is SetpointForm.RATES:
            M = R.T @ R_d
            e_R = 0.5 * vee(M.T - M)  # vee(R_d^T R - R^T R_d) / 2
            w_cmd = M @ w_d - self.kr * e_R
        else:
            w_cmd = w_d
        lim = np.array(self.vehicle.max_rate)
        w_sat = np.clip(w_cmd, -lim, lim)
        saturated |= bool(np.any(w_sat != w_cmd))
        return {"q": q_d, "rates": w_sat, "thrust": u_sat,
                "thrust_n": self.thrust.force(u_sat, weight, hover), "saturated": bool(saturated),
                "accel": g * E3 - F / m, "tilt": math.acos(min(1.0, F[2] / max(nF, 1e-9)))}


def _quat(rng, tilt: float) -> tuple:
    return tuple(euler_to_quat(*rng.uniform(-tilt, tilt, 2), rng.uniform(-math.pi, math.pi)).tolist())


def _case(rng, extreme: bool) -> tuple:
    """A random estimate near a random reference (extreme: accelerations beyond the
    tilt and thrust limits, rates beyond theirs)."""
    k = 6.0 if extreme else 1.0
    p_ref = rng.uniform(-2, 2, 3)
    ref = Reference(
        position=tuple(p_ref.tolist()), velocity=tuple(rng.normal(0, 1.0, 3).tolist()),
        acceleration=tuple(rng.normal(0, 2.0 * k, 3).tolist()),
        jerk=tuple(rng.normal(0, 5.0 * k, 3).tolist()), snap=tuple(rng.normal(0, 20.0 * k, 3).tolist()),
        yaw=float(rng.uniform(-math.pi, math.pi)), q=_quat(rng, 0.6),
        body_rates=tuple(rng.normal(0, 0.5 * k, 3).tolist()),
        body_accel=tuple(rng.normal(0, 2.0 * k, 3).tolist()),
        drift=None if rng.random() < 0.3 else tuple(tuple(rng.normal(0, 0.5, 3).tolist())
                                                     for _ in range(3)))
    est = Estimate(0.0, tuple((p_ref + rng.normal(0, 0.2 * k, 3)).tolist()),
                   tuple(rng.normal(0, 1.0, 3).tolist()), _quat(rng, 0.5),
                   tuple(rng.normal(0, 0.5, 3).tolist()), Health.FRESH)
    hover = float(rng.uniform(0.3, 0.7))
    drag = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.4))
    external = (0.0,) * 4 if rng.random() < 0.3 else tuple(rng.normal(0, 0.5, 4).tolist())
    return est, ref, hover, drag, external


CONFIGS = list(itertools.product(FEEDFORWARD, (SetpointForm.ATTITUDE, SetpointForm.RATES),
                                 ("linear", "quadratic"), (False, True)))


@pytest.mark.parametrize("feedforward, form, curve, integral", CONFIGS,
                         ids=[f"{f}-{s.value}-{c}-{'ki' if i else 'no_ki'}" for f, s, c, i in CONFIGS])
def test_float_controller_is_the_matrix_law(feedforward, form, curve, integral):
    gains = Gains(ki=(0.4, 0.6, 0.9) if integral else (0.0, 0.0, 0.0))
    vehicle, thrust = VehicleModel(), ThrustModel(curve=curve)
    # Unlike per axis, as identified (companion.flight.response); none without full.
    lead = (Lead((0.18, 0.12, 0.04), (0.012, -0.004, 0.001)) if feedforward == "full"
            else Lead())
    fast = SE3Controller(gains, vehicle, thrust, form, feedforward, lead)
    slow = MatrixSE3(gains, vehicle, thrust, form, feedforward, lead)
    rng = np.random.default_rng(CONFIGS.index((feedforward, form, curve, integral)))
    saturated = 0
    for i in range(300):
        est, ref, hover, drag, external = _case(rng, extreme=i % 3 == 0)
        dt = 0.005
        got = fast.update(est, ref, hover, dt, drag, external) if i % 2 else None
        sp = (got.setpoint if got is not None
              else fast.command(est, ref, hover, dt, drag, external))
        want = slow.update(est, ref, hover, dt, drag, external)
        np.testing.assert_allclose(sp.q, want["q"], rtol=0, atol=TOL)
        np.testing.assert_allclose(sp.body_rates, want["rates"], rtol=TOL, atol=TOL)
        assert sp.thrust == pytest.approx(want["thrust"], rel=TOL, abs=TOL)
        assert sp.thrust_n == pytest.approx(want["thrust_n"], rel=TOL, abs=TOL)
        assert sp.saturated is want["saturated"]
        assert sp.form is form
        if got is not None:
            np.testing.assert_allclose(got.accel_cmd, want["accel"], rtol=TOL, atol=TOL)
            assert got.tilt == pytest.approx(want["tilt"], rel=TOL, abs=TOL)
        np.testing.assert_allclose(fast.integral, slow.integral, rtol=TOL, atol=TOL)
        saturated += sp.saturated
    assert 0 < saturated < 300  # both branches of every saturation-dependent term ran


def test_reset_clears_the_integral_and_the_last_thrust():
    c = SE3Controller(Gains(ki=(1.0, 1.0, 1.0)), VehicleModel(), ThrustModel())
    est, ref, hover, drag, _ = _case(np.random.default_rng(3), extreme=False)
    c.update(est, ref, hover, 0.01, drag)
    assert any(c.integral) and c._f_prev != VehicleModel().mass * VehicleModel().g
    c.reset()
    assert tuple(c.integral) == (0.0, 0.0, 0.0)
    # The weight: one product of the same floats here and in reset (1 ulp: the nudge's margin).
    assert_ulps(c._f_prev, VehicleModel().mass * VehicleModel().g, 1)
