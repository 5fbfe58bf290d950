"""A played robot's step as trailerflock's own agent computes it, for a ROS 2 node.

A node that plays robot A3 through the bridge (docs/ros2.md) gets A3's view on `NS/A3/view`
and answers on `NS/A3/answer`. `AgentStep(scenario, "A3").answer(view)` is that answer under the
run's law and peer model, computed by the same code as A3's agent process (agents/agent.py,
the compiled kernel): a node that uses it makes the run bit for bit the run without ROS. A node
with a controller of its own computes the answer itself instead (the layouts are in
`topics.VIEW_COLUMNS`, `topics.VIEW_HEADER` and `topics.ANSWER_FIELDS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..agents.agent import Agent
from ..scenario import InputError, load


class AgentStep:
    """Robot `robot`'s periods, one per view, in tick order (its peer model and plant keep
    state from one period to the next, as in its agent)."""

    def __init__(self, scenario: str | Path, robot: str):
        self.sc = sc = load(str(scenario))
        if robot not in sc.ids:
            raise InputError(f"{robot!r} is not a robot of {scenario} ({', '.join(sc.ids)})")
        self.me = sc.ids.index(robot)
        self.agent = Agent(sc, self.me, "ros2")
        self.last: tuple[int, list[float]] | None = None  # the last tick answered, the answer

    def answer(self, view: Sequence[float]) -> list[float]:
        """The answer (tick k + 1, the state of tick k + 1, sigma) to the view of tick k; the
        same answer again for a view delivered twice."""
        n = self.sc.n
        rows = np.asarray(view, dtype=np.float64).reshape(n + 1, 8)
        k = int(rows[0, 0])
        if self.last is not None and self.last[0] == k:
            return self.last[1]
        if int(rows[0, 2]) != self.me:
            raise InputError(f"a view of robot index {int(rows[0, 2])}, not {self.me}")
        states = np.ascontiguousarray(rows[1:, :7])
        used = rows[1:, 7].astype(np.int64)
        msg = self.agent.period(k, states, used)  # the agents' own period (its law, its plant)
        if self.agent.fault is not None:
            raise self.agent.fault
        out = [float(k + 1), *msg.state.tolist(), *msg.sigma.tolist()]
        self.last = (k, out)
        return out
