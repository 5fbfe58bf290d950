"""Turning the agents' state messages into rows of the flock, tick by tick (world and recorder).

A row for tick k is complete when every agent's state for tick k is in. The message for tick k + 1
carries the sigma applied over [t_k, t_k + H) and the ticks of the peer states used for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..protocol.messages import AgentState


@dataclass(frozen=True)
class Row:
    tick: int
    t: float
    state: np.ndarray  # (n, 7) at this tick
    sigma: np.ndarray  # (n, 3) applied over the period that ended at this tick (zeros at tick 0)
    peer_age: np.ndarray  # (n,) largest age, in ticks, of the peer states each agent used
    reports: list[tuple[int, float, str]]  # (agent, time, text) of violations agents met
    msgs: tuple[AgentState, ...] = ()  # the agents' messages, in agent order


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

    def missing(self) -> list[int]:
        """Agents whose state for the next tick has not arrived."""
        got = self._rows.get(self.next_tick, {})
        return [i for i in range(self.n) if i not in got]

    def newest_complete(self) -> int:
        return self.next_tick - 1

    def pop(self) -> Row | None:
        """The next complete row, or None if some agent's state for it is still missing."""
        got = self._rows.get(self.next_tick)
        if got is None or len(got) < self.n:
            return None
        del self._rows[self.next_tick]
        k = self.next_tick
        self.next_tick += 1
        msgs = [got[i] for i in range(self.n)]
        state = np.array([m.state for m in msgs], dtype=np.float64)
        sigma = np.array([m.sigma for m in msgs], dtype=np.float64)
        prev = k - 1
        age = np.array([max(0, prev - min(m.peer_ticks)) if k > 0 else 0 for m in msgs])
        reports = [(m.agent, m.contact_t, m.contact) for m in msgs if m.contact]
        return Row(k, k * self.H, state, sigma, age, reports, tuple(msgs))
