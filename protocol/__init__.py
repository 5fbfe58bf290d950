"""trailerflock.protocol: the wire between world, agents and recorder.

- :mod:`.keys`: key expressions under ``trailerflock/<run_id>/``, run ids.
- :mod:`.messages`: the message dataclasses (``Tick``, ``AgentState``, ``Obstacles``, ``Stop``,
  ``Row``).
- :mod:`.codec`: msgpack ``encode``/``decode`` with strict validation, ``DropCounter``.
- :mod:`.session`: Zenoh config (loopback, no multicast), sessions, fast publishers, liveliness.

This package imports no Zenoh; ``trailerflock.protocol.session`` does.
"""

from .codec import DecodeError, DropCounter, decode, decode_or_count, encode
from .messages import SCHEMA_VERSION, AgentState, Obstacles, Row, Stop, Tick

__all__ = [
    "SCHEMA_VERSION",
    "AgentState",
    "DecodeError",
    "DropCounter",
    "Obstacles",
    "Row",
    "Stop",
    "Tick",
    "decode",
    "decode_or_count",
    "encode",
]
