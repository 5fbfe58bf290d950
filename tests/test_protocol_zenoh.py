"""Zenoh-level tests of trailerflock.protocol.session: isolation, liveliness, config safety.

Every session binds to 127.0.0.1 on a free port with multicast scouting off; every child
process is killed in a finally block.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from pace import within

from trailerflock.protocol import keys
from trailerflock.protocol import session as zs
from trailerflock.protocol.codec import DropCounter, decode_or_count, encode
from trailerflock.protocol.messages import AgentState, Tick

PY = sys.executable


def wait_until(predicate, timeout: float, interval: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)
    return True


class Tokens:
    """The liveliness tokens under a key expression: those alive, those lost (watch_liveliness)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.alive: set[str] = set()
        self.lost: set[str] = set()
        self.sub = zs.watch_liveliness(session, key_expr, self._update)

    def _update(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(key)
        elif key in self.alive:
            self.alive.discard(key)
            self.lost.add(key)


@pytest.fixture
def router() -> Iterator[tuple[zenoh.Session, str]]:
    sess, endpoint = zs.open_router()
    try:
        yield sess, endpoint
    finally:
        sess.close()


def _child(code: str, *args: str) -> subprocess.Popen:
    """A venv Python child running ``code``; it prints lines we can wait for. Its stdin is a
    pipe from us, so a child that waits on ``sys.stdin.read()`` exits if pytest itself dies."""
    return subprocess.Popen(
        [PY, "-c", textwrap.dedent(code), *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _reap(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(5)


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    if not out or not out[0]:
        err = proc.stderr.read() if proc.poll() is not None else "(still running)"
        raise AssertionError(f"child printed nothing within {timeout} s; stderr: {err}")
    return out[0].strip()


TOKEN_HOLDER = """
import sys
from trailerflock.protocol import session as zs
endpoint, key = sys.argv[1], sys.argv[2]
sess = zs.open_session("client", connect=[endpoint])
token = zs.declare_token(sess, key)
print("ready", flush=True)
sys.stdin.read()  # until the test kills us or goes away
"""


# ---------------------------------------------------------------- config safety


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.20:7447", "udp/10.0.0.1:7447",
     "tcp/example.org:7447", "serial//dev/ttyUSB0"],
)
def test_make_config_refuses_remote_listen(endpoint):
    with pytest.raises(zs.RemoteEndpointError, match="allow_remote"):
        zs.make_config("router", listen=[endpoint])
    with pytest.raises(zs.RemoteEndpointError):
        zs.make_config("peer", overrides={"listen/endpoints": [endpoint]})
    config = zs.make_config("router", listen=[endpoint], allow_remote=True)
    assert endpoint in config.get_json("listen/endpoints")


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/127.0.0.1:7447", "tcp/127.0.0.2:0", "tcp/[::1]:7447", "tcp/localhost:7447",
     "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/tf.sock"],
)
def test_make_config_accepts_loopback_listen(endpoint):
    zs.make_config("router", listen=[endpoint])


def test_make_config_defaults_are_local_and_quiet():
    import json

    for mode in ("peer", "router", "client"):
        config = zs.make_config(mode)
        assert json.loads(config.get_json("mode")) == mode
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        listen = json.loads(config.get_json("listen/endpoints"))
        assert all(zs.is_loopback_endpoint(ep) for ep in listen)
        assert listen == ([] if mode == "client" else ["tcp/127.0.0.1:0"])
    with pytest.raises(ValueError):
        zs.make_config("server")


def test_config_file_cannot_enable_multicast_or_remote_listen(tmp_path):
    import json

    path = tmp_path / "z.json5"
    path.write_text(
        '{ listen: { endpoints: ["tcp/0.0.0.0:0"] },'
        ' scouting: { multicast: { enabled: true } } }'
    )
    with pytest.raises(zs.RemoteEndpointError):
        zs.make_config("peer", config_file=path)
    config = zs.make_config("peer", [zs.tcp_endpoint(0)], config_file=path)
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    config = zs.make_config("peer", config_file=path, allow_remote=True)
    assert json.loads(config.get_json("scouting/multicast/enabled")) is True


