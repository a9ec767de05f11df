"""Physics and inner loops of the plant: free fall, hover, integration error, step responses."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fields.rotation import euler_to_quat, quat_multiply, quat_to_euler, quat_to_matrix
from sitl_plant.airframe import AirframeConfig
from sitl_plant.autopilot import CoreConfig, Tuning
from sitl_plant.control import AttitudeController, Mixer
from sitl_plant.physics import QuadrotorPhysics
from sitl_plant.values import AttitudeTarget
from sitl_plant.vehicle import Vehicle, vision_pose

NO_DRAG = AirframeConfig(drag_linear=(0.0, 0.0, 0.0), drag_quadratic=(0.0, 0.0, 0.0))


def _command_for_thrust(cfg: AirframeConfig, per_motor_newton: float) -> float:
    """Motor command giving per_motor_newton through the airframe's thrust curve."""
    k, frac = cfg.thrust_curve, per_motor_newton / cfg.motor_thrust_max
    return (math.sqrt((1 - k) ** 2 + 4 * k * frac) - (1 - k)) / (2 * k)


def test_free_fall_is_exact_and_stops_on_the_ground():
    p = QuadrotorPhysics(NO_DRAG, position=(0.0, 0.0, -20.0))
    assert not p.landed
    for _ in range(1000):
        p.step(0.001)
    g = NO_DRAG.gravity
    assert p.pz == pytest.approx(-20.0 + 0.5 * g * 1.0 ** 2, abs=1e-9)
    assert p.vz == pytest.approx(g * 1.0, abs=1e-9)
    for _ in range(2000):
        p.step(0.001)
    t = p.truth()
    assert t.landed and t.position[2] == 0.0 and t.velocity == (0.0, 0.0, 0.0)
    for _ in range(500):  # resting: no sinking, nothing moves
        p.step(0.001)
    assert p.pz == 0.0 and p.landed


def test_drag_gives_terminal_velocity():
    cfg = AirframeConfig()
    p = QuadrotorPhysics(cfg, position=(0.0, 0.0, -5000.0))
    for _ in range(60000):
        p.step(0.002)
    lin, quad = cfg.drag_linear[2], cfg.drag_quadratic[2]
    # m g = lin v + quad v^2 at terminal speed
    v_term = (-lin + math.sqrt(lin * lin + 4 * quad * cfg.mass * cfg.gravity)) / (2 * quad)
    assert p.vz == pytest.approx(v_term, rel=1e-3)


def test_motors_at_hover_thrust_hold_altitude_and_lag_as_configured():
    cfg = AirframeConfig()
    p = QuadrotorPhysics(cfg, position=(0.0, 0.0, -2.0))
    hover_newton = cfg.mass * cfg.gravity / 4
    p.set_state((0.0, 0.0, -2.0), motor_thrusts=(hover_newton,) * 4)
    c = _command_for_thrust(cfg, hover_newton)
    p.set_motor_commands((c,) * 4)
    for _ in range(5000):
        p.step(0.001)
    assert p.pz == pytest.approx(-2.0, abs=1e-6)
    assert abs(p.vx) + abs(p.vy) + abs(p.wx) + abs(p.wy) + abs(p.wz) < 1e-9
    # Step the commands from idle to hover: thrust reaches 1 - 1/e after one time constant.
    p.set_state((0.0, 0.0, -2.0), motor_thrusts=(0.0,) * 4)
    tau = cfg.motor_time_constant
    for _ in range(int(round(tau / 0.001))):
        p.step(0.001)
    assert p.thrust[0] == pytest.approx(hover_newton * (1 - math.exp(-1)), rel=1e-9)


def _reference_derivative(cfg: AirframeConfig, commands):
    """The model of PAPER.md written independently with fields.rotation, for solve_ivp."""
    layout = np.array(cfg.motor_layout)
    j = np.array(cfg.inertia)
    k = cfg.thrust_curve
    target = cfg.motor_thrust_max * ((1 - k) * commands + k * commands ** 2)

    def f(_t, y):
        v, q, w, thrust = y[3:6], y[6:10], y[10:13], y[13:17]
        r = quat_to_matrix(q)
        vb = r.T @ (v - np.array(cfg.wind_ned))
        drag = -(np.array(cfg.drag_linear) + np.array(cfg.drag_quadratic) * np.abs(vb)) * vb
        force_b = drag - np.array([0, 0, thrust.sum()])
        a = r @ force_b / cfg.mass + np.array([0, 0, cfg.gravity])
        tau = np.array([-(layout[:, 1] * thrust).sum(), (layout[:, 0] * thrust).sum(),
                        (layout[:, 2] * cfg.drag_torque_coeff * thrust).sum()])
        w_dot = (tau - np.cross(w, j * w)) / j
        q_dot = 0.5 * quat_multiply(q, np.concatenate([[0.0], w]))
        return np.concatenate([v, a, q_dot, w_dot, (target - thrust) / cfg.motor_time_constant])

    return f


