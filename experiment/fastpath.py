"""The in-process run's fast path: the lockstep of the agents, compiled, many ticks per call.

In the common study case (every link delays every message by the same D >= 0 whole ticks and
loses none; a peer model whose `fast_path` trait says so (agents/peer_models.py, `MODELS`); no
pose noise; no observers) what each agent computes is a function of the logged rows alone (and
of its robot's plant, when that is not the model): agent i's view at tick k is row
max(k - D, 0) with its own row of tick k (`PeerBuffer.view`), and under a model that forwards
(compensate, inflate) the flock it knew at each past tick is that row brought forward period by
period with its own true row set (`Compensate` under a constant delay). So
`kernel.lockstep` (agents/_kernel.c) advances every agent and the world's check for up to
`CHUNK` ticks per call, each agent's period by the very routine the agents' `kernel.peer_period`
runs (`agent_period`), and stops early at a row that needs the stop rules. It is Agent and
PeerBuffer compiled for these links, pinned to them bit for bit by tests/test_fastpath.py and
tests/test_peer_models.py; every other case runs the agents themselves
(experiment/inprocess.py).

Rows the kernel passes (no step outside the domain of L, inside every barrier, finite, not near
convergence, before t_max) cannot end the run, so they are logged in bulk; the row it stops at,
and the last row of every chunk, go through the world's own `Lockstep.take` with the agents'
reports, so every ending is `rules.check_tick`'s.

Robots that do not move as the model (disturbance, lag, gain error, saturation, length errors;
model.md §9) take it too: each agent's period ends in `rk4_plant`'s routine with its robot's
`OwnPlant` (params and the 13-number state, kept here across chunks; the standard normals of
the chunk's periods from `OwnPlant.xi_chunk`, exactly what `xi()` gives period by period), so
no step is shared between agents even at delay 0; the logged actuator output and disturbance,
P (with `Row.accel` and the true L1/2) and the clearances (in the true geometry when the
lengths differ) are the world's. Pose noise (drawn per link and tick) falls back to the agents.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..agents import kernel
from ..agents.agent import report
from ..agents.peer_models import REGISTRY
from ..agents.peer_models import get as peer_model_of
from ..agents.plant import OwnPlant
from ..agents.stepping import HORIZON, Step
from ..agents.violations import Violation
from ..scenario import Scenario
from ..world.assembler import Row
from ..world.lockstep import Lockstep
from ..world.progress import Progress
from ..world.rules import Ending, convergence
from ..world.trajectory import TrajectoryLog

CHUNK = 200  # ticks per kernel call: the granularity of progress and of should_stop
MODELS = tuple(name for name, m in REGISTRY.items() if m.fast_path)  # the models it covers


def uncovered(scenario: Scenario) -> str | None:
    """Why the compiled agents' periods (`agent_period`, which the fast path and the batch of
    experiment/batch.py run) cannot stand for this scenario's agents (None: they can)."""
    if scenario.n < 2:
        return "fewer than 2 robots"
    if not scenario.all_lbcs:
        return "a controller other than LbCS"
    if scenario.comm.peer_model not in MODELS:
        return f"peer model {scenario.comm.peer_model}"
    if scenario.robot_plant().noisy:
        return "pose noise"
    return None


def delay_ticks(scenario: Scenario) -> int | None:
    """D when the fast path reproduces this scenario's in-process run, else None: nothing
    `uncovered`, and every link a constant delay of D ticks with no jitter, drop, burst or
    range (D < the compensate horizon)."""
    if uncovered(scenario) is not None:
        return None
    comm = scenario.comm_model()
    delays = set()
    for j in range(comm.n):
        for i in range(comm.n):
            if i == j:
                continue
            lk = comm.link(j, i)
            if lk.jitter or lk.drop or lk.burst is not None or lk.ranged:
                return None
            delays.add(lk.delay)
    if len(delays) != 1:
        return None
    (D,) = delays
    return D if D < HORIZON else None


