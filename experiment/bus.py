"""An in-memory message bus: the in-process run's stand-in for Zenoh.

Messages (the same `Tick` and `AgentState` objects the processes exchange, never encoded) are
queued by `publish` and delivered by `drain` in publication order to every handler subscribed to
their topic, so a handler that publishes never recurses into another handler.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

Handler = Callable[[Any], None]


class Bus:
    """Topics to handlers; FIFO delivery on `drain()`; `delivered` counts messages by topic."""

    def __init__(self) -> None:
        self._handlers: dict[str, list[Handler]] = collections.defaultdict(list)
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self.delivered: collections.Counter[str] = collections.Counter()

    def subscribe(self, topic: str, handler: Handler) -> None:
        self._handlers[topic].append(handler)

    def publish(self, topic: str, msg: Any) -> None:
        self._queue.append((topic, msg))

    def drain(self) -> None:
        """Deliver until the queue is empty (handlers may publish more)."""
        queue, handlers = self._queue, self._handlers
        while queue:
            topic, msg = queue.popleft()
            self.delivered[topic] += 1
            for handler in handlers.get(topic, ()):
                handler(msg)
