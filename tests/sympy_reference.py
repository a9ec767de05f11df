"""Independent symbolic (sympy) reference for ``fields/``.

Written from the documented behaviour only (issue 2 and ../shared/PAPER.md), without
reading the implementation:

* :func:`field_expr` builds the velocity field of a spec dict as three sympy
  expressions of position, recursively, from the formulas of each node type;
* :func:`flow_exprs` gives the four flow derivatives by the Jacobian recursion of
  Theorem 2 (sigma' = V, sigma^(k+1) = J(sigma^(k)) V, Jacobian of the composed function);
* :func:`flow_evaluator` lambdifies them (with CSE) to mpmath and evaluates at high
  precision, cached per spec;
* :func:`endogenous_evaluator` is the endogenous (flatness) transform written from the
  paper's Euler-angle formulas, with psi a function of time, differentiated along time by
  the chain rule (derivatives of the acceleration are the flow's jerk and snap).

Nothing here imports ``fields``.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass

import mpmath
import numpy as np
import sympy as sp
from sympy.parsing.sympy_parser import (
    convert_xor,
    parse_expr,
    standard_transformations,
)

X = sp.symbols("x y z", real=True)
G0 = 9.80665
DPS = 40  # mpmath working precision (decimal digits)


# --------------------------------------------------------------------------- helpers
def num(v) -> sp.Expr:
    """A spec number as an exact sympy number (the double's exact binary value)."""
    v = float(v)
    if v.is_integer():
        return sp.Integer(int(v))
    return sp.Rational(v)  # exact value of the IEEE double


def vec3(v) -> list[sp.Expr]:
    v = [num(c) for c in v]
    if len(v) == 2:
        v.append(sp.Integer(0))
    assert len(v) == 3, v
    return v


def Rz(yaw) -> sp.Matrix:
    c, s = sp.cos(yaw), sp.sin(yaw)
    return sp.Matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def Ry(a) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rx(a) -> sp.Matrix:
    c, s = sp.cos(a), sp.sin(a)
    return sp.Matrix([[1, 0, 0], [0, c, -s], [0, s, c]])


_FUNCS = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "exp": sp.exp, "log": sp.log,
    "sqrt": sp.sqrt, "tanh": sp.tanh, "atan2": sp.atan2, "pi": sp.pi, "e": sp.E,
}


def parse_expression(text: str, P) -> sp.Expr:
    """Parse a (trusted, test-authored) expression string; '^' means power (as '**')."""
    local = dict(_FUNCS)
    tmp = sp.symbols("_x _y _z", real=True)
    local.update({"x": tmp[0], "y": tmp[1], "z": tmp[2]})
    expr = parse_expr(
        str(text),
        local_dict=local,
        global_dict={"Integer": sp.Integer, "Float": sp.Float, "Rational": sp.Rational},
        transformations=standard_transformations + (convert_xor,),
        evaluate=True,
    )
    free = expr.free_symbols - set(tmp)
    assert not free, f"unknown names {free} in {text!r}"
    return sp.sympify(expr).xreplace(dict(zip(tmp, P)))