def _tumble(dt: float, duration: float, cfg: AirframeConfig, commands, y0) -> np.ndarray:
    p = QuadrotorPhysics(cfg)
    p.set_state(y0[0:3], y0[3:6], y0[6:10], y0[10:13], y0[13:17])
    p.set_motor_commands(tuple(commands))
    for _ in range(int(round(duration / dt))):
        p.step(dt)
    return np.array([p.px, p.py, p.pz, p.vx, p.vy, p.vz, p.qw, p.qx, p.qy, p.qz, p.wx, p.wy, p.wz])


def test_integration_converges_at_second_order_against_a_reference():
    cfg = AirframeConfig(wind_ned=(1.0, -0.5, 0.0))
    commands = np.array([0.62, 0.55, 0.60, 0.58])  # unbalanced: the body tumbles
    q0 = euler_to_quat(0.2, -0.1, 0.4)
    y0 = np.concatenate([[0.0, 0.0, -50.0], [1.0, 0.5, -0.2], q0, [0.5, -0.3, 0.8],
                         [2.0, 2.1, 1.9, 2.2]])
    duration = 2.0
    ref = solve_ivp(_reference_derivative(cfg, commands), (0, duration), y0, method="DOP853",
                    rtol=1e-12, atol=1e-12).y[:13, -1]
    errors = []
    for dt in (0.004, 0.002, 0.001, 0.0005):
        y = _tumble(dt, duration, cfg, commands, y0)
        errors.append(np.abs(y - ref).max())
    orders = [math.log2(a / b) for a, b in zip(errors, errors[1:])]
    print("max-norm state error by dt (4, 2, 1, 0.5 ms):", errors, "observed orders:", orders)
    assert all(1.8 < o < 2.3 for o in orders), (errors, orders)
    assert errors[2] < 1e-3  # at 1 kHz, after 2 s of tumbling at up to several rad/s


def test_attitude_norm_and_rotational_invariants_do_not_drift():
    # Torque-free spinning body (thrust balanced, no drag): |q|, energy and angular
    # momentum in the world frame are invariants of the exact flow.
    cfg = AirframeConfig(inertia=(0.004, 0.006, 0.009), drag_torque_coeff=0.0,
                         drag_linear=(0, 0, 0), drag_quadratic=(0, 0, 0))
    p = QuadrotorPhysics(cfg)
    w0 = np.array([3.0, 0.1, 1.0])  # near the unstable intermediate axis: a hard case
    p.set_state((0.0, 0.0, -1e6), q=(1.0, 0.0, 0.0, 0.0), rates=tuple(w0))
    j = np.array(cfg.inertia)
    e0 = 0.5 * (j * w0 ** 2).sum()
    h0 = quat_to_matrix(np.array([1.0, 0, 0, 0])) @ (j * w0)
    for _ in range(60000):  # 60 s at 1 kHz
        p.step(0.001)
    q = np.array([p.qw, p.qx, p.qy, p.qz])
    w = np.array([p.wx, p.wy, p.wz])
    norm_drift = abs(np.linalg.norm(q) - 1.0)
    e_drift = abs(0.5 * (j * w ** 2).sum() - e0) / e0
    h_drift = np.linalg.norm(quat_to_matrix(q) @ (j * w) - h0) / np.linalg.norm(h0)
    print(f"after 60 s at 1 kHz: |q| drift {norm_drift:.2e}, energy {e_drift:.2e}, "
          f"momentum {h_drift:.2e}")
    assert norm_drift < 1e-12
    assert e_drift < 1e-3 and h_drift < 1e-3


def _flying_px4() -> Vehicle:
    """A tuned PX4-profile vehicle (its MPC_THR_HOVER and THR_MDL_FAC the airframe's) in
    OFFBOARD, hovering at 2 m, with perfect vision fused."""
    from test_plant_sensors import _hovering

    return _hovering(CoreConfig(tuning=Tuning.exact()))


def _fly(v: Vehicle, sp: AttitudeTarget, duration: float, log=None):
    t_end = v.t + duration
    next_sp = v.t
    while v.t < t_end - 1e-9:
        if v.t >= next_sp - 1e-9:
            v.external_pose(vision_pose(v.truth()))
            v.set_attitude_target(sp)
            next_sp += 0.02  # 50 Hz, as a companion streams
        v.step(0.001)
        if log is not None:
            log.append((v.t, v.truth()))


def test_hover_thrust_holds_altitude_in_offboard():
    """On a tuned vehicle MPC_THR_HOVER hovers (an untuned one: test_plant_variation)."""
    v = _flying_px4()
    hover = v.params["MPC_THR_HOVER"]
    _fly(v, AttitudeTarget(7, (1.0, 0.0, 0.0, 0.0), (0, 0, 0), hover), 5.0)
    t = v.truth()
    assert t.position[2] == pytest.approx(-2.0, abs=0.05)
    assert abs(t.velocity[2]) < 0.02
    # and more thrust climbs
    _fly(v, AttitudeTarget(7, (1.0, 0.0, 0.0, 0.0), (0, 0, 0), hover + 0.1), 1.0)
    assert v.truth().velocity[2] < -1.0


