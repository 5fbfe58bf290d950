"""Stop conditions of a run, shared by the in-process run and the world process.

A run ends as

- `converged`: leader inside its target disc and every speed below 1e-3;
- `contact`: bodies overlap in the true flock: the world's check of a tick, or an agent's own
  robot touching an obstacle inside its own integration (its own trajectory is true);
- `constraint`: a dynamic bound DC_s of a robot reached (the `Violation` names which), in the
  true flock or in an agent's integration of its own robot;
- `not_finite`: a state that is not a number;
- `prediction`: two robots overlap inside an agent's integration while its view was stale,
  and the true flock at the tick did not touch. It ends the run: from that step on the agent's
  control law is evaluated outside the domain of L (the barrier terms change sign), so the
  commands it applies are no longer the law of the paper. Only LbCS robots' agents end a run
  so (world/lockstep.py): a robot under another law (agents/controllers.py) is not evaluated on
  the barriers of L, and its stale-view overlaps are not reported as endings;
- `t_max`, or (distributed only) `agent_lost` / `agent_timeout` / `interrupted`;
- `implausible` (distributed only): a robot claimed a state it cannot have reached in one period
  from its previous one (world/referee.py, docs/model.md "What the world accepts as a robot's
  motion"). The run ends at the last plausible row: the claimed one is not the robot's truth;
- `controller_import` / `controller_shape` / `controller_nonfinite` / `controller_error`: a
  robot's control law could not be imported or built, returned something that is not 3
  accelerations or not finite, or raised (agents/controllers.py). The run ends at the last
  complete tick: no period was computed from it.

A robot-robot overlap an agent meets while every agent's view was current under a model that
integrates its peers is a `contact`: every agent then integrates the true flock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..agents.params import FlockParams
from ..agents.peer_models import get as peer_model_of
from ..agents.violations import (
    BODY_NAMES,
    CONTROLLER_KINDS,
    DC_NAMES,
    Clearances,
    Violation,
    true_violations,
    violations,
)

REST_SPEED = 1e-3
OUTCOMES = (
    "converged",
    "contact",
    "constraint",
    "not_finite",
    "prediction",
    "t_max",
    "agent_lost",
    "agent_timeout",
    "implausible",
    "recorder_lost",
    "world_lost",
    "interrupted",
    *CONTROLLER_KINDS,
)
FAILURES = ("contact", "constraint", "not_finite", "prediction")  # endings at a broken barrier


@dataclass(frozen=True)
class Ending:
    """How and when a run ended; `violations` the broken barriers behind a failure ending,
    the deciding one first."""

    outcome: str
    tick: int
    t: float
    reason: str
    violations: tuple[Violation, ...] = ()

    @property
    def violation(self) -> Violation | None:
        return self.violations[0] if self.violations else None


def fault_ending(tick: int, t: float, reports: Sequence[Violation]) -> Ending | None:
    """The ending at tick `tick` (time t) when an agent's answer to it reports a failed control
    law (the one the failing robot's own agent reported first, if it did), else None."""
    faults = [v for v in reports if v.kind in CONTROLLER_KINDS]
    if not faults:
        return None
    faults.sort(key=lambda v: v.detected_by != v.robots[0])  # the robot's own agent first
    first = faults[0]
    reason = f"{first.describe()} (in {first.detected_by}'s process)"
    return Ending(first.kind, tick, t, reason, tuple(faults))


def converged(state: np.ndarray, p: FlockParams) -> bool:
    """Leader within its target disc (radius rt_1) and the whole flock at rest (model.md §8)."""
    lead = state[0]
    dist = math.hypot(lead[0] - p.target[0], lead[1] - p.target[1])
    return dist <= p.target_radius and float(np.max(np.abs(state[:, 4:7]))) < REST_SPEED


NEAR = 1e-9  # relative slack of the kernels' convergence pre-test (check_tick decides)


def convergence(p: FlockParams) -> np.ndarray:
    """The kernels' pre-test of convergence (`kernel.lockstep`, `kernel.batch_step`, the
    world's `world_tick`): the leader's target x, y, its disc's radius with a slack of NEAR, the
    rest speed (rows that pass go to `check_tick`, which decides)."""
    radius = p.target_radius
    return np.array([p.target[0], p.target[1], radius * (1 + NEAR) + NEAR, REST_SPEED])


def views_exact(peer_model: str, peer_age: np.ndarray) -> bool:
    """True when every agent integrated the true flock over the period: every row it used was
    current and its model then integrates the true flock (its `exact_when_current` trait)."""
    return peer_model_of(peer_model).exact_when_current and not np.any(np.asarray(peer_age))


def outcome_of(v: Violation, exact: bool = True) -> str:
    """The ending a violation stands for (`prediction` for a robot-robot overlap met inside an
    agent's integration from a stale view)."""
    if v.kind == "contact" and v.between_robots and v.detected_by != "world" and not exact:
        return "prediction"
    return v.kind


_SEVERITY = {"contact": 0, "not_finite": 1, "constraint": 2, "prediction": 3}


def _ending(found: Sequence[Violation], tick: int, exact: bool, where: str) -> Ending:
    ranked = sorted(found, key=lambda v: (_SEVERITY[outcome_of(v, exact)], v.t))
    first = ranked[0]
    outcome = outcome_of(first, exact)
    reason = first.describe()
    if first.detected_by != "world":
        what = "prediction" if outcome == "prediction" else "integration"
        reason += f" (inside {first.detected_by}'s {what}{where})"
    return Ending(outcome, tick, first.t, reason, tuple(ranked))


def _from_clearances(clear: Clearances, ids: Sequence[str], t: float) -> Violation:
    """A violation read off the closest approaches (when the potentials found none)."""
    if clear.robot <= 0:
        return Violation("contact", (ids[clear.robot_i], ids[clear.robot_j]),
                         (BODY_NAMES[clear.body_i], BODY_NAMES[clear.body_j]),
                         value=clear.robot, t=t)  # fmt: skip
    if clear.obstacle <= 0:
        return Violation("contact", (ids[clear.obstacle_robot],),
                         (BODY_NAMES[clear.obstacle_body],), clear.obstacle_index + 1,
                         value=clear.obstacle, t=t)  # fmt: skip
    bound = DC_NAMES[clear.dynamic_bound]
    return Violation("constraint", (ids[clear.dynamic_robot],), constraint=bound,
                     value=clear.dynamic, t=t)  # fmt: skip


def _violations(state, p: FlockParams, ids, geometry) -> list[Violation]:
    if geometry is None:
        return violations(state, p, ids)
    return true_violations(state, p, geometry, ids)


def check_tick(
    tick: int,
    t: float,
    state: np.ndarray,
    clear: np.ndarray,
    p: FlockParams,
    ids: list[str],
    last_tick: int,
    reports: Sequence[Violation] = (),
    *,
    exact: bool = False,
    geometry: np.ndarray | None = None,
) -> Ending | None:
    """The ending at this tick, if any.

    `reports`: the violations agents met inside their own integration over the period that
    ended at this tick (timed, `detected_by` the agent); `exact`: every agent integrated the
    true flock over that period (`views_exact`); `geometry`: each robot's true hl, h, r1, r2
    (`agents.plant.true_geometry`) when they differ from the nominal ones, for the contacts
    (`clear` then measured with it too, `kernel.clearances` with a geometry)."""
    if not np.isfinite(state).all():
        found = [v.at(t, "world") for v in _violations(state, p, ids, geometry)]
        return _ending(found or [Violation("not_finite", (ids[0],), t=t)], tick, exact, "")
    c = Clearances.from_array(clear)
    if not c.inside:
        found = [v.at(t, "world") for v in _violations(state, p, ids, geometry)]
        return _ending(found or [_from_clearances(c, ids, t)], tick, exact, "")
    if reports:
        where = "" if exact else ", from a stale view; the true flock did not touch at the tick"
        return _ending(list(reports), tick, exact, where)
    if converged(state, p):
        return Ending("converged", tick, t, "leader in its target disc and the flock at rest")
    if tick >= last_tick:
        return Ending("t_max", tick, t, f"reached t_max = {t:g}")
    return None
