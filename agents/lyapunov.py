"""The potentials V, G, FO, MO, DC, R and the Lyapunov function L of model.md §3, in plain numpy.

This is the readable reference: the compiled kernels in `kernel.py` are tested against it
(the gradient against central differences of `lyapunov_coords`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import TH1, TH2, W1, W2, FlockParams, V, X, Y


def body_positions(state: np.ndarray, p: FlockParams) -> np.ndarray:
    """(..., n, 2, 2): centre of body m (0 tractor, 1 trailer) of every robot, [..., i, m, (x, y)];
    any leading axes (e.g. time) are kept."""
    return bodies_at(state, p.L1 / 2, p.h)


def bodies_at(state: np.ndarray, half_l1, h) -> np.ndarray:
    """`body_positions` with the lengths given: L1/2 and h as numbers, or one per robot (n,)
    (each robot's true geometry, model.md §9)."""
    s = np.asarray(state, dtype=np.float64)
    out = np.empty(s.shape[:-1] + (2, 2))
    out[..., 0, 0] = s[..., X]
    out[..., 0, 1] = s[..., Y]
    out[..., 1, 0] = s[..., X] - half_l1 * np.cos(s[..., TH1]) - h * np.cos(s[..., TH2])
    out[..., 1, 1] = s[..., Y] - half_l1 * np.sin(s[..., TH1]) - h * np.sin(s[..., TH2])
    return out


def contact_barriers(
    bodies: np.ndarray, radii: np.ndarray, obstacles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """FO (n, 2, q) and MO (n, 2, n, 2) of model.md §3 (MO's diagonal i == j +inf) for body
    centres (n, 2, 2) and the radii (n, 2) of each robot's two discs."""
    r = np.asarray(radii, dtype=np.float64)
    obst = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
    diff = bodies[:, :, None, :] - obst[None, None, :, :2]
    FO = 0.5 * (np.sum(diff**2, axis=-1) - (obst[None, None, :, 2] + r[:, :, None]) ** 2)
    dij = bodies[:, :, None, None, :] - bodies[None, None, :, :, :]
    MO = 0.5 * (np.sum(dij**2, axis=-1) - (r[:, :, None, None] + r[None, None, :, :]) ** 2)
    idx = np.arange(bodies.shape[0])
    MO[idx, :, idx, :] = np.inf
    return FO, MO


def targets(tractor_xy: np.ndarray, p: FlockParams) -> np.ndarray:
    """(..., n, 2): the leader's fixed target and the followers' ghost targets (x_1 - a_i,
    y_1 - b_i), from the tractor centres (..., n, 2)."""
    xy = np.asarray(tractor_xy, dtype=np.float64)
    tgt = xy[..., :1, :] - p.offsets
    tgt[..., 0, :] = p.target
    return tgt


@dataclass(frozen=True)
class Potentials:
    """Every term of L at one state (model.md §3)."""

    V: np.ndarray  # (n,)
    G: np.ndarray  # (n,)
    FO: np.ndarray  # (n, 2, q)
    MO: np.ndarray  # (n, 2, n, 2); MO[i, m, j, u], diagonal i == j set to +inf
    DC: np.ndarray  # (n, 4); DC[:, 1] = +inf when steering is unbounded
    R: np.ndarray  # (n,)
    L: float


def _dc(vel: np.ndarray, bend: np.ndarray, p: FlockParams) -> np.ndarray:
    n = vel.shape[0]
    dc = np.empty((n, 4))
    dc[:, 0] = 0.5 * (p.v_max**2 - vel[:, 0] ** 2)
    w1 = p.omega1_max
    dc[:, 1] = np.inf if np.isinf(w1) else 0.5 * (w1**2 - vel[:, 1] ** 2)
    dc[:, 2] = 0.5 * (p.omega2_max**2 - vel[:, 2] ** 2)
    dc[:, 3] = 0.5 * (p.theta_max**2 - bend**2)
    return dc


def potentials_coords(
    bodies: np.ndarray, theta: np.ndarray, vel: np.ndarray, p: FlockParams
) -> Potentials:
    """All potentials, with body centres (n,2,2), headings (n,2), (v, w1, w2) (n,3) independent."""
    n = bodies.shape[0]
    e = bodies[:, 0, :] - targets(bodies[:, 0, :], p)
    V = 0.5 * (np.sum(e**2, axis=1) + np.sum(vel**2, axis=1))
    G = 0.5 * (np.sum(e**2, axis=1) + np.sum((theta - p.headings) ** 2, axis=1))
    FO, MO = contact_barriers(bodies, np.broadcast_to(p.radii, (n, 2)), p.obstacles)

    DC = _dc(vel, theta[:, 1] - theta[:, 0], p)
    gamma = np.asarray(p.gamma)
    with np.errstate(divide="ignore"):
        R = (
            p.alpha * np.sum(1.0 / FO, axis=(1, 2))
            + p.beta * np.sum(1.0 / MO, axis=(1, 2, 3))
            + np.sum(gamma / DC, axis=1)
        )
    L = float(np.sum(V + G * R))
    return Potentials(V=V, G=G, FO=FO, MO=MO, DC=DC, R=R, L=L)


def potentials(state: np.ndarray, p: FlockParams) -> Potentials:
    s = np.asarray(state, dtype=np.float64)
    return potentials_coords(body_positions(s, p), s[:, [TH1, TH2]], s[:, [V, W1, W2]], p)


def lyapunov_coords(bodies, theta, vel, p: FlockParams) -> float:
    """L with the trailer coordinates independent (the form whose partials are f and g)."""
    return potentials_coords(bodies, theta, vel, p).L


def lyapunov(state: np.ndarray, p: FlockParams) -> float:
    """L(s) of model.md §3. Meaningful only inside the domain (`domain_violations`)."""
    return potentials(state, p).L


def domain_violations(
    state: np.ndarray, p: FlockParams, names=None, robot: int | None = None
) -> list[str]:
    """Every constraint of the domain of L that `state` violates, each named in words.

    With `robot`, only the constraints that involve that robot (see `violations.violations`).
    """
    from .violations import violations

    return [v.describe() for v in violations(state, p, names, robot)]
