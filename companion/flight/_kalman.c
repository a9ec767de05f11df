/* The estimator's arithmetic (companion.flight.estimator), compiled: the covariance
 * prediction and update, and the nominal state's motion model.
 *
 * A pose's fusion is a 12x12 covariance prediction and a 6-D update; with numpy each
 * small product, take and LAPACK call costs its per-call overhead (measured after 4 ms
 * asleep, as between ticks: 109 of a pose's 285 us in these steps; the pose 88 us with
 * them here, the nominal's motion model in Python still). The same arithmetic
 * here is plain loops over arrays the caller owns (C-ordered float64, read through the
 * buffer protocol, so this module needs no numpy headers). Names as in filterpy: P the
 * covariance (12x12), F, Q the transition and process noise, a measurement of the
 * states idx (H = I[idx], m of them) with noise R (m x m), innovation z, S = H P H^T + R,
 * K the gain (12 x m).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define N 12
#define MMAX 12

static int
get(PyObject *obj, Py_buffer *view, Py_ssize_t doubles, int writable, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_FORMAT | (writable ? PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS
                                                               : PyBUF_C_CONTIGUOUS)) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    if (strcmp(f, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s: float64 values, not format '%s'", what, view->format);
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len != doubles * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, not %zd doubles", what, view->len,
                     doubles);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Selected state indexes: a bytes object of m values below N. */
static int
indexes(PyObject *obj, int *idx)
{
    if (!PyBytes_Check(obj)) {
        PyErr_SetString(PyExc_TypeError, "idx: bytes of state indexes");
        return -1;
    }
    Py_ssize_t m = PyBytes_GET_SIZE(obj);
    const unsigned char *s = (const unsigned char *)PyBytes_AS_STRING(obj);
    if (m < 1 || m > MMAX) {
        PyErr_SetString(PyExc_ValueError, "idx: 1 to 12 states");
        return -1;
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        if (s[k] >= N) {
            PyErr_SetString(PyExc_ValueError, "idx: a state index is beyond 11");
            return -1;
        }
        idx[k] = s[k];
    }
    return (int)m;
}

/* out = F P F^T + Q. */
static void
predict(const double *P, const double *F, const double *Q, double *out)
{
    double FP[N * N];
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            double s = 0.0;
            for (int k = 0; k < N; k++)
                s += F[i * N + k] * P[k * N + j];
            FP[i * N + j] = s;
        }
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            double s = Q[i * N + j];
            for (int k = 0; k < N; k++)
                s += FP[i * N + k] * F[j * N + k];
            out[i * N + j] = s;
        }
}

/* out = (I - K H) P (I - K H)^T + K R K^T, for any gain K: T = P - K (H P), then
 * T (I - K H)^T = T - (T H^T) K^T. */
static void
joseph(const double *P, const int *idx, int m, const double *R, const double *K, double *out)
{
    double T[N * N], KR[N * MMAX];
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            double s = P[i * N + j];
            for (int k = 0; k < m; k++)
                s -= K[i * m + k] * P[idx[k] * N + j];
            T[i * N + j] = s;
        }
    for (int i = 0; i < N; i++)
        for (int a = 0; a < m; a++) {
            double s = 0.0;
            for (int b = 0; b < m; b++)
                s += K[i * m + b] * R[b * m + a];
            KR[i * m + a] = s;
        }
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            double s = T[i * N + j];
            for (int k = 0; k < m; k++)
                s += KR[i * m + k] * K[j * m + k] - T[i * N + idx[k]] * K[j * m + k];
            out[i * N + j] = s;
        }
}

/* X = S^-1 B for B (m x c, row-major), in place: Cholesky if S is positive definite,
 * else Gaussian elimination with partial pivoting (filterpy's general inverse gives
 * that update). Returns 0, or -1 if S is singular. S is not changed. */
