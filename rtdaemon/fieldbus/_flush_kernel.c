/* The batch collector's clean cycle in one call: rtdaemon.fieldbus._flush_kernel.
 *
 * A FlushKernel is built once by rtdaemon.fieldbus.batch.BatchCollector from the collector's own
 * preallocated objects: the batch buffer, the CRC table, the E2E state array and transition
 * tables, the value and booking arrays (buffer protocol views, held for the kernel's life), the
 * collector's per-source lists (pending, receive times, freshness) and a plan of plain numbers
 * (rows, value fields, squared bounds) copied into memory allocated once.
 *
 * flush(): every pending row checked (CRC, alive counter, E2E transition), decoded and
 * plausibility-checked; when all of them pass, booked exactly as the numpy path books them (the
 * pending flags cleared, the order list emptied), and the result is 2 * rows booked + (a status
 * nibble was not OK). When any row does not pass, the
 * kernel has changed nothing and returns -1: the collector's numpy path then runs as before, so
 * every rare case (a rejection and its reason, a duplicate) keeps one implementation.
 *
 * gather(can_id, data, t_rx_s): the common frame (a source's, bytes or bytearray of its length,
 * its row neither pending nor delivered this cycle) copied into its row; anything else goes to
 * the collector's Python gather, whose result is returned.
 *
 * gather_many(msgs, start, t_rx_s): gather() for msgs[start:] (a drain batch: python-can
 * messages), reading each one's id and data here, until the end or the first error frame or
 * frame of this host (is_rx false), which the drain hands to the profile's accept; returns
 * 2 * the index it stopped at + (a gather brought fresh values).
 *
 * Nothing is allocated per call: the rows' ints are the interpreter's cached small ints (and a
 * tuple of them made at construction), the list items written are existing objects.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

/* E2E result code of a step whose values are used (drivers.e2e_batch.CODE_FRESH) */
#define CODE_FRESH 0
/* alive counter 15: the codec's BAD_COUNTER */
#define ALIVE_BAD 15

typedef struct {
    Py_ssize_t row;     /* source row */
    Py_ssize_t at;      /* byte offset of the raw integer in the batch buffer */
    int size;           /* bytes: 1, 2, 4, 8 */
    int is_signed;
    double scale;
    double offset;
    int add_offset;     /* the group has offsets: x * scale + offset (else no add: -0.0 stays) */
    Py_ssize_t dest;    /* index in the value vector (positions, velocities, torques) */
    Py_ssize_t book;    /* torques: index in torque_nm; encoders: -1 */
} Field;

typedef struct {
    PyObject_HEAD
    Py_ssize_t n;       /* encoder rows 0..n-1 */
    Py_ssize_t s;       /* sources (rows) */
    Py_ssize_t n_fields;
    Py_ssize_t n_vals;  /* 2 n + torques */
    /* views held for the kernel's life */
    Py_buffer buf, table, state, next, code;
    Py_buffer pos, vel, prev, torque, drive, daq;
    int have_views;
    /* the plan */
    Py_ssize_t *start, *length;
    uint8_t *seed;
    Field *fields;
    double *bound_sq;
    double inv_period;
    /* scratch, allocated once */
    double *vals;
    Py_ssize_t *new_state;
    /* the collector's per-source lists and its fallback gather */
    PyObject *pending, *t_pending, *t_rx, *got, *order, *row_of_id, *rows, *slow_gather;
} FlushKernel;

/* ------------------------------------------------------------------ helpers */

static uint8_t crc_register(const uint8_t *table, uint8_t reg, const uint8_t *p, Py_ssize_t len)
{
    for (Py_ssize_t i = 0; i < len; i++)
        reg = table[reg ^ p[i]];
    return reg;
}

