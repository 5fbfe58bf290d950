"""Tests of trailerflock.protocol: keys, messages, codec, Zenoh sessions and liveliness."""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from trailerflock.protocol import codec, keys
from trailerflock.protocol.codec import (
    BAD_FIELDS,
    BAD_SCHEMA,
    BAD_VALUE,
    NOT_MAP,
    NOT_MSGPACK,
    UNKNOWN_AGENT,
    WRONG_RUN,
    WRONG_TYPE,
    DecodeError,
    DropCounter,
    decode,
    decode_or_count,
    encode,
)
from trailerflock.protocol.messages import (
    EMPTY_BLOCK,
    SCHEMA_VERSION,
    AgentState,
    Obstacles,
    Row,
    StateBlock,
    Stop,
    Tick,
)

RUN = "test-run_1"
N = 6


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


REPORT = (
    {"kind": "contact", "robots": ["A3", "A4"], "bodies": ["trailer", "tractor"],
     "obstacle": None, "constraint": "", "value": -1e-9, "t": 620.0125,
     "detected_by": "A3", "x": 40.5, "y": None},
)  # fmt: skip


PLANT = np.array([0.25, -1e-3, 2e-310, 0.0125, -0.0, 7.5])  # actuator (3), disturbance (3)


def _state(**kw) -> AgentState:
    base = dict(
        run_id=RUN,
        agent=2,
        tick=17,
        t=1.7000000000000002,
        state=np.array([10.0, 14.000000000000002, 0.1, -0.2, 0.5, math.pi / 360, 5e-324]),
        sigma=np.array([-1.2345678901234567e-300, 3.0, 1 / 3]),
        peer_ticks=np.array([16, 16, 16, 15, 16, -1], dtype=np.int64),
        report=(),
    )
    base.update(kw)
    return AgentState(**base)


def _block(*states: AgentState) -> StateBlock:
    return StateBlock.of(states)


MESSAGES = [
    Tick(RUN, 0, 0.0),
    Tick(RUN, 17, 1.7000000000000002, _block(_state(agent=0), _state(agent=2, report=REPORT))),
    Tick(RUN, 123456, 12345.600000000001),
    _state(),
    _state(report=REPORT),
    _state(plant=PLANT),
    _state(report=REPORT, plant=PLANT),
    Obstacles(RUN, ((40.0, 20.0, 2.5), (40.0, 8.0, 2.5))),
    Obstacles(RUN, ()),
    Stop(RUN, 36000, 3600.0, "converged", "leader in target disc, flock at rest"),
    Stop(RUN, 5, 0.5, "contact", "A3 touched A4", _block(*(_state(agent=i, tick=5)
                                                           for i in range(N)))),
]  # fmt: skip


def _raw(msg) -> dict:
    """The wire map of ``msg`` (to tamper with)."""
    return msgpack.unpackb(encode(msg), raw=False)


def _expect_error(payload: bytes, reason: str, expect=AgentState, **kw) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(payload, expect=expect, run_id=kw.pop("run_id", RUN), n_agents=N, **kw)
    assert info.value.reason == reason, info.value
    return info.value


# ---------------------------------------------------------------- keys


def test_keys_layout_and_parsing():
    assert keys.tick_key(RUN) == f"trailerflock/{RUN}/tick"
    assert keys.state_key(RUN, 3) == f"trailerflock/{RUN}/agent/3/state"
    assert keys.states_wildcard(RUN) == f"trailerflock/{RUN}/agent/*/state"
    assert keys.obstacles_key(RUN) == f"trailerflock/{RUN}/world/obstacles"
    assert keys.stop_key(RUN) == f"trailerflock/{RUN}/world/stop"
    assert keys.liveliness_key(RUN, "agent", 4) == f"trailerflock/{RUN}/alive/agent/4"
    assert keys.liveliness_key(RUN, "world") == f"trailerflock/{RUN}/alive/world"
    assert keys.liveliness_key(RUN, "recorder") == f"trailerflock/{RUN}/alive/recorder"
    assert keys.liveliness_wildcard(RUN, "agent") == f"trailerflock/{RUN}/alive/agent/*"
    assert keys.row_key(RUN) == f"trailerflock/{RUN}/world/row"
    for i in (0, 5, 123):
        assert keys.agent_index_from_key(RUN, keys.state_key(RUN, i)) == i
        assert keys.agent_index_from_key(RUN, keys.liveliness_key(RUN, "agent", i)) == i
        assert keys.role_from_liveliness_key(RUN, keys.liveliness_key(RUN, "agent", i)) == (
            "agent", i)
    assert keys.role_from_liveliness_key(RUN, keys.liveliness_key(RUN, "world")) == (
        "world", None)
    cached = keys.AgentKeys(RUN)
    for bad in (
        keys.state_key("other", 1),
        f"trailerflock/{RUN}/agent/01/state",
        f"trailerflock/{RUN}/agent/-1/state",
        f"trailerflock/{RUN}/agent/x/state",
        f"trailerflock/{RUN}/agent/1/state/extra",
        f"trailerflock/{RUN}/agent/1",
        keys.tick_key(RUN),
        f"trailerflock/{RUN}x/agent/1/state",
    ):
        assert keys.agent_index_from_key(RUN, bad) is None, bad
        assert cached.index(bad) is None and cached.index(bad) is None, bad
    for i in (0, 5, 123):  # remembered once parsed: the same answers as agent_index_from_key
        assert cached.index(keys.state_key(RUN, i)) == cached.index(keys.state_key(RUN, i)) == i
    assert sorted(cached._known.values()) == [0, 5, 123]  # only keys that parse are kept
    with pytest.raises(ValueError):
        keys.state_key(RUN, -1)
    with pytest.raises(ValueError):
        keys.state_key(RUN, True)
    with pytest.raises(ValueError):
        keys.liveliness_key(RUN, "agent")
    with pytest.raises(ValueError):
        keys.liveliness_key(RUN, "world", 0)
    with pytest.raises(ValueError):
        keys.liveliness_key(RUN, "pilot")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a b", "run$", "é", "x" * 65, None, 3])
