"""The in-process run: the agents of the distributed run, with an in-memory bus for Zenoh.

Each robot is the same pure `Agent` (agents/agent.py) the agent processes run: it receives the
world's `Tick` with every agent's bundled state, applies the delay model in its `PeerBuffer`,
advances with its peer model and answers with its `AgentState`, all through a `Bus`; the rows
are assembled and checked by the world's own `Assembler` and `Lockstep`. With the same scenario
this run is therefore the bitwise reference for distributed runs.

Shortcut: with ideal links and a model whose `shortcut` trait says so ('predict';
agents/peer_models.py) every agent's view is the true flock and every agent integrates the same
flock, so one centralized step gives every agent's row (bit for bit the same, tested; it just is
not computed n times).

Fast path: with deterministic links (one constant delay on every link, nothing lost), a peer
model the fast path covers (its `fast_path` trait), no pose noise and only `chunked` observers
(robots that do not move as the model included), the run is the compiled twin of these agents
(experiment/fastpath.py), bit for bit; `fast=False` drives the agents. A chunked observer (the
recorder, and through it the live viewers) is fed the fast path's rows after each of its chunks
(`fastpath.CHUNK` ticks), with the same values tick by tick as the agents' path gives it, so its
files are the same; any other observer needs every tick as it happens and keeps the agents' path.
`RunResult.path` (summary.json's `path`) says which ran: "fast", "shortcut" or "agents".
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..agents.agent import Agent, report
from ..agents.controllers import Controller, residual_kinds
from ..agents.peer_models import get as peer_model_of
from ..agents.stepping import Action
from ..agents.violations import Violation
from ..protocol import lifecycle
from ..protocol.messages import EMPTY_BLOCK, Tick
from ..scenario import Scenario
from ..world.assembler import Assembler, Row, start_row
from ..world.lockstep import Lockstep
from ..world.progress import Progress
from ..world.rules import Ending
from ..world.trajectory import summarize
from . import fastpath
from .bus import Bus

RUN_ID = "inprocess"


class Observer:
    """Receives the run as it happens (the recorder is one).

    `chunked` True: it may be given the ticks a chunk at a time, after they were computed (so
    the run may take the fast path); False (the default): every tick as it happens, so the run
    keeps the agents' path. `ticks` gives rows k0 .. k0+m-1 at once (by default one `tick`
    each)."""

    chunked: bool = False

    def tick(
        self, k: int, t: float, state: np.ndarray, sigma: np.ndarray, L: float,
        power: float | None = None,
    ) -> None: ...

    def ticks(
        self, k0: int, t: np.ndarray, state: np.ndarray, sigma: np.ndarray, L: np.ndarray,
        power: np.ndarray,
    ) -> None:
        for j in range(len(t)):
            self.tick(k0 + j, float(t[j]), state[j], sigma[j], float(L[j]), float(power[j]))

    def event(self, k: int, t: float, kind: str, text: str) -> None: ...

    def close(self) -> None: ...


@dataclass
class RunResult:
    """`path`: which implementation ran, "fast", "shortcut" or "agents" (summary.json's
    `path`, written by the launcher; the summary itself is the same on every path)."""

    arrays: dict[str, np.ndarray]
    ending: Ending
    summary: dict
    path: str = "agents"


class View(NamedTuple):
    """What one agent knows at a tick (`Agent.next_view`): the tick, its view (n, 7) of the
    flock (its own row its true state) and the tick of each row."""

    tick: int
    view: np.ndarray
    used: np.ndarray


class AgentFlock:
    """The n agents on a bus: `step(row)` announces the row's tick, returns the next row.
    `controllers` (robot index -> law object) are given to the agents (Agent's argument).

    `step` is `announce` (the Tick out; each agent's view of the tick, `Agent.next_view`) then
    `answer` (each agent's period from its view, with an action where one is given; the next
    row): a learning environment (trailerflock.env) acts between the two."""

    def __init__(self, scenario: Scenario, controllers: Mapping[int, Controller] | None = None):
        self.H = scenario.H
        self.bus = Bus()
        self.agents = [Agent(scenario, i, RUN_ID, controllers=controllers)
                       for i in range(scenario.n)]  # fmt: skip
        self.assembler = Assembler(scenario.n, scenario.H)
        self.bus.subscribe("state", self.assembler.add)
        for agent in self.agents:
            self.bus.subscribe("tick", agent.on_tick)
            self.bus.publish("state", agent.first_message())
        self.bus.drain()
        self.assembler.pop()  # row 0: every agent's start state

    def announce(self, row: Row) -> list[View]:
        """The tick of `row` to every agent; what each knows at it (its view, the rows' ticks)."""
        k = row.tick
        states = row.states if row.states is not None else EMPTY_BLOCK
        self.bus.publish("tick", Tick(RUN_ID, k, k * self.H, states))
        self.bus.drain()
        views = []
        for agent in self.agents:
            if not agent.ready():
                raise RuntimeError(f"agent {agent.me} is not ready for tick {k}")
            views.append(View(*agent.next_view()))
        return views

    def answer(self, views: Sequence[View], actions: Sequence[Action | None] = ()) -> Row:
        """Each agent's period from its view (`actions[i]`: robot i's, None: its law's); the
        next row."""
        for i, (agent, v) in enumerate(zip(self.agents, views, strict=True)):
            action = actions[i] if i < len(actions) else None
            self.bus.publish("state", agent.period(v.tick, v.view, v.used, action))
        self.bus.drain()
        nxt = self.assembler.pop()
        if nxt is None:
            missing, k = self.assembler.missing(), views[0].tick
            raise RuntimeError(f"agents {missing} did not answer tick {k}")
        return nxt

    def step(self, row: Row) -> Row:
        return self.answer(self.announce(row))


class CentralFlock:
    """The shortcut for ideal links under 'predict': one step of the whole flock per tick."""

    def __init__(self, scenario: Scenario, book: Lockstep):
        self.sc = scenario
        self.stepper = book.stepper
        self.age = np.zeros(scenario.n, np.int64)

    def step(self, row: Row) -> Row:
        k, sc = row.tick, self.sc
        step = self.stepper.flock(row.state)
        reports: list[Violation] = []
        if step.bad_step >= 0:
            for i in range(sc.n):
                reports += map(Violation.from_dict, report(sc, self.stepper, i, k, step))
        return Row(k + 1, (k + 1) * sc.H, step.state, step.sigma, self.age, reports)


def shortcut_applies(scenario: Scenario) -> bool:
    """True when one centralized step equals every agent's own (ideal links, a model whose
    `shortcut` trait says so, and robots that move as the model)."""
    if not peer_model_of(scenario.comm.peer_model).shortcut or not scenario.comm_model().ideal:
        return False
    if not scenario.all_lbcs:
        return False
    return scenario.robot_plant().ideal


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM noted during the block, raised again after it (in the main thread;
    elsewhere a no-op: signals are the main thread's)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[str] = []
    previous = lifecycle.install_signal_handlers(caught.append)
    try:
        yield
    finally:
        lifecycle.restore_handlers(previous)
        if caught:
            signal.raise_signal(signal.Signals[caught[0]])


class _Feed:
    """The fast path's progress bar, which also hands the observers the rows of each chunk:
    tick j as the agents' path gives it (j * H, the state of row j, the sigma and P of the
    period after it, L at row j), for every j whose period is logged. SIGINT and SIGTERM wait
    while a chunk is handed over, so each observer has every tick once even after Ctrl-C."""

    def __init__(self, observers: Sequence[Observer], book: Lockstep, bar: Progress, H: float):
        self.observers, self.log, self.bar, self.H, self.fed = observers, book.log, bar, H, 0

    def feed(self) -> None:
        log, a = self.log, self.fed
        b = min(len(log.sigma), len(log.power), len(log.state), len(log.lyapunov))
        if b <= a or not self.observers:
            return
        t = np.arange(a, b) * self.H
        state, sigma = np.array(log.state[a:b]), np.array(log.sigma[a:b])
        L, P = np.array(log.lyapunov[a:b]), np.array(log.power[a:b])
        with _signals_held():
            for ob in self.observers:
                if hasattr(ob, "ticks"):
                    ob.ticks(a, t, state, sigma, L, P)
                else:  # Observer's own default, tick by tick
                    Observer.ticks(ob, a, t, state, sigma, L, P)
            self.fed = b

    def update(self, *args, **kw) -> None:
        self.feed()
        self.bar.update(*args, **kw)


def run(
    scenario: Scenario,
    *,
    observers: Sequence[Observer] = (),
    progress: bool = False,
    should_stop: Callable[[], bool] | None = None,
    shortcut: bool = True,
    fast: bool = True,
    controllers: Mapping[int, Controller] | None = None,
) -> RunResult:
    """Run `scenario` to its end in this process; returns the trajectory arrays, the ending and
    the summary (the dict of summary.json). `observers` see every tick (the recorder is one;
    only `chunked` ones let the run take the fast path, see the module docstring);
    `should_stop()` true ends the run as `interrupted` (checked every `fastpath.CHUNK` ticks on
    the fast path), as does Ctrl-C. `fast=False` never takes the compiled fast path
    (experiment/fastpath.py); `shortcut=False` drives the agents even where one centralized step
    would do (see the module docstring), and so never takes the fast path either.
    `controllers` (robot index -> law object) run those robots' laws as these objects (the
    API's objects that cannot be rebuilt from the scenario; the scenario names their class)."""
    H = scenario.H
    book = Lockstep(scenario, laws=residual_kinds(scenario.ids, controllers or {}))
    row = start_row(scenario)
    book.take(row)
    log = book.log
    chunked = all(getattr(ob, "chunked", False) for ob in observers)
    plain = fast and shortcut and chunked and not controllers
    delay = fastpath.delay_ticks(scenario) if plain else None
    flock, path = None, "fast"
    if delay is None:
        flock = CentralFlock(scenario, book) if shortcut and shortcut_applies(scenario) else None
        path = "agents" if flock is None else "shortcut"
        flock = flock or AgentFlock(scenario, controllers)
    bar = Progress(scenario.t_max, scenario.substeps, f"{scenario.name} in-process", progress)
    feed = _Feed(observers, book, bar, H)
    ending: Ending | None = None
    t0 = time.perf_counter()
    k = 0
    previous = lifecycle.current_handlers()
    try:
        lifecycle.interrupt_once()  # SIGINT/SIGTERM end the run, even in a background job
        if delay is not None:
            ending = fastpath.run(scenario, book, delay, feed, should_stop)
        while ending is None:
            nxt = flock.step(row)
            before, L = row, log.lyapunov[-1]
            row, k = nxt, k + 1
            ending = book.take(row)  # logs the power P over the period from `before`
            if ending is not None and ending.tick < row.tick:  # a law failed: row not logged
                row, k = before, k - 1
                break
            P = log.power[-1]
            for ob in observers:
                ob.tick(k - 1, (k - 1) * H, before.state, nxt.sigma, L, power=P)
            bar.update(k, row.t, log.lyapunov[-1], min(log.clearance[-1]))
            if ending is None and should_stop is not None and should_stop():
                ending = Ending("interrupted", k, row.t, "stopped by the user")
    except KeyboardInterrupt as exc:
        if delay is not None:
            fastpath.trim(log)
            k = len(log.t) - 1
        ending = Ending("interrupted", k, k * H, f"interrupted ({str(exc) or 'Ctrl-C'})")
    finally:
        lifecycle.restore_handlers(previous)
    if delay is not None:
        feed.feed()  # the rows of the last chunk
    wall = time.perf_counter() - t0
    final = log.state[-1]
    arrays = book.arrays()
    if len(log.sigma) < len(log.t):
        for ob in observers:
            last, L = len(log.t) - 1, log.lyapunov[-1]
            ob.tick(last, log.t[-1], final, arrays["sigma"][-1], L, power=math.nan)
    for ob in observers:
        if ending.outcome != "converged":
            ob.event(ending.tick, ending.t, ending.outcome, ending.reason)
        ob.close()
    bar.close(f"{scenario.name}: {ending.outcome} at t = {ending.t:.1f} ({ending.reason})")
    summary = summarize(arrays, ending, scenario, wall_s=wall, mode="inprocess")
    return RunResult(arrays=arrays, ending=ending, summary=summary, path=path)