static double read_raw(const uint8_t *p, int size, int is_signed)
{
    uint64_t v = 0;
    for (int k = 0; k < size; k++)
        v |= (uint64_t)p[k] << (8 * k);
    if (is_signed) {
        if (size < 8 && (v >> (8 * size - 1)) & 1u)
            v |= ~(uint64_t)0 << (8 * size);
        return (double)(int64_t)v;
    }
    return (double)v;
}

#define AT(view, type, i) (*(type *)((char *)(view).buf + (i) * (view).strides[0]))

static int get_view(PyObject *obj, Py_buffer *view, const char *name, int writable,
                    Py_ssize_t itemsize, const char *kinds, Py_ssize_t min_len)
{
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    const char *fmt = view->format ? view->format : "B";
    if (*fmt == '<' || *fmt == '=' || *fmt == '@')
        fmt++;
    if (view->ndim != 1 || view->itemsize != itemsize || strchr(kinds, *fmt) == NULL ||
        fmt[1] != '\0' || view->len / itemsize < min_len) {
        PyErr_Format(PyExc_TypeError,
                     "%s: a 1-D array of %zd-byte items (%s) with %zd or more, not format %s ndim %d",
                     name, itemsize, kinds, min_len, view->format ? view->format : "B", view->ndim);
        PyBuffer_Release(view);
        view->obj = NULL;
        return -1;
    }
    return 0;
}

static int list_of(PyObject *obj, Py_ssize_t len, const char *name)
{
    if (!PyList_CheckExact(obj) || (len >= 0 && PyList_GET_SIZE(obj) != len)) {
        PyErr_Format(PyExc_TypeError, "%s: a list of %zd", name, len);
        return -1;
    }
    return 0;
}

static void list_set(PyObject *list, Py_ssize_t i, PyObject *item)
{
    PyObject *old = PyList_GET_ITEM(list, i);
    Py_INCREF(item);
    PyList_SET_ITEM(list, i, item);
    Py_DECREF(old);
}

/* ------------------------------------------------------------------ the type */

static void release_views(FlushKernel *k)
{
    if (!k->have_views)
        return;
    Py_buffer *views[] = {&k->buf, &k->table, &k->state, &k->next, &k->code, &k->pos,
                          &k->vel, &k->prev, &k->torque, &k->drive, &k->daq};
    for (size_t i = 0; i < sizeof views / sizeof views[0]; i++)
        if (views[i]->obj != NULL)
            PyBuffer_Release(views[i]);
    k->have_views = 0;
}

static int fk_traverse(FlushKernel *k, visitproc visit, void *arg)
{
    Py_VISIT(k->pending);
    Py_VISIT(k->t_pending);
    Py_VISIT(k->t_rx);
    Py_VISIT(k->got);
    Py_VISIT(k->order);
    Py_VISIT(k->row_of_id);
    Py_VISIT(k->rows);
    Py_VISIT(k->slow_gather);
    return 0;
}

static int fk_clear(FlushKernel *k)
{
    Py_CLEAR(k->pending);
    Py_CLEAR(k->t_pending);
    Py_CLEAR(k->t_rx);
    Py_CLEAR(k->got);
    Py_CLEAR(k->order);
    Py_CLEAR(k->row_of_id);
    Py_CLEAR(k->rows);
    Py_CLEAR(k->slow_gather);
    return 0;
}

