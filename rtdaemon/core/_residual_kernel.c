/* The residual pipeline's per-cycle arithmetic in one call: rtdaemon.core._residual_kernel.
 *
 * ResidualKernel is built once from the pipeline's own objects (rtdaemon/core/pipeline.py,
 * ResidualPipeline._build_kernel): it holds buffer views of their preallocated numpy arrays
 * (Pinocchio's data.M, data.C, data.g; the model's p, tau_p; the friction torque; each
 * observer's transition matrix, stacked state and output; the thresholds' and the detector's
 * arrays), so a step reads and writes exactly the memory the Python reference reads and
 * writes, and the two paths can be mixed cycle by cycle. step(q, qd, tau, started, alpha,
 * inv_dt), after the three Pinocchio calls, does what the reference does after them:
 *
 *   p = M qd;  tau_p = (tau + C^T qd) - g;  tau_p -= tau_f(qd)  (friction, when enabled);
 *   each observer (GM or MESO, already started): y = p, u = tau_p, out = G s, x = x_next;
 *   the thresholds' update; the detector's |r|, over, over_contact and level (returned).
 *
 * The elementwise steps are the reference's operations on the same operands in the same
 * order: with -ffp-contract=off (setup.py) each result is rounded as numpy rounds it. The
 * matrix-vector products are plain sums in index order; numpy's go through BLAS (another
 * order, fused multiply-adds), and exp/tanh are libm's, not numpy's own SIMD loops: those
 * results can differ in the last bits (tests/rtdaemon/test_residual_kernel.py bounds them).
 *
 * Nothing is allocated per step: the only object made is the returned int (a small cached
 * one). The input arrays q, qd, tau (float64, any stride) are held by identity: the same
 * arrays each cycle (the estimator's and collector's) cost a pointer comparison, another
 * array a fresh buffer view.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define MAX_BUFFERS 48
#define MAX_OBSERVERS 2

/* a float64 matrix: data and element strides */
typedef struct {
    double *d;
    Py_ssize_t rows, cols, rs, cs;
} Mat;

typedef struct {
    const double *g; /* the transition matrix, (m+1) n x (m+2) n */
    double *s;       /* [x (m n); y (n); u (n)] */
    double *out;     /* [f_hat (n); x_next (m n)] */
    int m;
    Py_ssize_t rows;
    /* G's nonzeros, row by row in column order: G[nz_row_start[i] .. nz_row_start[i+1]) */
    Py_ssize_t *nz_start;
    Py_ssize_t *nz_col; /* column of each nonzero */
    Py_ssize_t *nz_off; /* element offset of each nonzero in g */
} Obs;

typedef struct {
    PyObject_HEAD Py_ssize_t n;
    Py_buffer bufs[MAX_BUFFERS];
    int nbufs;
    PyObject *keep;
    /* rigid-body terms */
    Mat M, C;
    const double *g;
    double *p, *tau_p, *ctq;
    /* friction */
    int friction;
    Mat scales; /* rows: 1/vs, -1/vs, 1/eps, Fv */
    const double *coulomb, *stribeck;
    double *tau_f;
    /* observers */
    int nobs;
    Obs obs[MAX_OBSERVERS];
    /* thresholds */
    int fixed;
    double frac;
    double *qdd, *qd_prev, *dyn, *collision, *contact;
    const double *stat, *kv, *ka, *cap;
    /* detector */
    const double *det_thr, *det_contact;
    double *abs_;
    unsigned char *over, *over_contact;
    /* the pipeline's last measured state */
    double *q_last, *qd_last;
    /* the step's inputs, held by identity */
    PyObject *in_obj[3];
    Py_buffer in_buf[3];
    const double *in[3];
    Py_ssize_t in_stride[3]; /* in elements: a row or a column of a recorded run is fine */
} KernelObject;

