/* The estimation's hot loops in C: the same arithmetic as their Python
 * writing, in the same order, so that the results are bit-identical (IEEE
 * doubles, no fused multiply-add: built with -ffp-contract=off; the libm's
 * atan2, sqrt, exp and remainder, which Python's math module calls too).
 *
 *   unit(accs, gys, ...)        Eq. 3-5 and the rate about the unit's axis over
 *                               a batch's columns (EstimationCore._unit_step's
 *                               ``unit``, the signed-axes case)
 *   steps(f, ts, ws, zs, rs, out)  JointFilter.steps: new IMU samples, Eq. 6 and
 *                               the accelerometer correction, into the history
 *   run(f, lo, hi, refresh, out)   JointFilter._run: history entries again (the
 *                               replay after a late camera frame)
 *   camera_now(f, t, z, r)      JointFilter._camera_now: a camera angle fused or
 *                               refused by the innovation gate
 *   integrate(ts, ws, th, tp, wp)  ∫ω dt with the rate held from each sample to
 *                               the next (gyro_integrator.Integrator.run, Eq. 2)
 *   combine(phis, ws, rs, ...)  a joint's θ_a, rate and r from its two units'
 *                               (EstimationCore._unit_step's ``joint``)
 *   batch(ts, accs, gys, ...)   a unit's batch in one call when nothing but
 *                               the steps happens in it (``run`` and ``joint``)
 *
 * operators/kalman.py is the reference: with JOINTFLOW_PURE_PYTHON=1 it does
 * not use this module, and tests/test_kernel.py keeps the two in lockstep.
 * The filter's state stays in the JointFilter object (read at a call's start,
 * written at its end).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define SNAPSHOT_EVERY 8 /* operators/kalman.py: SNAPSHOT_EVERY */
#define IMU 0
#define CAM 1

static const double TAU = 2.0 * M_PI; /* kalman.TAU */

static PyObject *s_hist, *s_q, *s_mode, *s_n_snap, *s_t_ns, *s_w, *s_th, *s_b, *s_e, *s_pull,
    *s_p00, *s_p01, *s_p02, *s_p11, *s_p12, *s_p22, *s_last_y, *s_last_nis, *s_last_r,
    *s_last_rejected, *s_gate, *s_qm, *s_ready, *s_due_ns, *s_t_snap, *s_hist_ns, *s_trim,
    *s_theta, *s_rate, *s_ts, *s_tg, *s_ta, *s_rj, *s_p, *s_y, *s_nis;

/* the filter's state between entries (JointFilter.state()) */
typedef struct {
    long long t_ns;
    double w, th, b, e, pull, p00, p01, p02, p11, p12, p22;
} State;

/* one mode's constants (JointFilter.q[mode]) */
typedef struct {
    long mode;
    double qth, qb, qe;
    int hold_b, hold_e;
} Mode;