static void fk_dealloc(FlushKernel *k)
{
    PyObject_GC_UnTrack(k);
    fk_clear(k);
    release_views(k);
    PyMem_Free(k->start);
    PyMem_Free(k->length);
    PyMem_Free(k->seed);
    PyMem_Free(k->fields);
    PyMem_Free(k->bound_sq);
    PyMem_Free(k->vals);
    PyMem_Free(k->new_state);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

static int fk_init(FlushKernel *k, PyObject *args, PyObject *kw)
{
    static char *names[] = {"buf", "crc_table", "e2e_state", "e2e_next", "e2e_code",
                            "motor_position_rad", "motor_velocity_rad_s", "previous_position",
                            "torque_nm", "drive_status", "daq_status", "pending", "t_pending",
                            "t_rx", "got", "order", "row_of_id", "rows", "fields", "bound_sq",
                            "inv_period", "n_joints", "slow_gather", NULL};
    PyObject *o[11], *pending, *t_pending, *t_rx, *got, *order, *row_of_id, *rows, *fields,
        *bound_sq, *slow;
    double inv_period;
    Py_ssize_t n;
    if (k->have_views) {
        PyErr_SetString(PyExc_RuntimeError, "FlushKernel is built once");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOOOOOOOOOOOOOOOOdnO", names, &o[0], &o[1],
                                     &o[2], &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &o[9],
                                     &o[10], &pending, &t_pending, &t_rx, &got, &order,
                                     &row_of_id, &rows, &fields, &bound_sq, &inv_period, &n,
                                     &slow))
        return -1;
    if (!PyTuple_CheckExact(rows) || !PyDict_CheckExact(row_of_id) || !PyCallable_Check(slow)) {
        PyErr_SetString(PyExc_TypeError, "rows: a tuple, row_of_id: a dict, slow_gather: callable");
        return -1;
    }
    Py_ssize_t s = PyTuple_GET_SIZE(rows);
    if (n < 1 || n >= s) {
        PyErr_SetString(PyExc_ValueError, "n_joints: 1 or more encoder rows and a torque row");
        return -1;
    }
    k->n = n;
    k->s = s;
    k->inv_period = inv_period;
    k->have_views = 1;
    if (get_view(o[0], &k->buf, "buf", 1, 1, "B", 1) < 0 ||
        get_view(o[1], &k->table, "crc_table", 0, 1, "B", 256) < 0 ||
        get_view(o[2], &k->state, "e2e_state", 1, sizeof(Py_ssize_t), "lqn", s) < 0 ||
        get_view(o[3], &k->next, "e2e_next", 0, sizeof(Py_ssize_t), "lqn", 1) < 0 ||
        get_view(o[4], &k->code, "e2e_code", 0, 1, "b", 1) < 0 ||
        get_view(o[5], &k->pos, "motor_position_rad", 1, 8, "d", n) < 0 ||
        get_view(o[6], &k->vel, "motor_velocity_rad_s", 1, 8, "d", n) < 0 ||
        get_view(o[7], &k->prev, "previous_position", 1, 8, "d", n) < 0 ||
        get_view(o[8], &k->torque, "torque_nm", 1, 8, "d", 1) < 0 ||
        get_view(o[9], &k->drive, "drive_status", 1, 2, "h", n) < 0 ||
        get_view(o[10], &k->daq, "daq_status", 1, 2, "h", s - n) < 0)
        return -1;
    if (k->next.len != k->code.len * (Py_ssize_t)sizeof(Py_ssize_t)) {
        PyErr_SetString(PyExc_ValueError, "e2e_next and e2e_code: one entry each per index");
        return -1;
    }
    if (list_of(pending, s, "pending") < 0 || list_of(t_pending, s, "t_pending") < 0 ||
        list_of(t_rx, s, "t_rx") < 0 || list_of(got, s, "got") < 0 ||
        list_of(order, -1, "order") < 0)
        return -1;
    Py_INCREF(pending);
    k->pending = pending;
    Py_INCREF(t_pending);
    k->t_pending = t_pending;
    Py_INCREF(t_rx);
    k->t_rx = t_rx;
    Py_INCREF(got);
    k->got = got;
    Py_INCREF(order);
    k->order = order;
    Py_INCREF(row_of_id);
    k->row_of_id = row_of_id;
    Py_INCREF(slow);
    k->slow_gather = slow;
    /* rows: (start, length, seed) each; the tuple of row ints is the order list's items */
    k->start = PyMem_Calloc(s, sizeof(Py_ssize_t));
    k->length = PyMem_Calloc(s, sizeof(Py_ssize_t));
    k->seed = PyMem_Calloc(s, 1);
    k->new_state = PyMem_Calloc(s, sizeof(Py_ssize_t));
    k->rows = PyTuple_New(s);
    if (!k->start || !k->length || !k->seed || !k->new_state || !k->rows) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t r = 0; r < s; r++) {
        Py_ssize_t st, len;
        int seed;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(rows, r), "nni", &st, &len, &seed))
            return -1;
        if (st < 0 || len < 2 || st + len > k->buf.len || seed < 0 || seed > 255) {
            PyErr_Format(PyExc_ValueError, "row %zd: outside the buffer", r);
            return -1;
        }
        k->start[r] = st;
        k->length[r] = len;
        k->seed[r] = (uint8_t)seed;
        PyObject *i = PyLong_FromSsize_t(r);
        if (i == NULL)
            return -1;
        PyTuple_SET_ITEM(k->rows, r, i);
    }
    /* fields: (row, at, size, signed, scale, offset, add_offset, dest, book) each */
    PyObject *fseq = PySequence_Fast(fields, "fields: a sequence");
    if (fseq == NULL)
        return -1;
    Py_ssize_t nf = PySequence_Fast_GET_SIZE(fseq);
    k->n_fields = nf;
    k->fields = PyMem_Calloc(nf ? nf : 1, sizeof(Field));
    PyObject *bseq = PySequence_Fast(bound_sq, "bound_sq: a sequence");
    if (k->fields == NULL || bseq == NULL) {
        Py_DECREF(fseq);
        Py_XDECREF(bseq);
        if (!PyErr_Occurred())
            PyErr_NoMemory();
        return -1;
    }
    k->n_vals = PySequence_Fast_GET_SIZE(bseq);
    k->bound_sq = PyMem_Calloc(k->n_vals ? k->n_vals : 1, sizeof(double));
    k->vals = PyMem_Calloc(k->n_vals ? k->n_vals : 1, sizeof(double));
    int ok = k->bound_sq != NULL && k->vals != NULL && k->n_vals >= 2 * n;
    for (Py_ssize_t i = 0; ok && i < k->n_vals; i++) {
        k->bound_sq[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(bseq, i));
        ok = !PyErr_Occurred();
    }
    for (Py_ssize_t i = 0; ok && i < nf; i++) {
        Field *f = &k->fields[i];
        ok = PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fseq, i), "nniiddinn", &f->row, &f->at,
                              &f->size, &f->is_signed, &f->scale, &f->offset, &f->add_offset,
                              &f->dest, &f->book);
        if (ok && (f->row < 0 || f->row >= s || f->at < 0 || f->at + f->size > k->buf.len ||
                   (f->size != 1 && f->size != 2 && f->size != 4 && f->size != 8) ||
                   f->dest < 0 || f->dest >= k->n_vals ||
                   (f->row >= n && (f->book < 0 || f->book >= k->torque.shape[0])))) {
            PyErr_Format(PyExc_ValueError, "field %zd: outside the plan", i);
            ok = 0;
        }
    }
    Py_DECREF(fseq);
    Py_DECREF(bseq);
    if (!ok) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "bound_sq: 2 n_joints + torques floats");
        return -1;
    }
    return 0;
}

