"""Independent verification of fields/ against a sympy reference (tests/sympy_reference.py)
written from issue 2 and ../shared/PAPER.md only.

Error measure (used everywhere below): for each point and each derivative order (or
each output quantity of the flatness transform),

    err = max_i |impl_i - ref_i| / max(floor, max_i |ref_i|)

with floor = 1 (so tiny values are compared absolutely) except for torque, where the
floor is the largest inertia entry (torque of a unit angular acceleration). The
reference is evaluated in mpmath at 40 digits, so err measures the implementation.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sympy_reference as ref  # noqa: E402

import fields  # noqa: E402
from fields import flatness  # noqa: E402

TOL = 1e-9
N_POINTS = 24
G = 9.80665

# Max errors measured, printed at the end of the session (pytest -s) for the report.
MEASURED: dict[str, float] = {}


def _record(kind: str, err: float) -> None:
    MEASURED[kind] = max(MEASURED.get(kind, 0.0), float(err))


@pytest.fixture(scope="module", autouse=True)
def _print_measured_errors():
    """After the module: print the largest errors seen (visible with pytest -s)."""
    yield
    for k in sorted(MEASURED):
        print(f"MAXERR {k}: {MEASURED[k]:.3e}")


def rel_err(impl, refv, floor=1.0):
    impl, refv = np.asarray(impl, float), np.asarray(refv, float)
    return float(np.max(np.abs(impl - refv)) / max(floor, float(np.max(np.abs(refv)))))


def Rz_np(y):
    c, s = math.cos(y), math.sin(y)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- cases
# Each case: id -> (spec, avoid) where avoid lists (world centre, min distance, planar)
# of singular points to keep sample points away from (repeller centres).
LC_PAPER = {"type": "limit_cycle", "center": [0, 0]}
REP3 = {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 0.8, "sigma": 0.9,
        "min_distance": 0.2}
REP2 = {"type": "repeller", "at": [1.0, 1.2, -0.5], "amplitude": 1.1, "sigma": 0.7,
        "planar": True}
ATT3 = {"type": "attractor", "at": [1.0, -0.5, -1.0], "amplitude": 2.0, "sigma": 1.3}
ATT2 = {"type": "attractor", "at": [0.5, 0.5, -0.5], "amplitude": 1.2, "sigma": 0.8,
        "planar": True}

EXPR_ALL = {  # every allowed function, '^', '**', pi, e, a number in e-notation
    "type": "expression",
    "vx": "sin(x)*cos(y) + tan(0.3*z) - 1.5e-1*x",
    "vy": "exp(-x^2/2)*sqrt(1 + y**2) + log(2 + sin(x*y))",
    "vz": "tanh(z)*atan2(y, x + 3) + pi/4 - e^(-y^2/3)",
}
EXPR_PRECEDENCE = {  # '^' is a power with the precedence of '**' (not Python's xor)
    "type": "expression",
    "vx": "x^2 + 1",
    "vy": "-y^2 + 2^-1*x",
    "vz": "2**x**2/64 + (1 + z^2)^0.5 - x/(3 + y^2)/2",
}
EXPR_DEFAULTS = {"type": "expression", "vx": "+y - 0.5*x"}  # vy, vz default "0"

# hand-written sympy for the expression cases (checks the reference's own parser)
_x, _y, _z = ref.X
EXPR_HAND = {
    "expression_all_functions": [
        sp.sin(_x) * sp.cos(_y) + sp.tan(sp.Rational(3, 10) * _z) - sp.Rational(3, 20) * _x,
        sp.exp(-_x**2 / 2) * sp.sqrt(1 + _y**2) + sp.log(2 + sp.sin(_x * _y)),
        sp.tanh(_z) * sp.atan2(_y, _x + 3) + sp.pi / 4 - sp.exp(-_y**2 / 3),
    ],
    "expression_caret_precedence": [
        _x**2 + 1,
        -(_y**2) + _x / 2,
        2 ** (_x**2) / 64 + sp.sqrt(1 + _z**2) - _x / (3 + _y**2) / 2,
    ],
    "expression_defaults": [_y - _x / 2, sp.Integer(0), sp.Integer(0)],
}

PRIMITIVES = {
    "limit_cycle_paper_eq12": (LC_PAPER, []),
    "limit_cycle_all_params": ({"type": "limit_cycle", "center": [0.9, 1.5, -0.5],
                                "radius": 1.3, "speed": 1.4, "gain": 0.8,
                                "direction": -1}, []),
    "log_spiral_defaults": ({"type": "log_spiral", "center": [0, 0]}, []),
    "log_spiral_all_params": ({"type": "log_spiral", "center": [0.9, 1.5, -0.5],
                               "b": 0.35, "rate": 1.7, "direction": -1}, []),
    "attractor_3d": (ATT3, []),
    "attractor_planar": (ATT2, []),
    "attractor_defaults": ({"type": "attractor", "at": [0.3, -0.2, 0.1]}, []),
    "repeller_3d": (REP3, [(REP3["at"], 0.4, False)]),
    "repeller_planar": (REP2, [(REP2["at"], 0.4, True)]),
    "repeller_defaults": ({"type": "repeller", "at": [-0.5, 0.4, -1.0]},
                          [([-0.5, 0.4, -1.0], 0.4, False)]),
    "uniform": ({"type": "uniform", "velocity": [0.4, -1.1, 0.25]}, []),
    "altitude_hold": ({"type": "altitude_hold", "z": -0.5, "gain": 1.7}, []),
    "altitude_hold_defaults": ({"type": "altitude_hold", "z": -1.2}, []),
    "expression_all_functions": (EXPR_ALL, []),
    "expression_caret_precedence": (EXPR_PRECEDENCE, []),
    "expression_defaults": (EXPR_DEFAULTS, []),
    # each combinator alone, on a nonlinear child
    "scale": ({"type": "scale", "factor": -1.7, "field": ATT3}, []),
    "translate": ({"type": "translate", "offset": [0.4, -0.9, 0.3], "field": ATT3}, []),
    "rotate": ({"type": "rotate", "yaw": 0.8,
                "field": {"type": "limit_cycle", "center": [0.5, -0.3, 0.0],
                          "radius": 1.2}}, []),
    "speed_limit": ({"type": "speed_limit", "max_speed": 0.9,
                     "field": {"type": "limit_cycle", "center": [0, 0], "speed": 2.5}},
                    []),
    "sum": ({"type": "sum", "terms": [{"type": "uniform", "velocity": [0.2, 0.1, -0.3]},
                                      {"type": "altitude_hold", "z": -0.5},
                                      LC_PAPER]}, []),
}

_OFF, _YAW = [0.3, -0.4, 0.2], 0.9
_REP_NESTED = {"type": "repeller", "at": [0.5, 0.2, -0.6], "amplitude": 0.9, "sigma": 0.8}
_REP_NESTED_WORLD = list(np.array(_OFF) + Rz_np(_YAW) @ np.array(_REP_NESTED["at"]))

COMPOSITIONS = {
    "paper_limit_cycle_flown": ({"type": "sum", "terms": [
        {"type": "translate", "offset": [0.9, 1.5, -0.5],
         "field": {"type": "limit_cycle", "center": [0, 0], "speed": 1.4}},
        {"type": "altitude_hold", "z": -0.5, "gain": 2.0}]}, []),
    "obstacle_planar_fig8": ({"type": "sum", "terms": [
        {"type": "attractor", "at": [2.0, 2.5, -0.5], "amplitude": 1.5, "sigma": 1.6,
         "planar": True},
        {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 0.8, "sigma": 0.7,
         "planar": True}]}, [([0.6, 1.2, -0.5], 0.4, True)]),
    "obstacle_3d": ({"type": "sum", "terms": [ATT3, REP3]}, [(REP3["at"], 0.4, False)]),
    "rotate_scale_log_spiral": ({"type": "rotate", "yaw": 0.7, "field": {
        "type": "scale", "factor": 1.3, "field": {
            "type": "log_spiral", "center": [0.2, -0.1], "b": 0.3, "rate": 0.8,
            "direction": -1}}}, []),
    "speed_limit_sum": ({"type": "speed_limit", "max_speed": 0.8, "field": {
        "type": "sum", "terms": [
            {"type": "limit_cycle", "center": [0.2, 0.1], "radius": 1.3, "speed": 2.0},
            {"type": "uniform", "velocity": [0.3, -0.2, 0.1]},
            {"type": "attractor", "at": [1, 1, -1], "amplitude": 1.5, "sigma": 1.2}]}},
        []),
    "nested_3_levels": ({"type": "translate", "offset": [0.5, -0.3, 0.2], "field": {
        "type": "rotate", "yaw": -0.4, "field": {"type": "sum", "terms": [
            {"type": "scale", "factor": 0.7, "field": {
                "type": "limit_cycle", "center": [0, 0], "radius": 1.5,
                "direction": -1}},
            {"type": "expression", "vx": "0.2*sin(y)", "vy": "x*z/4",
             "vz": "tanh(x - y)/3"}]}}}, []),
    "nested_4_levels_repeller": ({"type": "translate", "offset": _OFF, "field": {
        "type": "rotate", "yaw": _YAW, "field": {"type": "sum", "terms": [
            _REP_NESTED,
            {"type": "scale", "factor": 0.5, "field": {
                "type": "log_spiral", "center": [0, 0, 0]}}]}}},
        [(_REP_NESTED_WORLD, 0.4, False)]),
    "nested_4_levels_speed_limit": ({"type": "speed_limit", "max_speed": 1.2, "field": {
        "type": "translate", "offset": _OFF, "field": {
            "type": "rotate", "yaw": _YAW, "field": {"type": "sum", "terms": [
                {"type": "limit_cycle", "center": [0, 0], "speed": 1.5},
                {"type": "scale", "factor": 0.5, "field": {
                    "type": "log_spiral", "center": [0, 0, 0]}}]}}}}, []),
}

ALL_CASES = {**PRIMITIVES, **COMPOSITIONS}


def sample_points(case_id: str, avoid, n=N_POINTS):
    seed = sum(ord(c) * (i + 1) for i, c in enumerate(case_id)) % (2**32)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p = rng.uniform([-2.5, -2.5, -2.0], [2.5, 2.5, 1.0])
        ok = True
        for c, dmin, planar in avoid:
            d = p - np.asarray(c, float)
            if np.linalg.norm(d[:2] if planar else d) < dmin:
                ok = False
        if ok:
            out.append(p)
    return np.array(out)


def by_case(cases):
    """The cases as parameters, one xdist group each: a case's tests run on one worker,
    where its reference is built once (lru caches, the module fixture ``evaluated``)
    instead of on each worker its tests land on (up to 24 s of sympy for a nested spec)."""
    return [pytest.param(c, marks=pytest.mark.xdist_group(f"sympy-{c}")) for c in cases]


# ----------------------------------------------------------------------------- 0. the reference itself
@pytest.mark.parametrize("case", by_case(["limit_cycle_paper_eq12", "attractor_planar",
                                          "rotate", "speed_limit",
                                          "expression_all_functions"]))
def test_reference_generic_chain_rule_equals_direct_jacobian_recursion(case):
    """The fast reference (recursion on a generic V, then partials of the concrete V
    substituted) equals the plain Jacobian recursion on the concrete expression."""
    spec, avoid = ALL_CASES[case]
    pts = sample_points(case, avoid, 6)
    a = ref.flow_evaluator(spec)(pts)
    b = ref.flow_evaluator(spec, direct=True)(pts)
    for k in range(4):
        assert rel_err(a[k], b[k]) <= 1e-14


@pytest.mark.parametrize("case", list(EXPR_HAND))
def test_reference_parser_matches_hand_written(case):
    spec = ALL_CASES[case][0]
    parsed = ref.field_expr(spec)
    pts = sample_points(case, [], 5)
    for e, h in zip(parsed, EXPR_HAND[case]):
        f = sp.lambdify(ref.X, e - h, "mpmath")
        for p in pts:
            assert abs(complex(f(*p))) < 1e-14


# ----------------------------------------------------------------------------- 1. exactness
@pytest.fixture(scope="module")
def evaluated():
    """Per case: (points, reference (4,N,3)); reference built once per spec."""
    cache = {}

    def get(case):
        if case not in cache:
            spec, avoid = ALL_CASES[case]
            pts = sample_points(case, avoid)
            cache[case] = (pts, ref.flow_evaluator(spec)(pts))
        return cache[case]

    return get


@pytest.mark.parametrize("case", by_case(ALL_CASES))
def test_flow_matches_sympy_reference(case, evaluated):
    spec, _ = ALL_CASES[case]
    pts, R = evaluated(case)
    f = fields.from_spec(json.loads(json.dumps(spec)))
    vec = np.asarray(f.flow(pts))
    assert vec.shape == (4, len(pts), 3)
    single = np.stack([np.asarray(f.flow(p)) for p in pts], axis=1)
    assert np.asarray(f.flow(pts[0])).shape == (4, 3)
    worst = 0.0
    for n in range(len(pts)):
        for k in range(4):
            e_vec = rel_err(vec[k, n], R[k, n])
            e_single = rel_err(single[k, n], R[k, n])
            worst = max(worst, e_vec, e_single)
            assert e_vec <= TOL, (case, "vectorised", k, pts[n], vec[k, n], R[k, n])
            assert e_single <= TOL, (case, "single", k, pts[n], single[k, n], R[k, n])
    _record("flow " + ("composition" if case in COMPOSITIONS else "primitive"), worst)
    _record(f"flow[{case}]", worst)


@pytest.mark.parametrize("case", by_case(ALL_CASES))
def test_to_spec_round_trip_and_lower_order(case, evaluated):
    spec, _ = ALL_CASES[case]
    pts, R = evaluated(case)
    f = fields.from_spec(spec)
    s1 = f.to_spec()
    s1 = json.loads(json.dumps(s1))  # JSON-serialisable
    f2 = fields.from_spec(s1)
    assert f2.to_spec() == s1
    np.testing.assert_allclose(f2.flow(pts), f.flow(pts), rtol=1e-14, atol=1e-14)
    for order in (1, 2, 3):
        low = np.asarray(f.flow(pts, order=order))
        assert low.shape == (order, len(pts), 3)
        assert max(rel_err(low[k], R[k]) for k in range(order)) <= TOL


DEFAULTS = {
    "limit_cycle_paper_eq12": {"radius": 1, "speed": 1, "gain": 0.5, "direction": 1},
    "log_spiral_defaults": {"b": 0.2, "rate": 1, "direction": 1},
    "attractor_defaults": {"amplitude": 1, "sigma": 1, "planar": False},
    "repeller_defaults": {"amplitude": 1, "sigma": 1, "min_distance": 0.1,
                          "planar": False},
    "altitude_hold_defaults": {"gain": 1},
    "expression_defaults": {"vy": "0", "vz": "0"},
}


@pytest.mark.parametrize("case", list(DEFAULTS))
def test_to_spec_keeps_documented_defaults(case):
    s = fields.from_spec(ALL_CASES[case][0]).to_spec()
    for k, v in DEFAULTS[case].items():
        got = s.get(k, v)
        if isinstance(v, str):
            assert str(got).strip() in (v, "0.0"), (k, got)
        else:
            assert got == v, (k, got)


@pytest.mark.parametrize("s", [0.5, 2.0, -1.3])
def test_scaling_by_s_scales_kth_derivative_by_s_pow_k(s):
    base = COMPOSITIONS["obstacle_3d"][0]
    pts = sample_points("scaling", COMPOSITIONS["obstacle_3d"][1], 10)
    a = np.asarray(fields.from_spec(base).flow(pts))
    b = np.asarray(fields.from_spec({"type": "scale", "factor": s, "field": base}).flow(pts))
    for k in range(4):
        assert rel_err(b[k], s ** (k + 1) * a[k]) <= 1e-12


# ----------------------------------------------------------------------------- 2. flatness
MASS = 1.5
INERTIA_FULL = np.array([[0.021, 0.001, -0.0005], [0.001, 0.023, 0.0008],
                         [-0.0005, 0.0008, 0.041]])
INERTIA_DIAG = np.diag([0.02, 0.025, 0.04])

FLAT_FIELDS = {
    "limit_cycle_fast": {"type": "sum", "terms": [
        {"type": "translate", "offset": [0.9, 1.5, -0.5],
         "field": {"type": "limit_cycle", "center": [0, 0], "speed": 3.0}},
        {"type": "altitude_hold", "z": -0.5, "gain": 2.0}]},
    "obstacle_3d_x3": {"type": "scale", "factor": 3.0, "field": COMPOSITIONS["obstacle_3d"][0]},
    "expression_3d": {"type": "expression", "vx": "2*sin(y) + x*z/2",
                      "vy": "1.5*cos(x)*exp(z/3)", "vz": "tanh(x - y) - z/2"},
}
FLAT_AVOID = {"obstacle_3d_x3": COMPOSITIONS["obstacle_3d"][1]}
YAWS = {
    "psi_zero": (0.0, 0.0, 0.0),
    "psi_const": (0.7, 0.0, 0.0),
    "psi_const_negative_large": (-2.9, 0.0, 0.0),
    "psi_moving": (-2.2, 0.8, -1.3),
}
QUANTITIES = ["euler", "quaternion", "rotation", "body_rates", "body_accel", "thrust",
              "torque"]


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def compare_flat(got, want, inertia, tag):
    errs = {}
    for q in QUANTITIES:
        g = np.asarray(getattr(got, q), float)
        w = np.asarray(want[q], float)
        if q == "euler":
            d = np.abs(wrap(g - w))
            errs[q] = float(np.max(d) / max(1.0, np.max(np.abs(w))))
        elif q == "quaternion":
            errs[q] = min(rel_err(g, w), rel_err(g, -w))
        elif q == "torque":
            errs[q] = rel_err(g, w, floor=float(np.max(np.abs(inertia))))
        else:
            errs[q] = rel_err(g, w)
        _record(f"flatness {q}", errs[q])
        assert errs[q] <= TOL, (tag, q, g, w)
    return errs


@pytest.mark.parametrize("inertia_id", ["full", "diag"])
@pytest.mark.parametrize("yaw_id", list(YAWS))
@pytest.mark.parametrize("field_id", list(FLAT_FIELDS))
def test_endogenous_matches_sympy_paper_formulas(field_id, yaw_id, inertia_id):
    inertia = INERTIA_FULL if inertia_id == "full" else INERTIA_DIAG
    yaw = YAWS[yaw_id]
    pts = sample_points(field_id, FLAT_AVOID.get(field_id, []), 12)
    derivs = np.asarray(fields.from_spec(FLAT_FIELDS[field_id]).flow(pts))
    R = ref.endogenous_evaluator("fixed")
    many = flatness.endogenous(derivs, yaw=yaw, mass=MASS, inertia=inertia)
    assert np.shape(many.euler) == (len(pts), 3)
    assert np.shape(many.thrust) == (len(pts),)
    tilt = 0.0
    for n in range(len(pts)):
        want = R(derivs[:, n, :], yaw, MASS, inertia)
        tilt = max(tilt, abs(want["euler"][0]) + abs(want["euler"][1]))
        one = flatness.endogenous(derivs[:, n, :], yaw=yaw, mass=MASS, inertia=inertia)
        compare_flat(one, want, inertia, (field_id, yaw_id, "single", n))
        row = type("Row", (), {q: np.asarray(getattr(many, q))[n] for q in QUANTITIES})
        compare_flat(row, want, inertia, (field_id, yaw_id, "vectorised", n))
    assert tilt > 0.2  # the cases really tilt the vehicle


def test_endogenous_custom_g_and_yawmode_fixed():
    pts = sample_points("custom_g", [], 8)
    derivs = np.asarray(fields.from_spec(FLAT_FIELDS["expression_3d"]).flow(pts))
    R = ref.endogenous_evaluator("fixed")
    got = flatness.endogenous(derivs, yaw=flatness.YawMode(kind="fixed", psi=0.7),
                              mass=MASS, inertia=INERTIA_FULL, g=9.81)
    for n in range(len(pts)):
        want = R(derivs[:, n, :], (0.7, 0.0, 0.0), MASS, INERTIA_FULL, g=9.81)
        row = type("Row", (), {q: np.asarray(getattr(got, q))[n] for q in QUANTITIES})
        compare_flat(row, want, INERTIA_FULL, ("g=9.81", n))


@pytest.mark.parametrize("field_id", ["limit_cycle_fast", "expression_3d"])
def test_endogenous_velocity_yaw_matches_sympy(field_id):
    """yaw = atan2(vy, vx) (issue 2's `velocity` mode), psi_dot and psi_ddot from the
    same flow derivatives; compared where the horizontal speed is well above min_speed."""
    pts = sample_points(field_id + "_vel", [], 40)
    derivs = np.asarray(fields.from_spec(FLAT_FIELDS[field_id]).flow(pts))
    keep = np.hypot(derivs[0, :, 0], derivs[0, :, 1]) > 0.6
    assert keep.sum() >= 12
    derivs = derivs[:, keep, :]
    R = ref.endogenous_evaluator("velocity")
    got = flatness.endogenous(derivs, yaw=flatness.YawMode(kind="velocity", min_speed=0.2),
                              mass=MASS, inertia=INERTIA_FULL)
    for n in range(derivs.shape[1]):
        want = R(derivs[:, n, :], (0, 0, 0), MASS, INERTIA_FULL)
        row = type("Row", (), {q: np.asarray(getattr(got, q))[n] for q in QUANTITIES})
        compare_flat(row, want, INERTIA_FULL, (field_id, "velocity-yaw", n))
        # nose along the horizontal velocity
        v = derivs[0, n]
        assert abs(wrap(want["euler"][2] - math.atan2(v[1], v[0]))) < 1e-12


def test_velocity_yaw_below_min_speed_holds_psi():
    """YawMode docstring: below min_speed psi is held at `psi` with zero rates."""
    spec = {"type": "sum", "terms": [{"type": "uniform", "velocity": [0.05, -0.03, 0.0]},
                                     {"type": "altitude_hold", "z": -0.5, "gain": 1.5}]}
    pts = sample_points("slow", [], 6)
    derivs = np.asarray(fields.from_spec(spec).flow(pts))
    got = flatness.endogenous(derivs, yaw=flatness.YawMode(kind="velocity", psi=1.1,
                                                            min_speed=0.2),
                              mass=MASS, inertia=INERTIA_FULL)
    R = ref.endogenous_evaluator("fixed")
    for n in range(len(pts)):
        want = R(derivs[:, n, :], (1.1, 0.0, 0.0), MASS, INERTIA_FULL)
        row = type("Row", (), {q: np.asarray(getattr(got, q))[n] for q in QUANTITIES})
        compare_flat(row, want, INERTIA_FULL, ("below min_speed", n))


def _zyx(phi, theta, psi):
    c, s = math.cos, math.sin
    Ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    Rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    return Rz_np(psi) @ Ry @ Rx


@pytest.mark.parametrize("yaw_id", ["psi_const", "psi_moving"])
def test_inverted_flight_attitude(yaw_id):
    """Downward acceleration beyond g (a3 > g, beta_b < 0): the paper's formula gives
    |theta| > pi/2. Rotation, quaternion, rates, thrust and torque must agree with it.
    The Euler triple is only checked to be a Z-Y-X triple of that same rotation: the
    implementation returns the equivalent triple (phi - pi, pi - theta, psi - pi) (mod 2 pi)
    with |theta| <= pi/2, so euler[2] is then not the commanded psi (reported)."""
    yaw = YAWS[yaw_id]
    rng = np.random.default_rng(11)
    R = ref.endogenous_evaluator("fixed")
    for n in range(8):
        d = rng.normal(size=(4, 3))
        d[1, 2] = G + rng.uniform(1.0, 4.0)
        got = flatness.endogenous(d, yaw=yaw, mass=MASS, inertia=INERTIA_FULL)
        want = R(d, yaw, MASS, INERTIA_FULL)
        assert abs(want["euler"][1]) > math.pi / 2
        for q in ["quaternion", "rotation", "body_rates", "body_accel", "thrust", "torque"]:
            g_, w_ = np.asarray(getattr(got, q)), np.asarray(want[q])
            if q == "quaternion":
                e = min(rel_err(g_, w_), rel_err(g_, -w_))
            else:
                e = rel_err(g_, w_, floor=0.041 if q == "torque" else 1.0)
            assert e <= TOL, (q, d, g_, w_)
        np.testing.assert_allclose(_zyx(*got.euler), want["rotation"], atol=1e-12)
        np.testing.assert_allclose(want["euler"][2], yaw[0], atol=0)


_args = np.random.default_rng(7).uniform(-2, 2, (6, 18))


@pytest.mark.parametrize("row", range(len(_args)), ids=lambda i: f"args{i}")
def test_reference_transform_is_consistent(row):
    """Self-check of the sympy transform (and of the paper's formulas): R e3 is along
    g e3 - a with f/m its norm; the quaternion gives R; the Euler-rate matrix gives
    vee(R^T R_dot); the numbers are those of a rotation."""
    e = ref.endogenous_exprs("fixed")
    vals = dict(zip([*ref.SYM_V, *ref.SYM_A, *ref.SYM_J, *ref.SYM_S, *ref.SYM_PSI],
                    _args[row][:15]))
    vals[ref.SYM_G], vals[ref.SYM_M] = G, MASS
    num = lambda ex: np.array(sp.Matrix(ex).subs(vals).evalf(30), dtype=float)  # noqa: E731
    R = num(e.R)
    a = np.array(_args[row][3:6])
    f = float(sp.sympify(e.thrust).subs(vals).evalf(30))
    np.testing.assert_allclose(f / MASS * R @ [0, 0, 1], [0, 0, G] - a, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
    w, x, y, z = num(e.quat).ravel()
    Rq = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(Rq, R, atol=1e-13)
    Rdot = num(e.R.applyfunc(ref.D))
    S = R.T @ Rdot
    np.testing.assert_allclose(S + S.T, 0, atol=1e-12)
    np.testing.assert_allclose([S[2, 1], S[0, 2], S[1, 0]], num(e.rates).ravel(),
                               atol=1e-12)


# ----------------------------------------------------------------------------- 3. hover
@pytest.mark.parametrize("psi", [0.0, 1.0, -2.5, 3.1], ids=lambda p: f"psi={p}")
def test_hover_is_level_with_thrust_mg(psi):
    got = flatness.endogenous(np.zeros((4, 3)), yaw=(psi, 0.0, 0.0), mass=MASS,
                              inertia=INERTIA_FULL)
    np.testing.assert_allclose(got.euler[:2], 0.0, atol=1e-15)
    assert abs(wrap(got.euler[2] - psi)) < 1e-15
    np.testing.assert_allclose(got.rotation, Rz_np(psi), atol=1e-15)
    q = np.asarray(got.quaternion)
    qw = np.array([math.cos(psi / 2), 0, 0, math.sin(psi / 2)])
    assert min(np.max(np.abs(q - qw)), np.max(np.abs(q + qw))) < 1e-15
    assert abs(got.thrust - MASS * G) < 1e-12
    np.testing.assert_allclose(got.body_rates, 0.0, atol=1e-15)
    np.testing.assert_allclose(got.body_accel, 0.0, atol=1e-15)
    np.testing.assert_allclose(got.torque, 0.0, atol=1e-15)


def test_hover_vectorised_and_custom_g():
    got = flatness.endogenous(np.zeros((4, 5, 3)), yaw=(0.3, 0.0, 0.0), mass=2.0,
                              inertia=INERTIA_DIAG, g=9.81)
    np.testing.assert_allclose(got.thrust, np.full(5, 2.0 * 9.81), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(got.euler), np.tile([0, 0, 0.3], (5, 1)),
                               atol=1e-15)
    np.testing.assert_allclose(got.torque, 0.0, atol=1e-15)


def test_hover_while_yawing():
    """Level hover with psi_dot, psi_ddot: omega = [0, 0, psi_dot],
    omega_dot = [0, 0, psi_ddot], tau = J omega_dot + omega x J omega."""
    pd, pdd = 0.8, -1.3
    got = flatness.endogenous(np.zeros((4, 3)), yaw=(0.4, pd, pdd), mass=MASS,
                              inertia=INERTIA_FULL)
    w, wd = np.array([0, 0, pd]), np.array([0, 0, pdd])
    np.testing.assert_allclose(got.body_rates, w, atol=1e-15)
    np.testing.assert_allclose(got.body_accel, wd, atol=1e-15)
    np.testing.assert_allclose(got.torque, INERTIA_FULL @ wd + np.cross(w, INERTIA_FULL @ w),
                               atol=1e-15)
    assert abs(got.thrust - MASS * G) < 1e-12


# ----------------------------------------------------------------------------- 4. paper facts
def test_limit_cycle_eq12_velocity_at_1_0():
    f = fields.from_spec(LC_PAPER)
    d = np.asarray(f.flow(np.array([1.0, 0.0, 0.0])))
    np.testing.assert_allclose(d[0], [0.0, -1.0, 0.0], atol=1e-15)


def test_limit_cycle_eq12_closed_form():
    """V = [x2, -x1] - 0.5 sin(x1^2 + x2^2 - 1) [x1, x2], vz = 0 (eq. 12), numerically."""
    pts = sample_points("eq12", [], 30)
    v = np.asarray(fields.from_spec(LC_PAPER).flow(pts, order=1))[0]
    s = 0.5 * np.sin(pts[:, 0] ** 2 + pts[:, 1] ** 2 - 1)
    want = np.stack([pts[:, 1] - s * pts[:, 0], -pts[:, 0] - s * pts[:, 1],
                     0 * pts[:, 0]], axis=1)
    np.testing.assert_allclose(v, want, atol=1e-14)


CIRCLES = {
    "paper": ({"type": "limit_cycle", "center": [0, 0]}, [0, 0, 0], 1.0, 1.0, 1),
    "r1.7_s2.3_ccw_3d_centre": ({"type": "limit_cycle", "center": [0.9, 1.5, -0.5],
                                 "radius": 1.7, "speed": 2.3, "gain": 1.1,
                                 "direction": -1}, [0.9, 1.5, -0.5], 1.7, 2.3, -1),
}


@pytest.mark.parametrize("cid", list(CIRCLES))
def test_limit_cycle_is_uniform_circular_motion_on_its_circle(cid):
    spec, c, rad, spd, d = CIRCLES[cid]
    f = fields.from_spec(spec)
    alpha = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    c = np.asarray(c, float)
    pts = c + rad * np.stack([np.cos(alpha), np.sin(alpha), 0 * alpha], axis=1)
    got = np.asarray(f.flow(pts))
    omega = -d * spd / rad  # d(alpha)/dt: direction +1 runs x -> -y
    zc = rad * np.exp(1j * alpha)
    for k in range(1, 5):
        zk = zc * (1j * omega) ** k
        want = np.stack([zk.real, zk.imag, 0 * alpha], axis=1)
        assert rel_err(got[k - 1], want) <= 1e-12, k
        mags = np.linalg.norm(got[k - 1], axis=1)
        np.testing.assert_allclose(mags, spd * (spd / rad) ** (k - 1), rtol=1e-12)
    # |a| = speed^2/r, pointing to the centre
    a_hat = got[1] / np.linalg.norm(got[1], axis=1)[:, None]
    np.testing.assert_allclose(a_hat, -(pts - c) / rad, atol=1e-12)


SPIRALS = {
    "paper_cw_dir+1": ({"type": "log_spiral", "center": [0, 0], "b": 0.2},
                       [-1.5, 0.0, 0.0], [0, 0, 0], 0.2, 1),
    "dir-1_rate1.5": ({"type": "log_spiral", "center": [0, 0], "b": 0.2, "rate": 1.5,
                       "direction": -1}, [-1.5, 0.0, 0.0], [0, 0, 0], 0.2, -1),
    "paper_flown_translated": ({"type": "log_spiral", "center": [0.9, 1.5, -0.5],
                                "b": 0.2}, [0.9, 0.0, -0.5], [0.9, 1.5, -0.5], 0.2, 1),
}


@pytest.mark.parametrize("sid", list(SPIRALS))
def test_log_spiral_integral_curve(sid):
    """r = a e^(-b theta') with a = 1.5 and theta' = direction * (theta - theta0),
    theta = atan2(u2, u1) the x-y polar angle about the centre (x -> y positive)."""
    spec, start, c, b, d = SPIRALS[sid]
    f = fields.from_spec(spec)
    sol = solve_ivp(lambda t, p: np.asarray(f.flow(p, order=1))[0], (0.0, 8.0),
                    np.asarray(start, float), method="DOP853", rtol=1e-11, atol=1e-13,
                    t_eval=np.linspace(0, 8, 81))
    assert sol.success
    u = sol.y.T - np.asarray(c, float)
    np.testing.assert_allclose(u[:, 2], 0.0, atol=1e-12)
    r = np.hypot(u[:, 0], u[:, 1])
    th = np.unwrap(np.arctan2(u[:, 1], u[:, 0]))
    thp = d * (th - th[0])
    assert np.all(np.diff(thp) > 0)  # turns the way `direction` says
    np.testing.assert_allclose(r, 1.5 * np.exp(-b * thp), rtol=1e-8)
    assert r[-1] < 0.5 * r[0]  # converges to the centre
    # the other sign convention would be clearly wrong
    assert np.max(np.abs(r - 1.5 * np.exp(b * thp))) > 0.5


def test_rates_match_numerical_differentiation_along_integrated_flow():
    """Issue 2: body rates / angular acceleration against finite differences of the
    rotation along an integrated flow (psi(t) quadratic in t)."""
    spec = FLAT_FIELDS["limit_cycle_fast"]
    f = fields.from_spec(spec)
    sol = solve_ivp(lambda t, p: np.asarray(f.flow(p, order=1))[0], (0.0, 1.0),
                    np.array([0.9 + 1.3, 1.5 + 0.2, -0.8]), method="DOP853", rtol=1e-12,
                    atol=1e-13, dense_output=True)
    p0, pd, pdd = 0.3, 0.6, -0.9

    def state(t):
        psi = (p0 + pd * t + 0.5 * pdd * t * t, pd + pdd * t, pdd)
        return flatness.endogenous(np.asarray(f.flow(sol.sol(t))), yaw=psi, mass=MASS,
                                   inertia=INERTIA_FULL)

    h = 1e-4
    for t in (0.3, 0.55, 0.8):
        s0, sp_, sm = state(t), state(t + h), state(t - h)
        Rdot = (np.asarray(sp_.rotation) - np.asarray(sm.rotation)) / (2 * h)
        S = np.asarray(s0.rotation).T @ Rdot
        w_fd = np.array([S[2, 1], S[0, 2], S[1, 0]])
        np.testing.assert_allclose(s0.body_rates, w_fd, atol=1e-6 * max(1, np.abs(w_fd).max()))
        wd_fd = (np.asarray(sp_.body_rates) - np.asarray(sm.body_rates)) / (2 * h)
        np.testing.assert_allclose(s0.body_accel, wd_fd, atol=1e-6 * max(1, np.abs(wd_fd).max()))
        assert np.abs(np.asarray(s0.body_rates)).max() > 0.1


def test_speed_limit_never_above_max_and_identity_at_low_speed():
    """Issue 2: speed_limit is smooth, never above max, ~identity at low speed."""
    pts = sample_points("speed_limit_props", [], 200)
    fast = {"type": "scale", "factor": 40.0, "field": EXPR_ALL}
    v = np.asarray(fields.from_spec(fast).flow(pts, order=1))[0]
    w = np.asarray(fields.from_spec({"type": "speed_limit", "max_speed": 2.0,
                                     "field": fast}).flow(pts, order=1))[0]
    assert np.linalg.norm(v, axis=1).max() > 20
    assert np.linalg.norm(w, axis=1).max() < 2.0
    slow = {"type": "scale", "factor": 1e-3, "field": EXPR_ALL}
    v = np.asarray(fields.from_spec(slow).flow(pts, order=1))[0]
    w = np.asarray(fields.from_spec({"type": "speed_limit", "max_speed": 2.0,
                                     "field": slow}).flow(pts, order=1))[0]
    np.testing.assert_allclose(w, v, rtol=1e-10)