static int get_double(PyObject *o, PyObject *name, double *v) {
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    *v = PyFloat_AsDouble(x);
    Py_DECREF(x);
    return (*v == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int get_ll(PyObject *o, PyObject *name, long long *v) {
    PyObject *x = PyObject_GetAttr(o, name);
    if (x == NULL) return -1;
    *v = PyLong_AsLongLong(x);
    Py_DECREF(x);
    return (*v == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int set_double(PyObject *o, PyObject *name, double v) {
    PyObject *x = PyFloat_FromDouble(v);
    if (x == NULL) return -1;
    int rc = PyObject_SetAttr(o, name, x);
    Py_DECREF(x);
    return rc;
}

static int set_ll(PyObject *o, PyObject *name, long long v) {
    PyObject *x = PyLong_FromLongLong(v);
    if (x == NULL) return -1;
    int rc = PyObject_SetAttr(o, name, x);
    Py_DECREF(x);
    return rc;
}

static int load_state(PyObject *f, State *s) {
    return (get_ll(f, s_t_ns, &s->t_ns) || get_double(f, s_w, &s->w) ||
            get_double(f, s_th, &s->th) || get_double(f, s_b, &s->b) ||
            get_double(f, s_e, &s->e) || get_double(f, s_pull, &s->pull) ||
            get_double(f, s_p00, &s->p00) || get_double(f, s_p01, &s->p01) ||
            get_double(f, s_p02, &s->p02) || get_double(f, s_p11, &s->p11) ||
            get_double(f, s_p12, &s->p12) || get_double(f, s_p22, &s->p22))
               ? -1
               : 0;
}

static int store_state(PyObject *f, const State *s) {
    return (set_ll(f, s_t_ns, s->t_ns) || set_double(f, s_w, s->w) ||
            set_double(f, s_th, s->th) || set_double(f, s_b, s->b) ||
            set_double(f, s_e, s->e) || set_double(f, s_pull, s->pull) ||
            set_double(f, s_p00, s->p00) || set_double(f, s_p01, s->p01) ||
            set_double(f, s_p02, s->p02) || set_double(f, s_p11, s->p11) ||
            set_double(f, s_p12, s->p12) || set_double(f, s_p22, s->p22))
               ? -1
               : 0;
}

/* the last correction's diagnostics (JointFilter.last_*) */
static int store_diag(PyObject *f, double y, double nis, double r, int rejected_false) {
    if (set_double(f, s_last_y, y) || set_double(f, s_last_nis, nis) ||
        set_double(f, s_last_r, r))
        return -1;
    return rejected_false ? PyObject_SetAttr(f, s_last_rejected, Py_False) : 0;
}

static int load_mode(PyObject *q, long m, Mode *md) {
    PyObject *qm = PySequence_GetItem(q, m);
    if (qm == NULL) return -1;
    int ok = PyTuple_Check(qm) && PyTuple_GET_SIZE(qm) == 5;
    if (ok) {
        md->qth = PyFloat_AsDouble(PyTuple_GET_ITEM(qm, 0));
        md->qb = PyFloat_AsDouble(PyTuple_GET_ITEM(qm, 1));
        md->qe = PyFloat_AsDouble(PyTuple_GET_ITEM(qm, 2));
        md->hold_b = PyObject_IsTrue(PyTuple_GET_ITEM(qm, 3));
        md->hold_e = PyObject_IsTrue(PyTuple_GET_ITEM(qm, 4));
    }
    Py_DECREF(qm);
    if (!ok) {
        PyErr_SetString(PyExc_TypeError, "JointFilter.q[mode] must be a 5-tuple");
        return -1;
    }
    if (PyErr_Occurred()) return -1;
    md->mode = m;
    return 0;
}

/* The IMU step, JointFilter._run's IMU branch line by line: Eq. 6 over the
 * real interval with the held rate, then (r >= 0) the accelerometer
 * correction z = θ − e_θ, H = [1, 0, −1], R = r (Eq. 4); the held states'
 * gains zeroed (the consider update). Returns 1 if it corrected. */
static inline int imu_step(State *s, const Mode *md, long long t, double w, double z, double r,
                           double *y_out, double *nis_out) {
    double T = (double)(t - s->t_ns) * 1e-9;
    if (T > 0.0) {
        s->th += (s->w - s->b) * T;
        s->p00 += T * (T * s->p11 - 2.0 * s->p01 + md->qth);
        s->p01 -= T * s->p11;
        s->p02 -= T * s->p12;
        s->p11 += md->qb * T;
        s->p22 += md->qe * T;
        s->t_ns = t;
    }
    s->w = w;
    if (!(r >= 0.0)) return 0;
    double v0 = s->p00 - s->p02;
    double v1 = s->p01 - s->p12;
    double v2 = s->p02 - s->p22;
    double S = v0 - v2 + r;
    double y = remainder(z - s->th + s->e, TAU);
    double iS = 1.0 / S;
    double k0 = v0 * iS;
    s->th += k0 * y;
    s->pull += k0 * y;
    if (!md->hold_b && !md->hold_e) {
        double k1 = v1 * iS, k2 = v2 * iS;
        s->b += k1 * y;
        s->e += k2 * y;
        s->p00 -= k0 * v0;
        s->p01 -= k0 * v1;
        s->p02 -= k0 * v2;
        s->p11 -= k1 * v1;
        s->p12 -= k1 * v2;
        s->p22 -= k2 * v2;
    } else if (md->hold_e && !md->hold_b) {
        double k1 = v1 * iS;
        s->b += k1 * y;
        s->p00 += k0 * (S * k0 - 2.0 * v0);
        s->p01 += S * k0 * k1 - k0 * v1 - v0 * k1;
        s->p02 -= k0 * v2;
        s->p11 += k1 * (S * k1 - 2.0 * v1);
        s->p12 -= k1 * v2;
    } else if (md->hold_e) {
        s->p00 += k0 * (S * k0 - 2.0 * v0);
        s->p01 -= k0 * v1;
        s->p02 -= k0 * v2;
    } else {
        double k2 = v2 * iS;
        s->e += k2 * y;
        s->p00 += k0 * (S * k0 - 2.0 * v0);
        s->p01 -= k0 * v1;
        s->p02 += S * k0 * k2 - k0 * v2 - v0 * k2;
        s->p12 -= k2 * v1;
        s->p22 += k2 * (S * k2 - 2.0 * v2);
    }
    *y_out = y;
    *nis_out = y * y * iS;
    return 1;
}

/* A camera angle z (H = [1, 0, 0], R = r): JointFilter._camera_now, _predict
 * and _update (with h2 = 0.0, written as there) line by line. Returns 1 if
 * fused, 0 if refused by the innovation gate (y²/S > gate); y and NIS of the
 * test either way. */
static int cam_step(State *s, const Mode *md, long long t, double z, double r, double gate,
                    double *y_out, double *nis_out) {
    double T = (double)(t - s->t_ns) * 1e-9;
    if (T > 0.0) {
        double p01 = s->p01, p11 = s->p11;
        s->th += (s->w - s->b) * T;
        s->p00 += T * (T * p11 - 2.0 * p01 + md->qth);
        s->p01 = p01 - T * p11;
        s->p02 -= T * s->p12;
        s->p11 = p11 + md->qb * T;
        s->p22 += md->qe * T;
        s->t_ns = t;
    }
    double S0 = s->p00 + r;
    double y0 = remainder(z - s->th, TAU);
    *y_out = y0;
    *nis_out = y0 * y0 / S0;
    if (*nis_out > gate) return 0;
    const double h2 = 0.0;
    double p00 = s->p00, p01 = s->p01, p02 = s->p02, p11 = s->p11, p12 = s->p12, p22 = s->p22;
    double v0 = p00 + h2 * p02;
    double v1 = p01 + h2 * p12;
    double v2 = p02 + h2 * p22;
    double S = v0 + h2 * v2 + r;
    double y = remainder(z - s->th - h2 * s->e, TAU);
    double k0 = v0 / S;
    double k1 = md->hold_b ? 0.0 : v1 / S;
    double k2 = md->hold_e ? 0.0 : v2 / S;
    s->th += k0 * y;
    s->b += k1 * y;
    s->e += k2 * y;
    if (!md->hold_b && !md->hold_e) {
        s->p00 = p00 - k0 * v0;
        s->p01 = p01 - k0 * v1;
        s->p02 = p02 - k0 * v2;
        s->p11 = p11 - k1 * v1;
        s->p12 = p12 - k1 * v2;
        s->p22 = p22 - k2 * v2;
        return 1;
    }
    s->p00 = p00 - 2.0 * k0 * v0 + S * k0 * k0;
    s->p01 = p01 - k0 * v1 - v0 * k1 + S * k0 * k1;
    s->p02 = p02 - k0 * v2 - v0 * k2 + S * k0 * k2;
    s->p11 = p11 - 2.0 * k1 * v1 + S * k1 * k1;
    s->p12 = p12 - k1 * v2 - v1 * k2 + S * k1 * k2;
    s->p22 = p22 - 2.0 * k2 * v2 + S * k2 * k2;
    return 1;
}

/* (t_ns, ω held, θ, b_ω, e_θ, P00, P01, P02, P11, P12, P22, pull), as
 * JointFilter.state(); ``w`` the entry's own rate object */
static PyObject *snapshot(const State *s, PyObject *w) {
    PyObject *t = PyTuple_New(12);
    if (t == NULL) return NULL;
    double v[10] = {s->th, s->b, s->e, s->p00, s->p01, s->p02, s->p11, s->p12, s->p22, s->pull};
    PyObject *tn = PyLong_FromLongLong(s->t_ns);
    if (tn == NULL) goto fail;
    PyTuple_SET_ITEM(t, 0, tn);
    Py_INCREF(w);
    PyTuple_SET_ITEM(t, 1, w);
    for (int i = 0; i < 10; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (x == NULL) goto fail;
        PyTuple_SET_ITEM(t, 2 + i, x);
    }
    return t;
fail:
    Py_DECREF(t);
    return NULL;
}

/* JointFilter.state() */
static PyObject *state_tuple(const State *s) {
    PyObject *w = PyFloat_FromDouble(s->w);
    if (w == NULL) return NULL;
    PyObject *t = snapshot(s, w);
    Py_DECREF(w);
    return t;
}

/* ``out``: None, or a sequence of 4 lists getting θ, P_θθ, y, NIS per IMU step */
static int get_out(PyObject *out, PyObject *lists[4]) {
    if (out == Py_None) {
        lists[0] = NULL;
        return 0;
    }
    if (!PyTuple_Check(out) || PyTuple_GET_SIZE(out) != 4) {
        PyErr_SetString(PyExc_TypeError, "out must be None or a tuple of 4 lists");
        return -1;
    }
    for (int i = 0; i < 4; i++) {
        lists[i] = PyTuple_GET_ITEM(out, i);
        if (!PyList_Check(lists[i])) {
            PyErr_SetString(PyExc_TypeError, "out must be None or a tuple of 4 lists");
            return -1;
        }
    }
    return 0;
}

static int append_out(PyObject *lists[4], const State *s, double y, double nis) {
    double v[4] = {s->th, s->p00, y, nis};
    for (int i = 0; i < 4; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (x == NULL) return -1;
        int rc = PyList_Append(lists[i], x);
        Py_DECREF(x);
        if (rc) return -1;
    }
    return 0;
}

static double as_double(PyObject *o) {
    return PyFloat_CheckExact(o) ? PyFloat_AS_DOUBLE(o) : PyFloat_AsDouble(o);
}

/* JointFilter.steps over n samples given as objects (their values stepped,
 * the objects kept in the history entries): returns the time of the last
 * snapshot step (-1: none), -2 on an error */
static long long steps_items(PyObject *f, Py_ssize_t n, PyObject **ts, PyObject **ws,
                             PyObject **zs, PyObject **rs, PyObject *cols[4]) {
    long long result = -2;
    PyObject *hist = PyObject_GetAttr(f, s_hist);
    PyObject *q = hist ? PyObject_GetAttr(f, s_q) : NULL;
    PyObject *mode_o = q ? PyObject_GetAttr(f, s_mode) : NULL;
    PyObject *kind = mode_o ? PyLong_FromLong(IMU) : NULL;
    if (kind == NULL) goto done;
    if (!PyList_Check(hist)) {
        PyErr_SetString(PyExc_TypeError, "JointFilter.hist must be a list");
        goto done;
    }
    long long n_snap;
    State s;
    Mode md;
    long m = PyLong_AsLong(mode_o);
    if ((m == -1 && PyErr_Occurred()) || get_ll(f, s_n_snap, &n_snap) || load_state(f, &s) ||
        load_mode(q, m, &md))
        goto done;
    double y = 0.0, nis = 0.0, r_c = 0.0;
    int corrected = 0;
    long long t_snap = -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        long long t = PyLong_AsLongLong(ts[i]);
        double w = as_double(ws[i]), z = as_double(zs[i]), r = as_double(rs[i]);
        if (PyErr_Occurred()) goto done;
        if (imu_step(&s, &md, t, w, z, r, &y, &nis)) {
            r_c = r;
            corrected = 1;
        }
        PyObject *snap;
        if (++n_snap < SNAPSHOT_EVERY) {
            snap = Py_NewRef(Py_None);
        } else {
            n_snap = 0;
            t_snap = t;
            if ((snap = snapshot(&s, ws[i])) == NULL) goto done;
        }
        PyObject *ent = PyTuple_Pack(7, ts[i], kind, ws[i], zs[i], rs[i], mode_o, snap);
        Py_DECREF(snap);
        if (ent == NULL) goto done;
        int rc = PyList_Append(hist, ent);
        Py_DECREF(ent);
        if (rc || (cols[0] && append_out(cols, &s, y, nis))) goto done;
    }
    if (store_state(f, &s) || set_ll(f, s_n_snap, n_snap) ||
        (corrected && store_diag(f, y, nis, r_c, 1)))
        goto done;
    result = t_snap;
done:
    Py_XDECREF(hist);
    Py_XDECREF(q);
    Py_XDECREF(mode_o);
    Py_XDECREF(kind);
    return result;
}

/* steps(f, ts, ws, zs, rs, out) -> time of the last snapshot step (-1: none) */
static PyObject *k_steps(PyObject *self, PyObject *args) {
    PyObject *f, *seq[4], *out, *fast[4] = {NULL, NULL, NULL, NULL}, *result = NULL;
    if (!PyArg_ParseTuple(args, "OOOOOO", &f, &seq[0], &seq[1], &seq[2], &seq[3], &out))
        return NULL;
    PyObject *cols[4];
    if (get_out(out, cols)) return NULL;
    for (int c = 0; c < 4; c++)
        if ((fast[c] = PySequence_Fast(seq[c], "steps: ts, ws, zs and rs must be sequences")) ==
            NULL)
            goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast[0]);
    for (int c = 1; c < 4; c++)
        if (PySequence_Fast_GET_SIZE(fast[c]) != n) {
            PyErr_SetString(PyExc_ValueError, "steps: ts, ws, zs and rs differ in length");
            goto done;
        }
    long long t_snap = steps_items(f, n, PySequence_Fast_ITEMS(fast[0]),
                                   PySequence_Fast_ITEMS(fast[1]), PySequence_Fast_ITEMS(fast[2]),
                                   PySequence_Fast_ITEMS(fast[3]), cols);
    if (t_snap != -2) result = PyLong_FromLongLong(t_snap);
done:
    for (int c = 0; c < 4; c++) Py_XDECREF(fast[c]);
    return result;
}

/* run(f, lo, hi, refresh, out): JointFilter._run */
static PyObject *k_run(PyObject *self, PyObject *args) {
    PyObject *f, *out;
    Py_ssize_t lo, hi;
    int refresh;
    if (!PyArg_ParseTuple(args, "OnnpO", &f, &lo, &hi, &refresh, &out)) return NULL;
    PyObject *cols[4];
    if (get_out(out, cols)) return NULL;
    PyObject *hist = PyObject_GetAttr(f, s_hist);
    PyObject *q = hist ? PyObject_GetAttr(f, s_q) : NULL;
    PyObject *result = NULL;
    PyObject *cam_mode = NULL; /* the last camera entry's mode (NULL: none met) */
    State s;
    Mode md = {.mode = -1};
    if (q == NULL || load_state(f, &s)) goto done;
    if (!PyList_Check(hist)) {
        PyErr_SetString(PyExc_TypeError, "JointFilter.hist must be a list");
        goto done;
    }
    double y = 0.0, nis = 0.0, r_c = 0.0, gate;
    int corrected = 0;
    long cam_m = 0;
    double cam_y = 0.0, cam_nis = 0.0, cam_r = 0.0;
    int cam_rejected = 0;
    if (get_double(f, s_gate, &gate)) goto done;
    for (Py_ssize_t k = lo; k < hi; k++) {
        if (k >= PyList_GET_SIZE(hist)) {
            PyErr_SetString(PyExc_IndexError, "run: past the history's end");
            goto done;
        }
        PyObject *ent = PyList_GET_ITEM(hist, k);
        if (!PyTuple_Check(ent) || PyTuple_GET_SIZE(ent) != 7) {
            PyErr_SetString(PyExc_TypeError, "a history entry must be a 7-tuple");
            goto done;
        }
        long m = PyLong_AsLong(PyTuple_GET_ITEM(ent, 5));
        long kind = PyLong_AsLong(PyTuple_GET_ITEM(ent, 1));
        if (PyErr_Occurred() || (m != md.mode && load_mode(q, m, &md))) goto done;
        if (kind == IMU) {
            PyObject *wo = PyTuple_GET_ITEM(ent, 2);
            long long t = PyLong_AsLongLong(PyTuple_GET_ITEM(ent, 0));
            double w = as_double(wo), z = as_double(PyTuple_GET_ITEM(ent, 3)),
                   r = as_double(PyTuple_GET_ITEM(ent, 4));
            if (PyErr_Occurred()) goto done;
            if (imu_step(&s, &md, t, w, z, r, &y, &nis)) {
                r_c = r;
                corrected = 1;
            }
            if (refresh && PyTuple_GET_ITEM(ent, 6) != Py_None) {
                PyObject *snap = snapshot(&s, wo);
                PyObject *fresh = snap ? PyTuple_New(7) : NULL;
                if (fresh == NULL) {
                    Py_XDECREF(snap);
                    goto done;
                }
                for (int i = 0; i < 6; i++) {
                    PyObject *x = PyTuple_GET_ITEM(ent, i);
                    Py_INCREF(x);
                    PyTuple_SET_ITEM(fresh, i, x);
                }
                PyTuple_SET_ITEM(fresh, 6, snap);
                if (PyList_SetItem(hist, k, fresh)) goto done; /* steals fresh */
            }
            if (cols[0] && append_out(cols, &s, y, nis)) goto done;
        } else if (kind == CAM) {
            /* JointFilter._camera_entry: decided again from the state, in its mode */
            double z = as_double(PyTuple_GET_ITEM(ent, 3)), r = as_double(PyTuple_GET_ITEM(ent, 4));
            long long t = PyLong_AsLongLong(PyTuple_GET_ITEM(ent, 0));
            if (PyErr_Occurred()) goto done;
            double ra = r >= 0.0 ? r : -r;
            int ok = cam_step(&s, &md, t, z, ra, gate, &cam_y, &cam_nis);
            cam_r = ra;
            cam_rejected = !ok;
            Py_XSETREF(cam_mode, Py_NewRef(PyTuple_GET_ITEM(ent, 5)));
            cam_m = md.mode;
            corrected = 0; /* the camera's test is the last diagnostic now */
            if (refresh) {
                PyObject *st = state_tuple(&s);
                PyObject *rr = st ? PyFloat_FromDouble(ok ? ra : -ra) : NULL;
                PyObject *fresh = rr ? PyTuple_Pack(7, PyTuple_GET_ITEM(ent, 0),
                                                    PyTuple_GET_ITEM(ent, 1),
                                                    PyTuple_GET_ITEM(ent, 2),
                                                    PyTuple_GET_ITEM(ent, 3), rr, cam_mode, st)
                                     : NULL;
                Py_XDECREF(st);
                Py_XDECREF(rr);
                if (fresh == NULL || PyList_SetItem(hist, k, fresh)) goto done;
            }
        }
    }
    if (cam_mode != NULL) { /* as _camera_entry left it: the last camera's mode and test */
        PyObject *qm = PySequence_GetItem(q, cam_m);
        int rc = qm == NULL || PyObject_SetAttr(f, s_mode, cam_mode) ||
                 PyObject_SetAttr(f, s_qm, qm) || store_diag(f, cam_y, cam_nis, cam_r, 0) ||
                 PyObject_SetAttr(f, s_last_rejected, cam_rejected ? Py_True : Py_False);
        Py_XDECREF(qm);
        if (rc) goto done;
    }
    if (store_state(f, &s) || (corrected && store_diag(f, y, nis, r_c, 1))) goto done;
    result = Py_None;
    Py_INCREF(result);
done:
    Py_XDECREF(cam_mode);
    Py_XDECREF(hist);
    Py_XDECREF(q);
    return result;
}

/* camera_now(f, t_ns, z, r) -> bool: JointFilter._camera_now, in f's mode */
static PyObject *k_camera_now(PyObject *self, PyObject *args) {
    PyObject *f;
    long long t;
    double z, r;
    if (!PyArg_ParseTuple(args, "OLdd", &f, &t, &z, &r)) return NULL;
    State s;
    Mode md;
    double gate, y, nis;
    PyObject *q = PyObject_GetAttr(f, s_q);
    PyObject *mode_o = q ? PyObject_GetAttr(f, s_mode) : NULL;
    long m = mode_o ? PyLong_AsLong(mode_o) : -1;
    Py_XDECREF(mode_o);
    int rc = q == NULL || PyErr_Occurred() || load_mode(q, m, &md) || load_state(f, &s) ||
             get_double(f, s_gate, &gate);
    Py_XDECREF(q);
    if (rc) return NULL;
    int ok = cam_step(&s, &md, t, z, r, gate, &y, &nis);
    if (store_state(f, &s) || store_diag(f, y, nis, r, 0) ||
        PyObject_SetAttr(f, s_last_rejected, ok ? Py_False : Py_True))
        return NULL;
    return PyBool_FromLong(ok);
}

/* Unit constants for Eq. 3-5 (EstimationCore._unit_step's ``fast`` case) */
typedef struct {
    int ia, i_n, i_rot;
    double sa, sn, g, r0, eb, beta, cap, s_rot, vr[3];
} UnitK;

static int vec3(PyObject *o, double v[3]);

static int parse_unit(PyObject *u, UnitK *k) {
    PyObject *v_rot;
    if (!PyArg_ParseTuple(u, "ididdddddidO", &k->ia, &k->sa, &k->i_n, &k->sn, &k->g, &k->r0,
                          &k->eb, &k->beta, &k->cap, &k->i_rot, &k->s_rot, &v_rot))
        return -1;
    if (k->ia < 0 || k->ia > 2 || k->i_n < 0 || k->i_n > 2 || k->i_rot > 2) {
        PyErr_SetString(PyExc_ValueError, "unit: an axis index out of 0..2");
        return -1;
    }
    k->vr[0] = k->vr[1] = k->vr[2] = 0.0;
    return k->i_rot < 0 ? vec3(v_rot, k->vr) : 0;
}

/* Eq. 3-5 and the rate of one sample (``unit`` below, per sample) */
static inline void unit_sample(const UnitK *k, const double a[3], const double w3[3], double *phi,
                               double *r, double *w) {
    *phi = atan2(k->sn * a[k->i_n], k->sa * a[k->ia]);
    double ri = (k->g - sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])) / k->g;
    double x = k->beta * (ri > 0.0 ? ri : -ri);
    *r = k->r0 + k->eb * (exp(x < k->cap ? x : k->cap) - 1.0);
    *w = k->i_rot >= 0 ? k->s_rot * w3[k->i_rot]
                       : k->vr[0] * w3[0] + k->vr[1] * w3[1] + k->vr[2] * w3[2];
}

