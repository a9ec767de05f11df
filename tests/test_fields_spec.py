"""Spec validation, expression safety and round-trips."""
import json
import math

import numpy as np
import pytest

import fields
from fields import SpecError, from_spec
from fields.paper import EXAMPLES

LC = {"type": "limit_cycle", "center": [0.9, 1.5, -0.5], "speed": 1.4}


def rejected(spec) -> str:
    with pytest.raises(SpecError) as exc:
        from_spec(spec)
    return str(exc.value)


@pytest.mark.parametrize("spec, message", [
    ({"type": "sum", "terms": [LC, {"type": "repeller", "at": [0, 0, 0], "sigma": -1}]},
     "terms[1].repeller.sigma: must be > 0, got -1"),
    ({"type": "limit_cycle", "center": [0, 0], "radius": 0}, "limit_cycle.radius: must be > 0, got 0"),
    ({"type": "limit_cycle", "center": [0, 0], "speed": float("nan")}, "limit_cycle.speed: must be finite"),
    ({"type": "limit_cycle", "center": [0, 0], "speed": float("inf")}, "limit_cycle.speed: must be finite"),
    ({"type": "limit_cycle", "center": [0, 0, 0, 0]}, "limit_cycle.center: must have 2 or 3 elements, got 4"),
    ({"type": "limit_cycle", "center": [0, "a"]}, "limit_cycle.center[1]: must be a number"),
    ({"type": "limit_cycle", "center": [0, 0], "colour": "red"}, "limit_cycle.colour: unknown key"),
    ({"type": "limit_cycle"}, "limit_cycle.center: required"),
    ({"type": "limit_cycle", "center": [0, 0], "direction": 2}, "limit_cycle.direction: must be +1 or -1"),
    ({"type": "vortex"}, "unknown type 'vortex'"),
    ({"center": [0, 0]}, "missing 'type'"),
    ([1, 2, 3], "must be an object"),
    ({"type": "attractor", "at": [0, 0, 0], "planar": 1}, "attractor.planar: must be true or false"),
    ({"type": "uniform", "velocity": [1, 2]}, "uniform.velocity: must have 3 elements"),
    ({"type": "sum", "terms": []}, "sum.terms: must be a non-empty list"),
    ({"type": "scale", "factor": 2, "field": {"type": "uniform", "velocity": [1, 0, True]}},
     "scale.field.uniform.velocity[2]: must be a number, got True"),
    ({"type": "limit_cycle", "center": [0, 10 ** 400]}, "limit_cycle.center[1]: number too large"),
])
def test_validation_errors_name_path_and_problem(spec, message):
    assert message in rejected(spec)


def test_excessive_depth_and_size_rejected():
    spec = {"type": "uniform", "velocity": [1, 0, 0]}
    for _ in range(40):
        spec = {"type": "scale", "factor": 1.0, "field": spec}
    assert "nested too deeply" in rejected(spec)
    wide = {"type": "sum", "terms": [{"type": "uniform", "velocity": [0, 0, 0]}] * 65}
    assert "too many terms: 65" in rejected(wide)
    many = {"type": "sum", "terms": [{"type": "sum", "terms": [LC] * 60} for _ in range(5)]}
    assert "spec too large" in rejected(many)
    deep_json = json.loads("[" * 900 + "]" * 900)  # not a spec at all
    assert "must be an object" in rejected(deep_json)


@pytest.mark.parametrize("expr, message", [
    ("__import__('os').system('true')", "calling Attribute is not allowed"),
    ("__import__('os')", "function '__import__' not allowed"),
    ("x.__class__", "Attribute is not allowed"),
    ("(lambda: 1)()", "not allowed"),
    ("[x for x in y]", "ListComp is not allowed"),
    ("open('f')", "function 'open' not allowed"),
    ("x if y else z", "IfExp is not allowed"),
    ("x ** 1000", "exponent 1000.0 out of range"),
    ("9 ** 9 ** 9", "out of range"),
    ("exp(1000)", "exp of constant [1000.0]: math range error"),
    ("log(-1)", "math domain error"),
    ("1e999 * x", "not finite"),
    ("q + 1", "unknown name 'q'"),
    ("sin(x, y)", "sin takes 1 positional"),
    ("atan2(x)", "atan2 takes 2 positional"),
    ("x +", "syntax error"),
    ("", "empty expression"),
    ("(" * 100 + "x" + ")" * 100, "nested too deeply"),
    ("+".join(["x"] * 600), "too long"),
    ("+".join(["x"] * 300), "too large"),
    ("'abc'", "is not a real number"),
    ("True * x", "is not a real number"),
    ("x < y", "Compare is not allowed"),
    ("x @ y", "BinOp is not allowed"),
    ("-" * 45 + "x", "nested too deeply"),
])
def test_hostile_expressions_rejected_without_executing(expr, message):
    msg = rejected({"type": "expression", "vx": expr})
    assert msg.startswith("expression.vx: ")
    assert message in msg


