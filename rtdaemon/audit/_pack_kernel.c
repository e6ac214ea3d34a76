/* The audit's per-cycle packing in one call each: a batch of CAN frames into the shared frame
 * ring, and the trace's staging row from the loop's scalars and arrays.
 *
 * The Python reference of each is beside its user (rtdaemon/audit/shmring.py FrameRing.append,
 * rtdaemon/audit/rowpack.py RowPacker's reference path); tests/audit/test_pack_kernel.py
 * holds the bytes both write equal. Nothing here allocates per call: the buffers are held
 * from construction (Py_buffer views of memory that is never replaced), the messages' fields
 * are read with interned attribute names.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

/* ------------------------------------------------------------------ little-endian stores */

static void put_u8(char *p, uint64_t v) { p[0] = (char)(v & 0xFF); }
static void put_u16(char *p, uint64_t v) {
    p[0] = (char)(v & 0xFF);
    p[1] = (char)((v >> 8) & 0xFF);
}
static void put_u32(char *p, uint64_t v) {
    for (int i = 0; i < 4; i++) p[i] = (char)((v >> (8 * i)) & 0xFF);
}
static void put_f64(char *p, double v) {
    uint64_t u;
    memcpy(&u, &v, 8);
    for (int i = 0; i < 8; i++) p[i] = (char)((u >> (8 * i)) & 0xFF);
}
static void put_f32(char *p, double v) {
    float f = (float)v; /* round to nearest, as numpy's float64 -> float32 cast */
    uint32_t u;
    memcpy(&u, &f, 4);
    for (int i = 0; i < 4; i++) p[i] = (char)((u >> (8 * i)) & 0xFF);
}

/* ------------------------------------------------------------------ FramePacker */

static PyObject *s_timestamp, *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame,
    *s_is_error_frame, *s_is_fd, *s_bitrate_switch, *s_error_state_indicator, *s_is_rx, *s_dlc,
    *s_channel, *s_data;

typedef struct {
    PyObject_HEAD
    Py_buffer ring;     /* the frame ring's records (writable) */
    Py_ssize_t capacity; /* records */
    Py_ssize_t itemsize;
    Py_ssize_t width;   /* data bytes of a record */
    PyObject *channels; /* dict: msg.channel -> channel code (the ring's cache) */
    uint8_t flag[7];    /* EXTENDED, REMOTE, ERROR, FD, BRS, ESI, RX */
    uint64_t check_mask;
} FramePacker;

static void FramePacker_dealloc(FramePacker *self) {
    if (self->ring.obj) PyBuffer_Release(&self->ring);
    Py_XDECREF(self->channels);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int FramePacker_init(FramePacker *self, PyObject *args, PyObject *kw) {
    PyObject *ring, *channels, *flags;
    Py_ssize_t capacity, itemsize, width;
    unsigned long long check_mask;
    if (!PyArg_ParseTuple(args, "OnnnO!OK", &ring, &capacity, &itemsize, &width, &PyDict_Type,
                          &channels, &flags, &check_mask))
        return -1;
    if (PyObject_GetBuffer(ring, &self->ring, PyBUF_WRITABLE | PyBUF_SIMPLE) < 0) return -1;
    if (capacity <= 0 || itemsize < 15 + width || self->ring.len < capacity * itemsize) {
        PyErr_SetString(PyExc_ValueError, "frame ring: buffer smaller than capacity x itemsize");
        return -1;
    }
    PyObject *seq = PySequence_Fast(flags, "flags: a sequence of 7 ints");
    if (!seq) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 7) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "flags: 7 values");
        return -1;
    }
    for (int i = 0; i < 7; i++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, i));
        if (v < 0 || v > 255) {
            Py_DECREF(seq);
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "flags: bytes");
            return -1;
        }
        self->flag[i] = (uint8_t)v;
    }
    Py_DECREF(seq);
    self->capacity = capacity;
    self->itemsize = itemsize;
    self->width = width;
    Py_INCREF(channels);
    self->channels = channels;
    self->check_mask = (uint64_t)check_mask;
    return 0;
}

/* truth of msg.<name>: -1 on error */
static int truth(PyObject *msg, PyObject *name) {
    PyObject *v = PyObject_GetAttr(msg, name);
    if (!v) return -1;
    int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    return t;
}

/* Pack one message into record n; 1 done, 0 its channel is not cached (nothing written), -1
 * error. */
