"""Tests of world.assembler: rows from the agents' states, with their plants (issue 16)."""

from __future__ import annotations

import numpy as np

from trailerflock.protocol.messages import AgentState
from trailerflock.world.assembler import Assembler

RUN = "test-run_1"
N = 3


def _state(agent: int, tick: int, plant: np.ndarray | None = None) -> AgentState:
    rng = np.random.default_rng(100 * tick + agent)
    return AgentState(
        RUN, agent, tick, tick * 0.1, rng.normal(size=7), rng.normal(size=3),
        np.full(N, tick - 1, np.int64), (), plant,
    )  # fmt: skip


def _plant(agent: int, tick: int) -> np.ndarray:
    return np.array([1.0, 2.0, 3.0, 0.25, -0.5, 0.125]) * (agent + 1) + tick


def test_rows_keep_the_plants_when_every_state_carried_one():
    asm = Assembler(N, 0.1, first_tick=1)
    for i in reversed(range(N)):  # any arrival order
        asm.add(_state(i, 1, _plant(i, 1)))
    row = asm.pop()
    assert row is not None and row.tick == 1
    want = np.stack([_plant(i, 1) for i in range(N)])
    assert row.plant is not None and row.plant.shape == (N, 6)
    assert row.plant.tobytes() == want.tobytes()
    assert np.array_equal(row.accel, want[:, :3] + want[:, 3:])
    assert row.states is not None and np.array_equal(row.sigma, row.states.sigma)


def test_rows_without_a_whole_set_of_plants_have_none():
    """One state without its plant (or none with one) gives no plant, and accel is sigma."""
    asm = Assembler(N, 0.1, first_tick=1)
    for i in range(N):
        asm.add(_state(i, 1, _plant(i, 1) if i else None))
        asm.add(_state(i, 2))
    for k in (1, 2):
        row = asm.pop()
        assert row is not None and row.tick == k and row.plant is None
        assert row.accel is row.sigma
    assert asm.pop() is None