/* A joint's θ_a, rate and r from its distal unit's φ, ω, r and the proximal
 * unit's latest (pp, pr, pw) held (docs/contract.md §1; ``prox`` 0: no proximal unit,
 * the Python's shorter sums, for the same doubles) */
static inline void joint_inputs(int prox, double c_p, double c_d, double c_0, double pp,
                                double pw, double pr, double phi, double w, double r,
                                double v[3]) {
    if (prox) {
        v[0] = c_p * pp + c_d * phi + c_0;
        v[1] = c_p * pw + c_d * w;
        v[2] = r + pr;
    } else {
        v[0] = c_d * phi + c_0;
        v[1] = c_d * w;
        v[2] = r;
    }
}

/* Eq. 2 over n samples (Integrator.run): th += w_prev·(t − t_prev)·1e-9, none
 * before the first sample (t_prev < 0); θ after each sample into ``out`` (a
 * new list of n) */
static int integrate_items(Py_ssize_t n, PyObject **ts, PyObject **ws, double *th,
                           long long *tp, double *wp, PyObject *out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        long long t = PyLong_AsLongLong(ts[i]);
        double w = as_double(ws[i]);
        if (PyErr_Occurred()) return -1;
        if (*tp >= 0) *th += *wp * (double)(t - *tp) * 1e-9;
        *tp = t;
        *wp = w;
        PyObject *x = PyFloat_FromDouble(*th);
        if (x == NULL) return -1;
        PyList_SET_ITEM(out, i, x);
    }
    return 0;
}