def _first_crossing(log, value_of, level):
    for t, s in log:
        if value_of(s) >= level:
            return t
    return math.inf


def test_attitude_step_response_matches_the_attitude_gain():
    v = _flying_px4()
    hover = v.params["MPC_THR_HOVER"]
    step = math.radians(10.0)
    q_sp = tuple(float(x) for x in euler_to_quat(step, 0.0, 0.0))
    t0, log = v.t, []
    _fly(v, AttitudeTarget(7, q_sp, (0, 0, 0), hover / math.cos(step)), 1.5, log)
    roll = lambda s: float(quat_to_euler(s.q)[0])
    t63 = _first_crossing(log, roll, (1 - math.exp(-1)) * step) - t0
    peak = max(roll(s) for _, s in log)
    final = roll(log[-1][1])
    # First-order outer loop with gain MC_ROLL_P = 6.5 1/s (time constant 0.154 s) behind a
    # ~22 rad/s rate loop and 30 ms motors: expect 0.15..0.3 s.
    print(f"attitude step: t63 {t63:.3f} s, overshoot {100 * (peak / step - 1):.1f} %")
    assert 0.12 < t63 < 0.3
    assert peak < 1.15 * step
    assert final == pytest.approx(step, abs=math.radians(0.5))


def test_rate_step_response_matches_the_rate_bandwidth():
    v = _flying_px4()
    hover = v.params["MPC_THR_HOVER"]
    rate = 1.0
    t0, log = v.t, []
    _fly(v, AttitudeTarget(128, (1, 0, 0, 0), (rate, 0.0, 0.0), hover), 0.5, log)
    t63 = _first_crossing(log, lambda s: s.rates[0], (1 - math.exp(-1)) * rate) - t0
    final = log[-1][1].rates[0]
    bandwidth = v.core.rate_ctrl.gains.p[0]
    print(f"rate step: t63 {t63:.3f} s (1/bandwidth {1 / bandwidth:.3f} s)")
    # Rate loop: P = 22 rad/s behind 30 ms motors and a 4 ms sample: about 1/P + lag.
    assert 0.5 / bandwidth < t63 < 3.0 / bandwidth
    assert final == pytest.approx(rate, abs=0.05)


def test_mixer_keeps_collective_thrust_when_torque_saturates():
    cfg = AirframeConfig()
    m = Mixer(cfg, cfg.thrust_curve)
    k = cfg.thrust_curve
    frac = lambda c: (1 - k) * c + k * c * c
    cmds = m.mix(0.5, (2.0, 0.0, 0.5), armed=True)  # far beyond roll and yaw authority
    assert m.saturated
    assert sum(frac(c) for c in cmds) / 4 == pytest.approx(0.5, abs=1e-9)
    assert all(0.0 <= c <= 1.0 for c in cmds)
    # Roll demand is kept in direction: left motors (2, 3) push harder for +roll.
    assert frac(cmds[1]) > frac(cmds[0]) and frac(cmds[2]) > frac(cmds[3])
    # Unsaturated: the torque is produced exactly.
    cmds = m.mix(0.5, (0.05, -0.03, 0.01), armed=True)
    assert not m.saturated
    layout = cfg.motor_layout
    f = [frac(c) * cfg.motor_thrust_max for c in cmds]
    assert -sum(y * fi for (_, y, _), fi in zip(layout, f)) == pytest.approx(0.05, abs=1e-9)
    assert sum(x * fi for (x, _, _), fi in zip(layout, f)) == pytest.approx(-0.03, abs=1e-9)
    assert sum(s * cfg.drag_torque_coeff * fi for (_, _, s), fi in zip(layout, f)) == \
        pytest.approx(0.01, abs=1e-9)


def test_scalar_attitude_error_agrees_with_fields_rotation():
    rng = np.random.default_rng(3)
    ctrl = AttitudeController(gains=(1.0, 1.0, 1.0), yaw_weight=1.0,
                              rate_limits=(1e9, 1e9, 1e9))
    for _ in range(200):
        q = euler_to_quat(*rng.uniform(-1.0, 1.0, 3))
        qd = euler_to_quat(*rng.uniform(-1.0, 1.0, 3))
        # With yaw weight 1 PX4's law reduces to 2 sign(w) imag(q^-1 qd).
        qe = quat_multiply(q * np.array([1, -1, -1, -1]), qd)
        expected = 2.0 * np.sign(qe[0]) * qe[1:]
        got = ctrl.update(tuple(q), tuple(qd))
        np.testing.assert_allclose(got, expected, atol=1e-12)