/* ------------------------------------------------------------------ the clean flush */

/* the checks of every pending row into the scratch; 1: all pass */
static int check_pending(FlushKernel *k, Py_ssize_t *n_pending, int *alarm)
{
    const uint8_t *buf = (const uint8_t *)k->buf.buf;
    const uint8_t *table = (const uint8_t *)k->table.buf;
    const uint8_t residue = table[0xFF];
    const Py_ssize_t *next = (const Py_ssize_t *)k->next.buf;
    const int8_t *code = (const int8_t *)k->code.buf;
    const Py_ssize_t n_index = k->code.len;
    const Py_ssize_t n = k->n;
    PyObject **pending = ((PyListObject *)k->pending)->ob_item;
    Py_ssize_t count = 0;
    int nibbles = 0;
    for (Py_ssize_t r = 0; r < k->s; r++) {
        if (pending[r] != Py_True)
            continue;
        count++;
        const uint8_t *p = buf + k->start[r];
        Py_ssize_t len = k->length[r];
        if (crc_register(table, k->seed[r], p, len) != residue)
            return 0;
        uint8_t trailer = p[len - 2];
        int alive = trailer & 0x0F;
        if (alive == ALIVE_BAD)
            return 0;
        Py_ssize_t index = AT(k->state, Py_ssize_t, r) + alive;
        if (index < 0 || index >= n_index || code[index] != CODE_FRESH)
            return 0;
        k->new_state[r] = next[index];
        nibbles |= trailer >> 4;
    }
    /* the values: every field of every pending row (as the numpy path: raw * scale + offset) */
    double *vals = k->vals;
    for (Py_ssize_t i = 0; i < k->n_fields; i++) {
        const Field *f = &k->fields[i];
        if (pending[f->row] != Py_True)
            continue;
        double x = read_raw(buf + f->at, f->size, f->is_signed) * f->scale;
        if (f->add_offset)
            x = x + f->offset;
        vals[f->dest] = x;
    }
    /* plausibility: position step and velocity disagreement per encoder, torques; squared */
    const double *bsq = k->bound_sq;
    for (Py_ssize_t j = 0; j < n; j++) {
        if (pending[j] != Py_True)
            continue;
        double step = vals[j] - AT(k->prev, double, j);
        double off = step * k->inv_period;
        off = vals[n + j] - off;
        if (step * step > bsq[j] || off * off > bsq[n + j])
            return 0;
    }
    for (Py_ssize_t i = 0; i < k->n_fields; i++) {
        const Field *f = &k->fields[i];
        if (f->row < n || pending[f->row] != Py_True)
            continue;
        double t = vals[f->dest];
        if (t * t > bsq[f->dest])
            return 0;
    }
    *n_pending = count;
    *alarm = nibbles != 0;
    return 1;
}