def test_run_id_validation(bad):
    with pytest.raises(keys.InvalidRunId, match="run id"):
        keys.tick_key(bad)


def test_new_run_id_is_valid_and_fresh():
    ids = {keys.new_run_id() for _ in range(100)}
    assert len(ids) == 100
    for run_id in ids:
        assert keys.validate_run_id(run_id) == run_id


def test_zenoh_key_expressions_match():
    import zenoh

    wild = zenoh.KeyExpr(keys.states_wildcard(RUN))
    assert wild.intersects(zenoh.KeyExpr(keys.state_key(RUN, 7)))
    assert not wild.intersects(zenoh.KeyExpr(keys.state_key(RUN + "2", 7)))
    assert not wild.intersects(zenoh.KeyExpr(keys.tick_key(RUN)))
    alive = zenoh.KeyExpr(keys.liveliness_wildcard(RUN, "agent"))
    assert alive.intersects(zenoh.KeyExpr(keys.liveliness_key(RUN, "agent", 0)))
    assert not alive.intersects(zenoh.KeyExpr(keys.liveliness_key(RUN, "world")))


# ---------------------------------------------------------------- codec round trip


def _leaves(obj) -> list:
    """Every scalar inside a message, depth first (floats as their 8 bytes, arrays as dtype and
    bytes)."""
    if hasattr(obj, "__dataclass_fields__"):
        return [x for name in obj.__dataclass_fields__ for x in _leaves(getattr(obj, name))]
    if isinstance(obj, np.ndarray) and obj.dtype.kind == "f":
        return [(obj.dtype.str, obj.shape, obj.tobytes())]
    if isinstance(obj, np.ndarray):  # integers: the wire's width is its own
        return [("int", obj.shape, obj.tolist())]
    if isinstance(obj, tuple | list):
        return [x for v in obj for x in _leaves(v)]
    if isinstance(obj, dict):
        return [x for k in sorted(obj) for x in [k, *_leaves(obj[k])]]
    return [(type(obj), _bits(obj) if isinstance(obj, float) else obj)]


def _carried(msg):
    """`msg` as the wire carries it (a bundle has no peer ticks or reports)."""
    return replace(msg, states=msg.states.carried()) if hasattr(msg, "states") else msg


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip_is_bit_exact(msg):
    out = decode(encode(msg), expect=type(msg), run_id=RUN, n_agents=N)
    msg = _carried(msg)
    assert out == msg
    assert type(out) is type(msg)
    assert out.schema == SCHEMA_VERSION
    assert _leaves(out) == _leaves(msg)


def test_equality_is_bitwise():
    assert _state() == _state()
    assert _state() != _state(state=_state().state + 1e-15)
    assert _state() != _state(report=REPORT)
    assert _state(sigma=np.array([-0.0, 0.0, 0.0])) != _state(sigma=np.zeros(3))


def test_round_trip_of_special_floats():
    odd = np.array([-0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 0.1 + 0.2,
                    math.pi, -1e-320])  # fmt: skip
    msg = _state(state=odd, t=-0.0)
    out = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
    assert _leaves(out) == _leaves(msg)
    assert math.copysign(1.0, out.state[0]) == -1.0