def run(
    scenario: Scenario,
    book: Lockstep,
    delay: int,
    bar: Progress,
    should_stop: Callable[[], bool] | None = None,
) -> Ending:
    """Run from row 0 (logged in `book`) to the ending; every row goes to `book.log`."""
    sc, p, H = scenario, book.p, scenario.H
    n, T = sc.n, book.last_tick
    log = book.log
    hist = np.empty((T + 1, n, 7))
    hist[0] = log.state[0]
    sig = np.empty((T + 1, n, 3))
    lyap, power = np.empty(T + 1), np.empty(T + 1)
    clear = np.empty((T + 1, 12))
    bad_step, bad_state = np.empty(n), np.empty((n, n, 7))
    packed = book.stepper.packed
    conv = convergence(p)
    model = peer_model_of(sc.comm.peer_model)
    plants = _Plants(sc, T) if book.carries_plant else None
    k = 0
    while True:
        k_end = min(k + CHUNK, T)
        k1 = kernel.lockstep(
            hist, sig, lyap, clear, power, bad_step, bad_state, *packed,
            model, delay, sc.dt, sc.substeps, k, k_end, conv,
            None if plants is None else plants.chunk(k_end - k), book.geometry, book.half_l1,
        )  # fmt: skip
        out = None
        if plants is not None:
            plants.used(k1 - k)
            out = plants.out
        if k1 > k + 1:  # rows k+1 .. k1-1 cannot end the run (see the module docstring)
            rows = range(k + 1, k1)
            log.extend(
                [r * H for r in rows], hist[k + 1 : k1], sig[k : k1 - 1], power[k : k1 - 1],
                lyap[k + 1 : k1], clear[k + 1 : k1], _ages(rows, delay, n),
                None if out is None else out[k : k1 - 1],
            )  # fmt: skip
        age = _ages([k1], delay, n)[0]
        reports: list[Violation] = []
        for i in range(n):
            if bad_step[i] >= 0:
                step = Step(hist[k1], sig[k1 - 1], int(bad_step[i]), bad_state[i].copy())
                reports += map(Violation.from_dict, report(sc, book.stepper, i, k1 - 1, step))
        plant = None if out is None else out[k1 - 1].copy()
        row = Row(k1, k1 * H, hist[k1].copy(), sig[k1 - 1].copy(), age, reports, plant=plant)
        ending = book.take(row)
        k = k1
        if ending is not None:
            return ending
        bar.update(k, row.t, log.lyapunov[-1], min(log.clearance[-1]))
        if should_stop is not None and should_stop():
            return Ending("interrupted", k, row.t, "stopped by the user")


class _Plants:
    """Every robot's `OwnPlant` as the kernel takes them: params (n, N_PLANT), the state (n, 13)
    each `OwnPlant.state` is a row of, and the standard normals of a chunk's periods, those the
    kernel did not use (it stopped early) kept for the next chunk."""

    def __init__(self, sc: Scenario, T: int):
        p, plant, n = sc.flock_params(), sc.robot_plant(), sc.n
        self.owns = [OwnPlant.of(p, plant, i, sc.dt, sc.substeps) for i in range(n)]
        self.params = np.ascontiguousarray(np.stack([o.params for o in self.owns]))
        self.state = np.zeros((n, len(self.owns[0].state)))
        for i, own in enumerate(self.owns):
            self.state[i] = own.state
            own.state = self.state[i]  # a view: the kernel advances it in place
        self.out = np.full((T + 1, n, 6), np.nan)
        self.substeps = sc.substeps
        self.left = [np.empty((0, sc.substeps, 3)) for _ in range(n)]
        self.xi = np.empty((n, 0, sc.substeps, 3))  # the last chunk's normals (chunk, used)

    def chunk(self, span: int) -> tuple[np.ndarray, ...]:
        """The kernel's plant arguments for the next `span` periods."""
        self.xi = np.empty((len(self.owns), span, self.substeps, 3))
        for i, own in enumerate(self.owns):
            r = len(self.left[i])
            self.xi[i, :r] = self.left[i]
            self.xi[i, r:] = own.xi_chunk(span - r)
        return self.params, self.state, self.xi, self.out

    def used(self, periods: int) -> None:
        """The kernel advanced `periods` periods of the chunk: keep the rest for the next."""
        self.left = [self.xi[i, periods:].copy() for i in range(len(self.owns))]


def _ages(rows, delay: int, n: int) -> np.ndarray:
    """Row r's peer_age: the agents computed it from views of row max(r - 1 - D, 0)."""
    r = np.asarray(list(rows), dtype=np.int64)
    return np.repeat(np.minimum(np.maximum(r - 1, 0), delay)[:, None], n, axis=1)


def trim(log: TrajectoryLog) -> None:
    """After an interrupt inside a bulk append: every per-row list back to the shortest."""
    K = min(len(log.t), len(log.state), len(log.lyapunov), len(log.clearance), len(log.peer_age))
    for rows in (log.t, log.state, log.lyapunov, log.clearance, log.peer_age):
        del rows[K:]
    for rows in (log.sigma, log.power, log.plant):
        del rows[K - 1 :]
