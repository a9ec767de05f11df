/* The SE(3) controller's per-tick law (companion.flight.control, steps 1-5 of its
 * docstring), compiled: it runs every control tick, and as Python floats it was the
 * largest part of a tick (measured: 32 of a tick's 105 us back to back, 43-84 of
 * 129-295 us after 4 ms asleep, as between ticks). The arithmetic is the Python it
 * replaces, operation for operation, built without fused multiply-adds: the same
 * floats, but where C's hypot rounds otherwise than Python's math.hypot (measured: 49
 * of 7200 random cases differ, by 8e-15 at most). The law's constants come packed in a
 * bytes object the controller rebuilds when they change.
 * Frames: NED, body FRD; quaternions (w, x, y, z), body to NED; SI units.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

/* The law's constants, in the order SE3Controller._pack_law packs them (32 doubles). */
typedef struct {
    double mass, g, kx[3], kv[3], ki[3], kr[3], integral_limit, u_min, u_max, tan_tilt,
        rate_max[3], linear, ff_accel, ff_full, integrate, l1[3], l2[3], rate_lead;
} law;

static inline double
lo(double x, double bound)  /* Python's max(x, bound): x unless bound > x (NaN stays) */
{
    return bound > x ? bound : x;
}

static inline double
hi(double x, double bound)  /* Python's min(x, bound) */
{
    return bound < x ? bound : x;
}

PyDoc_STRVAR(control_doc,
"control(law, rates_form, P, V, q, Pr, Vr, A, J, S, yaw, drift, wb, wa, rq, hover, dt,\n"
"        drag, external, integral, f_prev)\n"
"-> (q_d, rates, u, thrust_n, saturated, F0, F1, F2, |F|, integral, f_prev)\n\n"
"One tick of the law (companion.flight.control.SE3Controller._control): the estimate's\n"
"position, velocity and attitude; the reference's position, velocity, acceleration,\n"
"jerk, snap, yaw, drift (None or three 3-tuples), body rates, body acceleration and\n"
"attitude; the hover thrust, dt (s), rotor drag (1/s), the external acceleration and\n"
"its rate (x, y, dx/dt, dy/dt); the position integral and last thrust (N) carried.");

