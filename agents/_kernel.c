/* Compiled kernels of the control law (model.md §3-5, §8): f, g, sigma, RK4, L, clearances.
 *
 * A small CPython extension on C-contiguous float64 (and bool) buffers: the buffer protocol, no
 * numpy headers. Wrong dtypes, layouts and sizes are refused; `kernel.py` allocates the outputs
 * and converts inputs only when they are refused. Built with -ffp-contract=off and without
 * -ffast-math: every sum runs in the order written here, so the same inputs give the same bits in
 * every process. The loops follow the order of the former numba kernels.
 *
 * Own-row evaluation: with exactly one moving robot p (the `hold` model) only p's sigma is
 * needed. For a follower it costs O(n) (its pair barriers, everyone's G); for the leader the
 * R of every robot enters f_0, so R is O(n^2) but f, g and sigma are row 0 only. Each quantity is
 * accumulated in the same order as in the full evaluation, so the row is bitwise the same.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

enum {
    HALF_L1, HH, R1, R2, ALPHA, BETA, GAMMA1, GAMMA2, GAMMA3, GAMMA4,
    DELTA1, DELTA2, DELTA3, VMAX, W1MAX, W2MAX, THMAX, TX, TY, N_SCALARS
};

typedef struct {
    const double *sc, *off, *hd, *obst;
    Py_ssize_t n, q;
} Law;

/* Scratch for one call: bodies b (n,2,2), e (n,2), G, R (n), dc (n,4), fb (n,2,2), g (n,5),
 * sg (n,3); the RK4 stages k (5, n, 7) when asked for.
 *
 * Caches, each filled and read within one evaluation or keyed so that a hit gives the very
 * bits a recomputation would:
 * - trig (n,4): cos, sin of theta1 and theta2 of robot i, valid while the bits of those angles
 *   are key[2i], key[2i+1] (`bodies` fills it; `sigma_row` and `kinematics` read it). It lives
 *   over the whole call, so frozen rows and the state checked after an RK4 step (the next
 *   step's first stage) are not evaluated again.
 * - pc: per pair of robots i < j (in the order of the loops) and body pair (m, u), 2m + u:
 *   dx, dy and the barrier value, written by `terms` / `terms_row` and read by the gradient of
 *   the same evaluation.
 * - oc (n,2,q): dx, dy and the barrier value of each body and obstacle, written by `own_terms`
 *   and read by `obstacle_forces` of the same evaluation. */
typedef struct {
    double *b, *e, *G, *R, *dc, *fb, *g, *sg, *trig, *pc, *oc, *k;
    uint64_t *key;
    unsigned char *known;
    void *heap;
    const double *held; /* (n,3) or NULL: rows not NaN are sigma held over the call (a robot
                           under another control law, agents/controllers.py), not the law's */
    const double *add;  /* (n,3) or NULL: rows not NaN are added to the law's sigma at every
                           evaluation (a residual held over the call: agents/controllers.py) */
} Work;

#define S(s, i, c) ((s)[(i) * 7 + (c)])
#define B(w, i, m, c) ((w)->b[((i) * 2 + (m)) * 2 + (c)])
#define FB(w, i, m, c) ((w)->fb[((i) * 2 + (m)) * 2 + (c)])

/* Room on the stack of the bindings: enough for a few dozen robots and obstacles. */
#define LOCAL_DOUBLES 4096

/* Lay out the scratch of n robots and q obstacles (with the RK4 stages if `stages`) in `local`
 * (LOCAL_DOUBLES doubles) or, if it does not fit, on the heap (w->heap; `work_free`). */
static int work_init(Work *w, Py_ssize_t n, Py_ssize_t q, int stages, double *local)
{
    size_t un = (size_t)n, uq = (size_t)q;
    size_t need = 32 * un + 6 * un * (un - 1) + 6 * un * uq + (stages ? 35 * un : 0);
    double *mem = local;
    w->heap = NULL;
    w->held = NULL;
    w->add = NULL;
    if (need > LOCAL_DOUBLES) {
        if (!(mem = malloc(sizeof(double) * need)))
            return 0;
        w->heap = mem;
    }
    w->b = mem;
    w->e = w->b + 4 * n;
    w->G = w->e + 2 * n;
    w->R = w->G + n;
    w->dc = w->R + n;
    w->fb = w->dc + 4 * n;
    w->g = w->fb + 4 * n;
    w->sg = w->g + 5 * n;
    w->trig = w->sg + 3 * n;
    w->key = (uint64_t *)(w->trig + 4 * n);
    w->pc = (double *)(w->key + 2 * n);
    w->oc = w->pc + 6 * n * (n - 1);
    w->k = w->oc + 6 * n * q;
    w->known = (unsigned char *)(w->k + (stages ? 35 * n : 0));
    memset(w->known, 0, un);
    return 1;
}

static void work_free(Work *w)
{
    free(w->heap);
    w->heap = NULL;
}

/* Bodies of every robot; cos and sin of its angles into w->trig unless they are there. */
static void bodies(const double *s, const Law *L, Work *w)
{
    double hl = L->sc[HALF_L1], h = L->sc[HH];
    for (Py_ssize_t i = 0; i < L->n; i++) {
        double *t = w->trig + 4 * i;
        uint64_t k1, k2;
        memcpy(&k1, &S(s, i, 2), sizeof k1);
        memcpy(&k2, &S(s, i, 3), sizeof k2);
        if (!w->known[i] || w->key[2 * i] != k1 || w->key[2 * i + 1] != k2) {
            /* as locals: t may alias s, and cos and sin of one argument fuse into sincos */
            double th1 = S(s, i, 2), th2 = S(s, i, 3);
            double c1 = cos(th1), s1 = sin(th1), c2 = cos(th2), s2 = sin(th2);
            t[0] = c1;
            t[1] = s1;
            t[2] = c2;
            t[3] = s2;
            w->key[2 * i] = k1;
            w->key[2 * i + 1] = k2;
            w->known[i] = 1;
        }
        double c1 = t[0], s1 = t[1], c2 = t[2], s2 = t[3];
        B(w, i, 0, 0) = S(s, i, 0);
        B(w, i, 0, 1) = S(s, i, 1);
        B(w, i, 1, 0) = S(s, i, 0) - hl * c1 - h * c2;
        B(w, i, 1, 1) = S(s, i, 1) - hl * s1 - h * s2;
    }
}

/* e, G of every robot (O(n)). */
static void errors(const double *s, const Law *L, Work *w)
{
    const double *sc = L->sc;
    for (Py_ssize_t i = 0; i < L->n; i++) {
        double *e = w->e + 2 * i;
        if (i == 0) {
            e[0] = S(s, 0, 0) - sc[TX];
            e[1] = S(s, 0, 1) - sc[TY];
        } else {
            e[0] = S(s, i, 0) - (S(s, 0, 0) - L->off[2 * i]);
            e[1] = S(s, i, 1) - (S(s, 0, 1) - L->off[2 * i + 1]);
        }
        double d3 = S(s, i, 2) - L->hd[2 * i];
        double d4 = S(s, i, 3) - L->hd[2 * i + 1];
        w->G[i] = 0.5 * (e[0] * e[0] + e[1] * e[1] + d3 * d3 + d4 * d4);
    }
}

/* DC of robot i and R_i's obstacle and constraint terms; R[i] starts there. */
static void own_terms(const double *s, const Law *L, Work *w, Py_ssize_t i)
{
    const double *sc = L->sc;
    double r[2] = {sc[R1], sc[R2]};
    double acc = 0.0;
    double *oc = w->oc + 6 * i * L->q;
    for (int m = 0; m < 2; m++) {
        for (Py_ssize_t lo = 0; lo < L->q; lo++, oc += 3) {
            double dx = B(w, i, m, 0) - L->obst[3 * lo];
            double dy = B(w, i, m, 1) - L->obst[3 * lo + 1];
            double rr = L->obst[3 * lo + 2] + r[m];
            double fo = 0.5 * (dx * dx + dy * dy - rr * rr);
            oc[0] = dx;
            oc[1] = dy;
            oc[2] = fo;
            acc += sc[ALPHA] / fo;
        }
    }
    double v = S(s, i, 4), w1 = S(s, i, 5), w2 = S(s, i, 6);
    double bend = S(s, i, 3) - S(s, i, 2);
    double *dc = w->dc + 4 * i;
    dc[0] = 0.5 * (sc[VMAX] * sc[VMAX] - v * v);
    dc[1] = sc[W1MAX] < INFINITY ? 0.5 * (sc[W1MAX] * sc[W1MAX] - w1 * w1) : INFINITY;
    dc[2] = 0.5 * (sc[W2MAX] * sc[W2MAX] - w2 * w2);
    dc[3] = 0.5 * (sc[THMAX] * sc[THMAX] - bend * bend);
    acc += sc[GAMMA1] / dc[0] + sc[GAMMA3] / dc[2] + sc[GAMMA4] / dc[3];
    if (sc[W1MAX] < INFINITY)
        acc += sc[GAMMA2] / dc[1];
    w->R[i] = 0.0;
    w->R[i] += acc;
}

/* The pc entry of robots i < j among n. */
static inline double *pair_slot(const Work *w, Py_ssize_t n, Py_ssize_t i, Py_ssize_t j)
{
    return w->pc + 12 * (i * (2 * n - i - 1) / 2 + (j - i - 1));
}

/* dx, dy and the barrier value of the four body pairs (m, u) of robots i < j into pc, the values
 * also into v (k = 2m + u). */
static inline void pair_terms(const Work *w, const double *r, Py_ssize_t i, Py_ssize_t j,
                              double *pc, double *v)
{
    double bi[4], bj[4], x[12];
    memcpy(bi, w->b + 4 * i, sizeof bi);
    memcpy(bj, w->b + 4 * j, sizeof bj);
    for (int m = 0; m < 2; m++)
        for (int u = 0; u < 2; u++) {
            int k = 2 * m + u;
            double dx = bi[2 * m] - bj[2 * u];
            double dy = bi[2 * m + 1] - bj[2 * u + 1];
            double rr = r[m] + r[u];
            x[3 * k] = dx;
            x[3 * k + 1] = dy;
            v[k] = x[3 * k + 2] = 0.5 * (dx * dx + dy * dy - rr * rr);
        }
    memcpy(pc, x, sizeof x);
}

/* Bodies, e, G, DC and R of every robot (O(n^2)). */
static void terms(const double *s, const Law *L, Work *w)
{
    Py_ssize_t n = L->n;
    double r[2] = {L->sc[R1], L->sc[R2]}, beta = L->sc[BETA];
    bodies(s, L, w);
    errors(s, L, w);
    for (Py_ssize_t i = 0; i < n; i++)
        own_terms(s, L, w, i);
    /* R[i] collects the terms of (i, j > i) only while row i runs: a local, same order */
    double *pc = w->pc, *R = w->R;
    for (Py_ssize_t i = 0; i < n; i++) {
        double Ri = R[i];
        for (Py_ssize_t j = i + 1; j < n; j++, pc += 12) {
            double v[4], Rj = R[j];
            pair_terms(w, r, i, j, pc, v);
            for (int k = 0; k < 4; k++) { /* k = 2m + u */
                double q = beta / v[k];
                Ri += q;
                Rj += q;
            }
            R[j] = Rj;
        }
        R[i] = Ri;
    }
}

/* Bodies, e, G of every robot, DC and R of robot p only (O(n)); the additions into R[p] come in
 * the order of `terms`. */
static void terms_row(const double *s, const Law *L, Work *w, Py_ssize_t p)
{
    Py_ssize_t n = L->n;
    double r[2] = {L->sc[R1], L->sc[R2]}, beta = L->sc[BETA];
    bodies(s, L, w);
    errors(s, L, w);
    own_terms(s, L, w, p);
    double Rp = w->R[p], v[4];
    for (Py_ssize_t i = 0; i < p; i++) {
        pair_terms(w, r, i, p, pair_slot(w, n, i, p), v);
        for (int k = 0; k < 4; k++)
            Rp += beta / v[k];
    }
    for (Py_ssize_t j = p + 1; j < n; j++) {
        pair_terms(w, r, p, j, pair_slot(w, n, p, j), v);
        for (int k = 0; k < 4; k++)
            Rp += beta / v[k];
    }
    w->R[p] = Rp;
}

static void g_row(const double *s, const Law *L, Work *w, Py_ssize_t i)
{
    const double *sc = L->sc;
    const double *dc = w->dc + 4 * i;
    double *g = w->g + 5 * i;
    double G = w->G[i], R = w->R[i];
    double bend = S(s, i, 3) - S(s, i, 2);
    double kb = G * sc[GAMMA4] * bend / (dc[3] * dc[3]);
    g[0] = R * (S(s, i, 2) - L->hd[2 * i]) - kb;
    g[1] = R * (S(s, i, 3) - L->hd[2 * i + 1]) + kb;
    g[2] = 1.0 + G * sc[GAMMA1] / (dc[0] * dc[0]);
    g[3] = sc[W1MAX] < INFINITY ? 1.0 + G * sc[GAMMA2] / (dc[1] * dc[1]) : 1.0;
    g[4] = 1.0 + G * sc[GAMMA3] / (dc[2] * dc[2]);
}

/* After `own_terms(i)` of the same evaluation (its oc). */
static void obstacle_forces(const Law *L, Work *w, Py_ssize_t i)
{
    double alpha = L->sc[ALPHA];
    const double *oc = w->oc + 6 * i * L->q;
    for (int m = 0; m < 2; m++)
        for (Py_ssize_t lo = 0; lo < L->q; lo++, oc += 3) {
            double dx = oc[0], dy = oc[1], fo = oc[2];
            double c = w->G[i] * alpha / (fo * fo);
            FB(w, i, m, 0) -= c * dx;
            FB(w, i, m, 1) -= c * dy;
        }
}

/* f (in w->fb) and g of every robot, after `terms` (its pc and oc). */
static void gradient_all(const double *s, const Law *L, Work *w)
{
    Py_ssize_t n = L->n;
    double beta = L->sc[BETA];
    memset(w->fb, 0, sizeof(double) * 4 * (size_t)n);
    for (Py_ssize_t i = 0; i < n; i++)
        for (int k = 0; k < 2; k++)
            FB(w, i, 0, k) = (1.0 + w->R[i]) * w->e[2 * i + k];
    for (Py_ssize_t k_ = 1; k_ < n; k_++)
        for (int k = 0; k < 2; k++)
            FB(w, 0, 0, k) -= (1.0 + w->R[k_]) * w->e[2 * k_ + k];
    for (Py_ssize_t i = 0; i < n; i++)
        obstacle_forces(L, w, i);
    /* FB of robot i takes the terms of (i, j > i) only while row i runs: locals, same order */
    const double *pc = w->pc;
    for (Py_ssize_t i = 0; i < n; i++) {
        double fi[4];
        memcpy(fi, w->fb + 4 * i, sizeof fi);
        for (Py_ssize_t j = i + 1; j < n; j++, pc += 12) {
            double gij = w->G[i] + w->G[j], fj[4], x[12];
            memcpy(fj, w->fb + 4 * j, sizeof fj);
            memcpy(x, pc, sizeof x);
            for (int m = 0; m < 2; m++)
                for (int u = 0; u < 2; u++) {
                    int k = 2 * m + u;
                    double val = x[3 * k + 2];
                    double c = gij * beta / (val * val);
                    double dx = x[3 * k], dy = x[3 * k + 1];
                    fi[2 * m] -= c * dx;
                    fi[2 * m + 1] -= c * dy;
                    fj[2 * u] += c * dx;
                    fj[2 * u + 1] += c * dy;
                }
            memcpy(w->fb + 4 * j, fj, sizeof fj);
        }
        memcpy(w->fb + 4 * i, fi, sizeof fi);
    }
    for (Py_ssize_t i = 0; i < n; i++)
        g_row(s, L, w, i);
}

/* f and g of robot p only, after `terms_row(p)` (or `terms` when p is the leader): its pc entries
 * of p's pairs and oc of p. */
static void gradient_row(const double *s, const Law *L, Work *w, Py_ssize_t p)
{
    Py_ssize_t n = L->n;
    double beta = L->sc[BETA];
    memset(w->fb + 4 * p, 0, sizeof(double) * 4);
    for (int k = 0; k < 2; k++)
        FB(w, p, 0, k) = (1.0 + w->R[p]) * w->e[2 * p + k];
    if (p == 0)
        for (Py_ssize_t k_ = 1; k_ < n; k_++)
            for (int k = 0; k < 2; k++)
                FB(w, 0, 0, k) -= (1.0 + w->R[k_]) * w->e[2 * k_ + k];
    obstacle_forces(L, w, p);
    double fp[4], x[12];
    memcpy(fp, w->fb + 4 * p, sizeof fp);
    for (Py_ssize_t i = 0; i < p; i++) {
        double gij = w->G[i] + w->G[p];
        memcpy(x, pair_slot(w, n, i, p), sizeof x);
        for (int m = 0; m < 2; m++)
            for (int u = 0; u < 2; u++) {
                int k = 2 * m + u;
                double val = x[3 * k + 2];
                double c = gij * beta / (val * val);
                double dx = x[3 * k], dy = x[3 * k + 1];
                fp[2 * u] += c * dx;
                fp[2 * u + 1] += c * dy;
            }
    }
    for (Py_ssize_t j = p + 1; j < n; j++) {
        double gij = w->G[p] + w->G[j];
        memcpy(x, pair_slot(w, n, p, j), sizeof x);
        for (int m = 0; m < 2; m++)
            for (int u = 0; u < 2; u++) {
                int k = 2 * m + u;
                double val = x[3 * k + 2];
                double c = gij * beta / (val * val);
                double dx = x[3 * k], dy = x[3 * k + 1];
                fp[2 * m] -= c * dx;
                fp[2 * m + 1] -= c * dy;
            }
    }
    memcpy(w->fb + 4 * p, fp, sizeof fp);
    g_row(s, L, w, p);
}

