/* The msgpack reading and writing of the per-tick messages (docs/wire.md), shared by the
 * checker of protocol/_wire.c and the agents' compiled tick (agents/_kernel.c `agent_tick`), so
 * that both accept exactly the same Ticks: one body, compiled into each extension.
 *
 * Readers return 0 for anything that is not the expected item; the caller then falls back to
 * the full Python checks (codec.py), which name what is wrong. Writers produce the bytes
 * msgpack-python's packb(use_bin_type=True) produces for the same values (tests/test_agent_tick.py
 * compares them).
 */
#ifndef TRAILERFLOCK_MSGPACK_H
#define TRAILERFLOCK_MSGPACK_H
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define SCHEMA 3
#define STATE_DIM 7
#define SIGMA_DIM 3
#define PLANT_DIM 6 /* the optional "plant" of an AgentState */

typedef struct {
    const unsigned char *p, *end;
} Reader;

static int take(Reader *r, Py_ssize_t n, const unsigned char **out)
{
    if (r->end - r->p < n)
        return 0;
    *out = r->p;
    r->p += n;
    return 1;
}

static uint64_t be(const unsigned char *b, int n)
{
    uint64_t v = 0;
    for (int i = 0; i < n; i++)
        v = (v << 8) | b[i];
    return v;
}

/* A msgpack int (not bool) that fits in int64; 0 if the next item is something else. */
static int read_int(Reader *r, int64_t *out)
{
    const unsigned char *b;
    if (!take(r, 1, &b))
        return 0;
    unsigned char c = b[0];
    if (c <= 0x7f) {
        *out = c;
        return 1;
    }
    if (c >= 0xe0) {
        *out = (int8_t)c;
        return 1;
    }
    int size;
    int sign;
    switch (c) {
    case 0xcc: size = 1; sign = 0; break;
    case 0xcd: size = 2; sign = 0; break;
    case 0xce: size = 4; sign = 0; break;
    case 0xcf: size = 8; sign = 0; break;
    case 0xd0: size = 1; sign = 1; break;
    case 0xd1: size = 2; sign = 1; break;
    case 0xd2: size = 4; sign = 1; break;
    case 0xd3: size = 8; sign = 1; break;
    default: return 0;
    }
    if (!take(r, size, &b))
        return 0;
    uint64_t u = be(b, size);
    if (!sign) {
        if (u > (uint64_t)INT64_MAX)
            return 0;
        *out = (int64_t)u;
    } else if (size == 1) {
        *out = (int8_t)u;
    } else if (size == 2) {
        *out = (int16_t)u;
    } else if (size == 4) {
        *out = (int32_t)u;
    } else {
        *out = (int64_t)u;
    }
    return 1;
}

/* A msgpack float64 that is finite. */
static int read_finite(Reader *r, double *out)
{
    const unsigned char *b;
    if (!take(r, 1, &b) || b[0] != 0xcb || !take(r, 8, &b))
        return 0;
    uint64_t u = be(b, 8);
    double v;
    memcpy(&v, &u, 8);
    if (!isfinite(v))
        return 0;
    *out = v;
    return 1;
}

/* A msgpack str (its bytes; valid UTF-8 is checked by the caller's comparison). */
static int read_str(Reader *r, const unsigned char **s, Py_ssize_t *len)
{
    const unsigned char *b;
    if (!take(r, 1, &b))
        return 0;
    unsigned char c = b[0];
    Py_ssize_t n;
    if ((c & 0xe0) == 0xa0) {
        n = c & 0x1f;
    } else if (c == 0xd9 || c == 0xda || c == 0xdb) {
        int size = c == 0xd9 ? 1 : (c == 0xda ? 2 : 4);
        if (!take(r, size, &b))
            return 0;
        n = (Py_ssize_t)be(b, size);
    } else {
        return 0;
    }
    *len = n;
    return take(r, n, s);
}

static int read_bin(Reader *r, const unsigned char **s, Py_ssize_t *len)
{
    const unsigned char *b;
    if (!take(r, 1, &b))
        return 0;
    unsigned char c = b[0];
    if (c != 0xc4 && c != 0xc5 && c != 0xc6)
        return 0;
    int size = c == 0xc4 ? 1 : (c == 0xc5 ? 2 : 4);
    if (!take(r, size, &b))
        return 0;
    Py_ssize_t n = (Py_ssize_t)be(b, size);
    *len = n;
    return take(r, n, s);
}