static PyObject *
control(PyObject *self, PyObject *args)
{
    const char *packed;
    Py_ssize_t packed_len;
    int rates_form;
    double P[3], V[3], q[4], Pr[3], Vr[3], A[3], J[3], S[3], yaw, wb[3], wa[3], rq[4];
    double hover, dt, drag, ext[4], integral[3], f_prev;
    PyObject *drift_obj;
    if (!PyArg_ParseTuple(args,
                          "y#p(ddd)(ddd)(dddd)(ddd)(ddd)(ddd)(ddd)(ddd)dO(ddd)(ddd)(dddd)ddd"
                          "(dddd)(ddd)d:control",
                          &packed, &packed_len, &rates_form, &P[0], &P[1], &P[2], &V[0], &V[1],
                          &V[2], &q[0], &q[1], &q[2], &q[3], &Pr[0], &Pr[1], &Pr[2], &Vr[0],
                          &Vr[1], &Vr[2], &A[0], &A[1], &A[2], &J[0], &J[1], &J[2], &S[0],
                          &S[1], &S[2], &yaw, &drift_obj, &wb[0], &wb[1], &wb[2], &wa[0],
                          &wa[1], &wa[2], &rq[0], &rq[1], &rq[2], &rq[3], &hover, &dt, &drag,
                          &ext[0], &ext[1], &ext[2], &ext[3], &integral[0], &integral[1],
                          &integral[2], &f_prev))
        return NULL;
    if (packed_len != (Py_ssize_t)sizeof(law)) {
        PyErr_SetString(PyExc_ValueError, "law: 32 packed doubles");
        return NULL;
    }
    law L;
    memcpy(&L, packed, sizeof L);
    double dp[3] = {0, 0, 0}, dv[3] = {0, 0, 0}, da[3] = {0, 0, 0};
    if (drift_obj != Py_None &&
        !PyArg_ParseTuple(drift_obj, "(ddd)(ddd)(ddd)", &dp[0], &dp[1], &dp[2], &dv[0], &dv[1],
                          &dv[2], &da[0], &da[1], &da[2]))
        return NULL;

    double m = L.mass, g = L.g;
    double weight = m * g;
    /* 1. the commanded acceleration */
    double ex0 = P[0] - Pr[0], ex1 = P[1] - Pr[1], ex2 = P[2] - Pr[2];
    double ev0 = V[0] - Vr[0], ev1 = V[1] - Vr[1], ev2 = V[2] - Vr[2];
    double a0 = -L.kx[0] * ex0 - L.kv[0] * ev0;
    double a1 = -L.kx[1] * ex1 - L.kv[1] * ev1;
    double a2 = -L.kx[2] * ex2 - L.kv[2] * ev2;
    double c = cos(yaw), s = sin(yaw), cy = cos(0.5 * yaw), sy = sin(0.5 * yaw);
    if (L.ff_accel != 0.0) {
        a0 += A[0];
        a1 += A[1];
        a2 += A[2];
    }
    int full = L.ff_full != 0.0;
    double p0 = 0.0, p1 = 0.0, p2 = 0.0, h0 = 0.0, h1 = 0.0, h2 = 0.0;
    if (full) {
        /* the lead for the actuation's response, per axis of the heading frame */
        p0 = L.l1[0], p1 = L.l1[1], p2 = L.l1[2];
        h0 = L.l2[0], h1 = L.l2[1], h2 = L.l2[2];
        double jf = c * J[0] + s * J[1], jl = c * J[1] - s * J[0];
        double sf = c * S[0] + s * S[1], sl = c * S[1] - s * S[0];
        double uf = p0 * jf + h0 * sf, ul = p1 * jl + h1 * sl;
        a0 += c * uf - s * ul;
        a1 += s * uf + c * ul;
        a2 += p2 * J[2] + h2 * S[2];
    }
    /* R = [b1 b2 b3], entries r<row><col> (fields.rotation.quat_to_rows) */
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double xx = qx * qx, yy = qy * qy, zz = qz * qz, xy = qx * qy, xz = qx * qz, yz = qy * qz;
    double wx = qw * qx, wy = qw * qy, wz = qw * qz;
    double r00 = 1 - 2 * (yy + zz), r01 = 2 * (xy - wz), r02 = 2 * (xz + wy);
    double r10 = 2 * (xy + wz), r11 = 1 - 2 * (xx + zz), r12 = 2 * (yz - wx);
    double r20 = 2 * (xz - wy), r21 = 2 * (yz + wx), r22 = 1 - 2 * (xx + yy);
    if (drag > 0.0) {  /* rotor drag at the (led) reference velocity */
        double u0 = Vr[0] + p0 * A[0] + h0 * J[0], u1 = Vr[1] + p0 * A[1] + h0 * J[1],
               u2 = Vr[2] + p0 * A[2] + h0 * J[2];
        double c1 = drag * (r00 * u0 + r10 * u1 + r20 * u2);
        u0 = Vr[0] + p1 * A[0] + h1 * J[0], u1 = Vr[1] + p1 * A[1] + h1 * J[1],
        u2 = Vr[2] + p1 * A[2] + h1 * J[2];
        double c2 = drag * (r01 * u0 + r11 * u1 + r21 * u2);
        a0 += c1 * r00 + c2 * r01;
        a1 += c1 * r10 + c2 * r11;
        a2 += c1 * r20 + c2 * r21;
    }
    {  /* the external force countered, led as the reference is */
        double ef = c * ext[2] + s * ext[3], el = c * ext[3] - s * ext[2];
        ef = p0 * ef;
        el = p1 * el;
        a0 -= ext[0] + c * ef - s * el;
        a1 -= ext[1] + s * ef + c * el;
    }
    if (L.integrate != 0.0) {
        double lim = L.integral_limit;
        const double ex[3] = {ex0, ex1, ex2};
        for (int i = 0; i < 3; i++)
            integral[i] = hi(lo(integral[i] + ex[i] * dt, -1e3), 1e3);
        a0 -= hi(lo(L.ki[0] * integral[0], -lim), lim);
        a1 -= hi(lo(L.ki[1] * integral[1], -lim), lim);
        a2 -= hi(lo(L.ki[2] * integral[2], -lim), lim);
    }
    /* 2. the thrust vector, the vertical clamped first, then tilt and ceiling */
    double F0 = -m * a0, F1 = -m * a1, F2 = m * (g - a2);
    double u_min = L.u_min, u_max = L.u_max;
    int linear = L.linear != 0.0;
    double r = u_max / hover;
    double f_max = weight * (linear ? r : r * r);
    r = u_min / hover;
    double f_min = weight * (linear ? r : r * r);
    double fz = f_min > F2 ? f_min : F2;
    if (f_max < fz)
        fz = f_max;
    double h = hypot(F0, F1);
    double d = pow(f_max, 2.0) - pow(fz, 2.0);
    double h_max = sqrt(0.0 > d ? 0.0 : d);
    d = fz * L.tan_tilt;
    if (!(h_max < d))
        h_max = d;
    int saturated = fz != F2;
    if (h > h_max) {
        double k = h_max / h;
        F0 = F0 * k;
        F1 = F1 * k;
        saturated = 1;
    }
    F2 = fz;
    /* 3. the desired attitude: b3_d along F with the reference yaw, Z-Y-X */
    double w1 = c * F0 + s * F1, w2 = -s * F0 + c * F1;
    double theta = atan2(w1, F2);
    double phi = atan2(-w2, hypot(w1, F2));
    double cr = cos(0.5 * phi), sr = sin(0.5 * phi);
    double cp = cos(0.5 * theta), sp = sin(0.5 * theta);
    double yp = cy * cp, ys = sy * sp, cs = cy * sp, sc = sy * cp;
    double dw = yp * cr + ys * sr, dx = yp * sr - ys * cr, dy = cs * cr + sc * sr,
           dz = sc * cr - cs * sr;
    /* 4. the collective thrust along the current b3, through the thrust model */
    double f = F0 * r02 + F1 * r12 + F2 * r22;
    r = (0.0 > f ? 0.0 : f) / weight;
    double u = hover * (linear ? r : sqrt(r));
    double u_sat = u_min > u ? u_min : u;
    if (u_max < u_sat)
        u_sat = u_max;
    saturated |= u_sat != u;
    double n_F = sqrt(F0 * F0 + F1 * F1 + F2 * F2);
    /* 5. the body rates at which the commanded attitude turns */
    double d00 = 0, d01 = 0, d10 = 0, d11 = 0, d20 = 0, d21 = 0;
    double dxx = dx * dx, dyy = dy * dy, dzz = dz * dz, dxy = dx * dy, dxz = dx * dz,
           dyz = dy * dz, dwx = dw * dx, dwy = dw * dy, dwz = dw * dz;
    if (full || rates_form) {
        d00 = 1.0 - 2.0 * (dyy + dzz), d01 = 2.0 * (dxy - dwz);
        d10 = 2.0 * (dxy + dwz), d11 = 1.0 - 2.0 * (dxx + dzz);
        d20 = 2.0 * (dxz - dwy), d21 = 2.0 * (dyz + dwx);
    }
    double wd0, wd1, wd2;
    if (!full || n_F < 1e-6) {
        wd0 = wd1 = wd2 = 0.0;
    } else {
        /* dF/dt = -m j_c with the commanded jerk (Lee et al. 2010), the tilt rate of
         * n = F/|F| and the reference's yaw rate about it */
        double lead = L.rate_lead;
        double j0 = J[0] + lead * S[0] - ext[2], j1 = J[1] + lead * S[1] - ext[3],
               j2 = J[2] + lead * S[2];
        if (drag > 0.0) {
            double c1 = drag * (r00 * A[0] + r10 * A[1] + r20 * A[2]);
            double c2 = drag * (r01 * A[0] + r11 * A[1] + r21 * A[2]);
            j0 += c1 * r00 + c2 * r01;
            j1 += c1 * r10 + c2 * r11;
            j2 += c1 * r20 + c2 * r21;
        }
        if (!saturated) {  /* a clamped command does not move with its inputs */
            double c1 = drag * (r00 * V[0] + r10 * V[1] + r20 * V[2]);
            double c2 = drag * (r01 * V[0] + r11 * V[1] + r21 * V[2]);
            double k = f_prev / m;
            double an0 = ext[0] - k * r02 - c1 * r00 - c2 * r01;
            double an1 = ext[1] - k * r12 - c1 * r10 - c2 * r11;
            double an2 = g - k * r22 - c1 * r20 - c2 * r21;
            j0 += (da[0] - L.kx[0] * (ev0 - dp[0]) - L.kv[0] * (an0 - A[0] - dv[0]));
            j1 += (da[1] - L.kx[1] * (ev1 - dp[1]) - L.kv[1] * (an1 - A[1] - dv[1]));
            j2 += (da[2] - L.kx[2] * (ev2 - dp[2]) - L.kv[2] * (an2 - A[2] - dv[2]));
        }
        double wr0 = wb[0] + lead * wa[0], wr1 = wb[1] + lead * wa[1], wr2 = wb[2] + lead * wa[2];
        double rw = rq[0], rx = rq[1], ry = rq[2], rz = rq[3];
        double t0 = 2.0 * (ry * wr2 - rz * wr1), t1 = 2.0 * (rz * wr0 - rx * wr2),
               t2 = 2.0 * (rx * wr1 - ry * wr0);
        double k = m / n_F;
        wd0 = k * (j0 * d01 + j1 * d11 + j2 * d21);
        wd1 = -k * (j0 * d00 + j1 * d10 + j2 * d20);
        wd2 = (F0 * (wr0 + rw * t0 + ry * t2 - rz * t1) + F1 * (wr1 + rw * t1 + rz * t0 - rx * t2)
               + F2 * (wr2 + rw * t2 + rx * t1 - ry * t0)) / n_F;
    }
    f_prev = f;
    double c0, c1, c2;
    if (rates_form) {
        /* w = R^T R_d w_d - k_R e_R, e_R = vee(R_d^T R - R^T R_d) / 2, M = R^T R_d */
        double d02 = 2.0 * (dxz + dwy), d12 = 2.0 * (dyz - dwx), d22 = 1.0 - 2.0 * (dxx + dyy);
        double m00 = 0.0 + r00 * d00 + r10 * d10 + r20 * d20;
        double m01 = 0.0 + r00 * d01 + r10 * d11 + r20 * d21;
        double m02 = 0.0 + r00 * d02 + r10 * d12 + r20 * d22;
        double m10 = 0.0 + r01 * d00 + r11 * d10 + r21 * d20;
        double m11 = 0.0 + r01 * d01 + r11 * d11 + r21 * d21;
        double m12 = 0.0 + r01 * d02 + r11 * d12 + r21 * d22;
        double m20 = 0.0 + r02 * d00 + r12 * d10 + r22 * d20;
        double m21 = 0.0 + r02 * d01 + r12 * d11 + r22 * d21;
        double m22 = 0.0 + r02 * d02 + r12 * d12 + r22 * d22;
        c0 = m00 * wd0 + m01 * wd1 + m02 * wd2 - L.kr[0] * (0.5 * (m12 - m21));
        c1 = m10 * wd0 + m11 * wd1 + m12 * wd2 - L.kr[1] * (0.5 * (m20 - m02));
        c2 = m20 * wd0 + m21 * wd1 + m22 * wd2 - L.kr[2] * (0.5 * (m01 - m10));
    } else {
        c0 = wd0, c1 = wd1, c2 = wd2;
    }
    /* each rate clamped to +/- its limit; a NaN passes through, unflagged */
    double cmd[3] = {c0, c1, c2}, rate[3];
    for (int i = 0; i < 3; i++) {
        double l = L.rate_max[i], v = cmd[i];
        int clamped = -l > v;
        v = clamped ? -l : v;
        if (l < v) {
            v = l;
            clamped = 1;
        }
        saturated |= clamped;
        rate[i] = v;
    }
    r = u_sat / hover;
    double thrust_n = weight * (linear ? r : r * r);
    return Py_BuildValue("((dddd)(ddd)ddNdddd(ddd)d)", dw, dx, dy, dz, rate[0], rate[1], rate[2],
                         u_sat, thrust_n, PyBool_FromLong(saturated), F0, F1, F2, n_F,
                         integral[0], integral[1], integral[2], f_prev);
}

static PyMethodDef methods[] = {
    {"control", control, METH_VARARGS, control_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_se3", "The SE(3) controller's per-tick law, compiled.", -1,
    methods,
};

PyMODINIT_FUNC
PyInit__se3(void)
{
    return PyModule_Create(&module);
}
