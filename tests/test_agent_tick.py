"""The agent process's compiled tick (`agent_tick` in agents/_kernel.c, `Agent.fast_tick`)
against the Python path it replaces (decode, `Agent.on_tick`, `advance`, encode): the same bytes
on the ordinary path, for every peer model, and the Python path for everything else, with the
same drops, reports and state."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from helpers import FakeSample, SentPuts

from trailerflock.agents.agent import Agent
from trailerflock.agents.controllers import ControllerSpec
from trailerflock.agents.node import AgentNode, AgentOptions
from trailerflock.agents.peer_models import PEER_MODELS
from trailerflock.protocol import codec
from trailerflock.protocol.messages import AgentState, StateBlock, Tick
from trailerflock.scenario import load, to_toml

RUN = "tick-test"


def _encode_tick(sc, k: int, states) -> bytes:
    return codec.encode(Tick(RUN, k, k * sc.H, StateBlock.of(states)), check=False)


def _reference(agent: Agent, payload: bytes) -> list[bytes]:
    """The Python path of one Tick: every AgentState it publishes, encoded."""
    agent.on_tick(codec.decode(payload, expect=Tick, run_id=RUN, n_agents=agent.sc.n))
    out = []
    while agent.ready():
        out.append(codec.encode(agent.advance(), check=False))
    return out


def _lockstep(sc, ticks: int) -> list[bytes]:
    """The Ticks of a relayed lockstep run of `ticks` ticks (Python path), as the world sends."""
    agents = [Agent(sc, i, RUN) for i in range(sc.n)]
    states = [a.first_message() for a in agents]
    out = []
    for k in range(ticks):
        payload = _encode_tick(sc, k, states)
        out.append(payload)
        states = [codec.decode(_reference(a, payload)[0], expect=AgentState, run_id=RUN,
                               n_agents=sc.n) for a in agents]  # fmt: skip
    return out


@pytest.mark.parametrize("model", PEER_MODELS)
def test_the_compiled_tick_is_the_python_tick_bit_for_bit(model):
    sc = load("arrowhead").with_comm(peer_model=model)
    ticks = _lockstep(sc, 40)
    for i in range(sc.n):
        fast, ref = Agent(sc, i, RUN), Agent(sc, i, RUN)
        for k, payload in enumerate(ticks):
            want = _reference(ref, payload)
            got = fast.fast_tick(payload)
            if k == 0:  # tick 0 (the start row) is the Python path's
                assert got is None
                got = _reference(fast, payload)[0]
            assert got == want[0], (model, i, k)
            assert fast.tick == ref.tick == k + 1
            assert fast.own.tobytes() == ref.own.tobytes()


def _fresh(sc, i: int, ticks: list[bytes], upto: int) -> Agent:
    """Agent i after the Python path of ticks 0..upto-1."""
    agent = Agent(sc, i, RUN)
    for payload in ticks[:upto]:
        _reference(agent, payload)
    return agent


def _same(a: Agent, b: Agent) -> None:
    assert (a.tick, list(a.ticks), a.own.tobytes()) == (b.tick, list(b.ticks), b.own.tobytes())


def test_anything_but_the_ordinary_tick_takes_the_python_path():
    sc = load("arrowhead")
    ticks = _lockstep(sc, 6)
    agents = [Agent(sc, i, RUN) for i in range(sc.n)]
    states = [a.first_message() for a in agents]
    wire = msgpack.unpackb(ticks[3], raw=False)
    block = dict(wire["states"])
    stale = bytearray(block["tick"])
    stale[4:8] = np.int32(2).tobytes()  # robot 1's row of tick 2 in the Tick of tick 3
    odd = {
        "tick 0": ticks[0],
        "a tick behind": ticks[2],
        "a tick ahead": ticks[4],
        "another run": ticks[3].replace(RUN.encode(), b"tick-tesu"),
        "a partial bundle": _encode_tick(sc, 3, states[:4]),
        "a stale row": msgpack.packb({**wire, "states": {**block, "tick": bytes(stale)}}),
        "trailing bytes": ticks[3] + b"\x00",
        "not msgpack": b"\xc1",
    }
    for what, payload in odd.items():
        agent, twin = _fresh(sc, 2, ticks, 3), _fresh(sc, 2, ticks, 3)
        assert agent.fast_tick(payload) is None, what
        _same(agent, twin)
    # ticks queued by the Python path: it answers them in order
    agent = _fresh(sc, 2, ticks, 3)
    agent.ticks.append(3)
    assert agent.fast_tick(ticks[3]) is None


def test_flipped_bytes_are_answered_as_the_python_path_answers_them():
    """Whatever the compiled tick accepts, the Python path accepts with the same answer."""
    sc = load("arrowhead")
    ticks = _lockstep(sc, 4)
    rng = np.random.default_rng(11)
    accepted = 0
    for _ in range(600):
        raw = bytearray(ticks[3])
        for at in rng.integers(0, len(raw), size=int(rng.integers(1, 3))):
            raw[at] = int(rng.integers(0, 256))
        payload = bytes(raw)
        agent = _fresh(sc, 1, ticks, 3)
        got = agent.fast_tick(payload)
        if got is None:
            continue
        accepted += 1
        ref = _fresh(sc, 1, ticks, 3)
        assert _reference(ref, payload) == [got]
        _same(agent, ref)
    assert 0 < accepted < 600  # flips in the numbers are answered, in the frame refused


def test_a_period_that_leaves_the_domain_is_reported_by_the_python_path():
    sc = load("arrowhead")
    ticks = _lockstep(sc, 2)
    agent = _fresh(sc, 1, ticks, 1)
    b = codec.decode(ticks[1], expect=Tick, run_id=RUN, n_agents=sc.n).states
    rows = np.array(b.state)
    rows[0] = agent.own + np.array([0.3, 0.0, 0, 0, 0, 0, 0])  # robot 0 on robot 1's body
    crowded = StateBlock(b.agent, b.tick, b.t, rows, b.sigma)
    payload = codec.encode(Tick(RUN, 1, sc.H, crowded), check=False)
    assert agent.fast_tick(payload) is None
    answer = codec.decode(_reference(agent, payload)[0], expect=AgentState, run_id=RUN,
                          n_agents=sc.n)  # fmt: skip
    assert answer.report and answer.report[0]["kind"] == "contact"


@pytest.mark.parametrize(
    "why, change",
    [
        ("free-running", lambda sc: (sc, {"realtime": True})),
        ("a lossy link", lambda sc: (sc.with_comm(drop=0.1), {})),
        ("a delayed link", lambda sc: (sc.with_comm(delay=0.2), {})),
        ("pose noise", lambda sc: (sc.with_plant(pose_noise=0.01), {})),
        ("a plant unlike the model", lambda sc: (sc.with_plant(L1_error=0.05), {})),
        ("another law", lambda sc: (sc.with_controllers({"A2": ControllerSpec("apf")}), {})),
    ],
)
def test_agents_off_the_ordinary_path_never_take_it(why, change):
    sc, kw = change(load("arrowhead"))
    agent = Agent(sc, 1, RUN, **kw)
    assert agent._fast is None, why


def test_the_node_publishes_and_drops_as_the_python_path(tmp_path):
    """An agent process's handler with and without the compiled tick, over a run's Ticks mixed
    with every kind of bad payload: the same states published, the same drops counted."""
    sc = load("arrowhead")
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(sc))
    ticks = _lockstep(sc, 12)
    wire = msgpack.unpackb(ticks[5], raw=False)
    bad = [
        b"\xc1",  # not_msgpack
        msgpack.packb([1, 2]),  # not_map
        msgpack.packb({**wire, "schema": 99}),  # bad_schema
        msgpack.packb({**wire, "type": "stop"}),  # wrong_type
        msgpack.packb({**wire, "run_id": "other"}),  # wrong_run
        msgpack.packb({k: v for k, v in wire.items() if k != "t"}),  # bad_fields
        msgpack.packb({**wire, "tick": -3}),  # bad_value
        msgpack.packb({**wire, "states": {**wire["states"], "agent": np.arange(7, dtype="<i4")
                                          .tobytes()[4:] + b"\x63\x00\x00\x00"}}),  # fmt: skip
    ]
    runs = {}
    for fast in (True, False):
        node = AgentNode(AgentOptions(RUN, None, 3, str(path)))
        node.pub, node.fast = SentPuts(), fast
        for k, payload in enumerate(ticks):
            node.on_tick(FakeSample(payload))
            node.on_tick(FakeSample(bad[k % len(bad)]))
            node.on_tick(FakeSample(payload))  # a repeat: nothing new to answer
        runs[fast] = (node.pub.sent, node.drops.counts(), dict(node.delivered), node.agent.tick)
    assert runs[True] == runs[False]
    sent, drops, _, tick = runs[True]
    assert len(sent) == 12 and tick == 12
    assert {"not_msgpack", "not_map", "bad_schema", "wrong_type", "wrong_run", "bad_fields",
            "bad_value", "unknown_agent"} <= set(drops)  # fmt: skip


def test_a_node_that_answers_ticks_itself_keeps_the_python_path(tmp_path):
    """A subclass with its own `_pump` (ros2/bridge.py's PlayedAgent, a test's liar) computes
    its answers itself: the compiled tick must not answer for it."""

    class Played(AgentNode):
        def _pump(self) -> None:
            pass

    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(load("arrowhead")))
    opts = AgentOptions(RUN, None, 1, str(path))
    assert AgentNode(opts).fast and not Played(opts).fast
