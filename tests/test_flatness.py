"""The endogenous transform against numerical differentiation along integrated flows."""
import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fields import from_spec
from fields.flatness import FlatState, YawMode, endogenous, endogenous_point, velocity_yaw
from fields.paper import limit_cycle
from fields.rotation import quat_to_matrix
from ulps import assert_ulps

M, J = 0.8, (4.9e-3, 5.3e-3, 8.8e-3)
OBSTACLE = {"type": "sum", "terms": [
    {"type": "attractor", "at": [2.4, 2.0, -0.8], "amplitude": 3.0, "sigma": 1.5},
    {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 1.0, "sigma": 0.5, "min_distance": 0.2}]}


def integrated(spec, p0, t1=2.0, n=4001):
    f = from_spec(spec)
    sol = solve_ivp(lambda t, x: f.velocity(x), (0.0, t1), p0, method="DOP853",
                    rtol=1e-12, atol=1e-12, dense_output=True)
    ts = np.linspace(0.0, t1, n)
    return f, ts, sol.sol(ts).T


@pytest.mark.parametrize("spec, p0", [(limit_cycle(1.4), [0.5, 0.5, -0.2]),
                                      (OBSTACLE, [0.0, 0.3, -0.4])], ids=["limit_cycle", "obstacle"])
@pytest.mark.parametrize("yaw", [YawMode("fixed", 0.4), YawMode("velocity")], ids=["fixed", "velocity"])
def test_rates_and_torque_match_numerical_differentiation(spec, p0, yaw):
    f, ts, path = integrated(spec, p0)
    d = f.flow(path)
    # The flow derivatives are the time derivatives of the integrated path.
    dt = ts[1] - ts[0]
    acc_num = np.gradient(np.gradient(path, dt, axis=0), dt, axis=0)
    assert np.abs(acc_num[5:-5] - d[1][5:-5]).max() < 1e-4 * max(1.0, np.abs(d[1]).max())
    st = endogenous(d, yaw, M, J)
    R = st.rotation
    Rdot = np.gradient(R, dt, axis=0)
    Om = np.einsum("nji,njk->nik", R, Rdot)
    w_num = np.stack([Om[:, 2, 1], Om[:, 0, 2], Om[:, 1, 0]], axis=-1)
    scale = max(1.0, np.abs(st.body_rates).max())
    assert np.abs(w_num[5:-5] - st.body_rates[5:-5]).max() < 1e-5 * scale
    wd_num = np.gradient(st.body_rates, dt, axis=0)
    assert np.abs(wd_num[5:-5] - st.body_accel[5:-5]).max() < 1e-5 * max(1.0, np.abs(st.body_accel).max())
    # Newton-Euler: the torque reproduces the angular acceleration.
    Jm = np.diag(J)
    wd_from_tau = np.linalg.solve(Jm, (st.torque - np.cross(st.body_rates, st.body_rates @ Jm.T)).T).T
    assert np.allclose(wd_from_tau, st.body_accel, atol=1e-9)
    # Thrust along -b3 gives the flow's acceleration: m a = m g e3 - f R e3.
    a = 9.80665 * np.array([0, 0, 1.0]) - st.thrust[:, None] * R[:, :, 2] / M
    assert np.allclose(a, d[1], atol=1e-9)
    assert np.allclose(quat_to_matrix(st.quaternion), R, atol=1e-12)
    if yaw.kind == "fixed":
        assert np.allclose(st.euler[:, 2], 0.4)
    else:  # the nose follows the horizontal velocity
        heading = np.arctan2(d[0][:, 1], d[0][:, 0])
        assert np.allclose(np.angle(np.exp(1j * (st.euler[:, 2] - heading))), 0, atol=1e-9)