static int list_extend(PyObject *owner, PyObject *name, PyObject *seq) {
    PyObject *lst = PyObject_GetAttr(owner, name);
    if (lst == NULL) return -1;
    int rc = PyList_Check(lst) ? PyList_SetSlice(lst, PY_SSIZE_T_MAX, PY_SSIZE_T_MAX, seq) : -1;
    if (rc && !PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "a row column must be a list");
    Py_DECREF(lst);
    return rc;
}

/* batch(ts, accs, gys, unit, latest, joints) -> ((φ, r, ω), ws) | None
 *
 * A unit's batch in one call, for the common case (EstimationCore._unit_step's
 * ``run`` and ``joint`` for it): every joint of the unit ready, its
 * bookkeeping not due within the batch, its proximal unit's latest sample
 * there (else None, nothing done: the Python does the batch). Per sample
 * Eq. 3-5 and the rate; per joint (``joints``: (joint, filter, integrator,
 * rows, proximal unit or None, c_p, c_d, c_0)) θ_a, rate and r with the
 * proximal latest held, JointFilter.steps, Integrator.run, its rows. Returns
 * the last sample's φ, r and rate (the unit's ``latest``) and every rate (its
 * ring). */
static PyObject *k_batch(PyObject *self, PyObject *args) {
    PyObject *ts, *accs, *gys, *unit, *latest, *joints;
    if (!PyArg_ParseTuple(args, "OOOO!O!O!", &ts, &accs, &gys, &PyTuple_Type, &unit,
                          &PyDict_Type, &latest, &PyTuple_Type, &joints))
        return NULL;
    UnitK k;
    if (parse_unit(unit, &k)) return NULL;
    if (!PyList_Check(ts) || PyList_GET_SIZE(ts) < 1) {
        PyErr_SetString(PyExc_TypeError, "batch: ts must be a non-empty list");
        return NULL;
    }
    Py_ssize_t n = PyList_GET_SIZE(ts), nj = PyTuple_GET_SIZE(joints);
    long long t_last = PyLong_AsLongLong(PyList_GET_ITEM(ts, n - 1));
    if (t_last == -1 && PyErr_Occurred()) return NULL;
    /* the common case? (checked before anything changes) */
    for (Py_ssize_t i = 0; i < nj; i++) {
        PyObject *jt = PyTuple_GET_ITEM(joints, i);
        if (!PyTuple_Check(jt) || PyTuple_GET_SIZE(jt) != 8) {
            PyErr_SetString(PyExc_TypeError, "batch: a joint must be an 8-tuple");
            return NULL;
        }
        long long due;
        PyObject *ready = PyObject_GetAttr(PyTuple_GET_ITEM(jt, 1), s_ready);
        int ok = ready != NULL && PyObject_IsTrue(ready) == 1;
        Py_XDECREF(ready);
        if (PyErr_Occurred() || get_ll(PyTuple_GET_ITEM(jt, 0), s_due_ns, &due)) return NULL;
        PyObject *prox = PyTuple_GET_ITEM(jt, 4);
        if (!ok || t_last >= due || (prox != Py_None && PyDict_GetItemWithError(latest, prox) == NULL)) {
            if (PyErr_Occurred()) return NULL;
            Py_RETURN_NONE;
        }
    }
    PyObject *fa = PySequence_Fast(accs, "accs must be a sequence");
    PyObject *fg = fa ? PySequence_Fast(gys, "gys must be a sequence") : NULL;
    PyObject *ws = NULL, *result = NULL, *col[3] = {NULL, NULL, NULL}, *tg = NULL;
    double *buf = NULL;
    if (fg == NULL) goto done;
    if (PySequence_Fast_GET_SIZE(fa) != n || PySequence_Fast_GET_SIZE(fg) != n) {
        PyErr_SetString(PyExc_ValueError, "batch: ts, accs and gys differ in length");
        goto done;
    }
    buf = PyMem_Malloc(sizeof(double) * 3 * n); /* φ, r, ω per sample */
    if (buf == NULL || (ws = PyList_New(n)) == NULL) {
        if (buf == NULL) PyErr_NoMemory();
        goto done;
    }
    double *phi = buf, *rr = buf + n, *w = buf + 2 * n;
    for (Py_ssize_t i = 0; i < n; i++) {
        double a[3], w3[3];
        if (vec3(PySequence_Fast_GET_ITEM(fa, i), a) || vec3(PySequence_Fast_GET_ITEM(fg, i), w3))
            goto done;
        unit_sample(&k, a, w3, &phi[i], &rr[i], &w[i]);
        PyObject *wo = PyFloat_FromDouble(w[i]);
        if (wo == NULL) goto done;
        PyList_SET_ITEM(ws, i, wo);
    }
    for (Py_ssize_t i = 0; i < nj; i++) {
        PyObject *j, *f, *gyro, *rows, *prox_u;
        double c_p, c_d, c_0, pp = 0.0, pr = 0.0, pw = 0.0;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(joints, i), "OOOOOddd", &j, &f, &gyro, &rows,
                              &prox_u, &c_p, &c_d, &c_0))
            goto done;
        if (prox_u != Py_None) {
            PyObject *p = PyDict_GetItemWithError(latest, prox_u); /* borrowed */
            if (p == NULL || !PyArg_ParseTuple(p, "ddd", &pp, &pr, &pw)) {
                if (!PyErr_Occurred()) PyErr_SetString(PyExc_KeyError, "batch: no proximal");
                goto done;
            }
        }
        for (int c = 0; c < 3; c++)
            if ((col[c] = PyList_New(n)) == NULL) goto done;
        for (Py_ssize_t s = 0; s < n; s++) { /* θ_a, rate, r: as ``combine`` / ``joint`` */
            double v[3];
            joint_inputs(prox_u != Py_None, c_p, c_d, c_0, pp, pw, pr, phi[s], w[s], rr[s], v);
            for (int c = 0; c < 3; c++) {
                PyObject *x = PyFloat_FromDouble(v[c]);
                if (x == NULL) goto done;
                PyList_SET_ITEM(col[c], s, x);
            }
        }
        PyObject *tas = col[0], *rates = col[1], *rjs = col[2];
        /* JointFilter.steps, into the rows' θ, P_θθ, y, NIS */
        PyObject *outs[4] = {NULL, NULL, NULL, NULL};
        PyObject *names[4] = {s_th, s_p, s_y, s_nis};
        int bad = 0;
        for (int c = 0; c < 4; c++)
            if ((outs[c] = PyObject_GetAttr(rows, names[c])) == NULL || !PyList_Check(outs[c]))
                bad = 1;
        long long t_snap = bad ? -2
                               : steps_items(f, n, PySequence_Fast_ITEMS(ts),
                                             PySequence_Fast_ITEMS(rates),
                                             PySequence_Fast_ITEMS(tas),
                                             PySequence_Fast_ITEMS(rjs), outs);
        for (int c = 0; c < 4; c++) Py_XDECREF(outs[c]);
        if (t_snap == -2) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "batch: rows' lists");
            goto done;
        }
        if (t_snap >= 0) { /* as JointFilter.steps: its snapshot time, the trim when due */
            long long hist_ns, t0;
            PyObject *hist = PyObject_GetAttr(f, s_hist);
            int rc = hist == NULL || set_ll(f, s_t_snap, t_snap) || get_ll(f, s_hist_ns, &hist_ns);
            if (!rc) {
                PyObject *first = PyList_Check(hist) && PyList_GET_SIZE(hist)
                                      ? PyList_GET_ITEM(hist, 0)
                                      : NULL;
                t0 = first && PyTuple_Check(first) ? PyLong_AsLongLong(PyTuple_GET_ITEM(first, 0))
                                                   : 0;
                rc = PyErr_Occurred() != NULL;
                if (!rc && first && t0 < t_snap - 2 * hist_ns) {
                    PyObject *tso = PyLong_FromLongLong(t_snap);
                    PyObject *r = tso ? PyObject_CallMethodOneArg(f, s_trim, tso) : NULL;
                    Py_XDECREF(tso);
                    rc = r == NULL;
                    Py_XDECREF(r);
                }
            }
            Py_XDECREF(hist);
            if (rc) goto done;
        }
        /* Integrator.run */
        double th, rp;
        long long tp;
        if (get_double(gyro, s_theta, &th) || get_ll(gyro, s_t_ns, &tp) ||
            get_double(gyro, s_rate, &rp) || (tg = PyList_New(n)) == NULL)
            goto done;
        if (integrate_items(n, PySequence_Fast_ITEMS(ts), PySequence_Fast_ITEMS(rates), &th,
                            &tp, &rp, tg))
            goto done;
        if (set_double(gyro, s_theta, th) || set_ll(gyro, s_t_ns, tp) ||
            set_double(gyro, s_rate, rp))
            goto done;
        /* the rows: ts, θ_g, θ_a, r and the mode of each sample */
        PyObject *mode = PyObject_GetAttr(j, s_mode);
        PyObject *modes = mode ? PyList_New(n) : NULL;
        if (modes != NULL)
            for (Py_ssize_t s = 0; s < n; s++) PyList_SET_ITEM(modes, s, Py_NewRef(mode));
        Py_XDECREF(mode);
        int rc = modes == NULL || list_extend(rows, s_ts, ts) || list_extend(rows, s_tg, tg) ||
                 list_extend(rows, s_ta, tas) || list_extend(rows, s_rj, rjs) ||
                 list_extend(rows, s_mode, modes);
        Py_XDECREF(modes);
        Py_CLEAR(tg);
        for (int c = 0; c < 3; c++) Py_CLEAR(col[c]);
        if (rc) goto done;
    }
    result = Py_BuildValue("(ddd)O", phi[n - 1], rr[n - 1], w[n - 1], ws);