# --------------------------------------------------------------------------- fields
def field_expr(spec: dict, P=None) -> list[sp.Expr]:
    """Velocity of the field ``spec`` at the position vector ``P`` (3 sympy expressions)."""
    if P is None:
        P = list(X)
    P = list(P)
    t = spec["type"]
    zero = sp.Integer(0)

    if t == "limit_cycle":
        c = vec3(spec["center"])
        rad = num(spec.get("radius", 1))
        spd = num(spec.get("speed", 1))
        gain = num(spec.get("gain", 0.5))
        d = num(spec.get("direction", 1))
        u1, u2 = (P[0] - c[0]) / rad, (P[1] - c[1]) / rad
        s = gain * sp.sin(u1**2 + u2**2 - 1)
        return [spd * (u2 * d - s * u1), spd * (-u1 * d - s * u2), zero]

    if t == "log_spiral":
        c = vec3(spec["center"])
        b = num(spec.get("b", 0.2))
        rate = num(spec.get("rate", 1))
        d = num(spec.get("direction", 1))
        u1, u2 = P[0] - c[0], P[1] - c[1]
        return [rate * (-b * u1 - d * u2), rate * (d * u1 - b * u2), zero]

    if t in ("attractor", "repeller"):
        at = vec3(spec["at"])
        A = num(spec.get("amplitude", 1))
        sig = num(spec.get("sigma", 1))
        planar = bool(spec.get("planar", False))
        n = 2 if planar else 3
        dx = [P[i] - at[i] for i in range(n)]
        r2 = sum(q**2 for q in dx)
        G = A * sp.exp(-r2 / (2 * sig**2))
        if t == "attractor":
            v = [G / sig**2 * (-q) for q in dx]  # (at - x)
        else:
            v = [G / sp.sqrt(r2) * q for q in dx]  # (x - at)/|x - at|
        return v + [zero] * (3 - n)

    if t == "uniform":
        return vec3(spec["velocity"])

    if t == "altitude_hold":
        z0 = num(spec["z"])
        gain = num(spec.get("gain", 1))
        return [zero, zero, -gain * (P[2] - z0)]

    if t == "expression":
        return [parse_expression(spec.get(k, "0"), P) for k in ("vx", "vy", "vz")]

    if t == "sum":
        out = [zero, zero, zero]
        for term in spec["terms"]:
            v = field_expr(term, P)
            out = [a + b for a, b in zip(out, v)]
        return out

    if t == "scale":
        k = num(spec["factor"])
        return [k * v for v in field_expr(spec["field"], P)]

    if t == "translate":
        off = vec3(spec["offset"])
        return field_expr(spec["field"], [P[i] - off[i] for i in range(3)])

    if t == "rotate":
        R = Rz(num(spec["yaw"]))
        q = list(R.T * sp.Matrix(P))
        return list(R * sp.Matrix(field_expr(spec["field"], q)))

    if t == "speed_limit":
        m = num(spec["max_speed"])
        v = field_expr(spec["field"], P)
        s2 = sum(c**2 for c in v)  # |V|^4 = (V.V)^2: smooth also at V = 0
        den = (1 + (s2 / m**2) ** 2) ** sp.Rational(1, 4)
        return [c / den for c in v]

    raise ValueError(f"reference: unknown node type {t!r}")


def flow_exprs(V, order: int = 4) -> list[list[sp.Expr]]:
    """[V, J(V)V, J(J(V)V)V, ...]: the Jacobian recursion of PAPER.md Theorem 2."""
    Vm = sp.Matrix(V)
    out = [Vm]
    for _ in range(order - 1):
        out.append(out[-1].jacobian(sp.Matrix(X)) * Vm)
    return [list(m) for m in out]


def _key(spec) -> str:
    return json.dumps(spec, sort_keys=True)


@functools.lru_cache(maxsize=None)
def generic_flow(order: int = 4):
    """The Jacobian recursion applied to a generic field V(x, y, z) (undefined sympy
    functions): the flow derivatives as polynomials in the partial derivatives of V, e.g.
    jerk = D2V[V, V] + DV DV V. Returns (keys, fn): ``keys`` lists (component i, sorted
    multi-index) of every partial that occurs, and ``fn(*values)`` evaluates the
    order*3 flow derivatives (mpmath) from their values."""
    Vg = [sp.Function(f"V{i + 1}")(*X) for i in range(3)]
    ders = flow_exprs(Vg, order)
    flat = [e for d in ders for e in d]
    table = {}
    for e in flat:
        for dv in e.atoms(sp.Derivative):
            i = Vg.index(dv.expr)
            idx = tuple(sorted(X.index(v) for v, k in dv.variable_count for _ in range(k)))
            table[dv] = (i, idx)
    keys = [(i, ()) for i in range(3)]
    keys += sorted(set(table.values()) - set(keys), key=lambda k: (len(k[1]), k))
    syms = sp.symbols(f"w0:{len(keys)}", real=True)
    sym_of = dict(zip(keys, syms))
    # replace the derivatives first (they contain the V_i themselves), then the V_i
    flat = [e.xreplace({d: sym_of[k] for d, k in table.items()}) for e in flat]
    flat = [e.xreplace({Vg[i]: sym_of[(i, ())] for i in range(3)}) for e in flat]
    assert all(not e.atoms(sp.Function) for e in flat)
    return keys, sp.lambdify(syms, flat, modules="mpmath", cse=True)