static int pack_one(FramePacker *self, PyObject *msg, uint64_t n) {
    PyObject *ch = PyObject_GetAttr(msg, s_channel);
    if (!ch) return -1;
    PyObject *code_obj = PyDict_GetItemWithError(self->channels, ch); /* borrowed */
    Py_DECREF(ch);
    if (!code_obj) return PyErr_Occurred() ? -1 : 0;
    long code = PyLong_AsLong(code_obj);
    if (code < 0 || code > 255) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "channel code out of range");
        return -1;
    }
    PyObject *const names[7] = {s_is_extended_id, s_is_remote_frame,       s_is_error_frame,
                                s_is_fd,          s_bitrate_switch,        s_error_state_indicator,
                                s_is_rx};
    unsigned flags = 0;
    for (int i = 0; i < 7; i++) {
        int t = truth(msg, names[i]);
        if (t < 0) return -1;
        if (t) flags |= self->flag[i];
    }
    PyObject *ts = PyObject_GetAttr(msg, s_timestamp);
    if (!ts) return -1;
    double t = PyFloat_AsDouble(ts);
    Py_DECREF(ts);
    if (t == -1.0 && PyErr_Occurred()) return -1;
    PyObject *id = PyObject_GetAttr(msg, s_arbitration_id);
    if (!id) return -1;
    unsigned long long ident = PyLong_AsUnsignedLongLong(id);
    Py_DECREF(id);
    if (PyErr_Occurred()) return -1;
    if (ident > 0xFFFFFFFFULL) {
        PyErr_SetString(PyExc_OverflowError, "arbitration_id does not fit 32 bits");
        return -1;
    }
    PyObject *dlc_obj = PyObject_GetAttr(msg, s_dlc);
    if (!dlc_obj) return -1;
    long dlc = PyLong_AsLong(dlc_obj);
    Py_DECREF(dlc_obj);
    if (dlc == -1 && PyErr_Occurred()) return -1;
    if (dlc < 0) {
        PyErr_SetString(PyExc_OverflowError, "dlc is negative");
        return -1;
    }
    PyObject *data = PyObject_GetAttr(msg, s_data);
    if (!data) return -1;
    Py_buffer view;
    if (PyObject_GetBuffer(data, &view, PyBUF_SIMPLE) < 0) {
        Py_DECREF(data);
        return -1;
    }
    char *rec = (char *)self->ring.buf + (Py_ssize_t)(n % (uint64_t)self->capacity) * self->itemsize;
    put_f64(rec, t);
    put_u32(rec + 8, ident);
    put_u8(rec + 12, flags);
    put_u8(rec + 13, dlc < 255 ? (uint64_t)dlc : 255);
    put_u8(rec + 14, (uint64_t)code);
    Py_ssize_t k = view.len < self->width ? view.len : self->width;
    memcpy(rec + 15, view.buf, (size_t)k);
    memset(rec + 15 + k, 0, (size_t)(self->width - k)); /* struct's "s": NUL-padded */
    PyBuffer_Release(&view);
    Py_DECREF(data);
    return 1;
}

/* pack(msgs, start, n) -> packed: msgs[start:] as records n, n+1, ... until the end, a
 * message whose channel is not cached (the caller packs it and goes on), or the next record
 * number on the writer-progress check (n & check_mask == 0, not for the first record). */
static PyObject *FramePacker_pack(FramePacker *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3 || !PyList_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "pack(msgs: list, start: int, n: int)");
        return NULL;
    }
    PyObject *msgs = args[0];
    Py_ssize_t start = PyLong_AsSsize_t(args[1]);
    if (start == -1 && PyErr_Occurred()) return NULL;
    unsigned long long n0 = PyLong_AsUnsignedLongLong(args[2]);
    if (PyErr_Occurred()) return NULL;
    uint64_t n = (uint64_t)n0;
    Py_ssize_t packed = 0;
    for (Py_ssize_t i = start; i < PyList_GET_SIZE(msgs); i++) {
        if (packed && !(n & self->check_mask)) break;
        int r = pack_one(self, PyList_GET_ITEM(msgs, i), n);
        if (r < 0) return NULL;
        if (r == 0) break;
        n++;
        packed++;
    }
    return PyLong_FromSsize_t(packed);
}

/* pack_one(msg, n) -> 1 packed as record n, 0 its channel is not cached (nothing written). */
static PyObject *FramePacker_pack_one(FramePacker *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "pack_one(msg, n: int)");
        return NULL;
    }
    unsigned long long n = PyLong_AsUnsignedLongLong(args[1]);
    if (PyErr_Occurred()) return NULL;
    int r = pack_one(self, args[0], (uint64_t)n);
    if (r < 0) return NULL;
    return PyBool_FromLong(r);
}