/* After `bodies(s)` of the same evaluation (its trig). */
static void sigma_row(const double *s, const Law *L, Work *w, Py_ssize_t i)
{
    const double *sc = L->sc;
    double hl = sc[HALF_L1], h = sc[HH];
    const double *t = w->trig + 4 * i;
    double c1 = t[0], s1 = t[1], c2 = t[2], s2 = t[3];
    double f0 = FB(w, i, 0, 0), f1 = FB(w, i, 0, 1), f2 = FB(w, i, 1, 0), f3 = FB(w, i, 1, 1);
    const double *g = w->g + 5 * i;
    double *out = w->sg + 3 * i;
    out[0] = -(sc[DELTA1] * S(s, i, 4) + (f0 + f2) * c1 + (f1 + f3) * s1) / g[2];
    out[1] = -(sc[DELTA2] * S(s, i, 5) + hl * (f1 * c1 - f0 * s1) + g[0]) / g[3];
    out[2] = -(sc[DELTA3] * S(s, i, 6) + h * (f2 * s2 - f3 * c2) + g[1]) / g[4];
}

/* sigma of every robot into w->sg. */
static void sigma_all(const double *s, const Law *L, Work *w)
{
    terms(s, L, w);
    gradient_all(s, L, w);
    for (Py_ssize_t i = 0; i < L->n; i++)
        sigma_row(s, L, w, i);
}

/* sigma of robot p only into w->sg row p. */
static void sigma_one(const double *s, const Law *L, Work *w, Py_ssize_t p)
{
    if (p == 0)
        terms(s, L, w);
    else
        terms_row(s, L, w, p);
    gradient_row(s, L, w, p);
    sigma_row(s, L, w, p);
}

/* After `bodies(s)` of the same evaluation (its trig). */
static void kinematics(const double *s, const Law *L, const Work *w, double *out, Py_ssize_t i)
{
    const double *sg = w->sg;
    double hl = L->sc[HALF_L1];
    double c1 = w->trig[4 * i], s1 = w->trig[4 * i + 1];
    double v = S(s, i, 4), w1 = S(s, i, 5);
    S(out, i, 0) = v * c1 - hl * w1 * s1;
    S(out, i, 1) = v * s1 + hl * w1 * c1;
    S(out, i, 2) = w1;
    S(out, i, 3) = S(s, i, 6);
    S(out, i, 4) = sg[3 * i];
    S(out, i, 5) = sg[3 * i + 1];
    S(out, i, 6) = sg[3 * i + 2];
}

/* The held rows of sigma (w->held, rows that are not NaN) over the law's, into w->sg. */
static void apply_held(Work *w, Py_ssize_t n)
{
    if (!w->held)
        return;
    for (Py_ssize_t i = 0; i < n; i++)
        if (!isnan(w->held[3 * i]))
            memcpy(w->sg + 3 * i, w->held + 3 * i, sizeof(double) * 3);
}

/* The added rows of sigma (w->add, rows that are not NaN) onto w->sg, after apply_held. A zero
 * component adds nothing (skipped, so that a zero residual is bit for bit no residual, -0.0
 * included). */
static void apply_add(Work *w, Py_ssize_t n)
{
    if (!w->add)
        return;
    for (Py_ssize_t i = 0; i < n; i++)
        if (!isnan(w->add[3 * i]))
            for (int c = 0; c < 3; c++)
                if (w->add[3 * i + c] != 0.0)
                    w->sg[3 * i + c] += w->add[3 * i + c];
}

/* ds/dt into out (n,7); frozen rows zero. own >= 0: robot `own` is the only one moving. */
static void derivative(const double *s, const Law *L, Work *w, const unsigned char *moving,
                       Py_ssize_t own, double *out)
{
    memset(out, 0, sizeof(double) * 7 * (size_t)L->n);
    if (own >= 0) {
        sigma_one(s, L, w, own);
        apply_held(w, L->n);
        apply_add(w, L->n);
        kinematics(s, L, w, out, own);
        return;
    }
    sigma_all(s, L, w);
    apply_held(w, L->n);
    apply_add(w, L->n);
    for (Py_ssize_t i = 0; i < L->n; i++)
        if (moving[i])
            kinematics(s, L, w, out, i);
}

/* Closest approaches (see kernel.clearances) over every term (only = skip = -1), over the terms
 * of robot `only`, or over the terms that do not involve robot `skip`. */
static void clearances(const double *s, const Law *L, Work *w, Py_ssize_t only, Py_ssize_t skip,
                       const double *geom, double *out)
{
    Py_ssize_t n = L->n;
    const double *sc = L->sc;
    double r[2] = {sc[R1], sc[R2]};
    bodies(s, L, w);
    if (geom) /* each robot's true trailer centre (model.md §9): its own L1/2 and h */
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *t = w->trig + 4 * i, *gi = geom + 4 * i;
            B(w, i, 1, 0) = S(s, i, 0) - gi[0] * t[0] - gi[1] * t[2];
            B(w, i, 1, 1) = S(s, i, 1) - gi[0] * t[1] - gi[1] * t[3];
        }
#define RAD(i, m) (geom ? geom[4 * (i) + 2 + (m)] : r[m])
    for (int k = 0; k < 12; k++)
        out[k] = -1.0;
    out[0] = out[4] = out[9] = INFINITY;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (i == skip)
            continue;
        int mine = only < 0 || i == only;
        if (mine)
            for (int m = 0; m < 2; m++)
                for (Py_ssize_t lo = 0; lo < L->q; lo++) {
                    double dx = B(w, i, m, 0) - L->obst[3 * lo];
                    double dy = B(w, i, m, 1) - L->obst[3 * lo + 1];
                    double c = sqrt(dx * dx + dy * dy) - L->obst[3 * lo + 2] - RAD(i, m);
                    if (c < out[0]) {
                        out[0] = c;
                        out[1] = (double)i;
                        out[2] = m;
                        out[3] = (double)lo;
                    }
                }
        for (Py_ssize_t j = i + 1; j < n; j++) {
            if (j == skip || !(mine || j == only))
                continue;
            for (int m = 0; m < 2; m++)
                for (int u = 0; u < 2; u++) {
                    double dx = B(w, i, m, 0) - B(w, j, u, 0);
                    double dy = B(w, i, m, 1) - B(w, j, u, 1);
                    double c = sqrt(dx * dx + dy * dy) - RAD(i, m) - RAD(j, u);
                    if (c < out[4]) {
                        out[4] = c;
                        out[5] = (double)i;
                        out[6] = m;
                        out[7] = (double)j;
                        out[8] = u;
                    }
                }
        }
        if (!mine)
            continue;
        double vals[4] = {S(s, i, 4), S(s, i, 5), S(s, i, 6), S(s, i, 3) - S(s, i, 2)};
        double bounds[4] = {sc[VMAX], sc[W1MAX], sc[W2MAX], sc[THMAX]};
        for (int k = 0; k < 4; k++)
            if (bounds[k] < INFINITY) {
                double marg = 1.0 - (vals[k] * vals[k]) / (bounds[k] * bounds[k]);
                if (marg < out[9] || marg != marg) {
                    out[9] = marg;
                    out[10] = (double)i;
                    out[11] = k;
                }
            }
    }
}

#undef RAD

/* Inside the domain of L: the rows (all, only `only`, or all but `skip`) finite and every barrier
 * among those terms positive. */
static int feasible(const double *s, const Law *L, Work *w, Py_ssize_t only, Py_ssize_t skip)
{
    for (Py_ssize_t i = 0; i < L->n; i++) {
        if (i == skip || (only >= 0 && i != only))
            continue;
        for (int c = 0; c < 7; c++)
            if (!isfinite(S(s, i, c)))
                return 0;
    }
    double out[12];
    clearances(s, L, w, only, skip, NULL, out);
    return out[0] > 0.0 && out[4] > 0.0 && out[9] > 0.0;
}

static double lyapunov(const double *s, const Law *L, Work *w)
{
    terms(s, L, w);
    double total = 0.0;
    for (Py_ssize_t i = 0; i < L->n; i++) {
        double vv = S(s, i, 4) * S(s, i, 4) + S(s, i, 5) * S(s, i, 5) + S(s, i, 6) * S(s, i, 6);
        const double *e = w->e + 2 * i;
        total += 0.5 * (e[0] * e[0] + e[1] * e[1] + vv) + w->G[i] * w->R[i];
    }
    return total;
}

/* ------------------------------------------------------------------ Python bindings */

typedef struct {
    Py_buffer view[24];
    int used;
} Buffers;

static void release(Buffers *bs)
{
    for (int k = 0; k < bs->used; k++)
        PyBuffer_Release(&bs->view[k]);
    bs->used = 0;
}

/* Whether a buffer's struct format is `code` in native order ("d", "=d", "<d" on x86). */
static int is_format(const Py_buffer *v, const char *code)
{
    const char *f = v->format ? v->format : "B";
    if (f[0] == '@' || f[0] == '=' || (f[0] == '<' && PY_LITTLE_ENDIAN))
        f++;
    return strcmp(f, code) == 0;
}

/* Borrow obj's buffer as `count` doubles (count < 0: any whole number of doubles). */
static double *doubles(Buffers *bs, PyObject *obj, Py_ssize_t count, int writable,
                       const char *name, Py_ssize_t *got)
{
    Py_buffer *v = &bs->view[bs->used];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0)
        return NULL;
    bs->used++;
    if (!is_format(v, "d") || v->itemsize != (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_TypeError, "%s: expected contiguous float64", name);
        return NULL;
    }
    if (v->len % (Py_ssize_t)sizeof(double) ||
        (count >= 0 && v->len != count * (Py_ssize_t)sizeof(double))) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd doubles", name, v->len,
                     count);
        return NULL;
    }
    if (got)
        *got = v->len / (Py_ssize_t)sizeof(double);
    return (double *)v->buf;
}

static unsigned char *bytes_of(Buffers *bs, PyObject *obj, Py_ssize_t count, const char *name)
{
    Py_buffer *v = &bs->view[bs->used];
    if (PyObject_GetBuffer(obj, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    bs->used++;
    if (!is_format(v, "?") || v->itemsize != 1) {
        PyErr_Format(PyExc_TypeError, "%s: expected contiguous bool", name);
        return NULL;
    }
    if (v->len != count) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", name, v->len, count);
        return NULL;
    }
    return (unsigned char *)v->buf;
}

/* Borrow obj's buffer as `count` int64 (numpy's int64: "l" or "q"). */
static int64_t *int64s(Buffers *bs, PyObject *obj, Py_ssize_t count, int writable,
                       const char *name)
{
    Py_buffer *v = &bs->view[bs->used];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0)
        return NULL;
    bs->used++;
    if (!(is_format(v, "l") || is_format(v, "q")) || v->itemsize != 8) {
        PyErr_Format(PyExc_TypeError, "%s: expected contiguous int64", name);
        return NULL;
    }
    if (v->len != count * 8) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd int64", name, v->len, count);
        return NULL;
    }
    return (int64_t *)v->buf;
}

/* Borrow obj's buffer as `count` int32 (numpy's int32: "i", or "l" where a long is 4 bytes). */
static int32_t *int32s(Buffers *bs, PyObject *obj, Py_ssize_t count, int writable,
                       const char *name)
{
    Py_buffer *v = &bs->view[bs->used];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0)
        return NULL;
    bs->used++;
    if (!(is_format(v, "i") || is_format(v, "l")) || v->itemsize != 4) {
        PyErr_Format(PyExc_TypeError, "%s: expected contiguous int32", name);
        return NULL;
    }
    if (v->len != count * 4) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd int32", name, v->len, count);
        return NULL;
    }
    return (int32_t *)v->buf;
}

/* Parse the law's packed parameters (sc, off, hd, obst) of n robots into a Law (obst gives
 * q); 0 with the error set when one is not what it must be. */
static int law_params(Buffers *bs, PyObject *const *args, Py_ssize_t n, Law *L)
{
    Py_ssize_t nq;
    L->n = n;
    if (!(L->sc = doubles(bs, args[0], N_SCALARS, 0, "scalars", NULL)) ||
        !(L->off = doubles(bs, args[1], 2 * n, 0, "offsets", NULL)) ||
        !(L->hd = doubles(bs, args[2], 2 * n, 0, "headings", NULL)) ||
        !(L->obst = doubles(bs, args[3], -1, 0, "obstacles", &nq)))
        return 0;
    if (nq % 3) {
        PyErr_SetString(PyExc_ValueError, "obstacles: expected (q, 3) doubles");
        return 0;
    }
    L->q = nq / 3;
    return 1;
}

/* Parse (s, sc, off, hd, obst) into a Law; s gives n, obst gives q. */
static const double *law_of(Buffers *bs, PyObject *const *args, Law *L)
{
    Py_ssize_t ns;
    const double *s = doubles(bs, args[0], -1, 0, "state", &ns);
    if (!s)
        return NULL;
    if (ns % 7 || ns == 0) {
        PyErr_SetString(PyExc_ValueError, "state: expected (n, 7) doubles");
        return NULL;
    }
    return law_params(bs, args + 1, ns / 7, L) ? s : NULL;
}

/* -1 if several (or no) robots move, else the one that does. */
static Py_ssize_t single_mover(const unsigned char *moving, Py_ssize_t n)
{
    Py_ssize_t who = -1;
    for (Py_ssize_t i = 0; i < n; i++)
        if (moving[i]) {
            if (who >= 0)
                return -1;
            who = i;
        }
    return who;
}

static int check_nargs(Py_ssize_t nargs, Py_ssize_t want, const char *name)
{
    if (nargs == want)
        return 1;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments (%zd given)", name, want, nargs);
    return 0;
}

#define NOMEM()                 \
    do {                        \
        release(&bs);           \
        return PyErr_NoMemory(); \
    } while (0)

