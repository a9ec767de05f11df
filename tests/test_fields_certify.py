"""Certification against a brute-force check: point by point, and by re-building the
scaled field from its spec."""
import math

import numpy as np
import pytest

from fields import Box, Limits, certify, from_spec
from fields.flatness import YawMode, endogenous
from fields.paper import limit_cycle

LIM = Limits()
RNG = np.random.default_rng(7)
PTS = np.column_stack([RNG.uniform(-0.2, 2.0, 400), RNG.uniform(0.4, 2.6, 400),
                       RNG.uniform(-0.7, -0.3, 400)])


def brute_force(spec, pts, limits, yaw):
    """Worst demands by evaluating every point on its own through the public API."""
    f = from_spec(spec)
    worst = {"speed": 0.0, "tw": 0.0, "tw_min": math.inf, "tilt": 0.0, "rate": 0.0,
             "accel": 0.0, "tz": 0.0}
    for p in pts:
        d = f.flow(p)
        st = endogenous(d, yaw,
                        limits.mass, limits.inertia, limits.g)
        tw = float(st.thrust) / (limits.mass * limits.g)
        worst["speed"] = max(worst["speed"], np.linalg.norm(d[0]))
        worst["tw"] = max(worst["tw"], tw)
        worst["tw_min"] = min(worst["tw_min"], tw)
        tilt = math.acos(min(1.0, st.rotation[2, 2]))
        worst["tilt"] = max(worst["tilt"], tilt)
        worst["rate"] = max(worst["rate"], np.linalg.norm(st.body_rates))
        worst["accel"] = max(worst["accel"], np.linalg.norm(st.body_accel))
        worst["tz"] = max(worst["tz"], abs(st.torque[2]))
    return worst


@pytest.mark.parametrize("yaw", [YawMode("fixed", 0.3), YawMode("velocity")], ids=["fixed", "velocity"])
def test_worst_demands_match_point_by_point(yaw):
    spec = limit_cycle(1.4)
    cert = certify(from_spec(spec), PTS, LIM, yaw)
    bf = brute_force(spec, PTS, LIM, yaw)
    w = cert.worst
    assert w["speed"].value == pytest.approx(bf["speed"], rel=1e-12)
    assert w["thrust_to_weight"].value == pytest.approx(bf["tw"], rel=1e-12)
    assert w["thrust_to_weight_min"].value == pytest.approx(bf["tw_min"], rel=1e-12)
    assert w["tilt"].value == pytest.approx(bf["tilt"], rel=1e-9)
    assert w["body_rate"].value == pytest.approx(bf["rate"], rel=1e-9)
    assert w["body_accel"].value == pytest.approx(bf["accel"], rel=1e-9)
    assert w["torque_z"].value == pytest.approx(bf["tz"], rel=1e-9)
    # The reported point is one of the region's and attains the worst value.
    i = int(np.argmin(np.linalg.norm(PTS - np.array(w["tilt"].point), axis=1)))
    assert np.allclose(PTS[i], w["tilt"].point)


@pytest.mark.parametrize("yaw", [YawMode("fixed"), YawMode("velocity")], ids=["fixed", "velocity"])
def test_max_speed_scale_matches_rebuilt_scaled_fields(yaw):
    spec = limit_cycle(1.4)
    cert = certify(from_spec(spec), PTS, LIM, yaw)
    s = cert.max_speed_scale
    assert 0.2 < s < 10
    for factor, feasible in ((0.97 * s, True), (1.03 * s, False), (0.5 * s, True)):
        scaled = from_spec({"type": "scale", "factor": factor, "field": spec})
        assert certify(scaled, PTS, LIM, yaw).feasible is feasible, factor
    # Scaling by s multiplies the k-th derivative by s^k exactly.
    f, f2 = from_spec(spec), from_spec({"type": "scale", "factor": 1.7, "field": spec})
    ratio = f2.flow(PTS[:5]) / f.flow(PTS[:5])
    for k in range(4):
        assert np.allclose(ratio[k][np.isfinite(ratio[k])], 1.7 ** (k + 1), rtol=1e-12)


def test_infeasible_reason_names_demand_point_and_limit():
    fast = limit_cycle(4.0)
    cert = certify(from_spec(fast), PTS, LIM)
    assert not cert.feasible
    assert "exceeds" in cert.reason and " at [" in cert.reason
    assert cert.max_speed_scale < 1.0
    assert certify(from_spec({"type": "scale", "factor": cert.max_speed_scale * 0.99,
                              "field": fast}), PTS, LIM).feasible


def test_hover_field_is_feasible_and_needs_one_g():
    cert = certify(from_spec({"type": "uniform", "velocity": [0.5, 0.0, 0.0]}),
                   Box((0, 0, -1), (1, 1, 0), 0.25), LIM)
    assert cert.feasible
    assert cert.worst["thrust_to_weight"].value == pytest.approx(1.0)
    assert cert.worst["tilt"].value == pytest.approx(0.0, abs=1e-12)
    assert cert.max_speed_scale == pytest.approx(LIM.max_speed / 0.5, rel=1e-5)


def test_nan_in_region_rejected_and_keep_out_excluded():
    bad = from_spec({"type": "expression", "vx": "log(x)"})
    cert = certify(bad, Box((-1, 0, 0), (1, 0, 0), 0.5), LIM)
    assert not cert.feasible and "not finite at [-1" in cert.reason
    obstacle = from_spec({"type": "sum", "terms": [
        {"type": "attractor", "at": [2.4, 2.0, -0.5], "amplitude": 3, "sigma": 1.5, "planar": True},
        {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 0.4, "sigma": 0.3,
         "min_distance": 0.25, "planar": True}]})
    box = Box((0.0, 0.0, -0.5), (2.5, 2.5, -0.5), 0.05)
    cert = certify(obstacle, box, LIM)
    assert cert.excluded > 0
    pts = box.points()
    inside = np.linalg.norm(pts[:, :2] - [0.6, 1.2], axis=1) < 0.25
    assert cert.excluded == int(inside.sum()) and cert.points == len(pts) - cert.excluded
    for w in cert.worst.values():  # no worst point lies in the core
        assert np.hypot(w.point[0] - 0.6, w.point[1] - 1.2) >= 0.25


def test_box_sampling_is_bounded():
    pts = Box((0, 0, 0), (100, 100, 100), 0.01).points()
    assert 1000 < len(pts) <= 60_000
    with pytest.raises(ValueError, match="lo <= hi"):
        Box((1, 0, 0), (0, 1, 1)).points()
