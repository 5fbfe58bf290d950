"""Tests of trailerflock.protocol: keys, messages, codec, Zenoh sessions and liveliness."""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import replace

import msgpack
import pytest

from trailerflock.protocol import keys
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
from trailerflock.protocol.messages import SCHEMA_VERSION, AgentState, Obstacles, Stop, Tick

RUN = "test-run_1"
N = 6


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _state(**kw) -> AgentState:
    base = dict(
        run_id=RUN,
        agent=2,
        tick=17,
        t=1.7000000000000002,
        state=(10.0, 14.000000000000002, 0.1, -0.2, 0.5, math.pi / 360, 5e-324),
        sigma=(-1.2345678901234567e-300, 3.0, 1 / 3),
        peer_ticks=(16, 16, 16, 15, 16, -1),
        contact="",
        contact_t=0.0,
    )
    base.update(kw)
    return AgentState(**base)


MESSAGES = [
    Tick(RUN, 0, 0.0),
    Tick(RUN, 17, 1.7000000000000002, (_state(agent=0), _state(agent=2, contact="x"))),
    Tick(RUN, 123456, 12345.600000000001),
    _state(),
    _state(contact="A2 trailer touched A3 tractor (MO=-1e-9)", contact_t=620.0125),
    Obstacles(RUN, ((40.0, 20.0, 2.5), (40.0, 8.0, 2.5))),
    Obstacles(RUN, ()),
    Stop(RUN, 36000, 3600.0, "converged", "leader in target disc, flock at rest"),
]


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
    assert keys.ready_key(RUN, "agent", 1) == f"trailerflock/{RUN}/ready/agent/1"
    for i in (0, 5, 123):
        assert keys.agent_index_from_key(RUN, keys.state_key(RUN, i)) == i
        assert keys.agent_index_from_key(RUN, keys.liveliness_key(RUN, "agent", i)) == i
        assert keys.role_from_liveliness_key(RUN, keys.liveliness_key(RUN, "agent", i)) == (
            "agent", i)
    assert keys.role_from_liveliness_key(RUN, keys.liveliness_key(RUN, "world")) == (
        "world", None)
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
    """Every scalar inside a message, depth first (floats as their 8 bytes)."""
    if hasattr(obj, "__dataclass_fields__"):
        return [x for name in obj.__dataclass_fields__ for x in _leaves(getattr(obj, name))]
    if isinstance(obj, tuple):
        return [x for v in obj for x in _leaves(v)]
    return [(type(obj), _bits(obj) if isinstance(obj, float) else obj)]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip_is_bit_exact(msg):
    out = decode(encode(msg), expect=type(msg), run_id=RUN, n_agents=N)
    assert out == msg
    assert type(out) is type(msg)
    assert out.schema == SCHEMA_VERSION
    assert _leaves(out) == _leaves(msg)


def test_round_trip_of_special_floats():
    odd = (-0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 0.1 + 0.2,
           math.pi, -1e-320)
    msg = _state(state=odd, t=-0.0, contact_t=1e308)
    out = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
    assert _leaves(out) == _leaves(msg)
    assert math.copysign(1.0, out.state[0]) == -1.0


def test_floats_are_float64_on_the_wire():
    payload = encode(_state())
    assert b"\xca" not in payload  # msgpack float32 marker never used ...
    assert payload.count(b"\xcb") == 1 + 7 + 3 + 1  # ... float64 for t, state, sigma, contact_t


def test_encode_accepts_numpy_and_lists():
    np = pytest.importorskip("numpy")
    msg = _state(
        state=np.array(_state().state),
        sigma=list(_state().sigma),
        peer_ticks=np.array(_state().peer_ticks),
        agent=np.int64(2),
        t=np.float64(1.7000000000000002),
    )
    out = decode(encode(msg), expect=AgentState, run_id=RUN, n_agents=N)
    assert out == _state()
    assert all(type(x) is float for x in out.state)
    assert all(type(x) is int for x in out.peer_ticks)


def test_encode_refuses_what_receivers_would_drop():
    for bad in (
        _state(state=(1.0,) * 6),
        _state(state=(math.nan,) + (1.0,) * 6),
        _state(sigma=(math.inf, 0.0, 0.0)),
        _state(tick=-1),
        _state(peer_ticks=(0, -2)),
        Obstacles(RUN, ((1.0, 2.0, 0.0),)),
        Stop(RUN, 1, 0.1, ""),
    ):
        with pytest.raises(ValueError):
            encode(bad)
    with pytest.raises(TypeError):
        encode(_state(tick=1.5))  # a float tick is not an index
    with pytest.raises(ValueError):
        encode(Tick(None, 1, 0.1))
    with pytest.raises(TypeError):
        encode({"type": "tick"})


