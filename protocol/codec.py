"""msgpack codec for :mod:`.messages`, with strict validation on decode.

Wire form: a msgpack map ``{"type": KIND, "schema": 1, <field>: <value>, ...}`` with exactly
the dataclass fields; floats are float64 (bit-exact round trip), vectors are arrays.

``decode`` raises :class:`DecodeError` (its ``reason`` is one of :data:`REASONS`) for anything
wrong. Inside Zenoh callbacks use :func:`decode_or_count`, which never raises: it counts the
drop in a :class:`DropCounter` and returns None.
"""

from __future__ import annotations

import dataclasses
import logging
import operator
import threading
from collections.abc import Callable
from math import isfinite
from typing import Any, TypeVar

import msgpack

from .messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    SIGMA_DIM,
    STATE_DIM,
    AgentState,
    Message,
    Obstacles,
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

M = TypeVar("M", Tick, AgentState, Obstacles, Stop)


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


def _vec(d: dict, name: str, n: int) -> tuple[float, ...]:
    v = d[name]
    if (
        type(v) is not tuple
        or len(v) != n
        or tuple(map(type, v)) != _FLOAT_TYPES[n]
        or not all(map(isfinite, v))
    ):
        raise _bad(f"{name} must be {n} finite floats, got {v!r}")
    return v


def _ticks(d: dict, name: str, n_agents: int | None) -> tuple[int, ...]:
    v = d[name]
    if type(v) is not tuple or (n_agents is not None and len(v) != n_agents):
        raise _bad(f"{name} must be an array of length n_agents={n_agents}, got {v!r}")
    for x in v:
        if type(x) is not int or x < -1:
            raise _bad(f"{name} entries must be ints >= -1, got {x!r}")
    return v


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


def _state_body(d: Any, run_id: str, n_agents: int | None) -> AgentState:
    agent = _int(d, "agent")
    if n_agents is not None and agent >= n_agents:
        raise DecodeError(UNKNOWN_AGENT, f"agent {agent} not in [0, {n_agents})")
    return AgentState(
        run_id,
        agent,
        _int(d, "tick"),
        _finite(d, "t"),
        _vec(d, "state", STATE_DIM),
        _vec(d, "sigma", SIGMA_DIM),
        _ticks(d, "peer_ticks", n_agents),
        _str(d, "contact"),
        _finite(d, "contact_t"),
    )


def _bundle(d: dict, tick: int, n_agents: int | None) -> tuple[AgentState, ...]:
    v = d["states"]
    if type(v) is not tuple:
        raise _bad("states must be an array")
    out = []
    for body in v:
        if type(body) is not dict or body.keys() != _BODY_KEYS:
            raise _bad(f"each bundled state must be a map with fields {sorted(_BODY_KEYS)}")
        st = _state_body(body, d["run_id"], n_agents)
        if st.tick > tick:
            raise _bad(f"bundled state of agent {st.agent} is for tick {st.tick}, after {tick}")
        out.append(st)
    if len({st.agent for st in out}) != len(out):
        raise _bad("bundled states name an agent twice")
    return tuple(out)


def _build_tick(d: dict, n_agents: int | None) -> Tick:
    tick = _int(d, "tick")
    return Tick(d["run_id"], tick, _finite(d, "t"), _bundle(d, tick, n_agents))


def _build_state(d: dict, n_agents: int | None) -> AgentState:
    return _state_body(d, d["run_id"], n_agents)


def _build_obstacles(d: dict, n_agents: int | None) -> Obstacles:
    return Obstacles(d["run_id"], _obstacle_list(d))


def _build_stop(d: dict, n_agents: int | None) -> Stop:
    outcome = _str(d, "outcome")
    if not outcome:
        raise _bad("outcome must not be empty")
    tick = _int(d, "tick")
    return Stop(
        d["run_id"], tick, _finite(d, "t"), outcome, _str(d, "reason"), _bundle(d, tick, n_agents)
    )


def _wire_keys(cls: type) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls)) | {"type"}


_BUILDERS: dict[type, Callable[[dict, int | None], Any]] = {
    Tick: _build_tick,
    AgentState: _build_state,
    Obstacles: _build_obstacles,
    Stop: _build_stop,
}
_KEYS: dict[type, frozenset[str]] = {cls: _wire_keys(cls) for cls in _BUILDERS}
_BODY_KEYS = _KEYS[AgentState] - {"type", "schema", "run_id"}


# ---------------------------------------------------------------- encode


def _floats(v: Any) -> tuple[float, ...]:
    return tuple(map(float, v))


def _body_to_wire(msg: AgentState) -> dict[str, Any]:
    return {
        "agent": operator.index(msg.agent),
        "tick": operator.index(msg.tick),
        "t": float(msg.t),
        "state": _floats(msg.state),
        "sigma": _floats(msg.sigma),
        "peer_ticks": tuple(map(operator.index, msg.peer_ticks)),
        "contact": msg.contact,
        "contact_t": float(msg.contact_t),
    }


def _states_to_wire(msg: Tick | Stop) -> tuple[dict[str, Any], ...]:
    for st in msg.states:
        if not isinstance(st, AgentState) or st.run_id != msg.run_id:
            kind = type(msg).__name__
            raise ValueError(f"{kind}.states must be AgentStates of run {msg.run_id!r}")
    return tuple(_body_to_wire(st) for st in msg.states)


def _to_wire(msg: Message) -> dict[str, Any]:
    if not isinstance(msg, MESSAGE_TYPES):
        raise TypeError(f"not a trailerflock message: {type(msg).__name__}")
    head = {"type": msg.KIND, "schema": msg.schema, "run_id": msg.run_id}
    if isinstance(msg, AgentState):
        return {**head, **_body_to_wire(msg)}
    if isinstance(msg, Tick):
        tick = {"tick": operator.index(msg.tick), "t": float(msg.t)}
        return {**head, **tick, "states": _states_to_wire(msg)}
    if isinstance(msg, Obstacles):
        return {**head, "obstacles": tuple(_floats(o) for o in msg.obstacles)}
    if isinstance(msg, Stop):
        tick = {"tick": operator.index(msg.tick), "t": float(msg.t)}
        return {
            **head,
            **tick,
            "outcome": msg.outcome,
            "reason": msg.reason,
            "states": _states_to_wire(msg),
        }
    raise TypeError(f"not a trailerflock message: {type(msg).__name__}")


def encode(msg: Message, *, check: bool = True) -> bytes:
    """msgpack bytes of ``msg``. With ``check`` (default) refuse, with ``ValueError``, a message
    that receivers would drop (wrong lengths, non-finite values, bad run id type, ...)."""
    wire = _to_wire(msg)
    if check:
        if type(msg.run_id) is not str:
            raise ValueError(f"run_id must be a str, got {msg.run_id!r}")
        try:
            _validate(wire, type(msg), wire["run_id"], None)
        except DecodeError as exc:
            raise ValueError(f"cannot encode {type(msg).__name__}: {exc}") from None
    return msgpack.packb(wire, use_bin_type=True)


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
    keys = _KEYS[expect]
    if d.keys() != keys:
        missing = sorted(keys - d.keys())
        extra = sorted(map(repr, d.keys() - keys))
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
    n_agents peer ticks. Raises :class:`DecodeError`.
    """
    if expect not in _BUILDERS:
        raise TypeError(f"not a trailerflock message type: {expect!r}")
    try:
        d = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    return _validate(d, expect, run_id, n_agents)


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