def concrete_partials(V, keys):
    """The partial derivatives of the concrete field V named by ``keys`` (each built by
    differentiating the one of one order less: D_xxy V_i = d/dy D_xx V_i)."""
    cache = {}

    def partial(i, idx):
        if (i, idx) not in cache:
            cache[(i, idx)] = V[i] if not idx else sp.diff(partial(i, idx[:-1]), X[idx[-1]])
        return cache[(i, idx)]

    return [partial(i, idx) for i, idx in keys]


@functools.lru_cache(maxsize=None)
def _flow_fn(key: str, order: int):
    keys, combine = generic_flow(order)
    dfn = sp.lambdify(X, concrete_partials(field_expr(json.loads(key)), keys),
                      modules="mpmath", cse=True)
    return lambda *p: combine(*dfn(*p))


@functools.lru_cache(maxsize=None)
def _flow_fn_direct(key: str, order: int):
    flat = [e for d in flow_exprs(field_expr(json.loads(key)), order) for e in d]
    return sp.lambdify(X, flat, modules="mpmath", cse=True)


def flow_evaluator(spec: dict, order: int = 4, direct: bool = False):
    """Return f(points) -> (order, N, 3) float array of the reference flow derivatives
    (evaluated in mpmath at DPS digits, rounded to double at the end).

    direct=False (default, fast): the Jacobian recursion done once on a generic V, then
    the concrete field's partial derivatives substituted (the chain rule, exactly).
    direct=True (slow for nested fields): the Jacobian recursion on the concrete
    composed expressions themselves. The tests check that both agree."""
    fn = (_flow_fn_direct if direct else _flow_fn)(_key(spec), order)

    def f(points):
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        out = np.empty((order, len(pts), 3))
        with mpmath.workdps(DPS):
            for n, p in enumerate(pts):
                vals = fn(*[mpmath.mpf(float(c)) for c in p])
                out[:, n, :] = np.array([float(mpmath.re(v)) for v in vals]).reshape(order, 3)
        return out

    return f


# --------------------------------------------------------------------------- flatness
SYM_V = sp.symbols("v1:4", real=True)
SYM_A = sp.symbols("a1:4", real=True)
SYM_J = sp.symbols("j1:4", real=True)
SYM_S = sp.symbols("s1:4", real=True)
SYM_PSI = sp.symbols("psi psi_d psi_dd", real=True)
SYM_G, SYM_M = sp.symbols("g m", positive=True)
SYM_I = sp.symbols("J11 J12 J13 J22 J23 J33", real=True)

# d/dt along the trajectory: v' = a, a' = j (jerk), j' = s (snap), psi' = psi_d, ...
_NEXT = {**dict(zip(SYM_V, SYM_A)), **dict(zip(SYM_A, SYM_J)), **dict(zip(SYM_J, SYM_S)),
         SYM_PSI[0]: SYM_PSI[1], SYM_PSI[1]: SYM_PSI[2]}


def D(e):
    """Total time derivative by the chain rule (fails if a 5th derivative were needed)."""
    e = sp.sympify(e)
    free = e.free_symbols
    bad = free & {*SYM_S, SYM_PSI[2]}
    assert not bad, f"would need the derivative of {bad}"
    return sum((sp.diff(e, q) * dq for q, dq in _NEXT.items() if q in free), sp.Integer(0))


def vee(S: sp.Matrix) -> list:
    return [S[2, 1], S[0, 2], S[1, 0]]


@dataclass
class EndoExprs:
    phi: sp.Expr
    theta: sp.Expr
    psi: sp.Expr
    R: sp.Matrix
    quat: list
    rates: list
    accel: list
    thrust: sp.Expr
    torque: list