def test_numbers_travel_as_binary_blocks():
    """float64 and int32 blocks, little-endian: the state's 7 floats are its 56 bytes."""
    msg = _state()
    raw = _raw(msg)
    assert raw["state"] == msg.state.astype("<f8").tobytes() and len(raw["state"]) == 56
    assert raw["sigma"] == msg.sigma.astype("<f8").tobytes()
    assert raw["peer_ticks"] == msg.peer_ticks.astype("<i4").tobytes()
    payload = encode(msg)
    assert b"\xca" not in payload  # msgpack float32 marker never used ...
    assert payload.count(b"\xcb") == 1  # ... and t is the only float outside the blocks
    tick = Tick(RUN, 17, 1.7, _block(*(_state(agent=i) for i in range(N))))
    block = _raw(tick)["states"]
    assert sorted(block) == ["agent", "sigma", "state", "t", "tick"]  # what receivers use
    assert len(block["state"]) == 8 * 7 * N and len(block["agent"]) == 4 * N
    assert len(encode(tick)) < 700  # six states in one sample


def test_decoded_blocks_are_arrays_of_the_payload():
    tick = Tick(RUN, 17, 1.7, _block(*(_state(agent=i) for i in range(N))))
    out = decode(encode(tick), expect=Tick, run_id=RUN, n_agents=N)
    assert out.states.state.shape == (N, 7) and out.states.state.dtype == np.float64
    assert out.states.peer_ticks is None and out.states.reports == ()  # the world's only
    assert not out.states.state.flags.writeable  # a view of the payload, never copied
    again = out.states.states(RUN)
    assert [s.agent for s in again] == list(range(N))
    assert again[3].state.tobytes() == _state(agent=3).state.tobytes()


def test_encode_accepts_numpy_and_lists():
    msg = _state(
        state=list(_state().state),
        sigma=tuple(_state().sigma),
        peer_ticks=list(_state().peer_ticks),
        agent=np.int64(2),
        t=np.float64(1.7000000000000002),
    )
    out = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
    assert out == _state()
    assert type(out.agent) is int and type(out.t) is float
    assert out.state.dtype == np.float64 and out.peer_ticks.dtype.kind == "i"


def test_encode_refuses_what_receivers_would_drop():
    for bad in (
        _state(state=np.ones(6)),
        _state(state=np.array([math.nan] + [1.0] * 6)),
        _state(sigma=np.array([math.inf, 0.0, 0.0])),
        _state(tick=-1),
        _state(peer_ticks=np.array([0, -2])),
        _state(report=({"kind": 3.0j},)),
        _state(report=({"kind": "contact", "robots": [["nested"]]},)),
        Obstacles(RUN, ((1.0, 2.0, 0.0),)),
        Stop(RUN, 1, 0.1, ""),
    ):
        with pytest.raises((ValueError, TypeError)):
            encode(bad)
    with pytest.raises(TypeError):
        encode(_state(tick=1.5))  # a float tick is not an index
    with pytest.raises(ValueError):
        encode(Tick(None, 1, 0.1))
    with pytest.raises(TypeError):
        encode({"type": "tick"})
    with pytest.raises(ValueError, match="run"):
        encode(Tick(RUN, 17, 1.7, (_state(run_id="other"),)))


def test_bundles_may_be_given_as_agent_states():
    states = tuple(_state(agent=i) for i in (3, 0, 1))
    assert encode(Tick(RUN, 17, 1.7, states)) == encode(Tick(RUN, 17, 1.7, _block(*sorted(
        states, key=lambda st: st.agent))))  # fmt: skip


def test_error_details_are_bounded():
    d = _raw(_state())
    d["state"] = [1.0] * 100000
    err = _expect_error(msgpack.packb(d), BAD_VALUE)
    assert len(str(err)) < 400
    d["state"] = np.full(100000, math.nan).tobytes()
    err = _expect_error(msgpack.packb(d), BAD_VALUE)
    assert len(str(err)) < 400


# ---------------------------------------------------------------- codec errors


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x92\x01", b"\x81\xa1a", b"\xff" * 40, b"\x91\x01\x02",
     b"\x82\x01\x02\x03\x04", bytes(range(256))],
)
def test_garbage_bytes(payload):
    err = _expect_error(payload, NOT_MSGPACK)
    assert str(err).startswith(NOT_MSGPACK)


@pytest.mark.parametrize("obj", [[1, 2, 3], 42, "tick", None, 1.5, b"bytes"])
def test_msgpack_but_not_a_map(obj):
    _expect_error(msgpack.packb(obj), NOT_MAP)


