"""The world process: owns time and the obstacles, runs the lockstep, decides when the run ends.

`trailerflock world --run-id R --scenario FILE --listen tcp/127.0.0.1:PORT --out DIR` opens a
Zenoh session in router mode (agents and recorder connect to it as clients), publishes the
obstacles, waits for every agent's start state, then announces tick k + 1 only after every
agent's state for tick k has arrived. It evaluates the stop conditions of the in-process run,
notices lost agents through liveliness and hung ones by a timeout, announces the end, and writes
trajectory.npz, summary.json and scenario.toml whatever the ending.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ..agents.stepping import warm_up
from ..protocol import codec, keys, session
from ..protocol.messages import AgentState, Obstacles, Stop, Tick
from ..scenario import Scenario, load
from .assembler import Assembler, Row
from .lockstep import Lockstep
from .progress import Progress
from .rules import Ending
from .trajectory import summarize, write_run

MAX_REALTIME_LAG = 50  # ticks the free-running clock may run ahead of the slowest agent


class WorldServer:
    """The world's event handling. Agent states are handled on Zenoh's callback thread, and in
    lockstep the next tick is announced right there, so a tick costs no thread hand-offs; the
    main thread only watches the clock (timeouts, realtime pacing) and the end."""

    def __init__(self, sc: Scenario, args: argparse.Namespace, out: Path, publish_tick):
        self.sc = sc
        self.args = args
        self.out = out
        self.publish_tick = publish_tick
        self.world = Lockstep(sc)
        self.assembler = Assembler(sc.n, sc.H)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.announced = -1
        self.ending: Ending | None = None
        self.ended_at: float | None = None
        self.alive: set[tuple[str, int | None]] = set()
        self.deadline = time.monotonic() + args.startup_timeout
        self.lockstep_t0: float | None = None
        self.next_progress = 0.0
        self.bar = Progress(sc.t_max, sc.substeps, f"{sc.name} distributed", not args.quiet)
        self.relay = args.wire == "relay"
        self.final_states: tuple[AgentState, ...] = ()  # the ending row, which no tick announces
        self.latest: dict[int, AgentState] = {}  # newest state of each agent (relayed in ticks)

    # -- called with the lock held
    def _finish(self, ending: Ending) -> None:
        if self.ending is None:
            self.ending = ending
            self.ended_at = time.time()
            self.wake.set()

    def _pump(self) -> None:
        """Log every complete row, then announce the next tick if the lockstep allows it."""
        while self.ending is None and (row := self.assembler.pop()) is not None:
            ending = self.world.take(row)
            self.deadline = time.monotonic() + self.args.agent_timeout
            now = time.monotonic()
            if now >= self.next_progress:
                self.next_progress = now + 0.5
                _write_json(self.out / "progress.json", {"tick": row.tick, "t": row.t})
            if row.tick > 0:
                log = self.world.log
                self.bar.update(row.tick, row.t, log.lyapunov[-1], min(log.clearance[-1]))
            if ending is not None:
                self.final_states = row.msgs if np.isfinite(row.state).all() else ()
                self._finish(ending)
        if self.ending is not None:
            return
        ready = self.assembler.next_tick - 1
        if (
            self.announced < 0
            and self.args.expect_recorder
            and ("recorder", None) not in self.alive
        ):
            return
        if self.announced < ready and not (self.args.realtime and self.announced >= 0):
            self._announce(ready)

    def _announce(self, tick: int) -> None:
        """Publish Tick(tick); relaying, it carries the newest state of every agent (in
        lockstep exactly the states of `tick`), so that agents need no peer subscriptions."""
        if tick == 0:
            self.lockstep_t0 = time.perf_counter()
        self.announced = tick
        states = ()
        if self.relay and tick > 0:
            states = tuple(self.latest[i] for i in sorted(self.latest))
        self.publish_tick(tick, states)

    # -- callbacks (any thread)
    def on_state(self, msg: AgentState) -> None:
        with self.lock:
            if self.ending is None:
                self.assembler.add(msg)
                old = self.latest.get(msg.agent)
                if old is None or msg.tick > old.tick:
                    self.latest[msg.agent] = msg
                self._pump()

    def on_liveliness(self, role: str, index: int | None, alive: bool) -> None:
        with self.lock:
            if alive:
                self.alive.add((role, index))
                self._pump()
                return
            self.alive.discard((role, index))
            if role == "agent" and self.ending is None:
                k = max(self.assembler.next_tick - 1, 0)
                rid = self.sc.ids[index]
                self._finish(
                    Ending(
                        "agent_lost",
                        k,
                        k * self.sc.H,
                        f"agent {rid} (index {index}) lost at t = {k * self.sc.H:.1f}:"
                        " its liveliness token disappeared",
                        {"agent": rid},
                    )
                )
            self.wake.set()

    def on_signal(self, name: str) -> None:
        with self.lock:
            k = max(self.assembler.next_tick - 1, 0)
            self._finish(Ending("interrupted", k, k * self.sc.H, f"interrupted ({name})"))

    # -- main thread
    def run(self) -> Ending:
        """Until the run ends: check the timeout and, free-running, pace the ticks."""
        pace0 = None
        while True:
            with self.lock:
                if self.ending is not None:
                    return self.ending
                now = time.monotonic()
                wait = 0.25
                if now > self.deadline:
                    self._timeout()
                    continue
                if self.args.realtime and self.announced >= 0:
                    pace0 = pace0 or time.perf_counter()
                    due = pace0 + (self.announced + 1) * self.sc.H / self.args.realtime
                    lag = self.announced - (self.assembler.next_tick - 1)
                    if self.announced < self.world.last_tick and lag < MAX_REALTIME_LAG:
                        if time.perf_counter() >= due:
                            self._announce(self.announced + 1)
                            continue
                        wait = min(wait, due - time.perf_counter())
            self.wake.wait(max(wait, 0.0))
            self.wake.clear()

    def _timeout(self) -> None:
        missing = [self.sc.ids[i] for i in self.assembler.missing()]
        k = self.assembler.next_tick
        what = "start" if k == 0 else f"tick {k}"
        limit = self.args.agent_timeout if k else self.args.startup_timeout
        self._finish(
            Ending(
                "agent_timeout",
                max(k - 1, 0),
                max(k - 1, 0) * self.sc.H,
                f"no state for {what} from {', '.join(missing)} within {limit:g} s",
                {"missing": missing},
            )
        )

    def wait_recorder_done(self, timeout: float) -> None:
        """After Stop, wait until the recorder has written everything (its token disappears)."""
        deadline = time.monotonic() + timeout
        while ("recorder", None) in self.alive and time.monotonic() < deadline:
            self.wake.wait(0.1)
            self.wake.clear()


def serve(args: argparse.Namespace) -> int:
    sc = load(args.scenario)
    run_id = keys.validate_run_id(args.run_id)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = sc.n
    warm_up()
    drops = codec.DropCounter()
    prefix = keys.run_prefix(run_id)
    tick_pub = None

    def publish_tick(k: int, states: tuple[AgentState, ...]) -> None:
        tick_pub.put(codec.encode(Tick(run_id, k, k * sc.H, states), check=False))

    server = WorldServer(sc, args, out, publish_tick)

    def on_any(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        index = keys.agent_index_from_key(run_id, key)
        if index is None:
            drops.add("unknown_agent" if "/agent/" in key else "foreign_key", key)
            return
        msg = codec.decode_or_count(
            sample.payload, drops, expect=AgentState, run_id=run_id, n_agents=n
        )
        if msg is None:
            return
        if msg.agent != index:
            drops.add("key_mismatch", f"{key} carries agent {msg.agent}")
            return
        server.on_state(msg)

    def on_alive(sample: zenoh.Sample) -> None:
        role = keys.role_from_liveliness_key(run_id, str(sample.key_expr))
        if role is not None:
            server.on_liveliness(*role, sample.kind == zenoh.SampleKind.PUT)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: server.on_signal(signal.Signals(signum).name))

    zs = session.open_session(
        "router",
        listen=args.listen,
        connect=args.connect,
        config_file=args.zenoh_config,
        **session.remote_options(args.listen, args.allow_remote),
    )
    t_start = time.perf_counter()
    try:
        fast = dict(express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        tick_pub = zs.declare_publisher(keys.tick_key(run_id), **fast)
        stop_pub = zs.declare_publisher(keys.stop_key(run_id), **fast)
        token = zs.liveliness().declare_token(keys.liveliness_key(run_id, "world"))
        sub = zs.declare_subscriber(f"{prefix}/**", on_any, allowed_origin=zenoh.Locality.REMOTE)
        live = zs.liveliness().declare_subscriber(
            keys.liveliness_wildcard(run_id), on_alive, history=True
        )
        obst = Obstacles(run_id, tuple((o.x, o.y, o.radius) for o in sc.obstacles))
        zs.put(keys.obstacles_key(run_id), codec.encode(obst))
        print(f"READY {' '.join(args.listen)}", flush=True)
        ending = server.run()
        stop_pub.put(
            codec.encode(
                Stop(
                    run_id,
                    ending.tick,
                    ending.t,
                    ending.outcome,
                    ending.reason,
                    server.final_states,
                ),
                check=False,
            )
        )
        if args.expect_recorder:
            server.wait_recorder_done(timeout=args.recorder_timeout)
        del token, sub, live
    finally:
        with server.lock:
            if server.ending is None:
                server._finish(Ending("interrupted", 0, 0.0, "the world process failed"))
            ending = server.ending
            world = server.world
            wall = time.perf_counter() - t_start
            server.bar.close(f"{sc.name}: {ending.outcome} at t = {ending.t:.1f} ({ending.reason})")
            if not world.log.t:  # ended before every start state came in: row 0 is the start
                zero = Row(0, 0.0, sc.start_state(), np.zeros((n, 3)), np.zeros(n, np.int64), [])
                world.take(zero)
            if world.log.t:
                arrays = world.arrays()
                t0 = server.lockstep_t0
                extra = {
                    "run_id": run_id,
                    "dropped_messages": drops.counts(),
                    "realtime": args.realtime,
                    "ended_at_unix": server.ended_at,
                    "startup_s": round((t0 or time.perf_counter()) - t_start, 3),
                    "lockstep_ticks_per_s": round(
                        (len(world.log.t) - 1) / max(time.perf_counter() - t0, 1e-9), 1
                    )
                    if t0
                    else None,
                }
                summary = summarize(
                    arrays, ending, sc, wall_s=wall, mode="distributed", extra=extra
                )
                write_run(out, arrays, summary, sc)
        zs.close()
    return 0 if ending.outcome == "converged" else 1


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", required=True, help="scenario file (name or path)")
    p.add_argument("--out", required=True, help="folder for trajectory.npz and summary.json")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on (default tcp/127.0.0.1 on a free port); naming a"
        " non-loopback one here is the explicit opt-in to serve other hosts",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="also permit the --zenoh-config file's non-loopback listen endpoints and its"
        " multicast scouting",
    )
    p.add_argument("--connect", action="append", default=[], help="a router to connect to")
    p.add_argument("--zenoh-config", help="extra Zenoh json5 config (TLS, auth, ...)")
    p.add_argument(
        "--realtime",
        type=float,
        default=0.0,
        metavar="RATE",
        help="free-running: pace ticks at RATE x wall clock, never wait",
    )
    p.add_argument("--agent-timeout", type=float, default=10.0)
    p.add_argument("--startup-timeout", type=float, default=60.0)
    p.add_argument(
        "--expect-recorder",
        action="store_true",
        help="wait for the recorder before tick 0 and after the end",
    )
    p.add_argument("--recorder-timeout", type=float, default=30.0)
    session.add_wire_argument(p)
    p.add_argument("--quiet", action="store_true")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock world")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