/* gradient(s, sc, off, hd, obst, f_out, g_out) */
static PyObject *py_gradient(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    double *f, *g;
    const double *s;
    if (!check_nargs(nargs, 7, "gradient") || !(s = law_of(&bs, args, &L)) ||
        !(f = doubles(&bs, args[5], 4 * L.n, 1, "f", NULL)) ||
        !(g = doubles(&bs, args[6], 5 * L.n, 1, "g", NULL)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    Py_BEGIN_ALLOW_THREADS
    terms(s, &L, &w);
    gradient_all(s, &L, &w);
    memcpy(f, w.fb, sizeof(double) * 4 * (size_t)L.n);
    memcpy(g, w.g, sizeof(double) * 5 * (size_t)L.n);
    Py_END_ALLOW_THREADS
    work_free(&w);
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

/* sigma(s, sc, off, hd, obst, out) */
static PyObject *py_sigma(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    double *out;
    const double *s;
    if (!check_nargs(nargs, 6, "sigma") || !(s = law_of(&bs, args, &L)) ||
        !(out = doubles(&bs, args[5], 3 * L.n, 1, "out", NULL)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    Py_BEGIN_ALLOW_THREADS
    sigma_all(s, &L, &w);
    memcpy(out, w.sg, sizeof(double) * 3 * (size_t)L.n);
    Py_END_ALLOW_THREADS
    work_free(&w);
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

/* derivative(s, sc, off, hd, obst, moving, own_row, out) */
static PyObject *py_derivative(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    double *out;
    const double *s;
    const unsigned char *moving;
    if (!check_nargs(nargs, 8, "derivative") || !(s = law_of(&bs, args, &L)) ||
        !(moving = bytes_of(&bs, args[5], L.n, "moving")) ||
        !(out = doubles(&bs, args[7], 7 * L.n, 1, "out", NULL)))
        goto fail;
    int own_row = PyObject_IsTrue(args[6]);
    if (own_row < 0)
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    Py_ssize_t own = own_row ? single_mover(moving, L.n) : -1;
    Py_BEGIN_ALLOW_THREADS
    derivative(s, &L, &w, moving, own, out);
    Py_END_ALLOW_THREADS
    work_free(&w);
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

/* The plant of one robot (model.md §9): its true L1/2, the lag tau (0: none), the actuator
 * gains 1 + eps and limits (3 each), its lag state a (3) and its disturbance: bias + noise, the
 * noise white (std xi) or Ornstein-Uhlenbeck (first std xi, then rho n + innov xi) from the
 * standard normals xi (steps, 3) of this period, held over each RK4 step. Its row of an
 * integration follows the plant; every other row the model. */
#include "_plant_layout.h" /* P_<slot> offsets and N_PLANT, from scenario/plant_fields.py */
#include "../protocol/_msgpack.h" /* the wire's reader and writer, shared with protocol/_wire.c */
enum { S_LAG, S_OU = 3, S_STARTED = 6, S_ACT0 = 7, S_W0 = 10, N_PSTATE = 13 };
enum { NOISE_NONE, NOISE_WHITE, NOISE_OU };

typedef struct {
    Py_ssize_t me;
    const double *par; /* N_PLANT numbers */
    double *st;        /* N_PSTATE: lag state, OU state, started, act0, w0 (in/out) */
    const double *xi;  /* (steps, 3) standard normals */
} Plant;

/* The disturbance of RK4 step `step` into dw; advances the OU state. */
static void disturbance(const Plant *pl, long step, double *dw)
{
    const double *par = pl->par, *xi = pl->xi + 3 * step;
    int mode = (int)par[P_MODE];
    for (int k = 0; k < 3; k++) {
        double n = 0.0;
        if (mode == NOISE_WHITE)
            n = par[P_STD + k] * xi[k];
        else if (mode == NOISE_OU) {
            double *ou = pl->st + S_OU;
            n = pl->st[S_STARTED] != 0.0 ? par[P_RHO] * ou[k] + par[P_INNOV + k] * xi[k]
                                         : par[P_STD + k] * xi[k];
            ou[k] = n;
        }
        dw[k] = mode == NOISE_NONE ? par[P_BIAS + k] : par[P_BIAS + k] + n;
    }
    if (mode == NOISE_OU)
        pl->st[S_STARTED] = 1.0;
}

/* Actuator output c = clip(gain * sigma, -lim, lim) of the plant's robot at this evaluation,
 * then its dead band d: sign(c) max(|c| - d, 0) (d = 0: c untouched, bit for bit). */
static void actuate(const Plant *pl, const Work *w, double *c)
{
    const double *sg = w->sg + 3 * pl->me, *gain = pl->par + P_GAIN, *lim = pl->par + P_LIM;
    const double *band = pl->par + P_BAND;
    for (int k = 0; k < 3; k++) {
        double x = gain[k] * sg[k], d = band[k];
        c[k] = x > lim[k] ? lim[k] : (x < -lim[k] ? -lim[k] : x);
        if (d > 0.0)
            c[k] = c[k] > d ? c[k] - d : (c[k] < -d ? c[k] + d : 0.0);
    }
}

/* After `derivative(s)` of the same evaluation: the plant's row of ds/dt (true L1/2, applied
 * acceleration plus the step's disturbance dw) and, with a lag, da/dt of its lag state `a`. */
static void plant_row(const double *s, const Plant *pl, const Work *w, const double *a,
                      const double *dw, double *out, double *da)
{
    Py_ssize_t i = pl->me;
    double c1 = w->trig[4 * i], s1 = w->trig[4 * i + 1];
    double v = S(s, i, 4), w1 = S(s, i, 5);
    double c[3], hl = pl->par[P_HL], tau = pl->par[P_TAU];
    actuate(pl, w, c);
    S(out, i, 0) = v * c1 - hl * w1 * s1;
    S(out, i, 1) = v * s1 + hl * w1 * c1;
    for (int k = 0; k < 3; k++) {
        if (tau > 0.0) {
            da[k] = (c[k] - a[k]) / tau;
            S(out, i, 4 + k) = a[k] + dw[k];
        } else
            S(out, i, 4 + k) = c[k] + dw[k];
    }
}

/* `steps` RK4 steps from s0 into s (see kernel.rk4); with a plant, its robot's row follows the
 * plant, its lag state (pl->st) is integrated with it, and pl->st gets the actuator output at s0
 * and the first step's disturbance. Returns the first step outside the domain of L, or -1. */
static long run_rk4(const double *s0, const Law *L, Work *w, const unsigned char *moving,
                    Py_ssize_t own, double dt, long steps, int check, const Plant *pl,
                    double *s, double *sg0, double *s_bad)
{
    Py_ssize_t n = L->n, len = 7 * n;
    double *k = w->k;
    double *k1 = k, *k2 = k + len, *k3 = k + 2 * len, *k4 = k + 3 * len, *tmp = k + 4 * len;
    double ka[4][3] = {{0}}, at[3] = {0, 0, 0}, dw[3] = {0, 0, 0};
    double *a = pl ? pl->st + S_LAG : NULL;
    int lag = pl && pl->par[P_TAU] > 0.0;
    long bad = -1;
    memcpy(s, s0, sizeof(double) * (size_t)len);
    memcpy(s_bad, s0, sizeof(double) * (size_t)len);
    if (own >= 0) {
        sigma_one(s0, L, w, own);
        apply_held(w, n);
        apply_add(w, n);
        for (Py_ssize_t x = 0; x < 3 * n; x++)
            sg0[x] = NAN;
        memcpy(sg0 + 3 * own, w->sg + 3 * own, sizeof(double) * 3);
    } else {
        sigma_all(s0, L, w);
        apply_held(w, n);
        apply_add(w, n);
        memcpy(sg0, w->sg, sizeof(double) * 3 * (size_t)n);
    }
    if (pl) {
        if (lag)
            memcpy(pl->st + S_ACT0, a, sizeof(double) * 3);
        else
            actuate(pl, w, pl->st + S_ACT0);
    }
    /* Under one mover the other rows stay frozen: their part of the domain check is s0's. */
    int others_ok = own >= 0 && check ? feasible(s0, L, w, -1, own) : 1;
    double half = 0.5 * dt, sixth = dt / 6.0;
    for (long step = 0; step < steps; step++) {
        if (pl) {
            disturbance(pl, step, dw);
            if (step == 0)
                memcpy(pl->st + S_W0, dw, sizeof(double) * 3);
        }
        derivative(s, L, w, moving, own, k1);
        if (pl)
            plant_row(s, pl, w, a, dw, k1, ka[0]);
        for (Py_ssize_t x = 0; x < len; x++)
            tmp[x] = s[x] + half * k1[x];
        for (int c = 0; c < 3 && lag; c++)
            at[c] = a[c] + half * ka[0][c];
        derivative(tmp, L, w, moving, own, k2);
        if (pl)
            plant_row(tmp, pl, w, at, dw, k2, ka[1]);
        for (Py_ssize_t x = 0; x < len; x++)
            tmp[x] = s[x] + half * k2[x];
        for (int c = 0; c < 3 && lag; c++)
            at[c] = a[c] + half * ka[1][c];
        derivative(tmp, L, w, moving, own, k3);
        if (pl)
            plant_row(tmp, pl, w, at, dw, k3, ka[2]);
        for (Py_ssize_t x = 0; x < len; x++)
            tmp[x] = s[x] + dt * k3[x];
        for (int c = 0; c < 3 && lag; c++)
            at[c] = a[c] + dt * ka[2][c];
        derivative(tmp, L, w, moving, own, k4);
        if (pl)
            plant_row(tmp, pl, w, at, dw, k4, ka[3]);
        for (Py_ssize_t x = 0; x < len; x++)
            s[x] = s[x] + sixth * (k1[x] + 2.0 * k2[x] + 2.0 * k3[x] + k4[x]);
        for (int c = 0; c < 3 && lag; c++)
            a[c] = a[c] + sixth * (ka[0][c] + 2.0 * ka[1][c] + 2.0 * ka[2][c] + ka[3][c]);
        if (check && bad < 0) {
            int ok = own >= 0 ? others_ok && feasible(s, L, w, own, -1)
                              : feasible(s, L, w, -1, -1);
            if (!ok) {
                bad = step;
                memcpy(s_bad, s, sizeof(double) * (size_t)len);
            }
        }
    }
    return bad;
}

/* rk4(s0, sc, off, hd, obst, moving, dt, steps, check, own_row, s_out, sg_out, bad_out
 * [, held [, add]]) -> bad;
 * rk4_plant(s0, sc, off, hd, obst, moving, dt, steps, check, own_row, me, params (N_PLANT),
 * state (N_PSTATE, in/out), xi (steps, 3), s_out, sg_out, bad_out) -> bad: rk4 with robot me's
 * row following its plant (see Plant and agents/plant.py, which packs both vectors). `held`
 * (n,3) or None: rows that are not NaN are sigma held constant over the call (Work.held);
 * `add` (n,3) or None: rows that are not NaN are added to the law's sigma (Work.add). */
static PyObject *rk4_call(PyObject *const *args, Py_ssize_t nargs, int planted)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    Plant pl;
    double local[LOCAL_DOUBLES];
    double *s, *sg0, *s_bad;
    const double *s0;
    const unsigned char *moving;
    Py_ssize_t out = planted ? 14 : 10; /* the first output argument */
    const double *held = NULL, *add = NULL;
    PyObject *add_obj = nargs == out + 5 ? args[--nargs] : Py_None;
    PyObject *held_obj = nargs == out + 4 ? args[--nargs] : Py_None;
    if (!check_nargs(nargs, out + 3, planted ? "rk4_plant" : "rk4") ||
        !(s0 = law_of(&bs, args, &L)) || !(moving = bytes_of(&bs, args[5], L.n, "moving")))
        goto fail;
    double dt = PyFloat_AsDouble(args[6]);
    long steps = PyLong_AsLong(args[7]);
    int check = PyObject_IsTrue(args[8]);
    int own_row = PyObject_IsTrue(args[9]);
    pl.me = planted ? PyLong_AsSsize_t(args[10]) : -1;
    if (PyErr_Occurred() || check < 0 || own_row < 0 || steps < 0)
        goto fail;
    if (planted && (pl.me < 0 || pl.me >= L.n || !moving[pl.me])) {
        PyErr_SetString(PyExc_ValueError, "rk4_plant: me must be a moving robot");
        goto fail;
    }
    if (planted && (!(pl.par = doubles(&bs, args[11], N_PLANT, 0, "params", NULL)) ||
                    !(pl.st = doubles(&bs, args[12], N_PSTATE, 1, "plant_state", NULL)) ||
                    !(pl.xi = doubles(&bs, args[13], 3 * steps, 0, "xi", NULL))))
        goto fail;
    if (!(s = doubles(&bs, args[out], 7 * L.n, 1, "s_out", NULL)) ||
        !(sg0 = doubles(&bs, args[out + 1], 3 * L.n, 1, "sg_out", NULL)) ||
        !(s_bad = doubles(&bs, args[out + 2], 7 * L.n, 1, "bad_out", NULL)))
        goto fail;
    Py_ssize_t own = own_row ? single_mover(moving, L.n) : -1;
    if (held_obj != Py_None && !(held = doubles(&bs, held_obj, 3 * L.n, 0, "held", NULL)))
        goto fail;
    if (add_obj != Py_None && !(add = doubles(&bs, add_obj, 3 * L.n, 0, "add", NULL)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 1, local))
        NOMEM();
    w.held = held;
    w.add = add;
    long bad;
    const Plant *plant = planted ? &pl : NULL;
    Py_BEGIN_ALLOW_THREADS
    bad = run_rk4(s0, &L, &w, moving, own, dt, steps, check, plant, s, sg0, s_bad);
    Py_END_ALLOW_THREADS
    work_free(&w);
    release(&bs);
    return PyLong_FromLong(bad);
fail:
    release(&bs);
    return NULL;
}

static PyObject *py_rk4(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    return rk4_call(args, nargs, 0);
}

static PyObject *py_rk4_plant(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    return rk4_call(args, nargs, 1);
}

/* lyapunov(s, sc, off, hd, obst) -> float */
static PyObject *py_lyapunov(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    double total;
    const double *s;
    if (!check_nargs(nargs, 5, "lyapunov") || !(s = law_of(&bs, args, &L)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    total = lyapunov(s, &L, &w);
    work_free(&w);
    release(&bs);
    return PyFloat_FromDouble(total);
fail:
    release(&bs);
    return NULL;
}

/* P at state s with the accelerations acc (n, 3) and true L1/2 hl (n) (see py_power). */
static double power_at(const double *s, const Law *L, Work *w, const double *acc,
                       const double *hl)
{
    double total = 0.0;
    sigma_all(s, L, w);
    for (Py_ssize_t i = 0; i < L->n; i++) {
        const double *g = w->g + 5 * i, *sg = w->sg + 3 * i, *a = acc + 3 * i;
        double v = S(s, i, 4), w1 = S(s, i, 5), w2 = S(s, i, 6);
        double p = g[2] * v * (a[0] - sg[0]) + g[3] * w1 * (a[1] - sg[1]) +
                   g[4] * w2 * (a[2] - sg[2]);
        double dhl = hl[i] - L->sc[HALF_L1];
        if (dhl != 0.0) {
            double c1 = w->trig[4 * i], s1 = w->trig[4 * i + 1];
            p += (FB(w, i, 0, 0) + FB(w, i, 1, 0)) * (-dhl * w1 * s1) +
                 (FB(w, i, 0, 1) + FB(w, i, 1, 1)) * (dhl * w1 * c1);
        }
        total += p;
    }
    return total;
}

/* power(s, sc, off, hd, obst, accel (n, 3), half_l1 (n)) -> P: grad L(s) . (s'_true - s'_model)
 * of model.md §9.5, with the robots' true accelerations and true L1/2 (agents/plant.power). */
static PyObject *py_power(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    const double *s, *acc, *hl;
    if (!check_nargs(nargs, 7, "power") || !(s = law_of(&bs, args, &L)) ||
        !(acc = doubles(&bs, args[5], 3 * L.n, 0, "accel", NULL)) ||
        !(hl = doubles(&bs, args[6], L.n, 0, "half_l1", NULL)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    double total;
    Py_BEGIN_ALLOW_THREADS
    total = power_at(s, &L, &w, acc, hl);
    Py_END_ALLOW_THREADS
    work_free(&w);
    release(&bs);
    return PyFloat_FromDouble(total);
fail:
    release(&bs);
    return NULL;
}

/* add_noise(view (n, 7), peers (k), at (k), rows (n, B, 7), std (n, 7)): row peers[r] of view
 * += std * rows[peers[r], at[r]] where std > 0 (model.md §9.3; indices as exact doubles). */
static PyObject *py_add_noise(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    double *view;
    const double *peers, *at, *rows, *std;
    Py_ssize_t nv, k, k2, nr;
    if (!check_nargs(nargs, 5, "add_noise") ||
        !(view = doubles(&bs, args[0], -1, 1, "view", &nv)) ||
        !(peers = doubles(&bs, args[1], -1, 0, "peers", &k)) ||
        !(at = doubles(&bs, args[2], k, 0, "at", &k2)) ||
        !(rows = doubles(&bs, args[3], -1, 0, "rows", &nr)) ||
        !(std = doubles(&bs, args[4], nv, 0, "std", NULL)))
        goto fail;
    Py_ssize_t n = nv / 7, block = n ? nr / (7 * n) : 0;
    for (Py_ssize_t r = 0; r < k; r++) {
        Py_ssize_t j = (Py_ssize_t)peers[r], m = (Py_ssize_t)at[r];
        if (j < 0 || j >= n || m < 0 || m >= block) {
            PyErr_SetString(PyExc_IndexError, "add_noise: peer or row out of range");
            goto fail;
        }
        const double *xi = rows + (j * block + m) * 7, *sd = std + 7 * j;
        double *out = view + 7 * j;
        for (int c = 0; c < 7; c++)
            if (sd[c] > 0.0)
                out[c] += sd[c] * xi[c];
    }
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

/* Parse (s, sc, obst) for the geometric kernels. */
static const double *geometry_of(Buffers *bs, PyObject *const *args, Law *L)
{
    Py_ssize_t ns, nq;
    const double *s = doubles(bs, args[0], -1, 0, "state", &ns);
    if (!s)
        return NULL;
    if (ns % 7 || ns == 0) {
        PyErr_SetString(PyExc_ValueError, "state: expected (n, 7) doubles");
        return NULL;
    }
    L->n = ns / 7;
    if (!(L->sc = doubles(bs, args[1], N_SCALARS, 0, "scalars", NULL)) ||
        !(L->obst = doubles(bs, args[2], -1, 0, "obstacles", &nq)))
        return NULL;
    if (nq % 3) {
        PyErr_SetString(PyExc_ValueError, "obstacles: expected (q, 3) doubles");
        return NULL;
    }
    L->q = nq / 3;
    L->off = L->hd = NULL;
    return s;
}

/* clearances(s, sc, obst, out[, geometry (n, 4): each robot's L1/2, h, r1, r2]) */
static PyObject *py_clearances(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    double *out;
    const double *s, *geom = NULL;
    if (nargs != 4 && !check_nargs(nargs, 5, "clearances"))
        goto fail;
    if (!(s = geometry_of(&bs, args, &L)) || !(out = doubles(&bs, args[3], 12, 1, "out", NULL)))
        goto fail;
    if (nargs == 5 && !(geom = doubles(&bs, args[4], 4 * L.n, 0, "geometry", NULL)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    clearances(s, &L, &w, -1, -1, geom, out);
    work_free(&w);
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

/* feasible(s, sc, obst) -> bool */
static PyObject *py_feasible(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Work w;
    double local[LOCAL_DOUBLES];
    const double *s;
    if (!check_nargs(nargs, 3, "feasible") || !(s = geometry_of(&bs, args, &L)))
        goto fail;
    if (!work_init(&w, L.n, L.q, 0, local))
        NOMEM();
    int ok = feasible(s, &L, &w, -1, -1);
    work_free(&w);
    release(&bs);
    return PyBool_FromLong(ok);
fail:
    release(&bs);
    return NULL;
}

/* ------------------------------------------------------------------ one agent's period */

/* The peer models' codes: agents/peer_models.py registers each model with its code and traits
 * and passes the code; a model's per-period work is its case in `agent_period`, the one body
 * both the agents' path (kernel.peer_period) and the fused lockstep run. */
enum { M_PREDICT, M_HOLD, M_COMPENSATE, M_INFLATE, M_EXTRAPOLATE, N_MODELS };

typedef struct {
    const Law *L;
    int model;
    Py_ssize_t me;
    double dt;
    long steps;
    const double *first;        /* (n, 7) the flock the agent knows at the oldest tick b */
    const double *rows;         /* (span + 1, n, 7) rows of the ticks b .. b + span, or NULL */
    const unsigned char *known; /* (span + 1, n): rows[m][j] is a true row, or NULL */
    long span;                  /* ticks to bring the flock forward (0: `first` is the view) */
    const double *age;          /* (n) how old each row of the view is, ticks */
    const Plant *plant;         /* the agent's robot's plant, or NULL (it moves as the model) */
    double *trail;              /* (span + 1, n, 7): the flock known at each tick, or NULL */
    const double *act;          /* (3) its robot's action over the period, or NULL */
    int act_add;                /* 1: act is added to its law's sigma (a residual); 0: act is
                                   its sigma, held over the period */
    /* scratch: view, x (n, 7), sg (n, 3), held (n, 3), add (n, 3), wide_obst (q, 3),
     * moving (n) */
    double *view, *x, *sg, *held, *add, *wide_obst;
    unsigned char *moving;
} Period;

/* run_rk4 as rk4_call runs it (own_row: a single mover integrates its own row only) under the
 * law `L`, with `held` sigma rows and `add` rows added to the law's (NULL: none); -2 out of
 * memory. */
static long law_rk4(const Law *L, const double *held, const double *add, const double *s0,
                    const unsigned char *moving, double dt, long steps, int check,
                    const Plant *pl, double *s, double *sg0, double *s_bad)
{
    Work w;
    double local[LOCAL_DOUBLES];
    if (!work_init(&w, L->n, L->q, 1, local))
        return -2;
    w.held = held;
    w.add = add;
    long bad = run_rk4(s0, L, &w, moving, single_mover(moving, L->n), dt, steps, check, pl, s,
                       sg0, s_bad);
    work_free(&w);
    return bad;
}

/* Row r dead-reckoned over `steps` RK4 steps of dt: the kinematics with zero accelerations (v,
 * omega1, omega2 held), each stage as run_rk4 computes a row whose sigma is held at 0. */
static void coast(double *r, double hl, double dt, long steps)
{
    double k[4][7] = {{0}}, t[7];
    double half = 0.5 * dt, sixth = dt / 6.0;
    for (long step = 0; step < steps; step++) {
        for (int st = 0; st < 4; st++) {
            const double *x = r;
            if (st > 0) {
                double h = st == 3 ? dt : half;
                for (int c = 0; c < 7; c++)
                    t[c] = r[c] + h * k[st - 1][c];
                x = t;
            }
            double th1 = x[2], c1 = cos(th1), s1 = sin(th1), v = x[4], w1 = x[5];
            k[st][0] = v * c1 - hl * w1 * s1;
            k[st][1] = v * s1 + hl * w1 * c1;
            k[st][2] = w1;
            k[st][3] = x[6];
        }
        for (int c = 0; c < 7; c++)
            r[c] = r[c] + sixth * (k[0][c] + 2.0 * k[1][c] + 2.0 * k[2][c] + k[3][c]);
    }
}

/* Agent p->me's period under its peer model: the flock brought forward from tick b over
 * p->span periods of the whole flock's closed loop (Stepper.period), the true rows it knows
 * set at every tick (the forwarding of compensate and inflate: Compensate.forward), then the
 * model's integration of the period with its barrier checks (its robot on its plant):
 * predict, compensate: every robot by the closed loop; hold: its own robot alone;
 * inflate: compensate's with the discs grown by what the stalest peer row can be off (v_max
 * times its age, at most a quarter of the closest robot-robot clearance; obstacles shrunk by
 * as much: Stepper.inflated); extrapolate: each peer dead-reckoned over its age, then over the
 * period at zero accelerations beside its own robot. Returns run_rk4's bad step; -2 out of
 * memory, -3 unknown model. */
static long agent_period(const Period *p, double *s, double *sg0, double *s_bad)
{
    const Law *L = p->L;
    Py_ssize_t n = L->n, len = 7 * n, me = p->me;
    double *view = p->view;
    memcpy(view, p->first, sizeof(double) * (size_t)len);
    memset(p->moving, 1, (size_t)n);
    for (long m = 0; p->known && m <= p->span; m++) {
        if (m > 0) {
            if (law_rk4(L, NULL, NULL, view, p->moving, p->dt, p->steps, 0, NULL, p->x, p->sg,
                        s_bad) < -1)
                return -2;
            memcpy(view, p->x, sizeof(double) * (size_t)len);
        }
        const unsigned char *kn = p->known + m * n;
        const double *rows = p->rows + m * len;
        for (Py_ssize_t j = 0; j < n; j++)
            if (kn[j])
                memcpy(view + 7 * j, rows + 7 * j, sizeof(double) * 7);
        if (p->trail)
            memcpy(p->trail + m * len, view, sizeof(double) * (size_t)len);
    }
    double oldest = 0.0; /* the age of the stalest peer row */
    for (Py_ssize_t j = 0; j < n; j++)
        if (j != me && p->age[j] > oldest)
            oldest = p->age[j];
    const Law *law = L;
    Law wide = *L;
    double wide_sc[N_SCALARS];
    const double *held = NULL;
    switch (p->model) {
    case M_PREDICT:
    case M_COMPENSATE:
        break;
    case M_HOLD:
        memset(p->moving, 0, (size_t)n);
        p->moving[me] = 1;
        break;
    case M_INFLATE:
        if (oldest > 0) {
            Work w;
            double local[LOCAL_DOUBLES], c[12];
            if (!work_init(&w, n, L->q, 0, local))
                return -2;
            clearances(view, L, &w, -1, -1, NULL, c);
            work_free(&w);
            double grow = L->sc[VMAX] * oldest * p->dt * (double)p->steps;
            double quarter = c[4] / 4;
            double margin = quarter < grow ? quarter : grow; /* Python's min(grow, quarter) */
            if (margin > 0) {
                memcpy(wide_sc, L->sc, sizeof wide_sc);
                wide_sc[R1] += margin;
                wide_sc[R2] += margin;
                memcpy(p->wide_obst, L->obst, sizeof(double) * 3 * (size_t)L->q);
                for (Py_ssize_t o = 0; o < L->q; o++)
                    p->wide_obst[3 * o + 2] -= margin;
                wide.sc = wide_sc;
                wide.obst = p->wide_obst;
                law = &wide;
            }
        }
        break;
    case M_EXTRAPOLATE:
        for (Py_ssize_t j = 0; j < n; j++) {
            double *h = p->held + 3 * j;
            h[0] = h[1] = h[2] = j == me ? NAN : 0.0;
            if (j != me && p->age[j] > 0)
                coast(view + 7 * j, L->sc[HALF_L1], p->dt, p->steps * (long)p->age[j]);
        }
        held = p->held;
        break;
    default:
        return -3;
    }
    /* its robot's action over the period (stepping.Action): added to its law's sigma, or held
     * as its sigma (in the held rows extrapolate has filled, else in NaN rows) */
    const double *add = NULL;
    if (p->act) {
        double *rows = p->act_add ? p->add : p->held;
        if (p->act_add || !held)
            for (Py_ssize_t x = 0; x < 3 * n; x++)
                rows[x] = NAN;
        memcpy(rows + 3 * me, p->act, sizeof(double) * 3);
        if (p->act_add)
            add = rows;
        else
            held = rows;
    }
    return law_rk4(law, held, add, view, p->moving, p->dt, p->steps, 1, p->plant, s, sg0, s_bad);
}

/* Scratch of `agent_period` for n robots and q obstacles in one block (free() it). */
static void *period_scratch(Period *p, Py_ssize_t n, Py_ssize_t q)
{
    size_t len = 7 * (size_t)n;
    double *mem = malloc(sizeof(double) * (2 * len + 9 * (size_t)n + 3 * (size_t)q + 1) +
                         (size_t)n);
    if (!mem)
        return NULL;
    p->view = mem;
    p->x = p->view + len;
    p->sg = p->x + len;
    p->held = p->sg + 3 * n;
    p->add = p->held + 3 * n;
    p->wide_obst = p->add + 3 * n;
    p->moving = (unsigned char *)(p->wide_obst + 3 * q + 1);
    return mem;
}

/* peer_period(first (n, 7), rows (span + 1, n, 7) or (0,), known (span + 1, n) bool or (0,),
 * age (n), sc, off, hd, obst, model, me, dt, steps, params (N_PLANT) or (0,), plant_state
 * (N_PSTATE), xi (steps, 3), trail (span + 1, n, 7) or (0,), s_out, sg_out, bad_out
 * [, action (3) or None, add]) -> bad: agent me's period under peer model `model`
 * (agent_period), its robot on its plant when params are given (as rk4_plant), its robot's
 * sigma over the period the action (held) or its law's plus the action (`add` true). */
static PyObject *py_peer_period(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Period p = {.L = &L};
    Plant pl;
    Py_ssize_t nrows, npar, ntrail;
    double *s, *sg0, *s_bad, *trail;
    const double *par;
    PyObject *act_obj = NULL, *act_add_obj = NULL;
    if (nargs == 21) { /* the optional action and its mode */
        act_add_obj = args[--nargs];
        act_obj = args[--nargs];
    }
    if (!check_nargs(nargs, 19, "peer_period") ||
        !(p.first = doubles(&bs, args[0], -1, 0, "first", &nrows)) || nrows % 7 || !nrows) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "first: expected (n, 7) doubles");
        goto fail;
    }
    Py_ssize_t n = nrows / 7, len = 7 * n;
    if (!(p.rows = doubles(&bs, args[1], -1, 0, "rows", &nrows)) || nrows % len ||
        !(p.known = bytes_of(&bs, args[2], nrows / 7, "known")) ||
        !(p.age = doubles(&bs, args[3], n, 0, "age", NULL)) ||
        !law_params(&bs, args + 4, n, &L)) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "rows: expected (span + 1, n, 7) doubles");
        goto fail;
    }
    p.span = nrows / len - 1;
    if (!nrows)
        p.rows = NULL, p.known = NULL, p.span = 0;
    p.model = (int)PyLong_AsLong(args[8]);
    p.me = PyLong_AsSsize_t(args[9]);
    p.dt = PyFloat_AsDouble(args[10]);
    p.steps = PyLong_AsLong(args[11]);
    if (PyErr_Occurred())
        goto fail;
    if (p.model < 0 || p.model >= N_MODELS || p.me < 0 || p.me >= n || p.steps < 0) {
        PyErr_SetString(PyExc_ValueError, "peer_period: bad model, robot or steps");
        goto fail;
    }
    if (!(par = doubles(&bs, args[12], -1, 0, "params", &npar)))
        goto fail;
    p.plant = NULL;
    if (npar) {
        pl.me = p.me;
        pl.par = par;
        if (npar != N_PLANT ||
            !(pl.st = doubles(&bs, args[13], N_PSTATE, 1, "plant_state", NULL)) ||
            !(pl.xi = doubles(&bs, args[14], 3 * p.steps, 0, "xi", NULL))) {
            if (!PyErr_Occurred())
                PyErr_Format(PyExc_ValueError, "params: expected (%d,) doubles or (0,)", N_PLANT);
            goto fail;
        }
        p.plant = &pl;
    }
    if (!(trail = doubles(&bs, args[15], -1, 1, "trail", &ntrail)) ||
        (ntrail && ntrail != nrows) ||
        !(s = doubles(&bs, args[16], len, 1, "s_out", NULL)) ||
        !(sg0 = doubles(&bs, args[17], 3 * n, 1, "sg_out", NULL)) ||
        !(s_bad = doubles(&bs, args[18], len, 1, "bad_out", NULL))) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "trail: expected the shape of rows");
        goto fail;
    }
    p.trail = ntrail ? trail : NULL;
    if (act_obj && act_obj != Py_None) {
        if (!(p.act = doubles(&bs, act_obj, 3, 0, "action", NULL)))
            goto fail;
        p.act_add = PyObject_IsTrue(act_add_obj);
        if (p.act_add < 0)
            goto fail;
    }
    void *mem = period_scratch(&p, n, L.q);
    if (!mem)
        NOMEM();
    long bad;
    Py_BEGIN_ALLOW_THREADS
    bad = agent_period(&p, s, sg0, s_bad);
    Py_END_ALLOW_THREADS
    free(mem);
    if (bad < -1)
        NOMEM();
    release(&bs);
    return PyLong_FromLong(bad);
fail:
    release(&bs);
    return NULL;
}

/* ------------------------------------------------------------------ an agent process's tick */

/* check_nargs, and args[at] a str: the run id, as UTF-8 in *run (*len bytes); 0 with the error
 * set otherwise. */
static int run_id_arg(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, Py_ssize_t at,
                      const char *name, const char **run, Py_ssize_t *len)
{
    if (!check_nargs(nargs, want, name))
        return 0;
    if (!PyUnicode_Check(args[at])) {
        PyErr_Format(PyExc_TypeError, "%s: run_id must be a str", name);
        return 0;
    }
    return (*run = PyUnicode_AsUTF8AndSize(args[at], len)) != NULL;
}

/* agent_tick(payload, run_id: str, tick: int, own (7), sc, off, hd, obst, model, me, dt, steps,
 * H, out (10)) -> bytes or None: the agent process's whole tick in one call on its ordinary
 * path (agents/node.py, Agent.fast_tick): the world's Tick `payload` read as codec.decode reads
 * it (parse_block_message, the checker of protocol/_wire.c), accepted only when it is the
 * lockstep Tick of the agent's own tick (>= 1) bundling the row of that tick (agents 0..n-1,
 * every state of that tick); the view PeerBuffer.view gives then (that row, its own row `own`;
 * every row current); its period by `agent_period` (the peer models' one body, ages 0); and,
 * when the period stayed inside the domain of L, the AgentState of tick + 1 encoded as
 * codec.encode encodes it (no report, no plant; peer_ticks all `tick`), with its state and
 * sigma in `out`. None for anything else: the caller takes the Python path, which decides
 * everything (drops, reports, faults), so this call can only make the tick cheaper, never
 * different (tests/test_agent_tick.py). */
static PyObject *py_agent_tick(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Period p = {.L = &L};
    Py_buffer pay;
    const char *run;
    Py_ssize_t run_len;
    if (!run_id_arg(args, nargs, 15, 1, "agent_tick", &run, &run_len))
        return NULL;
    long long expect = PyLong_AsLongLong(args[2]);
    p.model = (int)PyLong_AsLong(args[8]);
    p.me = PyLong_AsSsize_t(args[9]);
    p.dt = PyFloat_AsDouble(args[10]);
    p.steps = PyLong_AsLong(args[11]);
    double H = PyFloat_AsDouble(args[12]);
    Py_ssize_t n = PyLong_AsSsize_t(args[13]);
    if (PyErr_Occurred())
        return NULL;
    if (n < 1 || p.model < 0 || p.model >= N_MODELS || p.me < 0 || p.me >= n || p.steps < 0) {
        PyErr_SetString(PyExc_ValueError, "agent_tick: bad n, model, robot or steps");
        return NULL;
    }
    const double *own;
    double *out;
    if (!(own = doubles(&bs, args[3], 7, 0, "own", NULL)) || !law_params(&bs, args + 4, n, &L) ||
        !(out = doubles(&bs, args[14], 10, 1, "out", NULL))) {
        release(&bs);
        return NULL;
    }
    if (PyObject_GetBuffer(args[0], &pay, PyBUF_SIMPLE) < 0) {
        release(&bs);
        return NULL;
    }
    Py_ssize_t len = 7 * n;
    BlockFields b;
    int ok = parse_block_message(pay.buf, pay.len, "tick", 6, 0, run, run_len, n, &b);
    long long tick = b.tick;
    ok = ok && tick == expect && tick >= 1 && b.m == n;
    for (Py_ssize_t j = 0; ok && j < n; j++)
        ok = i4(b.ticks, j) == tick;
    PyObject *result = NULL;
    if (!ok) {
        PyBuffer_Release(&pay);
        release(&bs);
        return Py_NewRef(Py_None);
    }
    /* scratch: first (n, 7), age (n), s, s_bad (n, 7), sg0 (n, 3), then agent_period's */
    double *mem = malloc(sizeof(double) * (size_t)(3 * len + n + 3 * n));
    void *scratch = mem ? period_scratch(&p, n, L.q) : NULL;
    if (!scratch) {
        free(mem);
        PyBuffer_Release(&pay);
        NOMEM();
    }
    double *first = mem, *age = first + len, *s = age + n, *s_bad = s + len, *sg0 = s_bad + len;
    memcpy(first, b.floats[1], sizeof(double) * (size_t)len); /* the row: little-endian hosts */
    memcpy(first + 7 * p.me, own, sizeof(double) * 7);
    for (Py_ssize_t j = 0; j < n; j++)
        age[j] = 0.0;
    p.first = first;
    p.rows = NULL;
    p.known = NULL;
    p.span = 0;
    p.age = age;
    p.plant = NULL;
    p.trail = NULL;
    p.act = NULL;
    p.act_add = 0;
    PyBuffer_Release(&pay);
    long bad = agent_period(&p, s, sg0, s_bad);
    free(scratch);
    if (bad < -1) {
        free(mem);
        NOMEM();
    }
    if (bad == -1) { /* inside the domain of L: no report, the AgentState as codec.encode's */
        long long next = (long long)tick + 1;
        Py_ssize_t size = 64 + run_len + 56 + 24 + 4 * n + 128;
        result = PyBytes_FromStringAndSize(NULL, size);
        if (result) {
            unsigned char *b = (unsigned char *)PyBytes_AS_STRING(result);
            Writer w = {b, b + size};
            int32_t *pt = (int32_t *)(s_bad); /* s_bad is free again: the peer ticks */
            for (Py_ssize_t j = 0; j < n; j++)
                pt[j] = (int32_t)tick;
            int wrote = write_head(&w, 10, "agent_state", run, run_len) &&
                        write_key(&w, "agent") && write_int(&w, p.me) &&
                        write_key(&w, "tick") && write_int(&w, next) &&
                        write_key(&w, "t") && write_float(&w, (double)next * H) &&
                        write_key(&w, "state") && write_bin(&w, s + 7 * p.me, 56) &&
                        write_key(&w, "sigma") && write_bin(&w, sg0 + 3 * p.me, 24) &&
                        write_key(&w, "peer_ticks") && write_bin(&w, pt, 4 * n) &&
                        write_key(&w, "report") && put_bytes(&w, "\x90", 1);
            if (!wrote || _PyBytes_Resize(&result, (Py_ssize_t)(w.p - b)) < 0) {
                Py_CLEAR(result);
                if (!PyErr_Occurred())
                    PyErr_SetString(PyExc_RuntimeError, "agent_tick: the AgentState overflowed");
            } else {
                memcpy(out, s + 7 * p.me, sizeof(double) * 7);
                memcpy(out + 7, sg0 + 3 * p.me, sizeof(double) * 3);
            }
        }
    } else {
        result = Py_NewRef(Py_None); /* a report to make: the Python path makes it */
    }
    free(mem);
    release(&bs);
    return result;
}

/* ------------------------------------------------------------------ the fused lockstep */

/* The in-process run over deterministic links, compiled (experiment/fastpath.py): Agent +
 * PeerBuffer + the peer models when every link delays every message by the same D whole ticks
 * and loses none (robot plants: see below). Agent i's view at tick k is the logged row
 * max(k - D, 0) = b with its own row of tick k; under a model that forwards (`forwards`, a
 * trait of agents/peer_models.py) the flock it knows at tick b is row b, whole, and at every
 * later tick its own true row (Compensate.forward under a constant delay). Each agent's period
 * is `agent_period`, the routine the agents' kernel.peer_period runs, on those very inputs;
 * the world's clearances, L and P are the bindings' own routines. Pinned bitwise to the
 * agents' path by tests/test_fastpath.py and tests/test_peer_models.py.
 *
 * `exact` (the model's trait: every current view integrates the true flock): at a tick whose
 * views are all current, one integration is every agent's (the CentralFlock shortcut) and P is
 * 0 (Lockstep.exact). With a plant (robots that do not move as the model, no pose noise): agent
 * i's period follows its plant (params and state of plant.OwnPlant, this period's standard
 * normals from the chunk's xi), so no two agents share a step even at delay 0; each agent's
 * actuator output and disturbance at the period's start go to plant_out, P is measured with
 * them (Row.accel) and each robot's true L1/2, and the clearances in the true geometry when the
 * lengths differ (world.lockstep.Lockstep). */
typedef struct {
    const Law *L;
    double *hist, *sig, *lyap, *clr, *pw, *bad_step, *bad_state;
    int model, forwards, exact;
    long D, steps;
    double dt;
    const double *conv; /* target x, y, radius (with slack), rest speed */
    double *view, *s, *sg0, *s_bad, *acc, *age;
    const double *hl;   /* (n) each robot's true L1/2 (nominal without length errors) */
    unsigned char *all, *known;
    Period p;           /* agent_period's scratch */
    /* the plant (ppar NULL: none): params (n, N_PLANT), state (n, N_PSTATE, in/out), this
     * chunk's standard normals xi (n, k_end - k0, steps, 3) from row k0, plant_out (T+1, n, 6),
     * geom (n, 4) the true geometry of the world's clearances (NULL: nominal) */
    const double *ppar, *xi, *geom;
    double *pst, *pout;
    long k0, span;
} Fused;

/* The world's take() of a new row Sn, compiled (fused_tick, batch_step): its clearances `clr`
 * (12, in the true geometry `geom`, or NULL: nominal) and L, and P over the period from Sk: 0
 * when `exact` (Lockstep.exact), else measured with the accelerations the robots had (Row.accel:
 * sigma, or with a plant `pout` (n, 6) its actuator output + disturbance, summed into the
 * scratch `acc` (n, 3)) and each robot's true L1/2 `hl`. Returns whether the row needs Python
 * (rules.check_tick): a report (`any_bad`), a state outside the domain of L or not finite, or
 * perhaps converged (conv: the leader's target x, y, its radius with slack, the rest speed);
 * -1 out of memory. */
static int world_row(const Law *L, const double *Sk, const double *Sn, const double *sigma,
                     const double *pout, const double *geom, const double *hl, int exact,
                     const double *conv, int any_bad, double *acc, double *clr, double *lyap,
                     double *pw)
{
    Py_ssize_t n = L->n, len = 7 * n;
    Work w;
    double local[LOCAL_DOUBLES];
    if (!work_init(&w, n, L->q, 0, local))
        return -1;
    clearances(Sn, L, &w, -1, -1, geom, clr);
    work_free(&w);
    if (!work_init(&w, n, L->q, 0, local))
        return -1;
    *lyap = lyapunov(Sn, L, &w);
    work_free(&w);
    if (exact)
        *pw = 0.0;
    else {
        const double *a = sigma;
        if (pout) {
            for (Py_ssize_t i = 0; i < n; i++)
                for (int c = 0; c < 3; c++)
                    acc[3 * i + c] = pout[6 * i + c] + pout[6 * i + 3 + c];
            a = acc;
        }
        if (!work_init(&w, n, L->q, 0, local))
            return -1;
        *pw = power_at(Sk, L, &w, a, hl);
        work_free(&w);
    }
    int finite = 1, rest = 1;
    for (Py_ssize_t x = 0; x < len; x++)
        finite &= isfinite(Sn[x]) != 0;
    for (Py_ssize_t i = 0; i < n; i++)
        for (int c = 4; c < 7; c++)
            rest &= fabs(S(Sn, i, c)) < conv[3];
    int inside = clr[0] > 0.0 && clr[4] > 0.0 && clr[9] > 0.0;
    int near = rest && hypot(Sn[0] - conv[0], Sn[1] - conv[1]) <= conv[2];
    return any_bad || !finite || !inside || near;
}

/* Row k + 1 from the rows up to k; 0, or -1 out of memory. */
static int fused_tick(Fused *f, long k, int *stop)
{
    const Law *L = f->L;
    Py_ssize_t n = L->n, len = 7 * n;
    const double *Sk = f->hist + k * len;
    double *Sn = f->hist + (k + 1) * len, *sig = f->sig + k * 3 * n;
    long base = k - f->D < 0 ? 0 : k - f->D;
    const double *Sb = f->hist + base * len;
    int any_bad = 0;
    if (base == k && f->exact && !f->ppar) {
        /* every view is row k: one integration is every agent's (the CentralFlock shortcut) */
        long bad = law_rk4(L, NULL, NULL, Sk, f->all, f->dt, f->steps, 1, NULL, Sn, sig, f->s_bad);
        if (bad < -1)
            return -1;
        for (Py_ssize_t i = 0; i < n; i++) {
            f->bad_step[i] = (double)bad;
            if (bad >= 0)
                memcpy(f->bad_state + i * len, f->s_bad, sizeof(double) * (size_t)len);
        }
        any_bad = bad >= 0;
    } else
        for (Py_ssize_t i = 0; i < n; i++) {
            Period *p = &f->p;
            p->me = i;
            for (Py_ssize_t j = 0; j < n; j++)
                f->age[j] = j == i ? 0.0 : (double)(k - base);
            p->age = f->age;
            if (f->forwards) { /* row b whole, then its own true row at every tick to k */
                p->first = Sb;
                p->rows = Sb;
                p->span = k - base;
                memset(f->known, 0, (size_t)((p->span + 1) * n));
                memset(f->known, 1, (size_t)n);
                for (long m = 1; m <= p->span; m++)
                    f->known[m * n + i] = 1;
                p->known = f->known;
            } else { /* PeerBuffer.view: row b with its own row of tick k */
                memcpy(f->view, Sb, sizeof(double) * (size_t)len);
                memcpy(f->view + 7 * i, Sk + 7 * i, sizeof(double) * 7);
                p->first = f->view;
                p->rows = NULL;
                p->known = NULL;
                p->span = 0;
            }
            Plant pl;
            p->plant = NULL;
            if (f->ppar) { /* agent i's OwnPlant: one period of its normals (Stepper._run) */
                pl.me = i;
                pl.par = f->ppar + N_PLANT * i;
                pl.st = f->pst + N_PSTATE * i;
                pl.xi = f->xi + ((i * f->span + (k - f->k0)) * f->steps) * 3;
                p->plant = &pl;
            }
            long bad = agent_period(p, f->s, f->sg0, f->s_bad);
            if (bad < -1)
                return -1;
            if (p->plant) /* AgentState.plant: OwnPlant.started */
                memcpy(f->pout + (k * n + i) * 6, pl.st + S_ACT0, sizeof(double) * 6);
            memcpy(Sn + 7 * i, f->s + 7 * i, sizeof(double) * 7);
            memcpy(sig + 3 * i, f->sg0 + 3 * i, sizeof(double) * 3);
            f->bad_step[i] = (double)bad;
            if (bad >= 0) {
                memcpy(f->bad_state + i * len, f->s_bad, sizeof(double) * (size_t)len);
                any_bad = 1;
            }
        }
    int st = world_row(L, Sk, Sn, sig, f->ppar ? f->pout + k * n * 6 : NULL, f->geom, f->hl,
                       !f->ppar && f->exact && base == k, f->conv, any_bad, f->acc,
                       f->clr + (k + 1) * 12, f->lyap + k + 1, f->pw + k);
    if (st < 0)
        return -1;
    *stop = st;
    return 0;
}

/* ------------------------------------------------------------------ the world process's tick */

/* world_state(payload, run_id: str, n, H, tick, index, states (n, 7), sigmas (n, 3),
 * peer (n, n) int32, have (n) bool) -> 1 stored, 2 a repeat, 3 a state of an older tick
 * (nothing to do for either), 0 the Python path's: the world's ordinary handling of agent
 * `index`'s AgentState for the row `tick` it collects (world/fastlane.py): read as
 * codec.decode reads it (parse_state, the checker of protocol/_wire.c), agent `index` (the
 * key's), of that tick, at t = tick * H exactly (the referee's time check), with no plant and
 * no report; its state, sigma and peer ticks stored in row `index`. A repeat of a state
 * already stored is what the Assembler does with it: it keeps the first. */
static PyObject *py_world_state(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Py_buffer pay;
    const char *run;
    Py_ssize_t run_len;
    if (!run_id_arg(args, nargs, 10, 1, "world_state", &run, &run_len))
        return NULL;
    Py_ssize_t n = PyLong_AsSsize_t(args[2]);
    double H = PyFloat_AsDouble(args[3]);
    long long tick = PyLong_AsLongLong(args[4]);
    Py_ssize_t index = PyLong_AsSsize_t(args[5]);
    if (PyErr_Occurred())
        return NULL;
    if (n < 1 || index < 0 || index >= n) {
        PyErr_SetString(PyExc_ValueError, "world_state: bad n or index");
        return NULL;
    }
    double *states, *sigmas;
    int32_t *peer;
    unsigned char *have;
    if (!(states = doubles(&bs, args[6], 7 * n, 1, "states", NULL)) ||
        !(sigmas = doubles(&bs, args[7], 3 * n, 1, "sigmas", NULL)) ||
        !(peer = int32s(&bs, args[8], n * n, 1, "peer")) ||
        !(have = bytes_of(&bs, args[9], n, "have"))) {
        release(&bs);
        return NULL;
    }
    if (PyObject_GetBuffer(args[0], &pay, PyBUF_SIMPLE) < 0) {
        release(&bs);
        return NULL;
    }
    StateFields f;
    int parsed = parse_state(pay.buf, pay.len, run, run_len, n, &f) && f.agent == index;
    int ok = parsed && f.tick == tick && f.t == (double)tick * H && !f.plant;
    long got = 0;
    if (parsed && f.tick < tick)
        got = 3; /* an old state: the Assembler ignores it, the referee does not judge it */
    else if (ok && have[index])
        got = 2;
    else if (ok) {
        memcpy(states + 7 * index, f.state, 56);
        memcpy(sigmas + 3 * index, f.sigma, 24);
        memcpy(peer + n * index, f.peer_ticks, 4 * (size_t)n);
        have[index] = 1;
        got = 1;
    }
    PyBuffer_Release(&pay);
    release(&bs);
    return PyLong_FromLong(got);
}

static void referee_hitch(Py_ssize_t n, const double *s, const double *half_l1, double *h);
static void referee_motion(Py_ssize_t n, const double *before, const double *hb,
                           const double *after, const double *half_l1, double *ha, double *m);

/* hitch(state (n, 7), half_l1 (n), out (2, n)): the referee's hitches (referee_hitch). */
static PyObject *py_hitch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Py_ssize_t ns;
    const double *st, *hl;
    double *out;
    if (!check_nargs(nargs, 3, "hitch") || !(st = doubles(&bs, args[0], -1, 0, "state", &ns)) ||
        ns % 7 || !(hl = doubles(&bs, args[1], ns / 7, 0, "half_l1", NULL)) ||
        !(out = doubles(&bs, args[2], 2 * (ns / 7), 1, "out", NULL))) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "hitch: expected (n, 7) doubles");
        release(&bs);
        return NULL;
    }
    referee_hitch(ns / 7, st, hl, out);
    release(&bs);
    Py_RETURN_NONE;
}

/* motion(before (n, 7), hitches of before (2, n), after (n, 7), half_l1 (n), hitches of after
 * out (2, n), motion out (n, 6)): the referee's motion of each robot (referee_motion). */
static PyObject *py_motion(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Py_ssize_t ns;
    const double *before, *hb, *after, *hl;
    double *ha, *m;
    if (!check_nargs(nargs, 6, "motion") ||
        !(after = doubles(&bs, args[2], -1, 0, "after", &ns)) || ns % 7 || !ns) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "motion: expected (n, 7) doubles");
        release(&bs);
        return NULL;
    }
    Py_ssize_t n = ns / 7;
    if (!(before = doubles(&bs, args[0], 7 * n, 0, "before", NULL)) ||
        !(hb = doubles(&bs, args[1], 2 * n, 0, "hitches", NULL)) ||
        !(hl = doubles(&bs, args[3], n, 0, "half_l1", NULL)) ||
        !(ha = doubles(&bs, args[4], 2 * n, 1, "hitches_out", NULL)) ||
        !(m = doubles(&bs, args[5], 6 * n, 1, "motion_out", NULL))) {
        release(&bs);
        return NULL;
    }
    referee_motion(n, before, hb, after, hl, ha, m);
    release(&bs);
    Py_RETURN_NONE;
}

/* The block of a row's states as codec.encode writes a StateBlock: agents 0..n-1, every tick
 * `tick`, every t `t`, the states and the sigmas. */
static int write_row_block(Writer *w, Py_ssize_t n, int32_t tick, double t, const double *states,
                           const double *sigmas, unsigned char *scratch)
{
    int ok = write_map(w, 5) && write_key(w, "agent");
    int32_t *ints = (int32_t *)scratch;
    double *ts = (double *)scratch;
    for (Py_ssize_t j = 0; j < n; j++)
        ints[j] = (int32_t)j;
    ok = ok && write_bin(w, ints, 4 * n) && write_key(w, "tick");
    for (Py_ssize_t j = 0; j < n; j++)
        ints[j] = tick;
    ok = ok && write_bin(w, ints, 4 * n) && write_key(w, "t");
    for (Py_ssize_t j = 0; j < n; j++)
        ts[j] = t;
    return ok && write_bin(w, ts, 8 * n) && write_key(w, "state") &&
           write_bin(w, states, 56 * n) && write_key(w, "sigma") && write_bin(w, sigmas, 24 * n);
}

/* The referee's hitches (world/referee.py `hitch`: each tractor's rear axle centre, x row then
 * y row, (2, n)), its motion (`motion`) and its judgement of a row (Referee.take), the one
 * body of all three: from the last accepted one
 * `before` with its hitches `hb` (2, n) to `after`, each robot's true L1/2 `half_l1`: the
 * motion of each robot in the referee's six quantities (`motion`: hitch displacement, |dθ2|,
 * |dθ1|, the rises of |v|, |ω1|, |ω2|), 0 if one is beyond `allowed` (n, 6) (the Python path
 * then names it), else 1 with `worst` (6) raised to each quantity's largest motion times its
 * `scale` (n, 6) and the new hitches in `ha` (2, n). The same operations as numpy's (libm's
 * cos, sin and hypot; no contraction), so the same bits. */
static void referee_hitch(Py_ssize_t n, const double *s, const double *half_l1, double *h)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        h[i] = s[7 * i] - half_l1[i] * cos(s[7 * i + 2]);
        h[n + i] = s[7 * i + 1] - half_l1[i] * sin(s[7 * i + 2]);
    }
}

static void referee_motion(Py_ssize_t n, const double *before, const double *hb,
                           const double *after, const double *half_l1, double *ha, double *m)
{
    referee_hitch(n, after, half_l1, ha);
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *b = before + 7 * i, *a = after + 7 * i;
        double *mi = m + 6 * i;
        mi[0] = hypot(ha[i] - hb[i], ha[n + i] - hb[n + i]);
        mi[1] = fabs(a[3] - b[3]);
        mi[2] = fabs(a[2] - b[2]);
        for (int c = 0; c < 3; c++) {
            double r = a[4 + c], was = b[4 + c];
            mi[3 + c] = fabs(r) - fabs(was) * (double)(r * was > 0);
        }
    }
}

