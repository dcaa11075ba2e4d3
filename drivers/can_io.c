/* The frame loops of one CAN bus (ServoBus), compiled: python-can's recv and send called
 * frame by frame through the CPython API.
 *
 * A cycle takes ~21 frames on each side of the deadline and sends 18; in Python, the loop
 * around recv and the sorting of one reply cost ~1 us a frame, more than the arithmetic of
 * the whole cycle. On receive only what is common is handled here — a standard data frame
 * of 8 bytes from one of the bus's servos: the answer to this cycle's command, a late
 * answer, or a duplicate — exactly as ServoBus._classify does. Every other frame (the
 * IMU's, a malformed one, an unknown id, an error frame) is handed back to Python, which
 * sorts it as before: the rules for those live in one place. The Python loops are the
 * fallback without a compiler and the reference the tests hold these against.
 *
 * take(state_address, bus, recv, deadline_s, after_deadline) -> None | message | False | 1 | 2
 *   None     recv returned nothing (or raised can.CanError: counted in tx_errors)
 *   message  a frame for Python to sort (it counts it received)
 *   False    the state's frames_left ran out (the backlog is cut: the rest stays queued)
 *   1        the IMU's three frames of a sample are in, decoded into imu_values
 *   2        they are in, their quaternion past unit length (the sample is dropped)
 * The IMU's frames (standard, 8 bytes, its ids) are assembled here as ImuAssembler.feed
 * assembles them (a frame of another counter abandons the pending sample: counted in the
 * bus's _imu.incomplete) and decoded as imu_frame._decode_checked decodes them.
 * recv is called with a timeout of 0, or, while deadline_s is not None and a reply is
 * awaited (bus._waiting_for), of the time left until deadline_s (CLOCK_MONOTONIC: Python's
 * time.monotonic). On the way out the bus's _waiting_for, can_ns (the time inside recv) and
 * counters (received, late, duplicated, tx_errors) are brought up to date.
 *
 * send_all(bus, send, messages, frames) -> None   (ServoBus._send_all)
 *   each message given its 8 bytes of frames (bytes, 8 a message; None: as they are), then
 *   send(message, timeout=0.0); a can.CanError counted in tx_errors (the reply will be
 *   missing), anything else raised on. The bus's can_ns and counters.sent, tx_errors are
 *   brought up to date, also when it raises.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>
#include <time.h>
#include "mh_layout.h"

#define MH_IDS 2048 /* standard (11-bit) identifiers */

typedef struct {
    int64_t n;                        /* the bus's servos */
    const int64_t *index_of_id;       /* [MH_IDS] a reply id's servo, or -1 */
    uint8_t *awaiting, *fresh, *late_taken, *late_pending; /* per servo, as ServoArrays */
    int64_t *late, *duplicated, *unanswered, *alone;       /* per servo */
    uint8_t *raw;                     /* (n, 8) the replies' bytes */
    int64_t frames_left;              /* frames this receive may still take (in, out) */
    /* the IMU's three frames of a sample (imu_frame.ImuAssembler), assembled and decoded */
    int64_t imu_base;                 /* its first id, or -1: no IMU on this bus */
    int64_t imu_sequence;             /* the pending sample's counter, or -1 */
    int64_t imu_pending;              /* which of its frames are in (bits 0, 1, 2) */
    uint8_t imu_frames[24];
    double *imu_values;               /* [10] out: x y z w, rate, acceleration (decode_imu) */
    int64_t imu_out_sequence, imu_out_status; /* out: the decoded sample's */
} mh_receive;

#define MH_RECEIVE_FIELDS(X) \
    X(mh_receive, n) X(mh_receive, index_of_id) X(mh_receive, awaiting) X(mh_receive, fresh) \
    X(mh_receive, late_taken) X(mh_receive, late_pending) X(mh_receive, late) \
    X(mh_receive, duplicated) X(mh_receive, unanswered) X(mh_receive, alone) X(mh_receive, raw) \
    X(mh_receive, frames_left) X(mh_receive, imu_base) X(mh_receive, imu_sequence) \
    X(mh_receive, imu_pending) X(mh_receive, imu_frames) X(mh_receive, imu_values) \
    X(mh_receive, imu_out_sequence) X(mh_receive, imu_out_status)