static int
solve(const double *S, int m, double *B, int c)
{
    double L[MMAX * MMAX];
    int pd = 1;
    for (int j = 0; j < m && pd; j++) {
        double d = S[j * m + j];
        for (int k = 0; k < j; k++)
            d -= L[j * m + k] * L[j * m + k];
        if (!(d > 0.0)) {
            pd = 0;
            break;
        }
        L[j * m + j] = sqrt(d);
        for (int i = j + 1; i < m; i++) {
            double s = S[i * m + j];
            for (int k = 0; k < j; k++)
                s -= L[i * m + k] * L[j * m + k];
            L[i * m + j] = s / L[j * m + j];
        }
    }
    if (pd) {
        for (int col = 0; col < c; col++) {
            for (int i = 0; i < m; i++) {  /* L y = b */
                double s = B[i * c + col];
                for (int k = 0; k < i; k++)
                    s -= L[i * m + k] * B[k * c + col];
                B[i * c + col] = s / L[i * m + i];
            }
            for (int i = m - 1; i >= 0; i--) {  /* L^T x = y */
                double s = B[i * c + col];
                for (int k = i + 1; k < m; k++)
                    s -= L[k * m + i] * B[k * c + col];
                B[i * c + col] = s / L[i * m + i];
            }
        }
        return 0;
    }
    double A[MMAX * MMAX];
    memcpy(A, S, sizeof(double) * m * m);
    for (int j = 0; j < m; j++) {
        int p = j;
        for (int i = j + 1; i < m; i++)
            if (fabs(A[i * m + j]) > fabs(A[p * m + j]))
                p = i;
        if (A[p * m + j] == 0.0)
            return -1;
        if (p != j) {
            for (int k = 0; k < m; k++) {
                double t = A[j * m + k]; A[j * m + k] = A[p * m + k]; A[p * m + k] = t;
            }
            for (int k = 0; k < c; k++) {
                double t = B[j * c + k]; B[j * c + k] = B[p * c + k]; B[p * c + k] = t;
            }
        }
        for (int i = j + 1; i < m; i++) {
            double f = A[i * m + j] / A[j * m + j];
            for (int k = j; k < m; k++)
                A[i * m + k] -= f * A[j * m + k];
            for (int k = 0; k < c; k++)
                B[i * c + k] -= f * B[j * c + k];
        }
    }
    for (int i = m - 1; i >= 0; i--)
        for (int k = 0; k < c; k++) {
            double s = B[i * c + k];
            for (int l = i + 1; l < m; l++)
                s -= A[i * m + l] * B[l * c + k];
            B[i * c + k] = s / A[i * m + i];
        }
    return 0;
}

PyDoc_STRVAR(predict_doc,
"predict(P, F, Q, out): out = F P F^T + Q (12x12 float64 arrays; out not P).");

static PyObject *
py_predict(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_buffer b[4];
    static const char *what[4] = {"P", "F", "Q", "out"};
    if (!PyArg_ParseTuple(args, "OOOO:predict", &o[0], &o[1], &o[2], &o[3]))
        return NULL;
    for (int i = 0; i < 4; i++)
        if (get(o[i], &b[i], N * N, i == 3, what[i]) < 0) {
            while (i--)
                PyBuffer_Release(&b[i]);
            return NULL;
        }
    predict(b[0].buf, b[1].buf, b[2].buf, b[3].buf);
    for (int i = 0; i < 4; i++)
        PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(joseph_doc,
"joseph(P, idx, R, K, out): out = (I - K H) P (I - K H)^T + K R K^T with H = I[idx]\n"
"(idx: bytes of m state indexes; R m x m, K 12 x m; out not P).");

static PyObject *
py_joseph(PyObject *self, PyObject *args)
{
    PyObject *P, *idx_obj, *R, *K, *out;
    int idx[MMAX];
    if (!PyArg_ParseTuple(args, "OSOOO:joseph", &P, &idx_obj, &R, &K, &out))
        return NULL;
    int m = indexes(idx_obj, idx);
    if (m < 0)
        return NULL;
    Py_buffer bp, br, bk, bo;
    if (get(P, &bp, N * N, 0, "P") < 0)
        return NULL;
    if (get(R, &br, (Py_ssize_t)m * m, 0, "R") < 0)
        goto fail_p;
    if (get(K, &bk, (Py_ssize_t)N * m, 0, "K") < 0)
        goto fail_r;
    if (get(out, &bo, N * N, 1, "out") < 0)
        goto fail_k;
    joseph(bp.buf, idx, m, br.buf, bk.buf, bo.buf);
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bk);
    PyBuffer_Release(&br);
    PyBuffer_Release(&bp);
    Py_RETURN_NONE;
fail_k:
    PyBuffer_Release(&bk);
fail_r:
    PyBuffer_Release(&br);
fail_p:
    PyBuffer_Release(&bp);
    return NULL;
}

