"""The recorder process takes its rows from the world's row stream (P/world/row, docs/wire.md
"History and recovery"): in tick order whatever order they arrive in (history and live
interleave), each once, with the robots' plants that the power P needs, never past the Stop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailerflock import scenario
from trailerflock.protocol import codec, keys
from trailerflock.protocol.messages import Row, StateBlock, Stop
from trailerflock.recorder import node

RUN = "rows-run_1"


@dataclass
class Sample:
    """What the handlers read of a zenoh.Sample."""

    payload: bytes
    key_expr: str


def _node(tmp_path) -> node.RecorderNode:
    path = tmp_path / "scenario.toml"
    path.write_text(scenario.to_toml(scenario.load("arrowhead")))
    return node.RecorderNode(node.RecorderOptions(RUN, str(path), tmp_path))


def _row(nd: node.RecorderNode, tick: int, plants: bool) -> Row:
    n, rng = nd.sc.n, np.random.default_rng(tick)
    block = StateBlock(
        np.arange(n), np.full(n, tick), np.full(n, tick * nd.sc.H),
        nd.sc.start_state() + rng.normal(size=(n, 7)) * 1e-3, rng.normal(size=(n, 3)),
    )  # fmt: skip
    plant = rng.normal(size=(n, 6)) if plants else None
    return Row(RUN, tick, tick * nd.sc.H, block, np.full(n, tick % 3), plant)


def _put(nd: node.RecorderNode, row: Row) -> None:
    nd.on_row(Sample(codec.encode(row), keys.row_key(RUN)))


def _stop(nd: node.RecorderNode, tick: int) -> None:
    stop = Stop(RUN, tick, tick * nd.sc.H, "t_max", "", announced=tick - 1)
    nd.on_stop(Sample(codec.encode(stop), keys.stop_key(RUN)))


def test_rows_are_queued_in_tick_order_once_with_their_plants(tmp_path):
    nd = _node(tmp_path)
    rows = [_row(nd, k, plants=True) for k in range(6)]
    for k in (0, 2, 1, 1, 4, 3, 0, 5):  # out of order, repeats
        _put(nd, rows[k])
    assert [r.tick for r in nd.rows.queue] == list(range(6))
    for got, want in zip(nd.rows.queue, rows, strict=True):
        assert got.state.tobytes() == want.states.state.tobytes()
        assert got.sigma.tobytes() == want.states.sigma.tobytes()
        assert got.plant.tobytes() == want.plant.tobytes()
        assert got.accel.tobytes() == (want.plant[:, :3] + want.plant[:, 3:]).tobytes()
        assert got.peer_age.tolist() == want.peer_age.tolist()


def test_a_model_like_flock_has_no_plants(tmp_path):
    nd = _node(tmp_path)
    _put(nd, _row(nd, 0, plants=False))
    (row,) = nd.rows.queue
    assert row.plant is None and row.accel is row.sigma


def test_the_stop_waits_for_every_row_and_nothing_past_it_is_queued(tmp_path):
    nd = _node(tmp_path)
    for k in (0, 1):
        _put(nd, _row(nd, k, plants=False))
    _stop(nd, 3)  # before rows 2 and 3
    assert not nd.done.is_set()
    _put(nd, _row(nd, 3, plants=False))
    assert not nd.done.is_set() and [r.tick for r in nd.rows.queue] == [0, 1]
    _put(nd, _row(nd, 4, plants=False))  # past the world's last row: never queued
    _put(nd, _row(nd, 2, plants=False))
    assert nd.done.is_set() and [r.tick for r in nd.rows.queue] == [0, 1, 2, 3]


def test_a_row_it_cannot_read_is_counted_not_queued(tmp_path):
    nd = _node(tmp_path)
    nd.on_row(Sample(b"\xc1", keys.row_key(RUN)))
    good = _row(nd, 0, plants=False)
    bad = Row(RUN, 0, 0.0, good.states, good.peer_age[:2])  # two ages for six robots
    nd.on_row(Sample(codec.encode(bad, check=False), keys.row_key(RUN)))
    assert nd.rows.queue == [] and nd.rows.drops.counts() == {"not_msgpack": 1, "bad_value": 1}