MH_LAYOUT(mh_receive, MH_RECEIVE_FIELDS)

/* imu_frame.py's scales and tolerance */
#define QUATERNION_LSB (1.0 / 32767.0)
#define ANGULAR_RATE_LSB_RAD_S 1e-3
#define ACCELERATION_LSB_M_S2 5e-3
#define QUATERNION_TOLERANCE 1e-4
/* take's answers besides None, a message and False */
#define IMU_SAMPLE 1     /* a sample decoded into imu_values */
#define IMU_QUATERNION 2 /* a sample whose quaternion is past unit length: dropped */

/* what one take counted, folded into the bus's Python attributes on the way out */
typedef struct {
    int64_t waiting_for, received, late, duplicated, tx_errors, can_ns, imu_incomplete;
} tally;

static PyObject *can_error; /* can.CanError */
static PyObject *s_is_error_frame, *s_is_remote_frame, *s_is_extended_id, *s_arbitration_id;
static PyObject *s_dlc, *s_data, *s_waiting_for, *s_can_ns, *s_counters, *s_received, *s_late;
static PyObject *s_duplicated, *s_tx_errors, *s_sent, *s_timeout_kw, *zero_s, *s_imu, *s_incomplete;

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

/* 1: a true attribute, 0: false, -1: not readable (the frame is Python's to sort) */
static int flag(PyObject *message, PyObject *name) {
    PyObject *value = PyObject_GetAttr(message, name);
    if (value == NULL) {
        PyErr_Clear();
        return -1;
    }
    int truth = PyObject_IsTrue(value);
    Py_DECREF(value);
    if (truth < 0) PyErr_Clear();
    return truth;
}

/* An integer attribute in [0, limit), or -1 (absent, not an int, out of range) */
static long small_int(PyObject *message, PyObject *name, long limit) {
    PyObject *value = PyObject_GetAttr(message, name);
    if (value == NULL) {
        PyErr_Clear();
        return -1;
    }
    long v = PyLong_Check(value) ? PyLong_AsLong(value) : -1;
    Py_DECREF(value);
    if (v == -1 && PyErr_Occurred()) PyErr_Clear();
    return (v >= 0 && v < limit) ? v : -1;
}

/* A standard data frame's id and bytes: 1, or 0 when it is anything else (another kind of
 * frame, an attribute that does not read: Python sorts it) */
static int read_frame(PyObject *message, long *id, long *dlc, uint8_t *data, Py_ssize_t *length) {
    if (flag(message, s_is_error_frame) != 0 || flag(message, s_is_remote_frame) != 0 ||
        flag(message, s_is_extended_id) != 0)
        return 0;
    if ((*id = small_int(message, s_arbitration_id, MH_IDS)) < 0) return 0;
    *dlc = small_int(message, s_dlc, 65);
    PyObject *bytes = PyObject_GetAttr(message, s_data);
    if (bytes == NULL) {
        PyErr_Clear();
        return 0;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(bytes, &view, PyBUF_SIMPLE) != 0) {
        PyErr_Clear();
        Py_DECREF(bytes);
        return 0;
    }
    *length = view.len;
    if (view.len == 8) memcpy(data, view.buf, 8);
    PyBuffer_Release(&view);
    Py_DECREF(bytes);
    return 1;
}

/* A servo reply of 8 bytes, sorted as ServoBus._classify does */
static void sort_reply(const mh_receive *s, tally *t, int64_t i, const uint8_t *data, int after_deadline) {
    uint8_t *row = s->raw + 8 * i;
    if (s->awaiting[i]) { /* the answer to this cycle's command, before or after its deadline */
        memcpy(row, data, 8);
        s->awaiting[i] = 0;
        s->fresh[i] = 1;
        s->late_taken[i] = 0; /* this cycle's answer replaces a late one */
        t->waiting_for -= 1;
    } else if (after_deadline && (!s->fresh[i] || s->late_taken[i])) {
        s->late[i] += 1; /* the answer to a command whose deadline had passed */
        t->late += 1;
        s->unanswered[i] = 0; /* late, but an answer: the servo is not silent */
        s->alone[i] = 0;
        memcpy(row, data, 8); /* its newest state: decoded with the next cycle's */
        s->late_pending[i] = 1;
    } else {
        s->duplicated[i] += 1;
        t->duplicated += 1;
    }
}

