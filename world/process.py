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
import queue
import signal
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from ..agents.stepping import Stepper, warm_up
from ..protocol import codec, keys, session
from ..protocol.messages import AgentState, Obstacles, Stop, Tick
from .assembler import Assembler, Row
from .progress import Progress
from .rules import Ending, check_tick
from .scenario import Scenario, load
from .trajectory import TrajectoryLog, summarize, write_run

MAX_REALTIME_LAG = 50  # ticks the free-running clock may run ahead of the slowest agent


class Lockstep:
    """The world's bookkeeping, free of I/O: rows in, endings out."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        self.p = scenario.flock_params()
        self.stepper = Stepper(self.p, scenario.dt, scenario.substeps)
        self.assembler = Assembler(scenario.n, scenario.H)
        self.log = TrajectoryLog(scenario.n)
        self.last_tick = int(round(scenario.t_max / scenario.H))
        self.ending: Ending | None = None

    def take(self, row: Row) -> Ending | None:
        """Log one complete row; return the ending if the run ends at it."""
        if row.tick == 0:
            start = self.sc.start_state()
            self.log.append(
                0.0, start, self.stepper.lyapunov(start), self.stepper.clearances(start)
            )
            return None
        clear = self.stepper.clearances(row.state)
        self.log.applied(row.sigma)
        ending = check_tick(
            row.tick, row.t, row.state, clear, self.p, self.sc.ids, self.last_tick, row.reports
        )
        if ending is not None and ending.outcome == "contact" and not np.isfinite(row.state).all():
            return ending
        self.log.append(row.t, row.state, self.stepper.lyapunov(row.state), clear, row.peer_age)
        return ending

    def arrays(self) -> dict[str, np.ndarray]:
        final = self.log.state[-1]
        return self.log.arrays(final_sigma=self.stepper.sigma(final))


def serve(args: argparse.Namespace) -> int:
    sc = load(args.scenario)
    run_id = keys.validate_run_id(args.run_id)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = sc.n
    world = Lockstep(sc)
    warm_up()
    drops = codec.DropCounter()
    events: queue.SimpleQueue = queue.SimpleQueue()
    prefix = keys.run_prefix(run_id)

    def on_any(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        index = keys.agent_index_from_key(run_id, key)
        if index is None and key.startswith(prefix) and "/agent/" in key:
            drops.add("unknown_agent", key)
            return
        if index is None:
            drops.add("foreign_key", key)
            return
        msg = codec.decode_or_count(
            sample.payload, drops, expect=AgentState, run_id=run_id, n_agents=n
        )
        if msg is None:
            return
        if msg.agent != index:
            drops.add("key_mismatch", f"{key} carries agent {msg.agent}")
            return
        events.put(msg)

    def on_alive(sample: zenoh.Sample) -> None:
        role = keys.role_from_liveliness_key(run_id, str(sample.key_expr))
        if role is None:
            return
        events.put(("alive" if sample.kind == zenoh.SampleKind.PUT else "lost", *role))

    def on_signal(signum, _frame) -> None:
        events.put(("signal", signal.Signals(signum).name, None))

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    zs = session.open_session(
        "router",
        listen=args.listen,
        connect=args.connect,
        config_file=args.zenoh_config,
        allow_remote=args.allow_remote,
    )
    alive: set[tuple[str, int | None]] = set()
    bar = Progress(sc.t_max, sc.substeps, f"{sc.name} distributed", not args.quiet)
    t_start = time.perf_counter()
    ending: Ending | None = None
    ended_at = None
    try:
        token = zs.liveliness().declare_token(keys.liveliness_key(run_id, "world"))
        sub = zs.declare_subscriber(f"{prefix}/**", on_any, allowed_origin=zenoh.Locality.REMOTE)
        live = zs.liveliness().declare_subscriber(
            keys.liveliness_wildcard(run_id), on_alive, history=True
        )
        fast = dict(express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        tick_pub = zs.declare_publisher(keys.tick_key(run_id), **fast)
        stop_pub = zs.declare_publisher(keys.stop_key(run_id), **fast)
        obst = Obstacles(run_id, tuple((o.x, o.y, o.radius) for o in sc.obstacles))
        zs.put(keys.obstacles_key(run_id), codec.encode(obst))
        print(f"READY {' '.join(args.listen)}", flush=True)

        announced = -1
        next_progress = 0.0
        deadline = time.monotonic() + args.startup_timeout
        pace0 = None
        while ending is None:
            row = world.assembler.pop()
            if row is not None:
                ending = world.take(row)
                if time.monotonic() >= next_progress:
                    next_progress = time.monotonic() + 0.5
                    _write_json(out / "progress.json", {"tick": row.tick, "t": row.t})
                if row.tick > 0:
                    bar.update(
                        row.tick, row.t, world.log.lyapunov[-1], min(world.log.clearance[-1])
                    )
                deadline = time.monotonic() + args.agent_timeout
                continue
            ready = world.assembler.next_tick - 1
            want_recorder = args.expect_recorder and ("recorder", None) not in alive
            if announced < ready and not (announced < 0 and want_recorder):
                if args.realtime:
                    pace0 = pace0 or time.perf_counter()
                # lockstep: announce the newest complete tick
                announced = ready
                tick_pub.put(codec.encode(Tick(run_id, announced, announced * sc.H)))
                continue
            if args.realtime and announced >= 0 and announced < world.last_tick:
                due = pace0 + (announced + 1) * sc.H / args.realtime
                if time.perf_counter() >= due and announced - ready < MAX_REALTIME_LAG:
                    announced += 1
                    tick_pub.put(codec.encode(Tick(run_id, announced, announced * sc.H)))
                    continue
                wait = max(0.0, min(due - time.perf_counter(), 0.5))
            else:
                wait = 0.5
            try:
                ev = events.get(timeout=max(wait, 1e-4))
            except queue.Empty:
                if time.monotonic() > deadline:
                    missing = [sc.ids[i] for i in world.assembler.missing()]
                    k = world.assembler.next_tick
                    what = "start" if k == 0 else f"tick {k}"
                    ending = Ending(
                        "agent_timeout",
                        k,
                        k * sc.H,
                        f"no state for {what} from {', '.join(missing)} within"
                        f" {args.agent_timeout if k else args.startup_timeout:g} s",
                    )
                continue
            if isinstance(ev, AgentState):
                world.assembler.add(ev)
            elif ev[0] == "alive":
                alive.add((ev[1], ev[2]))
            elif ev[0] == "lost" and ev[1] == "agent":
                k = world.assembler.next_tick - 1
                ending = Ending(
                    "agent_lost",
                    k,
                    max(k, 0) * sc.H,
                    f"agent {sc.ids[ev[2]]} (index {ev[2]}) lost at t = "
                    f"{max(k, 0) * sc.H:.1f}: its liveliness token disappeared",
                    {"agent": sc.ids[ev[2]]},
                )
            elif ev[0] == "signal":
                k = max(world.assembler.next_tick - 1, 0)
                ending = Ending("interrupted", k, k * sc.H, f"interrupted ({ev[1]})")
        ended_at = time.time()
        stop_pub.put(
            codec.encode(Stop(run_id, ending.tick, ending.t, ending.outcome, ending.reason))
        )
        if args.expect_recorder:
            _wait_recorder_done(events, alive, timeout=args.recorder_timeout)
        del token, sub, live
    finally:
        wall = time.perf_counter() - t_start
        if ending is None:
            k = max(world.assembler.next_tick - 1, 0)
            ending = Ending("interrupted", k, k * sc.H, "the world process failed")
        bar.close(f"{sc.name}: {ending.outcome} at t = {ending.t:.1f} ({ending.reason})")
        if world.log.t:
            arrays = world.arrays()
            extra = {
                "run_id": run_id,
                "dropped_messages": drops.counts(),
                "realtime": args.realtime,
                "ended_at_unix": ended_at or time.time(),
            }
            summary = summarize(arrays, ending, sc, wall_s=wall, mode="distributed", extra=extra)
            write_run(out, arrays, summary, sc)
        zs.close()
    return 0 if ending.outcome == "converged" else 1


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def _wait_recorder_done(events: queue.SimpleQueue, alive: set, timeout: float) -> None:
    """After Stop, wait until the recorder has written everything (its token disappears)."""
    deadline = time.monotonic() + timeout
    while ("recorder", None) in alive and time.monotonic() < deadline:
        try:
            ev = events.get(timeout=0.1)
        except queue.Empty:
            continue
        if isinstance(ev, tuple) and ev[0] == "lost" and ev[1] == "recorder":
            alive.discard(("recorder", None))
        elif isinstance(ev, tuple) and ev[0] == "alive":
            alive.add((ev[1], ev[2]))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", required=True, help="scenario file (name or path)")
    p.add_argument("--out", required=True, help="folder for trajectory.npz and summary.json")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on (default loopback only)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="permit listen endpoints reachable from other hosts",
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
    p.add_argument("--quiet", action="store_true")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock world")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
