"""Compiled kernels of the control law: exact gradient (f, g), sigma, RK4, L, clearances.

One fused pass per evaluation (model.md §4-5), compiled with numba and cached on disk. Every
function takes the packed parameters of `FlockParams.packed()`: (sc, offsets, headings, obstacles).
Floating-point order is fixed (no fastmath, no parallel reduction), so the same inputs give the same
bits in every process: distributed and in-process runs rely on that.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .params import (
    ALPHA,
    BETA,
    DELTA1,
    DELTA2,
    DELTA3,
    GAMMA1,
    GAMMA2,
    GAMMA3,
    GAMMA4,
    HALF_L1,
    R1,
    R2,
    THMAX,
    TX,
    TY,
    VMAX,
    W1MAX,
    W2MAX,
    H,
)

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@njit(**_JIT)
def _bodies(s, sc):
    n = s.shape[0]
    b = np.empty((n, 2, 2))
    hl, h = sc[HALF_L1], sc[H]
    for i in range(n):
        c1, s1 = math.cos(s[i, 2]), math.sin(s[i, 2])
        c2, s2 = math.cos(s[i, 3]), math.sin(s[i, 3])
        b[i, 0, 0] = s[i, 0]
        b[i, 0, 1] = s[i, 1]
        b[i, 1, 0] = s[i, 0] - hl * c1 - h * c2
        b[i, 1, 1] = s[i, 1] - hl * s1 - h * s2
    return b


@njit(**_JIT)
def _terms(s, sc, off, hd, obst):
    """Body centres, target errors e, G, R, DC, and the MO barriers of every body pair."""
    n = s.shape[0]
    q = obst.shape[0]
    b = _bodies(s, sc)
    r = (sc[R1], sc[R2])
    e = np.empty((n, 2))
    G = np.empty(n)
    R = np.zeros(n)
    dc = np.empty((n, 4))
    mo = np.empty((n, 2, n, 2))
    for i in range(n):
        if i == 0:
            e[0, 0] = s[0, 0] - sc[TX]
            e[0, 1] = s[0, 1] - sc[TY]
        else:
            e[i, 0] = s[i, 0] - (s[0, 0] - off[i, 0])
            e[i, 1] = s[i, 1] - (s[0, 1] - off[i, 1])
        d3 = s[i, 2] - hd[i, 0]
        d4 = s[i, 3] - hd[i, 1]
        G[i] = 0.5 * (e[i, 0] * e[i, 0] + e[i, 1] * e[i, 1] + d3 * d3 + d4 * d4)
        acc = 0.0
        for m in range(2):
            for lo in range(q):
                dx = b[i, m, 0] - obst[lo, 0]
                dy = b[i, m, 1] - obst[lo, 1]
                rr = obst[lo, 2] + r[m]
                acc += sc[ALPHA] / (0.5 * (dx * dx + dy * dy - rr * rr))
        v, w1, w2 = s[i, 4], s[i, 5], s[i, 6]
        bend = s[i, 3] - s[i, 2]
        dc[i, 0] = 0.5 * (sc[VMAX] * sc[VMAX] - v * v)
        dc[i, 1] = 0.5 * (sc[W1MAX] * sc[W1MAX] - w1 * w1) if sc[W1MAX] < np.inf else np.inf
        dc[i, 2] = 0.5 * (sc[W2MAX] * sc[W2MAX] - w2 * w2)
        dc[i, 3] = 0.5 * (sc[THMAX] * sc[THMAX] - bend * bend)
        acc += sc[GAMMA1] / dc[i, 0] + sc[GAMMA3] / dc[i, 2] + sc[GAMMA4] / dc[i, 3]
        if sc[W1MAX] < np.inf:
            acc += sc[GAMMA2] / dc[i, 1]
        R[i] += acc
    beta = sc[BETA]
    for i in range(n):
        for j in range(i + 1, n):
            for m in range(2):
                for u in range(2):
                    dx = b[i, m, 0] - b[j, u, 0]
                    dy = b[i, m, 1] - b[j, u, 1]
                    rr = r[m] + r[u]
                    val = 0.5 * (dx * dx + dy * dy - rr * rr)
                    mo[i, m, j, u] = val
                    mo[j, u, i, m] = val
                    R[i] += beta / val
                    R[j] += beta / val
    return b, e, G, R, dc, mo


@njit(**_JIT)
def gradient(s, sc, off, hd, obst):
    """Exact f (n, 4) and g (n, 5) of model.md §4 at flock state s (n, 7)."""
    n = s.shape[0]
    q = obst.shape[0]
    b, e, G, R, dc, mo = _terms(s, sc, off, hd, obst)
    r = (sc[R1], sc[R2])
    fb = np.zeros((n, 2, 2))  # fb[i, m, :] = dL/d(x_im, y_im)
    for i in range(n):
        for k in range(2):
            fb[i, 0, k] = (1.0 + R[i]) * e[i, k]
    for k_ in range(1, n):
        for k in range(2):
            fb[0, 0, k] -= (1.0 + R[k_]) * e[k_, k]
    alpha = sc[ALPHA]
    for i in range(n):
        for m in range(2):
            for lo in range(q):
                dx = b[i, m, 0] - obst[lo, 0]
                dy = b[i, m, 1] - obst[lo, 1]
                rr = obst[lo, 2] + r[m]
                fo = 0.5 * (dx * dx + dy * dy - rr * rr)
                c = G[i] * alpha / (fo * fo)
                fb[i, m, 0] -= c * dx
                fb[i, m, 1] -= c * dy
    beta = sc[BETA]
    for i in range(n):
        for j in range(i + 1, n):
            gij = G[i] + G[j]
            for m in range(2):
                for u in range(2):
                    val = mo[i, m, j, u]
                    c = gij * beta / (val * val)
                    dx = b[i, m, 0] - b[j, u, 0]
                    dy = b[i, m, 1] - b[j, u, 1]
                    fb[i, m, 0] -= c * dx
                    fb[i, m, 1] -= c * dy
                    fb[j, u, 0] += c * dx
                    fb[j, u, 1] += c * dy
    f = np.empty((n, 4))
    g = np.empty((n, 5))
    for i in range(n):
        f[i, 0] = fb[i, 0, 0]
        f[i, 1] = fb[i, 0, 1]
        f[i, 2] = fb[i, 1, 0]
        f[i, 3] = fb[i, 1, 1]
        bend = s[i, 3] - s[i, 2]
        kb = G[i] * sc[GAMMA4] * bend / (dc[i, 3] * dc[i, 3])
        g[i, 0] = R[i] * (s[i, 2] - hd[i, 0]) - kb
        g[i, 1] = R[i] * (s[i, 3] - hd[i, 1]) + kb
        g[i, 2] = 1.0 + G[i] * sc[GAMMA1] / (dc[i, 0] * dc[i, 0])
        if sc[W1MAX] < np.inf:
            g[i, 3] = 1.0 + G[i] * sc[GAMMA2] / (dc[i, 1] * dc[i, 1])
        else:
            g[i, 3] = 1.0
        g[i, 4] = 1.0 + G[i] * sc[GAMMA3] / (dc[i, 2] * dc[i, 2])
    return f, g


@njit(**_JIT)
def sigma(s, sc, off, hd, obst):
    """The accelerations sigma (n, 3) of the control law (model.md §5) at flock state s."""
    n = s.shape[0]
    f, g = gradient(s, sc, off, hd, obst)
    out = np.empty((n, 3))
    hl, h = sc[HALF_L1], sc[H]
    for i in range(n):
        c1, s1 = math.cos(s[i, 2]), math.sin(s[i, 2])
        c2, s2 = math.cos(s[i, 3]), math.sin(s[i, 3])
        out[i, 0] = (
            -(sc[DELTA1] * s[i, 4] + (f[i, 0] + f[i, 2]) * c1 + (f[i, 1] + f[i, 3]) * s1) / g[i, 2]
        )
        out[i, 1] = -(sc[DELTA2] * s[i, 5] + hl * (f[i, 1] * c1 - f[i, 0] * s1) + g[i, 0]) / g[i, 3]
        out[i, 2] = -(sc[DELTA3] * s[i, 6] + h * (f[i, 2] * s2 - f[i, 3] * c2) + g[i, 1]) / g[i, 4]
    return out


@njit(**_JIT)
def derivative(s, sc, off, hd, obst, moving):
    """Closed-loop ds/dt (n, 7); rows with moving[i] == False are frozen (zero derivative)."""
    n = s.shape[0]
    sg = sigma(s, sc, off, hd, obst)
    out = np.zeros((n, 7))
    hl = sc[HALF_L1]
    for i in range(n):
        if not moving[i]:
            continue
        c1, s1 = math.cos(s[i, 2]), math.sin(s[i, 2])
        v, w1 = s[i, 4], s[i, 5]
        out[i, 0] = v * c1 - hl * w1 * s1
        out[i, 1] = v * s1 + hl * w1 * c1
        out[i, 2] = w1
        out[i, 3] = s[i, 6]
        out[i, 4] = sg[i, 0]
        out[i, 5] = sg[i, 1]
        out[i, 6] = sg[i, 2]
    return out


@njit(**_JIT)
def feasible(s, sc, obst):
    """True if s is finite and strictly inside every barrier (the domain of L)."""
    for k in range(s.shape[0]):
        for col in range(s.shape[1]):
            if not np.isfinite(s[k, col]):
                return False
    c = clearances(s, sc, obst)
    return c[0] > 0.0 and c[4] > 0.0 and c[9] > 0.0


@njit(**_JIT)
def rk4(s0, sc, off, hd, obst, moving, dt, steps, check):
    """`steps` classical RK4 steps of size dt, sigma re-evaluated at every stage.

    Rows with moving[i] == False stay frozen ("hold"). With `check`, notes the first step whose
    state leaves the domain of L. Returns (state, sigma at s0, that step or -1, state after it).
    """
    s = s0.copy()
    sg0 = sigma(s0, sc, off, hd, obst)
    bad = -1
    s_bad = s0.copy()
    for k in range(steps):
        k1 = derivative(s, sc, off, hd, obst, moving)
        k2 = derivative(s + 0.5 * dt * k1, sc, off, hd, obst, moving)
        k3 = derivative(s + 0.5 * dt * k2, sc, off, hd, obst, moving)
        k4 = derivative(s + dt * k3, sc, off, hd, obst, moving)
        s = s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if check and bad < 0 and not feasible(s, sc, obst):
            bad = k
            s_bad = s.copy()
    return s, sg0, bad, s_bad


@njit(**_JIT)
def integrate(s0, sc, off, hd, obst, moving, dt, steps):
    """`steps` RK4 steps without domain checks; returns (final state, sigma at s0)."""
    s, sg0, _, _ = rk4(s0, sc, off, hd, obst, moving, dt, steps, False)
    return s, sg0


@njit(**_JIT)
def lyapunov(s, sc, off, hd, obst):
    """L(s) (model.md §3), the compiled twin of `lyapunov.lyapunov`."""
    n = s.shape[0]
    b, e, G, R, dc, mo = _terms(s, sc, off, hd, obst)
    total = 0.0
    for i in range(n):
        vv = s[i, 4] * s[i, 4] + s[i, 5] * s[i, 5] + s[i, 6] * s[i, 6]
        total += 0.5 * (e[i, 0] * e[i, 0] + e[i, 1] * e[i, 1] + vv) + G[i] * R[i]
    return total


@njit(**_JIT)
def clearances(s, sc, obst):
    """Closest approaches at state s.

    Returns a float array:
      [0] min robot-obstacle clearance (distance minus radii), [1] robot, [2] body, [3] obstacle;
      [4] min robot-robot clearance, [5] robot i, [6] body m, [7] robot j, [8] body u;
      [9] min dynamic-constraint margin DC_is / (bound^2 / 2), [10] robot, [11] s (0..3).
    Indices are -1 where there is nothing to measure.
    """
    n = s.shape[0]
    q = obst.shape[0]
    b = _bodies(s, sc)
    r = (sc[R1], sc[R2])
    out = np.full(12, -1.0)
    out[0] = np.inf
    out[4] = np.inf
    out[9] = np.inf
    for i in range(n):
        for m in range(2):
            for lo in range(q):
                dx = b[i, m, 0] - obst[lo, 0]
                dy = b[i, m, 1] - obst[lo, 1]
                c = math.sqrt(dx * dx + dy * dy) - obst[lo, 2] - r[m]
                if c < out[0]:
                    out[0], out[1], out[2], out[3] = c, i, m, lo
        for j in range(i + 1, n):
            for m in range(2):
                for u in range(2):
                    dx = b[i, m, 0] - b[j, u, 0]
                    dy = b[i, m, 1] - b[j, u, 1]
                    c = math.sqrt(dx * dx + dy * dy) - r[m] - r[u]
                    if c < out[4]:
                        out[4], out[5], out[6], out[7], out[8] = c, i, m, j, u
        vals = (s[i, 4], s[i, 5], s[i, 6], s[i, 3] - s[i, 2])
        bounds = (sc[VMAX], sc[W1MAX], sc[W2MAX], sc[THMAX])
        for k in range(4):
            if bounds[k] < np.inf:
                marg = 1.0 - (vals[k] * vals[k]) / (bounds[k] * bounds[k])
                if marg < out[9] or marg != marg:
                    out[9], out[10], out[11] = marg, i, k
    return out


def warm_up() -> None:
    """Compile (or load from the cache) every kernel once, on a tiny flock."""
    sc = np.zeros(19)
    sc[[2, 3, 4, 5]] = 1.0, 1.0, 1.0, 1e-5
    sc[[13, 14, 15, 16]] = 2.0, np.inf, 1.0, 1.5
    s = np.zeros((2, 7))
    s[1, 0] = 10.0
    off = np.zeros((2, 2))
    obst = np.array([[5.0, 10.0, 1.0]])
    moving = np.ones(2, dtype=np.bool_)
    integrate(s, sc, off, off, obst, moving, 0.01, 1)
    rk4(s, sc, off, off, obst, moving, 0.01, 1, True)
    lyapunov(s, sc, off, off, obst)
    clearances(s, sc, obst)
