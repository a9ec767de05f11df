/* The estimator's covariance arithmetic (companion.flight.estimator), compiled.
 *
 * A pose's fusion is a 12x12 covariance prediction and a 6-D update; with numpy each
 * small product, take and LAPACK call costs its per-call overhead, which was most of
 * the fusion (measured: 85 us a pose, 60 of them in these steps). The same arithmetic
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
    if (PyObject_GetBuffer(obj, view, writable ? PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS
                                               : PyBUF_C_CONTIGUOUS) < 0)
        return -1;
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

static PyMethodDef methods[] = {
    {"predict", py_predict, METH_VARARGS, predict_doc},
    {"joseph", py_joseph, METH_VARARGS, joseph_doc},
    {"update", py_update, METH_VARARGS, update_doc},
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