PyDoc_STRVAR(update_doc,
"update(P, idx, R, z, gate, out, S, K) -> (d2, dx)\n\n"
"The Kalman update of the states idx (bytes) measured with noise R by innovation z:\n"
"S = H P H^T + R and K = P H^T S^-1 are written into S (m x m) and K (12 x m), d2 is\n"
"z^T S^-1 z; if d2 > gate, dx is None and out untouched, else dx = K z (a list) and\n"
"out the Joseph-form covariance. Raises ArithmeticError if S is singular.");

static PyObject *
py_update(PyObject *self, PyObject *args)
{
    PyObject *P, *idx_obj, *R, *z, *out, *S, *K;
    double gate;
    int idx[MMAX];
    if (!PyArg_ParseTuple(args, "OSOOdOOO:update", &P, &idx_obj, &R, &z, &gate, &out, &S, &K))
        return NULL;
    int m = indexes(idx_obj, idx);
    if (m < 0)
        return NULL;
    Py_buffer bp, br, bz, bo, bs, bk;
    PyObject *result = NULL;
    if (get(P, &bp, N * N, 0, "P") < 0)
        return NULL;
    if (get(R, &br, (Py_ssize_t)m * m, 0, "R") < 0)
        goto r_p;
    if (get(z, &bz, m, 0, "z") < 0)
        goto r_r;
    if (get(out, &bo, N * N, 1, "out") < 0)
        goto r_z;
    if (get(S, &bs, (Py_ssize_t)m * m, 1, "S") < 0)
        goto r_o;
    if (get(K, &bk, (Py_ssize_t)N * m, 1, "K") < 0)
        goto r_s;
    {
        const double *p = bp.buf, *r = br.buf, *zz = bz.buf;
        double *s = bs.buf, *k = bk.buf;
        /* X = S^-1 [(P H^T)^T | z]: m x 13, K = P H^T S^-1 its first 12 columns, transposed. */
        double X[MMAX * (N + 1)];
        for (int a = 0; a < m; a++) {
            for (int b = 0; b < m; b++)
                s[a * m + b] = p[idx[a] * N + idx[b]] + r[a * m + b];
            for (int j = 0; j < N; j++)
                X[a * (N + 1) + j] = p[j * N + idx[a]];
            X[a * (N + 1) + N] = zz[a];
        }
        if (solve(s, m, X, N + 1) < 0) {
            PyErr_SetString(PyExc_ArithmeticError,
                            "singular innovation covariance: the filter's P is broken");
            goto r_k;
        }
        double d2 = 0.0;
        for (int a = 0; a < m; a++)
            d2 += zz[a] * X[a * (N + 1) + N];
        if (d2 > gate) {
            result = Py_BuildValue("(dO)", d2, Py_None);
            goto r_k;
        }
        PyObject *dx = PyList_New(N);
        if (dx == NULL)
            goto r_k;
        for (int i = 0; i < N; i++) {
            double v = 0.0;
            for (int a = 0; a < m; a++) {
                k[i * m + a] = X[a * (N + 1) + i];
                v += X[a * (N + 1) + i] * zz[a];  /* (K z)_i = sum_a K[i, a] z[a] */
            }
            PyObject *f = PyFloat_FromDouble(v);
            if (f == NULL) {
                Py_DECREF(dx);
                goto r_k;
            }
            PyList_SET_ITEM(dx, i, f);
        }
        joseph(p, idx, m, r, k, bo.buf);
        result = Py_BuildValue("(dN)", d2, dx);
    }
r_k:
    PyBuffer_Release(&bk);
r_s:
    PyBuffer_Release(&bs);
r_o:
    PyBuffer_Release(&bo);
r_z:
    PyBuffer_Release(&bz);
r_r:
    PyBuffer_Release(&br);
r_p:
    PyBuffer_Release(&bp);
    return result;
}

/* The entries of F and Q that change (estimator._predict_covariance): F = I + the
 * transition's dt, thrust and rate terms, R = R(q) of the nominal; Q from white
 * acceleration (qa) and rate change (qw) over dt. F's other entries stay I's, Q's 0. */
