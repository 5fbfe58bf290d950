"""The pure agent: robot `me`'s side of the lockstep protocol, free of I/O.

Messages in (peers' states, the world's ticks), messages out (its own state for the next tick).
The agent process (`node.py`) and the in-process run drive the same objects, so the delay model
(`PeerBuffer`), the peer model and the reports exist once.
"""

from __future__ import annotations

import collections

import numpy as np

from ..protocol.messages import AgentState, StateBlock, Tick
from .delay import PeerBuffer
from .plant import OwnPlant, PoseNoise
from .stepping import PeerModel, Step, Stepper, make_peer_model
from .violations import agent_violations


class Agent:
    """Robot `me`'s side of the lockstep protocol, free of I/O: messages in, messages out.

    `peer_model` replaces the scenario's (the in-process run shares one 'predict' step between
    agents whose views are the same)."""

    def __init__(
        self,
        scenario,
        me: int,
        run_id: str,
        realtime: bool = False,
        peer_model: PeerModel | None = None,
    ):
        self.sc = scenario
        self.me = me
        self.run_id = run_id
        self.realtime = realtime
        params, dt, substeps = scenario.flock_params(), scenario.dt, scenario.substeps
        plant = scenario.robot_plant()
        # the robot is its plant (model.md §9): its own row follows it, every other the model
        own = None if plant.moves_as_model else OwnPlant.of(params, plant, me, dt, substeps)
        self.stepper = Stepper(params, dt, substeps, own)
        self.noise = PoseNoise(plant, me) if plant.noisy else None
        start = scenario.start_state()
        self.buffer = PeerBuffer(me, scenario.comm_model(), start)
        self.own = start[me].copy()
        self.tick = 0  # the tick of self.own
        self.ticks: collections.deque[int] = collections.deque()
        self._robots = list(range(scenario.n))
        self.peer_model = peer_model or make_peer_model(scenario.comm.peer_model, self.stepper, me)

    def first_message(self) -> AgentState:
        """The start state (tick 0), published once before the first Tick."""
        n = self.sc.n
        return AgentState(
            self.run_id, self.me, 0, 0.0, self.own, np.zeros(3), np.zeros(n, np.int64)
        )

    def on_state(self, msg: AgentState) -> None:
        """A peer's state (p2p wire)."""
        self.buffer.receive(msg.agent, msg.tick, msg.state)

    def on_block(self, block: StateBlock) -> None:
        """Peers' states bundled in a Tick (relay wire)."""
        ticks = block.tick.tolist()
        n = len(ticks)
        if n == self.sc.n and ticks.count(ticks[0]) == n and block.agent.tolist() == self._robots:
            self.buffer.receive_row(ticks[0], block.state)  # a lockstep row
            return
        me, receive = self.me, self.buffer.receive
        for j, k, row in zip(block.agent.tolist(), block.tick.tolist(), block.state, strict=True):
            if j != me:
                receive(j, k, row)

    def on_tick(self, msg: Tick) -> None:
        """The world's Tick: its bundled states, then the tick to compute from."""
        if len(msg.states):
            self.on_block(msg.states)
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
        if self.noise is not None:
            self.noise.apply(view, used)
        step = self.peer_model.advance(view, used, k)
        self.own = step.state[self.me].copy()
        self.tick = k + 1
        used[self.me] = k
        return AgentState(
            self.run_id,
            self.me,
            self.tick,
            self.tick * self.sc.H,
            self.own,
            step.sigma[self.me].copy(),
            used,
            report(self.sc, self.stepper, self.me, k, step),
            plant=step.plant,
        )


def report(scenario, stepper: Stepper, me: int, k: int, step: Step) -> tuple[dict, ...]:
    """What agent `me` reports of its step from tick `k`: the violations of the domain of L that
    involve its robot, met inside its integration (as `Violation.as_dict()` maps)."""
    if step.bad_step < 0 or step.bad_state is None:
        return ()
    t = k * scenario.H + (step.bad_step + 1) * scenario.dt
    found = agent_violations(step.bad_state, stepper.params, scenario.ids, me, t)
    return tuple(v.as_dict() for v in found)
