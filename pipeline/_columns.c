/* The batch messages' checks in C, for the common case: every batch that is
 * well formed passes here in one pass over its columns; one that is not is
 * handed to the Python checks of pipeline/messages.py, which say what is
 * wrong (they are the reference; JOINTFLOW_PURE_PYTHON=1 runs them alone).
 *
 *   valid(ts, t_ns, max_n, cols, variances, rows) -> bool
 *     1 <= len(ts) <= max_n, ts strictly increasing ints, ts[-1] == t_ns;
 *     every list in ``cols`` as long as ts, every number finite;
 *     every list in ``variances`` as long as ts or empty, finite and >= 0;
 *     every list in ``rows`` as long as ts, of 3-sequences of finite numbers
 *     (finite here: of magnitude at most 1e300).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

static int finite_number(PyObject *o, double *v) {
    double x = PyFloat_CheckExact(o) ? PyFloat_AS_DOUBLE(o) : PyFloat_AsDouble(o);
    if (x == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    *v = x;
    return isfinite(x) && fabs(x) <= 1e300;
}

static int column(PyObject *col, Py_ssize_t n, int optional, int nonneg) {
    if (!PyList_Check(col)) return 0;
    Py_ssize_t m = PyList_GET_SIZE(col);
    if (m != n) return optional && m == 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double v;
        if (!finite_number(PyList_GET_ITEM(col, i), &v) || (nonneg && v < 0.0)) return 0;
    }
    return 1;
}

static int rows3(PyObject *rows, Py_ssize_t n) {
    if (!PyList_Check(rows) || PyList_GET_SIZE(rows) != n) return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *r = PyList_GET_ITEM(rows, i);
        if (!(PyTuple_Check(r) || PyList_Check(r)) || PySequence_Fast_GET_SIZE(r) != 3) return 0;
        for (int k = 0; k < 3; k++) {
            double v;
            if (!finite_number(PySequence_Fast_GET_ITEM(r, k), &v)) return 0;
        }
    }
    return 1;
}

static int times(PyObject *ts, PyObject *t_ns, Py_ssize_t max_n) {
    if (!PyList_Check(ts)) return 0;
    Py_ssize_t n = PyList_GET_SIZE(ts);
    if (n < 1 || n > max_n) return 0;
    long long prev = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *o = PyList_GET_ITEM(ts, i);
        if (!PyLong_CheckExact(o)) return 0;
        int overflow;
        long long t = PyLong_AsLongLongAndOverflow(o, &overflow);
        if (overflow || (t == -1 && PyErr_Occurred())) {
            PyErr_Clear();
            return 0;
        }
        if (i > 0 && t <= prev) return 0;
        prev = t;
    }
    int overflow;
    long long last = PyLong_CheckExact(t_ns) ? PyLong_AsLongLongAndOverflow(t_ns, &overflow) : 0;
    if (!PyLong_CheckExact(t_ns) || overflow || (last == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    return last == prev;
}

static PyObject *c_valid(PyObject *self, PyObject *args) {
    PyObject *ts, *t_ns, *cols, *variances, *rows;
    Py_ssize_t max_n;
    if (!PyArg_ParseTuple(args, "OOnO!O!O!", &ts, &t_ns, &max_n, &PyTuple_Type, &cols,
                          &PyTuple_Type, &variances, &PyTuple_Type, &rows))
        return NULL;
    int ok = times(ts, t_ns, max_n);
    Py_ssize_t n = ok ? PyList_GET_SIZE(ts) : 0;
    for (Py_ssize_t i = 0; ok && i < PyTuple_GET_SIZE(cols); i++)
        ok = column(PyTuple_GET_ITEM(cols, i), n, 0, 0);
    for (Py_ssize_t i = 0; ok && i < PyTuple_GET_SIZE(variances); i++)
        ok = column(PyTuple_GET_ITEM(variances, i), n, 1, 1);
    for (Py_ssize_t i = 0; ok && i < PyTuple_GET_SIZE(rows); i++)
        ok = rows3(PyTuple_GET_ITEM(rows, i), n);
    return PyBool_FromLong(ok);
}

static PyMethodDef methods[] = {
    {"valid", c_valid, METH_VARARGS,
     "valid(ts, t_ns, max_n, cols, variances, rows) -> bool: a batch is well formed"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_columns",
    "The batch messages' checks in C (pipeline/_columns.c).", -1, methods,
};

PyMODINIT_FUNC PyInit__columns(void) { return PyModule_Create(&module); }