/* A buffer of obj: float64 (or bool) of the given shape; ndim 1 with shape0 n, or ndim 2. */
static int take(KernelObject *k, PyObject *obj, int writable, int ndim, Py_ssize_t s0,
                Py_ssize_t s1, char fmt, const char *what, Py_buffer **out) {
    if (k->nbufs >= MAX_BUFFERS) {
        PyErr_SetString(PyExc_RuntimeError, "ResidualKernel: too many buffers");
        return -1;
    }
    Py_buffer *b = &k->bufs[k->nbufs];
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, b, flags) < 0) {
        PyErr_Format(PyExc_TypeError, "ResidualKernel: %s: not a%s buffer", what,
                     writable ? " writable" : "");
        return -1;
    }
    k->nbufs++;
    const char *f = b->format ? b->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') f++;
    size_t item = fmt == 'd' ? sizeof(double) : 1;
    if (f[0] != fmt || f[1] != '\0' || (size_t)b->itemsize != item) {
        PyErr_Format(PyExc_TypeError, "ResidualKernel: %s: want format '%c', got '%s'", what,
                     fmt, b->format ? b->format : "B");
        return -1;
    }
    if (b->ndim != ndim || b->shape[0] != s0 || (ndim == 2 && b->shape[1] != s1)) {
        PyErr_Format(PyExc_ValueError, "ResidualKernel: %s: wrong shape", what);
        return -1;
    }
    if (ndim == 1 && b->strides[0] != (Py_ssize_t)item) {
        PyErr_Format(PyExc_ValueError, "ResidualKernel: %s: not contiguous", what);
        return -1;
    }
    if (ndim == 2 && (b->strides[0] % (Py_ssize_t)item || b->strides[1] % (Py_ssize_t)item)) {
        PyErr_Format(PyExc_ValueError, "ResidualKernel: %s: unaligned strides", what);
        return -1;
    }
    *out = b;
    return 0;
}

static int vec(KernelObject *k, PyObject *obj, int writable, Py_ssize_t n, const char *what,
               double **out) {
    Py_buffer *b;
    if (take(k, obj, writable, 1, n, 0, 'd', what, &b) < 0) return -1;
    *out = (double *)b->buf;
    return 0;
}

static int cvec(KernelObject *k, PyObject *obj, Py_ssize_t n, const char *what,
                const double **out) {
    double *p;
    if (vec(k, obj, 0, n, what, &p) < 0) return -1;
    *out = p;
    return 0;
}

static int bvec(KernelObject *k, PyObject *obj, Py_ssize_t n, const char *what,
                unsigned char **out) {
    Py_buffer *b;
    if (take(k, obj, 1, 1, n, 0, '?', what, &b) < 0) return -1;
    *out = (unsigned char *)b->buf;
    return 0;
}

static int mat(KernelObject *k, PyObject *obj, Py_ssize_t rows, Py_ssize_t cols,
               const char *what, Mat *out) {
    Py_buffer *b;
    if (take(k, obj, 0, 2, rows, cols, 'd', what, &b) < 0) return -1;
    out->d = (double *)b->buf;
    out->rows = rows;
    out->cols = cols;
    out->rs = b->strides[0] / (Py_ssize_t)sizeof(double);
    out->cs = b->strides[1] / (Py_ssize_t)sizeof(double);
    return 0;
}

static PyObject *item(PyObject *seq, Py_ssize_t i, Py_ssize_t size, const char *what) {
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) != size) {
        PyErr_Format(PyExc_TypeError, "ResidualKernel: %s: want a tuple of %zd", what, size);
        return NULL;
    }
    return PyTuple_GET_ITEM(seq, i);
}

