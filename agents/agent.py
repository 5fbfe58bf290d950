"""The pure agent: robot `me`'s side of the lockstep protocol, free of I/O.

Messages in (peers' states, the world's ticks), messages out (its own state for the next tick).
The agent process (`node.py`) and the in-process run drive the same objects.
"""

from __future__ import annotations

import collections

from ..protocol.messages import AgentState, Tick
from .delay import PeerBuffer
from .lyapunov import domain_violations
from .stepping import Stepper, make_peer_model


class Agent:
    """Robot `me`'s side of the lockstep protocol, free of I/O: messages in, messages out."""

    def __init__(self, scenario, me: int, run_id: str, realtime: bool = False):
        self.sc = scenario
        self.me = me
        self.run_id = run_id
        self.realtime = realtime
        self.stepper = Stepper(scenario.flock_params(), scenario.dt, scenario.substeps)
        start = scenario.start_state()
        self.buffer = PeerBuffer(me, scenario.comm_model(), start)
        self.own = start[me].copy()
        self.tick = 0  # the tick of self.own
        self.ticks: collections.deque[int] = collections.deque()
        self.peer_model = make_peer_model(scenario.comm.peer_model, self.stepper, me)

    def first_message(self) -> AgentState:
        n = self.sc.n
        return AgentState(
            self.run_id, self.me, 0, 0.0, tuple(self.own), (0.0, 0.0, 0.0), tuple([0] * n)
        )

    def on_state(self, msg: AgentState) -> None:
        self.buffer.receive(msg.agent, msg.tick, msg.state)

    def on_tick(self, msg: Tick) -> None:
        if msg.tick >= self.tick and (not self.ticks or msg.tick > self.ticks[-1]):
            self.ticks.append(msg.tick)

    def ready(self) -> bool:
        """True if the next announced tick can be computed now (lockstep: all peers are in)."""
        if not self.ticks:
            return False
        return self.realtime or self.buffer.complete(self.ticks[0])

    def advance(self) -> AgentState:
        """Compute the state for the tick after the next announced one."""
        k = self.ticks.popleft()
        if k != self.tick:
            raise RuntimeError(f"agent {self.me}: tick {k} announced while at tick {self.tick}")
        view, used = self.buffer.view(k, self.own)
        step = self.peer_model.advance(view, used, k)
        contact, contact_t = "", 0.0
        if step.bad_step >= 0 and step.bad_state is not None:
            p = self.stepper.params
            problems = domain_violations(step.bad_state, p, self.sc.ids, robot=self.me)
            if problems:
                contact = "; ".join(problems)
                contact_t = k * self.sc.H + (step.bad_step + 1) * self.sc.dt
        self.own = step.state[self.me].copy()
        self.tick = k + 1
        used = used.copy()
        used[self.me] = k
        return AgentState(
            self.run_id,
            self.me,
            self.tick,
            self.tick * self.sc.H,
            tuple(self.own.tolist()),
            tuple(step.sigma[self.me].tolist()),
            tuple(int(u) for u in used),
            contact,
            contact_t,
        )
