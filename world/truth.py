"""The readable reference of the world's clearances in the true geometry (model.md §9).

When a robot's true lengths differ from the nominal ones (`Plant.mismatched`), its bodies sit
where its true L1/2 and h put them and its protective discs have its true radii. The world
measures with `kernel.clearances(..., geometry)` and names the contacts with
`agents.violations.true_violations`; the dynamic constraints stay the nominal ones (they bound
speeds, not lengths). `geometry` is the (n, 4) array of `agents.plant.true_geometry`: per robot
hl = L1/2, h = L2/2 + d, r1, r2.

`clearances` is the numpy twin of `kernel.clearances` with per-robot geometry: the same 12
numbers, the same loop order and tie-breaking (the first strict minimum; a NaN margin wins the
dynamic minimum, the last one met), so with the nominal geometry in every row it gives the
kernel's numbers (to rounding of cos and sin).
"""

from __future__ import annotations

import math

import numpy as np

from ..agents.lyapunov import bodies_at
from ..agents.params import HALF_L1, R1, R2, THMAX, VMAX, W1MAX, W2MAX, H


def nominal_geometry(sc: np.ndarray, n: int) -> np.ndarray:
    """(n, 4): every robot with the nominal hl, h, r1, r2 of the packed scalars `sc`."""
    return np.tile([sc[HALF_L1], sc[H], sc[R1], sc[R2]], (n, 1)).astype(np.float64)


def bodies(state: np.ndarray, geometry: np.ndarray) -> np.ndarray:
    """(n, 2, 2): tractor and trailer centre of every robot with its own hl and h."""
    return bodies_at(state, geometry[:, 0], geometry[:, 1])


def _first_min(c: np.ndarray) -> int | None:
    """Index of the first strict minimum below +inf (NaN never counts), as `c < best` does."""
    ok = c < math.inf
    if not ok.any():
        return None
    return int(np.argmin(np.where(ok, c, math.inf)))


def clearances(
    state: np.ndarray, geometry: np.ndarray, sc: np.ndarray, obstacles: np.ndarray
) -> np.ndarray:
    """The 12 numbers of `kernel.clearances` (see there) with each robot's own geometry."""
    s = np.asarray(state, dtype=np.float64)
    g = np.asarray(geometry, dtype=np.float64)
    n = s.shape[0]
    out = np.full(12, -1.0)
    out[0] = out[4] = out[9] = math.inf
    b = bodies(s, g)
    r = g[:, 2:4]  # (n, 2): r1, r2 of each robot
    obst = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
    q = obst.shape[0]
    with np.errstate(invalid="ignore"):
        if q:  # order (i, m, lo)
            dx = b[:, :, None, 0] - obst[None, None, :, 0]
            dy = b[:, :, None, 1] - obst[None, None, :, 1]
            c = (np.sqrt(dx * dx + dy * dy) - obst[None, None, :, 2] - r[:, :, None]).ravel()
            k = _first_min(c)
            if k is not None:
                i, m, lo = np.unravel_index(k, (n, 2, q))
                out[0:4] = c[k], i, m, lo
        if n > 1:  # order (i, j > i, m, u)
            ii, jj = np.triu_indices(n, 1)
            dx = b[ii][:, :, None, 0] - b[jj][:, None, :, 0]
            dy = b[ii][:, :, None, 1] - b[jj][:, None, :, 1]
            c = (np.sqrt(dx * dx + dy * dy) - r[ii][:, :, None] - r[jj][:, None, :]).ravel()
            k = _first_min(c)
            if k is not None:
                pair, m, u = np.unravel_index(k, (len(ii), 2, 2))
                out[4:9] = c[k], ii[pair], m, jj[pair], u
        bounds = np.array([sc[VMAX], sc[W1MAX], sc[W2MAX], sc[THMAX]])
        cols = np.flatnonzero(bounds < math.inf)
        if cols.size:  # order (i, k) over the finite bounds
            vals = np.stack([s[:, 4], s[:, 5], s[:, 6], s[:, 3] - s[:, 2]], axis=1)[:, cols]
            marg = (1.0 - (vals * vals) / (bounds[cols] * bounds[cols])).ravel()
            nan = np.flatnonzero(np.isnan(marg))
            k = int(nan[-1]) if nan.size else _first_min(marg)
            if k is not None:
                i, kk = divmod(k, cols.size)
                out[9:12] = marg[k], i, cols[kk]
    return out
