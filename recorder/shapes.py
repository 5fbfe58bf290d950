"""The drawn shapes of the robots (no Rerun import): the recording's and the ROS 2 markers'."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..world import events as ev

if TYPE_CHECKING:
    from ..agents.params import FlockParams


def outlines(state: np.ndarray, p: FlockParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed outlines (..., n, 5, 2) of tractors and trailers, and drawbars (..., n, 2, 2).

    Tractor: L1 x w rectangle centred at (x, y), heading theta1; trailer: L2 x w rectangle at the
    trailer centre, heading theta2; drawbar: hitch (tractor rear axle) to the trailer's front.
    """
    s = np.asarray(state, dtype=np.float64)
    b = ev.bodies(s, p)
    u1 = np.stack([np.cos(s[..., 2]), np.sin(s[..., 2])], axis=-1)
    u2 = np.stack([np.cos(s[..., 3]), np.sin(s[..., 3])], axis=-1)
    corners = np.array([(1, 1), (1, -1), (-1, -1), (-1, 1), (1, 1)], dtype=np.float64)

    def rect(centre: np.ndarray, u: np.ndarray, length: float) -> np.ndarray:
        nrm = np.stack([-u[..., 1], u[..., 0]], axis=-1)
        along = corners[:, 0, None] * (length / 2) * u[..., None, :]
        across = corners[:, 1, None] * (p.w / 2) * nrm[..., None, :]
        return centre[..., None, :] + along + across

    hitch = b[..., 0, :] - p.L1 / 2 * u1
    bar = np.stack([hitch, hitch - p.d * u2], axis=-2)
    return rect(b[..., 0, :], u1, p.L1), rect(b[..., 1, :], u2, p.L2), bar
