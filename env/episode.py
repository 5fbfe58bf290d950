"""One episode of a flock in which some robots act from outside their law: the engine under
every environment of this package, free of the Gymnasium and PettingZoo interfaces.

It is the in-process run (experiment/inprocess.py) split at the moment of decision: the same
`AgentFlock` (each robot its own `Agent`, with the run's seeded links, peer model and plant)
announces a tick and returns each agent's view (`announce`); the learners' actions are given to
their agents' periods (`answer`, `stepping.Action`); the world's `Lockstep` checks and logs the
row and names the ending. With no action at all (or a zero residual) an episode is therefore
`tf.run` of the same scenario bit for bit, arrays and ending.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..agents.controllers import residual_kinds
from ..agents.stepping import Action
from ..experiment.inprocess import AgentFlock, Observer, View
from ..scenario import Scenario
from ..world.assembler import Row, start_row
from ..world.lockstep import Lockstep
from ..world.rules import Ending
from . import observation
from .reward import StepData

MODES = ("residual", "sigma")


def learner_laws(ids: Sequence[str], learners: Sequence[int], mode: str) -> dict[str, str]:
    """What the world is told of the learning robots' laws (Lockstep's `laws`): residual
    actions keep LbCS ("residual"), sigma actions replace it ("sampled")."""
    kind = "residual" if mode == "residual" else "sampled"
    return {ids[i]: kind for i in learners}


class Place:
    """Where an episode is: its last row and its ending (what `infos` and the final
    observation read; an `Episode` and the vector form's compiled `Track`)."""

    row: Row
    ending: Ending | None

    @property
    def tick(self) -> int:
        return self.row.tick

    @property
    def done(self) -> bool:
        return self.ending is not None


class Episode(Place):
    """Robots `learners` (indices) of `scenario` act at every tick; the others run their laws
    (`controllers`: robot index -> law object, as `inprocess.run` takes them).

    `mode` "residual": an action is added to the robot's LbCS sigma (re-evaluated at every RK4
    stage) and held over the tick; "sigma": it is the robot's sigma, held over the tick. Either
    way its peers model it by its scenario law (they do not know its actions)."""

    def __init__(
        self,
        scenario: Scenario,
        learners: Sequence[int],
        mode: str = "residual",
        controllers: Mapping[int, Any] | None = None,
        observers: Sequence[Observer] = (),
        q: int | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.sc, self.mode, self.learners = scenario, mode, tuple(learners)
        self.add = mode == "residual"
        self.flock = AgentFlock(scenario, controllers)
        laws = residual_kinds(scenario.ids, controllers or {})
        laws.update(learner_laws(scenario.ids, self.learners, mode))
        self.book = Lockstep(scenario, laws=laws)
        self.params = self.book.p
        self.observers = list(observers)
        self.row: Row = start_row(scenario)
        self.ending: Ending | None = self.book.take(self.row)
        self.views: list[View] = self.flock.announce(self.row) if self.ending is None else []
        self.q = len(scenario.obstacles) if q is None else q  # the discs an observation holds

    def knowledge(self, i: int):
        """What robot i knows at the current tick (`controllers.Knowledge`)."""
        v = self.views[i]
        return self.flock.agents[i].knowledge(v.tick, v.view, v.used)

    def observe(self, i: int, out: np.ndarray | None = None) -> np.ndarray:
        """Robot i's observation at the current tick (observation.encode of its knowledge)."""
        return observation.encode(self.knowledge(i), out, self.q)

    def step(self, actions: Mapping[int, np.ndarray]) -> StepData:
        """One tick: robot i's period with `actions[i]` (3,) (learners only); the world's row."""
        if self.ending is not None:
            raise RuntimeError("the episode has ended: reset it")
        n, H = self.sc.n, self.sc.H
        applied = np.full((n, 3), np.nan)
        acts: list[Action | None] = [None] * n
        for i, a in actions.items():
            applied[i] = a
            acts[i] = Action(i, applied[i].copy(), self.add)
        before = self.row
        log = self.book.log
        L_before = log.lyapunov[-1]
        nxt = self.flock.answer(self.views, acts)
        ending = self.book.take(nxt)
        failed_law = ending is not None and ending.tick < nxt.tick  # the row was not computed
        if not failed_law:
            self.row = nxt
            for ob in self.observers:
                ob.tick(before.tick, before.tick * H, before.state, nxt.sigma, L_before,
                        power=log.power[-1])  # fmt: skip
        self.ending = ending
        self.views = self.flock.announce(self.row) if ending is None else []
        return StepData.of(
            self.params, before.tick, self.row.t, before.state, self.row.state, nxt.sigma,
            applied, log.lyapunov[-1], np.asarray(log.clearance[-1]), ending, tuple(self.sc.ids),
        )  # fmt: skip

    def arrays(self) -> dict[str, np.ndarray]:
        """The episode's trajectory arrays, as `tf.run`'s Result has them (trajectory.npz)."""
        return self.book.arrays()

    def close(self) -> None:
        """Hand the observers the last row and the ending (as inprocess.run does)."""
        log = self.book.log
        if self.observers and len(log.sigma) < len(log.t):
            arrays = self.book.arrays()
            for ob in self.observers:
                ob.tick(len(log.t) - 1, log.t[-1], log.state[-1], arrays["sigma"][-1],
                        log.lyapunov[-1], power=np.nan)  # fmt: skip
        for ob in self.observers:
            if self.ending is not None and self.ending.outcome != "converged":
                ob.event(self.ending.tick, self.ending.t, self.ending.outcome, self.ending.reason)
            ob.close()
        self.observers = []