static void kernel_dealloc(KernelObject *k) {
    for (int i = 0; i < k->nobs; i++) {
        PyMem_Free(k->obs[i].nz_start);
        PyMem_Free(k->obs[i].nz_col);
        PyMem_Free(k->obs[i].nz_off);
    }
    for (int i = 0; i < k->nbufs; i++) PyBuffer_Release(&k->bufs[i]);
    for (int i = 0; i < 3; i++) {
        if (k->in_obj[i]) {
            PyBuffer_Release(&k->in_buf[i]);
            Py_DECREF(k->in_obj[i]);
        }
    }
    Py_XDECREF(k->keep);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

/* observers: a tuple of (G, s, out, order) */
static int take_observer(KernelObject *k, PyObject *spec, Obs *o) {
    PyObject *g_obj, *s_obj, *out_obj;
    int m;
    if (!PyArg_ParseTuple(spec, "OOOi;observer: (G, s, out, order)", &g_obj, &s_obj, &out_obj,
                          &m))
        return -1;
    Py_ssize_t n = k->n;
    if (m < 1 || m > 3) {
        PyErr_SetString(PyExc_ValueError, "ResidualKernel: observer order must be 1..3");
        return -1;
    }
    Mat g;
    double *s, *out;
    Py_ssize_t rows = (m + 1) * n, cols = (m + 2) * n;
    if (mat(k, g_obj, rows, cols, "observer G", &g) < 0 ||
        vec(k, s_obj, 1, cols, "observer s", &s) < 0 ||
        vec(k, out_obj, 1, rows, "observer out", &out) < 0)
        return -1;
    o->g = g.d;
    o->s = s;
    o->out = out;
    o->m = m;
    o->rows = rows;
    /* the structure of G is fixed at the observer's construction: its nonzeros, once */
    Py_ssize_t nnz = 0;
    for (Py_ssize_t i = 0; i < rows; i++)
        for (Py_ssize_t j = 0; j < cols; j++) nnz += g.d[i * g.rs + j * g.cs] != 0.0;
    o->nz_start = PyMem_Calloc((size_t)rows + 1, sizeof(Py_ssize_t));
    o->nz_col = PyMem_Calloc((size_t)nnz + 1, sizeof(Py_ssize_t));
    o->nz_off = PyMem_Calloc((size_t)nnz + 1, sizeof(Py_ssize_t));
    if (!o->nz_start || !o->nz_col || !o->nz_off) {
        PyErr_NoMemory();
        return -1;
    }
    Py_ssize_t z = 0;
    for (Py_ssize_t i = 0; i < rows; i++) {
        o->nz_start[i] = z;
        for (Py_ssize_t j = 0; j < cols; j++) {
            Py_ssize_t off = i * g.rs + j * g.cs;
            if (g.d[off] != 0.0) {
                o->nz_col[z] = j;
                o->nz_off[z] = off;
                z++;
            }
        }
    }
    o->nz_start[rows] = z;
    return 0;
}

static PyObject *kernel_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Py_ssize_t n;
    PyObject *keep, *dyn, *fric, *obs, *th, *det, *last;
    if (!PyArg_ParseTuple(args,
                          "nOOOOOOO;ResidualKernel(n, keep, dynamics, friction, observers, "
                          "thresholds, detector, last)",
                          &n, &keep, &dyn, &fric, &obs, &th, &det, &last))
        return NULL;
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "ResidualKernel: n must be >= 1");
        return NULL;
    }
    KernelObject *k = (KernelObject *)type->tp_alloc(type, 0);
    if (!k) return NULL;
    k->n = n;
    Py_INCREF(keep);
    k->keep = keep;
    PyObject *o;
