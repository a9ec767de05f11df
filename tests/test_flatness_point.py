"""The per-tick float forms of the flatness maps against the general ones, to the bit:
:func:`endogenous_attitude` against :func:`endogenous_point` (itself checked against the
vectorised transform and numerical differentiation in test_flatness), and
:func:`velocity_yaw_point` against the numpy :func:`velocity_yaw`."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from fields.flatness import G0, endogenous_attitude, endogenous_point, velocity_yaw, velocity_yaw_point

M, J = 0.8, (4.9e-3, 5.3e-3, 8.8e-3)


def bits(values) -> tuple:
    """Every float as its bit pattern (so NaN equals NaN and -0.0 differs from 0.0)."""
    out = []
    for v in values:
        if isinstance(v, tuple):
            out.append(bits(v))
        else:
            out.append(struct.pack("<d", float(v)))
    return tuple(out)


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


@pytest.mark.parametrize("yaw_kind", ["fixed", "moving"])
def test_endogenous_attitude_is_endogenous_points_quaternion_rates_and_thrust(yaw_kind):
    rng = np.random.default_rng(5 if yaw_kind == "fixed" else 6)
    for flow in _flows(rng, 1500):
        psi = float(rng.uniform(-math.pi, math.pi))
        yaw = (psi, 0.0, 0.0) if yaw_kind == "fixed" else (psi, float(rng.normal(0, 1)),
                                                            float(rng.normal(0, 3)))
        _, q, _, w, wd, thrust, _ = endogenous_point(flow, yaw, M, J)
        assert bits(endogenous_attitude(flow, yaw, M)) == bits((q, w, wd, thrust))
    # Undefined (a NaN in the flow) stays undefined the same way.
    flow = (math.nan,) + (0.1,) * 11
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, (0.2, 0.0, 0.0), M, J)
    assert bits(endogenous_attitude(flow, (0.2, 0.0, 0.0), M)) == bits((q, w, wd, thrust))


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
        assert bits(got) == bits(want)
