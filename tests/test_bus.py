"""The in-memory bus of the in-process run: FIFO delivery, and the agents' messages on it."""

from __future__ import annotations

import numpy as np

from trailerflock.experiment import inprocess
from trailerflock.experiment.bus import Bus
from trailerflock.world.assembler import start_row


def test_delivery_is_fifo_and_never_recursive():
    bus, seen = Bus(), []

    def first(msg: int) -> None:
        seen.append(("first", msg))
        if msg < 3:
            bus.publish("a", msg + 1)  # delivered after everything queued before it
            bus.publish("b", msg)

    bus.subscribe("a", first)
    bus.subscribe("b", lambda msg: seen.append(("b", msg)))
    bus.publish("a", 1)
    bus.publish("b", 0)
    assert seen == []  # nothing before drain
    bus.drain()
    assert seen == [("first", 1), ("b", 0), ("first", 2), ("b", 1), ("first", 3), ("b", 2)]
    assert bus.delivered == {"a": 3, "b": 3}


def test_agents_exchange_one_tick_and_one_state_each_per_tick(arrowhead):
    """The relay wire in memory: per tick one Tick reaches every agent, each answers once."""
    sc = arrowhead.with_overrides(peer_model="hold", delay=0.2, seed=1)
    flock = inprocess.AgentFlock(sc)
    assert flock.bus.delivered == {"state": sc.n}  # the start states
    row = start_row(sc)
    for k in range(5):
        row = flock.step(row)
        assert row.tick == k + 1
    assert flock.bus.delivered == {"state": 6 * sc.n, "tick": 5}
    assert [a.tick for a in flock.agents] == [5] * sc.n
    assert row.peer_age.tolist() == [2] * sc.n  # delay 0.2 s = 2 ticks, seen by every agent
    assert np.all(np.isfinite(row.state))
