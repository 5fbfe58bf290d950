"""msgpack codec for :mod:`.messages`, with strict validation on decode.

Wire form: a msgpack map ``{"type": KIND, "schema": 3, "run_id": ..., <field>: <value>, ...}``
with exactly the dataclass fields (an AgentState's ``plant`` only when it has one: the key is
optional, absent for a robot that moves as the model). Per-tick numbers travel as little-endian
``bin`` blocks (float64 and int32, bit-exact) read with one ``numpy.frombuffer`` each; a
Tick's or Stop's ``states`` is one block map for all agents (:class:`~.messages.StateBlock`).
Validation stays cheap and complete: lengths, schema, run id, agent range and order, tick
bounds, finite values, and the shape of agents' reports (a short list of small maps with str
keys).

``decode`` raises :class:`DecodeError` (its ``reason`` is one of :data:`REASONS`) for anything
wrong. Inside Zenoh callbacks use :func:`decode_or_count`, which never raises: it counts the
drop in a :class:`DropCounter` and returns None.
"""

from __future__ import annotations

import logging
import operator
import sys
import threading
from collections.abc import Callable
from math import isfinite
from typing import Any, TypeVar

import msgpack
import numpy as np

try:  # the compiled checker of well-formed per-tick messages (little-endian hosts)
    from . import _wire

    if sys.byteorder != "little":
        _wire = None
except ImportError:  # pragma: no cover - a source tree without the built extension
    _wire = None
from .messages import (
    EMPTY_BLOCK,
    MESSAGE_TYPES,
    PLANT_DIM,
    REPORT_KINDS,
    SCHEMA_VERSION,
    SIGMA_DIM,
    STATE_DIM,
    AgentState,
    Message,
    Obstacles,
    Row,
    StateBlock,
    Stop,
    Tick,
)

log = logging.getLogger(__name__)

NOT_MSGPACK = "not_msgpack"
NOT_MAP = "not_map"
BAD_SCHEMA = "bad_schema"
WRONG_TYPE = "wrong_type"
WRONG_RUN = "wrong_run"
BAD_FIELDS = "bad_fields"
BAD_VALUE = "bad_value"
UNKNOWN_AGENT = "unknown_agent"
INTERNAL = "internal"
REASONS = (
    NOT_MSGPACK,
    NOT_MAP,
    BAD_SCHEMA,
    WRONG_TYPE,
    WRONG_RUN,
    BAD_FIELDS,
    BAD_VALUE,
    UNKNOWN_AGENT,
    INTERNAL,
)

MAX_REPORTS = 64  # violations in one agent's report
MAX_REPORT_KEYS = 16
MAX_TEXT = 200  # characters of a str in a report

M = TypeVar("M", Tick, AgentState, Obstacles, Stop, Row)
F8, I4 = np.dtype("<f8"), np.dtype("<i4")  # ticks and agent indices fit in 32 bits


