"""The agent process: one robot over Zenoh, a shell around the pure `Agent` (agent.py).

`python -m trailerflock.agents.node --run-id R --id A3 --scenario FILE --connect tcp/HOST:PORT`
(or `trailerflock agent ...`; `--index K` names the robot by its 0-based index instead, as the
launcher does) subscribes to the world's ticks (and, on the p2p wire, to its peers' states),
turns their bytes into messages for its `Agent`, and publishes the state the agent computes. A
liveliness token tells the world at once when the process dies. This module imports only the
wire, the agents' core and the scenario format, so an agent process stays lean.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import zenoh

from ..protocol import codec, keys, lifecycle, session
from ..protocol.messages import AgentState, Stop, Tick
from ..protocol.session import SessionOptions
from .agent import Agent

WORLD_GRACE_S = 1.0  # how long a lost world token waits for the world's Stop
START_REPEAT_S = 0.25  # the start state is published again this often until the first Tick
IDLE_TIMEOUT_S = 90.0  # longer than the world's startup timeout (60 s), which names who is late


@dataclass(frozen=True)
class AgentOptions:
    """run_id: the run's id; robot: the robot's id ("A3", `--id`) or index: its 0-based index
    (`--index`), exactly one of them; scenario: the resolved scenario file; realtime:
    free-running, never wait for peers; idle_timeout: exit when nothing arrives for this many
    seconds."""

    run_id: str
    robot: str | None
    index: int | None
    scenario: str
    session: SessionOptions = field(default_factory=SessionOptions)
    realtime: bool = False
    idle_timeout: float = IDLE_TIMEOUT_S
    parent_pid: int | None = None

    @staticmethod
    def from_args(args: argparse.Namespace) -> AgentOptions:
        return AgentOptions(
            run_id=keys.validate_run_id(args.run_id),
            robot=args.robot,
            index=args.index,
            scenario=args.scenario,
            session=SessionOptions.from_args(args),
            realtime=args.realtime,
            idle_timeout=args.idle_timeout,
            parent_pid=args.parent_pid,
        )


class AgentNode:
    """Bytes in, messages to the Agent, its messages out as bytes. Handlers run on Zenoh's
    callback threads under one lock; the next state is published as soon as the last input it
    needs arrives, with no hand-off to another thread. The main thread only waits for the end."""

    def __init__(self, opts: AgentOptions):
        from ..scenario import load

        self.opts = opts
        self.sc = sc = load(opts.scenario)
        self.me = resolve_index(sc, opts.robot, opts.index)
        self.run_id = opts.run_id
        self.agent_keys = keys.AgentKeys(opts.run_id)
        self.agent = Agent(sc, self.me, opts.run_id, realtime=opts.realtime)
        self.agent.stepper.period(sc.start_state())  # load the kernels now (the model: no draws)
        self.drops = codec.DropCounter()
        self.delivered: collections.Counter[str] = collections.Counter()  # samples by kind
        self.per_tick: collections.Counter[int] = collections.Counter()  # peer states by tick
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.why: list[str] = []
        self.heard = time.monotonic()
        self.pub: zenoh.Publisher | None = None
        self.world_seen = False  # the world's token: its state subscriber is in place
        self.declared = False  # all our subscribers are declared (they travel before the state)
        # on the relay wire the Tick bundles the row: its ordinary tick is one compiled call,
        # unless a subclass answers ticks itself (its own _pump: ros2/bridge.py's PlayedAgent)
        self.fast = opts.session.wire == "relay" and type(self)._pump is AgentNode._pump

    # ---------------------------------------------------------------- handlers

    def on_tick(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if self.fast:  # the ordinary tick in one compiled call (Agent.fast_tick)
            with self.lock:
                if not self.done.is_set() and (out := self.agent.fast_tick(payload)) is not None:
                    self.delivered["tick"] += 1
                    self.heard = time.monotonic()
                    self.pub.put(out)
                    return
        msg = codec.decode_or_count(
            payload, self.drops, expect=Tick, run_id=self.run_id, n_agents=self.sc.n
        )
        if msg is not None:
            with self.lock:
                self.delivered["tick"] += 1
                self.heard = time.monotonic()
                self.agent.on_tick(msg)
                self._pump()

    def on_state(self, sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(
            sample.payload, self.drops, expect=AgentState, run_id=self.run_id, n_agents=self.sc.n
        )
        if msg is None or msg.agent == self.me:
            return
        if self.agent_keys.index(str(sample.key_expr)) != msg.agent:
            self.drops.add("key_mismatch", f"{sample.key_expr} carries agent {msg.agent}")
            return
        with self.lock:
            self.delivered["state"] += 1
            self.per_tick[msg.tick] += 1
            self.heard = time.monotonic()
            self.agent.on_state(msg)
            self._pump()

    def on_stop(self, sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(sample.payload, self.drops, expect=Stop, run_id=self.run_id)
        if msg is not None:
            self.end(f"the world ended the run: {msg.outcome}")

    def on_world(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:  # declared after the world's subscribers
            with self.lock:
                self.world_seen = True
                self.heard = time.monotonic()
                self._publish_start()
            return
        # the world drops its token right after its Stop, which may arrive a moment later
        timer = threading.Timer(WORLD_GRACE_S, self.end, args=("the world disappeared",))
        timer.daemon = True
        timer.start()

    def end(self, reason: str) -> None:
        self.why.append(reason)  # the first reason is the one reported
        self.done.set()

    def _publish_start(self) -> None:
        """(lock held) The start state (tick 0), until a first Tick shows the world has it.
        Published only once the world's token is seen, and again every START_REPEAT_S: a state
        put before the world's subscriber existed is lost, whatever the order of startup.
        Repeats are harmless: every receiver keeps the first state of a (robot, tick)."""
        started = self.delivered["tick"] > 0
        if self.declared and self.world_seen and not started and not self.done.is_set():
            self.pub.put(codec.encode(self.agent.first_message()))

    def _pump(self) -> None:
        """(lock held) Publish every state the agent can compute now; nothing once it ended."""
        while self.agent.ready() and not self.done.is_set():
            self.pub.put(codec.encode(self.agent.advance(), check=False))

    # ---------------------------------------------------------------- main thread

    def wait_end(self) -> None:
        while not self.done.wait(START_REPEAT_S):
            with self.lock:
                self._publish_start()
            if time.monotonic() - self.heard > self.opts.idle_timeout:
                self.end(f"nothing heard for {self.opts.idle_timeout:g} s")

    def serve(self) -> int:
        """Run until the world announces the end, the world disappears, or a signal."""
        lifecycle.install_signal_handlers(self.end)
        with session.open_node(self.opts.session, "client") as zs, self.joined(zs):
            watches = lifecycle.watch(
                zs,
                self.opts.parent_pid,
                on_router_lost=lambda: self.end("the world's router was lost"),
                on_parent_gone=lambda: self.end("the launcher died"),
                parent_grace=lifecycle.PARENT_GRACE_S,
            )
            self.wait_end()
            watches.stop()
        return self.report()

    @contextlib.contextmanager
    def joined(self, zs: zenoh.Session) -> Iterator[None]:
        """The robot's place in the run on session `zs`: its state publisher, its subscribers
        and, last, its liveliness token; the start state goes out once the world is seen. On
        leaving, no handler publishes any more and everything is undeclared."""
        rid, me = self.run_id, self.me
        p2p = self.opts.session.wire == "p2p"
        with (
            session.declare_fast_publisher(zs, keys.state_key(rid, me)) as self.pub,
            session.declare_subscriber(zs, keys.tick_key(rid), self.on_tick),
            session.declare_subscriber(zs, keys.stop_key(rid), self.on_stop),
            session.watch_liveliness(zs, keys.liveliness_key(rid, "world"), self.on_world),
            session.declare_subscriber(
                zs, keys.states_wildcard(rid), self.on_state, remote_only=True
            )
            if p2p  # on the relay wire the ticks carry the peers' states
            else contextlib.nullcontext(),
            session.declare_token(zs, keys.liveliness_key(rid, "agent", me)),
        ):
            with self.lock:
                self.declared = True
                self._publish_start()
            try:
                yield
            finally:
                with self.lock:  # no handler publishes after this
                    self.done.set()

    def report(self) -> int:
        """The final log lines (the reason, samples delivered by kind, drops); the exit code."""
        rid, why = self.sc.ids[self.me], self.why[0]
        counts = " ".join(f"{k}={self.delivered[k]}" for k in ("tick", "state"))
        inner = [self.per_tick[k] for k in range(1, self.agent.tick)]  # ticks all peers reached
        counts += f" state_per_tick={min(inner)}-{max(inner)}" if inner else " state_per_tick=-"
        print(f"agent {rid}: {why} at tick {self.agent.tick}", file=sys.stderr)
        print(f"agent {rid}: delivered {counts}", file=sys.stderr)
        if self.drops.total:
            print(f"agent {rid}: dropped {self.drops.counts()}", file=sys.stderr)
        return 0 if why.startswith("the world ended") else 3


def resolve_index(sc, robot: str | None, index: int | None) -> int:
    """The 0-based index of the agent's robot: `index` (`--index K`) as it is, or the robot whose
    id is `robot` (`--id A3`); an id that is no robot's but reads as an index 0..n-1 is that
    index (so `--id 2` still works where no robot is called "2"; the launcher uses `--index`)."""
    if index is not None:
        if not 0 <= index < sc.n:
            raise SystemExit(f"trailerflock agent: --index {index} is not in 0..{sc.n - 1}")
        return index
    if robot in sc.ids:
        return sc.ids.index(robot)
    try:
        k = int(robot)
    except (TypeError, ValueError):
        k = -1
    if not 0 <= k < sc.n:
        raise SystemExit(
            f"trailerflock agent: --id {robot!r} is neither a robot id ({', '.join(sc.ids)})"
            f" nor an index in 0..{sc.n - 1}"
        )
    return k


def add_arguments(p: argparse.ArgumentParser) -> None:
    lifecycle.add_arguments(p)
    p.add_argument("--run-id", required=True, help="the run's id (shared by all its processes)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", dest="robot", help="the robot's id (A3); else an index 0..n-1")
    who.add_argument("--index", type=int, help="the robot's 0-based index in the scenario")
    p.add_argument("--scenario", required=True, help="scenario file (the resolved scenario.toml)")
    session.add_session_arguments(p, connect_required=True)
    p.add_argument("--realtime", action="store_true", help="free-running: never wait for peers")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=IDLE_TIMEOUT_S,
        help="exit when nothing arrives for this many seconds (default: %(default)g)",
    )


def serve(args: argparse.Namespace) -> int:
    """`trailerflock agent`: the parsed command line to a running agent."""
    return AgentNode(AgentOptions.from_args(args)).serve()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock agent")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
