"""What a learning robot observes: its knowledge at a tick (`controllers.Knowledge`) as one
flat float64 vector, and the bounds of that vector.

The layout (docs/env.md), for n robots and q obstacles, d = 12 + 8 n + 3 q numbers:

    own      7   its own true state x, y, θ1, θ2, v, ω1, ω2 (m, rad, m/s, rad/s)
    target   4   its ghost target (leader: the fixed target) and final headings (p_i1..p_i4)
    flock    7n  its view of the flock, robot order (its own row = own; each peer's row the
                 newest message its links delivered, as its agent uses it)
    ages     n   how many ticks old each row is (0 for its own)
    obstacles 3q x, y, radius of every disc (with `q` above the scenario's count, the rest
                 are (0, 0, 0): radius 0, no disc; for families whose disc count varies)
    t        1   the time of the tick (s)

The same function encodes a `Knowledge` for the environment and for a residual law that runs
a trained policy in any run (`PolicyLaw`), so a policy sees the same numbers in both.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..agents.controllers import Knowledge


def size(n: int, q: int) -> int:
    """The length of an observation of a flock of n robots among q obstacles."""
    return 12 + 8 * n + 3 * q


def layout(n: int, q: int) -> dict[str, slice]:
    """Each part's slice of an observation (the module docstring's table)."""
    return dict(_layout(n, q))


@functools.lru_cache(maxsize=64)
def _layout(n: int, q: int) -> tuple[tuple[str, slice], ...]:
    parts = (("own", 7), ("target", 4), ("flock", 7 * n), ("ages", n), ("obstacles", 3 * q),
             ("t", 1))  # fmt: skip
    out, at = [], 0
    for name, width in parts:
        out.append((name, slice(at, at + width)))
        at += width
    return tuple(out)


def encode(kn: Knowledge, out: np.ndarray | None = None, q: int | None = None) -> np.ndarray:
    """The observation of robot `kn.me` (float64, `size(n, q)`; q default the discs' count,
    a larger q pads with (0, 0, 0) rows)."""
    n, have = kn.n, len(kn.obstacles)
    q = have if q is None else q
    if have > q:
        raise ValueError(f"{have} discs do not fit an observation of {q}")
    own, target, flock, ages, obstacles, t = (s for _, s in _layout(n, q))
    obs = np.empty(size(n, q)) if out is None else out
    obs[own] = kn.flock[kn.me]
    obs[target] = kn.target
    obs[flock] = kn.flock.reshape(-1)
    obs[ages] = kn.ages
    split = obstacles.start + 3 * have
    obs[obstacles.start : split] = np.asarray(kn.obstacles).reshape(-1)
    obs[split : obstacles.stop] = 0.0  # padding: radius 0, no disc
    obs[t] = kn.t
    return obs


def bounds(n: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of an observation: ages >= 0 and t >= 0, everything else unbounded."""
    low, high = np.full(size(n, q), -np.inf), np.full(size(n, q), np.inf)
    part = layout(n, q)
    low[part["ages"]] = 0.0
    low[part["t"]] = 0.0
    return low, high


@dataclass
class PolicyLaw:
    """A policy (observation -> 3 numbers) as a residual law (agents/controllers.py): in any
    run its robot adds `policy(encode(knowledge))`, clipped to `bound`, to its LbCS sigma,
    held over the period, exactly what the environment's residual action does (`max_obstacles`
    as the environment's)."""

    policy: Callable[[np.ndarray], Any]
    bound: tuple[float, float, float] = (3.0, 6.0, 8.0)
    max_obstacles: int | None = None

    def residual(self, kn: Knowledge) -> np.ndarray:
        obs = encode(kn, q=self.max_obstacles)
        a = np.asarray(self.policy(obs), dtype=np.float64).reshape(3)
        b = np.asarray(self.bound, dtype=np.float64)
        return np.clip(a, -b, b)