static PyMethodDef FramePacker_methods[] = {
    {"pack", (PyCFunction)(void (*)(void))FramePacker_pack, METH_FASTCALL,
     "pack(msgs, start, n) -> records packed (see the C source)"},
    {"pack_one", (PyCFunction)(void (*)(void))FramePacker_pack_one, METH_FASTCALL,
     "pack_one(msg, n) -> True packed, False its channel has no code yet"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FramePackerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "rtdaemon.audit._pack_kernel.FramePacker",
    .tp_basicsize = sizeof(FramePacker),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FramePacker_init,
    .tp_dealloc = (destructor)FramePacker_dealloc,
    .tp_methods = FramePacker_methods,
    .tp_doc = "FramePacker(ring, capacity, itemsize, width, channels, flags, check_mask)",
};

/* ------------------------------------------------------------------ RowPacker */

enum { K_U8 = 1, K_U16 = 2, K_U32 = 3, K_F32 = 4, K_F64 = 5 };

typedef struct {
    Py_ssize_t offset;
    int kind;
} Scalar;

typedef struct {
    Py_ssize_t offset;
    int kind;          /* K_F32 or K_F64 */
    Py_ssize_t count;  /* elements */
    Py_buffer source;  /* float64 array */
} Array;

typedef struct {
    PyObject_HEAD
    Py_buffer stage;    /* the staging row (writable) */
    Py_buffer template; /* its defaults */
    Scalar *scalars;
    Py_ssize_t n_scalars;
    Array *arrays;
    Py_ssize_t n_arrays;
} RowPacker;

static void RowPacker_dealloc(RowPacker *self) {
    if (self->stage.obj) PyBuffer_Release(&self->stage);
    if (self->template.obj) PyBuffer_Release(&self->template);
    for (Py_ssize_t i = 0; i < self->n_arrays; i++)
        if (self->arrays[i].source.obj) PyBuffer_Release(&self->arrays[i].source);
    PyMem_Free(self->scalars);
    PyMem_Free(self->arrays);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static Py_ssize_t kind_size(int kind) {
    switch (kind) {
    case K_U8: return 1;
    case K_U16: return 2;
    case K_U32: case K_F32: return 4;
    case K_F64: return 8;
    default: return -1;
    }
}

/* RowPacker(stage, template, scalars=[(offset, kind)], arrays=[(offset, kind, count, src)]) */
static int RowPacker_init(RowPacker *self, PyObject *args, PyObject *kw) {
    PyObject *stage, *template, *scalars, *arrays;
    if (!PyArg_ParseTuple(args, "OOO!O!", &stage, &template, &PyList_Type, &scalars,
                          &PyList_Type, &arrays))
        return -1;
    if (PyObject_GetBuffer(stage, &self->stage, PyBUF_WRITABLE | PyBUF_SIMPLE) < 0) return -1;
    if (PyObject_GetBuffer(template, &self->template, PyBUF_SIMPLE) < 0) return -1;
    if (self->template.len != self->stage.len) {
        PyErr_SetString(PyExc_ValueError, "template and staging row differ in size");
        return -1;
    }
    Py_ssize_t ns = PyList_GET_SIZE(scalars), na = PyList_GET_SIZE(arrays);
    self->scalars = PyMem_Calloc((size_t)(ns ? ns : 1), sizeof(Scalar));
    self->arrays = PyMem_Calloc((size_t)(na ? na : 1), sizeof(Array));
    if (!self->scalars || !self->arrays) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < ns; i++) {
        Scalar *s = &self->scalars[i];
        if (!PyArg_ParseTuple(PyList_GET_ITEM(scalars, i), "ni", &s->offset, &s->kind)) return -1;
        Py_ssize_t size = kind_size(s->kind);
        if (size < 0 || s->offset < 0 || s->offset + size > self->stage.len) {
            PyErr_SetString(PyExc_ValueError, "a scalar field outside the row, or of no kind");
            return -1;
        }
        self->n_scalars = i + 1;
    }
    for (Py_ssize_t i = 0; i < na; i++) {
        Array *a = &self->arrays[i];
        PyObject *src;
        if (!PyArg_ParseTuple(PyList_GET_ITEM(arrays, i), "ninO", &a->offset, &a->kind,
                              &a->count, &src))
            return -1;
        if (PyObject_GetBuffer(src, &a->source, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
        self->n_arrays = i + 1;
        Py_ssize_t size = kind_size(a->kind);
        if ((a->kind != K_F32 && a->kind != K_F64) || a->offset < 0 ||
            a->offset + size * a->count > self->stage.len) {
            PyErr_SetString(PyExc_ValueError, "an array field outside the row, or not float");
            return -1;
        }
        if (a->source.itemsize != 8 || !a->source.format || strcmp(a->source.format, "d") != 0 ||
            a->source.len != 8 * a->count) {
            PyErr_SetString(PyExc_ValueError, "an array field's source is not float64 of its size");
            return -1;
        }
    }
    return 0;
}

static int put_scalar(char *p, int kind, PyObject *v) {
    if (kind == K_F32 || kind == K_F64) {
        double d = PyFloat_AsDouble(v);
        if (d == -1.0 && PyErr_Occurred()) return -1;
        if (kind == K_F32)
            put_f32(p, d);
        else
            put_f64(p, d);
        return 0;
    }
    unsigned long long u = PyLong_AsUnsignedLongLong(v);
    if (PyErr_Occurred()) return -1;
    unsigned long long max = kind == K_U8 ? 0xFFULL : kind == K_U16 ? 0xFFFFULL : 0xFFFFFFFFULL;
    if (u > max) {
        /* numpy refuses a Python int out of the field's range the same way */
        PyErr_Format(PyExc_OverflowError, "%llu out of bounds for a %d-byte field", u,
                     (int)kind_size(kind));
        return -1;
    }
    if (kind == K_U8)
        put_u8(p, u);
    else if (kind == K_U16)
        put_u16(p, u);
    else
        put_u32(p, u);
    return 0;
}

/* pack(*scalars): the template, the scalars in order, the arrays from their sources. */
static PyObject *RowPacker_pack(RowPacker *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != self->n_scalars) {
        PyErr_Format(PyExc_TypeError, "pack takes %zd values, got %zd", self->n_scalars, nargs);
        return NULL;
    }
    char *row = (char *)self->stage.buf;
    memcpy(row, self->template.buf, (size_t)self->stage.len);
    for (Py_ssize_t i = 0; i < nargs; i++)
        if (put_scalar(row + self->scalars[i].offset, self->scalars[i].kind, args[i]) < 0)
            return NULL;
    for (Py_ssize_t i = 0; i < self->n_arrays; i++) {
        const Array *a = &self->arrays[i];
        const double *src = (const double *)a->source.buf;
        char *p = row + a->offset;
        if (a->kind == K_F32)
            for (Py_ssize_t j = 0; j < a->count; j++) put_f32(p + 4 * j, src[j]);
        else
            for (Py_ssize_t j = 0; j < a->count; j++) put_f64(p + 8 * j, src[j]);
    }
    Py_RETURN_NONE;
}

static PyMethodDef RowPacker_methods[] = {
    {"pack", (PyCFunction)(void (*)(void))RowPacker_pack, METH_FASTCALL,
     "pack(*scalars): fill the staging row (see the C source)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject RowPackerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "rtdaemon.audit._pack_kernel.RowPacker",
    .tp_basicsize = sizeof(RowPacker),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)RowPacker_init,
    .tp_dealloc = (destructor)RowPacker_dealloc,
    .tp_methods = RowPacker_methods,
    .tp_doc = "RowPacker(stage, template, scalars, arrays)",
};

/* ------------------------------------------------------------------ module */

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_pack_kernel",
    "The audit's per-cycle packing (frames into the frame ring, the trace's staging row).", -1,
    NULL, NULL, NULL, NULL, NULL,
};

#define INTERN(var, text) \
    if (!(var = PyUnicode_InternFromString(text))) return NULL

PyMODINIT_FUNC PyInit__pack_kernel(void) {
    INTERN(s_timestamp, "timestamp");
    INTERN(s_arbitration_id, "arbitration_id");
    INTERN(s_is_extended_id, "is_extended_id");
    INTERN(s_is_remote_frame, "is_remote_frame");
    INTERN(s_is_error_frame, "is_error_frame");
    INTERN(s_is_fd, "is_fd");
    INTERN(s_bitrate_switch, "bitrate_switch");
    INTERN(s_error_state_indicator, "error_state_indicator");
    INTERN(s_is_rx, "is_rx");
    INTERN(s_dlc, "dlc");
    INTERN(s_channel, "channel");
    INTERN(s_data, "data");
    if (PyType_Ready(&FramePackerType) < 0 || PyType_Ready(&RowPackerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (!m) return NULL;
    Py_INCREF(&FramePackerType);
    Py_INCREF(&RowPackerType);
    if (PyModule_AddObject(m, "FramePacker", (PyObject *)&FramePackerType) < 0 ||
        PyModule_AddObject(m, "RowPacker", (PyObject *)&RowPackerType) < 0)
        return NULL;
    PyModule_AddIntConstant(m, "U8", K_U8);
    PyModule_AddIntConstant(m, "U16", K_U16);
    PyModule_AddIntConstant(m, "U32", K_U32);
    PyModule_AddIntConstant(m, "F32", K_F32);
    PyModule_AddIntConstant(m, "F64", K_F64);
    return m;
}