done:
    PyMem_Free(buf);
    Py_XDECREF(fa);
    Py_XDECREF(fg);
    Py_XDECREF(ws);
    Py_XDECREF(tg);
    for (int c = 0; c < 3; c++) Py_XDECREF(col[c]);
    return result;
}

/* unit(accs, gys, (ia, sa, i_n, sn, g, r0, eb, beta, cap, i_rot, s_rot, v_rot))
 *   -> (phis, rs, ws): per sample φ = atan2(sn·a[i_n], sa·a[ia]) (Eq. 3),
 *   r = r0 + eb·(exp(min(β·|g − |a||/g, cap)) − 1) (Eq. 4-5), and the rate
 *   s_rot·ω[i_rot] (i_rot < 0: v_rot · ω) */
static int vec3(PyObject *o, double v[3]) {
    PyObject *fo = PySequence_Fast(o, "a vector must be a sequence");
    if (fo == NULL) return -1;
    int rc = 0;
    if (PySequence_Fast_GET_SIZE(fo) != 3) {
        PyErr_SetString(PyExc_ValueError, "a vector must have 3 values");
        rc = -1;
    } else {
        for (int i = 0; i < 3; i++) v[i] = as_double(PySequence_Fast_GET_ITEM(fo, i));
        if (PyErr_Occurred()) rc = -1;
    }
    Py_DECREF(fo);
    return rc;
}