static void
model(double *F, double *Q, const double *q, const double *w, double c, double dt,
      double qa, double qw)
{
    double q1 = q[1], q2 = q[2], q3 = q[3], q0 = q[0];
    double c2 = c * 2;
    double xx = q1 * q1, yy = q2 * q2, zz = q3 * q3;
    double xy = q1 * q2, xz = q1 * q3, yz = q2 * q3;
    double wx = q0 * q1, wy = q0 * q2, wz = q0 * q3;
    double d2 = dt * dt / 2, d3 = pow(dt, 3.0) / 3;
    double a3 = qa * d3, a2 = qa * d2, a1 = qa * dt;
    double r3 = qw * d3, r2 = qw * d2, r1 = qw * dt;
#define AT(M, i, j) M[(i) * N + (j)]
    AT(F, 0, 3) = dt; AT(F, 1, 4) = dt; AT(F, 2, 5) = dt;
    AT(F, 3, 6) = c2 * (xy - wz); AT(F, 4, 6) = c * (1 - 2 * (xx + zz));
    AT(F, 5, 6) = c2 * (yz + wx);
    AT(F, 3, 7) = -c * (1 - 2 * (yy + zz)); AT(F, 4, 7) = -c2 * (xy + wz);
    AT(F, 5, 7) = -c2 * (xz - wy);
    AT(F, 6, 7) = w[2] * dt; AT(F, 6, 8) = -w[1] * dt; AT(F, 7, 6) = -w[2] * dt;
    AT(F, 7, 8) = w[0] * dt; AT(F, 8, 6) = w[1] * dt; AT(F, 8, 7) = -w[0] * dt;
    AT(F, 6, 9) = dt; AT(F, 7, 10) = dt; AT(F, 8, 11) = dt;
    for (int i = 0; i < 3; i++) {
        AT(Q, i, i) = a3; AT(Q, i + 3, i + 3) = a1;
        AT(Q, i + 6, i + 6) = r3; AT(Q, i + 9, i + 9) = r1;
        AT(Q, i, i + 3) = a2; AT(Q, i + 3, i) = a2;
        AT(Q, i + 6, i + 9) = r2; AT(Q, i + 9, i + 6) = r2;
    }
#undef AT
}

PyDoc_STRVAR(model_doc,
"model(F, Q, q, w, c, dt, qa, qw): F's and Q's changing entries written for the\n"
"attitude q (w, x, y, z), body rates w (rad/s), c = thrust / mass * dt, dt (s) and the\n"
"noise densities qa (m^2/s^4/Hz) and qw (rad^2/s^4/Hz); the rest of F stays I's, of Q 0\n"
"(estimator.Estimator._predict_covariance).");

static PyObject *
py_model(PyObject *self, PyObject *args)
{
    PyObject *Fo, *Qo;
    Py_buffer bf, bq;
    double q[4], w[3], c, dt, qa, qw;
    if (!PyArg_ParseTuple(args, "OO(dddd)(ddd)dddd:model", &Fo, &Qo, &q[0], &q[1], &q[2],
                          &q[3], &w[0], &w[1], &w[2], &c, &dt, &qa, &qw))
        return NULL;
    if (get(Fo, &bf, N * N, 1, "F") < 0)
        return NULL;
    if (get(Qo, &bq, N * N, 1, "Q") < 0) {
        PyBuffer_Release(&bf);
        return NULL;
    }
    model(bf.buf, bq.buf, q, w, c, dt, qa, qw);
    PyBuffer_Release(&bq);
    PyBuffer_Release(&bf);
    Py_RETURN_NONE;
}

/* The nominal state's motion model (estimator.Estimator._propagate), one constant-thrust
 * step of dt: p, v (NED), q (w, x, y, z, body-to-NED), w (rad/s, FRD) held. */
typedef struct {
    double mass, g, drag, ex, ey;
    int on_ground;
} motion;