#define ITEM(seq, i, size, what)                                                              \
    if (!(o = item(seq, i, size, what))) goto fail;
    /* dynamics: (M, C, g, p, tau_p, ctq) */
    ITEM(dyn, 0, 6, "dynamics");
    if (mat(k, o, n, n, "M", &k->M) < 0) goto fail;
    ITEM(dyn, 1, 6, "dynamics");
    if (mat(k, o, n, n, "C", &k->C) < 0) goto fail;
    ITEM(dyn, 2, 6, "dynamics");
    if (cvec(k, o, n, "g", &k->g) < 0) goto fail;
    ITEM(dyn, 3, 6, "dynamics");
    if (vec(k, o, 1, n, "p", &k->p) < 0) goto fail;
    ITEM(dyn, 4, 6, "dynamics");
    if (vec(k, o, 1, n, "tau_p", &k->tau_p) < 0) goto fail;
    ITEM(dyn, 5, 6, "dynamics");
    if (vec(k, o, 1, n, "ctq", &k->ctq) < 0) goto fail;
    /* friction: None or (scales (4 x n), coulomb, stribeck, torque_nm) */
    k->friction = fric != Py_None;
    if (k->friction) {
        ITEM(fric, 0, 4, "friction");
        if (mat(k, o, 4, n, "friction scales", &k->scales) < 0) goto fail;
        ITEM(fric, 1, 4, "friction");
        if (cvec(k, o, n, "coulomb", &k->coulomb) < 0) goto fail;
        ITEM(fric, 2, 4, "friction");
        if (cvec(k, o, n, "stribeck", &k->stribeck) < 0) goto fail;
        ITEM(fric, 3, 4, "friction");
        if (vec(k, o, 1, n, "friction torque", &k->tau_f) < 0) goto fail;
    }
    /* observers: (primary, [shadow]) */
    if (!PyTuple_Check(obs) || PyTuple_GET_SIZE(obs) < 1 ||
        PyTuple_GET_SIZE(obs) > MAX_OBSERVERS) {
        PyErr_SetString(PyExc_TypeError, "ResidualKernel: observers: a tuple of 1 or 2");
        goto fail;
    }
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(obs); i++) {
        k->nobs = (int)i + 1; /* counted before taking, so dealloc frees what was taken */
        if (take_observer(k, PyTuple_GET_ITEM(obs, i), &k->obs[i]) < 0) goto fail;
    }
    /* thresholds: (fixed, contact_fraction, qdd, qd_prev, dyn, collision, contact, static,
       kv, ka, cap) */
    ITEM(th, 0, 11, "thresholds");
    k->fixed = PyObject_IsTrue(o);
    if (k->fixed < 0) goto fail;
    ITEM(th, 1, 11, "thresholds");
    k->frac = PyFloat_AsDouble(o);
    if (k->frac == -1.0 && PyErr_Occurred()) goto fail;
    {
        double **w[] = {&k->qdd, &k->qd_prev, &k->dyn, &k->collision, &k->contact};
        const char *wn[] = {"qdd", "qd_prev", "dyn", "collision", "contact"};
        for (int i = 0; i < 5; i++) {
            ITEM(th, 2 + i, 11, "thresholds");
            if (vec(k, o, 1, n, wn[i], w[i]) < 0) goto fail;
        }
        const double **r[] = {&k->stat, &k->kv, &k->ka, &k->cap};
        const char *rn[] = {"static", "kv", "ka", "cap"};
        for (int i = 0; i < 4; i++) {
            ITEM(th, 7 + i, 11, "thresholds");
            if (cvec(k, o, n, rn[i], r[i]) < 0) goto fail;
        }
    }
    /* detector: (thresholds, contact, abs, over, over_contact) */
    ITEM(det, 0, 5, "detector");
    if (cvec(k, o, n, "detector thresholds", &k->det_thr) < 0) goto fail;
    ITEM(det, 1, 5, "detector");
    if (cvec(k, o, n, "detector contact", &k->det_contact) < 0) goto fail;
    ITEM(det, 2, 5, "detector");
    if (vec(k, o, 1, n, "detector abs", &k->abs_) < 0) goto fail;
    ITEM(det, 3, 5, "detector");
    if (bvec(k, o, n, "detector over", &k->over) < 0) goto fail;
    ITEM(det, 4, 5, "detector");
    if (bvec(k, o, n, "detector over_contact", &k->over_contact) < 0) goto fail;
    /* last: (q_last, qd_last) */
    ITEM(last, 0, 2, "last");
    if (vec(k, o, 1, n, "q_last", &k->q_last) < 0) goto fail;
    ITEM(last, 1, 2, "last");
    if (vec(k, o, 1, n, "qd_last", &k->qd_last) < 0) goto fail;