static int referee_row(Py_ssize_t n, const double *before, const double *hb, const double *after,
                       const double *half_l1, const double *allowed, const double *scale,
                       double *worst, double *ha, double *m)
{
    referee_motion(n, before, hb, after, half_l1, ha, m);
    for (Py_ssize_t x = 0; x < 6 * n; x++)
        if (m[x] > allowed[x])
            return 0;
    for (int q = 0; q < 6; q++) {
        double top = m[q] * scale[q];
        for (Py_ssize_t i = 1; i < n; i++) {
            double v = m[6 * i + q] * scale[6 * i + q];
            top = v > top || isnan(v) ? v : top; /* numpy's max: the first NaN wins */
            if (isnan(top))
                break;
        }
        worst[q] = fmax(worst[q], top);
    }
    return 1;
}

/* world_tick(tick, before (n, 7), states (n, 7), sigmas (n, 3), peer (n, n) int32, sc, off, hd,
 * obst, hl (n), exact_when_current, lbcs, conv (4), last_tick, run_id, H, clr (12), out (2),
 * age (n) int64, hitches (2, n), allowed (n, 6), scale (n, 6), worst (6), new_hitches (2, n))
 * -> (Row bytes, Tick bytes) or None: the world's take of the complete row `tick` on its
 * ordinary path (world/fastlane.py): each agent's peer age, whether its views were exact
 * (Lockstep.exact), the clearances, L and P by `world_row` (the fused lockstep's own), and when
 * the stop rules cannot end the run at this row (world_row needs no Python, tick < last_tick)
 * and the referee believes it (`referee_row`, from the last accepted row `before` and its
 * hitches; its worst ratios raised in `worst`, the row's hitches in `new_hitches`), the Row
 * message of the row and the Tick announcing it, encoded as codec.encode encodes them; L and P
 * in `out`. None (with `worst` untouched): the Python path decides. */
