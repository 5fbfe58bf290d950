"""The flock's parameters as the control law needs them: geometry, gains, limits, targets.

`FlockParams` is built by `trailerflock.world.scenario.Scenario.flock_params()` and is the only
thing the numerical core needs besides the state. `packed()` turns it into the flat arrays the
compiled kernels take.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Indices into the packed scalar vector (see FlockParams.packed).
HALF_L1, H, R1, R2, ALPHA, BETA = 0, 1, 2, 3, 4, 5
GAMMA1, GAMMA2, GAMMA3, GAMMA4 = 6, 7, 8, 9
DELTA1, DELTA2, DELTA3 = 10, 11, 12
VMAX, W1MAX, W2MAX, THMAX = 13, 14, 15, 16
TX, TY = 17, 18
N_SCALARS = 19

STATE_FIELDS = ("x", "y", "theta1", "theta2", "v", "omega1", "omega2")
X, Y, TH1, TH2, V, W1, W2 = range(7)


def protective_radii(L1: float, L2: float, w: float, eps1: float, eps2: float, c: float):
    """Radii (r1, r2) of the discs that protect tractor and trailer (model.md §1)."""
    r1 = 0.5 * math.sqrt((L1 + 2 * eps1) ** 2 + (w + 2 * eps2) ** 2)
    r2 = 0.5 * math.sqrt((L2 - 2 * c) ** 2 + (w + 2 * eps2) ** 2)
    return r1, r2


def omega1_limit(v_max: float, L1: float, phi_max: float) -> float:
    """Bound v_max/|rho_min| on the tractor's angular rate; infinite for phi_max = pi/2.

    rho_min = L1 / tan(phi_max). At phi_max = pi/2 steering is unbounded and the constraint
    disappears; tan(pi/2) must not leak through as a huge finite number.
    """
    if abs(phi_max - math.pi / 2) < 1e-12:
        return math.inf
    return v_max * math.tan(phi_max) / L1


@dataclass(frozen=True)
class FlockParams:
    """Everything the control law of robot i needs apart from the flock's state."""

    L1: float
    L2: float
    w: float
    eps1: float
    eps2: float
    c: float
    alpha: float
    beta: float
    gamma: tuple[float, float, float, float]
    delta: tuple[float, float, float]
    v_max: float
    phi_max: float
    omega2_max: float
    theta_max: float
    target: tuple[float, float]
    target_radius: float
    offsets: np.ndarray  # (n, 2): ghost offsets (a_i, b_i); row 0 (the leader) unused
    headings: np.ndarray  # (n, 2): final headings (p_i3, p_i4)
    obstacles: np.ndarray  # (q, 3): x, y, radius

    @property
    def n(self) -> int:
        return int(self.offsets.shape[0])

    @property
    def d(self) -> float:
        return self.eps1 + self.c

    @property
    def h(self) -> float:
        """Distance from the hitch to the trailer's centre, L2/2 + d."""
        return self.L2 / 2 + self.d

    @property
    def radii(self) -> tuple[float, float]:
        return protective_radii(self.L1, self.L2, self.w, self.eps1, self.eps2, self.c)

    @property
    def omega1_max(self) -> float:
        return omega1_limit(self.v_max, self.L1, self.phi_max)

    def packed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(scalars, offsets, headings, obstacles) as contiguous float64 arrays for the kernels."""
        r1, r2 = self.radii
        sc = np.zeros(N_SCALARS)
        sc[HALF_L1] = self.L1 / 2
        sc[H] = self.h
        sc[R1], sc[R2] = r1, r2
        sc[ALPHA], sc[BETA] = self.alpha, self.beta
        sc[GAMMA1 : GAMMA4 + 1] = self.gamma
        sc[DELTA1 : DELTA3 + 1] = self.delta
        sc[VMAX] = self.v_max
        sc[W1MAX] = self.omega1_max
        sc[W2MAX] = self.omega2_max
        sc[THMAX] = self.theta_max
        sc[TX], sc[TY] = self.target
        obst = np.ascontiguousarray(self.obstacles, dtype=np.float64).reshape(-1, 3)
        return (
            sc,
            np.ascontiguousarray(self.offsets, dtype=np.float64),
            np.ascontiguousarray(self.headings, dtype=np.float64),
            obst,
        )
