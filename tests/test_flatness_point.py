"""The per-tick float forms of the flatness maps against the general ones, within the
rounding that separates two codes of the same formulas (tests/ulps.py):
:func:`endogenous_attitude` against :func:`endogenous_point` (itself checked against the
vectorised transform and numerical differentiation in test_flatness), and
:func:`velocity_yaw_point` against the numpy :func:`velocity_yaw`."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fields.flatness import G0, endogenous_attitude, endogenous_point, velocity_yaw, velocity_yaw_point
from ulps import assert_ulps

M, J = 0.8, (4.9e-3, 5.3e-3, 8.8e-3)


def _flows(rng, n: int):
    for i in range(n):
        scale = (0.0, 0.1, 1.0, 4.0)[i % 4]
        v = rng.normal(0, 1.5, 3)
        a = rng.normal(0, 3.0, 3) * max(scale, 0.2)
        if i % 7 == 0:
            a[2] = G0 + abs(a[2])  # accelerating down beyond g: inverted attitude
        j, s = rng.normal(0, 5.0 * scale, 3), rng.normal(0, 20.0 * scale, 3)
        yield tuple(np.concatenate([v, a, j, s]).tolist())
    yield (0.0,) * 12  # a hold
    yield (0.0, 0.0, 0.0, 0.3, 0.0, 0.0) + (0.0,) * 6


def assert_attitude(got: tuple, want: tuple) -> None:
    """endogenous_attitude's (q, w, w', thrust) against endogenous_point's. Both take the
    rotation's series from the same generated jets on the same floats (the same code
    twice); from there two codes of the same expressions in the same order, apart only
    where one side fused an a*b+c (a compiler may; CPython does not), by 1 ulp of the
    products' magnitude each, and by a rounding wherever operands already differ."""
    (q, w, wd, thrust), (q0, w0, wd0, thrust0) = got, want
    rate = math.hypot(*w0)
    # q: the one fusable sum before the angles, theta's w0^2 + r0^2 (1 ulp), reaches theta
    # through sqrt and atan2 with their roundings as under 2 ulps of 1, theta/2 as under 1;
    # cos or sin (+0.5), the products of three (+1) and their sum (+0.5): 3, so 4 of 1.
    assert_ulps(q, q0, 4, scale=1.0)
    # w: dots of three b_i . b_j' (2 fusable sums) whose terms add up to |b_j'| <= |w|.
    assert_ulps(w, w0, 2, scale=rate)
    # w': two such dots of b_i . b_j''/2 (2 each) and their difference (1); the terms add
    # up to (|b_i''| + |b_j''|)/2 <= |w'| + |w|^2.
    assert_ulps(wd, wd0, 5, scale=math.hypot(*wd0) + rate * rate)
    # thrust: m |t|, one product of the same floats; 1 ulp is only the nudge's margin.
    assert_ulps(thrust, thrust0, 1)


@pytest.mark.parametrize("yaw_kind", ["fixed", "moving"])
def test_endogenous_attitude_is_endogenous_points_quaternion_rates_and_thrust(yaw_kind):
    rng = np.random.default_rng(5 if yaw_kind == "fixed" else 6)
    for flow in _flows(rng, 1500):
        psi = float(rng.uniform(-math.pi, math.pi))
        yaw = (psi, 0.0, 0.0) if yaw_kind == "fixed" else (psi, float(rng.normal(0, 1)),
                                                            float(rng.normal(0, 3)))
        _, q, _, w, wd, thrust, _ = endogenous_point(flow, yaw, M, J)
        assert_attitude(endogenous_attitude(flow, yaw, M), (q, w, wd, thrust))
    # Undefined (a NaN in the flow) stays undefined, on both sides.
    flow = (math.nan,) + (0.1,) * 11
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, (0.2, 0.0, 0.0), M, J)
    assert_attitude(endogenous_attitude(flow, (0.2, 0.0, 0.0), M), (q, w, wd, thrust))
    # The bounds tell a real difference: the snap (w' alone depends on it) 1e-12 off.
    flow = (0.5, -0.3, 0.1, 1.0, 0.5, -2.0, 3.0, -1.0, 0.5, 10.0, 5.0, -8.0)
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, (0.3, 0.2, 0.1), M, J)
    off = flow[:9] + tuple(s * (1 + 1e-12) for s in flow[9:])
    with pytest.raises(AssertionError):
        assert_attitude(endogenous_attitude(off, (0.3, 0.2, 0.1), M), (q, w, wd, thrust))


