"""The world process: owns time and the obstacles, runs the lockstep, decides when the run ends.

`python -m trailerflock.world.node --run-id R --scenario FILE --out DIR` (or `trailerflock
world ...`) opens a Zenoh session in router mode (agents and recorder connect to it as clients),
publishes the obstacles, waits for every agent's start state, then announces tick k + 1 only after
every agent's state for tick k has arrived. It evaluates the stop rules of the in-process run
(`Lockstep`), notices lost agents through liveliness and hung ones by a timeout, announces the end,
and writes trajectory.npz, summary.json and scenario.toml whatever the ending.

Agent states are handled on Zenoh's callback thread, and in lockstep the next tick is announced
right there, so a tick costs no thread hand-offs. The main thread watches the clock (timeouts,
realtime pacing) and shows progress (tqdm line, progress.json) a few times a second.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ..protocol import codec, keys, lifecycle, session
from ..protocol.messages import (
    DEFAULT_AGENT_TIMEOUT,
    EMPTY_BLOCK,
    AgentState,
    Obstacles,
    StateBlock,
    Stop,
    Tick,
)
from ..protocol.session import SessionOptions
from ..scenario import load, to_toml
from .assembler import Assembler, Row, row_message, start_row
from .fastlane import FastLane
from .journal import JOURNAL_NAME, Journal, JournalHeader
from .lockstep import Lockstep
from .progress import Progress
from .referee import Bounds, Implausible, Referee, Refusals, refusal
from .rules import Ending
from .trajectory import atomic_write, summarize, write_run

MAX_REALTIME_LAG = 50  # ticks the free-running clock may run ahead of the slowest agent
PROGRESS_PERIOD_S = 0.5  # the progress line and progress.json, at most this often
WAITING_LOG_PERIOD_S = 5.0  # while starting, world.log names whom the world waits for this often
LOG_NAME = "world.log"  # in the run folder's logs/
TICK_HISTORY = 1024  # Ticks the world keeps for recovery (the rows: the whole run)

log = logging.getLogger("trailerflock.world")

RATE_BASIS = {  # what each rate in summary.json counts
    "ticks_per_s": "ticks / wall_s: from the world's exec to its files, startup and the wait for"
    " the recorder included",
    "lockstep_ticks_per_s": "ticks from tick 0's announcement to the ending",
    "realtime_achieved_ticks_per_s": "free-running: the same as lockstep_ticks_per_s",
}


@dataclass(frozen=True)
class WorldOptions:
    """run_id: the run's id; scenario: a scenario file or built-in name; out: the run folder;
    realtime: free-running at this multiple of wall-clock time (0: lockstep); agent_timeout /
    startup_timeout: seconds to wait for a tick's / the start states; expect_recorder: wait for
    the recorder before tick 0 and after the end (up to recorder_timeout s); expect_bridge: the
    same for the ROS 2 bridge (whose loss mid-run ends nothing: ROS 2 only watches); progress:
    show the progress line; linger: seconds the world keeps serving the run's history (its
    router and the caches of docs/wire.md, "History") after its files are written."""

    run_id: str
    scenario: str
    out: Path
    session: SessionOptions = field(default_factory=SessionOptions)
    realtime: float = 0.0
    agent_timeout: float = DEFAULT_AGENT_TIMEOUT
    startup_timeout: float = 60.0
    expect_recorder: bool = False
    recorder_timeout: float = 30.0
    expect_bridge: bool = False
    progress: bool = True
    linger: float = 0.0
    parent_pid: int | None = None

    @staticmethod
    def from_args(args: argparse.Namespace) -> WorldOptions:
        return WorldOptions(
            run_id=keys.validate_run_id(args.run_id),
            scenario=args.scenario,
            out=Path(args.out),
            session=SessionOptions.from_args(args),
            realtime=args.realtime,
            agent_timeout=args.agent_timeout,
            startup_timeout=args.startup_timeout,
            expect_recorder=args.expect_recorder,
            recorder_timeout=args.recorder_timeout,
            expect_bridge=args.expect_bridge,
            progress=not args.quiet,
            linger=args.linger,
            parent_pid=args.parent_pid,
        )


class WorldNode:
    """The world's handlers (`on_*`, on Zenoh's threads, under one lock) and its `serve()`."""

    def __init__(self, opts: WorldOptions):
        self.opts = opts
        self.sc = sc = load(opts.scenario)
        self.run_id = opts.run_id
        self.drops = codec.DropCounter()
        self.book = Lockstep(sc)
        self.assembler = Assembler(sc.n, sc.H)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.relay = opts.session.wire == "relay"
        self.announced = -1
        self.ending: Ending | None = None
        self.ended_at: float | None = None
        self.alive: set[tuple[str, int | None]] = set()
        self.deadline = time.monotonic() + opts.startup_timeout
        self.t_start = time.perf_counter() - lifecycle.process_age()  # wall and startup from exec
        self.lockstep_t0: float | None = None
        self.lockstep_t1: float | None = None
        self.final_states: StateBlock = EMPTY_BLOCK  # the ending row, which no tick announces
        self.last_block: StateBlock = EMPTY_BLOCK  # the newest complete row's states
        self.latest: dict[int, AgentState] = {}  # newest state of each agent (free-running)
        self.agent_keys = keys.AgentKeys(self.run_id)
        self.tick_pub: zenoh.Publisher | None = None
        self.row_pub: zenoh.Publisher | None = None  # every row taken, kept for the whole run
        self.interrupted = threading.Event()  # a signal: stop lingering
        self.journal: Journal | None = None  # completed ticks on disk, for `recover`
        self.bar = Progress(sc.t_max, sc.substeps, f"{sc.name} distributed", opts.progress)
        self.pace0: float | None = None  # free-running: when tick 0 was announced
        self.late_ticks = 0  # free-running: ticks announced more than one period after due
        self.clock_held = False  # free-running: the clock waits for the flock (MAX_REALTIME_LAG)
        self.max_late_s = 0.0
        # the referee (world/referee.py): start states and times checked, rows judged
        self.starts = [row.tobytes() for row in sc.start_state()]
        self.refused = Refusals()
        self.referee = Referee(Bounds.of(self.book.p, self.book.plant, sc.H, sc.referee))
        self.implausible: Implausible | None = None
        self.fast = FastLane(self) if FastLane.applies(self) else None

    # ---------------------------------------------------------------- handlers (any thread)

    def on_state(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        index = self.agent_keys.index(key)
        if index is None:
            self.drops.add("unknown_agent" if "/agent/" in key else "foreign_key", key)
            return
        payload = sample.payload.to_bytes()
        with self.lock:
            if self.fast is not None:  # the ordinary tick in compiled calls (world/fastlane.py)
                self.fast.offer(index, key, payload, self._state)
            else:
                self._state(key, index, payload)

    def _state(self, key: str, index: int, payload: bytes) -> None:
        """(lock held) Agent `index`'s state on `key`, on the Python path."""
        msg = codec.decode_or_count(
            payload, self.drops, expect=AgentState, run_id=self.run_id, n_agents=self.sc.n
        )
        if msg is None:
            return
        if msg.agent != index:
            self.drops.add("key_mismatch", f"{key} carries agent {msg.agent}")
            return
        if self.ending is None and not self._refused(msg, key):
            self.assembler.add(msg)
            if self.opts.realtime:
                old = self.latest.get(msg.agent)
                if old is None or msg.tick > old.tick:
                    self.latest[msg.agent] = msg
            self._pump()

    def took_fast(self, k: int, row_bytes: bytes, tick_bytes: bytes) -> None:
        """(lock held) Row k was taken and logged on the ordinary path (world/fastlane.py):
        what `_pump` and `_announce` do after the Python path takes a row, with the messages
        encoded already (`last_block` stays the newest row the Python path took: only it
        announces rows from it)."""
        self.assembler.skip(k)
        self.refused.forget_before(k + 1)
        if self.row_pub is not None:
            self.row_pub.put(row_bytes)
        if self.journal is not None:
            self.journal.follow(self.book.log)
        self.deadline = time.monotonic() + self.opts.agent_timeout
        self.announced = k
        self.tick_pub.put(tick_bytes)

    def on_alive(self, sample: zenoh.Sample) -> None:
        role = keys.role_from_liveliness_key(self.run_id, str(sample.key_expr))
        if role is None or (role[0] == "agent" and role[1] >= self.sc.n):
            return  # not a token of this run's processes
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(role)
                self._pump()
                return
            self.alive.discard(role)
            kind, index = role
            if kind == "bridge" and self.ending is None:
                log.warning("the ROS 2 bridge was lost at tick %d; the run goes on",
                            max(self.assembler.next_tick - 1, 0))  # fmt: skip
            if kind == "recorder" and self.opts.expect_recorder and self.ending is None:
                k = max(self.assembler.next_tick - 1, 0)
                why = "the recorder process was lost: ticks after it would not be recorded"
                self._finish(Ending("recorder_lost", k, k * self.sc.H, why))
            if kind == "agent" and self.ending is None:
                k = max(self.assembler.next_tick - 1, 0)
                rid = self.sc.ids[index]
                why = f"agent {rid} (index {index}) lost at t = {k * self.sc.H:.1f}"
                why += ": its liveliness token disappeared"
                self._finish(Ending("agent_lost", k, k * self.sc.H, why))
            self.wake.set()

    def _parent_gone(self) -> None:
        self.on_signal("the launcher died")

    def on_signal(self, name: str) -> None:
        self.interrupted.set()
        with self.lock:
            k = max(self.assembler.next_tick - 1, 0)
            self._finish(Ending("interrupted", k, k * self.sc.H, f"interrupted ({name})"))

    # ---------------------------------------------------------------- with the lock held

    def _finish(self, ending: Ending) -> None:
        if self.ending is None:
            self.ending = ending
            self.ended_at = time.time()
            self.lockstep_t1 = time.perf_counter()  # the lockstep rate ends here, not at teardown
            self.wake.set()
            log.info("ended: %s at tick %d, t = %.1f (%s)", ending.outcome, ending.tick,
                     ending.t, ending.reason)  # fmt: skip

    def _refused(self, msg: AgentState, key: str) -> bool:
        """Refuse (count and forget) a state for a tick still to complete whose `t` is not
        tick·H or, at tick 0, whose state is not the robot's scenario start."""
        nxt = self.assembler.next_tick
        if msg.tick < nxt:
            return False  # ignored anyway
        why = refusal(msg.tick, msg.t, msg.state, self.starts[msg.agent], self.sc.H)
        if why is None:
            return False
        self.refused.add(msg.agent, msg.tick, why, nxt)
        self.drops.add(why, f"{key}: tick {msg.tick}, t {msg.t!r}")
        return True

    def _implausible(self, row: Row) -> Ending | None:
        """The ending at the row before `row` if the referee does not believe it (the row is
        then not the robots' truth: it is not taken)."""
        found = self.referee.take(row.state)
        if found is None:
            return None
        self.implausible, k = found, row.tick - 1
        return Ending("implausible", k, k * self.sc.H, found.describe(self.sc.ids))

    def _pump(self) -> None:
        """Judge and log every complete row, then announce the next tick if the lockstep
        allows it."""
        while self.ending is None and (row := self.assembler.pop()) is not None:
            self.refused.forget_before(row.tick + 1)
            logged = len(self.book.log.t)
            ending = self.book.take(row, self._implausible)
            if len(self.book.log.t) > logged:
                self._publish_row(row)
            if self.journal is not None:
                self.journal.follow(self.book.log)
            if self.announced >= 0:  # before tick 0 the startup deadline holds
                self.deadline = time.monotonic() + self.opts.agent_timeout
            if row.states is not None:
                self.last_block = row.states
            if ending is not None:
                complete = ending.tick == row.tick  # (a failed law ends at the tick before)
                if complete and row.states is not None and np.isfinite(row.state).all():
                    self.final_states = row.states
                self._finish(ending)
        if self.ending is not None:
            return
        if self.announced < 0 and self.listeners_missing():
            return
        if self.opts.realtime and self.announced >= 0:
            # a due tick is announced right here, with no hand-off to the main thread's clock;
            # a clock that waited for this row (MAX_REALTIME_LAG) is woken to time the next one
            while self._pace() == 0.0:
                pass
            if self.clock_held:
                self.clock_held = False
                self.wake.set()
            return
        ready = self.assembler.next_tick - 1
        if self.announced < ready:
            self._announce(ready)

    def _publish_row(self, row: Row) -> None:
        """(lock held) Put a row the world took on P/world/row (its history for listeners)."""
        if self.row_pub is not None:
            self.row_pub.put(codec.encode(row_message(self.run_id, row), check=False))

    def _announce(self, tick: int) -> None:
        """Publish Tick(tick); relaying, it carries the newest state of every agent (in
        lockstep exactly the states of `tick`), so that agents need no peer subscriptions."""
        if tick == 0:
            self.lockstep_t0 = self.pace0 = time.perf_counter()
            self.deadline = time.monotonic() + self.opts.agent_timeout
            self.bar.start()
            self.wake.set()  # free-running: the main thread's clock starts now
            log.info("tick 0 announced %.3f s after the world's start", self.pace0 - self.t_start)
        self.announced = tick
        states = EMPTY_BLOCK
        if tick == 0:
            states = self.last_block  # row 0, the start states (every wire: for listeners)
        elif self.relay:
            if self.opts.realtime:
                states = StateBlock.of([self.latest[i] for i in sorted(self.latest)])
            else:
                states = self.last_block
        tick_msg = Tick(self.run_id, tick, tick * self.sc.H, states)
        self.tick_pub.put(codec.encode(tick_msg, check=False))

    def _timeout(self) -> None:
        if self.fast is not None:
            self.fast.spill(self._state)  # what it holds, to the Assembler that names the late
        late = self.assembler.missing()
        missing = [self.sc.ids[i] for i in late]
        k = self.assembler.next_tick
        if self.announced < 0 and k > 0 and self.listeners_missing():  # start states are in
            who = " and ".join(self.listeners_missing())
            why = f"{who} did not connect within {self.opts.startup_timeout:g} s"
            self._finish(Ending("agent_timeout", 0, 0.0, why))
            return
        what = "start" if k == 0 else f"tick {k}"
        limit = self.opts.agent_timeout if k else self.opts.startup_timeout
        last = max(k - 1, 0)
        refused = self.refused.note(late, k, self.sc.ids)  # "" or ": 4 refused as wrong_start"
        why = f"no {'valid ' if refused else ''}state for {what} from {', '.join(missing)}"
        why += f" within {limit:g} s{refused}"
        self._finish(Ending("agent_timeout", last, last * self.sc.H, why))

    # ---------------------------------------------------------------- main thread

    def run(self) -> Ending:
        """Until the run ends: check the timeout, pace free-running ticks, show progress."""
        next_progress, next_waiting_log = 0.0, time.monotonic() + 1.0
        while True:
            self.wake.clear()
            with self.lock:
                if self.ending is not None:
                    return self.ending
                wait = PROGRESS_PERIOD_S
                if time.monotonic() > self.deadline:
                    self._timeout()
                    continue
                if self.opts.realtime and self.announced >= 0:
                    until_due = self._pace()
                    if until_due == 0.0:
                        continue
                    self.clock_held = until_due == float("inf")
                    wait = min(wait, until_due)
                waiting = self.waiting_for() if self.announced < 0 else None
            if waiting:
                self.bar.waiting(f"waiting for {waiting}")
                if time.monotonic() >= next_waiting_log:
                    next_waiting_log = time.monotonic() + WAITING_LOG_PERIOD_S
                    log.info("waiting for %s", waiting)
            elif time.monotonic() >= next_progress:
                next_progress = time.monotonic() + PROGRESS_PERIOD_S
                self.show_progress()
            self.wake.wait(max(wait, 0.0))

    def _next_due(self) -> float:
        """(lock held) When the next free-running tick is due (perf_counter seconds)."""
        return self.pace0 + (self.announced + 1) * self.sc.H / self.opts.realtime

    def _pace(self) -> float:
        """(lock held) Announce the next free-running tick if it is due (returns 0.0), else
        return the seconds until it is due (inf: nothing to announce until a row completes).
        A tick more than one period late counts as late; a clock that has fallen more than
        MAX_REALTIME_LAG periods behind slips, instead of announcing a burst to catch up."""
        lag = self.announced - (self.assembler.next_tick - 1)
        # the last tick to announce is T - 1 (row T ends the run)
        if self.announced >= self.book.last_tick - 1 or lag >= MAX_REALTIME_LAG:
            return float("inf")
        now, period = time.perf_counter(), self.sc.H / self.opts.realtime
        late = now - self._next_due()
        if late < 0:
            return -late
        if late > period:
            self.late_ticks += 1
            self.max_late_s = max(self.max_late_s, late)
        if late > MAX_REALTIME_LAG * period:
            self.pace0 += late - MAX_REALTIME_LAG * period
        self._announce(self.announced + 1)
        return 0.0

    def waiting_for(self) -> str:
        """(lock held) Whom the world waits for before tick 0, e.g. "start states from A2, A6
        (3.1 s)" or "the recorder (1.2 s)"; empty once everyone is in."""
        age = f"({time.perf_counter() - self.t_start:.1f} s)"
        if self.assembler.next_tick == 0:
            missing = [self.sc.ids[i] for i in self.assembler.missing()]
            return f"start states from {', '.join(missing)} {age}"
        if who := self.listeners_missing():
            return f"{' and '.join(who)} {age}"
        return ""

    def expected_listeners(self) -> list[tuple[str, str]]:
        """(role, name) of the listeners the world waits for, before tick 0 and after the end:
        the recorder (--expect-recorder) and the ROS 2 bridge (--expect-bridge)."""
        expected = (("recorder", self.opts.expect_recorder, "the recorder"),
                    ("bridge", self.opts.expect_bridge, "the ROS 2 bridge"))  # fmt: skip
        return [(role, name) for role, on, name in expected if on]

    def listeners_missing(self) -> list[str]:
        """(lock held) The expected listeners that are not in yet."""
        return [name for role, name in self.expected_listeners() if (role, None) not in self.alive]

    def show_progress(self) -> None:
        """The progress line and progress.json (main thread, a few times a second). The journal is
        flushed first and progress.json names the last tick on disk, so that a tick it reports
        survives the world's SIGKILL."""
        rows = self.book.log
        on_disk = self.journal.flush() - 1 if self.journal is not None else None
        with self.lock:
            k = len(rows.t) - 1
            if k < 0:
                return
            t, L, clear = rows.t[k], rows.lyapunov[k], rows.clearance[k]
            durable = k if on_disk is None else min(k, on_disk)
            t_durable = rows.t[durable] if durable >= 0 else None
            note = ""
            if self.opts.realtime:
                asked = self.opts.realtime / self.sc.H
                note = f" (real time: {asked:,.0f} asked, {self.late_ticks} late)"
        self.bar.update(k, t, L, min(clear), note)
        if durable >= 0:
            _write_json(self.opts.out / "progress.json", {"tick": durable, "t": t_durable})

    def wait_listeners_done(self) -> None:
        """After Stop, wait until the recorder has written everything and the ROS 2 bridge has
        published everything (their tokens disappear), the two together within
        recorder_timeout."""
        t0 = time.monotonic()
        deadline = t0 + self.opts.recorder_timeout
        for role, name in self.expected_listeners():
            while (role, None) in self.alive and time.monotonic() < deadline:
                self.wake.wait(0.1)
                self.wake.clear()
            if (role, None) in self.alive:
                log.warning("%s did not finish within %g s", name, self.opts.recorder_timeout)
            else:
                log.info("%s finished %.2f s after the Stop", name, time.monotonic() - t0)

    def realtime_figures(self, achieved: float | None) -> dict:
        """(lock held) summary.json's free-running figures: the requested and achieved tick
        rates, whether the flock kept up (within 5 %) and how many ticks were announced late."""
        requested = self.opts.realtime / self.sc.H
        return {
            "realtime_requested_ticks_per_s": round(requested, 1),
            "realtime_achieved_ticks_per_s": None if achieved is None else round(achieved, 1),
            "realtime_kept_up": achieved is not None and achieved >= 0.95 * requested,
            "realtime_late_ticks": self.late_ticks,
            "realtime_announced_ticks": self.announced + 1,
            "realtime_max_late_s": round(self.max_late_s, 4),
        }

    def stop_message(self) -> bytes:
        """(lock held) The Stop; row 0 goes out first if no start state made it (the rows of a
        run are always 0..Stop.tick)."""
        if not self.book.log.t:
            row = start_row(self.sc)
            self.book.take(row)
            self._publish_row(row)
        e = self.ending
        stop = Stop(
            self.run_id, e.tick, e.t, e.outcome, e.reason, self.final_states, self.announced
        )
        return codec.encode(stop, check=False)

    def write_files(self) -> int:
        """trajectory.npz, summary.json and scenario.toml, whatever the ending; the exit code."""
        self.show_progress()
        with self.lock:
            self._finish(Ending("interrupted", 0, 0.0, "the world process failed"))
            ending, book, sc = self.ending, self.book, self.sc
            wall = time.perf_counter() - self.t_start
            self.bar.close(f"{sc.name}: {ending.outcome} at t = {ending.t:.1f} ({ending.reason})")
            book.start()  # ended before every start state came in: row 0 is the start
            t0 = self.lockstep_t0
            t1 = self.lockstep_t1 or time.perf_counter()
            rate = (len(book.log.t) - 1) / max(t1 - t0, 1e-9) if t0 else None
            extra = {
                "run_id": self.run_id,
                "dropped_messages": self.drops.counts(),
                "realtime": self.opts.realtime,
                "ended_at_unix": self.ended_at,
                "startup_s": round((t0 or time.perf_counter()) - self.t_start, 3),
                "lockstep_ticks_per_s": None if rate is None else round(rate, 1),
                "rate_basis": RATE_BASIS,
                "referee": self.referee.summary(),
            }
            if self.implausible is not None:
                extra["implausible"] = self.implausible.as_dict(sc.ids)
            if self.opts.realtime:
                extra.update(self.realtime_figures(rate))
            arrays = book.arrays()
            summary = summarize(arrays, ending, sc, wall_s=wall, mode="distributed", extra=extra)
            if self.journal is not None:
                self.journal.flush()
            write_run(self.opts.out, arrays, summary, sc)
            if self.journal is not None:
                self.journal.close(remove=True)  # the run's files hold every tick now
        return 0 if ending.outcome == "converged" else 1

    def serve(self) -> int:
        """Run the world until the run ends; write its files whatever happens."""
        rid, opts = self.run_id, self.opts
        opts.out.mkdir(parents=True, exist_ok=True)
        handler = open_log(opts.out / "logs" / LOG_NAME)
        log.info("run %s: %s, %d agents, %s wire, %s", rid, self.sc.name, self.sc.n,
                 opts.session.wire, f"real time x{opts.realtime:g}" if opts.realtime
                 else "lockstep")  # fmt: skip
        lifecycle.install_signal_handlers(self.on_signal)
        header = JournalHeader(
            rid, self.sc.name, self.sc.n, self.sc.H, to_toml(self.sc),
            plant=self.book.carries_plant,
        )  # fmt: skip
        self.journal = Journal(opts.out / JOURNAL_NAME, header)
        lifecycle.watch(parent_pid=opts.parent_pid, on_parent_gone=self._parent_gone)
        rows = self.book.last_tick + 1
        written = False
        try:
            with (
                session.open_node(opts.session, "router") as zs,
                session.declare_history_publisher(
                    zs, keys.tick_key(rid), keep=TICK_HISTORY
                ) as self.tick_pub,
                session.declare_history_publisher(zs, keys.row_key(rid), keep=rows) as self.row_pub,
                session.declare_history_publisher(zs, keys.stop_key(rid), keep=1) as stop_pub,
                session.declare_history_publisher(zs, keys.obstacles_key(rid), keep=1) as obs_pub,
                session.declare_subscriber(
                    zs, keys.run_wildcard(rid), self.on_state, remote_only=True
                ),
                session.watch_liveliness(zs, keys.liveliness_wildcard(rid), self.on_alive),
                # last: an agent that sees the token knows the world hears its start state
                session.declare_token(zs, keys.liveliness_key(rid, "world")),
            ):
                obstacles = tuple((o.x, o.y, o.radius) for o in self.sc.obstacles)
                obs_pub.put(codec.encode(Obstacles(rid, obstacles)))
                print(f"READY {' '.join(opts.session.listen)}", flush=True)
                log.info("listening on %s", " ".join(opts.session.listen) or "(config file)")
                self.run()
                with self.lock:
                    stop = self.stop_message()
                stop_pub.put(stop)
                self.wait_listeners_done()
                code, written = self.write_files(), True
                log.info("wrote the run's files: %s", self.ending.outcome)
                if opts.linger > 0 and not self.interrupted.is_set():
                    log.info("serving the run's history for %g s", opts.linger)
                    self.interrupted.wait(opts.linger)
        except BaseException:
            log.exception("the world failed")
            raise
        finally:
            try:
                if not written:
                    code = self.write_files()
                    log.info("wrote the run's files: %s", self.ending.outcome)
            finally:
                logging.getLogger("trailerflock").removeHandler(handler)
                handler.close()
        return code


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", required=True, help="scenario file (name or path)")
    p.add_argument("--out", required=True, help="folder for trajectory.npz and summary.json")
    session.add_session_arguments(p)
    p.add_argument(
        "--realtime",
        type=float,
        default=0.0,
        metavar="RATE",
        help="free-running: pace ticks at RATE x wall clock, never wait",
    )
    p.add_argument("--agent-timeout", type=float, default=DEFAULT_AGENT_TIMEOUT)
    p.add_argument("--startup-timeout", type=float, default=60.0)
    p.add_argument(
        "--expect-recorder",
        action="store_true",
        help="wait for the recorder before tick 0 and after the end",
    )
    p.add_argument("--recorder-timeout", type=float, default=30.0)
    p.add_argument(
        "--expect-bridge",
        action="store_true",
        help="wait for the ROS 2 bridge (ros2/bridge.py) before tick 0 and after the end",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=0.0,
        metavar="S",
        help="keep serving the run's history (rows, ticks, obstacles, Stop) for S s after the end",
    )
    p.add_argument("--quiet", action="store_true")
    lifecycle.add_arguments(p)


def serve(args: argparse.Namespace) -> int:
    """`trailerflock world`: the parsed command line to a running world."""
    return WorldNode(WorldOptions.from_args(args)).serve()


def open_log(path: Path) -> logging.Handler:
    """Send the world's log (and any trailerflock logger's, e.g. a failed callback) to `path`,
    so that a run started with its output discarded still says why it ended."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("trailerflock")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    return handler


def _write_json(path: Path, data: dict) -> None:
    """progress.json, every PROGRESS_PERIOD_S: atomic, not fsynced (the journal it names is not)."""
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data)), durable=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock world")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