def test_error_details_are_bounded():
    d = _raw(_state())
    d["state"] = [1.0] * 100000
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


@pytest.mark.parametrize("version", [0, 2, -1, "1", 1.0, None, True])
def test_wrong_schema_version(version):
    d = _raw(_state())
    d["schema"] = version
    _expect_error(msgpack.packb(d), BAD_SCHEMA)
    del d["schema"]
    _expect_error(msgpack.packb(d), BAD_SCHEMA)
    # a future version is reported as such even if its fields changed
    _expect_error(msgpack.packb({"schema": 2, "type": "agent_state", "x": 1}), BAD_SCHEMA)
    _expect_error(encode(replace(_state(), schema=2), check=False), BAD_SCHEMA)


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
    payload = encode(_state(agent=N, peer_ticks=(0,) * N))
    _expect_error(payload, UNKNOWN_AGENT)
    bigger = encode(_state(agent=N, peer_ticks=(0,) * (N + 1)))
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
        ("state", [1.0] * 6),
        ("state", [1.0] * 8),
        ("state", [1.0] * 6 + [1]),
        ("state", [1.0] * 6 + [math.nan]),
        ("state", [1.0] * 6 + [-math.inf]),
        ("state", "1234567"),
        ("state", {"x": 1.0}),
        ("sigma", [0.0, 0.0]),
        ("sigma", [0.0, 0.0, None]),
        ("peer_ticks", [1, 2, 3]),
        ("peer_ticks", [1.0] * N),
        ("peer_ticks", [0, 0, 0, 0, 0, -2]),
        ("peer_ticks", 5),
        ("contact", None),
        ("contact", b"bytes"),
        ("contact_t", math.nan),
        ("contact_t", 0),
    ],
)
def test_wrong_field_types(field, value):
    d = _raw(_state())
    d[field] = value
    _expect_error(msgpack.packb(d, use_bin_type=True), BAD_VALUE)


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
    tick = Tick(RUN, 17, 1.7, tuple(_state(agent=i) for i in range(N)))
    assert decode(encode(tick), expect=Tick, run_id=RUN, n_agents=N) == tick
    d = _raw(tick)
    d["states"][0]["tick"] = 16  # free-running: an agent's newest state may be older
    assert decode(msgpack.packb(d), expect=Tick, run_id=RUN, n_agents=N).states[0].tick == 16
    d["states"][0]["tick"] = 18  # but never from the future
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    d = _raw(tick)
    d["states"][1]["agent"] = 0
    err = _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    assert "twice" in str(err)
    d = _raw(tick)
    d["states"][1]["run_id"] = RUN
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    d = _raw(tick)
    d["states"][2]["agent"] = N
    _expect_error(msgpack.packb(d), UNKNOWN_AGENT, expect=Tick)
    d = _raw(tick)
    d["states"] = [1, 2]
    _expect_error(msgpack.packb(d), BAD_VALUE, expect=Tick)
    with pytest.raises(ValueError, match="run"):
        encode(Tick(RUN, 17, 1.7, (_state(run_id="other"),)))
    encode(Tick(RUN, 18, 1.8, (_state(),)))  # an older state is fine (free-running)
    with pytest.raises(ValueError):
        encode(Tick(RUN, 16, 1.6, (_state(),)))  # the state is for tick 17: from the future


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


def test_decode_is_fast():
    state = _state(peer_ticks=tuple(range(24)))
    payload = encode(state)
    n = 5000
    t0 = time.perf_counter()
    for _ in range(n):
        decode(payload, expect=AgentState, run_id=RUN, n_agents=24)
    per_call = (time.perf_counter() - t0) / n
    assert per_call < 100e-6, f"{per_call * 1e6:.1f} µs per AgentState decode"
    bundle = encode(Tick(RUN, 17, 1.7, tuple(replace(state, agent=i) for i in range(24))))
    t0 = time.perf_counter()
    for _ in range(200):
        decode(bundle, expect=Tick, run_id=RUN, n_agents=24)
    per_call = (time.perf_counter() - t0) / 200
    assert per_call < 24 * 100e-6, f"{per_call * 1e6:.1f} µs per 24-state Tick decode"