#undef ITEM
    return (PyObject *)k;
fail:
    Py_DECREF(k);
    return NULL;
}

/* the step's input i: the held buffer when obj is the array held, else a new view */
static int input(KernelObject *k, int i, PyObject *obj) {
    if (obj == k->in_obj[i]) return 0;
    Py_buffer b;
    if (PyObject_GetBuffer(obj, &b, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return -1;
    const char *f = b.format ? b.format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') f++;
    if (f[0] != 'd' || f[1] || b.ndim != 1 || b.shape[0] != k->n ||
        b.strides[0] % (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&b);
        PyErr_Format(PyExc_ValueError,
                     "ResidualKernel.step: q, qd and tau must be float64 arrays of %zd", k->n);
        return -1;
    }
    if (k->in_obj[i]) {
        PyBuffer_Release(&k->in_buf[i]);
        Py_DECREF(k->in_obj[i]);
    }
    Py_INCREF(obj);
    k->in_obj[i] = obj;
    k->in_buf[i] = b;
    k->in[i] = (const double *)b.buf;
    k->in_stride[i] = b.strides[0] / (Py_ssize_t)sizeof(double);
    return 0;
}

static PyObject *kernel_step(KernelObject *k, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError,
                        "ResidualKernel.step(q, qd, tau, started, alpha, inv_dt)");
        return NULL;
    }
    for (int i = 0; i < 3; i++)
        if (input(k, i, args[i]) < 0) return NULL;
    int started = PyObject_IsTrue(args[3]);
    if (started < 0) return NULL;
    double alpha = PyFloat_AsDouble(args[4]);
    if (alpha == -1.0 && PyErr_Occurred()) return NULL;
    double inv_dt = PyFloat_AsDouble(args[5]);
    if (inv_dt == -1.0 && PyErr_Occurred()) return NULL;

    const Py_ssize_t n = k->n;
    const double *q = k->in[0], *qd_in = k->in[1], *tau = k->in[2];
    const Py_ssize_t q_s = k->in_stride[0], qd_s = k->in_stride[1], tau_s = k->in_stride[2];
    double *p = k->p, *tau_p = k->tau_p, *ctq = k->ctq;
    const Mat M = k->M, C = k->C;
    /* the pipeline's last measured state, written first: qd_last is then this cycle's qd,
       contiguous, for everything below */
    for (Py_ssize_t j = 0; j < n; j++) {
        k->q_last[j] = q[j * q_s];
        k->qd_last[j] = qd_in[j * qd_s];
    }
    const double *qd = k->qd_last;

    /* p = M qd; ctq = C^T qd; tau_p = (tau + ctq) - g */
    for (Py_ssize_t i = 0; i < n; i++) {
        double sp = 0.0, sc = 0.0;
        for (Py_ssize_t j = 0; j < n; j++) {
            sp += M.d[i * M.rs + j * M.cs] * qd[j];
            sc += C.d[j * C.rs + i * C.cs] * qd[j];
        }
        p[i] = sp;
        ctq[i] = sc;
    }
    for (Py_ssize_t i = 0; i < n; i++) tau_p[i] = (tau[i * tau_s] + ctq[i]) - k->g[i];

    /* friction: (Fc + Fs exp((qd/vs) (qd (-1/vs)))) tanh(qd/eps) + qd Fv, as FrictionModel
       .torque orders it */
    if (k->friction) {
        const Mat S = k->scales;
        for (Py_ssize_t j = 0; j < n; j++) {
            double v = qd[j];
            double a = v * S.d[j * S.cs];
            double b = v * S.d[S.rs + j * S.cs];
            double e = v * S.d[2 * S.rs + j * S.cs];
            double visc = v * S.d[3 * S.rs + j * S.cs];
            a = a * b;
            a = exp(a);
            a = a * k->stribeck[j];
            a = a + k->coulomb[j];
            double t = (a * tanh(e)) + visc;
            k->tau_f[j] = t;
            tau_p[j] = tau_p[j] - t;
        }
    }

    /* observers: y = p, u = tau_p; out = G s; x = x_next */
    for (int i = 0; i < k->nobs; i++) {
        Obs *o = &k->obs[i];
        Py_ssize_t mn = (Py_ssize_t)o->m * n;
        double *s = o->s, *out = o->out;
        memcpy(s + mn, p, (size_t)n * sizeof(double));
        memcpy(s + mn + n, tau_p, (size_t)n * sizeof(double));
        for (Py_ssize_t r = 0; r < o->rows; r++) {
            double acc = 0.0;
            for (Py_ssize_t z = o->nz_start[r]; z < o->nz_start[r + 1]; z++)
                acc += o->g[o->nz_off[z]] * s[o->nz_col[z]];
            out[r] = acc;
        }
        memcpy(s, out + n, (size_t)mn * sizeof(double));
    }
    const double *res = k->obs[0].out; /* the primary's residual: its estimate, a view */

    /* thresholds: StateThresholds.update */
    double *qdd = k->qdd, *prev = k->qd_prev;
    if (started) {
        for (Py_ssize_t j = 0; j < n; j++) {
            double e = qdd[j];
            qdd[j] = e + ((qd[j] - prev[j]) * inv_dt - e) * alpha;
        }
    }
    memcpy(prev, qd, (size_t)n * sizeof(double));
    if (!k->fixed) {
        for (Py_ssize_t j = 0; j < n; j++) {
            double t = fabs(qdd[j]) * k->ka[j];
            double c = k->cap[j];
            if (!(t <= c || t != t)) t = c; /* np.minimum: NaN if either is NaN */
            double nw = t + fabs(qd[j]) * k->kv[j];
            if (fabs(res[j]) > k->contact[j]) { /* the guard */
                double d = k->dyn[j];
                if (!(nw <= d || nw != nw)) nw = d;
            }
            k->dyn[j] = nw;
            double level = k->stat[j] + nw;
            k->collision[j] = level;
            k->contact[j] = level * k->frac;
        }
    }

    /* detector: |r| against the levels in force */
    int any_over = 0, any_contact = 0;
    for (Py_ssize_t j = 0; j < n; j++) {
        double a = fabs(res[j]);
        k->abs_[j] = a;
        unsigned char ov = a > k->det_thr[j], oc = a > k->det_contact[j];
        k->over[j] = ov;
        k->over_contact[j] = oc;
        any_over |= ov;
        any_contact |= oc;
    }
    return PyLong_FromLong(any_over ? 2 : (any_contact ? 1 : 0));
}

static PyMethodDef kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))kernel_step, METH_FASTCALL,
     "step(q, qd, tau, started, alpha, inv_dt) -> level: one measured cycle after the "
     "Pinocchio calls (see the module's docstring)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "rtdaemon.core._residual_kernel.ResidualKernel",
    .tp_basicsize = sizeof(KernelObject),
    .tp_dealloc = (destructor)kernel_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "ResidualKernel(n, keep, dynamics, friction, observers, thresholds, detector, "
              "last): the pipeline's arithmetic over its own arrays; built by "
              "rtdaemon.core.pipeline.ResidualPipeline.",
    .tp_methods = kernel_methods,
    .tp_new = kernel_new,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_residual_kernel",
    .m_doc = "The residual pipeline's per-cycle arithmetic in one C call (ResidualKernel).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__residual_kernel(void) {
    if (PyType_Ready(&KernelType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "ResidualKernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