static int int16_at(const uint8_t *b) { return (int16_t)(uint16_t)((b[0] << 8) | b[1]); }

/* imu_frame._decode_checked, operation by operation: IMU_SAMPLE, or IMU_QUATERNION */
static int decode_imu(mh_receive *s) {
    const uint8_t *f = s->imu_frames;
    const double x = int16_at(f) * QUATERNION_LSB, y = int16_at(f + 2) * QUATERNION_LSB,
                 z = int16_at(f + 4) * QUATERNION_LSB;
    const double squared = x * x + y * y + z * z;
    if (squared > 1.0 + QUATERNION_TOLERANCE) return IMU_QUATERNION;
    const double rest = 1.0 - squared, w = sqrt(rest > 0.0 ? rest : 0.0);
    const double norm = sqrt(squared + w * w);
    double *v = s->imu_values;
    v[0] = x / norm, v[1] = y / norm, v[2] = z / norm, v[3] = w / norm;
    for (int k = 0; k < 3; ++k) {
        v[4 + k] = int16_at(f + 8 + 2 * k) * ANGULAR_RATE_LSB_RAD_S;
        v[7 + k] = int16_at(f + 16 + 2 * k) * ACCELERATION_LSB_M_S2;
    }
    s->imu_out_sequence = f[6];
    s->imu_out_status = f[7] | f[15] | f[23];
    return IMU_SAMPLE;
}

/* One of the IMU's frames, as ImuAssembler.feed takes it: 0 while its sample is not
 * complete, else decode_imu's answer */
static int take_imu_frame(mh_receive *s, tally *t, long index, const uint8_t *data) {
    if (s->imu_sequence >= 0 && data[6] != s->imu_sequence) { /* a new counter: the last one abandoned */
        t->imu_incomplete += 1;
        s->imu_pending = 0;
    }
    s->imu_sequence = data[6];
    memcpy(s->imu_frames + 8 * index, data, 8);
    s->imu_pending |= (int64_t)1 << index;
    if (s->imu_pending != 7) return 0;
    s->imu_pending = 0;
    s->imu_sequence = -1;
    return decode_imu(s);
}

/* obj.name += delta (nothing when delta is 0); -1 with the error set on failure */
static int add_to(PyObject *obj, PyObject *name, int64_t delta) {
    if (delta == 0) return 0;
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL) return -1;
    PyObject *step = PyLong_FromLongLong(delta);
    PyObject *sum = step == NULL ? NULL : PyNumber_Add(value, step);
    Py_DECREF(value);
    Py_XDECREF(step);
    if (sum == NULL) return -1;
    int status = PyObject_SetAttr(obj, name, sum);
    Py_DECREF(sum);
    return status;
}

/* the tally into the bus: _waiting_for set, can_ns and counters added to */
static int fold(PyObject *bus, const tally *t, int64_t waiting_before) {
    if (t->waiting_for != waiting_before) {
        PyObject *waiting = PyLong_FromLongLong(t->waiting_for);
        if (waiting == NULL) return -1;
        int status = PyObject_SetAttr(bus, s_waiting_for, waiting);
        Py_DECREF(waiting);
        if (status < 0) return -1;
    }
    if (add_to(bus, s_can_ns, t->can_ns) < 0) return -1;
    if (t->imu_incomplete) {
        PyObject *imu = PyObject_GetAttr(bus, s_imu);
        if (imu == NULL) return -1;
        int status = add_to(imu, s_incomplete, t->imu_incomplete);
        Py_DECREF(imu);
        if (status < 0) return -1;
    }
    if (!(t->received || t->late || t->duplicated || t->tx_errors)) return 0;
    PyObject *counters = PyObject_GetAttr(bus, s_counters);
    if (counters == NULL) return -1;
    int status = add_to(counters, s_received, t->received);
    if (status == 0) status = add_to(counters, s_late, t->late);
    if (status == 0) status = add_to(counters, s_duplicated, t->duplicated);
    if (status == 0) status = add_to(counters, s_tx_errors, t->tx_errors);
    Py_DECREF(counters);
    return status;
}

