"""Key expressions of one run: everything lives under ``trailerflock/<run_id>/``.

Layout (``P`` = ``trailerflock/<run_id>``)::

    P/tick                      world -> all        Tick
    P/agent/<i>/state           agent i -> all      AgentState   (i is the 0-based index)
    P/world/obstacles           world -> all        Obstacles
    P/world/stop                world -> all        Stop
    P/world/row                 world -> listeners  Row (each row as the world took it; history)
    P/alive/agent/<i>           liveliness token of agent i
    P/alive/world               liveliness token of the world
    P/alive/recorder            liveliness token of the recorder
    P/alive/bridge              liveliness token of the ROS 2 bridge

A run id is letters, digits, ``-`` and ``_`` (1 to 64 characters), so it can never contain
``/`` or a Zenoh wildcard: two runs never share a key.
"""

from __future__ import annotations

import re
import secrets
import time

ROOT = "trailerflock"
ROLES = ("agent", "world", "recorder", "bridge")
MAX_RUN_ID_LEN = 64

_RUN_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_INDEX_RE = re.compile(r"0|[1-9][0-9]*")


class InvalidRunId(ValueError):
    """A run id that is not 1-64 letters, digits, '-' or '_'."""


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` unchanged, or raise :class:`InvalidRunId`."""
    if not isinstance(run_id, str) or _RUN_ID_RE.fullmatch(run_id) is None:
        raise InvalidRunId(
            f"invalid run id {run_id!r}: use 1-{MAX_RUN_ID_LEN} characters from "
            "letters, digits, '-' and '_'"
        )
    return run_id


def new_run_id() -> str:
    """A fresh run id: UTC timestamp plus 6 random hex digits, e.g. ``20250101-120000-a1b2c3``."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


def _index(index: int) -> int:
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ValueError(f"agent index must be a non-negative int, got {index!r}")
    return index


def run_prefix(run_id: str) -> str:
    """``trailerflock/<run_id>``."""
    return f"{ROOT}/{validate_run_id(run_id)}"


def run_wildcard(run_id: str) -> str:
    """Every key of the run (data only; liveliness tokens live in their own space)."""
    return f"{run_prefix(run_id)}/**"


def tick_key(run_id: str) -> str:
    """Where the world announces ticks."""
    return f"{run_prefix(run_id)}/tick"


def state_key(run_id: str, index: int) -> str:
    """Where agent ``index`` publishes its state."""
    return f"{run_prefix(run_id)}/agent/{_index(index)}/state"


def states_wildcard(run_id: str) -> str:
    """Matches the state key of every agent."""
    return f"{run_prefix(run_id)}/agent/*/state"


def obstacles_key(run_id: str) -> str:
    """Where the world publishes the obstacles."""
    return f"{run_prefix(run_id)}/world/obstacles"


def stop_key(run_id: str) -> str:
    """Where the world announces the end of the run."""
    return f"{run_prefix(run_id)}/world/stop"


def row_key(run_id: str) -> str:
    """Where the world publishes every row it took (kept for the whole run: docs/wire.md)."""
    return f"{run_prefix(run_id)}/world/row"


def _role_suffix(role: str, index: int | None) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    if role == "agent":
        if index is None:
            raise ValueError("role 'agent' needs an index")
        return f"agent/{_index(index)}"
    if index is not None:
        raise ValueError(f"role {role!r} takes no index")
    return role


def liveliness_key(run_id: str, role: str, index: int | None = None) -> str:
    """Liveliness token key: ``P/alive/agent/<i>``, ``P/alive/world``, ``P/alive/recorder`` or
    ``P/alive/bridge``."""
    return f"{run_prefix(run_id)}/alive/{_role_suffix(role, index)}"


def liveliness_wildcard(run_id: str, role: str | None = None) -> str:
    """Matches the liveliness tokens of every agent (``role='agent'``) or of everyone (None)."""
    if role is None:
        return f"{run_prefix(run_id)}/alive/**"
    if role == "agent":
        return f"{run_prefix(run_id)}/alive/agent/*"
    return liveliness_key(run_id, role)


def _parse_index(text: str) -> int | None:
    return int(text) if _INDEX_RE.fullmatch(text) else None


def agent_index_from_key(run_id: str, key: str) -> int | None:
    """The agent index in a state key or an agent liveliness key of this run, else None.

    Only canonical keys parse (``agent/007/state`` does not); keys of another run give None.
    """
    prefix = run_prefix(run_id) + "/"
    key = str(key)
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix) :].split("/")
    if len(parts) == 3 and parts[0] == "agent" and parts[2] == "state":
        return _parse_index(parts[1])
    if len(parts) == 3 and parts[0] == "alive" and parts[1] == "agent":
        return _parse_index(parts[2])
    return None


class AgentKeys:
    """`agent_index_from_key` for one run, each key that parses remembered (at most one per
    agent key of the run), since a node reads it on every state message."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self._known: dict[str, int] = {}

    def index(self, key: str) -> int | None:
        index = self._known.get(key)
        if index is None:
            index = agent_index_from_key(self.run_id, key)
            if index is not None:
                self._known[key] = index
        return index


def role_from_liveliness_key(run_id: str, key: str) -> tuple[str, int | None] | None:
    """("agent", i), ("world", None), ("recorder", None) or ("bridge", None) (the ROS 2
    bridge, ros2/bridge.py) from a token key, else None."""
    prefix = run_prefix(run_id) + "/alive/"
    key = str(key)
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix) :].split("/")
    if len(parts) == 2 and parts[0] == "agent":
        index = _parse_index(parts[1])
        return None if index is None else ("agent", index)
    if len(parts) == 1 and parts[0] in ("world", "recorder", "bridge"):
        return (parts[0], None)
    return None