static void
step(double *p, double *v, double *q, const double *w, double f, double dt, const motion *mo)
{
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double k = f / mo->mass;
    double k2 = -k * 2;
    /* b3 = R e3 = (2 s0, 2 s1, 1 - 2 s2): the thrust axis in NED. */
    double s0 = qx * qz + qw * qy, s1 = qy * qz - qw * qx, s2 = qx * qx + qy * qy;
    double a0 = k2 * s0, a1 = k2 * s1;
    double a2 = mo->g - k * (1 - 2 * s2);
    double c = mo->drag;
    if (c > 0.0) {  /* - c (v - b3 (b3 . v)): the body x-y part of the velocity */
        double b0 = 2 * s0, b1 = 2 * s1, b2 = 1 - 2 * s2;
        double bv = b0 * v[0] + b1 * v[1] + b2 * v[2];
        a0 -= c * (v[0] - b0 * bv);
        a1 -= c * (v[1] - b1 * bv);
        a2 -= c * (v[2] - b2 * bv);
    }
    a0 += mo->ex;
    a1 += mo->ey;
    if (mo->on_ground) {
        if (a2 >= 0.0) {  /* the ground holds the vehicle: no fall, no slide */
            v[0] = v[1] = v[2] = 0.0;
            a0 = a1 = a2 = 0.0;
        } else {
            a0 = a1 = 0.0;  /* lifting off: vertical only */
        }
    }
    double h = 0.5 * dt * dt;
    p[0] = p[0] + v[0] * dt + a0 * h;
    p[1] = p[1] + v[1] * dt + a1 * h;
    p[2] = p[2] + v[2] * dt + a2 * h;
    v[0] = v[0] + a0 * dt;
    v[1] = v[1] + a1 * dt;
    v[2] = v[2] + a2 * dt;
    /* q (x) exp(w dt / 2), renormalised. */
    double rx = w[0] * dt, ry = w[1] * dt, rz = w[2] * dt;
    double ang = sqrt(rx * rx + ry * ry + rz * rz), cs, sn;
    if (ang > 1e-12) {
        cs = cos(ang / 2);
        sn = sin(ang / 2) / ang;
    } else {
        cs = 1.0;
        sn = 0.5;
    }
    double dx = rx * sn, dy = ry * sn, dz = rz * sn;
    double nw = qw * cs - qx * dx - qy * dy - qz * dz;
    double nx = qw * dx + qx * cs + qy * dz - qz * dy;
    double ny = qw * dy - qx * dz + qy * cs + qz * dx;
    double nz = qw * dz + qx * dy - qy * dx + qz * cs;
    double n = sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
    q[0] = nw / n;
    q[1] = nx / n;
    q[2] = ny / n;
    q[3] = nz / n;
}

PyDoc_STRVAR(propagate_doc,
"propagate(p, v, q, w, segments, mass, g, drag, ex, ey, on_ground) -> (p, v, q)\n\n"
"The nominal state stepped through segments, a sequence of (dt, thrust) pieces of\n"
"constant thrust (N), those of dt <= 0 skipped: the motion model of\n"
"estimator.Estimator (thrust along body z, rotor drag, the external horizontal\n"
"acceleration ex, ey, the ground's contact), the body rates w held.");

static PyObject *
py_propagate(PyObject *self, PyObject *args)
{
    double p[3], v[3], q[4], w[3];
    PyObject *segments;
    motion mo;
    if (!PyArg_ParseTuple(args, "(ddd)(ddd)(dddd)(ddd)Odddddp:propagate", &p[0], &p[1], &p[2],
                          &v[0], &v[1], &v[2], &q[0], &q[1], &q[2], &q[3], &w[0], &w[1],
                          &w[2], &segments, &mo.mass, &mo.g, &mo.drag, &mo.ex, &mo.ey,
                          &mo.on_ground))
        return NULL;
    PyObject *seq = PySequence_Fast(segments, "segments: a sequence of (dt, thrust)");
    if (seq == NULL)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    for (Py_ssize_t i = 0; i < n; i++) {
        double dt, f;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "dd", &dt, &f)) {
            Py_DECREF(seq);
            return NULL;
        }
        if (dt > 0)
            step(p, v, q, w, f, dt, &mo);
    }
    Py_DECREF(seq);
    return Py_BuildValue("((ddd)(ddd)(dddd))", p[0], p[1], p[2], v[0], v[1], v[2], q[0], q[1],
                         q[2], q[3]);
}

static PyMethodDef methods[] = {
    {"predict", py_predict, METH_VARARGS, predict_doc},
    {"joseph", py_joseph, METH_VARARGS, joseph_doc},
    {"update", py_update, METH_VARARGS, update_doc},
    {"model", py_model, METH_VARARGS, model_doc},
    {"propagate", py_propagate, METH_VARARGS, propagate_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kalman",
    "The estimator's covariance prediction and update, compiled.", -1, methods,
};

PyMODINIT_FUNC
PyInit__kalman(void)
{
    return PyModule_Create(&module);
}