static PyObject *py_world_tick(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    const char *run;
    Py_ssize_t run_len;
    if (!run_id_arg(args, nargs, 24, 14, "world_tick", &run, &run_len))
        return NULL;
    long long tick = PyLong_AsLongLong(args[0]);
    int exact_trait = PyObject_IsTrue(args[10]), lbcs = PyObject_IsTrue(args[11]);
    long long last = PyLong_AsLongLong(args[13]);
    double H = PyFloat_AsDouble(args[15]);
    if (PyErr_Occurred() || exact_trait < 0 || lbcs < 0)
        return NULL;
    Py_ssize_t ns;
    const double *before, *states, *sigmas, *hl, *conv;
    double *clr, *out;
    const int32_t *peer;
    int64_t *age;
    if (!(states = doubles(&bs, args[2], -1, 0, "states", &ns)) || ns % 7 || !ns) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "states: expected (n, 7) doubles");
        release(&bs);
        return NULL;
    }
    Py_ssize_t n = ns / 7;
    if (!(before = doubles(&bs, args[1], 7 * n, 0, "before", NULL)) ||
        !(sigmas = doubles(&bs, args[3], 3 * n, 0, "sigmas", NULL)) ||
        !(peer = int32s(&bs, args[4], n * n, 0, "peer")) || !law_params(&bs, args + 5, n, &L) ||
        !(hl = doubles(&bs, args[9], n, 0, "hl", NULL)) ||
        !(conv = doubles(&bs, args[12], 4, 0, "conv", NULL)) ||
        !(clr = doubles(&bs, args[16], 12, 1, "clr", NULL)) ||
        !(out = doubles(&bs, args[17], 2, 1, "out", NULL)) ||
        !(age = int64s(&bs, args[18], n, 1, "age"))) {
        release(&bs);
        return NULL;
    }
    const double *hb, *allowed, *scale;
    double *worst, *ha;
    if (!(hb = doubles(&bs, args[19], 2 * n, 0, "hitches", NULL)) ||
        !(allowed = doubles(&bs, args[20], 6 * n, 0, "allowed", NULL)) ||
        !(scale = doubles(&bs, args[21], 6 * n, 0, "scale", NULL)) ||
        !(worst = doubles(&bs, args[22], 6, 1, "worst", NULL)) ||
        !(ha = doubles(&bs, args[23], 2 * n, 1, "new_hitches", NULL))) {
        release(&bs);
        return NULL;
    }
    /* each agent's largest peer age (row_of_block) and whether every view was current */
    int current = 1;
    for (Py_ssize_t i = 0; i < n; i++) {
        int32_t oldest = peer[n * i];
        for (Py_ssize_t j = 1; j < n; j++)
            oldest = peer[n * i + j] < oldest ? peer[n * i + j] : oldest;
        int64_t a = (int64_t)(tick - 1) - oldest;
        age[i] = a > 0 ? a : 0;
        current &= age[i] == 0;
    }
    double *acc = malloc(sizeof(double) * 9 * (size_t)n);
    if (!acc)
        NOMEM();
    int exact = exact_trait && current && lbcs; /* P is 0 by construction (Lockstep.power) */
    int st = world_row(&L, before, states, sigmas, NULL, NULL, hl, exact, conv, 0, acc, clr,
                       &out[0], &out[1]);
    if (st < 0) {
        free(acc);
        NOMEM();
    }
    /* the stop rules may end the run here, or the referee doubts the row: Python decides */
    int ordinary = !st && tick < last &&
                   referee_row(n, before, hb, states, hl, allowed, scale, worst, ha, acc);
    free(acc);
    PyObject *result = NULL;
    if (!ordinary) {
        release(&bs);
        return Py_NewRef(Py_None);
    }
    Py_ssize_t size = 2 * (96 + run_len + n * (4 + 4 + 8 + 56 + 24)) + 4 * n + 64;
    unsigned char *scratch = malloc(8 * (size_t)n);
    PyObject *row = PyBytes_FromStringAndSize(NULL, size);
    PyObject *tk = PyBytes_FromStringAndSize(NULL, size);
    if (scratch && row && tk) {
        double t = (double)tick * H;
        unsigned char *b = (unsigned char *)PyBytes_AS_STRING(row);
        Writer w = {b, b + size};
        int ok = write_head(&w, 7, "row", run, run_len) && write_key(&w, "tick") &&
                 write_int(&w, tick) && write_key(&w, "t") && write_float(&w, t) &&
                 write_key(&w, "states") &&
                 write_row_block(&w, n, (int32_t)tick, t, states, sigmas, scratch) &&
                 write_key(&w, "peer_age");
        int32_t *a4 = (int32_t *)scratch;
        for (Py_ssize_t i = 0; ok && i < n; i++)
            a4[i] = (int32_t)age[i];
        ok = ok && write_bin(&w, a4, 4 * n);
        Py_ssize_t row_len = (Py_ssize_t)(w.p - b);
        unsigned char *c = (unsigned char *)PyBytes_AS_STRING(tk);
        Writer v = {c, c + size};
        ok = ok && write_head(&v, 6, "tick", run, run_len) && write_key(&v, "tick") &&
             write_int(&v, tick) && write_key(&v, "t") && write_float(&v, t) &&
             write_key(&v, "states") &&
             write_row_block(&v, n, (int32_t)tick, t, states, sigmas, scratch);
        if (ok && _PyBytes_Resize(&row, row_len) == 0 &&
            _PyBytes_Resize(&tk, (Py_ssize_t)(v.p - c)) == 0)
            result = Py_BuildValue("(NN)", row, tk), row = tk = NULL;
        else if (!PyErr_Occurred())
            PyErr_SetString(PyExc_RuntimeError, "world_tick: a message overflowed");
    } else if (!PyErr_Occurred())
        PyErr_NoMemory();
    Py_XDECREF(row);
    Py_XDECREF(tk);
    free(scratch);
    release(&bs);
    return result;
}