def endogenous_exprs(yaw: str = "fixed") -> EndoExprs:
    """The paper's endogenous transform, as expressions of the flow derivatives
    (v, a, j, s) and of psi, psi_dot, psi_ddot.

    yaw = "fixed": psi(t) is a given function of time (psi, psi_d, psi_dd are inputs);
    yaw = "velocity": psi(t) = atan2(v2(t), v1(t)) (nose along the horizontal velocity),
    differentiated along time like everything else."""
    a = list(SYM_A)
    if yaw == "fixed":
        psi = SYM_PSI[0]
    elif yaw == "velocity":
        psi = sp.atan2(SYM_V[1], SYM_V[0])
    else:
        raise ValueError(yaw)
    g = SYM_G
    ba = -sp.cos(psi) * a[0] - sp.sin(psi) * a[1]
    bb = g - a[2]
    bc = -sp.sin(psi) * a[0] + sp.cos(psi) * a[1]
    theta = sp.atan2(ba, bb)
    phi = sp.atan2(bc, sp.sqrt(ba**2 + bb**2))
    R = Rz(psi) * Ry(theta) * Rx(phi)
    eul_d = [D(phi), D(theta), D(psi)]
    sph, cph = sp.sin(phi), sp.cos(phi)
    sth, cth = sp.sin(theta), sp.cos(theta)
    E = sp.Matrix([[1, 0, -sth], [0, cph, sph * cth], [0, -sph, cph * cth]])
    rates = list(E * sp.Matrix(eul_d))
    accel = [D(w) for w in rates]
    J11, J12, J13, J22, J23, J33 = SYM_I
    Jm = sp.Matrix([[J11, J12, J13], [J12, J22, J23], [J13, J23, J33]])
    w = sp.Matrix(rates)
    torque = list(Jm * sp.Matrix(accel) + w.cross(Jm * w))
    thrust = SYM_M * sp.sqrt(a[0] ** 2 + a[1] ** 2 + (a[2] - g) ** 2)
    cr, sr = sp.cos(phi / 2), sp.sin(phi / 2)
    cp, spp = sp.cos(theta / 2), sp.sin(theta / 2)
    cy, sy = sp.cos(psi / 2), sp.sin(psi / 2)
    quat = [  # q = q_z(psi) * q_y(theta) * q_x(phi), [w, x, y, z]
        cr * cp * cy + sr * spp * sy,
        sr * cp * cy - cr * spp * sy,
        cr * spp * cy + sr * cp * sy,
        cr * cp * sy - sr * spp * cy,
    ]
    return EndoExprs(phi=phi, theta=theta, psi=psi, R=R, quat=quat, rates=rates,
                     accel=accel, thrust=thrust, torque=torque)


ENDO_ARGS = (*SYM_V, *SYM_A, *SYM_J, *SYM_S, *SYM_PSI, SYM_G, SYM_M, *SYM_I)


@functools.lru_cache(maxsize=None)
def _endo_fn(yaw: str):
    e = endogenous_exprs(yaw)
    flat = [e.phi, e.theta, e.psi, *e.quat, *list(e.R), *e.rates, *e.accel, e.thrust,
            *e.torque]
    return sp.lambdify(ENDO_ARGS, flat, modules="mpmath", cse=True)


def endogenous_evaluator(yaw: str = "fixed"):
    """f(derivs (4,3), psi3=(psi, psi_d, psi_dd), mass, inertia 3x3, g) -> dict of float
    arrays: euler (3,), quaternion (4,), rotation (3,3), body_rates, body_accel (3,),
    thrust (), torque (3,). For yaw="velocity" psi3 is ignored."""
    fn = _endo_fn(yaw)

    def f(derivs, psi3=(0.0, 0.0, 0.0), mass=1.0, inertia=np.eye(3), g=G0):
        d = np.asarray(derivs, dtype=float).reshape(4, 3)
        I = np.asarray(inertia, dtype=float)
        args = [*d.ravel(), *psi3, g, mass, I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2],
                I[2, 2]]
        with mpmath.workdps(DPS):
            vals = [float(mpmath.re(v)) for v in fn(*[mpmath.mpf(float(c)) for c in args])]
        vals = np.array(vals)
        return {
            "euler": vals[0:3], "quaternion": vals[3:7], "rotation": vals[7:16].reshape(3, 3),
            "body_rates": vals[16:19], "body_accel": vals[19:22], "thrust": vals[22],
            "torque": vals[23:26],
        }

    return f
