"""The following tick's float paths against their general forms: the field-following
reference against the composition of the general pieces (order-4 flow at both drift
points, the numpy velocity yaw, endogenous_point), the virtual point's Taylor step
against its numpy formula, and the supervisor's geofence test against the zip over
the axes. Within rounding (tests/ulps.py), the bound next to each check; to the bit only
where the same code runs twice on the same floats (the flow at the estimate)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.flight.guidance import _DRIFT_STEP, FieldGuidance
from companion.flight.supervisor import Supervisor
from companion.flight.values import Estimate, Health, Reference
from fields import from_spec
from fields.flatness import G0, YawMode, endogenous_point, velocity_yaw
from fields.paper import limit_cycle, obstacle
from test_flatness_point import assert_yaw_rates, yaw_rate_scales
from ulps import assert_ulps

M, J = 0.8, (4.9e-3, 5.3e-3, 8.8e-3)


def _estimate(rng) -> Estimate:
    return Estimate(0.0, tuple(rng.uniform([-1, -1, -1.5], [3, 3, 0]).tolist()),
                    tuple(rng.normal(0, 1.0, 3).tolist()), (1.0, 0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0), Health.FRESH)


def _general_reference(field, est: Estimate, yaw_mode: YawMode, held: float,
                       second=None) -> tuple:
    """The reference at the estimate from the general pieces: (reference, held yaw, the
    drift's second point, the magnitudes of the drift's terms). ``second``: evaluate the
    drift there (the tick's own second point), not at the one computed here."""
    f4 = field.evaluator(4)
    p = tuple(float(x) for x in est.position)
    flow = f4(*p)
    if yaw_mode.kind == "fixed":
        yaw = (yaw_mode.psi, 0.0, 0.0)
    else:
        yaw = tuple(float(x) for x in velocity_yaw(np.array(flow).reshape(4, 3), held,
                                                   yaw_mode.min_speed))
        held = yaw[0]
    v, V = np.array(est.velocity), np.array(flow[0:3])
    ev = v - V
    point2 = np.array(p) + _DRIFT_STEP * ev
    f2 = np.array(f4(*(point2.tolist() if second is None else second))[0:6])
    d = (f2 - np.array(flow[0:6])) / _DRIFT_STEP
    drift = (tuple(ev.tolist()), tuple(d[0:3].tolist()), tuple(d[3:6].tolist()))
    _, q, _, w, wd, thrust, _ = endogenous_point(flow, yaw, M, J, G0)
    terms = (np.maximum(np.abs(v), np.abs(V)),  # e = v - V
             (np.abs(f2) + np.abs(flow[0:6])) / _DRIFT_STEP,  # d = (f2 - F) / h
             np.abs(p) + _DRIFT_STEP * np.abs(ev))  # the second point p + h e
    return (Reference(p, flow[0:3], flow[3:6], flow[6:9], flow[9:12], yaw[0], yaw[1], yaw[2],
                      q, w, wd, thrust, drift), held, tuple(point2.tolist()), terms)


def _each(got, want, n_ulps, scales) -> None:
    """assert_ulps element by element, each with its own scale."""
    for x, y, s in zip(np.ravel(got), np.ravel(want), np.ravel(scales), strict=True):
        assert_ulps(float(x), float(y), n_ulps, scale=float(s))


def assert_same_reference(got: Reference, want: Reference, yaw_mode: YawMode, terms) -> None:
    # The point and the flow: the same floats, from the same order-4 code twice.
    assert (got.position, got.velocity, got.acceleration, got.jerk, got.snap) == \
        (want.position, want.velocity, want.acceleration, want.jerk, want.snap)
    # The heading: numpy's arctan2 (velocity_yaw; its AVX-512 kernel here) and libm's,
    # each within 1 ulp of the correctly rounded angle, so within 2 of each other.
    assert_ulps(got.yaw, want.yaw, 2)
    s1 = s2 = 0.0  # psi' and psi'': constants of a fixed heading
    if yaw_mode.kind == "velocity":  # velocity_yaw_point against velocity_yaw: 3 and 8
        flow = want.velocity + want.acceleration + want.jerk  # v, a, jerk: psi's inputs
        assert_yaw_rates((got.yaw_rate, got.yaw_accel), (want.yaw_rate, want.yaw_accel),
                         flow, yaw_mode.min_speed)
        s1, s2 = yaw_rate_scales(flow, yaw_mode.min_speed)
    else:
        assert (got.yaw_rate, got.yaw_accel) == (want.yaw_rate, want.yaw_accel) == (0.0, 0.0)
    # A heading turned by d <= 2 ulps of pi (2 pi eps) turns the body axes by d: the
    # quaternion by d/2 (pi ulps of 1), the rates by d |w| (2 pi ulps of |w|), the
    # angular acceleration by as many of its terms' (b_i . b_j'', |b''| <= |w'| + |w|^2);
    # endogenous_attitude's code against endogenous_point's adds 4, 2 and 5 of these
    # (test_flatness_point); psi' and psi'' (3 and 8 ulps of their terms') enter the rates
    # once and the acceleration once, and psi' times |w|: 8 ulps of 1 for q, 12 of the
    # terms for the rates and the acceleration.
    w = math.hypot(*want.body_rates)
    assert_ulps(got.q, want.q, 8, scale=1.0)
    assert_ulps(got.body_rates, want.body_rates, 12, scale=w + s1)
    assert_ulps(got.body_accel, want.body_accel, 12,
                scale=math.hypot(*want.body_accel) + w * w + s2 + w * s1)
    # m |t|: one product of the same floats (|t| owes nothing to the heading); 1 ulp is
    # only the nudge's margin.
    assert_ulps(got.thrust, want.thrust, 1)
    # The drift: e = v - V, one subtraction of the same floats (1 ulp: the margin); its
    # rates (f2 - F)/h from the tick's own second point, f2 within 1 ulp (order 2 against
    # order 4, test_fields_orders), then the difference's and the quotient's roundings:
    # 3 ulps of (|f2| + |F|)/h.
    _each(got.drift[0], want.drift[0], 1, terms[0])
    _each(got.drift[1:], want.drift[1:], 3, terms[1])


@pytest.mark.parametrize("spec", [limit_cycle(1.4), obstacle()], ids=["limit_cycle", "obstacle"])
@pytest.mark.parametrize("yaw_mode", [YawMode("fixed", 0.4), YawMode("velocity", 0.0, 0.2)],
                         ids=["fixed", "velocity"])
def test_following_reference_is_the_general_composition(spec, yaw_mode):
    field = from_spec(spec)
    g = FieldGuidance(field, yaw_mode, M, J, G0)
    g.start(Estimate(0.0, (0.0, 0.0, -0.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                     (0.0, 0.0, 0.0), Health.FRESH), 0.7)
    seconds, flow2 = [], g._flow2
    g._flow2 = lambda *x: seconds.append(x) or flow2(*x)  # where the tick takes the drift
    held = 0.7
    rng = np.random.default_rng(2)
    for i in range(500):
        est = _estimate(rng)
        got = g.reference(est, 0.005)
        assert len(seconds) == i + 1
        want, held, second, terms = _general_reference(field, est, yaw_mode, held, seconds[-1])
        # The second point p + h e: one a*b+c a side, fused or not (e as below): 1 ulp
        # of |p| + h |e|.
        _each(seconds[-1], second, 1, terms[2])
        assert_same_reference(got, want, yaw_mode, terms)
        assert_ulps(g.held_yaw, held, 2)  # the last heading, as above
    # The check can fail: a quaternion one part in 1e12 off; a drift's rate 1e-9 off
    # (its bound, 3 ulps of the terms over h, is 2e-11 at most here).
    for off in (dataclasses.replace(want, q=tuple(x * (1 + 1e-12) for x in want.q)),
                dataclasses.replace(want, drift=want.drift[:2] + (
                    tuple(x + 1e-9 for x in want.drift[2]),))):
        with pytest.raises(AssertionError):
            assert_same_reference(g.reference(est, 0.005), off, yaw_mode, terms)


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
        assert ref.position == tuple(point.tolist())  # the point itself: no arithmetic
        lag = float(np.linalg.norm(point - np.asarray(est.position)))
        k = 1.0 if lag <= 0.3 else max(0.0, 2.0 - lag / 0.3)
        h = k * dt
        v, a, j = np.array(flow[0:3]), np.array(flow[3:6]), np.array(flow[6:9])
        step = point + v * h + a * (h * h / 2)
        # The same IEEE operations but for the lag: np.linalg.norm's BLAS dot (its order
        # and fused multiply-adds the kernel's, by CPU) against a plain sum of squares,
        # 2 ulps apart; k = 2 - lag / leash then moves by a few ulps of 1 and the step by
        # as many of |v| h (< 0.1 m): under an ulp of the point; the sums that then round
        # otherwise, up to 1.5 ulps of the point a side.
        assert_ulps(g.point, tuple((step + j * (h ** 3 / 6)).tolist()), 4,
                    scale=float(np.abs(point).max()))
        point = np.array(g.point)  # the next step from the same point: no drift between them
    # The check can fail: the step without its jerk term (2e-12 m at the last dt, 2 ms).
    with pytest.raises(AssertionError):
        assert_ulps(g.point, tuple(step.tolist()), 4, scale=float(np.abs(point).max()))


def test_geofence_test_is_the_zip_over_the_axes():
    sup = Supervisor(geofence_min=(-3.0, -2.0, -2.5), geofence_max=(5.0, 4.0, 0.2))
    rng = np.random.default_rng(8)
    points = rng.uniform(-6, 6, (3000, 3)).tolist()
    points += [list(sup.geofence_min), list(sup.geofence_max), [5.0, 0.0, math.nan],
               [math.inf, 0.0, 0.0], [-3.0, 4.0, 0.2]]
    for p in points:
        want = all(lo <= x <= hi for x, lo, hi in zip(p, sup.geofence_min, sup.geofence_max))
        # Comparisons of the same floats, which round nothing: the same bool on any machine.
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