/* The size of a map header. */
static int read_map(Reader *r, Py_ssize_t *len)
{
    const unsigned char *b;
    if (!take(r, 1, &b))
        return 0;
    unsigned char c = b[0];
    if ((c & 0xf0) == 0x80) {
        *len = c & 0x0f;
        return 1;
    }
    if (c == 0xde || c == 0xdf) {
        int size = c == 0xde ? 2 : 4;
        if (!take(r, size, &b))
            return 0;
        *len = (Py_ssize_t)be(b, size);
        return 1;
    }
    return 0;
}

/* Index of the key `s` in `names`, or -1. */
static int key_index(const unsigned char *s, Py_ssize_t n, const char *const *names, int count)
{
    for (int i = 0; i < count; i++)
        if ((Py_ssize_t)strlen(names[i]) == n && memcmp(names[i], s, (size_t)n) == 0)
            return i;
    return -1;
}

/* The index of the next map key among `names`, marked in *seen; -1 for a key that is not a
 * str, not among `names`, or seen before in this map. */
static int next_key(Reader *r, const char *const *names, int count, int *seen)
{
    const unsigned char *s;
    Py_ssize_t n;
    int key = read_str(r, &s, &n) ? key_index(s, n, names, count) : -1;
    if (key < 0 || (*seen >> key) & 1)
        return -1;
    *seen |= 1 << key;
    return key;
}

static int all_finite(const unsigned char *b, Py_ssize_t count)
{
    for (Py_ssize_t i = 0; i < count; i++) {
        double v;
        memcpy(&v, b + 8 * i, 8); /* little-endian hosts only: checked at import */
        if (!isfinite(v))
            return 0;
    }
    return 1;
}

static int32_t i4(const unsigned char *b, Py_ssize_t i)
{
    int32_t v;
    memcpy(&v, b + 4 * i, 4);
    return v;
}

static int same_str(const unsigned char *s, Py_ssize_t n, const char *want, Py_ssize_t wn)
{
    return n == wn && memcmp(s, want, (size_t)n) == 0;
}

static int read_head(Reader *r, int key, const char *kind, const char *run, Py_ssize_t run_len)
{
    const unsigned char *s;
    Py_ssize_t n;
    int64_t v;
    if (key == 0)
        return read_str(r, &s, &n) && same_str(s, n, kind, (Py_ssize_t)strlen(kind));
    if (key == 1)
        return read_int(r, &v) && v == SCHEMA;
    return read_str(r, &s, &n) && same_str(s, n, run, run_len);
}

static const char *const BLOCK_KEYS[] = {"agent", "tick", "t", "state", "sigma"};

/* The bundle of a Tick: agents 0..m-1 (1 <= m <= n_agents), ticks >= 0 (the largest into
 * *newest, for the caller to bound by the Tick's own tick), finite. */
static int read_block(Reader *r, Py_ssize_t n_agents, Py_ssize_t *m_out, int32_t *newest,
                      const unsigned char **ticks, const unsigned char **floats)
{
    Py_ssize_t entries, len[5] = {0};
    const unsigned char *bin[5] = {NULL};
    int seen = 0;
    if (!read_map(r, &entries) || entries != 5)
        return 0;
    for (Py_ssize_t e = 0; e < 5; e++) {
        int key = next_key(r, BLOCK_KEYS, 5, &seen);
        if (key < 0 || !read_bin(r, &bin[key], &len[key]))
            return 0;
    }
    Py_ssize_t m = len[0] / 4;
    if (m < 1 || m > n_agents || len[0] != 4 * m || len[1] != 4 * m || len[2] != 8 * m
        || len[3] != 8 * m * STATE_DIM || len[4] != 8 * m * SIGMA_DIM)
        return 0;
    *newest = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        int32_t k = i4(bin[1], i);
        if (i4(bin[0], i) != i || k < 0)
            return 0;
        if (k > *newest)
            *newest = k;
    }
    if (!all_finite(bin[2], m) || !all_finite(bin[3], m * STATE_DIM)
        || !all_finite(bin[4], m * SIGMA_DIM))
        return 0;
    *m_out = m;
    *ticks = bin[1];
    floats[0] = bin[2];
    floats[1] = bin[3];
    floats[2] = bin[4];
    return 1;
}

static const char *const ROW_KEYS[] = {"type", "schema", "run_id", "tick", "t", "states",
                                       "peer_age", "plant"};

/* The fields of a Tick or a Row: pointers into the payload. */
typedef struct {
    int64_t tick;
    double t;
    Py_ssize_t m;                   /* the bundle's size */
    const unsigned char *ticks;     /* (m) int32 */
    const unsigned char *floats[3]; /* its t, state and sigma: (m), (m, 7), (m, 3) doubles */
    const unsigned char *bins[2];   /* a Row's peer_age and plant (NULL: absent) */
    Py_ssize_t bin_len[2];
} BlockFields;