static PyObject *take(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "take(state_address, bus, recv, deadline_s, after_deadline)");
        return NULL;
    }
    mh_receive *s = (mh_receive *)PyLong_AsVoidPtr(args[0]);
    if (s == NULL) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "take: a null state");
        return NULL;
    }
    PyObject *bus = args[1], *recv = args[2];
    int has_deadline = args[3] != Py_None;
    double deadline_s = has_deadline ? PyFloat_AsDouble(args[3]) : 0.0;
    if (has_deadline && deadline_s == -1.0 && PyErr_Occurred()) return NULL;
    int after_deadline = PyObject_IsTrue(args[4]);
    if (after_deadline < 0) return NULL;
    PyObject *waiting = PyObject_GetAttr(bus, s_waiting_for);
    if (waiting == NULL) return NULL;
    tally t = {PyLong_AsLongLong(waiting), 0, 0, 0, 0, 0, 0};
    Py_DECREF(waiting);
    if (t.waiting_for == -1 && PyErr_Occurred()) return NULL;
    const int64_t waiting_before = t.waiting_for;
    PyObject *result = NULL;
    while (s->frames_left > 0) {
        double timeout_s = 0.0;
        /* the IMU streams at its own phase: its latest sample is taken, never waited for */
        if (has_deadline && t.waiting_for) {
            timeout_s = deadline_s - (double)now_ns() * 1e-9;
            if (!(timeout_s > 0.0)) timeout_s = 0.0;
        }
        PyObject *timeout = PyFloat_FromDouble(timeout_s);
        if (timeout == NULL) break;
        int64_t started = now_ns(); /* waiting for a reply counts too: it is time inside python-can */
        PyObject *message = PyObject_CallOneArg(recv, timeout);
        t.can_ns += now_ns() - started;
        Py_DECREF(timeout);
        if (message == NULL) {
            if (!PyErr_ExceptionMatches(can_error)) break; /* not the bus's: raised on */
            PyErr_Clear();
            t.tx_errors += 1;
            result = Py_NewRef(Py_None);
            break;
        }
        if (message == Py_None) {
            result = message;
            break;
        }
        s->frames_left -= 1;
        long id, dlc;
        uint8_t data[8];
        Py_ssize_t length;
        if (!read_frame(message, &id, &dlc, data, &length)) {
            result = message; /* Python's to sort */
            break;
        }
        const int64_t servo = s->index_of_id[id];
        const long imu_index = id - s->imu_base;
        if (servo >= 0 && dlc == 8 && length == 8) {
            sort_reply(s, &t, servo, data, after_deadline);
        } else if (servo < 0 && s->imu_base >= 0 && imu_index >= 0 && imu_index < 3 && length == 8) {
            const int sample = take_imu_frame(s, &t, imu_index, data);
            if (sample) { /* Python makes the sample (or counts the bad one) */
                t.received += 1;
                Py_DECREF(message);
                result = PyLong_FromLong(sample);
                break;
            }
        } else {
            result = message; /* Python's to sort */
            break;
        }
        t.received += 1;
        Py_DECREF(message);
    }
    if (result == NULL && !PyErr_Occurred()) result = Py_NewRef(Py_False); /* the budget ran out */
    if (result == NULL) { /* recv raised: what was taken before still counts, then it raises on */
        PyObject *type, *value, *traceback;
        PyErr_Fetch(&type, &value, &traceback);
        if (fold(bus, &t, waiting_before) < 0) PyErr_Clear();
        PyErr_Restore(type, value, traceback);
        return NULL;
    }
    if (fold(bus, &t, waiting_before) < 0) {
        Py_DECREF(result);
        return NULL;
    }
    return result;
}

