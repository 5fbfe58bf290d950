"""The ROS 2 bridge: a run on ROS 2 topics, live, and robots played by ROS 2 nodes.

`trailerflock ros2 RUN_JSON` (or `trailerflock run ... --ros2`, which starts it with the run)
joins the run named by its run.json as a Zenoh client and as an rclpy node. It reads the world's
row stream with history (world/rowqueue.py: every row from tick 0 whenever it joins, each
once, in order) and publishes every row on the topics of ros2/topics.py with sim time, the bytes
that `topics.Encoder` makes (the MCAP export writes the same). Its liveliness token
(`P/alive/bridge`) is declared once its ROS publishers exist; a world started with
`--expect-bridge` waits for it before tick 0 and, after the end, until the bridge has
published everything and left.

`--play A3` makes the bridge robot A3's agent on the wire (agents/node.py's `AgentNode`, its
step given to ROS): at each tick it publishes what A3 knows on `NS/A3/view` (its view of the flock
under the run's links, its ghost target, the tick) and waits for A3's next state and sigma on
`NS/A3/answer`, which it sends to the world. docs/ros2.md has the topics, the layouts and a
complete node.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import importlib
import json
import math
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from ..agents.node import AgentNode, AgentOptions
from ..protocol import codec, keys, lifecycle, session
from ..protocol.session import SessionOptions
from ..scenario import InputError, load
from ..world.assembler import Row
from ..world.lockstep import Lockstep
from ..world.rowqueue import RowQueue
from . import topics
from .topics import ANSWER_FIELDS, Qos

INSTALL = "pip install 'trailerflock[ros2]' (Python 3.11), or source a ROS 2 installation"
PUBLISH_PERIOD_S = 0.02  # the main thread publishes the rows queued since, this often
ACK_WAIT_S = 5.0  # at the end, how long reliable subscribers may take to acknowledge
LAST_ROWS_WAIT_S = 5.0  # after the Stop, how long the last rows may take to arrive
NICE = 10  # a bridge that plays no robot runs at this lower CPU priority (`--nice`)


class BridgeError(InputError):
    """A bridge that cannot start: no rclpy, a run.json it cannot read, a robot not in the run."""


def require_rclpy() -> None:
    """One clear error when rclpy (or a message package) cannot be imported."""
    try:
        for module in ("rclpy", "nav_msgs.msg", "visualization_msgs.msg", "rosgraph_msgs.msg"):
            importlib.import_module(module)
    except ImportError as exc:  # rclpy's own message may go on over lines: the first is the cause
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise BridgeError(f"the ROS 2 bridge needs rclpy ({why}): {INSTALL}") from None


@dataclass(frozen=True)
class BridgeOptions:
    """run_json: the run's run.json; play: robots this bridge plays for ROS 2 nodes;
    namespace: the topics' namespace (default: topics.namespace(run id)); marker_every: ticks
    between MarkerArrays; wait_subscribers: before joining, wait (up to wait_timeout s) until
    this many subscribers listen to the first robot's odometry (e.g. `ros2 bag record`, so
    that it gets tick 0); domain_id: the ROS domain (default: ROS_DOMAIN_ID or 0)."""

    run_json: Path
    play: tuple[str, ...] = ()
    namespace: str | None = None
    marker_every: int = topics.MARKER_EVERY
    wait_subscribers: int = 0
    wait_timeout: float = 30.0
    wait_run_json: float = 0.0
    nice: int = NICE
    domain_id: int | None = None
    parent_pid: int | None = None
    quiet: bool = False

    @staticmethod
    def from_args(args: argparse.Namespace) -> BridgeOptions:
        if args.marker_every < 1:
            raise BridgeError(f"--marker-every must be >= 1 tick, got {args.marker_every}")
        if args.namespace is not None and not topics.is_namespace(args.namespace):
            raise BridgeError(f"--namespace {args.namespace!r}: not a ROS namespace (e.g. /flock)")
        return BridgeOptions(
            run_json=Path(args.run_json), play=tuple(args.play), namespace=args.namespace,
            marker_every=args.marker_every, wait_subscribers=args.wait_subscribers,
            wait_timeout=args.wait_timeout, wait_run_json=args.wait_run_json, nice=args.nice,
            domain_id=args.domain_id,
            parent_pid=args.parent_pid, quiet=args.quiet,
        )  # fmt: skip


@dataclass(frozen=True)
class RunInfo:
    """What the bridge needs of run.json: where to join, how, and the scenario file."""

    run_id: str
    endpoint: str
    wire: str
    realtime: bool
    scenario: Path

    @staticmethod
    def read(path: Path, wait: float = 0.0) -> RunInfo:
        """run.json's facts; `wait`: seconds to wait for the file to appear (the launcher starts
        the bridge before it writes run.json, which it does atomically)."""
        deadline = time.monotonic() + wait
        while not Path(path).exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        try:
            info = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise BridgeError(f"{path}: no such file (a run's run.json)") from None
        except (OSError, ValueError) as exc:
            raise BridgeError(f"{path}: not a run.json ({exc})") from None
        for key in ("run_id", "endpoint", "wire"):
            if key not in info:
                raise BridgeError(f"{path}: no {key!r} (is it a distributed run's run.json?)")
        scenario = Path(path).parent / "scenario.toml"
        if not scenario.exists():
            raise BridgeError(f"{scenario}: no such file (written beside run.json by `run`)")
        return RunInfo(keys.validate_run_id(info["run_id"]), info["endpoint"], info["wire"],
                       bool(info.get("realtime")), scenario)  # fmt: skip


def qos_profile(q: Qos):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    keep_all = q.depth == 0
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=1 if keep_all else q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliability == "reliable"
        else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q.durability == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )  # fmt: skip


def message_class(typename: str):
    """The rclpy class of 'pkg/msg/Name'."""
    pkg, _, name = typename.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class RowPublisher:
    """Rows of the run in, ROS 2 messages out (main thread), a batch of rows at a time (the
    Encoder fills each topic's messages of the batch at once). Health of row k waits for row
    k + 1 (the power P of the period that starts at k), as in trajectory.npz; `finish` gives
    the last row its own (P NaN) and its MarkerArray. MarkerArrays: every `every`-th row, but
    at most one per batch (the newest), so that a run faster than 50 such rows per second of
    wall-clock time is drawn at ~50 Hz, not at its own rate."""

    def __init__(self, sc, enc: topics.Encoder, pubs: dict, every: int):
        self.sc, self.enc, self.pubs, self.every = sc, enc, pubs, every
        self.mirror = Lockstep(sc)  # the world's own measures: L, clearances, P
        self.delta = sc.flock_params().delta
        ns = enc.ns
        self.clock = pubs["/clock"]
        self.robot_pubs = [(pubs[f"{ns}/{rid}/odom"], pubs[f"{ns}/{rid}/trailer"])
                           for rid in sc.ids]  # fmt: skip
        self.health_pub, self.marker_pub = pubs[f"{ns}/health"], pubs[f"{ns}/markers"]
        self.xy = np.zeros((1024, sc.n, 2))  # tractor centres of every row (trails), grown
        self.prev: tuple[Row, float, float, float] | None = None  # row, L, clearances
        self.published = -1  # the last row published
        self.marked = -1  # the last row with a MarkerArray

    def add(self, rows: Sequence[Row]) -> None:
        if not rows:
            return
        enc = self.enc
        t = np.array([r.t for r in rows])
        state = np.stack([r.state for r in rows])
        ticks = [r.tick for r in rows]
        while ticks[-1] >= len(self.xy):
            self.xy = np.concatenate([self.xy, np.zeros_like(self.xy)])
        self.xy[ticks] = state[:, :, :2]
        for clock, odom, trailer in enc.rows(t, state):
            self.clock.publish(clock)
            for (o_pub, t_pub), o, tr in zip(self.robot_pubs, odom, trailer, strict=True):
                o_pub.publish(o)
                t_pub.publish(tr)
        health = []
        lm = self.mirror
        for row in rows:
            clear = lm.clearances(row.state)
            measures = (row, lm.stepper.lyapunov(row.state), float(clear[0]), float(clear[4]))
            if self.prev is not None:
                health.append((self.prev, lm.power(self.prev[0].state, row,
                                                   lm.exact(row) and lm.lbcs)))  # fmt: skip
            self.prev = measures
        self._health(health)
        marked = [j for j, k in enumerate(ticks) if k % self.every == 0]
        if marked:  # the newest one of the batch: a viewer needs no more than ~50 per second
            self._markers([rows[marked[-1]]])
        self.published = ticks[-1]

    def finish(self) -> None:
        """The last row's health (no period starts at it: P NaN) and its MarkerArray."""
        if self.prev is not None:
            self._health([(self.prev, math.nan)])
            if self.marked != self.prev[0].tick:
                self._markers([self.prev[0]])

    def _health(self, done: list[tuple[tuple[Row, float, float, float], float]]) -> None:
        """The health of rows whose period's P is known (P NaN for the last row)."""
        if not done:
            return
        rows = [row for (row, _, _, _), _ in done]
        columns = {
            "t": [row.t for row in rows],
            "state": np.stack([row.state for row in rows]),
            "lyapunov": [L for (_, L, _, _), _ in done],
            "clearance": [(c_obst, c_robot) for (_, _, c_obst, c_robot), _ in done],
            "power": [P for _, P in done],
            "peer_age": np.stack([row.peer_age for row in rows]),
        }
        for msg in self.enc.health(topics.health_values(columns, self.delta)):
            self.health_pub.publish(msg)

    def _markers(self, rows: list[Row]) -> None:
        trail = topics.trails(self.xy, [r.tick for r in rows], self.every)
        msgs = self.enc.markers(np.array([r.t for r in rows]), np.stack([r.state for r in rows]),
                                trail)  # fmt: skip
        for msg in msgs:
            self.marker_pub.publish(msg)
        self.marked = rows[-1].tick


class PlayedAgent(AgentNode):
    """Robot `me`'s agent on the wire whose step a ROS 2 node computes: at each tick it asks
    (publishes the robot's view on NS/<id>/view) and sends the node's answer (NS/<id>/answer:
    the state of tick k + 1 and sigma) to the world, one tick at a time."""

    def __init__(self, opts: AgentOptions, enc: topics.Encoder, ask, log):
        super().__init__(opts)
        self.enc, self.ask, self.log = enc, ask, log
        self.pending: tuple[int, np.ndarray] | None = None  # (k, the view's row ticks)
        self.refused: collections.Counter[str] = collections.Counter()

    def _pump(self) -> None:
        """(lock held) Ask the node for the next announced tick, if none is pending."""
        if self.pending is None and self.agent.ready() and not self.done.is_set():
            k, view, used = self.agent.next_view()
            self.pending = (k, used)
            self.ask(self.enc.view(k, k * self.sc.H, self.me, view, used))

    def on_answer(self, data: Sequence[float]) -> None:
        """The node's answer (rclpy's thread): checked, then the robot's state on the wire."""
        with self.lock:
            if self.pending is None or self.done.is_set():
                return
            k, used = self.pending
            why = answer_problem(data, k + 1)
            if why:
                self.refused[why.split(":")[0]] += 1
                self.log(f"{self.sc.ids[self.me]}: answer refused ({why})")
                return
            values = np.asarray(data, dtype=np.float64)
            msg = self.agent.answer(k, used, values[1:8], values[8:11])
            self.pending = None
            self.pub.put(codec.encode(msg))
            self._pump()


def answer_problem(data: Sequence[float], tick: int) -> str:
    """Why an answer cannot be the robot's state of `tick`, or "" if it can."""
    if len(data) != len(ANSWER_FIELDS):
        names = ", ".join(ANSWER_FIELDS)
        return f"length: {len(data)} values, expected {len(ANSWER_FIELDS)} ({names})"
    if data[0] != tick:
        return f"tick: {data[0]:g}, expected {tick}"  # an answer to an older view: ignored
    if not all(math.isfinite(x) for x in data):
        return "not_finite: " + ", ".join(
            f for f, x in zip(ANSWER_FIELDS, data, strict=True) if not math.isfinite(x)
        )
    return ""


class Bridge:
    """The bridge process: one Zenoh session, one rclpy node, a main thread that publishes."""

    def __init__(self, opts: BridgeOptions):
        require_rclpy()
        self.opts = opts
        self.info = info = RunInfo.read(opts.run_json, opts.wait_run_json)
        self.sc = sc = load(str(info.scenario))
        for rid in opts.play:
            if rid not in sc.ids:
                raise BridgeError(f"--play {rid}: not a robot of the run ({', '.join(sc.ids)})")
        if len(set(opts.play)) != len(opts.play):
            raise BridgeError(f"--play names a robot twice: {list(opts.play)}")
        self.ns = opts.namespace or topics.namespace(info.run_id)
        self.enc = topics.Encoder(sc, self.ns)
        self.rows = RowQueue(info.run_id, sc.n)
        self.done = threading.Event()
        self.why: list[str] = []

    def say(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"ros2 bridge: {text}", file=sys.stderr, flush=True)

    def end(self, reason: str) -> None:
        self.why.append(reason)
        self.done.set()

    def serve(self) -> int:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        opts, info, rid = self.opts, self.info, self.info.run_id
        if not opts.play and opts.nice:
            # a watcher: it reads the run's history at its own pace, so on a busy machine it
            # yields to the lockstep (the world and the agents) instead of slowing it down
            os.nice(opts.nice)
        lifecycle.install_signal_handlers(lambda name: self.end(f"interrupted ({name})"))
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=opts.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)  # fmt: skip
        node = rclpy.create_node(topics.node_name(info.run_id), context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=self._spin, args=(executor,), daemon=True)
        pubs = {t.name: node.create_publisher(message_class(t.typename), t.name,
                                              qos_profile(t.qos))
                for t in topics.topics(self.ns, self.sc.ids, opts.play)
                if not t.name.endswith("/answer")}  # fmt: skip
        played: list[PlayedAgent] = []
        sopts = SessionOptions(connect=(info.endpoint,), wire=info.wire)
        try:
            if opts.play:  # the answers' subscriptions; a bridge that only publishes needs none
                spinner.start()
            pubs[f"{self.ns}/run"].publish(self.enc.json(topics.provenance(self.sc, rid)))
            pubs[f"{self.ns}/obstacles"].publish(self.enc.obstacles())
            for robot in opts.play:
                played.append(self._played(robot, sopts, pubs, node))
            self._wait_subscribers(pubs)
            rows = RowPublisher(self.sc, self.enc, pubs, opts.marker_every)
            with contextlib.ExitStack() as stack:
                zs = stack.enter_context(session.open_node(sopts, "client"))
                self.row_sub = stack.enter_context(
                    session.declare_history_queue(zs, keys.row_key(rid)))
                self.row_sub.sample_miss_listener(lambda miss: self.rows.on_miss(miss.nb))
                stack.enter_context(
                    session.declare_history_subscriber(zs, keys.stop_key(rid), self._on_stop))
                stack.enter_context(session.watch_liveliness(
                    zs, keys.liveliness_key(rid, "world"), self._on_world))
                for agent in played:
                    stack.enter_context(agent.joined(zs))
                stack.enter_context(session.declare_token(zs, keys.liveliness_key(rid, "bridge")))
                watches = lifecycle.watch(
                    zs, opts.parent_pid,
                    on_router_lost=lambda: self.end("the world's router was lost"),
                    on_parent_gone=lambda: self.end("the launcher died"),
                    parent_grace=lifecycle.PARENT_GRACE_S,
                )  # fmt: skip
                self.say(f"run {rid} on ROS 2 under {self.ns} (/clock, {self.ns}/<robot>/odom,"
                         f" .../trailer, {self.ns}/health, markers, obstacles)"
                         + (f"; playing {', '.join(opts.play)}" if opts.play else ""))  # fmt: skip
                self._publish_until_end(rows)
                watches.stop()
            self._finish(rows, pubs)
        finally:
            context.try_shutdown()  # the spinner's executor.spin() returns
            if spinner.is_alive():
                spinner.join(timeout=2.0)
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
        return 0 if self.rows.complete.is_set() else 3

    def _spin(self, executor) -> None:
        with contextlib.suppress(Exception):  # ends when the context shuts down
            executor.spin()

    def _played(self, robot: str, sopts: SessionOptions, pubs: dict, node) -> PlayedAgent:
        aopts = AgentOptions(run_id=self.info.run_id, robot=robot, index=None,
                             scenario=str(self.info.scenario), session=sopts,
                             realtime=self.info.realtime)  # fmt: skip
        view_pub = pubs[f"{self.ns}/{robot}/view"]
        agent = PlayedAgent(aopts, self.enc, view_pub.publish, self.say)
        answer = next(t for t in topics.topics(self.ns, self.sc.ids, (robot,))
                      if t.name == f"{self.ns}/{robot}/answer")  # fmt: skip
        node.create_subscription(message_class(answer.typename), answer.name,
                                 lambda msg: agent.on_answer(msg.data.tolist()),
                                 qos_profile(answer.qos))  # fmt: skip
        return agent

    def _wait_subscribers(self, pubs: dict) -> None:
        want = self.opts.wait_subscribers
        if want <= 0:
            return
        first = pubs[f"{self.ns}/{self.sc.ids[0]}/odom"]
        deadline = time.monotonic() + self.opts.wait_timeout
        while first.get_subscription_count() < want and time.monotonic() < deadline:
            if self.done.wait(0.05):
                return
        got = first.get_subscription_count()
        if got < want:
            self.say(f"{got} of {want} subscribers after {self.opts.wait_timeout:g} s; going on")

    def _take_rows(self) -> list[Row]:
        """The rows that arrived since the last call (main thread), in order."""
        recv = self.row_sub.handler.try_recv
        while (sample := recv()) is not None:
            self.rows.on_row(sample.payload)
        return self.rows.take()

    def _on_stop(self, sample: zenoh.Sample) -> None:
        self.rows.on_stop(sample.payload)

    def _on_world(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:  # its Stop may still be on its way
            lifecycle.start_timer(1.0, self.end, "the world disappeared")

    def _publish_until_end(self, rows: RowPublisher) -> None:
        while not self.done.wait(PUBLISH_PERIOD_S):  # a batch of rows each time
            rows.add(self._take_rows())
            if self.rows.complete.is_set() and not self.rows.queue:
                self.end("the run ended")
        deadline = time.monotonic() + LAST_ROWS_WAIT_S
        batch = self._take_rows()
        while (self.rows.stop is not None and not self.rows.complete.is_set()
               and time.monotonic() < deadline):  # fmt: skip
            time.sleep(0.01)
            batch += self._take_rows()
        rows.add(batch)

    def _finish(self, rows: RowPublisher, pubs: dict) -> None:
        from rclpy.duration import Duration

        rows.finish()
        stop = self.rows.stop
        end = {"outcome": stop.outcome, "reason": stop.reason, "tick": stop.tick, "t": stop.t} \
            if stop is not None else {"outcome": "unknown", "reason": self.why[0]}  # fmt: skip
        pubs[f"{self.ns}/end"].publish(self.enc.json(end))
        for pub in pubs.values():
            pub.wait_for_all_acked(Duration(seconds=ACK_WAIT_S))
        self.say(f"published ticks 0..{rows.published} ({end['outcome']}); {self.why[0]}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    lifecycle.add_arguments(p)
    p.add_argument("run_json", help="the run's run.json (in its run folder)")
    p.add_argument("--play", action="append", default=[], metavar="ROBOT",
                   help="play ROBOT for a ROS 2 node (the run must have it --external);"
                   " repeatable")  # fmt: skip
    p.add_argument("--namespace", help="topic namespace (default: /trailerflock/r<run id>)")
    p.add_argument("--marker-every", type=int, default=topics.MARKER_EVERY, metavar="TICKS",
                   help="ticks between two MarkerArrays (default: %(default)s)")  # fmt: skip
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before joining, wait for N subscribers of the first robot's odom")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S")
    p.add_argument("--wait-run-json", type=float, default=0.0, metavar="S",
                   help="wait up to S s for RUN_JSON to appear (the launcher writes it)")
    p.add_argument("--nice", type=int, default=NICE, metavar="N",
                   help="CPU priority decrement of a bridge that plays no robot (default:"
                   " %(default)s; 0: none); one that plays a robot keeps its priority")
    p.add_argument("--domain-id", type=int, help="ROS domain id (default: ROS_DOMAIN_ID or 0)")
    p.add_argument("--quiet", action="store_true", help="no status lines")


def serve(args: argparse.Namespace) -> int:
    """`trailerflock ros2`: the parsed command line to a running bridge."""
    return Bridge(BridgeOptions.from_args(args)).serve()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock ros2")
    add_arguments(ap)
    try:
        return serve(ap.parse_args(argv))
    except InputError as exc:
        print(f"trailerflock ros2: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
