"""Message types on the wire (frozen dataclasses; :mod:`.codec` turns them into msgpack maps).

Every message carries ``schema`` (keyword-only, defaults to :data:`SCHEMA_VERSION`) and its
``run_id``. Numbers that travel every tick are numpy arrays (float64, and int32 for ticks and
agent indices; little-endian msgpack ``bin`` on the wire: bit-exact, one ``numpy.frombuffer`` to
read); the codec also accepts lists and tuples there when encoding. Decoded arrays are
read-only views of the payload.

Lockstep protocol: the world publishes ``Tick(k)`` once every agent's state for tick k is in;
each agent then integrates over one communication period and publishes its ``AgentState`` for
tick k + 1. Tick 0 is the start state at t = 0.

An agent's ``report`` lists the barrier violations its own integration met, each a small map
with str keys (``Violation.as_dict()`` of ``agents/violations.py``; the protocol layer keeps it a
map, the world rebuilds the records with ``Violation.from_dict``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

SCHEMA_VERSION = 3  # 3: the Row message (P/world/row) and Stop.announced
WIRES = ("relay", "p2p")  # relay: Ticks bundle every agent's state; p2p: agents hear each other
DEFAULT_AGENT_TIMEOUT = 10.0  # seconds an agent may take for one tick before the world ends the run
STATE_DIM = 7  # x, y, theta1, theta2, v, omega1, omega2
SIGMA_DIM = 3  # sigma1, sigma2, sigma3
PLANT_DIM = 6  # actuator (3), disturbance (3): agents.plant.PLANT_DIM, which the protocol is below
# what an agent's report entry may be: a barrier of L its integration broke, or a control law
# that failed (agents.violations names them; the fault kinds are the runs' outcomes too)
BARRIER_KINDS = ("contact", "constraint", "not_finite")
FAULT_KINDS = ("controller_import", "controller_shape", "controller_nonfinite", "controller_error")
REPORT_KINDS = (*BARRIER_KINDS, *FAULT_KINDS)

Report = tuple[Mapping[str, Any], ...]


def _same(a: Any, b: Any) -> bool:
    """Bitwise equality of message fields: float arrays by shape and float64 bytes (so -0.0 and
    0.0 differ, and a NaN equals itself), integer arrays by value (their width is the wire's)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if a is None or b is None:
            return False
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or (a.dtype.kind == "f") != (b.dtype.kind == "f"):
            return False
        if a.dtype.kind == "f":
            return a.astype(np.float64).tobytes() == b.astype(np.float64).tobytes()
        return bool(np.array_equal(a, b))
    return a == b


class _Equal:
    """`==` field by field, arrays bit for bit (dataclass equality cannot compare arrays)."""

    __slots__ = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, slots=True, eq=False)