static PyObject *fk_flush(FlushKernel *k, PyObject *unused)
{
    Py_ssize_t count = 0;
    int alarm = 0;
    if (!check_pending(k, &count, &alarm))
        return PyLong_FromLong(-1);
    const uint8_t *buf = (const uint8_t *)k->buf.buf;
    const Py_ssize_t n = k->n;
    const double *vals = k->vals;
    PyObject **pending = ((PyListObject *)k->pending)->ob_item;
    PyObject **t_pending = ((PyListObject *)k->t_pending)->ob_item;
    for (Py_ssize_t r = 0; r < k->s; r++) {
        if (pending[r] != Py_True)
            continue;
        AT(k->state, Py_ssize_t, r) = k->new_state[r];
        int16_t nibble = (int16_t)(buf[k->start[r] + k->length[r] - 2] >> 4);
        if (r < n) {
            AT(k->pos, double, r) = vals[r];
            AT(k->vel, double, r) = vals[n + r];
            AT(k->prev, double, r) = vals[r];
            AT(k->drive, int16_t, r) = nibble;
        } else {
            AT(k->daq, int16_t, r - n) = nibble;
        }
        list_set(k->t_rx, r, t_pending[r]);
        list_set(k->got, r, Py_True);
    }
    for (Py_ssize_t i = 0; i < k->n_fields; i++) {
        const Field *f = &k->fields[i];
        if (f->row >= n && pending[f->row] == Py_True)
            AT(k->torque, double, f->book) = vals[f->dest];
    }
    for (Py_ssize_t r = 0; r < k->s; r++)
        if (pending[r] == Py_True)
            list_set(k->pending, r, Py_False);
    /* the batch is done: the order list emptied in place, its capacity kept (list.clear()
     * would free it, and the next cycle's first append allocate it again) */
    PyListObject *order = (PyListObject *)k->order;
    Py_ssize_t n_order = Py_SIZE(order);
    Py_SET_SIZE(order, 0);
    for (Py_ssize_t i = 0; i < n_order; i++) {
        PyObject *item = order->ob_item[i];
        order->ob_item[i] = NULL;
        Py_DECREF(item);
    }
    return PyLong_FromSsize_t(2 * count + alarm);
}