def test_free_port_is_bindable():
    import socket

    port = zs.free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


# ---------------------------------------------------------------- pub/sub


def test_client_router_round_trip_and_drops(router):
    """agent (client) -> world (router) and -> another agent (client), garbage counted."""
    sess, endpoint = router
    run = keys.new_run_id()
    msg = AgentState(run, 1, 1, 0.1, (0.1,) * 7, (0.0,) * 3, (0, 0))
    client = zs.open_session("client", connect=[endpoint])
    other = zs.open_session("client", connect=[endpoint])
    try:
        results = []
        for receiver in (sess, other):
            counter, got, done = DropCounter(), [], threading.Event()

            def on_state(sample, counter=counter, got=got, done=done) -> None:
                m = decode_or_count(sample.payload, counter, expect=AgentState, run_id=run,
                                    n_agents=2)
                if m is not None:
                    got.append((str(sample.key_expr), m))
                    done.set()

            zs.declare_subscriber(receiver, keys.states_wildcard(run), on_state)
            results.append((counter, got, done))
        pub = zs.declare_fast_publisher(client, keys.state_key(run, 1))
        time.sleep(0.2)
        pub.put(b"garbage")
        pub.put(encode(msg))
        for counter, got, done in results:
            assert done.wait(5)
            assert got == [(keys.state_key(run, 1), msg)]
            assert wait_until(lambda counter=counter: counter.total == 1, 2)
            assert counter.counts() == {"not_msgpack": 1}
    finally:
        other.close()
        client.close()


def test_two_runs_on_different_ports_are_isolated():
    run_a, run_b = keys.new_run_id() + "a", keys.new_run_id() + "b"
    router_a, ep_a = zs.open_router()
    router_b, ep_b = zs.open_router()
    assert ep_a != ep_b
    sessions = [router_a, router_b]
    try:
        client_a = zs.open_session("client", connect=[ep_a])
        client_b = zs.open_session("client", connect=[ep_b])
        sessions += [client_a, client_b]
        seen: dict[str, list[str]] = {"a": [], "b": [], "other": []}
        for name, sess in (("a", router_a), ("a", client_a), ("b", router_b), ("b", client_b)):
            sess.declare_subscriber(
                "trailerflock/**", lambda s, name=name: seen[name].append(str(s.key_expr))
            )
        # another run id on network a hears nothing of run a
        client_a.declare_subscriber(
            keys.run_wildcard("another-run"), lambda s: seen["other"].append(str(s.key_expr))
        )
        time.sleep(0.3)
        client_a.put(keys.tick_key(run_a), encode(Tick(run_a, 1, 0.1)))
        router_a.put(keys.state_key(run_a, 0), b"x")
        client_b.put(keys.tick_key(run_b), encode(Tick(run_b, 1, 0.1)))
        assert wait_until(lambda: len(seen["a"]) >= 4 and len(seen["b"]) >= 2, 5), seen
        time.sleep(0.3)
        assert sorted(seen["a"]) == sorted([keys.tick_key(run_a), keys.state_key(run_a, 0)] * 2)
        assert seen["b"] == [keys.tick_key(run_b)] * 2
        assert seen["other"] == []
    finally:
        for sess in reversed(sessions):
            sess.close()


def test_tick_published_right_after_token_reaches_the_child(router):
    """A child that declares its subscriber before its token gets the very first tick."""
    sess, endpoint = router
    run = keys.new_run_id()
    code = """
    import sys, threading
    from trailerflock.protocol import keys, session as zs
    endpoint, run, i = sys.argv[1], sys.argv[2], int(sys.argv[3])
    sess = zs.open_session("client", connect=[endpoint])
    got = threading.Event()
    zs.declare_subscriber(sess, keys.tick_key(run), lambda s: got.set())
    token = zs.declare_token(sess, keys.liveliness_key(run, "agent", i))
    print("got" if got.wait(10) else "missed", flush=True)
    """
    n = 4
    tokens = Tokens(sess, keys.liveliness_wildcard(run, "agent"))
    procs = [_child(code, endpoint, run, str(i)) for i in range(n)]
    try:
        wanted = {keys.liveliness_key(run, "agent", i) for i in range(n)}
        assert wait_until(lambda: wanted <= tokens.alive, 30)
        zs.declare_fast_publisher(sess, keys.tick_key(run)).put(encode(Tick(run, 0, 0.0)))
        assert [_readline(p, 15) for p in procs] == ["got"] * n
    finally:
        tokens.sub.undeclare()
        _reap(procs)


