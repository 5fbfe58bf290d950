"""A listener's side of the world's row stream (docs/wire.md §5): the rows of a run in tick
order, each once, never past the Stop.

Samples of `P/world/row` and `P/world/stop` reach a listener on different threads (one per
subscriber), in any order across the two; `RowQueue` keeps rows that came early, queues each
row once its predecessors are in, and says when the run is complete (the Stop and every row up
to its tick). The recorder and the ROS 2 bridge both read the run through it.
"""

from __future__ import annotations

import threading

from ..protocol import codec, messages
from ..protocol.messages import Stop
from .assembler import Row


def row_of_message(msg: messages.Row) -> Row:
    """The world's Row message as the row the world took."""
    b = msg.states
    return Row(msg.tick, msg.t, b.state, b.sigma, msg.peer_age, [], b, msg.plant)


class RowQueue:
    """Rows and the Stop in (`on_row`, `on_stop`: any thread), rows out in order (`take`)."""

    def __init__(self, run_id: str, n: int):
        self.run_id, self.n = run_id, n
        self.queue: list[Row] = []
        self.early: dict[int, Row] = {}  # rows that came before a row they follow
        self.next_tick = 0  # the next row to queue
        self.stop: Stop | None = None
        self.drops = codec.DropCounter()
        self.misses = 0  # rows the world could not give back (none: its cache holds the run)
        self.lock = threading.Lock()
        self.complete = threading.Event()  # the Stop and every row up to its tick are queued
        self.arrived = threading.Event()  # set whenever something was queued

    def on_row(self, payload) -> None:
        msg = codec.decode_or_count(
            payload, self.drops, expect=messages.Row, run_id=self.run_id, n_agents=self.n
        )
        if msg is not None:
            with self.lock:
                if msg.tick >= self.next_tick:
                    self.early.setdefault(msg.tick, row_of_message(msg))
                self._advance()

    def on_stop(self, payload) -> None:
        msg = codec.decode_or_count(
            payload, self.drops, expect=Stop, run_id=self.run_id, n_agents=self.n
        )
        if msg is not None:
            with self.lock:
                self.stop = self.stop or msg
                self._advance()

    def on_miss(self, count: int) -> None:
        with self.lock:
            self.misses += count

    def take(self) -> list[Row]:
        """The rows queued since the last call, in tick order."""
        with self.lock:
            queued, self.queue = self.queue, []
            self.arrived.clear()
        return queued

    def _advance(self) -> None:
        """(lock held) Queue the rows that follow the last one queued, never past the world's
        last tick."""
        while (row := self.early.pop(self.next_tick, None)) is not None:
            if self.stop is not None and row.tick > self.stop.tick:
                break
            self.queue.append(row)
            self.next_tick += 1
            self.arrived.set()
        if self.stop is not None and self.next_tick > self.stop.tick:
            self.complete.set()
            self.arrived.set()
