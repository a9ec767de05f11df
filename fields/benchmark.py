"""`flatfield bench fields`: flow and flatness speed, side by side with a symbolic baseline.

The baseline is the textbook route, built here in the same run: sympy differentiates
V by the Jacobian recursion of Theorem 2, the endogenous transform is written from
the paper's Euler-angle formulas, and both are lambdified with common-subexpression
elimination (a flat list of outputs, so CSE applies) to ``math`` for one point and to
``numpy`` for many. Ours is Taylor-mode code generated per spec (:mod:`fields.taylor`).
"""
from __future__ import annotations

import statistics
import time

import numpy as np

import fields.field as field_mod
from fields.field import from_spec
from fields.flatness import endogenous, endogenous_point
from fields.paper import CENTRE, limit_cycle, log_spiral

MASS, INERTIA, G = 0.8, (4.9e-3, 4.9e-3, 8.8e-3), 9.80665
POINT = (0.5, 0.5, -0.45)


def obstacle() -> dict:
    return {"type": "sum", "terms": [
        {"type": "attractor", "at": [2.4, 2.0, -0.5], "amplitude": 3.0, "sigma": 1.5, "planar": True},
        {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 1.0, "sigma": 0.3,
         "min_distance": 0.2, "planar": True},
        {"type": "altitude_hold", "z": -0.5, "gain": 1.5}]}


def ten_terms() -> dict:
    """A 10-term composition: every primitive, nested combinators and an expression."""
    c = list(CENTRE)
    return {"type": "speed_limit", "max_speed": 2.5, "field": {"type": "sum", "terms": [
        limit_cycle(1.0)["terms"][0],
        {"type": "scale", "factor": 0.3, "field": log_spiral()["terms"][0]},
        {"type": "attractor", "at": [2.0, 2.0, -0.5], "amplitude": 0.5, "sigma": 1.0},
        {"type": "repeller", "at": [0.0, 0.0, -0.5], "amplitude": 0.3, "sigma": 0.4},
        {"type": "repeller", "at": [2.0, 0.0, -0.5], "amplitude": 0.3, "sigma": 0.4, "planar": True},
        {"type": "uniform", "velocity": [0.1, 0.0, 0.0]},
        {"type": "altitude_hold", "z": -0.5, "gain": 1.0},
        {"type": "rotate", "yaw": 0.3, "field": {"type": "translate", "offset": c,
                                                  "field": {"type": "limit_cycle", "center": [0, 0], "radius": 0.5}}},
        {"type": "expression", "vx": "0.1*tanh(y - 1.5)", "vy": "0.05*sin(x)*exp(-z^2)",
         "vz": "0.02*atan2(y, x + 3)"},
        {"type": "scale", "factor": 0.2, "field": {"type": "uniform", "velocity": [0.0, 0.1, 0.0]}},
    ]}}


FIELDS = {"limit_cycle": limit_cycle, "log_spiral": log_spiral, "obstacle": obstacle}


def _median_us(fn, reps: int, batch: int = 50) -> float:
    fn()
    samples = []
    for _ in range(reps):
        t = time.perf_counter_ns()
        for _ in range(batch):
            fn()
        samples.append((time.perf_counter_ns() - t) / batch / 1e3)
    return statistics.median(samples)


def _rate(fn, n: int, reps: int) -> float:
    fn()
    best = min(_timed(fn) for _ in range(reps))
    return n / best


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _assemble(values: list, n: int) -> np.ndarray:
    """(n, len(values)) array of the values, constants broadcast (as ours returns)."""
    out = np.empty((n, len(values)))
    for i, v in enumerate(values):
        out[:, i] = v
    return out


def _clear_caches() -> None:
    field_mod._lowered.cache_clear()
    field_mod._compiled.cache_clear()


def _ready(spec: dict) -> float:
    """Seconds from a spec to compiled one-point and vectorised evaluators (cold)."""
    _clear_caches()
    t = time.perf_counter()
    f = from_spec(spec)
    f.evaluator(4)
    f.evaluator(4, vectorised=True)
    return time.perf_counter() - t


