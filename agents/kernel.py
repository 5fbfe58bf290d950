"""Compiled kernels of the control law: exact gradient (f, g), sigma, RK4, L, clearances.

One fused pass per evaluation (model.md §4-5), in C (`_kernel.c`, built by `pip install .`).
Every function takes the packed parameters of `FlockParams.packed()`: (sc, offsets, headings,
obstacles). Floating-point order is fixed (no fast-math, no FMA contraction, sums in a fixed
order), so the same inputs give the same bits in every process: distributed and in-process runs
rely on that.

With exactly one moving robot (the `hold` model), `derivative` and `rk4` evaluate only that
robot's sigma (O(n) per stage for a follower); its row is bitwise the full evaluation's.
"""

from __future__ import annotations

import numpy as np

from . import _kernel

_REFUSED = (TypeError, ValueError, BufferError)  # not contiguous float64 (or bool): convert


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _law(s, sc, off, hd, obst):
    return _f64(s), _f64(sc), _f64(off), _f64(hd), _f64(obst)


def gradient(s, sc, off, hd, obst) -> tuple[np.ndarray, np.ndarray]:
    """Exact f (n, 4) and g (n, 5) of model.md §4 at flock state s (n, 7)."""
    f, g = np.empty((len(s), 4)), np.empty((len(s), 5))
    try:
        _kernel.gradient(s, sc, off, hd, obst, f, g)
    except _REFUSED:
        _kernel.gradient(*_law(s, sc, off, hd, obst), f, g)
    return f, g


def sigma(s, sc, off, hd, obst) -> np.ndarray:
    """The accelerations sigma (n, 3) of the control law (model.md §5) at flock state s."""
    out = np.empty((len(s), 3))
    try:
        _kernel.sigma(s, sc, off, hd, obst, out)
    except _REFUSED:
        _kernel.sigma(*_law(s, sc, off, hd, obst), out)
    return out


def derivative(s, sc, off, hd, obst, moving, own_row: bool = True) -> np.ndarray:
    """Closed-loop ds/dt (n, 7); rows with moving[i] == False are frozen (zero derivative).

    `own_row=False` forces the full O(n^2) evaluation even when one robot moves (for tests)."""
    out = np.empty((len(s), 7))
    try:
        _kernel.derivative(s, sc, off, hd, obst, moving, own_row, out)
    except _REFUSED:
        flags = np.ascontiguousarray(moving, dtype=np.bool_)
        _kernel.derivative(*_law(s, sc, off, hd, obst), flags, own_row, out)
    return out


def feasible(s, sc, obst) -> bool:
    """True if s is finite and strictly inside every barrier (the domain of L)."""
    try:
        return _kernel.feasible(s, sc, obst)
    except _REFUSED:
        return _kernel.feasible(_f64(s), _f64(sc), _f64(obst))