/* A well-formed message of `kind` whose keys are the first `count` of ROW_KEYS, the last
 * `optional` of them optional: {type, schema, run_id, tick, t, states} and, for a Row, the bins
 * peer_age and plant, read as they are (the caller checks their sizes). The bundle is read by
 * read_block: agents 0..m-1, finite, no tick after the message's. */
static int parse_block_message(const unsigned char *buf, Py_ssize_t size, const char *kind,
                               int count, int optional, const char *run, Py_ssize_t run_len,
                               Py_ssize_t n_agents, BlockFields *f)
{
    Reader r = {buf, buf + size};
    Py_ssize_t entries;
    int seen = 0, ok = read_map(&r, &entries) && entries >= count - optional && entries <= count;
    int32_t newest = 0;
    f->tick = -1;
    f->t = 0.0;
    f->m = 0;
    f->bins[0] = f->bins[1] = NULL;
    f->bin_len[0] = f->bin_len[1] = 0;
    for (Py_ssize_t e = 0; ok && e < entries; e++) {
        int key = next_key(&r, ROW_KEYS, count, &seen);
        if (key < 0) {
            ok = 0;
            break;
        }
        switch (key) {
        case 0: case 1: case 2:
            ok = read_head(&r, key, kind, run, run_len);
            break;
        case 3:
            ok = read_int(&r, &f->tick) && f->tick >= 0;
            break;
        case 4:
            ok = read_finite(&r, &f->t);
            break;
        case 5:
            ok = read_block(&r, n_agents, &f->m, &newest, &f->ticks, f->floats);
            break;
        default:
            ok = read_bin(&r, &f->bins[key - 6], &f->bin_len[key - 6]);
            break;
        }
    }
    int required = (1 << (count - optional)) - 1;
    return ok && r.p == r.end && (seen & required) == required && newest <= f->tick;
}

static const char *const STATE_KEYS[] = {
    "type", "schema", "run_id", "agent", "tick", "t", "state", "sigma", "peer_ticks", "report",
    "plant",
};

/* The fields of a well-formed AgentState (codec.py's checks: exact keys, types, ranges, finite
 * numbers, an empty report, the optional plant): pointers into the payload. */
typedef struct {
    int64_t agent, tick;
    double t;
    const unsigned char *state, *sigma, *peer_ticks, *plant; /* plant NULL: absent */
} StateFields;

static int parse_state(const unsigned char *buf, Py_ssize_t size, const char *run,
                       Py_ssize_t run_len, Py_ssize_t n_agents, StateFields *f)
{
    Reader r = {buf, buf + size};
    Py_ssize_t entries;
    int seen = 0, ok = read_map(&r, &entries) && (entries == 10 || entries == 11);
    int64_t agent = -1, tick = -1;
    double t = 0.0;
    const unsigned char *st = NULL, *sg = NULL, *pt = NULL, *pl = NULL;
    Py_ssize_t len, pt_len = 0;
    for (Py_ssize_t e = 0; ok && e < entries; e++) {
        int key = next_key(&r, STATE_KEYS, 11, &seen);
        if (key < 0) {
            ok = 0;
            break;
        }
        switch (key) {
        case 0: case 1: case 2:
            ok = read_head(&r, key, "agent_state", run, run_len);
            break;
        case 3:
            ok = read_int(&r, &agent) && agent >= 0 && agent < n_agents;
            break;
        case 4:
            ok = read_int(&r, &tick) && tick >= 0;
            break;
        case 5:
            ok = read_finite(&r, &t);
            break;
        case 6:
            ok = read_bin(&r, &st, &len) && len == 8 * STATE_DIM && all_finite(st, STATE_DIM);
            break;
        case 7:
            ok = read_bin(&r, &sg, &len) && len == 8 * SIGMA_DIM && all_finite(sg, SIGMA_DIM);
            break;
        case 8:
            ok = read_bin(&r, &pt, &pt_len) && pt_len == 4 * n_agents;
            for (Py_ssize_t i = 0; ok && i < n_agents; i++)
                ok = i4(pt, i) >= -1;
            break;
        case 9: {
            const unsigned char *b;
            ok = take(&r, 1, &b) && b[0] == 0x90; /* an empty report */
            break;
        }
        case 10:
            ok = read_bin(&r, &pl, &len) && len == 8 * PLANT_DIM && all_finite(pl, PLANT_DIM);
            break;
        }
    }
    ok = ok && r.p == r.end && (seen & 0x3ff) == 0x3ff; /* the 10 required keys, plant or not */
    f->agent = agent;
    f->tick = tick;
    f->t = t;
    f->state = st;
    f->sigma = sg;
    f->peer_ticks = pt;
    f->plant = pl;
    return ok;
}