static PyObject *k_unit(PyObject *self, PyObject *args) {
    PyObject *accs, *gys, *unit;
    UnitK k;
    if (!PyArg_ParseTuple(args, "OOO!", &accs, &gys, &PyTuple_Type, &unit) ||
        parse_unit(unit, &k))
        return NULL;
    PyObject *fa = PySequence_Fast(accs, "accs must be a sequence");
    PyObject *fg = fa ? PySequence_Fast(gys, "gys must be a sequence") : NULL;
    PyObject *phis = NULL, *rs = NULL, *ws = NULL, *result = NULL;
    if (fg == NULL) goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fa);
    if (PySequence_Fast_GET_SIZE(fg) != n) {
        PyErr_SetString(PyExc_ValueError, "unit: accs and gys differ in length");
        goto done;
    }
    if (!(phis = PyList_New(n)) || !(rs = PyList_New(n)) || !(ws = PyList_New(n))) goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        double a[3], w3[3];
        if (vec3(PySequence_Fast_GET_ITEM(fa, i), a) || vec3(PySequence_Fast_GET_ITEM(fg, i), w3))
            goto done;
        double phi, r, w;
        unit_sample(&k, a, w3, &phi, &r, &w);
        PyObject *po = PyFloat_FromDouble(phi), *ro = PyFloat_FromDouble(r),
                 *wo = PyFloat_FromDouble(w);
        if (po) PyList_SET_ITEM(phis, i, po);
        if (ro) PyList_SET_ITEM(rs, i, ro);
        if (wo) PyList_SET_ITEM(ws, i, wo);
        if (!po || !ro || !wo) goto done;
    }
    result = PyTuple_Pack(3, phis, rs, ws);
