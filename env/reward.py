"""What one step of an episode gives a learner: the step's data, and the default reward.

`StepData` holds everything the world knows of the period that just ended (true states before
and after, sigma, the actions, L, the clearances, each robot's formation error and nearest
barrier, the ending); a reward is any callable `reward(data) -> n numbers` (robot order) or a
dict robot id -> number. `Reward` is the documented default (docs/env.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..agents.lyapunov import body_positions
from ..agents.params import FlockParams
from ..protocol.messages import FAULT_KINDS
from ..world.rules import FAILURES, Ending


@dataclass(frozen=True)
class StepData:
    """One period, from tick `tick` to tick + 1 (all arrays in robot order)."""

    tick: int
    t: float  # time at the end of the period, s
    before: np.ndarray  # (n, 7) true states at the start
    state: np.ndarray  # (n, 7) true states at the end
    sigma: np.ndarray  # (n, 3) sigma at the start of the period (as logged)
    actions: np.ndarray  # (n, 3) the actions applied (NaN rows: robots that do not learn)
    lyapunov: float  # L at the end
    clearance: np.ndarray  # (2,) the world's closest approaches at the end: robot-obstacle,
    # robot-robot (distance minus radii, m; as trajectory.npz)
    error_before: np.ndarray  # (n,) each robot's distance to its target at the start, m
    error: np.ndarray  # (n,) ... at the end
    nearest: np.ndarray  # (n,) each robot's smallest clearance to a disc or another robot, m
    ending: Ending | None  # the run's ending at this step, if it ended
    ids: tuple[str, ...]

    @classmethod
    def of(
        cls, p: FlockParams, tick: int, t: float, before: np.ndarray, state: np.ndarray,
        sigma: np.ndarray, actions: np.ndarray, lyapunov: float, clearance: np.ndarray,
        ending: Ending | None, ids: tuple[str, ...],
    ) -> StepData:  # fmt: skip
        """The step's data with the errors and nearest barriers measured on its flock `p`."""
        return cls(tick, t, before, state, sigma, actions, lyapunov, clearance,
                   formation_error(before, p), formation_error(state, p),
                   nearest_clearance(state, p), ending, ids)  # fmt: skip


def formation_error(
    state: np.ndarray, p: FlockParams, offsets: np.ndarray | None = None,
    target: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """(..., n) each robot's distance to its target: the leader's fixed target, a follower's
    ghost target (x_1 - a_i, y_1 - b_i) in the true flock (model.md §2). `state` (..., n, 7);
    `offsets` (..., n, 2) and `target` (..., 2), e.g. one per flock, replace p's."""
    off = p.offsets if offsets is None else offsets
    goal = state[..., :1, :2] - off  # (..., n, 2); offsets of the leader are 0
    goal[..., 0, :] = p.target if target is None else target
    return np.hypot(*np.moveaxis(state[..., :2] - goal, -1, 0))


def nearest_clearance(
    state: np.ndarray, p: FlockParams, obstacles: np.ndarray | None = None
) -> np.ndarray:
    """(..., n) each robot's smallest clearance (distance minus radii) from its two protective
    discs to any obstacle or any other robot's discs, in the nominal geometry, m. `obstacles`
    (..., q, 3), e.g. one set per flock padded with radius -inf rows (no disc), replace p's."""
    b = body_positions(state, p)  # (..., n, 2, 2)
    r = np.array(p.radii)
    n = state.shape[-2]
    best = np.full(state.shape[:-1], np.inf)
    ob = p.obstacles if obstacles is None else obstacles
    if ob.shape[-2]:
        at = ob[..., None, None, :, :]  # (..., 1, 1, q, 3)
        d = np.linalg.norm(b[..., :, :, None, :] - at[..., :2], axis=-1)  # (..., n, 2, q)
        c = d - r[:, None] - at[..., 2]
        best = np.minimum(best, c.min(axis=(-1, -2)))
    if n > 1:
        flat = b.reshape(*b.shape[:-3], 2 * n, 2)  # (..., 2n, 2): robot i body m at 2i + m
        d = np.linalg.norm(flat[..., :, None, :] - flat[..., None, :, :], axis=-1)
        rr = np.tile(r, n)
        c = d - rr[:, None] - rr[None, :]
        owner = np.repeat(np.arange(n), 2)
        c[..., owner[:, None] == owner[None, :]] = np.inf
        per_body = c.min(axis=-1).reshape(*c.shape[:-2], n, 2)
        best = np.minimum(best, per_body.min(axis=-1))
    return best


@dataclass(frozen=True)
class Reward:
    """The default reward of each learner (docs/env.md):

        progress * (e_i before - e_i after)                  formation-error progress, m
      - barrier * max(0, 1 - c_i / reach) ** 2               barrier proximity (c_i < reach m)
      + failure   if the episode ends in a failure (contact, constraint, not_finite,
                  prediction, a law's fault), for every learner
      + converged if it ends converged
    """

    progress: float = 1.0
    barrier: float = 1.0
    reach: float = 0.5
    failure: float = -10.0
    converged: float = 10.0

    def __call__(self, data: StepData) -> np.ndarray:
        r = self.terms(data.error_before, data.error, data.nearest)
        if data.ending is not None:
            r = r + self.end_bonus(data.ending.outcome)
        return r

    def terms(self, error_before: np.ndarray, error: np.ndarray, nearest: np.ndarray):
        """The progress and barrier terms, elementwise (any leading axes: many flocks)."""
        near = np.clip(1.0 - nearest / self.reach, 0.0, None)
        return self.progress * (error_before - error) - self.barrier * near**2

    def end_bonus(self, outcome: str) -> float:
        if outcome == "converged":
            return self.converged
        return self.failure if is_failure(outcome) else 0.0


def is_failure(outcome: str) -> bool:
    """A failure ending: a broken barrier or a law's fault (not converged, t_max, interrupted)."""
    return outcome in FAILURES or outcome in FAULT_KINDS