def test_caret_is_power_with_power_precedence():
    f = from_spec({"type": "expression", "vx": "x^2 + 1", "vy": "2^x", "vz": "-x^2"})
    v = f.velocity([3.0, 0.0, 0.0])
    assert v.tolist() == pytest.approx([10.0, 8.0, -9.0])


def test_expression_constants_and_functions():
    f = from_spec({"type": "expression", "vx": "pi + e", "vy": "atan2(y, x)",
                   "vz": "sqrt(x) * tanh(y) + tan(z) - log(exp(x))"})
    v = f.velocity([4.0, 1.0, 0.3])
    assert v[0] == pytest.approx(math.pi + math.e)
    assert v[1] == pytest.approx(math.atan2(1.0, 4.0))
    assert v[2] == pytest.approx(2 * math.tanh(1.0) + math.tan(0.3) - 4.0)


def test_expression_undefined_points_give_nan_not_crash():
    f = from_spec({"type": "expression", "vx": "log(x)", "vy": "sqrt(y)", "vz": "1/z"})
    assert np.all(np.isnan(f.flow([-1.0, 1.0, 1.0])))  # one point: whole result NaN
    many = f.flow(np.array([[-1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]))
    assert np.isnan(many[0, 0, 0]) and np.all(np.isfinite(many[:, 1, :]))
    assert np.all(~np.isfinite(f.flow([1.0, 1.0, 0.0])))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip(name):
    spec = EXAMPLES[name]()
    f = from_spec(spec)
    again = from_spec(json.loads(json.dumps(f.to_spec())))
    assert again.to_spec() == f.to_spec()
    p = np.array([[0.3, 0.7, -0.4], [1.2, 2.0, -0.6]])
    assert np.array_equal(again.flow(p), f.flow(p))  # the same spec, so the same code twice


def test_round_trip_fills_defaults_and_is_stable():
    spec = {"type": "rotate", "yaw": 0.5, "field": {"type": "speed_limit", "max_speed": 2,
            "field": {"type": "sum", "terms": [LC, {"type": "expression", "vx": "y"},
                                               {"type": "repeller", "at": [1, 1, 0]}]}}}
    out = from_spec(spec).to_spec()
    inner = out["field"]["field"]["terms"]
    assert inner[0]["gain"] == 0.5 and inner[0]["direction"] == 1
    assert inner[1] == {"type": "expression", "vx": "y", "vy": "0", "vz": "0"}
    assert inner[2]["min_distance"] == 0.1 and inner[2]["planar"] is False
    assert from_spec(out).to_spec() == out


def test_flow_shapes_and_bad_points():
    f = from_spec(LC)
    assert f.flow([0.0, 0.0, 0.0]).shape == (4, 3)
    assert f.flow(np.zeros((7, 3))).shape == (4, 7, 3)
    assert f.flow(np.zeros((5, 3)), order=2).shape == (2, 5, 3)
    with pytest.raises(ValueError, match="shape"):
        f.flow(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="order"):
        f.flow([0, 0, 0], order=0)


def test_speed_limit_never_exceeds_and_is_near_identity_when_slow():
    fast = {"type": "uniform", "velocity": [30.0, -40.0, 0.0]}
    f = from_spec({"type": "speed_limit", "max_speed": 2.0, "field": fast})
    assert np.linalg.norm(f.velocity([0, 0, 0])) < 2.0
    slow = from_spec({"type": "speed_limit", "max_speed": 2.0,
                      "field": {"type": "uniform", "velocity": [0.6, -0.8, 0.0]}})
    assert np.linalg.norm(slow.velocity([0, 0, 0])) == pytest.approx(1.0, rel=0.016)
    lc = from_spec({"type": "speed_limit", "max_speed": 1.0, "field": {**LC, "speed": 5.0}})
    pts = np.random.default_rng(0).uniform(-1, 3, (2000, 3))
    assert np.all(np.linalg.norm(lc.velocity(pts), axis=1) < 1.0)
    assert np.all(np.isfinite(lc.flow(pts)))


def test_keep_out_follows_translate_and_rotate():
    rep = {"type": "repeller", "at": [1.0, 0.0, 0.0], "min_distance": 0.3, "planar": True}
    f = from_spec({"type": "rotate", "yaw": math.pi / 2,
                   "field": {"type": "translate", "offset": [1.0, 0.0, 0.0], "field": rep}})
    (k,) = f.keep_out
    assert k.center == pytest.approx((0.0, 2.0, 0.0))
    # The keep-out centre is where the rotated, translated repeller's field diverges.
    near = f.velocity(np.array([[0.0, 2.0 + 1e-3, -5.0], [0.0, 2.0 - 1e-3, 5.0]]))
    assert near[0, 1] > 0 and near[1, 1] < 0


def test_public_api_names():
    assert callable(fields.from_spec) and callable(fields.certify)
    assert fields.Limits().mass > 0 and fields.Box((0, 0, 0), (1, 1, 1)).points().shape[1] == 3