/* ------------------------------------------------------------------ writing */

typedef struct {
    unsigned char *p, *end; /* the caller sizes the buffer; each writer checks the room left */
} Writer;

static int put_bytes(Writer *w, const void *b, size_t n)
{
    if ((size_t)(w->end - w->p) < n)
        return 0;
    memcpy(w->p, b, n);
    w->p += n;
    return 1;
}

static int put_be(Writer *w, unsigned char tag, uint64_t v, int size)
{
    unsigned char b[9];
    b[0] = tag;
    for (int i = 0; i < size; i++)
        b[1 + i] = (unsigned char)(v >> (8 * (size - 1 - i)));
    return put_bytes(w, b, (size_t)size + 1);
}

/* An int as packb writes it: the shortest form, unsigned ones for v >= 0. */
static int write_int(Writer *w, int64_t v)
{
    if (v >= 0) {
        if (v <= 0x7f) {
            unsigned char c = (unsigned char)v;
            return put_bytes(w, &c, 1);
        }
        if (v <= 0xff)
            return put_be(w, 0xcc, (uint64_t)v, 1);
        if (v <= 0xffff)
            return put_be(w, 0xcd, (uint64_t)v, 2);
        if (v <= 0xffffffffLL)
            return put_be(w, 0xce, (uint64_t)v, 4);
        return put_be(w, 0xcf, (uint64_t)v, 8);
    }
    if (v >= -32) {
        unsigned char c = (unsigned char)(int8_t)v;
        return put_bytes(w, &c, 1);
    }
    if (v >= INT8_MIN)
        return put_be(w, 0xd0, (uint64_t)(uint8_t)(int8_t)v, 1);
    if (v >= INT16_MIN)
        return put_be(w, 0xd1, (uint64_t)(uint16_t)(int16_t)v, 2);
    if (v >= INT32_MIN)
        return put_be(w, 0xd2, (uint64_t)(uint32_t)(int32_t)v, 4);
    return put_be(w, 0xd3, (uint64_t)v, 8);
}

static int write_float(Writer *w, double v)
{
    uint64_t u;
    memcpy(&u, &v, 8);
    return put_be(w, 0xcb, u, 8);
}

static int write_str(Writer *w, const char *s, Py_ssize_t n)
{
    int ok;
    if (n < 32) {
        unsigned char c = (unsigned char)(0xa0 | n);
        ok = put_bytes(w, &c, 1);
    } else if (n <= 0xff) {
        ok = put_be(w, 0xd9, (uint64_t)n, 1);
    } else if (n <= 0xffff) {
        ok = put_be(w, 0xda, (uint64_t)n, 2);
    } else {
        ok = put_be(w, 0xdb, (uint64_t)n, 4);
    }
    return ok && put_bytes(w, s, (size_t)n);
}

static int write_key(Writer *w, const char *s)
{
    return write_str(w, s, (Py_ssize_t)strlen(s));
}

static int write_bin(Writer *w, const void *b, Py_ssize_t n)
{
    int ok;
    if (n <= 0xff)
        ok = put_be(w, 0xc4, (uint64_t)n, 1);
    else if (n <= 0xffff)
        ok = put_be(w, 0xc5, (uint64_t)n, 2);
    else
        ok = put_be(w, 0xc6, (uint64_t)n, 4);
    return ok && put_bytes(w, b, (size_t)n);
}

static int write_map(Writer *w, Py_ssize_t n)
{
    if (n < 16) {
        unsigned char c = (unsigned char)(0x80 | n);
        return put_bytes(w, &c, 1);
    }
    if (n <= 0xffff)
        return put_be(w, 0xde, (uint64_t)n, 2);
    return put_be(w, 0xdf, (uint64_t)n, 4);
}

/* The head of every message: {"type": kind, "schema": SCHEMA, "run_id": run, ...} with the map
 * of `entries` keys in all. */
static int write_head(Writer *w, Py_ssize_t entries, const char *kind, const char *run,
                      Py_ssize_t run_len)
{
    return write_map(w, entries) && write_key(w, "type") && write_key(w, kind) &&
           write_key(w, "schema") && write_int(w, SCHEMA) && write_key(w, "run_id") &&
           write_str(w, run, run_len);
}

#endif