@pytest.mark.parametrize("version", [0, 1, 2, 4, -1, "3", 3.0, None, True])
def test_wrong_schema_version(version):
    d = _raw(_state())
    d["schema"] = version
    _expect_error(msgpack.packb(d), BAD_SCHEMA)
    del d["schema"]
    _expect_error(msgpack.packb(d), BAD_SCHEMA)
    # a future version is reported as such even if its fields changed
    _expect_error(msgpack.packb({"schema": 4, "type": "agent_state", "x": 1}), BAD_SCHEMA)
    _expect_error(encode(replace(_state(), schema=4), check=False), BAD_SCHEMA)
    _expect_error(encode(replace(_state(), schema=1), check=False), BAD_SCHEMA)  # the old lists
    _expect_error(encode(replace(_state(), schema=2), check=False), BAD_SCHEMA)  # before Row


def test_wrong_message_type():
    _expect_error(encode(Tick(RUN, 1, 0.1)), WRONG_TYPE, expect=AgentState)
    _expect_error(encode(_state()), WRONG_TYPE, expect=Tick)
    d = _raw(_state())
    d["type"] = "agentstate"
    _expect_error(msgpack.packb(d), WRONG_TYPE)
    del d["type"]
    _expect_error(msgpack.packb(d), WRONG_TYPE)
    with pytest.raises(TypeError):
        decode(encode(_state()), expect=dict, run_id=RUN)


def test_wrong_run_id():
    _expect_error(encode(_state(run_id="other-run")), WRONG_RUN)
    _expect_error(encode(Tick("other-run", 1, 0.1)), WRONG_RUN, expect=Tick)
    d = _raw(_state())
    d["run_id"] = 7
    _expect_error(msgpack.packb(d), WRONG_RUN)
    del d["run_id"]
    _expect_error(msgpack.packb(d), BAD_FIELDS)


def test_unknown_agent_index():
    payload = encode(_state(agent=N, peer_ticks=np.zeros(N, np.int64)))
    _expect_error(payload, UNKNOWN_AGENT)
    bigger = encode(_state(agent=N, peer_ticks=np.zeros(N + 1, np.int64)))
    assert decode(bigger, expect=AgentState, run_id=RUN, n_agents=N + 1).agent == N
    assert decode(payload, expect=AgentState, run_id=RUN).agent == N  # n_agents unknown
    d = _raw(_state())
    d["agent"] = -1
    _expect_error(msgpack.packb(d), BAD_VALUE)


def test_missing_and_extra_fields():
    d = _raw(_state())
    del d["sigma"]
    err = _expect_error(msgpack.packb(d), BAD_FIELDS)
    assert "sigma" in str(err)
    d = _raw(_state())
    d["extra"] = 1
    err = _expect_error(msgpack.packb(d), BAD_FIELDS)
    assert "extra" in str(err)


def _f8(*v) -> bytes:
    return np.array(v, dtype="<f8").tobytes()


def _i4(*v) -> bytes:
    return np.array(v, dtype="<i4").tobytes()


@pytest.mark.parametrize(
    "field, value",
    [
        ("agent", 1.0),
        ("agent", True),
        ("agent", "1"),
        ("tick", 1.0),
        ("tick", -5),
        ("t", 1),
        ("t", "1.0"),
        ("t", math.nan),
        ("t", math.inf),
        ("state", [1.0] * 7),  # an array, not a block
        ("state", _f8(*[1.0] * 6)),
        ("state", _f8(*[1.0] * 8)),
        ("state", _f8(*[1.0] * 6) + b"\x00"),
        ("state", _f8(*[1.0] * 6, math.nan)),
        ("state", _f8(*[1.0] * 6, -math.inf)),
        ("state", "1234567"),
        ("state", {"x": 1.0}),
        ("state", None),
        ("sigma", _f8(0.0, 0.0)),
        ("sigma", [0.0, 0.0, None]),
        ("sigma", _f8(0.0, 0.0, math.nan)),
        ("peer_ticks", _i4(1, 2, 3)),
        ("peer_ticks", _i4(*[1] * N) + b"\x00"),
        ("peer_ticks", _i4(*[1] * N) * 2),
        ("peer_ticks", _i4(0, 0, 0, 0, 0, -2)),
        ("peer_ticks", [1] * N),
        ("peer_ticks", 5),
        ("report", None),
        ("report", "A2 touched A3"),
        ("report", [1, 2]),
        ("report", [{"kind": "contact", "k" * 33: 2}]),
        ("report", [{"kind": b"bytes"}]),
        ("report", [{"kind": {"nested": 1}}]),
        ("report", [{"robots": ["A1", 2]}]),
        ("report", [{"robots": ["A1"] * 5}]),
        ("report", [{"kind": "x" * 201}]),
        ("report", [{f"k{i}": 0 for i in range(17)}]),
        ("report", [{"kind": "contact"}] * 65),
    ],
)
def test_wrong_field_types(field, value):
    d = _raw(_state())
    d[field] = value
    _expect_error(msgpack.packb(d, use_bin_type=True, strict_types=False), BAD_VALUE)