# ---------------------------------------------------------------- liveliness


def test_liveliness_loss_on_sigkill_is_seen_within_2s(router):
    sess, endpoint = router
    run = keys.new_run_id()
    key = keys.liveliness_key(run, "agent", 0)
    events: list[tuple[str, bool, float]] = []

    def on_change(sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        events.append((str(sample.key_expr), alive, time.monotonic()))

    sub = zs.watch_liveliness(sess, keys.liveliness_wildcard(run), on_change)
    proc = _child(TOKEN_HOLDER, endpoint, key)
    try:
        assert _readline(proc, 30) == "ready"
        assert wait_until(lambda: (key, True) in [(k, a) for k, a, _ in events], 5)
        t_kill = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        assert wait_until(lambda: any(not a for _, a, _ in events), within(2.0)), events
        k, alive, t_seen = next(e for e in events if not e[1])
        assert k == key and not alive
        assert t_seen - t_kill < within(2.0)
        assert proc.wait(5) == -signal.SIGKILL
    finally:
        sub.undeclare()
        _reap([proc])


def test_undeclared_token_and_history(router):
    sess, endpoint = router
    run = keys.new_run_id()
    client = zs.open_session("client", connect=[endpoint])
    try:
        token = zs.declare_token(client, keys.liveliness_key(run, "world"))
        time.sleep(0.2)
        tokens = Tokens(sess, keys.liveliness_wildcard(run))  # history: sees it at once
        key = keys.liveliness_key(run, "world")
        assert wait_until(lambda: key in tokens.alive, 5)
        token.undeclare()
        assert wait_until(lambda: tokens.lost == {key}, 5)
        tokens.sub.undeclare()
    finally:
        client.close()


def test_client_waits_for_a_router_that_starts_late():
    endpoint = zs.tcp_endpoint(zs.free_port())
    holder: list[zenoh.Session] = []
    starter = threading.Timer(0.5, lambda: holder.append(zs.open_session("router", [endpoint])))
    starter.start()
    try:
        client = zs.open_session("client", connect=[endpoint], connect_timeout=5)
        client.close()
    finally:
        starter.join()
        for s in holder:
            s.close()
    with pytest.raises(zenoh.ZError):
        zs.open_session("client", connect=[zs.tcp_endpoint(zs.free_port())],
                        connect_timeout=0.2)


@pytest.mark.parametrize("router_low, client_low", [(True, False), (False, True)])
def test_low_latency_transport_is_the_default_and_mixed_nodes_still_talk(router_low, client_low):
    """trailerflock's sessions ask for the low-latency transport; a node that does not (its own
    config) still connects and delivers, over the default transport."""
    config = zs.make_config("client", [], ["tcp/127.0.0.1:7447"])
    assert zs._get(config, "transport/unicast/lowlatency") is True
    assert zs._get(config, "transport/unicast/qos/enabled") is False
    off = {"transport/unicast/lowlatency": False, "transport/unicast/qos/enabled": True}
    router, endpoint = zs.open_router(overrides=None if router_low else off)
    try:
        client = zs.open_session("client", [], [endpoint], overrides=None if client_low else off)
        try:
            got: list[bytes] = []
            keep = lambda s: got.append(s.payload.to_bytes())  # noqa: E731
            with zs.declare_subscriber(router, "mixed/x", keep):
                assert wait_until(lambda: bool(list(client.info.routers_zid())), 5.0)
                time.sleep(0.2)  # the subscription reaches the client
                client.put("mixed/x", b"hello")
                assert wait_until(lambda: got == [b"hello"], 5.0), got
        finally:
            client.close()
    finally:
        router.close()
