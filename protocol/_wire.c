/* Fast decoding of the three per-tick messages (codec.py): a well-formed AgentState, lockstep
 * Tick or Row, checked in one pass over its msgpack bytes.
 *
 * Each function accepts only payloads that the full Python checks accept (exact key set, types,
 * schema, run id, ranges, lengths, finite floats, nothing after the map) and returns their
 * fields; for anything else it returns None, and the caller decodes with msgpack and the full
 * checks, which name what is wrong. So this file can only make decoding faster, never decide
 * differently (tests/test_protocol.py compares both over mutated messages).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_msgpack.h"

/* The arguments (payload, run_id: str, n_agents: int) of `name`; the payload's buffer is held in
 * `view` (release it) when this returns 1. */
static int parse_args(PyObject *const *args, Py_ssize_t nargs, const char *name, Py_buffer *view,
                      const char **run, Py_ssize_t *run_len, Py_ssize_t *n_agents)
{
    if (nargs != 3 || !PyUnicode_Check(args[1])) {
        PyErr_Format(PyExc_TypeError, "%s(payload, run_id: str, n_agents: int)", name);
        return 0;
    }
    *run = PyUnicode_AsUTF8AndSize(args[1], run_len);
    *n_agents = PyLong_AsSsize_t(args[2]);
    if (!*run || (*n_agents == -1 && PyErr_Occurred()))
        return 0;
    return PyObject_GetBuffer(args[0], view, PyBUF_SIMPLE) == 0;
}

/* state(payload, run_id, n_agents) -> (agent, tick, t, state+sigma bytes, peer_ticks bytes,
 * plant bytes or None when the optional key is absent) or None. */
static PyObject *py_state(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer view;
    const char *run;
    Py_ssize_t run_len, n_agents;
    if (!parse_args(args, nargs, "state", &view, &run, &run_len, &n_agents))
        return NULL;
    StateFields f;
    int ok = parse_state(view.buf, view.len, run, run_len, n_agents, &f);
    int64_t agent = f.agent, tick = f.tick;
    double t = f.t;
    const unsigned char *st = f.state, *sg = f.sigma, *pt = f.peer_ticks, *pl = f.plant;
    Py_ssize_t pt_len = 4 * n_agents;
    PyObject *out = NULL;
    if (ok) {
        PyObject *floats = PyBytes_FromStringAndSize(NULL, 8 * (STATE_DIM + SIGMA_DIM));
        PyObject *plant = pl ? PyBytes_FromStringAndSize((const char *)pl, 8 * PLANT_DIM)
                             : Py_NewRef(Py_None);
        if (floats && plant) {
            memcpy(PyBytes_AS_STRING(floats), st, 8 * STATE_DIM);
            memcpy(PyBytes_AS_STRING(floats) + 8 * STATE_DIM, sg, 8 * SIGMA_DIM);
            out = Py_BuildValue("(LLdNy#N)", (long long)agent, (long long)tick, t, floats,
                                (const char *)pt, pt_len, plant);
        } else {
            Py_XDECREF(floats);
            Py_XDECREF(plant);
        }
    } else {
        out = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&view);
    return out;
}

/* The bundle of a Tick or a Row `b` read as bytes: its ticks (*ticks) and its t, states and
 * sigmas one after the other (*floats); 0 with the error set, nothing kept. */
static int block_bytes(const BlockFields *b, PyObject **ticks, PyObject **floats)
{
    Py_ssize_t m = b->m;
    *ticks = PyBytes_FromStringAndSize((const char *)b->ticks, 4 * m);
    *floats = PyBytes_FromStringAndSize(NULL, 8 * m * (1 + STATE_DIM + SIGMA_DIM));
    if (!*ticks || !*floats) {
        Py_CLEAR(*ticks);
        Py_CLEAR(*floats);
        return 0;
    }
    char *dst = PyBytes_AS_STRING(*floats);
    memcpy(dst, b->floats[0], 8 * m);
    memcpy(dst + 8 * m, b->floats[1], 8 * m * STATE_DIM);
    memcpy(dst + 8 * m * (1 + STATE_DIM), b->floats[2], 8 * m * SIGMA_DIM);
    return 1;
}

/* tick(payload, run_id, n_agents) -> (tick, t, m, ticks bytes, t+state+sigma bytes) or None. */
static PyObject *py_tick(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer view;
    const char *run;
    Py_ssize_t run_len, n_agents;
    if (!parse_args(args, nargs, "tick", &view, &run, &run_len, &n_agents))
        return NULL;
    BlockFields b;
    int ok = parse_block_message(view.buf, view.len, "tick", 6, 0, run, run_len, n_agents, &b);
    PyBuffer_Release(&view);
    PyObject *tk, *f;
    if (!ok)
        return Py_NewRef(Py_None);
    if (!block_bytes(&b, &tk, &f))
        return NULL;
    return Py_BuildValue("(LdnNN)", (long long)b.tick, b.t, b.m, tk, f);
}

/* row(payload, run_id, n_agents) -> (tick, t, ticks bytes, t+state+sigma bytes, peer_age bytes,
 * plant bytes or None) or None: a well-formed Row (codec.py's checks: every agent 0..n-1 once,
 * every state of the row's tick, peer ages >= 0, the optional plant finite). */
static PyObject *py_row(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer view;
    const char *run;
    Py_ssize_t run_len, n_agents;
    if (!parse_args(args, nargs, "row", &view, &run, &run_len, &n_agents))
        return NULL;
    BlockFields b;
    int ok = parse_block_message(view.buf, view.len, "row", 8, 1, run, run_len, n_agents, &b);
    Py_ssize_t m = b.m, pl_len = b.bin_len[1];
    const unsigned char *age = b.bins[0], *pl = b.bins[1];
    ok = ok && m == n_agents && b.bin_len[0] == 4 * m;
    for (Py_ssize_t i = 0; ok && i < m; i++)
        ok = i4(b.ticks, i) == b.tick && i4(age, i) >= 0;
    if (ok && pl)
        ok = pl_len == 8 * m * PLANT_DIM && all_finite(pl, m * PLANT_DIM);
    PyObject *out = NULL, *tk, *f;
    if (!ok) {
        out = Py_NewRef(Py_None);
    } else if (block_bytes(&b, &tk, &f)) {
        PyObject *ag = PyBytes_FromStringAndSize((const char *)age, 4 * m);
        PyObject *plant = pl ? PyBytes_FromStringAndSize((const char *)pl, pl_len)
                             : Py_NewRef(Py_None);
        if (ag && plant) {
            out = Py_BuildValue("(LdNNNN)", (long long)b.tick, b.t, tk, f, ag, plant);
        } else {
            Py_DECREF(tk);
            Py_DECREF(f);
            Py_XDECREF(ag);
            Py_XDECREF(plant);
        }
    }
    PyBuffer_Release(&view);
    return out;
}

static PyMethodDef methods[] = {
    {"state", (PyCFunction)(void (*)(void))py_state, METH_FASTCALL, "A well-formed AgentState."},
    {"tick", (PyCFunction)(void (*)(void))py_tick, METH_FASTCALL, "A well-formed lockstep Tick."},
    {"row", (PyCFunction)(void (*)(void))py_row, METH_FASTCALL, "A well-formed Row."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_wire", "Fast decoding of well-formed per-tick messages.", -1,
    methods,
};

PyMODINIT_FUNC PyInit__wire(void)
{
    return PyModule_Create(&module);
}