static PyObject *send_all(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4 || !PyList_Check(args[2]) || (args[3] != Py_None && !PyBytes_Check(args[3]))) {
        PyErr_SetString(PyExc_TypeError, "send_all(bus, send, messages: list, frames: bytes | None)");
        return NULL;
    }
    PyObject *bus = args[0], *send = args[1], *messages = args[2], *frames = args[3];
    const Py_ssize_t n = PyList_GET_SIZE(messages);
    if (frames != Py_None && PyBytes_GET_SIZE(frames) != 8 * n) {
        PyErr_Format(PyExc_ValueError, "send_all: %zd bytes for %zd messages", PyBytes_GET_SIZE(frames), n);
        return NULL;
    }
    int64_t sent = 0, tx_errors = 0, can_ns = 0;
    int failed = 0;
    for (Py_ssize_t k = 0; k < n && k < PyList_GET_SIZE(messages) && !failed; ++k) {
        PyObject *message = PyList_GET_ITEM(messages, k);
        Py_INCREF(message); /* (held while Python runs: send may do anything) */
        if (frames != Py_None) { /* immutable bytes: python-can's virtual bus deep-copies a bytearray */
            PyObject *data = PyBytes_FromStringAndSize(PyBytes_AS_STRING(frames) + 8 * k, 8);
            if (data == NULL || PyObject_SetAttr(message, s_data, data) < 0) {
                Py_XDECREF(data);
                Py_DECREF(message);
                failed = 1;
                break;
            }
            Py_DECREF(data);
        }
        PyObject *call[2] = {message, zero_s};
        int64_t started = now_ns(); /* (the loop's share of python-can: its send call, timed alone) */
        PyObject *result = PyObject_Vectorcall(send, call, 1, s_timeout_kw);
        can_ns += now_ns() - started;
        Py_DECREF(message);
        if (result != NULL) {
            Py_DECREF(result);
            sent += 1;
        } else if (PyErr_ExceptionMatches(can_error)) { /* a full or broken bus: the reply will be missing */
            PyErr_Clear();
            tx_errors += 1;
        } else {
            failed = 1;
        }
    }
    PyObject *type = NULL, *value = NULL, *traceback = NULL;
    if (failed) PyErr_Fetch(&type, &value, &traceback);
    int status = add_to(bus, s_can_ns, can_ns);
    PyObject *counters = status == 0 ? PyObject_GetAttr(bus, s_counters) : NULL;
    if (counters != NULL) {
        status = add_to(counters, s_sent, sent);
        if (status == 0) status = add_to(counters, s_tx_errors, tx_errors);
        Py_DECREF(counters);
    } else {
        status = -1;
    }
    if (failed) {
        if (status < 0) PyErr_Clear();
        PyErr_Restore(type, value, traceback);
        return NULL;
    }
    if (status < 0) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"take", (PyCFunction)(void (*)(void))take, METH_FASTCALL, "One bus's receive (see the source)."},
    {"send_all", (PyCFunction)(void (*)(void))send_all, METH_FASTCALL, "One bus's send (see the source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "mh_can_io", NULL, -1, methods, NULL, NULL, NULL, NULL,
};

static PyObject *interned(const char *name) { return PyUnicode_InternFromString(name); }

PyMODINIT_FUNC PyInit_mh_can_io(void) {
    PyObject *can = PyImport_ImportModule("can");
    if (can == NULL) return NULL;
    can_error = PyObject_GetAttrString(can, "CanError");
    Py_DECREF(can);
    if (can_error == NULL) return NULL;
    PyObject **names[] = {&s_is_error_frame, &s_is_remote_frame, &s_is_extended_id, &s_arbitration_id,
                          &s_dlc, &s_data, &s_waiting_for, &s_can_ns, &s_counters, &s_received,
                          &s_late, &s_duplicated, &s_tx_errors};
    const char *texts[] = {"is_error_frame", "is_remote_frame", "is_extended_id", "arbitration_id",
                           "dlc", "data", "_waiting_for", "can_ns", "counters", "received",
                           "late", "duplicated", "tx_errors"};
    for (size_t k = 0; k < sizeof names / sizeof names[0]; ++k)
        if ((*names[k] = interned(texts[k])) == NULL) return NULL;
    if ((s_sent = interned("sent")) == NULL || (zero_s = PyFloat_FromDouble(0.0)) == NULL) return NULL;
    if ((s_imu = interned("_imu")) == NULL || (s_incomplete = interned("incomplete")) == NULL) return NULL;
    if ((s_timeout_kw = Py_BuildValue("(s)", "timeout")) == NULL) return NULL;
    return PyModule_Create(&module);
}