/* ------------------------------------------------------------------ the common frame */

static PyObject *gather_one(FlushKernel *k, PyObject *const *args);

static PyObject *fk_gather(FlushKernel *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "gather(can_id, data, t_rx_s)");
        return NULL;
    }
    return gather_one(k, args);
}

static PyObject *s_is_error_frame, *s_is_rx, *s_arbitration_id, *s_data;

/* truth of msg.<name>, -1 on error */
static int msg_truth(PyObject *msg, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL)
        return -1;
    int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    return t;
}

static PyObject *fk_gather_many(FlushKernel *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3 || !PyList_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "gather_many(msgs: list, start: int, t_rx_s)");
        return NULL;
    }
    PyObject *msgs = args[0];
    Py_ssize_t i = PyLong_AsSsize_t(args[1]);
    if (i == -1 && PyErr_Occurred())
        return NULL;
    int fresh = 0;
    for (; i < PyList_GET_SIZE(msgs); i++) {
        PyObject *msg = PyList_GET_ITEM(msgs, i);
        int err = msg_truth(msg, s_is_error_frame);
        if (err < 0)
            return NULL;
        int rx = err ? 0 : msg_truth(msg, s_is_rx);
        if (rx < 0)
            return NULL;
        if (err || !rx)
            break; /* the profile's accept: error frames, this host's own */
        PyObject *call[3] = {PyObject_GetAttr(msg, s_arbitration_id), NULL, args[2]};
        if (call[0] == NULL)
            return NULL;
        call[1] = PyObject_GetAttr(msg, s_data);
        if (call[1] == NULL) {
            Py_DECREF(call[0]);
            return NULL;
        }
        PyObject *r = gather_one(k, call);
        Py_DECREF(call[0]);
        Py_DECREF(call[1]);
        if (r == NULL)
            return NULL;
        int t = PyObject_IsTrue(r);
        Py_DECREF(r);
        if (t < 0)
            return NULL;
        fresh |= t;
    }
    return PyLong_FromSsize_t(2 * i + fresh);
}

/* gather() of one (can_id, data, t_rx_s) */
static PyObject *gather_one(FlushKernel *k, PyObject *const *args)
{
    PyObject *data = args[1];
    PyObject *row_obj = PyDict_GetItemWithError(k->row_of_id, args[0]);
    if (row_obj != NULL && (PyBytes_CheckExact(data) || PyByteArray_CheckExact(data))) {
        Py_ssize_t r = PyLong_AsSsize_t(row_obj);
        if (r < 0 || r >= k->s) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "row_of_id: a row outside the batch");
            return NULL;
        }
        Py_ssize_t len = PyBytes_CheckExact(data) ? PyBytes_GET_SIZE(data)
                                                  : PyByteArray_GET_SIZE(data);
        if (len == k->length[r] && PyList_GET_ITEM(k->pending, r) != Py_True &&
            PyList_GET_ITEM(k->got, r) != Py_True) {
            const char *src = PyBytes_CheckExact(data) ? PyBytes_AS_STRING(data)
                                                       : PyByteArray_AS_STRING(data);
            memcpy((char *)k->buf.buf + k->start[r], src, (size_t)len);
            list_set(k->pending, r, Py_True);
            list_set(k->t_pending, r, args[2]);
            if (PyList_Append(k->order, PyTuple_GET_ITEM(k->rows, r)) < 0)
                return NULL;
            Py_RETURN_FALSE;
        }
    } else if (PyErr_Occurred()) {
        return NULL;
    }
    return PyObject_Vectorcall(k->slow_gather, args, 3, NULL);
}

