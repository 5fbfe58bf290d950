"""Turning the agents' state messages into rows of the flock, tick by tick (world and recorder).

A row for tick k is complete when every agent's state for tick k is in. The message for tick k + 1
carries the sigma applied over [t_k, t_k + H) and the ticks of the peer states used for it, and,
when the robot does not move as the model, its plant (actuator output and disturbance, model.md
§9). Row 0 is the scenario's start state (`start_row`), which every agent knows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..agents.violations import Violation
from ..protocol import messages
from ..protocol.messages import AgentState, StateBlock
from ..scenario import Scenario


@dataclass(frozen=True)
class Row:
    tick: int
    t: float
    state: np.ndarray  # (n, 7) at this tick
    sigma: np.ndarray  # (n, 3) applied over the period that ended at this tick (zeros at tick 0)
    peer_age: np.ndarray  # (n,) largest age, in ticks, of the peer states each agent used
    reports: list[Violation]  # the violations agents met inside their integration
    states: StateBlock | None = None  # the agents' states, in agent order (None for row 0)
    plant: np.ndarray | None = None  # (n, 6) when every state carried its plant (AgentState.plant)

    @property
    def accel(self) -> np.ndarray:
        """(n, 3): the accelerations the robots really had over the period that ended at this
        tick: actuator output + disturbance from the plant, else sigma (the plant is the model)."""
        if self.plant is None:
            return self.sigma
        return self.plant[:, :3] + self.plant[:, 3:]


def start_row(scenario: Scenario) -> Row:
    """Row 0: the start state at t = 0, before any control was applied."""
    n = scenario.n
    return Row(0, 0.0, scenario.start_state(), np.zeros((n, 3)), np.zeros(n, np.int64), [])


def row_of_block(
    block: StateBlock, k: int, H: float, plant: np.ndarray | None = None
) -> Row:
    """The row of tick `k` from a block holding every agent's state for `k`, in agent order
    (`plant`: the states' plants, which a block does not carry)."""
    if k > 0 and block.peer_ticks is not None and block.peer_ticks.size:
        age = np.maximum(0, (k - 1) - block.peer_ticks.min(axis=1))
    else:  # row 0, or a bundle relayed without them (the recorder)
        age = np.zeros(len(block))
    reports = [Violation.from_dict(v) for _, rep in block.reports for v in rep]
    return Row(k, k * H, block.state, block.sigma, age.astype(np.int64), reports, block, plant)


def row_message(run_id: str, row: Row) -> messages.Row:
    """The Row message of a row the world took (its block; row 0 of a run that ended before
    every start state came in has none, and gets one from the start state)."""
    n = len(row.state)
    block = row.states
    if block is None:
        agent = np.arange(n)
        block = StateBlock(agent, np.full(n, row.tick), np.full(n, row.t), row.state, row.sigma)
    return messages.Row(run_id, row.tick, row.t, block, row.peer_age, row.plant)


def _plants(states: list[AgentState]) -> np.ndarray | None:
    """(m, 6): the states' plants, when every one carried its plant; else None."""
    if not states or any(s.plant is None for s in states):
        return None
    return np.concatenate([s.plant for s in states], dtype=np.float64).reshape(len(states), -1)


class Assembler:
    """Collects AgentState messages and hands out complete rows in tick order."""

    def __init__(self, n: int, H: float, first_tick: int = 0):
        self.n = n
        self.H = H
        self.next_tick = first_tick
        self._rows: dict[int, dict[int, AgentState]] = {}

    def add(self, msg: AgentState) -> None:
        if msg.tick < self.next_tick:
            return
        self._rows.setdefault(msg.tick, {}).setdefault(msg.agent, msg)

    @property
    def empty(self) -> bool:
        """No state of any tick is held."""
        return not self._rows

    def skip(self, tick: int) -> None:
        """Row `tick`, the next one, was taken elsewhere (world/fastlane.py): it is done."""
        if tick != self.next_tick or tick in self._rows:
            raise ValueError(f"row {tick} is not the next empty row {self.next_tick}")
        self.next_tick += 1

    def missing(self) -> list[int]:
        """Agents whose state for the next tick has not arrived."""
        got = self._rows.get(self.next_tick, {})
        return [i for i in range(self.n) if i not in got]

    def pop(self) -> Row | None:
        """The next complete row, or None if some agent's state for it is still missing."""
        k = self.next_tick
        got = self._rows.get(k)
        if got is None or len(got) < self.n:
            return None
        states = [got[i] for i in range(self.n)]
        block, plant = StateBlock.of(states), _plants(states)
        self._rows.pop(k, None)
        self.next_tick += 1
        return row_of_block(block, k, self.H, plant)