class DecodeError(ValueError):
    """A payload that is not a valid message for this run; ``reason`` is a short category."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if len(detail) > 300:  # a hostile payload must not make huge log lines
            detail = detail[:300] + "..."
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# ---------------------------------------------------------------- validation helpers

_FLOAT_TYPES = {n: (float,) * n for n in range(16)}
_SCALARS = (str, int, float, bool, type(None))


def _bad(detail: str) -> DecodeError:
    return DecodeError(BAD_VALUE, detail)


def _int(d: dict, name: str, low: int = 0) -> int:
    v = d[name]
    if type(v) is not int or v < low:
        raise _bad(f"{name} must be an int >= {low}, got {v!r}")
    return v


def _finite(d: dict, name: str) -> float:
    v = d[name]
    if type(v) is not float or not isfinite(v):
        raise _bad(f"{name} must be a finite float, got {v!r}")
    return v


def _str(d: dict, name: str) -> str:
    v = d[name]
    if type(v) is not str:
        raise _bad(f"{name} must be a str, got {type(v).__name__}")
    return v


def _block(d: dict, name: str, dtype: np.dtype, count: int | None) -> np.ndarray:
    """A bin field of ``count`` values of ``dtype`` (any whole number if None), read-only."""
    v = d[name]
    if type(v) is not bytes:
        raise _bad(f"{name} must be a bin of {dtype.str} values, got {type(v).__name__}")
    size = len(v)
    if (count is not None and size != count * dtype.itemsize) or size % dtype.itemsize:
        raise _bad(f"{name} must hold {count} {dtype.str} values, got {size} bytes")
    return np.frombuffer(v, dtype)


# Checks of small arrays through `tolist()`: several times cheaper than numpy reductions at
# these sizes (a few to a few hundred values), which is what a tick costs.


def _all_finite(a: np.ndarray, name: str) -> np.ndarray:
    if not all(map(isfinite, a.tolist() if a.ndim == 1 else a.ravel().tolist())):
        raise _bad(f"{name} must be finite, got {a.tolist()!r}")
    return a


def _ticks_ok(a: np.ndarray, name: str) -> np.ndarray:
    if a.size and min(a.tolist()) < -1:
        raise _bad(f"{name} entries must be >= -1, got {a.tolist()!r}")
    return a


def _report(v: Any, name: str = "report") -> tuple[dict, ...]:
    """A short list of small maps with str keys and plain values (str, number, bool, None, or
    a short list of str): the violations an agent met (``Violation.as_dict()``)."""
    if type(v) is not tuple or len(v) > MAX_REPORTS:
        raise _bad(f"{name} must be a list of at most {MAX_REPORTS} maps")
    if not v:
        return ()
    out = []
    for item in v:
        if type(item) is not dict or len(item) > MAX_REPORT_KEYS:
            raise _bad(f"{name} entries must be maps of at most {MAX_REPORT_KEYS} fields")
        for key, x in item.items():
            if type(key) is not str or len(key) > 32:
                raise _bad(f"{name} keys must be short strs, got {key!r}")
            if type(x) is tuple:
                if len(x) > 4 or any(type(s) is not str or len(s) > MAX_TEXT for s in x):
                    raise _bad(f"{name}.{key} must be a short list of short strs")
            elif type(x) not in _SCALARS or (type(x) is str and len(x) > MAX_TEXT):
                raise _bad(f"{name}.{key} must be a plain value, got {type(x).__name__}")
        if item.get("kind") not in REPORT_KINDS or type(item.get("robots")) is not tuple:
            raise _bad(f"{name} entries need a kind of {REPORT_KINDS} and a list of robots")
        out.append({k: list(x) if type(x) is tuple else x for k, x in item.items()})
    return tuple(out)  # lists as lists, like Violation.as_dict()


def _obstacle_list(d: dict) -> tuple[tuple[float, float, float], ...]:
    v = d["obstacles"]
    if type(v) is not tuple:
        raise _bad("obstacles must be an array")
    for o in v:
        if (
            type(o) is not tuple
            or len(o) != 3
            or tuple(map(type, o)) != _FLOAT_TYPES[3]
            or not all(map(isfinite, o))
            or not o[2] > 0.0
        ):
            raise _bad(f"each obstacle must be finite (x, y, radius > 0), got {o!r}")
    return v


# ---------------------------------------------------------------- per-type builders


def _build_state(d: dict, n_agents: int | None) -> AgentState:
    agent = _int(d, "agent")
    if n_agents is not None and agent >= n_agents:
        raise DecodeError(UNKNOWN_AGENT, f"agent {agent} not in [0, {n_agents})")
    return AgentState(
        d["run_id"],
        agent,
        _int(d, "tick"),
        _finite(d, "t"),
        _all_finite(_block(d, "state", F8, STATE_DIM), "state"),
        _all_finite(_block(d, "sigma", F8, SIGMA_DIM), "sigma"),
        _ticks_ok(_block(d, "peer_ticks", I4, n_agents), "peer_ticks"),
        _report(d["report"]),
        _all_finite(_block(d, "plant", F8, PLANT_DIM), "plant") if "plant" in d else None,
    )


_BLOCK_KEYS = frozenset(("agent", "tick", "t", "state", "sigma"))


def _state_block(d: dict, tick: int, n_agents: int | None) -> StateBlock:
    b = d["states"]
    if type(b) is not dict or b.keys() != _BLOCK_KEYS:
        raise _bad(f"states must be a map with fields {sorted(_BLOCK_KEYS)}")
    agent = _block(b, "agent", I4, None)
    m = agent.shape[0]
    if m == 0 and all(b[k] == b"" for k in _BLOCK_KEYS):
        return EMPTY_BLOCK
    listed = agent.tolist()
    if m and (listed[0] < 0 or listed != sorted(set(listed))):
        raise _bad(f"bundled agents must be distinct and increasing, got {listed}")
    if n_agents is not None and m and listed[-1] >= n_agents:
        raise DecodeError(UNKNOWN_AGENT, f"agent {listed[-1]} not in [0, {n_agents})")
    ticks = _block(b, "tick", I4, m)
    tl = ticks.tolist()
    if m and (min(tl) < 0 or max(tl) > tick):
        raise _bad(f"bundled ticks must be in [0, {tick}], got {tl}")
    return StateBlock(
        agent,
        ticks,
        _all_finite(_block(b, "t", F8, m), "states.t"),
        _all_finite(_block(b, "state", F8, m * STATE_DIM), "states.state").reshape(m, STATE_DIM),
        _all_finite(_block(b, "sigma", F8, m * SIGMA_DIM), "states.sigma").reshape(m, SIGMA_DIM),
    )


def _build_tick(d: dict, n_agents: int | None) -> Tick:
    tick = _int(d, "tick")
    return Tick(d["run_id"], tick, _finite(d, "t"), _state_block(d, tick, n_agents))


def _build_obstacles(d: dict, n_agents: int | None) -> Obstacles:
    return Obstacles(d["run_id"], _obstacle_list(d))


def _build_stop(d: dict, n_agents: int | None) -> Stop:
    outcome = _str(d, "outcome")
    if not outcome:
        raise _bad("outcome must not be empty")
    tick = _int(d, "tick")
    return Stop(
        d["run_id"],
        tick,
        _finite(d, "t"),
        outcome,
        _str(d, "reason"),
        _state_block(d, tick, n_agents),
        _int(d, "announced", low=-1),
    )


def _build_row(d: dict, n_agents: int | None) -> Row:
    tick = _int(d, "tick")
    block = _state_block(d, tick, n_agents)
    m = len(block)
    if (n_agents is not None and m != n_agents) or block.agent.tolist() != list(range(m)):
        raise _bad(f"a row holds every agent 0..n-1 once, got {block.agent.tolist()}")
    if m and set(block.tick.tolist()) != {tick}:
        raise _bad(f"a row's states are all of tick {tick}, got {block.tick.tolist()}")
    age = _block(d, "peer_age", I4, m)
    if m and min(age.tolist()) < 0:
        raise _bad(f"peer_age entries must be >= 0, got {age.tolist()!r}")
    plant = None
    if "plant" in d:
        plant = _all_finite(_block(d, "plant", F8, m * PLANT_DIM), "plant").reshape(m, PLANT_DIM)
    return Row(d["run_id"], tick, _finite(d, "t"), block, age, plant)


_BUILDERS: dict[type, Callable[[dict, int | None], Any]] = {
    Tick: _build_tick,
    AgentState: _build_state,
    Obstacles: _build_obstacles,
    Stop: _build_stop,
    Row: _build_row,
}
_KEYS: dict[type, frozenset[str]] = {
    Tick: frozenset(("type", "schema", "run_id", "tick", "t", "states")),
    AgentState: frozenset(
        ("type", "schema", "run_id", "agent", "tick", "t", "state", "sigma", "peer_ticks")
        + ("report",)
    ),
    Obstacles: frozenset(("type", "schema", "run_id", "obstacles")),
    Stop: frozenset(
        ("type", "schema", "run_id", "tick", "t", "outcome", "reason", "states", "announced")
    ),
    Row: frozenset(("type", "schema", "run_id", "tick", "t", "states", "peer_age")),
}
_NONE: frozenset[str] = frozenset()
_OPTIONAL: dict[type, frozenset[str]] = {  # keys a message may have
    AgentState: frozenset(("plant",)),
    Row: frozenset(("plant",)),
}


# ---------------------------------------------------------------- encode


def _bin(v: Any, dtype: np.dtype) -> bytes:
    return np.ascontiguousarray(v, dtype=dtype).tobytes()


def _block_to_wire(b: StateBlock) -> dict[str, Any]:
    return {
        "agent": _bin(b.agent, I4),
        "tick": _bin(b.tick, I4),
        "t": _bin(b.t, F8),
        "state": _bin(b.state, F8),
        "sigma": _bin(b.sigma, F8),
    }


def _to_wire(msg: Message) -> dict[str, Any]:
    if not isinstance(msg, MESSAGE_TYPES):
        raise TypeError(f"not a trailerflock message: {type(msg).__name__}")
    head = {"type": msg.KIND, "schema": msg.schema, "run_id": msg.run_id}
    if isinstance(msg, AgentState):
        wire = {
            **head,
            "agent": operator.index(msg.agent),
            "tick": operator.index(msg.tick),
            "t": float(msg.t),
            "state": _bin(msg.state, F8),
            "sigma": _bin(msg.sigma, F8),
            "peer_ticks": _bin(msg.peer_ticks, I4),
            "report": list(msg.report),
        }
        if msg.plant is not None:  # absent otherwise: the bytes of a model-like robot's state
            wire["plant"] = _bin(msg.plant, F8)
        return wire
    if isinstance(msg, Obstacles):
        return {**head, "obstacles": [tuple(map(float, o)) for o in msg.obstacles]}
    states = msg.states
    if not isinstance(states, StateBlock):
        if not all(isinstance(st, AgentState) and st.run_id == msg.run_id for st in states):
            kind = type(msg).__name__
            raise ValueError(f"{kind}.states must be a StateBlock or AgentStates of {msg.run_id!r}")
        states = StateBlock.of(sorted(states, key=lambda st: st.agent))
    body = {"tick": operator.index(msg.tick), "t": float(msg.t)}
    if isinstance(msg, Stop):
        body.update(outcome=msg.outcome, reason=msg.reason, announced=operator.index(msg.announced))
    wire = {**head, **body, "states": _block_to_wire(states)}
    if isinstance(msg, Row):
        wire["peer_age"] = _bin(msg.peer_age, I4)
        if msg.plant is not None:
            wire["plant"] = _bin(msg.plant, F8)
    return wire


def encode(msg: Message, *, check: bool = True) -> bytes:
    """msgpack bytes of ``msg``. With ``check`` (default) refuse, with ``ValueError``, a message
    that receivers would drop (wrong lengths, non-finite values, bad run id type, ...)."""
    payload = msgpack.packb(_to_wire(msg), use_bin_type=True)
    if check:
        if type(msg.run_id) is not str:
            raise ValueError(f"run_id must be a str, got {msg.run_id!r}")
        try:
            decode(payload, expect=type(msg), run_id=msg.run_id)
        except DecodeError as exc:
            raise ValueError(f"cannot encode {type(msg).__name__}: {exc}") from None
    return payload


# ---------------------------------------------------------------- decode


def _validate(d: Any, expect: type, run_id: str, n_agents: int | None) -> Any:
    if type(d) is not dict:
        raise DecodeError(NOT_MAP, f"top level is {type(d).__name__}")
    schema = d.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:
        raise DecodeError(BAD_SCHEMA, f"schema {schema!r}, expected {SCHEMA_VERSION}")
    kind = d.get("type")
    if kind != expect.KIND:
        raise DecodeError(WRONG_TYPE, f"type {kind!r}, expected {expect.KIND!r}")
    if "run_id" not in d:
        raise DecodeError(BAD_FIELDS, "missing ['run_id']")
    if d["run_id"] != run_id:
        raise DecodeError(WRONG_RUN, f"run id {d.get('run_id')!r}, expected {run_id!r}")
    keys, optional, got = _KEYS[expect], _OPTIONAL.get(expect, _NONE), d.keys()
    if got != keys and not (keys < got and got - keys <= optional):
        missing = sorted(keys - got)
        extra = sorted(map(repr, got - keys - optional))
        raise DecodeError(BAD_FIELDS, f"missing {missing}, extra {extra}")
    return _BUILDERS[expect](d, n_agents)


def decode(
    payload: bytes | bytearray | memoryview,
    *,
    expect: type[M],
    run_id: str,
    n_agents: int | None = None,
) -> M:
    """Decode and validate one message of type ``expect`` for ``run_id``.

    With ``n_agents``, an :class:`AgentState` must name an agent in [0, n_agents) and carry
    n_agents peer ticks (bundled states likewise). Raises :class:`DecodeError`.
    """
    if expect not in _BUILDERS:
        raise TypeError(f"not a trailerflock message type: {expect!r}")
    if n_agents is not None and _wire is not None and expect in _FAST:
        fast = _FAST[expect](payload, run_id, n_agents)
        if fast is not None:
            return fast
    try:
        d = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    return _validate(d, expect, run_id, n_agents)


_ARANGE: dict[int, np.ndarray] = {}


def _arange(m: int) -> np.ndarray:
    """The agents 0..m-1 of a lockstep bundle, as the codec reads them (read-only int32)."""
    a = _ARANGE.get(m)
    if a is None:
        a = _ARANGE[m] = np.frombuffer(np.arange(m, dtype=I4).tobytes(), I4)
    return a


def _wire_state(payload: Any, run_id: str, n_agents: int) -> AgentState | None:
    """A well-formed AgentState read by the compiled checker (`_wire.c`), else None."""
    got = _wire.state(payload, run_id, n_agents)
    if got is None:
        return None
    agent, tick, t, floats, peer_ticks, plant = got
    f = np.frombuffer(floats, F8)
    return AgentState(
        run_id, agent, tick, t, f[:STATE_DIM], f[STATE_DIM:], np.frombuffer(peer_ticks, I4), (),
        None if plant is None else np.frombuffer(plant, F8),
    )  # fmt: skip


def _wire_row(payload: Any, run_id: str, n_agents: int) -> Row | None:
    """A well-formed Row (every agent at the row's tick) read by `_wire.c`, else None."""
    got = _wire.row(payload, run_id, n_agents)
    if got is None:
        return None
    tick, t, ticks, floats, age, plant = got
    m = n_agents
    pl = None if plant is None else np.frombuffer(plant, F8).reshape(m, PLANT_DIM)
    return Row(run_id, tick, t, _fast_block(m, ticks, floats), np.frombuffer(age, I4), pl)


def _wire_tick(payload: Any, run_id: str, n_agents: int) -> Tick | None:
    """A well-formed lockstep Tick (agents 0..m-1 bundled) read by `_wire.c`, else None."""
    got = _wire.tick(payload, run_id, n_agents)
    if got is None:
        return None
    tick, t, m, ticks, floats = got
    return Tick(run_id, tick, t, _fast_block(m, ticks, floats))


def _fast_block(m: int, ticks: bytes, floats: bytes) -> StateBlock:
    """The bundle of agents 0..m-1 `_wire.c` read: its ticks, and its t, states and sigmas."""
    f = np.frombuffer(floats, F8)
    cut = m + m * STATE_DIM
    return StateBlock(
        _arange(m),
        np.frombuffer(ticks, I4),
        f[:m],
        f[m:cut].reshape(m, STATE_DIM),
        f[cut:].reshape(m, SIGMA_DIM),
    )


# the messages of every tick, read by `_wire.c` when well formed (the full checks otherwise)
_FAST = {AgentState: _wire_state, Tick: _wire_tick, Row: _wire_row}


# ---------------------------------------------------------------- drops


class DropCounter:
    """Thread-safe count of dropped messages by reason (Zenoh callbacks run on other threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last: dict[str, str] = {}

    def add(self, reason: str, detail: str = "") -> None:
        """Count one drop."""
        with self._lock:
            first = reason not in self._counts
            self._counts[reason] = self._counts.get(reason, 0) + 1
            self._last[reason] = detail
        if first:
            log.warning("dropping message (%s): %s", reason, detail)

    @property
    def total(self) -> int:
        """All drops so far."""
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        """A copy of the counts by reason."""
        with self._lock:
            return dict(self._counts)

    def last_detail(self, reason: str) -> str:
        """The detail of the most recent drop with ``reason`` ("" if none)."""
        with self._lock:
            return self._last.get(reason, "")

    def __repr__(self) -> str:
        return f"DropCounter({self.counts()})"


def decode_or_count(
    payload: Any,
    counter: DropCounter,
    *,
    expect: type[M],
    run_id: str,
    n_agents: int | None = None,
) -> M | None:
    """Like :func:`decode` but never raises: a bad payload is counted and gives None.

    ``payload`` may also be a ``zenoh.ZBytes`` (anything with ``to_bytes()``).
    """
    try:
        if not isinstance(payload, bytes | bytearray | memoryview):
            payload = payload.to_bytes()
        return decode(payload, expect=expect, run_id=run_id, n_agents=n_agents)
    except DecodeError as exc:
        counter.add(exc.reason, exc.detail)
    except Exception as exc:  # a callback must never raise
        counter.add(INTERNAL, f"{type(exc).__name__}: {exc}")
    return None