/* lockstep(hist (T+1, n, 7) in/out, sig (T+1, n, 3), lyap (T+1), clr (T+1, 12), pw (T+1),
 * bad_step (n), bad_state (n, n, 7), sc, off, hd, obst, model, D, dt, steps, k0, k_end,
 * conv (4), params (n, N_PLANT) or (0,), pstate (n, N_PSTATE), xi (n, k_end - k0, steps, 3),
 * plant_out (T+1, n, 6), geom (n, 4) or (0,), hl (n), forwards, exact) -> k: rows k0 + 1 .. k of hist (and
 * sig, pw, plant_out of their periods, lyap, clr of the rows) computed from rows 0 .. k0; k is
 * k_end or the first row that needs rules.check_tick (bad_step / bad_state: each agent's last
 * step, as kernel.rk4 returns them). Without a plant (params empty) pstate, xi and plant_out
 * are not read. `model`, `forwards`, `exact`: the peer model's code and traits
 * (agents/peer_models.py). */
static PyObject *py_lockstep(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Law L;
    Fused f = {.L = &L};
    Py_ssize_t T1, n;
    Py_ssize_t npar, ngeom;
    if (!check_nargs(nargs, 26, "lockstep") ||
        !(f.lyap = doubles(&bs, args[2], -1, 1, "lyap", &T1)) ||
        !(f.bad_step = doubles(&bs, args[5], -1, 1, "bad_step", &n)) || n == 0 ||
        !(f.hist = doubles(&bs, args[0], T1 * 7 * n, 1, "hist", NULL)) ||
        !(f.sig = doubles(&bs, args[1], T1 * 3 * n, 1, "sig", NULL)) ||
        !(f.clr = doubles(&bs, args[3], T1 * 12, 1, "clr", NULL)) ||
        !(f.pw = doubles(&bs, args[4], T1, 1, "pw", NULL)) ||
        !(f.bad_state = doubles(&bs, args[6], n * n * 7, 1, "bad_state", NULL)) ||
        !law_params(&bs, args + 7, n, &L) ||
        !(f.conv = doubles(&bs, args[17], 4, 0, "conv", NULL)) ||
        !(f.ppar = doubles(&bs, args[18], -1, 0, "params", &npar)) ||
        !(f.geom = doubles(&bs, args[22], -1, 0, "geometry", &ngeom)) ||
        !(f.hl = doubles(&bs, args[23], n, 0, "half_l1", NULL))) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "lockstep: no robots");
        goto fail;
    }
    f.model = (int)PyLong_AsLong(args[11]);
    f.forwards = PyObject_IsTrue(args[24]);
    f.exact = PyObject_IsTrue(args[25]);
    f.D = PyLong_AsLong(args[12]);
    f.dt = PyFloat_AsDouble(args[13]);
    f.steps = PyLong_AsLong(args[14]);
    long k0 = PyLong_AsLong(args[15]), k_end = PyLong_AsLong(args[16]);
    if (PyErr_Occurred() || f.forwards < 0 || f.exact < 0)
        goto fail;
    if (f.model < 0 || f.model >= N_MODELS || f.D < 0 || f.steps < 0 || k0 < 0 ||
        k_end <= k0 || k_end >= T1) {
        PyErr_SetString(PyExc_ValueError, "lockstep: bad model, delay, steps or tick range");
        goto fail;
    }
    if ((npar != 0 && npar != N_PLANT * n) || (ngeom != 0 && ngeom != 4 * n)) {
        PyErr_Format(PyExc_ValueError, "lockstep: params (n, %d) or (0,), geometry (n, 4) or (0,)",
                     N_PLANT);
        goto fail;
    }
    f.k0 = k0;
    f.span = k_end - k0;
    if (ngeom == 0)
        f.geom = NULL;
    if (npar == 0)
        f.ppar = NULL;
    else if (!(f.pst = doubles(&bs, args[19], N_PSTATE * n, 1, "plant_state", NULL)) ||
             !(f.xi = doubles(&bs, args[20], n * f.span * f.steps * 3, 0, "xi", NULL)) ||
             !(f.pout = doubles(&bs, args[21], T1 * n * 6, 1, "plant_out", NULL)))
        goto fail;
    Py_ssize_t len = 7 * n;
    size_t known = (size_t)(f.D + 1) * (size_t)n;
    double *mem = malloc(sizeof(double) * (size_t)(3 * len + 7 * n) + (size_t)n + known);
    void *scratch = period_scratch(&f.p, n, L.q);
    if (!mem || !scratch) {
        free(mem);
        free(scratch);
        NOMEM();
    }
    f.view = mem;
    f.s = f.view + len;
    f.s_bad = f.s + len;
    f.sg0 = f.s_bad + len;
    f.acc = f.sg0 + 3 * n;
    f.age = f.acc + 3 * n;
    f.all = (unsigned char *)(f.age + n);
    f.known = f.all + n;
    memset(f.all, 1, (size_t)n);
    f.p.L = &L;
    f.p.model = f.model;
    f.p.dt = f.dt;
    f.p.steps = f.steps;
    f.p.trail = NULL;
    f.p.act = NULL;
    f.p.act_add = 0;
    long k = k0;
    int err = 0, stop = 0;
    Py_BEGIN_ALLOW_THREADS
    while (k < k_end && !stop) {
        if (fused_tick(&f, k, &stop) < 0) {
            err = 1;
            break;
        }
        k++;
    }
    Py_END_ALLOW_THREADS
    free(mem);
    free(scratch);
    if (err)
        NOMEM();
    release(&bs);
    return PyLong_FromLong(k);
fail:
    release(&bs);
    return NULL;
}

/* ------------------------------------------------------------------ the batched flocks */

/* K independent in-process flocks of one shape, one call per tick for all (agents/batch.py):
 * the generalization of the fused lockstep to random links. Per env: a ring of its R most
 * recent true rows (hist (K, R, n, 7), row m at m % R), every directed link's parameters
 * (LK_* below, [e][src][dst]) and its seed; per agent the PeerBuffer's rows and ticks (rows
 * (K, n, n, 7), used (K, n, n) int64: agent i's row of peer j). `batch_views` is
 * PeerBuffer.view at each env's tick; `batch_step` is each agent's period by `agent_period`
 * (its view, its action, its robot's plant) and the world's numbers of the new row, as
 * fused_tick computes them. Pinned bitwise to the agents by tests/test_batch.py. */
enum {
    LK_DELAY, LK_JITTER, LK_DROP, LK_BURST, LK_TO_BAD, LK_TO_GOOD, LK_LOSS_GOOD, LK_LOSS_BAD,
    LK_P_BAD, LK_RANGE, LK_RANGE_EXP, N_LINK
};
enum { ST_DROP = 1, ST_JITTER = 2, ST_BURST = 3, ST_BURST_LOSS = 4, ST_RANGE = 5 };

static uint64_t splitmix64(uint64_t x)
{
    x += 0x9E3779B97F4A7C15ULL;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ULL;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBULL;
    return x ^ (x >> 31);
}

/* delay.uniform: a reproducible uniform number in [0, 1) for one (stream, link, tick). */
static double link_uniform(uint64_t seed, long stream, long src, long dst, long tick)
{
    uint64_t x = splitmix64(seed);
    x = splitmix64(x ^ (uint64_t)(int64_t)stream);
    x = splitmix64(x ^ (uint64_t)(int64_t)src);
    x = splitmix64(x ^ (uint64_t)(int64_t)dst);
    x = splitmix64(x ^ (uint64_t)(int64_t)tick);
    return (double)(x >> 11) * (1.0 / 9007199254740992.0);
}

