"""The agent process: one robot, its own state, its view of the flock, and a short event loop.

`trailerflock agent --run-id R --index I --scenario FILE --connect tcp/HOST:PORT` holds robot I's
true state, subscribes to its peers' states and the world's ticks, applies the delay model to
what it receives (`PeerBuffer`), advances with the run's peer model (`Stepper`) on every tick, and
publishes its new state. A liveliness token tells the world at once when the process dies.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import zenoh

from ..protocol import codec, keys, session
from ..protocol.messages import AgentState, Stop, Tick
from .agent import Agent

WORLD_GRACE_S = 1.0  # how long a lost world token waits for the world's Stop


def serve(args: argparse.Namespace) -> int:
    """Run one agent until the world announces the end, the world disappears, or a signal.

    Messages are handled on Zenoh's callback threads under one lock; the state for the next tick
    is computed and published as soon as the last input it needs arrives, with no hand-off to
    another thread. The main thread only waits for the end.
    """
    from ..scenario import load

    sc = load(args.scenario)
    me = resolve_index(sc, args.index)
    run_id = keys.validate_run_id(args.run_id)
    agent = Agent(sc, me, run_id, realtime=args.realtime)
    agent.stepper.advance(sc.start_state(), me, "hold")  # load the kernels now
    drops = codec.DropCounter()
    lock = threading.Lock()
    done = threading.Event()
    why: list[str] = []
    heard = [time.monotonic()]
    pub = None
    n = sc.n

    def pump() -> None:
        while agent.ready() and not done.is_set():  # (lock held) nothing once the end is known
            pub.put(codec.encode(agent.advance()))

    def end(reason: str) -> None:
        why.append(reason)  # the first reason is the one reported
        done.set()

    def on_state(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(
            sample.payload, drops, expect=AgentState, run_id=run_id, n_agents=n
        )
        if msg is None or msg.agent == me:
            return
        if keys.agent_index_from_key(run_id, str(sample.key_expr)) != msg.agent:
            drops.add("key_mismatch", f"{sample.key_expr} carries agent {msg.agent}")
            return
        with lock:
            heard[0] = time.monotonic()
            agent.on_state(msg)
            pump()

    def on_tick(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(sample.payload, drops, expect=Tick, run_id=run_id, n_agents=n)
        if msg is not None:
            with lock:
                heard[0] = time.monotonic()
                for st in msg.states:
                    if st.agent != me:
                        agent.on_state(st)
                agent.on_tick(msg)
                pump()

    def on_stop(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(sample.payload, drops, expect=Stop, run_id=run_id)
        if msg is not None:
            end(f"the world ended the run: {msg.outcome}")

    def on_world(sample: zenoh.Sample) -> None:
        # the world drops its token right after its Stop, which may arrive a moment later
        if sample.kind == zenoh.SampleKind.DELETE:
            timer = threading.Timer(WORLD_GRACE_S, end, args=("the world disappeared",))
            timer.daemon = True
            timer.start()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _f: end(signal.Signals(signum).name))

    zs = session.open_session(
        "client",
        connect=args.connect,
        config_file=args.zenoh_config,
        connect_timeout=args.connect_timeout,
    )
    try:
        pub = zs.declare_publisher(
            keys.state_key(run_id, me),
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        subs = [
            zs.declare_subscriber(keys.tick_key(run_id), on_tick),
            zs.declare_subscriber(keys.stop_key(run_id), on_stop),
            zs.liveliness().declare_subscriber(keys.liveliness_key(run_id, "world"), on_world),
        ]
        if args.wire == "p2p":
            subs.append(
                zs.declare_subscriber(
                    keys.states_wildcard(run_id), on_state, allowed_origin=zenoh.Locality.REMOTE
                )
            )
        token = zs.liveliness().declare_token(keys.liveliness_key(run_id, "agent", me))
        with lock:
            pub.put(codec.encode(agent.first_message()))
        while not done.wait(1.0):
            if time.monotonic() - heard[0] > args.idle_timeout:
                end(f"nothing heard for {args.idle_timeout:g} s")
        with lock:  # no callback is running or will publish after this
            del token, subs
        print(f"agent {sc.ids[me]}: {why[0]} at tick {agent.tick}", file=sys.stderr)
        if drops.total:
            print(f"agent {sc.ids[me]}: dropped {drops.counts()}", file=sys.stderr)
        return 0 if why[0].startswith("the world ended") else 3
    finally:
        zs.close()


def resolve_index(sc, index: str) -> int:
    """An agent is named by its 0-based index or by its robot id (e.g. "A3")."""
    if index in sc.ids:
        return sc.ids.index(index)
    try:
        k = int(index)
    except ValueError:
        k = -1
    if not 0 <= k < sc.n:
        raise SystemExit(
            f"trailerflock agent: --id {index!r} is neither a robot id ({', '.join(sc.ids)})"
            f" nor an index in 0..{sc.n - 1}"
        )
    return k


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", required=True, help="the run's id (shared by all its processes)")
    p.add_argument("--id", dest="index", required=True, help="robot id (A3) or 0-based index")
    p.add_argument("--scenario", required=True, help="scenario file (the resolved scenario.toml)")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        required=True,
        help="Zenoh endpoint of the router/world, e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument("--zenoh-config", help="extra Zenoh json5 config (TLS, auth, ...)")
    p.add_argument("--connect-timeout", type=float, default=10.0)
    p.add_argument("--realtime", action="store_true", help="free-running: never wait for peers")
    session.add_wire_argument(p)
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=60.0,
        help="exit when nothing arrives for this many seconds",
    )