/* ------------------------------------------------------------------ for the tests */

static PyObject *fk_crc_ok(FlushKernel *k, PyObject *arg)
{
    Py_ssize_t r = PyLong_AsSsize_t(arg);
    if (r == -1 && PyErr_Occurred())
        return NULL;
    if (r < 0 || r >= k->s) {
        PyErr_SetString(PyExc_IndexError, "row");
        return NULL;
    }
    const uint8_t *table = (const uint8_t *)k->table.buf;
    uint8_t reg = crc_register(table, k->seed[r], (const uint8_t *)k->buf.buf + k->start[r],
                               k->length[r]);
    return PyBool_FromLong(reg == table[0xFF]);
}

static PyObject *fk_values(FlushKernel *k, PyObject *unused)
{
    /* every row's fields decoded (pending or not), as a new list: a test's view of decode */
    PyObject *out = PyList_New(k->n_vals);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < k->n_vals; i++) {
        Py_INCREF(Py_None);
        PyList_SET_ITEM(out, i, Py_None);
    }
    for (Py_ssize_t i = 0; i < k->n_fields; i++) {
        const Field *f = &k->fields[i];
        double x = read_raw((const uint8_t *)k->buf.buf + f->at, f->size, f->is_signed) * f->scale;
        if (f->add_offset)
            x = x + f->offset;
        PyObject *v = PyFloat_FromDouble(x);
        if (v == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        list_set(out, f->dest, v);
        Py_DECREF(v);
    }
    return out;
}

static PyMethodDef fk_methods[] = {
    {"flush", (PyCFunction)fk_flush, METH_NOARGS,
     "flush() -> 2 * rows booked + alarm, or -1: not the clean case, nothing changed"},
    {"gather", (PyCFunction)(void (*)(void))fk_gather, METH_FASTCALL,
     "gather(can_id, data, t_rx_s) -> fresh: the common frame here, the rest by slow_gather"},
    {"gather_many", (PyCFunction)(void (*)(void))fk_gather_many, METH_FASTCALL,
     "gather_many(msgs, start, t_rx_s) -> 2 * stopped at + fresh (see the module comment)"},
    {"crc_ok", (PyCFunction)fk_crc_ok, METH_O, "crc_ok(row) -> the row's E2E CRC holds (tests)"},
    {"values", (PyCFunction)fk_values, METH_NOARGS,
     "values() -> every row's decoded values in value-vector order (tests)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FlushKernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "rtdaemon.fieldbus._flush_kernel.FlushKernel",
    .tp_basicsize = sizeof(FlushKernel),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The batch collector's clean flush and common gather (see the module docstring).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)fk_init,
    .tp_dealloc = (destructor)fk_dealloc,
    .tp_traverse = (traverseproc)fk_traverse,
    .tp_clear = (inquiry)fk_clear,
    .tp_methods = fk_methods,
};

static struct PyModuleDef mod = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_flush_kernel",
    .m_doc = "The batch collector's clean flush in C (rtdaemon.fieldbus.batch; see _flush_kernel.c).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__flush_kernel(void)
{
    if (!(s_is_error_frame = PyUnicode_InternFromString("is_error_frame")) ||
        !(s_is_rx = PyUnicode_InternFromString("is_rx")) ||
        !(s_arbitration_id = PyUnicode_InternFromString("arbitration_id")) ||
        !(s_data = PyUnicode_InternFromString("data")))
        return NULL;
    if (PyType_Ready(&FlushKernelType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&mod);
    if (m == NULL)
        return NULL;
    Py_INCREF(&FlushKernelType);
    if (PyModule_AddObject(m, "FlushKernel", (PyObject *)&FlushKernelType) < 0) {
        Py_DECREF(&FlushKernelType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "NOT_CLEAN", -1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
