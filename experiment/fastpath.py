"""The in-process run's fast path: the lockstep of the agents, compiled, many ticks per call.

In the common study case (every link delays every message by the same D >= 0 whole ticks and
loses none; peer model `predict`, `hold`, `compensate` or `inflate`; robots that move as the
model, without pose noise; no observers) what each agent computes is a function of the logged
rows alone: agent i's view at tick k is row max(k - D, 0) with its own row of tick k
(`PeerBuffer.view`), and under `compensate` (and `inflate`, which then grows the discs) the
flock it knew at each past tick is that row brought forward period by period with its own true
row set (`Compensate.forward` under a constant delay). So `kernel.lockstep` (agents/_kernel.c)
advances every agent and the world's check for up to `CHUNK` ticks per call, through the same
compiled RK4 routine the agents' `kernel.rk4` calls, and stops early at a row that needs the
stop rules. It is the compiled twin of Agent, PeerBuffer and the peer models of
agents/stepping.py (where their semantics are documented) for these links, pinned to them bit
for bit by tests/test_fastpath.py; every other case runs the agents themselves
(experiment/inprocess.py).

Rows the kernel passes (no step outside the domain of L, inside every barrier, finite, not near
convergence, before t_max) cannot end the run, so they are logged in bulk; the row it stops at,
and the last row of every chunk, go through the world's own `Lockstep.take` with the agents'
reports, so every ending is `rules.check_tick`'s.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..agents import kernel
from ..agents.agent import report
from ..agents.stepping import HORIZON, Step
from ..agents.violations import Violation
from ..scenario import Scenario
from ..world.assembler import Row
from ..world.lockstep import Lockstep
from ..world.progress import Progress
from ..world.rules import REST_SPEED, Ending
from ..world.trajectory import TrajectoryLog

CHUNK = 200  # ticks per kernel call: the granularity of progress and of should_stop
MODELS = ("predict", "hold", "compensate", "inflate")
_NEAR = 1e-9  # relative slack of the kernel's convergence pre-test (check_tick decides)


def delay_ticks(scenario: Scenario) -> int | None:
    """D when the fast path reproduces this scenario's in-process run, else None: n >= 2, a
    peer model of MODELS, the ideal plant, and every link a constant delay of D ticks with no
    jitter, drop, burst or range (D < the compensate horizon)."""
    if scenario.n < 2 or scenario.comm.peer_model not in MODELS:
        return None
    if not scenario.robot_plant().ideal:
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
    radius = p.target_radius
    conv = np.array([p.target[0], p.target[1], radius * (1 + _NEAR) + _NEAR, REST_SPEED])
    model = sc.comm.peer_model
    k = 0
    while True:
        k1 = kernel.lockstep(
            hist, sig, lyap, clear, power, bad_step, bad_state, *packed,
            model, delay, sc.dt, sc.substeps, k, min(k + CHUNK, T), conv,
        )  # fmt: skip
        if k1 > k + 1:  # rows k+1 .. k1-1 cannot end the run (see the module docstring)
            rows = range(k + 1, k1)
            log.extend(
                [r * H for r in rows], hist[k + 1 : k1], sig[k : k1 - 1], power[k : k1 - 1],
                lyap[k + 1 : k1], clear[k + 1 : k1], _ages(rows, delay, n),
            )  # fmt: skip
        age = _ages([k1], delay, n)[0]
        reports: list[Violation] = []
        for i in range(n):
            if bad_step[i] >= 0:
                step = Step(hist[k1], sig[k1 - 1], int(bad_step[i]), bad_state[i].copy())
                reports += map(Violation.from_dict, report(sc, book.stepper, i, k1 - 1, step))
        row = Row(k1, k1 * H, hist[k1].copy(), sig[k1 - 1].copy(), age, reports)
        ending = book.take(row)
        k = k1
        if ending is not None:
            return ending
        bar.update(k, row.t, log.lyapunov[-1], min(log.clearance[-1]))
        if should_stop is not None and should_stop():
            return Ending("interrupted", k, row.t, "stopped by the user")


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
