"""The in-process run: the same agent step code as the distributed run, with no Zenoh.

Every agent's view is formed by the same `PeerBuffer` the agent process uses, and advanced by the
same `Stepper`, so with the same scenario this run is the bitwise reference for distributed runs.
With ideal links and the 'predict' model all views equal the true flock, and one centralized
step serves every agent (the result is identical; it just is not computed n times).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..agents.delay import PeerBuffer
from ..agents.params import FlockParams
from ..agents.stepping import make_peer_model
from ..agents.violations import Violation, agent_violations
from ..scenario import Scenario
from ..world.assembler import Row
from ..world.lockstep import Lockstep
from ..world.progress import Progress
from ..world.rules import Ending
from ..world.trajectory import summarize


class Observer:
    """Receives the run as it happens (the recorder is one)."""

    def tick(self, k: int, t: float, state: np.ndarray, sigma: np.ndarray, L: float) -> None: ...

    def event(self, k: int, t: float, kind: str, text: str) -> None: ...

    def close(self) -> None: ...


@dataclass
class RunResult:
    arrays: dict[str, np.ndarray]
    ending: Ending
    summary: dict


def agent_reports(
    step_bad: list[tuple[int, int, np.ndarray | None]],
    t: float,
    p: FlockParams,
    scenario: Scenario,
) -> list[Violation]:
    """The violations of each agent whose interval left the domain of L for its own robot."""
    out = []
    for i, bad, bad_state in step_bad:
        if bad >= 0 and bad_state is not None:
            out += agent_violations(bad_state, p, scenario.ids, i, t + (bad + 1) * scenario.dt)
    return out


def run(
    scenario: Scenario,
    *,
    observers: list[Observer] = (),
    progress: bool = False,
    should_stop: Callable[[], bool] | None = None,
) -> RunResult:
    """Run `scenario` to its end in this process; returns the trajectory, ending and summary."""
    n, H = scenario.n, scenario.H
    book = Lockstep(scenario)
    p, stepper, log = book.p, book.stepper, book.log
    comm = scenario.comm_model()
    model = scenario.comm.peer_model
    central = comm.ideal and model == "predict"
    state = scenario.start_state()
    buffers = [PeerBuffer(i, comm, state) for i in range(n)]
    models = [make_peer_model(model, stepper, i) for i in range(n)]
    book.take(Row(0, 0.0, state, np.zeros((n, 3)), np.zeros(n, np.int64), []))
    bar = Progress(scenario.t_max, scenario.substeps, f"{scenario.name} in-process", progress)
    ending: Ending | None = None
    t0 = time.perf_counter()
    k = 0
    try:
        while ending is None:
            t = k * H
            if central:
                step = stepper.flock(state)
                new, sig = step.state, step.sigma
                bads = [(i, step.bad_step, step.bad_state) for i in range(n)]
                age = np.zeros(n, np.int64)
            else:
                new = np.empty_like(state)
                sig = np.empty((n, 3))
                bads, age = [], np.zeros(n, np.int64)
                for i in range(n):
                    view, used = buffers[i].view(k, state[i])
                    step = models[i].advance(view, used, k)
                    new[i], sig[i] = step.state[i], step.sigma[i]
                    bads.append((i, step.bad_step, step.bad_state))
                    age[i] = k - int(used.min())
                for i in range(n):
                    for j in range(n):
                        if i != j:
                            buffers[i].receive(j, k + 1, new[j])
            for ob in observers:
                ob.tick(k, t, state, sig, log.lyapunov[-1])
            reports = agent_reports(bads, t, p, scenario)
            state = new
            k += 1
            t = k * H
            ending = book.take(Row(k, t, state, sig, age, reports))
            bar.update(k, t, log.lyapunov[-1], min(log.clearance[-1]))
            if ending is None and should_stop is not None and should_stop():
                ending = Ending("interrupted", k, t, "stopped by the user")
    except KeyboardInterrupt:
        ending = Ending("interrupted", k, k * H, "interrupted (Ctrl-C)")
    wall = time.perf_counter() - t0
    final = log.state[-1]
    arrays = book.arrays()
    if len(log.sigma) < len(log.t):
        for ob in observers:
            ob.tick(len(log.t) - 1, log.t[-1], final, arrays["sigma"][-1], log.lyapunov[-1])
    for ob in observers:
        if ending.outcome != "converged":
            ob.event(ending.tick, ending.t, ending.outcome, ending.reason)
        ob.close()
    bar.close(f"{scenario.name}: {ending.outcome} at t = {ending.t:.1f} ({ending.reason})")
    summary = summarize(arrays, ending, scenario, wall_s=wall, mode="inprocess")
    return RunResult(arrays=arrays, ending=ending, summary=summary)
