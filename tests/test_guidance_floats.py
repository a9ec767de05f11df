"""The following tick's float paths against their general forms: the field-following
reference against the composition of the general pieces (order-4 flow at both drift
points, the numpy velocity yaw, endogenous_point), the virtual point's Taylor step
against its numpy formula, and the supervisor's geofence test against the zip over
the axes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.flight.guidance import _DRIFT_STEP, FieldGuidance
from companion.flight.supervisor import Supervisor
from companion.flight.values import Estimate, Health, Reference
from fields import from_spec
from fields.flatness import G0, YawMode, endogenous_point, velocity_yaw
from fields.paper import limit_cycle, obstacle

M, J = 0.8, (4.9e-3, 5.3e-3, 8.8e-3)


def _estimate(rng) -> Estimate:
    return Estimate(0.0, tuple(rng.uniform([-1, -1, -1.5], [3, 3, 0]).tolist()),
                    tuple(rng.normal(0, 1.0, 3).tolist()), (1.0, 0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0), Health.FRESH)


def _general_reference(field, est: Estimate, yaw_mode: YawMode, held: float) -> tuple:
    """The reference at the estimate from the general pieces; (reference, held yaw)."""
    f4 = field.evaluator(4)
    p = tuple(float(x) for x in est.position)
    flow = f4(*p)
    if yaw_mode.kind == "fixed":
        yaw = (yaw_mode.psi, 0.0, 0.0)
    else:
        yaw = tuple(float(x) for x in velocity_yaw(np.array(flow).reshape(4, 3), held,
                                                   yaw_mode.min_speed))
        held = yaw[0]
    ev = np.array(est.velocity) - np.array(flow[0:3])
    f2 = f4(*(np.array(p) + _DRIFT_STEP * ev).tolist())
    d = (np.array(f2[0:6]) - np.array(flow[0:6])) / _DRIFT_STEP
    drift = (tuple(ev.tolist()), tuple(d[0:3].tolist()), tuple(d[3:6].tolist()))
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, yaw, M, J, G0)
    return Reference(p, flow[0:3], flow[3:6], flow[6:9], flow[9:12], yaw[0], yaw[1], yaw[2],
                     q, w, wd, thrust, drift), held


@pytest.mark.parametrize("spec", [limit_cycle(1.4), obstacle()], ids=["limit_cycle", "obstacle"])
@pytest.mark.parametrize("yaw_mode", [YawMode("fixed", 0.4), YawMode("velocity", 0.0, 0.2)],
                         ids=["fixed", "velocity"])
def test_following_reference_is_the_general_composition(spec, yaw_mode):
    field = from_spec(spec)
    g = FieldGuidance(field, yaw_mode, M, J, G0)
    g.start(Estimate(0.0, (0.0, 0.0, -0.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                     (0.0, 0.0, 0.0), Health.FRESH), 0.7)
    held = 0.7
    rng = np.random.default_rng(2)
    for _ in range(500):
        est = _estimate(rng)
        want, held = _general_reference(field, est, yaw_mode, held)
        assert g.reference(est, 0.005) == want
        assert g.held_yaw == held


def test_virtual_point_steps_as_the_numpy_formula():
    field = from_spec(limit_cycle(1.4))
    g = FieldGuidance(field, YawMode("fixed", 0.0), M, J, G0, virtual=True, leash=0.3)
    rng = np.random.default_rng(4)
    est = _estimate(rng)
    g.start(est, 0.0)
    point = np.array(est.position, dtype=float)
    f4 = field.evaluator(4)
    for i in range(400):
        est = Estimate(0.0, tuple((point + rng.normal(0, 0.25, 3)).tolist()), (0.0, 0.0, 0.0),
                       (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), Health.FRESH)
        dt = (0.002, 0.005, 0.05)[i % 3]
        flow = f4(*point.tolist())
        ref = g.reference(est, dt)
        assert ref.position == tuple(point.tolist())
        lag = float(np.linalg.norm(point - np.asarray(est.position)))
        k = 1.0 if lag <= 0.3 else max(0.0, 2.0 - lag / 0.3)
        h = k * dt
        v, a, j = np.array(flow[0:3]), np.array(flow[3:6]), np.array(flow[6:9])
        point = point + v * h + a * (h * h / 2) + j * (h ** 3 / 6)
        assert g.point == tuple(point.tolist())


def test_geofence_test_is_the_zip_over_the_axes():
    sup = Supervisor(geofence_min=(-3.0, -2.0, -2.5), geofence_max=(5.0, 4.0, 0.2))
    rng = np.random.default_rng(8)
    points = rng.uniform(-6, 6, (3000, 3)).tolist()
    points += [list(sup.geofence_min), list(sup.geofence_max), [5.0, 0.0, math.nan],
               [math.inf, 0.0, 0.0], [-3.0, 4.0, 0.2]]
    for p in points:
        want = all(lo <= x <= hi for x, lo, hi in zip(p, sup.geofence_min, sup.geofence_max))
        assert sup.inside_fence(p) is want
        assert sup.inside_fence(tuple(p)) is want
        assert sup.inside_fence(np.array(p)) == want


def test_a_prepared_field_builds_its_guidance_without_compiling():
    """FieldGuidance.prepare (called where a field is built, off the control loop)
    compiles every order the guidance evaluates: building the guidance on the loop then
    compiles nothing (the compiled code is cached per spec)."""
    from fields.field import _compiled

    spec = {"type": "sum", "terms": [limit_cycle(1.3), {"type": "repeller", "at": [0.37, 1.91, -1.0],
                                                        "amplitude": 1.7, "sigma": 0.55}]}
    yaw = YawMode("fixed", 0.0)
    fresh = from_spec(spec)
    misses = _compiled.cache_info().misses
    FieldGuidance(fresh, yaw, 0.8, np.diag([0.005, 0.005, 0.009]), G0)
    assert _compiled.cache_info().misses - misses == len(FieldGuidance.ORDERS)  # unprepared: on the loop
    spec["terms"][1]["at"] = [0.42, 1.91, -1.0]  # another spec: nothing cached for it
    prepared = FieldGuidance.prepare(from_spec(spec))
    misses = _compiled.cache_info().misses
    FieldGuidance(prepared, yaw, 0.8, np.diag([0.005, 0.005, 0.009]), G0)
    assert _compiled.cache_info().misses == misses