class AgentState(_Equal):
    """Agent -> all: robot ``agent``'s state at tick ``tick`` (time ``t``).

    ``state`` (7,) is (x, y, theta1, theta2, v, omega1, omega2); ``sigma`` (3,) the control used
    to reach it. ``peer_ticks[j]`` (n,) is the tick of robot j's state the agent used (its own
    entry is its own previous tick; -1 means "none"). ``report``: the violations met inside the
    integration interval (empty if none), as maps. ``plant`` (6,), sent only when the robot does
    not move as the model (docs/model.md §9): its actuator output at the start of the period
    this message ends (3) and the disturbance of that period's first RK4 step (3); None: absent
    from the wire.
    """

    KIND: ClassVar[str] = "agent_state"

    run_id: str
    agent: int
    tick: int
    t: float
    state: np.ndarray
    sigma: np.ndarray
    peer_ticks: np.ndarray
    report: Report = ()
    plant: np.ndarray | None = None
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True, eq=False)
class StateBlock(_Equal):
    """Several agents' states as one set of arrays: row r is agent ``agent[r]``, agents in
    increasing order. ``peer_ticks`` and ``reports`` ((agent, report) for the agents whose report
    is not empty) are the world's: a Tick or Stop carries only agent, tick, t, state and sigma,
    all that its receivers use (`carried()`), so they decode as None and (). The states' ``plant``
    is not in a block (`of()` leaves it out): peers do not know each other's plant, so no Tick
    carries it; the world's rows keep it (`world.assembler.Row.plant`)."""

    agent: np.ndarray  # (m,) int
    tick: np.ndarray  # (m,) int
    t: np.ndarray  # (m,) float64
    state: np.ndarray  # (m, 7) float64
    sigma: np.ndarray  # (m, 3) float64
    peer_ticks: np.ndarray | None = None  # (m, n) int
    reports: tuple[tuple[int, Report], ...] = ()

    def carried(self) -> StateBlock:
        """The block as a Tick or Stop carries it on the wire."""
        return StateBlock(self.agent, self.tick, self.t, self.state, self.sigma)

    def __len__(self) -> int:
        return int(self.agent.shape[0])

    @staticmethod
    def of(states: Sequence[AgentState]) -> StateBlock:
        """The block of ``states`` (one per agent, in increasing agent order)."""
        if not states:
            return EMPTY_BLOCK
        m = len(states)
        return StateBlock(
            np.array([s.agent for s in states], dtype=np.int64),
            np.array([s.tick for s in states], dtype=np.int64),
            np.array([s.t for s in states], dtype=np.float64),
            np.concatenate([s.state for s in states], dtype=np.float64).reshape(m, STATE_DIM),
            np.concatenate([s.sigma for s in states], dtype=np.float64).reshape(m, SIGMA_DIM),
            np.concatenate([s.peer_ticks for s in states], dtype=np.int64).reshape(m, -1),
            tuple((s.agent, tuple(s.report)) for s in states if s.report),
        )

    def states(self, run_id: str) -> tuple[AgentState, ...]:
        """The block as one AgentState per row."""
        reports = dict(self.reports)
        none = np.zeros(0, np.int64)
        return tuple(
            AgentState(
                run_id,
                a,
                k,
                t,
                self.state[r],
                self.sigma[r],
                none if self.peer_ticks is None else self.peer_ticks[r],
                reports.get(a, ()),
            )
            for r, (a, k, t) in enumerate(
                zip(self.agent.tolist(), self.tick.tolist(), self.t.tolist(), strict=True)
            )
        )


EMPTY_BLOCK = StateBlock(
    np.zeros(0, np.int64),
    np.zeros(0, np.int64),
    np.zeros(0),
    np.zeros((0, STATE_DIM)),
    np.zeros((0, SIGMA_DIM)),
)


@dataclass(frozen=True, slots=True, eq=False)
class Tick(_Equal):
    """World -> all: tick ``tick`` (time ``t``) has started; all states for it are in.

    ``states`` bundles the newest state of each agent the world has (at most one per agent, none
    later than ``tick``; in lockstep all are for ``tick``), so that an agent receives one sample
    per tick instead of n - 1 (the relay wire); on the p2p wire it is empty.
    """

    KIND: ClassVar[str] = "tick"

    run_id: str
    tick: int
    t: float
    states: StateBlock = field(default_factory=lambda: EMPTY_BLOCK)
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True, eq=False)
class Obstacles(_Equal):
    """World -> all: the disc obstacles, each (x, y, radius) with radius > 0."""

    KIND: ClassVar[str] = "obstacles"

    run_id: str
    obstacles: tuple[tuple[float, float, float], ...]
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True, eq=False)
class Stop(_Equal):
    """World -> all: the run ended at ``tick``/``t`` with ``outcome`` (e.g. "converged").

    ``states`` bundles the agents' states of the final tick, which no Tick announces.
    ``announced`` is the last Tick the world published (-1: none), so that a subscriber knows
    which Ticks it should have (0..announced); the rows of the run are 0..``tick``."""

    KIND: ClassVar[str] = "stop"

    run_id: str
    tick: int
    t: float
    outcome: str
    reason: str = ""
    states: StateBlock = field(default_factory=lambda: EMPTY_BLOCK)
    announced: int = -1
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True, eq=False)
class Row(_Equal):
    """World -> listeners: row ``tick`` of the run as the world took it (trajectory.npz's row),
    on ``P/world/row``, which the world keeps for the whole run (docs/wire.md, "History").

    ``states``: every robot's state at ``tick`` (agents 0..n-1) and the sigma applied over the
    period that ended there (zeros at tick 0); ``peer_age`` (n,): the age in ticks of the
    oldest peer state each agent used for it; ``plant`` (n, 6): the robots' actuator outputs
    and disturbances (AgentState.plant) when they do not move as the model, else None."""

    KIND: ClassVar[str] = "row"

    run_id: str
    tick: int
    t: float
    states: StateBlock
    peer_age: np.ndarray
    plant: np.ndarray | None = None
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


Message = Tick | AgentState | Obstacles | Stop | Row
MESSAGE_TYPES: tuple[type, ...] = (Tick, AgentState, Obstacles, Stop, Row)
