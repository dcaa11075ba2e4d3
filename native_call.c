/* mh_call: a compiled function bound to its fixed pointer arguments, called from Python
 * without ctypes (native.bind).
 *
 * ctypes converts every argument and builds a libffi call each time; in the loop, whose
 * caches the machine's other work has evicted since the last cycle, its first call of a
 * cycle costs ~8 us here and the others ~1.5, against ~3 and ~0.2 for a function of an
 * extension module (docs/realtime.md, "The compiled calls without ctypes"). The cycle
 * makes ~17 such calls. A Call holds the function's address, its signature (one of the
 * few the per-cycle C uses) and its pointer arguments, and calls it through vectorcall.
 */
#include <Python.h>
#include <stddef.h>
#include <stdint.h>

enum {
    K_VOID_P = 0,   /* void f(void *a)                                   () -> None */
    K_INT_P = 1,    /* int64_t f(void *a)                                () -> int  */
    K_INT_PP = 2,   /* int f(void *a, void *b)                           () -> int  */
    K_CASADI = 3,   /* int f(const double **arg, double **res, long long *iw, double *w, int mem)
                       (CasADi's generated signature, mem 0)             () -> int  */
    K_VOID_PD = 4,  /* void f(void *a, double x)                         (x) -> None */
    K_INT_PDLD = 5, /* int64_t f(void *a, double x, int64_t n, double y) (x, n, y) -> int */
    K_COUNT
};
static const Py_ssize_t ARGS_OF[K_COUNT] = {0, 0, 0, 0, 1, 3};

typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    void *fn;
    void *a[4];
    int kind;
} Call;

static PyObject *call_vectorcall(PyObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames) {
    Call *c = (Call *)self;
    const Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (nargs != ARGS_OF[c->kind] || (kwnames != NULL && PyTuple_GET_SIZE(kwnames) != 0)) {
        PyErr_Format(PyExc_TypeError, "this compiled call takes %zd positional arguments, got %zd",
                     ARGS_OF[c->kind], nargs);
        return NULL;
    }
    switch (c->kind) {
    case K_VOID_P:
        ((void (*)(void *))c->fn)(c->a[0]);
        Py_RETURN_NONE;
    case K_INT_P:
        return PyLong_FromLongLong(((int64_t(*)(void *))c->fn)(c->a[0]));
    case K_INT_PP:
        return PyLong_FromLong(((int (*)(void *, void *))c->fn)(c->a[0], c->a[1]));
    case K_CASADI:
        return PyLong_FromLong(((int (*)(const double **, double **, long long *, double *, int))c->fn)(
            (const double **)c->a[0], (double **)c->a[1], (long long *)c->a[2], (double *)c->a[3], 0));
    case K_VOID_PD: {
        const double x = PyFloat_AsDouble(args[0]);
        if (x == -1.0 && PyErr_Occurred()) return NULL;
        ((void (*)(void *, double))c->fn)(c->a[0], x);
        Py_RETURN_NONE;
    }
    case K_INT_PDLD: {
        const double x = PyFloat_AsDouble(args[0]);
        if (x == -1.0 && PyErr_Occurred()) return NULL;
        const long long n = PyLong_AsLongLong(args[1]);
        if (n == -1 && PyErr_Occurred()) return NULL;
        const double y = PyFloat_AsDouble(args[2]);
        if (y == -1.0 && PyErr_Occurred()) return NULL;
        return PyLong_FromLongLong(((int64_t(*)(void *, double, int64_t, double))c->fn)(c->a[0], x, n, y));
    }
    }
    PyErr_SetString(PyExc_SystemError, "compiled call of an unknown kind");
    return NULL;
}

static PyObject *call_new(PyTypeObject *type, PyObject *args, PyObject *kwargs) {
    PyObject *fn_address;
    int kind;
    PyObject *pointers[4] = {NULL, NULL, NULL, NULL};
    static char *names[] = {"fn", "kind", "a", "b", "c", "d", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "Oi|OOOO", names, &fn_address, &kind, &pointers[0],
                                     &pointers[1], &pointers[2], &pointers[3]))
        return NULL;
    if (kind < 0 || kind >= K_COUNT) {
        PyErr_Format(PyExc_ValueError, "unknown kind %d", kind);
        return NULL;
    }
    void *fn = PyLong_AsVoidPtr(fn_address);
    if (fn == NULL) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "a null function");
        return NULL;
    }
    const int needed = kind == K_CASADI ? 4 : kind == K_INT_PP ? 2 : 1;
    Call *c = (Call *)type->tp_alloc(type, 0);
    if (c == NULL) return NULL;
    c->vectorcall = call_vectorcall;
    c->fn = fn;
    c->kind = kind;
    for (int k = 0; k < 4; k++) {
        c->a[k] = NULL;
        if (k >= needed) continue;
        if (pointers[k] == NULL) {
            Py_DECREF(c);
            PyErr_Format(PyExc_TypeError, "kind %d needs %d pointer arguments", kind, needed);
            return NULL;
        }
        c->a[k] = PyLong_AsVoidPtr(pointers[k]);
        if (c->a[k] == NULL) {
            Py_DECREF(c);
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "a null pointer argument");
            return NULL;
        }
    }
    return (PyObject *)c;
}

static PyObject *call_call(PyObject *self, PyObject *args, PyObject *kwargs) {
    return PyVectorcall_Call(self, args, kwargs);
}

static PyTypeObject CallType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "mh_call.Call",
    .tp_basicsize = sizeof(Call),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(Call, vectorcall),
    .tp_call = call_call,
    .tp_new = call_new,
    .tp_doc = "Call(fn, kind, a, b=None, c=None, d=None): a compiled function bound to its pointers",
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "mh_call", NULL, -1, NULL};

PyMODINIT_FUNC PyInit_mh_call(void) {
    if (PyType_Ready(&CallType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&CallType);
    if (PyModule_AddObject(m, "Call", (PyObject *)&CallType) < 0) {
        Py_DECREF(&CallType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