def measure(quick: bool = False) -> dict:
    from fields.symbolic import lambdify_endogenous, lambdify_flow

    reps = 20 if quick else 200
    n = 20_000 if quick else 100_000
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.3, 2.1, n), rng.uniform(0.3, 2.7, n),
                           rng.uniform(-0.7, -0.3, n)])
    x, y, z = (pts[:, i].copy() for i in range(3))
    t0 = time.perf_counter()
    tr_math = lambdify_endogenous(MASS, INERTIA, G, "math")
    tr_np = lambdify_endogenous(MASS, INERTIA, G, "numpy")
    transform_build = time.perf_counter() - t0
    yaw = (0.0, 0.0, 0.0)
    out: dict = {"points": n, "fields": {}, "baseline_transform_build_s": transform_build}
    for name, make in FIELDS.items():
        spec = make()
        ready = _ready(spec)
        f = from_spec(spec)
        ev = f.evaluator(4)
        t0 = time.perf_counter()
        b_math = lambdify_flow(f, 4, "math")
        b_np = lambdify_flow(f, 4, "numpy")
        base_build = time.perf_counter() - t0
        err = np.max(np.abs(np.array(b_math(*POINT)) - np.array(ev(*POINT))))

        def ours_tick(ev=ev):
            endogenous_point(ev(*POINT), yaw, MASS, INERTIA, G)

        def base_tick(b=b_math):
            d = b(*POINT)
            tr_math(*d[3:12], 0.0, 0.0, 0.0)

        # The baseline's outputs are assembled into the same arrays ours returns
        # ((4, N, 3) derivatives; stacked state), so both do the same job.
        def base_many_flow(b=b_np):
            return _assemble(b(x, y, z), n).reshape(n, 4, 3).transpose(1, 0, 2)

        def base_many_both(b=b_np):
            d = b(x, y, z)
            return _assemble(tr_np(*d[3:12], 0.0, 0.0, 0.0), n)

        out["fields"][name] = {
            "one_point_us": {
                "flow": _median_us(lambda: ev(*POINT), reps),
                "flow_array_api": _median_us(lambda: f.flow(POINT), reps),
                "flow_baseline": _median_us(lambda: b_math(*POINT), reps),
                "flow_transform": _median_us(ours_tick, reps),
                "flow_transform_array_api": _median_us(
                    lambda: endogenous(f.flow(POINT), yaw, MASS, INERTIA, G), reps),
                "flow_transform_baseline": _median_us(base_tick, reps),
            },
            "many_points_per_s": {
                "flow": _rate(lambda: f.flow(pts), n, 3),
                "flow_baseline": _rate(base_many_flow, n, 3),
                "flow_transform": _rate(lambda: endogenous(f.flow(pts), yaw, MASS, INERTIA, G), n, 3),
                "flow_transform_baseline": _rate(base_many_both, n, 3),
            },
            "ready_s": ready,
            "baseline_build_s": base_build,
            "max_abs_diff_vs_baseline": float(err),
        }
    out["ten_term_ready_s"] = _ready(ten_terms())
    return out


def format_table(fig: dict) -> str:
    rows = [f"flatfield bench fields  ({fig['points']} points for the vectorised rows; "
            "ours vs sympy CSE+lambdify baseline)", ""]
    hdr = f"{'field':<12} {'metric':<34} {'ours':>12} {'baseline':>12} {'ratio':>7}"
    rows += [hdr, "-" * len(hdr)]
    for name, f in fig["fields"].items():
        one, many = f["one_point_us"], f["many_points_per_s"]
        for label, a, b in (("1 point: flow (us, median)", one["flow"], one["flow_baseline"]),
                            ("1 point: flow + transform (us)", one["flow_transform"],
                             one["flow_transform_baseline"])):
            rows.append(f"{name:<12} {label:<34} {a:12.2f} {b:12.2f} {b / a:6.2f}x")
        rows.append(f"{name:<12} {'  (array API: flow / + transform)':<34} "
                    f"{one['flow_array_api']:12.2f} {one['flow_transform_array_api']:12.2f}")
        for label, a, b in (("many: flow (Mpts/s)", many["flow"], many["flow_baseline"]),
                            ("many: flow + transform (Mpts/s)", many["flow_transform"],
                             many["flow_transform_baseline"])):
            rows.append(f"{name:<12} {label:<34} {a / 1e6:12.2f} {b / 1e6:12.2f} {a / b:6.2f}x")
        rows.append(f"{name:<12} {'spec -> ready evaluator (s)':<34} {f['ready_s']:12.4f} "
                    f"{f['baseline_build_s']:12.3f}")
        rows.append("")
    rows.append(f"10-term composition: spec -> ready evaluator {fig['ten_term_ready_s']:.3f} s")
    rows.append(f"baseline transform build (sympy): {fig['baseline_transform_build_s']:.2f} s")
    return "\n".join(rows)
