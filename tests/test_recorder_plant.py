"""The recorder process with robots unlike the model (issue 16): rows from the agents' own
states, which carry the plants that the power P needs (a Tick or Stop bundle carries none)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from trailerflock import scenario
from trailerflock.agents.plant import Plant, RobotPlant
from trailerflock.protocol import codec, keys
from trailerflock.protocol.messages import AgentState, StateBlock, Stop
from trailerflock.recorder import node
from trailerflock.scenario import Scenario

RUN = "plant-run_1"


@dataclass
class Sample:
    """What the handlers read of a zenoh.Sample."""

    payload: bytes
    key_expr: str


def _node(tmp_path, monkeypatch, plant: Plant | None) -> node.RecorderNode:
    if plant is not None:
        monkeypatch.setattr(Scenario, "robot_plant", lambda self: plant, raising=False)
    path = tmp_path / "scenario.toml"
    path.write_text(scenario.to_toml(scenario.load("arrowhead")))
    return node.RecorderNode(node.RecorderOptions(RUN, str(path), tmp_path))


def _states(nd: node.RecorderNode, tick: int, plants: bool) -> list[AgentState]:
    n, rng = nd.sc.n, np.random.default_rng(tick)
    return [
        AgentState(RUN, i, tick, tick * nd.sc.H, nd.sc.start_state()[i], rng.normal(size=3),
                   np.full(n, tick - 1, np.int64), (), rng.normal(size=6) if plants else None)
        for i in range(n)
    ]  # fmt: skip


def _put(nd: node.RecorderNode, states: list[AgentState]) -> None:
    for s in states:
        nd.on_state(Sample(codec.encode(s), keys.state_key(RUN, s.agent)))


def _stop(nd: node.RecorderNode, states: list[AgentState]) -> None:
    k = states[0].tick
    stop = Stop(RUN, k, k * nd.sc.H, "t_max", "", StateBlock.of(states))
    nd.on_stop(Sample(codec.encode(stop), keys.stop_key(RUN)))


def test_plants_decide_where_the_rows_come_from(tmp_path, monkeypatch):
    assert not _node(tmp_path, monkeypatch, None).plants  # no robot_plant: ideal
    n = scenario.load("arrowhead").n
    noisy = Plant(tuple(RobotPlant(pose_noise=(0.1,) * 7) for _ in range(n)))
    assert not _node(tmp_path, monkeypatch, noisy).plants  # moves as the model
    pushed = Plant(tuple(RobotPlant(disturbance_bias=(0.01, 0.0, 0.0)) for _ in range(n)))
    assert _node(tmp_path, monkeypatch, pushed).plants


def test_the_last_row_keeps_its_plants_whichever_comes_first(tmp_path, monkeypatch):
    """The Stop's bundle (no plants) arriving before the agents' last states does not make the
    last row: the agents' states do, with their plants."""
    n = scenario.load("arrowhead").n
    nd = _node(tmp_path, monkeypatch, Plant((RobotPlant(lag=0.2),) * n))
    first, last = _states(nd, 1, True), _states(nd, 2, True)
    _put(nd, first)
    _stop(nd, last)  # before the agents' own states of tick 2
    _put(nd, last)
    rows = {r.tick: r for r in nd.queue}
    assert sorted(rows) == [0, 1, 2] and nd.done.is_set()
    for k, states in ((1, first), (2, last)):
        want = np.stack([s.plant for s in states])
        assert rows[k].plant is not None and rows[k].plant.tobytes() == want.tobytes()


def test_the_stop_bundle_is_the_fallback(tmp_path, monkeypatch):
    """Agents' last states lost: the Stop's bundle completes the run a little later."""
    monkeypatch.setattr(node, "LAST_ROWS_WAIT_S", 0.2)
    n = scenario.load("arrowhead").n
    nd = _node(tmp_path, monkeypatch, Plant((RobotPlant(gain_error=(0.1, 0.0, 0.0)),) * n))
    _put(nd, _states(nd, 1, True))
    last = _states(nd, 2, True)
    _stop(nd, last)
    assert [r.tick for r in nd.queue] == [0, 1] and not nd.done.is_set()
    assert nd.done.wait(5.0)
    row = nd.queue[-1]
    assert row.tick == 2 and row.plant is None
    assert row.state.tobytes() == np.stack([s.state for s in last]).tobytes()


@pytest.mark.parametrize("plants", [False, True])
def test_without_plants_the_stop_bundle_counts_at_once(tmp_path, monkeypatch, plants):
    """Today's behaviour for a plant that is the model: the Stop's bundle makes the last row."""
    nd = _node(tmp_path, monkeypatch, None)
    _put(nd, _states(nd, 1, plants))
    _stop(nd, _states(nd, 2, plants))
    time.sleep(0.05)
    assert [r.tick for r in nd.queue] == [0, 1, 2] and nd.done.is_set()
    assert nd.queue[1].plant is None if not plants else nd.queue[1].plant is not None