def test_hover_is_level_with_weight_thrust():
    st = endogenous(np.zeros((4, 3)), (0.7, 0.0, 0.0), M, J)
    assert np.allclose(st.euler, [0.0, 0.0, 0.7], atol=1e-15)
    assert st.thrust == pytest.approx(M * 9.80665)
    assert np.allclose(st.body_rates, 0) and np.allclose(st.torque, 0)
    assert np.allclose(st.quaternion, [math.cos(0.35), 0, 0, math.sin(0.35)])


def test_pure_yaw_motion_gives_yaw_rate_and_torque():
    st = endogenous(np.zeros((4, 3)), (0.0, 0.5, 2.0), M, J)
    assert np.allclose(st.body_rates, [0, 0, 0.5]) and np.allclose(st.body_accel, [0, 0, 2.0])
    assert np.allclose(st.torque, [0, 0, 2.0 * 8.8e-3])


def test_single_point_equals_vectorised_and_point_form():
    f = from_spec(limit_cycle(1.4))
    pts = np.array([[0.5, 0.5, -0.3], [1.9, 1.5, -0.5], [0.9, 2.4, -0.6]])
    yaw = (0.2, 0.1, -0.3)
    many = endogenous(f.flow(pts), yaw, M, J)
    for i, p in enumerate(pts):
        one = endogenous(f.flow(p), yaw, M, J)
        row = FlatState(*(np.asarray(getattr(many, k.name))[i] for k in dataclasses.fields(FlatState)))
        # Euler angles from numpy's arctan2 (here its AVX-512 kernel) and libm's, each
        # within 1 ulp of the correctly rounded angle: 2 apart. Their quaternion: three
        # angles up to 2 ulps of pi apart, halved (3 pi ulps of 1), through cos and sin
        # 2 ulps apart in products of three: 16.
        assert_ulps(row.euler, one.euler, 2)
        assert_ulps(row.quaternion, one.quaternion, 16, scale=1.0)
        # The rest: the same operations on arrays and on floats but for the heading's cos
        # and sin (numpy's and libm's, 2 ulps apart: the body axes turned by as much), so
        # 4 ulps of each quantity's terms: unit axes, |w|, |w'| + |w|^2 (w' is made of
        # b_i . b_j''), and for the torque J w' + w x J w those times J.
        w, wd = np.linalg.norm(one.body_rates), np.linalg.norm(one.body_accel)
        assert_ulps(dataclasses.replace(row, euler=one.euler, quaternion=one.quaternion), one, 4,
                    scale={"rotation": 1.0, "body_rates": w, "body_accel": wd + w * w,
                           "torque": max(J) * (wd + 3 * w * w)})
        # One point's endogenous is endogenous_point: the same code, to the bit.
        _, q, _, _, _, thrust, tau = endogenous_point(tuple(f.flow(p).ravel()), yaw, M, J)
        assert (q, tau, thrust) == (tuple(one.quaternion), tuple(one.torque), one.thrust)


def test_velocity_yaw_below_min_speed_holds_fallback():
    d = np.zeros((4, 2, 3))
    d[0, 0] = [0.05, 0.0, 0.0]  # too slow: undefined heading
    d[0, 1] = [0.0, 1.0, 0.0]
    d[1, 1] = [-1.0, 0.0, 0.0]  # turning left on a unit circle at 1 m/s
    psi, psi_d, psi_dd = velocity_yaw(d, fallback=1.2, min_speed=0.2)
    assert psi[0] == 1.2 and psi_d[0] == 0 and psi_dd[0] == 0
    assert psi[1] == pytest.approx(math.pi / 2) and psi_d[1] == pytest.approx(1.0)


def test_bad_arguments():
    with pytest.raises(TypeError, match="mass"):
        endogenous(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="shape"):
        endogenous(np.zeros((3, 3)), mass=1, inertia=J)
    with pytest.raises(ValueError, match="inertia"):
        endogenous(np.zeros((4, 3)), mass=1, inertia=(1, 2))
    with pytest.raises(ValueError, match="yaw mode"):
        YawMode("spin")