def yaw_rate_scales(flow: tuple, min_speed: float = 0.2) -> tuple:
    """The terms' magnitudes of psi' and psi'' (velocity_yaw's formulas), 0 below
    min_speed (where both are the constant 0)."""
    vx, vy, _, ax, ay, _, jx, jy = flow[0:8]
    h = vx * vx + vy * vy
    if not h >= min_speed * min_speed:
        return 0.0, 0.0
    sc, sa = abs(vx * ay) + abs(vy * ax), abs(vx * jy) + abs(vy * jx)
    sb = abs(vx * ax) + abs(vy * ay)
    return sc / h, (sa * h + 2 * sc * sb) / (h * h)


def assert_yaw_rates(got: tuple, want: tuple, flow: tuple, min_speed: float = 0.2) -> None:
    """(psi', psi'') of velocity_yaw_point against velocity_yaw's: the same formulas in the
    same order, apart only by a fused a*b+c (1 ulp of the products' magnitude each) and
    the roundings after one. psi' = c/h: c's 1 ulp, h's 1, the quotient's rounding 1: 3
    ulps of the terms over h. psi'' = (A h - 2 c B)/h^2: A's, B's, c's and h's 1 each, so
    3 in each product and 4 with the numerator's rounding; h^2's 3 and the quotient's 1:
    8 ulps of the terms over h^2."""
    s1, s2 = yaw_rate_scales(flow, min_speed)
    assert_ulps(got[0], want[0], 3, scale=s1)
    assert_ulps(got[1], want[1], 8, scale=s2)


def test_velocity_yaw_point_is_velocity_yaw():
    rng = np.random.default_rng(9)
    min_speed = 0.2
    for i in range(4000):
        speed = (0.0, 0.05, 0.2, 1.0, 3.0)[i % 5]
        flow = rng.normal(0, 1.0, 12)
        flow[0:2] *= speed / max(np.hypot(*flow[0:2]), 1e-300)
        if i % 5 == 2:
            flow[0:2] = (min_speed, 0.0) if i % 2 else (0.0, -min_speed)  # the threshold itself
        flow = tuple(flow.tolist())
        fallback = float(rng.uniform(-math.pi, math.pi))
        want = tuple(float(x) for x in velocity_yaw(np.array(flow).reshape(4, 3), fallback, min_speed))
        got = velocity_yaw_point(flow, fallback, min_speed)
        assert all(type(x) is float for x in got)
        assert_yaw_rates(got[1:], want[1:], flow, min_speed)
        # psi: numpy's arctan2 (its AVX-512 kernel here) and libm's, each within 1 ulp of
        # the correctly rounded angle (numpy's float64 validation sets, glibc's error
        # table), so within 2 of each other.
        assert_ulps(got[0], want[0], 2)
    # The bound tells a real difference: vx off by one part in 1e12 turns psi by more.
    flow = (1.0, 0.5) + (0.3,) * 10
    want = float(velocity_yaw(np.reshape(flow, (4, 3)))[0])
    with pytest.raises(AssertionError):
        assert_ulps(velocity_yaw_point((1.0 + 1e-12,) + flow[1:])[0], want, 2)
    # ... and the jerk one part in 1e12 off turns psi'' by more than its bound.
    want = tuple(float(x) for x in velocity_yaw(np.reshape(flow, (4, 3))))
    off = flow[:6] + tuple(x * (1 + 1e-12) for x in flow[6:])
    with pytest.raises(AssertionError):
        assert_yaw_rates(velocity_yaw_point(off)[1:], want[1:], flow)