def rk4(
    s0, sc, off, hd, obst, moving, dt: float, steps: int, check: bool, own_row: bool = True,
    held: np.ndarray | None = None, add: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """`steps` classical RK4 steps of size dt, sigma re-evaluated at every stage.

    Rows with moving[i] == False stay frozen ("hold"). With `check`, notes the first step whose
    state leaves the domain of L. Returns (state, sigma at s0, that step or -1, state after it).
    With one moving robot only its row of sigma at s0 is evaluated; the other rows are NaN
    (`own_row=False` evaluates them all). `held` (n, 3): rows that are not NaN are sigma held
    constant over the call instead of the law's (robots under another law, agents/controllers.py).
    `add` (n, 3): rows that are not NaN are added to the law's sigma at every evaluation (a
    residual held over the call; its zero components add nothing, bit for bit).
    """
    n = len(s0)
    s, sg0, s_bad = np.empty((n, 7)), np.empty((n, 3)), np.empty((n, 7))
    rest = (float(dt), int(steps), bool(check), own_row, s, sg0, s_bad, held, add)
    try:
        bad = _kernel.rk4(s0, sc, off, hd, obst, moving, *rest)
    except _REFUSED:
        flags = np.ascontiguousarray(moving, dtype=np.bool_)
        rest = (*rest[:-2], *(None if a is None else _f64(a) for a in (held, add)))
        bad = _kernel.rk4(*_law(s0, sc, off, hd, obst), flags, *rest)
    return s, sg0, bad, s_bad


def rk4_plant(
    s0, sc, off, hd, obst, moving, dt: float, steps: int, check: bool, me: int,
    params: np.ndarray, state: np.ndarray, xi: np.ndarray, own_row: bool = True,
    held: np.ndarray | None = None, add: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """`rk4` with robot `me`'s row following its plant (model.md §9).

    `params` (N_PLANT,) and `state` (13,) are packed by `plant.OwnPlant`: the plant fields' C
    slots in the order of agents/_plant_layout.h (generated from scenario/plant_fields.py); lag
    state, OU state, started flag, and (written here) the actuator output at s0 and the first
    step's disturbance. `state` is updated in place; `xi` (steps, 3) are this period's standard
    normals. `me` must move. `held` and `add` as in `rk4` (the plant then actuates the held
    sigma, or the law's plus `add`)."""
    n = len(s0)
    s, sg0, s_bad = np.empty((n, 7)), np.empty((n, 3)), np.empty((n, 7))
    rest = (float(dt), int(steps), bool(check), own_row, int(me), params, state, xi, s, sg0, s_bad,
            held, add)  # fmt: skip
    try:
        bad = _kernel.rk4_plant(s0, sc, off, hd, obst, moving, *rest)
    except _REFUSED:
        flags = np.ascontiguousarray(moving, dtype=np.bool_)
        held, add = (None if a is None else _f64(a) for a in (held, add))
        rest = (*rest[:5], _f64(params), state, _f64(xi), s, sg0, s_bad, held, add)
        bad = _kernel.rk4_plant(*_law(s0, sc, off, hd, obst), flags, *rest)
    return s, sg0, bad, s_bad


def integrate(s0, sc, off, hd, obst, moving, dt: float, steps: int, held=None):
    """`steps` RK4 steps without domain checks; returns (final state, sigma at s0)."""
    s, sg0, _, _ = rk4(s0, sc, off, hd, obst, moving, dt, steps, False, held=held)
    return s, sg0


def lyapunov(s, sc, off, hd, obst) -> float:
    """L(s) (model.md §3), the compiled twin of `lyapunov.lyapunov`."""
    try:
        return _kernel.lyapunov(s, sc, off, hd, obst)
    except _REFUSED:
        return _kernel.lyapunov(*_law(s, sc, off, hd, obst))


def power(s, sc, off, hd, obst, accel, half_l1) -> float:
    """P = grad L(s) . (s'_true - s'_model) of model.md §9.5 (see `plant.power`)."""
    try:
        return _kernel.power(s, sc, off, hd, obst, accel, half_l1)
    except _REFUSED:
        return _kernel.power(*_law(s, sc, off, hd, obst), _f64(accel), _f64(half_l1))


def add_noise(view, peers, at, rows, std) -> None:
    """view[peers[r]] += std * rows[peers[r], at[r]] where std > 0, in place (plant.PoseNoise);
    `peers` and `at` as float64 arrays of exact integers."""
    _kernel.add_noise(view, peers, at, rows, std)


def clearances(s, sc, obst, geometry: np.ndarray | None = None) -> np.ndarray:
    """Closest approaches at state s (with `geometry` (n, 4), in each robot's own L1/2, h, r1,
    r2: the true geometry of model.md §9).

    Returns a float array:
      [0] min robot-obstacle clearance (distance minus radii), [1] robot, [2] body, [3] obstacle;
      [4] min robot-robot clearance, [5] robot i, [6] body m, [7] robot j, [8] body u;
      [9] min dynamic-constraint margin DC_is / (bound^2 / 2), [10] robot, [11] s (0..3).
    Indices are -1 where there is nothing to measure.
    """
    out = np.empty(12)
    extra = () if geometry is None else (geometry,)
    try:
        _kernel.clearances(s, sc, obst, out, *extra)
    except _REFUSED:
        extra = () if geometry is None else (_f64(geometry),)
        _kernel.clearances(_f64(s), _f64(sc), _f64(obst), out, *extra)
    return out


_NONE = np.empty(0)
_NO_FLAGS = np.empty(0, dtype=np.bool_)


def peer_period(
    first, rows, known, age, packed, code: int, me: int, dt: float, steps: int,
    plant=None, trail=None, action=None, add: bool = False,
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Agent `me`'s period under the peer model of `code` (agents/peer_models.py): the one
    compiled routine of the peer models, which `lockstep` runs too (`agent_period` in
    _kernel.c). From `first` (n, 7), the flock it knows at the oldest tick b of its view,
    brought forward over the ticks b .. b + span by the closed loop with the true rows it knows
    set at every tick (`rows` (span + 1, n, 7), `known` (span + 1, n) bool; None: `first` is
    the view), then the model's period with barrier checks; `age` (n,) how old each row is,
    ticks. `plant`: (params (N_PLANT,), state (13,) in/out, xi (steps, 3)) of its robot's
    `OwnPlant`, or None. `trail` (span + 1, n, 7): filled with the flock known at each tick.
    `action` (3,): robot `me`'s sigma over the period, held (or, with `add`, added to its law's
    at every evaluation: a residual); None: its law's. Returns (state, sigma at the start, the
    first step outside the domain of L or -1, the state after it), as `rk4`."""
    n = len(first)
    s, sg0, s_bad = np.empty((n, 7)), np.empty((n, 3)), np.empty((n, 7))
    params, state, xi = (_NONE, _NONE, _NONE) if plant is None else plant
    bad = _kernel.peer_period(
        _f64(first), _NONE if rows is None else _f64(rows),
        _NO_FLAGS if known is None else np.ascontiguousarray(known, dtype=np.bool_),
        _f64(age), *packed, int(code), int(me), float(dt), int(steps), params, state, xi,
        _NONE if trail is None else trail, s, sg0, s_bad,
        *(() if action is None else (_f64(action), bool(add))),
    )  # fmt: skip
    return s, sg0, int(bad), s_bad




def lockstep(
    hist, sig, lyap, clear, power, bad_step, bad_state, sc, off, hd, obst,
    model, delay: int, dt: float, steps: int, k0: int, k_end: int, conv,
    plant=None, geometry=None, half_l1=None,
) -> int:
    """The fused in-process lockstep over deterministic links (every message `delay` ticks late,
    none lost): rows k0 + 1 .. k of `hist` (T+1, n, 7) from rows 0 .. k0, with sig[k] (the
    sigma applied from row k), power[k] (P over that period), lyap and clear (the 12 numbers of
    `clearances`) of each new row. Stops at `k_end` or at the first row that needs the stop
    rules (a step outside the domain of L: each agent's bad_step (n,) and bad_state (n, n, 7) of
    that period, as `rk4` returns them; a row outside the domain or not finite; perhaps
    converged: leader within conv[2] of (conv[0], conv[1]), every speed below conv[3]); returns
    k. All buffers contiguous float64, written in place. `model`: the peer model's entry of
    agents/peer_models.py (its code, `forwards` and `exact_when_current`); each agent's period
    is `peer_period`'s routine (experiment/fastpath.py describes the views it is given).

    `plant`: robots that do not move as the model, as (params (n, N_PLANT), state (n, 13) in/out,
    xi (n, k_end - k0, steps, 3), plant_out (T+1, n, 6)): each robot's `OwnPlant` params and
    state, the standard normals of its periods k0 .. k_end - 1 (`OwnPlant.xi_chunk`), and
    plant_out[k] written with its actuator output and disturbance at row k (`Step.plant`).
    `geometry` (n, 4): the world's clearances in the true geometry; `half_l1` (n,): P's true
    L1/2 (default nominal)."""
    if half_l1 is None:
        half_l1 = np.full(len(bad_step), float(sc[0]))
    params, state, xi, out = (_NONE, _NONE, _NONE, _NONE) if plant is None else plant
    return _kernel.lockstep(
        hist, sig, lyap, clear, power, bad_step, bad_state, sc, off, hd, obst,
        int(model.code), int(delay), float(dt), int(steps), int(k0), int(k_end), conv,
        params, state, xi, out, _NONE if geometry is None else geometry, half_l1,
        bool(model.forwards), bool(model.exact_when_current),
    )  # fmt: skip