done:
    Py_XDECREF(fa);
    Py_XDECREF(fg);
    Py_XDECREF(phis);
    Py_XDECREF(rs);
    Py_XDECREF(ws);
    return result;
}

/* integrate(ts, ws, th, t_prev, w_prev) -> (ths, th, t_prev, w_prev):
 * th += w_prev·(t − t_prev)·1e-9 (none before the first sample, t_prev < 0) */
static PyObject *k_integrate(PyObject *self, PyObject *args) {
    PyObject *ts, *ws;
    double th, wp;
    long long tp;
    if (!PyArg_ParseTuple(args, "OOdLd", &ts, &ws, &th, &tp, &wp)) return NULL;
    PyObject *fts = PySequence_Fast(ts, "ts must be a sequence");
    PyObject *fws = fts ? PySequence_Fast(ws, "ws must be a sequence") : NULL;
    PyObject *ths = NULL, *result = NULL;
    if (fws == NULL) goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fts);
    if (PySequence_Fast_GET_SIZE(fws) != n) {
        PyErr_SetString(PyExc_ValueError, "integrate: ts and ws differ in length");
        goto done;
    }
    if ((ths = PyList_New(n)) == NULL ||
        integrate_items(n, PySequence_Fast_ITEMS(fts), PySequence_Fast_ITEMS(fws), &th, &tp, &wp,
                        ths))
        goto done;
    result = Py_BuildValue("OdLd", ths, th, tp, wp);