/* Exact products and sums (Dekker, Knuth) for `py_hypot`. */
static void exact_mul(double x, double y, double *hi, double *lo)
{
    double t = x * 134217729.0, xh = t - (t - x), xl = x - xh;
    double u = y * 134217729.0, yh = u - (u - y), yl = y - yh;
    double p = x * y;
    *hi = p;
    *lo = ((xh * yh - p) + xh * yl + xl * yh) + xl * yl;
}

static void fast_sum(double a, double b, double *hi, double *lo)
{
    double x = a + b;
    *hi = x;
    *lo = (a - x) + b;
}

/* math.hypot(x, y) as CPython computes it (its vector_norm of two numbers: scaled, compensated
 * sum of squares, one differential correction), not libm's hypot, whose last bit can differ:
 * the range test of a link compares this distance (PeerBuffer._in_range). */
static double py_hypot(double x, double y)
{
    double v[2] = {fabs(x), fabs(y)};
    double mx = v[0] > v[1] ? v[0] : v[1];
    if (isinf(v[0]) || isinf(v[1]))
        return INFINITY;
    if (isnan(x) || isnan(y))
        return NAN;
    if (mx == 0.0)
        return mx;
    int e;
    frexp(mx, &e);
    if (e < -1023) { /* ldexp(1, -e) would overflow: CPython divides by the largest instead */
        double cs = 1.0, frac = 0.0;
        for (int i = 0; i < 2; i++) {
            double z = v[i] / mx, old = cs;
            z = z * z;
            cs += z;
            frac += (old - cs) + z;
        }
        return mx * sqrt(cs - 1.0 + frac);
    }
    double scale = ldexp(1.0, -e), csum = 1.0, f1 = 0.0, f2 = 0.0, hi, lo, shi, slo;
    for (int i = 0; i < 2; i++) {
        double z = v[i] * scale;
        exact_mul(z, z, &hi, &lo);
        fast_sum(csum, hi, &shi, &slo);
        csum = shi;
        f1 += lo;
        f2 += slo;
    }
    double h = sqrt(csum - 1.0 + (f1 + f2));
    exact_mul(-h, h, &hi, &lo);
    fast_sum(csum, hi, &shi, &slo);
    csum = shi;
    f1 += lo;
    f2 += slo;
    double r = csum - 1.0 + (f1 + f2);
    h += r / (2.0 * h);
    return h / scale;
}

typedef struct {
    Py_ssize_t K, n, R;
    double *hist;          /* (K, R, n, 7) */
    const int64_t *tick;   /* (K) each env's tick */
    double *rows;          /* (K, n, n, 7) each agent's PeerBuffer.rows */
    int64_t *used;         /* (K, n, n) their ticks */
} Ring;

static inline double *ring_row(const Ring *r, Py_ssize_t e, long m)
{
    return r->hist + ((e * r->R + m % r->R) * r->n) * 7;
}

/* The arrival tick of message k on a link (CommModel.arrival; -1: dropped), the link's
 * Gilbert-Elliott state `bad` advanced to tick k first (CommModel.bad_state: stationary at tick
 * 1, one step per tick). Called once per tick, in tick order. */
static double link_arrival(const double *lk, uint64_t seed, long src, long dst, long k, double *bad)
{
    if (k == 0)
        return 0.0;
    int burst = lk[LK_BURST] != 0.0;
    if (burst) {
        double u = link_uniform(seed, ST_BURST, src, dst, k);
        double p_next = k == 1 ? lk[LK_P_BAD] : (*bad != 0.0 ? 1 - lk[LK_TO_GOOD] : lk[LK_TO_BAD]);
        *bad = u < p_next ? 1.0 : 0.0;
    }
    double drop = lk[LK_DROP];
    if (drop > 0 && link_uniform(seed, ST_DROP, src, dst, k) < drop)
        return -1.0;
    if (burst) {
        double p = *bad != 0.0 ? lk[LK_LOSS_BAD] : lk[LK_LOSS_GOOD];
        if (p > 0 && link_uniform(seed, ST_BURST_LOSS, src, dst, k) < p)
            return -1.0;
    }
    long jitter = (long)lk[LK_JITTER], extra = 0;
    if (jitter)
        extra = (long)(link_uniform(seed, ST_JITTER, src, dst, k) * (double)(jitter + 1));
    return (double)(k + (long)lk[LK_DELAY] + extra);
}

/* CommModel.out_of_range of message m (m >= 1) sent from `d` m away. */
static int link_out_of_range(const double *lk, uint64_t seed, long src, long dst, long m, double d)
{
    double range = lk[LK_RANGE];
    if (isinf(range))
        return 0;
    if (!(d <= range))
        return 1;
    if (lk[LK_RANGE_EXP] > 0) {
        double p = pow(d / range, lk[LK_RANGE_EXP]);
        return link_uniform(seed, ST_RANGE, src, dst, m) < p;
    }
    return 0;
}

/* PeerBuffer.view of every agent of env e at its tick k: message k's arrival on every link,
 * then for each peer j the newest message m <= k that has arrived by k, is not lost and is newer
 * than the row kept (a ranged link judged against the receiver's own tractor at tick m). */
static void views_env(const Ring *r, Py_ssize_t e, const double *links, uint64_t seed,
                      double *chain, double *arr)
{
    Py_ssize_t n = r->n, R = r->R;
    long k = (long)r->tick[e];
    for (Py_ssize_t src = 0; src < n; src++)
        for (Py_ssize_t dst = 0; dst < n; dst++) {
            if (src == dst)
                continue;
            Py_ssize_t l = (e * n + src) * n + dst;
            arr[l * R + k % R] =
                link_arrival(links + l * N_LINK, seed, (long)src, (long)dst, k, chain + l);
        }
    for (Py_ssize_t i = 0; i < n; i++) {
        double *rows = r->rows + (e * n + i) * n * 7;
        int64_t *used = r->used + (e * n + i) * n;
        for (Py_ssize_t j = 0; j < n; j++) {
            if (j == i)
                continue;
            Py_ssize_t l = (e * n + j) * n + i;
            const double *lk = links + l * N_LINK;
            long lo = k - (long)lk[LK_DELAY] - (long)lk[LK_JITTER];
            if (lo < (long)used[j] + 1)
                lo = (long)used[j] + 1;
            for (long m = k; m >= lo; m--) {
                double a = arr[l * R + m % R];
                if (a < 0 || a > (double)k)
                    continue;
                const double *msg = ring_row(r, e, m) + 7 * j, *own = ring_row(r, e, m) + 7 * i;
                if (!isinf(lk[LK_RANGE]) &&
                    link_out_of_range(lk, seed, (long)j, (long)i, m,
                                      py_hypot(msg[0] - own[0], msg[1] - own[1])))
                    continue;
                memcpy(rows + 7 * j, msg, sizeof(double) * 7);
                used[j] = m;
                break;
            }
        }
        memcpy(rows + 7 * i, ring_row(r, e, k) + 7 * i, sizeof(double) * 7);
        used[i] = k;
    }
}

/* batch_views(hist (K, R, n, 7), tick (K) int64, links (K, n, n, N_LINK), seeds (K) int64 (the
 * seed's 64 bits), chain (K, n, n) in/out, arrival (K, n, n, R) in/out, rows (K, n, n, 7)
 * in/out, used (K, n, n) int64 in/out, n, R, mask (K)): every agent's view at its env's tick
 * in the envs whose mask is not 0, once per tick (the burst chains advance by one). */
static PyObject *py_batch_views(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0};
    Ring r;
    const double *links;
    const int64_t *seeds;
    double *chain, *arr;
    Py_ssize_t nt;
    const double *mask;
    if (!check_nargs(nargs, 11, "batch_views"))
        return NULL;
    r.n = PyLong_AsSsize_t(args[8]);
    r.R = PyLong_AsSsize_t(args[9]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer tv;
    if (PyObject_GetBuffer(args[1], &tv, PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    nt = tv.len / 8;
    PyBuffer_Release(&tv);
    r.K = nt;
    Py_ssize_t K = r.K, n = r.n, R = r.R;
    if (n < 1 || R < 1) {
        PyErr_SetString(PyExc_ValueError, "batch_views: bad n or R");
        return NULL;
    }
    if (!(r.hist = doubles(&bs, args[0], K * R * n * 7, 1, "hist", NULL)) ||
        !(r.tick = int64s(&bs, args[1], K, 0, "tick")) ||
        !(links = doubles(&bs, args[2], K * n * n * N_LINK, 0, "links", NULL)) ||
        !(seeds = int64s(&bs, args[3], K, 0, "seeds")) ||
        !(chain = doubles(&bs, args[4], K * n * n, 1, "chain", NULL)) ||
        !(arr = doubles(&bs, args[5], K * n * n * R, 1, "arrival", NULL)) ||
        !(r.rows = doubles(&bs, args[6], K * n * n * 7, 1, "rows", NULL)) ||
        !(r.used = int64s(&bs, args[7], K * n * n, 1, "used")) ||
        !(mask = doubles(&bs, args[10], K, 0, "mask", NULL)))
        goto fail;
    for (Py_ssize_t e = 0; e < K; e++)
        if (r.tick[e] < 0) {
            PyErr_SetString(PyExc_ValueError, "batch_views: negative tick");
            goto fail;
        }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t e = 0; e < K; e++)
        if (mask[e] != 0.0)
            views_env(&r, e, links, (uint64_t)seeds[e], chain, arr);
    Py_END_ALLOW_THREADS
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bs);
    return NULL;
}

typedef struct {
    Ring r;
    int model, exact_model;
    long steps;
    double dt;
    /* per env: the law (sc (K, N_SCALARS), off, hd (K, n, 2), obst (K, q, 3)), geometry
     * (K, n, 4) or NULL, true L1/2 (K, n), conv (K, 4), last tick (K) */
    const double *sc, *off, *hd, *obst, *geom, *hl, *conv;
    const int64_t *last;
    Py_ssize_t q;               /* obstacles per env in obst (the largest count) */
    const int64_t *nobst;       /* (K) each env's own count (<= q; its first rows) */
    const double *act, *add;    /* (K, n, 3) or NULL; (K, n) 0/1 */
    /* the plants (ppar NULL: none): params (K, n, N_PLANT), state (K, n, N_PSTATE) in/out,
     * normals xi (K, n, C, steps, 3) with pos (K) the period of each env's chunk */
    const double *ppar, *xi;
    double *pst;
    const int64_t *pos;
    Py_ssize_t chunk;
    /* outputs */
    double *state, *sigma, *bad_step, *bad_state, *lyap, *clr, *pw, *stop, *pout;
    int64_t *age;
    /* scratch */
    double *s, *sg0, *s_bad, *acc, *ages;
    Period p;
    /* a model that forwards (compensate, inflate): each agent's Compensate bookkeeping over the
     * last RT ticks: known (K, n, RT, n, 7) the flock it knew at tick m (slot m % RT, valid when
     * ktag (K, n, RT) is m and m >= keep (K, n)), ttag (K, n, RT, n): ttag[m % RT][j] == m when
     * the true row of robot j at m (the ring's) is in `true`, last (K, n, n) the ticks of the
     * previous view (-1: none); scratch rows, trail (RT, n, 7), fknown (RT, n) */
    const double *live; /* (K): envs not 0 are advanced, the others left as they are */
    int forwards;
    Py_ssize_t RT;
    double *cknown, *frows, *ftrail;
    int64_t *ktag, *ttag, *clast, *keep;
    unsigned char *fknown;
} Batch;

#define BATCH_HORIZON 300 /* stepping.HORIZON: Compensate does not revisit older rows */

/* Compensate._plan and the inputs of its _step for agent i of env e at tick k: notes the new
 * true rows, then either every row is current (the view is the flock: returns 0, p's first the
 * view) or the flock is brought forward from `begin` (p's first, rows, known, span, trail set;
 * returns 1, *from = begin); -4 if that reaches past the ring. */
static int forward_plan(Batch *b, Py_ssize_t e, Py_ssize_t i, long k, Period *p, long *from)
{
    const Ring *r = &b->r;
    Py_ssize_t n = r->n, len = 7 * n, RT = b->RT, a = e * n + i;
    const int64_t *used = r->used + a * n;
    int64_t *last = b->clast + a * n, *ktag = b->ktag + a * RT, *ttag = b->ttag + a * RT * n;
    int64_t keep = b->keep[a];
    double *known = b->cknown + a * RT * len;
    const double *view = r->rows + a * len;
    long floor = k - BATCH_HORIZON, begin = k, umin = k;
    for (Py_ssize_t j = 0; j < n; j++) {
        long u = (long)used[j];
        if (u != (long)last[j] && u >= floor) { /* fresh: a true row of robot j at tick u */
            ttag[(u % RT) * n + j] = u;
            if (u < begin)
                begin = u;
        }
        if (u < umin)
            umin = u;
    }
    memcpy(last, used, sizeof(int64_t) * (size_t)n);
    p->trail = NULL;
    p->rows = NULL;
    p->known = NULL;
    p->span = 0;
    p->first = view;
    if (begin == k && umin >= k) { /* every row current: known = {k: view}, true = {k: ...} */
        b->keep[a] = k;
        memcpy(known + (k % RT) * len, view, sizeof(double) * (size_t)len);
        ktag[k % RT] = k;
        return 0;
    }
#define KNOWN_AT(m) ((m) >= keep && ktag[(m) % RT] == (m))
    if (!KNOWN_AT(begin)) /* the newest tick before it that is known, if any */
        for (long m = begin - 1; m >= keep && m > k - RT; m--)
            if (KNOWN_AT(m)) {
                begin = m;
                break;
            }
    long span = k - begin;
    if (span + 1 > RT)
        return -4;
    memset(b->fknown, 0, (size_t)((span + 1) * n));
    for (long m = begin; m <= k; m++) {
        const double *row = ring_row(r, e, m);
        for (Py_ssize_t j = 0; j < n; j++)
            if (m >= keep && ttag[(m % RT) * n + j] == m) {
                memcpy(b->frows + (m - begin) * len + 7 * j, row + 7 * j, sizeof(double) * 7);
                b->fknown[(m - begin) * n + j] = 1;
            }
    }
    memcpy(b->frows + span * len + 7 * i, view + 7 * i, sizeof(double) * 7);
    b->fknown[span * n + i] = 1;
    p->first = KNOWN_AT(begin) ? known + (begin % RT) * len : view;
#undef KNOWN_AT
    p->rows = b->frows;
    p->known = b->fknown;
    p->span = span;
    p->trail = b->ftrail;
    *from = begin;
    return 1;
}

/* After a forwarded period: the trail as the flock known at ticks from .. k, then the prune
 * (Compensate._prune: keep = max(min(used), k - horizon)). */
static void forward_keep(Batch *b, Py_ssize_t e, Py_ssize_t i, long k, long from)
{
    Py_ssize_t n = b->r.n, len = 7 * n, RT = b->RT, a = e * n + i;
    const int64_t *used = b->r.used + a * n;
    int64_t *ktag = b->ktag + a * RT;
    double *known = b->cknown + a * RT * len;
    for (long m = from; m <= k; m++) {
        memcpy(known + (m % RT) * len, b->ftrail + (m - from) * len, sizeof(double) * (size_t)len);
        ktag[m % RT] = m;
    }
    long umin = k;
    for (Py_ssize_t j = 0; j < n; j++)
        if ((long)used[j] < umin)
            umin = (long)used[j];
    b->keep[a] = umin > k - BATCH_HORIZON ? umin : k - BATCH_HORIZON;
}

/* Env e's tick: each agent's period from its view, the new row into the ring, the world's
 * clearances and L of it, P over the period, the stop flag; 0, -1 out of memory, -4 a forwarding
 * model's view older than the ring. */