@pytest.mark.parametrize(
    "msg, field, value",
    [
        (Obstacles(RUN, ((1.0, 2.0, 3.0),)), "obstacles", [[1.0, 2.0]]),
        (Obstacles(RUN, ((1.0, 2.0, 3.0),)), "obstacles", [[1.0, 2.0, -3.0]]),
        (Obstacles(RUN, ((1.0, 2.0, 3.0),)), "obstacles", [[1.0, math.nan, 3.0]]),
        (Obstacles(RUN, ((1.0, 2.0, 3.0),)), "obstacles", [1.0, 2.0, 3.0]),
        (Obstacles(RUN, ((1.0, 2.0, 3.0),)), "obstacles", {"a": 1}),
        (Stop(RUN, 1, 0.1, "contact"), "outcome", ""),
        (Stop(RUN, 1, 0.1, "contact"), "reason", 3),
        (Tick(RUN, 1, 0.1), "tick", None),
    ],
)
def test_wrong_field_types_other_messages(msg, field, value):
    d = _raw(msg)
    d[field] = value
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=type(msg))


def test_bundled_states_in_tick():
    tick = Tick(RUN, 17, 1.7, _block(*(_state(agent=i, report=REPORT * (i == 4))
                                      for i in range(N))))  # fmt: skip
    assert tick.states.reports == ((4, REPORT),)  # the world's row keeps the reports ...
    out = decode(encode(tick), expect=Tick, run_id=RUN, n_agents=N)
    assert out == _carried(tick) and out.states.reports == ()  # ... the tick does not carry them

    def tampered(**changes) -> bytes:
        d = _raw(tick)
        d["states"].update(changes)
        return msgpack.packb(d, use_bin_type=True)

    # free-running: an agent's newest state may be older
    older = tampered(tick=_i4(16, *[17] * (N - 1)))
    assert decode(older, expect=Tick, run_id=RUN, n_agents=N).states.tick[0] == 16
    for bad, reason in [
        (dict(tick=_i4(18, *[17] * (N - 1))), BAD_VALUE),  # never from the future
        (dict(tick=_i4(*[17] * (N - 1))), BAD_VALUE),  # one tick short
        (dict(agent=_i4(0, 0, 2, 3, 4, 5)), BAD_VALUE),  # an agent twice
        (dict(agent=_i4(1, 0, 2, 3, 4, 5)), BAD_VALUE),  # out of order
        (dict(agent=_i4(-1, 1, 2, 3, 4, 5)), BAD_VALUE),
        (dict(agent=_i4(0, 1, 2, 3, 4, N)), UNKNOWN_AGENT),
        (dict(state=_f8(*[1.0] * (7 * N - 1))), BAD_VALUE),
        (dict(state=_f8(*[1.0] * (7 * N - 1), math.nan)), BAD_VALUE),
        (dict(sigma=_f8(*[0.0] * (3 * N - 1), math.inf)), BAD_VALUE),
        (dict(t=_f8(*[1.7] * (N - 1), math.nan)), BAD_VALUE),
        (dict(agent=_f8(*range(N))), BAD_VALUE),  # 8-byte values where 4 are due
        (dict(tick=[17] * N), BAD_VALUE),
        (dict(peer_ticks=_i4(*[0] * (N * N))), BAD_VALUE),  # not carried
        (dict(reports=[]), BAD_VALUE),
        (dict(run_id=RUN), BAD_VALUE),  # bundled states carry no header
    ]:
        _expect_error(tampered(**bad), reason, expect=Tick)
    d = _raw(tick)
    d["states"] = [1, 2]
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    d["states"] = None
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    encode(Tick(RUN, 18, 1.8, _block(_state())))  # an older state is fine (free-running)
    with pytest.raises(ValueError):
        encode(Tick(RUN, 16, 1.6, _block(_state())))  # the state is for tick 17: from the future
    empty = decode(encode(Tick(RUN, 3, 0.3)), expect=Tick, run_id=RUN, n_agents=N)
    assert empty.states is EMPTY_BLOCK and len(empty.states) == 0


def test_ext_types_and_non_string_keys_are_rejected():
    d = _raw(Tick(RUN, 1, 0.1))
    d["t"] = msgpack.ExtType(5, b"12345678")
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    _expect_error(msgpack.packb({1: 2}), NOT_MSGPACK, expect=Tick)  # strict_map_key


