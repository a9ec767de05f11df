"""Symbolic (sympy) forms of a field and of its flow derivatives.

Used as the independent baseline of ``flatfield bench fields``: the textbook route of
Theorem 2 -- differentiate V symbolically, sigma^(k+1) = J(sigma^(k)) V -- with common
subexpression elimination and lambdify. sympy is imported only here.
"""
from __future__ import annotations

from fields.field import Field, _lowered

__all__ = ["field_exprs", "flow_exprs", "lambdify_flow"]


def field_exprs(field: Field):
    """(sympy Matrix V(x, y, z), (x, y, z) symbols) of a field, from its graph."""
    import sympy as sp

    g, out = _lowered(field._key)
    X = sp.symbols("x y z", real=True)
    env = dict(zip("xyz", X))
    vals: dict[int, object] = {}
    fn = {"sqrt": sp.sqrt, "exp": sp.exp, "log": sp.log, "sin": sp.sin, "cos": sp.cos,
          "tan": sp.tan, "tanh": sp.tanh}
    for i in g.reachable(list(out)):
        n = g.nodes[i]
        a = [vals[j] for j in n.args]
        if n.op == "const":
            v = sp.Float(n.value, 17)
        elif n.op == "var":
            v = env[n.value]
        elif n.op == "add":
            v = a[0] + a[1]
        elif n.op == "sub":
            v = a[0] - a[1]
        elif n.op == "mul":
            v = a[0] * a[1]
        elif n.op == "div":
            v = a[0] / a[1]
        elif n.op == "neg":
            v = -a[0]
        elif n.op == "powf":
            v = a[0] ** sp.Float(n.value, 17)
        elif n.op == "atan2":
            v = sp.atan2(a[0], a[1])
        else:
            v = fn[n.op](a[0])
        vals[i] = v
    return sp.Matrix([vals[i] for i in out]), X


def flow_exprs(field: Field, order: int = 4):
    """sympy expressions of the first ``order`` flow derivatives (list of 3-Matrices)."""
    import sympy as sp

    V, X = field_exprs(field)
    q = sp.Matrix(X)
    out = [V]
    for _ in range(order - 1):
        out.append(out[-1].jacobian(q) * V)
    return out, X


def lambdify_flow(field: Field, order: int = 4, module: str = "math"):
    """A CSE'd lambdified flow function ``f(x, y, z) -> list`` of order*3 values.
    The expressions are passed as one flat list: a nested list disables CSE."""
    import sympy as sp

    exprs, X = flow_exprs(field, order)
    flat = [e for m in exprs for e in m]
    return sp.lambdify(X, flat, modules=module, cse=True)


def endogenous_exprs(mass: float, inertia, g: float):
    """sympy outputs of the endogenous transform from the paper's Euler-angle formulas
    (Theorem 1), with psi(t) and the acceleration as time series so that psi' and psi''
    enter. Inputs: a (3), jerk (3), snap (3), psi, psi', psi''. Outputs (flat): euler
    (3), quaternion (4), body rates (3), body angular acceleration (3), thrust, torque (3).
    """
    import sympy as sp

    t = sp.Symbol("t", real=True)
    a = sp.symbols("a1:4", real=True)
    j = sp.symbols("j1:4", real=True)
    s = sp.symbols("s1:4", real=True)
    ps = sp.symbols("psi psi_d psi_dd", real=True)
    acc = [a[i] + j[i] * t + s[i] * t ** 2 / 2 for i in range(3)]
    psi = ps[0] + ps[1] * t + ps[2] * t ** 2 / 2
    ba = -sp.cos(psi) * acc[0] - sp.sin(psi) * acc[1]
    bb = g - acc[2]
    bc = -sp.sin(psi) * acc[0] + sp.cos(psi) * acc[1]
    theta = sp.atan2(ba, bb)
    phi = sp.atan2(bc, sp.sqrt(ba ** 2 + bb ** 2))
    rates = sp.Matrix([
        [1, 0, -sp.sin(theta)],
        [0, sp.cos(phi), sp.sin(phi) * sp.cos(theta)],
        [0, -sp.sin(phi), sp.cos(phi) * sp.cos(theta)],
    ]) * sp.Matrix([sp.diff(phi, t), sp.diff(theta, t), sp.diff(psi, t)])
    accel = rates.diff(t)
    J = sp.Matrix(inertia) if len(inertia) == 3 and not hasattr(inertia[0], "__len__") else None
    J = sp.diag(*inertia) if J is not None else sp.Matrix(inertia)
    w0 = rates.subs(t, 0)
    wd0 = accel.subs(t, 0)
    tau = J * wd0 + w0.cross(J * w0)
    thrust = mass * sp.sqrt(a[0] ** 2 + a[1] ** 2 + (g - a[2]) ** 2)
    e = [phi.subs(t, 0), theta.subs(t, 0), ps[0]]
    h = [x / 2 for x in e]
    cr, sr, cp, sp_, cy, sy = (sp.cos(h[0]), sp.sin(h[0]), sp.cos(h[1]), sp.sin(h[1]),
                               sp.cos(h[2]), sp.sin(h[2]))
    quat = [cy * cp * cr + sy * sp_ * sr, cy * cp * sr - sy * sp_ * cr,
            cy * sp_ * cr + sy * cp * sr, sy * cp * cr - cy * sp_ * sr]
    outs = e + quat + list(w0) + list(wd0) + [thrust] + list(tau)
    return outs, list(a) + list(j) + list(s) + list(ps)


def lambdify_endogenous(mass: float, inertia, g: float, module: str = "math"):
    """CSE'd lambdified :func:`endogenous_exprs`: f(a1..3, j1..3, s1..3, psi, psi', psi'')."""
    import sympy as sp

    outs, args = endogenous_exprs(mass, inertia, g)
    return sp.lambdify(args, outs, modules=module, cse=True)