static int batch_env(Batch *b, Py_ssize_t e)
{
    const Ring *r = &b->r;
    Py_ssize_t n = r->n, len = 7 * n;
    long k = (long)r->tick[e];
    Law L = {.sc = b->sc + e * N_SCALARS, .off = b->off + e * 2 * n, .hd = b->hd + e * 2 * n,
             .obst = b->obst + e * 3 * b->q, .n = n,
             .q = (Py_ssize_t)b->nobst[e]};
    const double *Sk = ring_row(r, e, k);
    double *state = b->state + e * len, *sigma = b->sigma + e * 3 * n;
    Period *p = &b->p;
    p->L = &L;
    int any_bad = 0, current = 1;
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t *used = r->used + (e * n + i) * n;
        int64_t oldest = k;
        for (Py_ssize_t j = 0; j < n; j++) {
            b->ages[j] = (double)k - (double)used[j]; /* Stateless: tick - used as float64 */
            if (j != i && used[j] < oldest)
                oldest = used[j];
        }
        int64_t age = k - oldest > 0 ? k - oldest : 0; /* Row.peer_age (used[me] = k) */
        b->age[e * n + i] = age;
        current &= age == 0;
        p->me = i;
        p->first = r->rows + (e * n + i) * len;
        p->rows = NULL;
        p->known = NULL;
        p->span = 0;
        p->age = b->ages;
        p->act = NULL;
        p->act_add = 0;
        if (b->act && !isnan(b->act[(e * n + i) * 3])) {
            p->act = b->act + (e * n + i) * 3;
            p->act_add = b->add[e * n + i] != 0.0;
        }
        Plant pl;
        p->plant = NULL;
        if (b->ppar) { /* its OwnPlant: this period's normals of the env's chunk */
            pl.me = i;
            pl.par = b->ppar + (e * n + i) * N_PLANT;
            pl.st = b->pst + (e * n + i) * N_PSTATE;
            pl.xi = b->xi + (((e * n + i) * b->chunk + b->pos[e]) * b->steps) * 3;
            p->plant = &pl;
        }
        long from = 0;
        int fwd = 0;
        if (b->forwards && (fwd = forward_plan(b, e, i, k, p, &from)) < 0)
            return fwd;
        long bad = agent_period(p, b->s, b->sg0, b->s_bad);
        if (bad < -1)
            return -1;
        if (fwd)
            forward_keep(b, e, i, k, from);
        if (p->plant)
            memcpy(b->pout + (e * n + i) * 6, pl.st + S_ACT0, sizeof(double) * 6);
        memcpy(state + 7 * i, b->s + 7 * i, sizeof(double) * 7);
        memcpy(sigma + 3 * i, b->sg0 + 3 * i, sizeof(double) * 3);
        b->bad_step[e * n + i] = (double)bad;
        double *sb = b->bad_state + (e * n + i) * len;
        if (bad >= 0) {
            memcpy(sb, b->s_bad, sizeof(double) * (size_t)len);
            any_bad = 1;
        } else
            for (Py_ssize_t x = 0; x < len; x++)
                sb[x] = NAN;
    }
    double *Sn = ring_row(r, e, k + 1);
    memcpy(Sn, state, sizeof(double) * (size_t)len);
    /* the world's numbers of row k + 1 and whether it needs the stop rules (as fused_tick),
     * or is the last */
    int st = world_row(&L, Sk, Sn, sigma, b->ppar ? b->pout + e * n * 6 : NULL,
                       b->geom ? b->geom + e * 4 * n : NULL, b->hl + e * n,
                       !b->ppar && b->exact_model && current, b->conv + 4 * e, any_bad, b->acc,
                       b->clr + e * 12, b->lyap + e, b->pw + e);
    if (st < 0)
        return -1;
    b->stop[e] = (st || k + 1 >= (long)b->last[e]) ? 1.0 : 0.0;
    return 0;
}

/* One thread's share of a batch_step: envs first, first + stride, ..., with its own scratch
 * (each env is one thread's, in the order of its ticks: the bits do not depend on threads). */
typedef struct {
    Batch b;
    Py_ssize_t first, stride;
    int err;
    void *mem, *scratch;
} BatchWorker;

/* The worker's scratch (agent_period's, the period's outputs, the forwarding's); -1 no memory. */
static int batch_scratch(BatchWorker *w)
{
    Batch *b = &w->b;
    Py_ssize_t n = b->r.n, len = 7 * n;
    size_t fwd = b->forwards ? (size_t)(2 * b->RT * len) : 0;
    double *mem = malloc(sizeof(double) * ((size_t)(2 * len + 3 * n + 3 * n + n) + fwd) +
                         (b->forwards ? (size_t)(b->RT * n) : 0));
    w->mem = mem;
    w->scratch = period_scratch(&b->p, n, b->q);
    if (!mem || !w->scratch)
        return -1;
    b->s = mem;
    b->s_bad = b->s + len;
    b->sg0 = b->s_bad + len;
    b->acc = b->sg0 + 3 * n;
    b->ages = b->acc + 3 * n;
    if (b->forwards) {
        b->frows = b->ages + n;
        b->ftrail = b->frows + b->RT * len;
        b->fknown = (unsigned char *)(b->ftrail + b->RT * len);
    }
    return 0;
}

static void *batch_worker(void *arg)
{
    BatchWorker *w = arg;
    for (Py_ssize_t e = w->first; e < w->b.r.K && !w->err; e += w->stride)
        if (w->b.live[e] != 0.0)
            w->err = batch_env(&w->b, e);
    return NULL;
}

/* The workers: all but the first on threads of their own (run here if one cannot start). */
static void batch_run(BatchWorker *ws, Py_ssize_t nw)
{
    pthread_t *th = nw > 1 ? malloc(sizeof(pthread_t) * (size_t)nw) : NULL;
    unsigned char *up = nw > 1 ? calloc((size_t)nw, 1) : NULL;
    for (Py_ssize_t t = 1; t < nw; t++)
        if (th && up && pthread_create(&th[t], NULL, batch_worker, &ws[t]) == 0)
            up[t] = 1;
    batch_worker(&ws[0]);
    for (Py_ssize_t t = 1; t < nw; t++) {
        if (up && up[t])
            pthread_join(th[t], NULL);
        else
            batch_worker(&ws[t]);
    }
    free(th);
    free(up);
}

/* batch_step(hist, tick, rows, used, n, R, sc (K, N_SCALARS), off (K, n, 2), hd (K, n, 2),
 * obst (K, q, 3), model, exact_model, dt, steps, action (K, n, 3) or (0,), add (K, n),
 * params (K, n, N_PLANT) or (0,), pstate (K, n, N_PSTATE), xi (K, n, C, steps, 3), pos (K) int64,
 * geometry (K, n, 4) or (0,), half_l1 (K, n), conv (K, 4), last (K) int64, state (K, n, 7),
 * sigma (K, n, 3), peer_age (K, n) int64, bad_step (K, n), bad_state (K, n, n, 7), lyap (K),
 * clear (K, 12), power (K), stop (K), plant_out (K, n, 6), known (K, n, RT, n, 7) (a model
 * that forwards, agents/peer_models.py) or (0,),
 * known_tick (K, n, RT), true_tick (K, n, RT, n), last (K, n, n), keep (K, n) (int64; the
 * forwarding models' bookkeeping, see Batch), threads, live (K), nobst (K) int64 (each env's
 * own number of obstacles, its first rows of obst)): the tick of every env whose
 * live is not 0 from the views of batch_views (rows, used), its new row written into the ring
 * at tick + 1 (the caller advances tick; the outputs of the other envs are not written). An
 * action row whose first number is NaN: that robot's law. `threads` > 1: the envs shared among
 * that many threads (each env whole on one: the same bits). */
static PyObject *py_batch_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Buffers bs = {.used = 0}, bo = {.used = 0};
    Batch b;
    memset(&b, 0, sizeof b);
    Ring *r = &b.r;
    if (!check_nargs(nargs, 42, "batch_step"))
        return NULL;
    r->n = PyLong_AsSsize_t(args[4]);
    r->R = PyLong_AsSsize_t(args[5]);
    b.model = (int)PyLong_AsLong(args[10]);
    b.exact_model = PyObject_IsTrue(args[11]);
    b.dt = PyFloat_AsDouble(args[12]);
    b.steps = PyLong_AsLong(args[13]);
    if (PyErr_Occurred() || b.exact_model < 0)
        return NULL;
    Py_buffer tv;
    if (PyObject_GetBuffer(args[1], &tv, PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    r->K = tv.len / 8;
    PyBuffer_Release(&tv);
    Py_ssize_t K = r->K, n = r->n, R = r->R, nq, nact, npar, ngeom, nxi, nk;
    if (n < 1 || R < 2 || b.steps < 0 || b.model < 0 || b.model >= N_MODELS) {
        PyErr_SetString(PyExc_ValueError, "batch_step: bad n, R, steps or model");
        return NULL;
    }
    if (!(r->hist = doubles(&bs, args[0], K * R * n * 7, 1, "hist", NULL)) ||
        !(r->tick = int64s(&bs, args[1], K, 0, "tick")) ||
        !(r->rows = doubles(&bs, args[2], K * n * n * 7, 0, "rows", NULL)) ||
        !(r->used = int64s(&bs, args[3], K * n * n, 0, "used")) ||
        !(b.sc = doubles(&bs, args[6], K * N_SCALARS, 0, "scalars", NULL)) ||
        !(b.off = doubles(&bs, args[7], K * 2 * n, 0, "offsets", NULL)) ||
        !(b.hd = doubles(&bs, args[8], K * 2 * n, 0, "headings", NULL)) ||
        !(b.obst = doubles(&bs, args[9], -1, 0, "obstacles", &nq)) ||
        !(b.act = doubles(&bs, args[14], -1, 0, "action", &nact)) ||
        !(b.add = doubles(&bs, args[15], K * n, 0, "add", NULL)) ||
        !(b.ppar = doubles(&bs, args[16], -1, 0, "params", &npar)) ||
        !(b.geom = doubles(&bs, args[20], -1, 0, "geometry", &ngeom)) ||
        !(b.hl = doubles(&bs, args[21], K * n, 0, "half_l1", NULL)) ||
        !(b.conv = doubles(&bs, args[22], K * 4, 0, "conv", NULL)) ||
        !(b.last = int64s(&bs, args[23], K, 0, "last")) ||
        !(b.live = doubles(&bs, args[40], K, 0, "live", NULL)))
        goto fail;
    if (nq % (3 * K) || (nact && nact != K * n * 3) || (npar && npar != K * n * N_PLANT) ||
        (ngeom && ngeom != K * n * 4)) {
        PyErr_SetString(PyExc_ValueError, "batch_step: obstacles, action, params or geometry");
        goto fail;
    }
    b.q = nq / (3 * K);
    if (!(b.nobst = int64s(&bs, args[41], K, 0, "nobst")))
        goto fail;
    for (Py_ssize_t e = 0; e < K; e++)
        if (b.nobst[e] < 0 || b.nobst[e] > b.q) {
            PyErr_SetString(PyExc_ValueError, "batch_step: nobst outside 0 .. q");
            goto fail;
        }
    if (!nact)
        b.act = NULL;
    if (!ngeom)
        b.geom = NULL;
    if (!npar)
        b.ppar = NULL;
    else if (!(b.pst = doubles(&bs, args[17], K * n * N_PSTATE, 1, "plant_state", NULL)) ||
             !(b.xi = doubles(&bs, args[18], -1, 0, "xi", &nxi)) ||
             !(b.pos = int64s(&bs, args[19], K, 0, "pos")))
        goto fail;
    if (b.ppar) {
        Py_ssize_t per = K * n * b.steps * 3;
        b.chunk = per ? nxi / per : 0;
        if (!per || nxi % per || b.chunk < 1) {
            PyErr_SetString(PyExc_ValueError, "batch_step: xi (K, n, C, steps, 3)");
            goto fail;
        }
        for (Py_ssize_t e = 0; e < K; e++)
            if (b.pos[e] < 0 || b.pos[e] >= b.chunk) {
                PyErr_SetString(PyExc_ValueError, "batch_step: pos outside the chunk");
                goto fail;
            }
    }
    if (!(b.state = doubles(&bo, args[24], K * n * 7, 1, "state", NULL)) ||
        !(b.sigma = doubles(&bo, args[25], K * n * 3, 1, "sigma", NULL)) ||
        !(b.age = int64s(&bo, args[26], K * n, 1, "peer_age")) ||
        !(b.bad_step = doubles(&bo, args[27], K * n, 1, "bad_step", NULL)) ||
        !(b.bad_state = doubles(&bo, args[28], K * n * n * 7, 1, "bad_state", NULL)) ||
        !(b.lyap = doubles(&bo, args[29], K, 1, "lyap", NULL)) ||
        !(b.clr = doubles(&bo, args[30], K * 12, 1, "clear", NULL)) ||
        !(b.pw = doubles(&bo, args[31], K, 1, "power", NULL)) ||
        !(b.stop = doubles(&bo, args[32], K, 1, "stop", NULL)) ||
        !(b.pout = doubles(&bo, args[33], K * n * 6, 1, "plant_out", NULL)))
        goto fail;
    /* the model forwards (its registry trait, agents/peer_models.py) when known is given */
    if (!(b.cknown = doubles(&bo, args[34], -1, 1, "known", &nk)))
        goto fail;
    b.forwards = nk > 0;
    if (b.forwards) {
        b.RT = nk / (K * n * n * 7);
        if (b.RT < 2 || nk != K * n * b.RT * n * 7 ||
            !(b.ktag = int64s(&bo, args[35], K * n * b.RT, 1, "known_tick")) ||
            !(b.ttag = int64s(&bo, args[36], K * n * b.RT * n, 1, "true_tick")) ||
            !(b.clast = int64s(&bo, args[37], K * n * n, 1, "last")) ||
            !(b.keep = int64s(&bo, args[38], K * n, 1, "keep"))) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "batch_step: known (K, n, RT, n, 7)");
            goto fail;
        }
    }
    for (Py_ssize_t e = 0; e < K; e++)
        if (r->tick[e] < 0) {
            PyErr_SetString(PyExc_ValueError, "batch_step: negative tick");
            goto fail;
        }
    long threads = PyLong_AsLong(args[39]);
    if (threads == -1 && PyErr_Occurred())
        goto fail;
    b.p.model = b.model;
    b.p.dt = b.dt;
    b.p.steps = b.steps;
    b.p.trail = NULL;
    Py_ssize_t nw = threads < 1 ? 1 : (threads > K ? K : threads);
    BatchWorker *ws = calloc((size_t)nw, sizeof(BatchWorker));
    if (!ws) {
        release(&bo);
        NOMEM();
    }
    int err = 0;
    for (Py_ssize_t t = 0; t < nw && !err; t++) {
        ws[t].b = b;
        ws[t].first = t;
        ws[t].stride = nw;
        err = batch_scratch(&ws[t]) < 0;
    }
    if (!err) {
        Py_BEGIN_ALLOW_THREADS
        batch_run(ws, nw);
        Py_END_ALLOW_THREADS
        for (Py_ssize_t t = 0; t < nw; t++)
            if (ws[t].err && (!err || ws[t].err == -4))
                err = ws[t].err;
    }
    for (Py_ssize_t t = 0; t < nw; t++) {
        free(ws[t].mem);
        free(ws[t].scratch);
    }
    free(ws);
    release(&bo);
    if (err == -4) {
        release(&bs);
        PyErr_SetString(PyExc_RuntimeError, "batch_step: forwarding reaches past the ring");
        return NULL;
    }
    if (err)
        NOMEM();
    release(&bs);
    Py_RETURN_NONE;
fail:
    release(&bo);
    release(&bs);
    return NULL;
}

/* hypot(x, y) -> math.hypot's bits (py_hypot; for tests). */
static PyObject *py_batch_hypot(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (!check_nargs(nargs, 2, "hypot"))
        return NULL;
    double x = PyFloat_AsDouble(args[0]), y = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred())
        return NULL;
    return PyFloat_FromDouble(py_hypot(x, y));
}

static PyMethodDef methods[] = {
    {"gradient", (PyCFunction)(void (*)(void))py_gradient, METH_FASTCALL, "f, g into outputs."},
    {"sigma", (PyCFunction)(void (*)(void))py_sigma, METH_FASTCALL, "sigma into out."},
    {"derivative", (PyCFunction)(void (*)(void))py_derivative, METH_FASTCALL, "ds/dt."},
    {"rk4", (PyCFunction)(void (*)(void))py_rk4, METH_FASTCALL, "RK4 steps; the bad step."},
    {"rk4_plant", (PyCFunction)(void (*)(void))py_rk4_plant, METH_FASTCALL, "RK4, one plant."},
    {"lyapunov", (PyCFunction)(void (*)(void))py_lyapunov, METH_FASTCALL, "L(s)."},
    {"power", (PyCFunction)(void (*)(void))py_power, METH_FASTCALL, "P of model.md 9.5."},
    {"add_noise", (PyCFunction)(void (*)(void))py_add_noise, METH_FASTCALL, "Pose noise."},
    {"clearances", (PyCFunction)(void (*)(void))py_clearances, METH_FASTCALL, "Clearances."},
    {"feasible", (PyCFunction)(void (*)(void))py_feasible, METH_FASTCALL, "In the domain."},
    {"peer_period", (PyCFunction)(void (*)(void))py_peer_period, METH_FASTCALL, "A period."},
    {"agent_tick", (PyCFunction)(void (*)(void))py_agent_tick, METH_FASTCALL, "An agent's tick."},
    {"world_state", (PyCFunction)(void (*)(void))py_world_state, METH_FASTCALL, "A row's state."},
    {"hitch", (PyCFunction)(void (*)(void))py_hitch, METH_FASTCALL, "The referee's hitches."},
    {"motion", (PyCFunction)(void (*)(void))py_motion, METH_FASTCALL, "The referee's motion."},
    {"world_tick", (PyCFunction)(void (*)(void))py_world_tick, METH_FASTCALL, "The world's tick."},
    {"lockstep", (PyCFunction)(void (*)(void))py_lockstep, METH_FASTCALL, "Fused lockstep."},
    {"batch_views", (PyCFunction)(void (*)(void))py_batch_views, METH_FASTCALL, "K flocks' views."},
    {"batch_step", (PyCFunction)(void (*)(void))py_batch_step, METH_FASTCALL, "K flocks' tick."},
    {"hypot", (PyCFunction)(void (*)(void))py_batch_hypot, METH_FASTCALL, "math.hypot's bits."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "Compiled kernels of the control law.", -1, methods,
};

PyMODINIT_FUNC PyInit__kernel(void)
{
    return PyModule_Create(&module);
}
