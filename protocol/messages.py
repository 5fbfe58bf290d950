"""Message types on the wire (frozen dataclasses; :mod:`.codec` turns them into msgpack maps).

Every message carries ``schema`` (keyword-only, defaults to :data:`SCHEMA_VERSION`) and its
``run_id``. Floats are Python floats (float64 on the wire, bit-exact); vectors are tuples.
``codec.encode`` also accepts lists, numpy arrays and numpy scalars in the vector fields and
converts them; decoded messages always hold plain tuples, floats and ints.

Lockstep protocol: the world publishes ``Tick(k)`` once every agent's state for tick k is in;
each agent then integrates over one communication period and publishes its ``AgentState`` for
tick k + 1. Tick 0 is the start state at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

SCHEMA_VERSION = 1
STATE_DIM = 7  # x, y, theta1, theta2, v, omega1, omega2
SIGMA_DIM = 3  # sigma1, sigma2, sigma3

Vec = tuple[float, ...]


@dataclass(frozen=True, slots=True)
class AgentState:
    """Agent -> all: robot ``agent``'s state at tick ``tick`` (time ``t``).

    ``state`` is (x, y, theta1, theta2, v, omega1, omega2); ``sigma`` the control used to reach
    it. ``peer_ticks[j]`` is the tick of robot j's state the agent used (length n_agents; its own
    entry is its own previous tick; -1 means "none"). ``contact`` describes a barrier violation met
    inside the integration interval ("" if none) and ``contact_t`` when it happened.
    """

    KIND: ClassVar[str] = "agent_state"

    run_id: str
    agent: int
    tick: int
    t: float
    state: Vec
    sigma: Vec
    peer_ticks: tuple[int, ...]
    contact: str = ""
    contact_t: float = 0.0
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True)
class Tick:
    """World -> all: tick ``tick`` (time ``t``) has started; all states for it are in.

    ``states`` optionally bundles the newest state of each agent the world has (at most one per
    agent, none later than ``tick``; in lockstep all are for ``tick``). Agents that read their
    peers from the bundle receive one sample per tick instead of n - 1, which is several times
    faster over Zenoh in Python (see ``benchmarks/zenoh_baseline.py --bundle``). On the wire
    the bundled states omit ``type``, ``schema`` and ``run_id``, which the Tick carries.
    """

    KIND: ClassVar[str] = "tick"

    run_id: str
    tick: int
    t: float
    states: tuple[AgentState, ...] = ()
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True)
class Obstacles:
    """World -> all: the disc obstacles, each (x, y, radius) with radius > 0."""

    KIND: ClassVar[str] = "obstacles"

    run_id: str
    obstacles: tuple[tuple[float, float, float], ...]
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


@dataclass(frozen=True, slots=True)
class Stop:
    """World -> all: the run ended at ``tick``/``t`` with ``outcome`` (e.g. "converged").

    ``states`` optionally bundles the agents' states of the final tick, which no Tick announces
    (the recorder logs the last row from it)."""

    KIND: ClassVar[str] = "stop"

    run_id: str
    tick: int
    t: float
    outcome: str
    reason: str = ""
    states: tuple[AgentState, ...] = ()
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)


Message = Tick | AgentState | Obstacles | Stop
MESSAGE_TYPES: tuple[type, ...] = (Tick, AgentState, Obstacles, Stop)