def test_decode_or_count_never_raises_and_counts():
    counter = DropCounter()
    good = encode(_state())
    assert decode_or_count(good, counter, expect=AgentState, run_id=RUN, n_agents=N) == _state()
    assert decode_or_count(b"\xc1", counter, expect=AgentState, run_id=RUN) is None
    assert decode_or_count(good, counter, expect=AgentState, run_id="x") is None
    assert decode_or_count(good, counter, expect=AgentState, run_id="x") is None
    assert decode_or_count(object(), counter, expect=AgentState, run_id=RUN) is None

    class ZBytesLike:
        def to_bytes(self) -> bytes:
            return good

    assert decode_or_count(ZBytesLike(), counter, expect=AgentState, run_id=RUN) == _state()
    assert counter.counts() == {NOT_MSGPACK: 1, WRONG_RUN: 2, "internal": 1}
    assert counter.total == 4
    assert "run id" in counter.last_detail(WRONG_RUN)


def test_drop_counter_is_thread_safe():
    counter = DropCounter()

    def work() -> None:
        for _ in range(5000):
            decode_or_count(b"\xc1", counter, expect=Tick, run_id=RUN)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter.counts() == {NOT_MSGPACK: 20000}


def test_per_tick_decode_takes_the_compiled_path():
    """A 24-agent state and a 24-state Tick are read by `_wire.c`, not by msgpack and the full
    checks (their cost is measured by `benchmarks/zenoh_baseline.py`, not asserted here)."""
    state = _state(peer_ticks=np.arange(24, dtype=np.int64))
    bundle = encode(Tick(RUN, 17, 1.7, _block(*(replace(state, agent=i) for i in range(24)))))
    assert codec._wire is not None, "the compiled wire checker is not built"
    assert codec._wire_state(encode(state), RUN, 24) == state
    fast = codec._wire_tick(bundle, RUN, 24)
    assert fast is not None and fast == decode(bundle, expect=Tick, run_id=RUN, n_agents=24)


# ---------------------------------------------------------------- fast paths == full checks


def _outcome(payload: bytes, expect: type, n_agents: int | None):
    """The decoded message, or the reason it is dropped."""
    try:
        return decode(payload, expect=expect, run_id=RUN, n_agents=n_agents)
    except DecodeError as exc:
        return exc.reason


