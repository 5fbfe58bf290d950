"""The pure agent: robot `me`'s side of the lockstep protocol, free of I/O.

Messages in (peers' states, the world's ticks), messages out (its own state for the next tick).
The agent process (`node.py`) and the in-process run drive the same objects, so the delay model
(`PeerBuffer`), the peer model and the reports exist once.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping

import numpy as np

from ..protocol.messages import AgentState, StateBlock, Tick
from . import _kernel
from .controllers import (
    Controller,
    ControllerFault,
    Knowledge,
    build,
    fresh,
    frozen,
    is_residual,
    sigma_of,
)
from .delay import PeerBuffer
from .peer_models import get as peer_model_of
from .plant import OwnPlant, PoseNoise
from .stepping import Action, Step, Stepper
from .violations import MAX_DETAIL, Violation, agent_violations


class Agent:
    """Robot `me`'s side of the lockstep protocol, free of I/O: messages in, messages out.

    `controllers` (robot index -> law object) replace the scenario's laws of those robots (the
    API's objects, in this process); the agent's models of its peers' laws are copies."""

    def __init__(
        self,
        scenario,
        me: int,
        run_id: str,
        realtime: bool = False,
        controllers: Mapping[int, Controller] | None = None,
    ):
        self.sc = scenario
        self.me = me
        self.run_id = run_id
        self.realtime = realtime
        params, dt, substeps = scenario.flock_params(), scenario.dt, scenario.substeps
        plant = scenario.robot_plant()
        # the robot is its plant (model.md §9): its own row follows it, every other the model
        own = None if plant.moves_as_model else OwnPlant.of(params, plant, me, dt, substeps)
        self.fault: ControllerFault | None = None  # a law that could not be built
        self.residual: tuple[Controller, str] | None = None  # its own residual law, if any
        laws = self._laws(scenario, me, controllers or {})
        self.stepper = Stepper(params, dt, substeps, own, laws, tuple(scenario.ids))
        self.noise = PoseNoise(plant, me) if plant.noisy else None
        start = scenario.start_state()
        self.buffer = PeerBuffer(me, scenario.comm_model(), start)
        self.own = start[me].copy()
        self.tick = 0  # the tick of self.own
        self.ticks: collections.deque[int] = collections.deque()
        self._robots = list(range(scenario.n))
        self.peer_model = peer_model_of(scenario.comm.peer_model).make(self.stepper, me)
        self._fast = self._fast_args()
        self._fast_out = np.empty(10)

    def _fast_args(self) -> tuple | None:
        """The arguments of `fast_tick`'s compiled call after (payload, run_id, tick, own), or
        None when this agent's tick is never the ordinary one `agent_tick` covers: a free-running
        agent, a link into it that is not ideal, a law other than the compiled LbCS (or one
        that failed to build), pose noise, or a plant that does not move as the model."""
        st = self.stepper
        if (self.realtime or not self.buffer.all_ideal or st.laws is not None or st.own is not None
                or self.residual is not None or self.fault is not None or self.noise is not None):
            return None
        code = peer_model_of(self.sc.comm.peer_model).code
        return (*st.packed, code, self.me, st.dt, st.substeps, float(self.sc.H), self.sc.n)

    def _laws(self, sc, me: int, given: Mapping[int, Controller]) -> list | None:
        """Each robot's sampled-data law as this agent runs it (its own) or models it (a peer,
        only under a model that integrates its peers' closed loop); None for LbCS (compiled),
        and for a residual law (compiled LbCS plus its residual: its own in `self.residual`, a
        peer's modelled as plain LbCS, agents/controllers.py)."""
        specs = sc.controllers()
        if all(spec.is_lbcs for spec in specs) and not given:
            return None
        moves_peers = peer_model_of(sc.comm.peer_model).closed_loop
        laws: list = []
        for j, spec in enumerate(specs):
            if j != me and not moves_peers:
                laws.append(None)
                continue
            if j in given:
                law, name = (given[j] if j == me else fresh(given[j])), type(given[j]).__name__
            elif spec.is_lbcs:
                laws.append(None)
                continue
            else:
                try:
                    law, name = build(spec, j, sc.ids[j]), spec.describe()
                except ControllerFault as exc:
                    self.fault = self.fault or exc
                    laws.append(None)
                    continue
            if is_residual(law):
                if j == me:
                    self.residual = (law, name)
                laws.append(None)
                continue
            laws.append((law, name))
        return laws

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

    def fast_tick(self, payload) -> bytes | None:
        """The encoded AgentState answering the Tick `payload` (bytes) in one compiled call
        (`agent_tick` in agents/_kernel.c), on the ordinary path: the lockstep Tick of this
        agent's own tick, bundling that tick's whole row, a period that stays inside the domain
        of L, nothing queued. None otherwise, with nothing changed: the caller then decodes the
        Tick and takes `on_tick` / `advance`, which give the same bytes on the ordinary path
        (tests/test_agent_tick.py) and decide everything else."""
        if self._fast is None or self.ticks:
            return None
        out = self._fast_out
        got = _kernel.agent_tick(payload, self.run_id, self.tick, self.own, *self._fast, out)
        if got is not None:
            self.own = out[:7].copy()
            self.tick += 1
        return got

    def ready(self) -> bool:
        """True if the next announced tick can be computed now (lockstep: all peers are in)."""
        if not self.ticks:
            return False
        return self.realtime or self.buffer.complete(self.ticks[0])

    def advance(self, action: Action | None = None) -> AgentState:
        """Compute the state for the tick after the next announced one (`action`: its robot's
        sigma over the period from outside its law, e.g. a learning environment's)."""
        k, view, used = self.next_view()
        return self.period(k, view, used, action)

    def period(
        self, k: int, view: np.ndarray, used: np.ndarray, action: Action | None = None
    ) -> AgentState:
        """The answer to tick k from the view `next_view` gave: its robot's period under its
        peer model, with `action` (or its residual law's residual) over it."""
        try:
            if self.fault is not None:
                raise self.fault
            if action is None and self.residual is not None:
                action = Action(self.me, self.residual_of(k, view, used), add=True)
            step = self.peer_model.advance(view, used, k, action)
        except ControllerFault as exc:
            return self._faulted(k, used, exc)
        state, sigma = step.state[self.me], step.sigma[self.me]
        return self.answer(k, used, state, sigma, report(self.sc, self.stepper, self.me, k, step),
                           plant=step.plant)  # fmt: skip

    def knowledge(self, k: int, view: np.ndarray, used: np.ndarray) -> Knowledge:
        """What its robot knows at tick k (`next_view`'s view, read-only, and the rows' ages)."""
        sc = self.sc
        seen, age = frozen(view, k - np.asarray(used, dtype=np.int64))
        return Knowledge(self.me, k, k * sc.H, sc.H, sc.dt, seen, age, self.stepper.params,
                         tuple(sc.ids))  # fmt: skip

    def residual_of(self, k: int, view: np.ndarray, used: np.ndarray) -> np.ndarray:
        """Its residual law's residual at tick k (checked: 3 finite numbers)."""
        law, name = self.residual
        return sigma_of(law, self.knowledge(k, view, used), name, "residual")

    def next_view(self) -> tuple[int, np.ndarray, np.ndarray]:
        """The next announced tick k, taken, and what this robot knows at it: the view (n, 7)
        under the run's links (its own row its true state; pose noise applied) and the tick of
        each row (-1: none). Whoever computes the period (this agent, or a program that plays
        the robot: ros2/bridge.py) then gives the result to `answer`."""
        k = self.ticks.popleft()
        if k != self.tick:
            raise RuntimeError(f"agent {self.me}: tick {k} announced while at tick {self.tick}")
        view, used = self.buffer.view(k, self.own)
        if self.noise is not None:
            self.noise.apply(view, used)
        return k, view, used

    def answer(
        self, k: int, used: np.ndarray, state: np.ndarray, sigma: np.ndarray,
        reports: tuple[dict, ...] = (), plant: np.ndarray | None = None,
    ) -> AgentState:  # fmt: skip
        """The AgentState of tick k + 1: the robot's `state` reached over the period from tick
        k and the `sigma` at its start, computed from the view whose row ticks are `used`."""
        self.own = np.array(state, dtype=np.float64)
        self.tick = k + 1
        used[self.me] = k
        return AgentState(
            self.run_id, self.me, self.tick, self.tick * self.sc.H, self.own,
            np.array(sigma, dtype=np.float64), used, reports, plant=plant,
        )  # fmt: skip

    def _faulted(self, k: int, used: np.ndarray, exc: ControllerFault) -> AgentState:
        """The answer to tick k when a law failed: the state of tick k (no period was computed)
        with the fault as its report; the world ends the run at tick k (rules.fault_ending)."""
        self.fault = exc
        self.tick = k + 1
        used[self.me] = k
        return AgentState(
            self.run_id, self.me, self.tick, self.tick * self.sc.H, self.own, np.zeros(3), used,
            (fault_report(self.sc, self.me, k, exc),),
        )


def fault_report(scenario, me: int, k: int, exc: ControllerFault) -> dict:
    """A controller's fault as a report (a `Violation` map whose kind is the outcome)."""
    ids = scenario.ids
    return Violation(
        exc.outcome, (ids[exc.robot],), t=k * scenario.H, detected_by=ids[me],
        detail=str(exc)[:MAX_DETAIL],
    ).as_dict()  # fmt: skip


def report(scenario, stepper: Stepper, me: int, k: int, step: Step) -> tuple[dict, ...]:
    """What agent `me` reports of its step from tick `k`: the violations of the domain of L that
    involve its robot, met inside its integration (as `Violation.as_dict()` maps)."""
    if step.bad_step < 0 or step.bad_state is None:
        return ()
    t = k * scenario.H + (step.bad_step + 1) * scenario.dt
    found = agent_violations(step.bad_state, stepper.params, scenario.ids, me, t)
    return tuple(v.as_dict() for v in found)