done:
    Py_XDECREF(fts);
    Py_XDECREF(fws);
    Py_XDECREF(ths);
    return result;
}

/* combine(phis, ws, rs, c_p, c_d, c_0, pp, pw, pr) -> (θ_a, ω̃, r) per sample of
 * the distal unit, the proximal unit's latest (pp, pr, pw) held (docs/contract.md §1):
 * θ_a = c_p·φ_p + c_d·φ + c_0, ω̃ = c_p·ω_p + c_d·ω, r = r_d + r_p */
static PyObject *k_combine(PyObject *self, PyObject *args) {
    PyObject *phis, *ws, *rs;
    double c_p, c_d, c_0, pp, pw, pr;
    if (!PyArg_ParseTuple(args, "OOOdddddd", &phis, &ws, &rs, &c_p, &c_d, &c_0, &pp, &pw, &pr))
        return NULL;
    PyObject *f[3] = {PySequence_Fast(phis, "phis must be a sequence"), NULL, NULL};
    PyObject *out[3] = {NULL, NULL, NULL}, *result = NULL;
    if (f[0]) f[1] = PySequence_Fast(ws, "ws must be a sequence");
    if (f[1]) f[2] = PySequence_Fast(rs, "rs must be a sequence");
    if (f[2] == NULL) goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(f[0]);
    if (PySequence_Fast_GET_SIZE(f[1]) != n || PySequence_Fast_GET_SIZE(f[2]) != n) {
        PyErr_SetString(PyExc_ValueError, "combine: phis, ws and rs differ in length");
        goto done;
    }
    for (int c = 0; c < 3; c++)
        if ((out[c] = PyList_New(n)) == NULL) goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        double phi = as_double(PySequence_Fast_GET_ITEM(f[0], i));
        double w = as_double(PySequence_Fast_GET_ITEM(f[1], i));
        double r = as_double(PySequence_Fast_GET_ITEM(f[2], i));
        if (PyErr_Occurred()) goto done;
        double v[3];
        joint_inputs(1, c_p, c_d, c_0, pp, pw, pr, phi, w, r, v);
        for (int c = 0; c < 3; c++) {
            PyObject *x = PyFloat_FromDouble(v[c]);
            if (x == NULL) goto done;
            PyList_SET_ITEM(out[c], i, x);
        }
    }
    result = PyTuple_Pack(3, out[0], out[1], out[2]);
done:
    for (int c = 0; c < 3; c++) {
        Py_XDECREF(f[c]);
        Py_XDECREF(out[c]);
    }
    return result;
}

static PyMethodDef methods[] = {
    {"batch", k_batch, METH_VARARGS,
     "batch(ts, accs, gys, unit, latest, joints) -> ((phi, r, w), ws) | None: a unit's batch"},
    {"combine", k_combine, METH_VARARGS,
     "combine(phis, ws, rs, c_p, c_d, c_0, pp, pw, pr) -> (thetas, rates, rs): a joint's inputs"},
    {"integrate", k_integrate, METH_VARARGS,
     "integrate(ts, ws, th, t_prev, w_prev) -> (ths, th, t_prev, w_prev): Eq. 2"},
    {"steps", k_steps, METH_VARARGS,
     "steps(f, ts, ws, zs, rs, out) -> t_snap: JointFilter.steps' new samples"},
    {"run", k_run, METH_VARARGS, "run(f, lo, hi, refresh, out): JointFilter._run"},
    {"camera_now", k_camera_now, METH_VARARGS,
     "camera_now(f, t_ns, z, r) -> bool: JointFilter._camera_now"},
    {"unit", k_unit, METH_VARARGS,
     "unit(accs, gys, (ia, sa, i_n, sn, g, r0, eb, beta, cap, i_rot, s_rot, v_rot)) -> "
     "(phis, rs, ws)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "The estimation's hot loops in C (operators/_kernel.c).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__kernel(void) {
#define INTERN(var, name)                                                                      \
    if ((var = PyUnicode_InternFromString(name)) == NULL) return NULL
    INTERN(s_hist, "hist");
    INTERN(s_q, "q");
    INTERN(s_mode, "mode");
    INTERN(s_n_snap, "n_snap");
    INTERN(s_t_ns, "t_ns");
    INTERN(s_w, "w");
    INTERN(s_th, "th");
    INTERN(s_b, "b");
    INTERN(s_e, "e");
    INTERN(s_pull, "pull");
    INTERN(s_p00, "p00");
    INTERN(s_p01, "p01");
    INTERN(s_p02, "p02");
    INTERN(s_p11, "p11");
    INTERN(s_p12, "p12");
    INTERN(s_p22, "p22");
    INTERN(s_last_y, "last_y");
    INTERN(s_last_nis, "last_nis");
    INTERN(s_last_r, "last_r");
    INTERN(s_last_rejected, "last_rejected");
    INTERN(s_gate, "gate");
    INTERN(s_ready, "ready");
    INTERN(s_due_ns, "due_ns");
    INTERN(s_t_snap, "t_snap");
    INTERN(s_hist_ns, "hist_ns");
    INTERN(s_trim, "_trim");
    INTERN(s_theta, "theta");
    INTERN(s_rate, "rate");
    INTERN(s_ts, "ts");
    INTERN(s_tg, "tg");
    INTERN(s_ta, "ta");
    INTERN(s_rj, "rj");
    INTERN(s_p, "p");
    INTERN(s_y, "y");
    INTERN(s_nis, "nis");
    INTERN(s_qm, "qm");
#undef INTERN
    return PyModule_Create(&module);
}