def _mutations(rng: np.random.Generator, wire: dict) -> list[dict]:
    """Per-tick message maps with one field (or one bundled field) changed."""
    nasty = [-1, 0, 2, 7, 99, True, 1.5, math.nan, math.inf, "x", b"", b"\x00" * 8, (), None]
    out = []
    for key in wire:
        for v in nasty:
            out.append({**wire, key: v})
        out.append({k: v for k, v in wire.items() if k != key})  # the key left out
        if isinstance(wire[key], bytes) and wire[key]:
            raw = bytearray(wire[key])
            for _ in range(4):  # a float64 or int32 word overwritten with nan, inf or junk
                at = int(rng.integers(0, len(raw) // 4)) * 4
                word = rng.choice([b"\x00\x00\xf8\x7f", b"\x00\x00\xf0\x7f", b"\xff\xff\xff\xff"])
                out.append({**wire, key: bytes(raw[:at] + word + raw[at + 4 :])})
            out.append({**wire, key: bytes(raw[:-4])})
        if isinstance(wire[key], dict):
            out += [{**wire, key: m} for m in _mutations(rng, wire[key])]
    return out


def test_fast_paths_decide_like_the_full_checks(monkeypatch):
    """The compiled per-tick fast path (`_wire.c`) accepts exactly what the full checks accept,
    with the same message; what it passes on is named by the full checks (forced here by
    switching it off)."""

    rng = np.random.default_rng(7)
    row = tuple(_state(agent=i, peer_ticks=np.array([16, 16, 16])) for i in range(3))
    messages = [
        (_state(peer_ticks=np.array([16, -1, 16])), AgentState),
        (_state(peer_ticks=np.array([16, -1, 16]), plant=PLANT), AgentState),
        (Tick(RUN, 17, 1.7, _block(*row)), Tick),
        (Tick(RUN, 17, 1.7, _block(row[0], row[2])), Tick),  # not a whole row: full path
        (_row_msg(plant=False), Row),
        (_row_msg(plant=True), Row),
    ]
    cases = accepted = 0
    for msg, kind in messages:
        wire = msgpack.unpackb(encode(msg), raw=False)
        payloads = [msgpack.packb(d, use_bin_type=True) for d in [wire, *_mutations(rng, wire)]]
        payloads.append(msgpack.packb(dict(reversed(list(wire.items()))), use_bin_type=True))
        raw = encode(msg)
        payloads += [raw + b"\x00", raw[:-1], raw[:10], b"", b"\x80"]
        for _ in range(400):  # bytes flipped anywhere: headers, keys, lengths, numbers
            flipped = bytearray(raw)
            for at in rng.integers(0, len(raw), size=int(rng.integers(1, 3))):
                flipped[at] = int(rng.integers(0, 256))
            payloads.append(bytes(flipped))
        for payload in payloads:
            d = payload
            for n_agents in (None, 3, 2, N):
                compiled = _outcome(payload, kind, n_agents)
                with monkeypatch.context() as m:
                    m.setattr(codec, "_wire", None)
                    full = _outcome(payload, kind, n_agents)
                assert type(compiled) is type(full) and compiled == full, (
                    d, n_agents, compiled, full)  # fmt: skip
                cases += 1
                accepted += not isinstance(full, str)
    assert cases > 3000 and 300 < accepted < cases - 1000, (cases, accepted)
    ok = _outcome(encode(messages[2][0]), Tick, 3)
    assert ok == Tick(RUN, 17, 1.7, _block(*row).carried())
    assert codec._wire is not None and codec._wire_tick(encode(messages[2][0]), RUN, 3) == ok
    assert codec._wire_state(encode(messages[0][0]), RUN, 3) == messages[0][0]
    assert codec._wire_state(encode(messages[1][0]), RUN, 3) == messages[1][0]  # with a plant
    for row in (_row_msg(plant=False), _row_msg(plant=True)):  # the recorder's Rows, compiled
        assert codec._wire_row(encode(row), RUN, N) == row


# ---------------------------------------------------------------- the optional plant


def test_plant_round_trips_on_both_paths(monkeypatch):
    """An AgentState with a plant decodes to the same message, bit for bit, on the compiled
    path and on the full checks; without one its plant decodes as None."""
    with_plant, without = _state(plant=PLANT), _state()
    for msg in (with_plant, without):
        fast = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
        with monkeypatch.context() as m:
            m.setattr(codec, "_wire", None)
            full = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
        assert fast == full == msg
        assert (fast.plant is None) is (msg.plant is None)
    assert codec._wire_state(encode(with_plant), RUN, N) == with_plant  # not passed on
    got = decode(encode(with_plant), expect=AgentState, run_id=RUN, n_agents=N).plant
    assert got.dtype == np.float64 and got.tobytes() == PLANT.tobytes()
    assert with_plant != without and with_plant != _state(plant=PLANT + 1e-15)


def test_bytes_without_plant_are_unchanged():
    """A state without a plant encodes to today's map, key for key (no 'plant', not even nil),
    so runs whose robots move as the model send the bytes they always sent."""
    msg = _state(report=REPORT)
    legacy = {
        "type": "agent_state", "schema": SCHEMA_VERSION, "run_id": RUN, "agent": 2, "tick": 17,
        "t": msg.t, "state": msg.state.astype("<f8").tobytes(),
        "sigma": msg.sigma.astype("<f8").tobytes(),
        "peer_ticks": msg.peer_ticks.astype("<i4").tobytes(), "report": list(REPORT),
    }  # fmt: skip
    assert encode(msg) == msgpack.packb(legacy, use_bin_type=True)
    assert encode(replace(msg, plant=None)) == encode(msg)
    plant = encode(replace(msg, plant=PLANT))
    assert plant == msgpack.packb({**legacy, "plant": PLANT.tobytes()}, use_bin_type=True)


@pytest.mark.parametrize(
    "value, words",
    [
        (struct.pack("<5d", *PLANT[:5]), "must hold 6"),
        (struct.pack("<7d", *PLANT, 1.0), "must hold 6"),
        (b"", "must hold 6"),
        (struct.pack("<6d", 0.0, 0.0, math.nan, 0.0, 0.0, 0.0), "must be finite"),
        (struct.pack("<6d", 0.0, 0.0, 0.0, 0.0, 0.0, -math.inf), "must be finite"),
        ([0.0] * 6, "must be a bin"),
        (None, "must be a bin"),
        (1.5, "must be a bin"),
        ("plant", "must be a bin"),
    ],
    ids=["short", "long", "empty", "nan", "inf", "list", "nil", "float", "str"],
)
def test_bad_plant_is_rejected_naming_the_field(value, words, monkeypatch):
    payload = msgpack.packb({**_raw(_state()), "plant": value}, use_bin_type=True)
    for compiled in (True, False):
        with monkeypatch.context() as m:
            if not compiled:
                m.setattr(codec, "_wire", None)
            err = _expect_error(payload, BAD_VALUE)
        assert "plant" in err.detail and words in err.detail, err.detail
    with pytest.raises(ValueError, match="plant"):
        encode(_state(plant=np.array([0.0, math.nan, 0.0, 0.0, 0.0, 0.0])))
    with pytest.raises(ValueError, match="plant"):
        encode(_state(plant=np.zeros(5)))


def test_plant_only_where_optional():
    """'plant' is an AgentState key only: on a Tick it is an extra field, and it does not stand
    in for a required key."""
    tick = msgpack.packb({**_raw(MESSAGES[1]), "plant": PLANT.tobytes()}, use_bin_type=True)
    assert "'plant'" in _expect_error(tick, BAD_FIELDS, expect=Tick).detail
    wire = {**_raw(_state()), "plant": PLANT.tobytes()}
    del wire["report"]
    err = _expect_error(msgpack.packb(wire, use_bin_type=True), BAD_FIELDS)
    assert "report" in err.detail


def test_state_blocks_leave_the_plant_to_the_world():
    """StateBlock.of ignores the states' plants (Ticks do not carry them): a Tick or Stop built
    from states with plants encodes to the bytes of one built from the same states without."""
    states = [_state(agent=i, tick=5, plant=PLANT + i) for i in range(N)]
    bare = [replace(s, plant=None) for s in states]
    assert StateBlock.of(states) == StateBlock.of(bare)
    assert all(s.plant is None for s in StateBlock.of(states).states(RUN))
    for msg in (Tick(RUN, 5, 0.5, StateBlock.of(states)), Stop(RUN, 5, 0.5, "contact", "", states)):
        assert encode(msg) == encode(replace(msg, states=StateBlock.of(bare)))
        assert b"plant" not in encode(msg)


def test_a_report_the_world_cannot_read_is_dropped_not_assembled():
    """A report entry must be a known kind with its robots: anything else is a bad value, so
    the state is dropped and counted instead of losing the row in the world's assembly."""
    from trailerflock.protocol.messages import BARRIER_KINDS, FAULT_KINDS
    from trailerflock.world.rules import FAILURES, OUTCOMES

    # every kind a report may carry ends a run: a barrier as a failure, a fault as itself
    assert set(BARRIER_KINDS) <= set(FAILURES) and set(FAULT_KINDS) <= set(OUTCOMES)
    base = dict(run_id="r", agent=1, tick=5, t=0.5, state=np.zeros(7), sigma=np.zeros(3),
                peer_ticks=np.full(3, 4, np.int64))  # fmt: skip
    good = AgentState(**base, report=({"kind": "contact", "robots": ["A1", "A2"]},))
    assert codec.decode(codec.encode(good), expect=AgentState, run_id="r", n_agents=3) == good
    for bad in ({"note": "hi"}, {"kind": "nonsense", "robots": ["A1"]}, {"kind": "contact"}):
        payload = codec.encode(AgentState(**base, report=(bad,)), check=False)
        with pytest.raises(codec.DecodeError) as err:
            codec.decode(payload, expect=AgentState, run_id="r", n_agents=3)
        assert err.value.reason == codec.BAD_VALUE


# ---------------------------------------------------------------- schema 3: Row, Stop.announced


def _row_msg(plant: bool = True) -> Row:
    block = StateBlock(
        np.arange(N), np.full(N, 7), np.full(N, 0.7), np.arange(N * 7.0).reshape(N, 7),
        np.ones((N, 3)),
    )  # fmt: skip
    return Row(RUN, 7, 0.7, block, np.arange(N), np.full((N, 6), -0.5) if plant else None)


@pytest.mark.parametrize("plant", [True, False])
def test_a_row_round_trips_bit_for_bit(plant):
    row = _row_msg(plant)
    got = decode(encode(row), expect=Row, run_id=RUN, n_agents=N)
    assert got == row
    assert ("plant" in msgpack.unpackb(encode(row))) == plant


def test_a_row_holds_every_robot_at_its_tick():
    row = _row_msg()
    b = row.states
    some = StateBlock(b.agent[:2], b.tick[:2], b.t[:2], b.state[:2], b.sigma[:2])
    for bad in (
        replace(row, states=some, peer_age=row.peer_age[:2], plant=None),  # not every robot
        replace(row, states=replace(b, tick=np.array([7] * (N - 1) + [6]))),  # another tick
        replace(row, peer_age=-row.peer_age - 1),  # a negative age
        replace(row, plant=np.full((N, 6), np.nan)),
    ):
        _expect_error(encode(bad, check=False), BAD_VALUE, expect=Row)
    d = msgpack.unpackb(encode(row))
    del d["peer_age"]
    _expect_error(msgpack.packb(d), BAD_FIELDS, expect=Row)


def test_the_stop_says_which_ticks_were_announced():
    stop = Stop(RUN, 5, 0.5, "t_max", "", announced=4)
    assert decode(encode(stop), expect=Stop, run_id=RUN).announced == 4
    assert decode(encode(replace(stop, announced=-1)), expect=Stop, run_id=RUN).announced == -1
    _expect_error(encode(replace(stop, announced=-2), check=False), BAD_VALUE, expect=Stop)
    d = msgpack.unpackb(encode(stop))
    del d["announced"]
    _expect_error(msgpack.packb(d), BAD_FIELDS, expect=Stop)
