"""K independent in-process flocks of one shape, advanced by one compiled call per tick.

A learning environment's vectorized form: env e is `experiment.inprocess.AgentFlock` of its own
scenario (its own comm and plant seeds), bit for bit. `views()` is every env's
`AgentFlock.announce` (each agent's `PeerBuffer.view` at the env's tick, `kernel.batch_views`)
and `step(actions, add)` its `answer` (each agent's period by `agent_period`, the routine the
agents' `kernel.peer_period` runs, with its action and its robot's `OwnPlant`), plus the world's
numbers of the new row (`Lockstep.take`'s clearances, L and P) and a stop flag as the fast
path's kernel computes it (`kernel.batch_step`). Both live in agents/_kernel.c, beside the
fused lockstep they generalize (random links, K envs); tests/test_batch.py pins them to the
agents.

Covered: LbCS robots (n >= 2), every built-in peer model (the stateless predict, hold,
extrapolate; compensate and inflate with `Compensate`'s bookkeeping of the known and true rows
per agent, compiled), every link model (delay, jitter, drop, burst, range), robots that do not
move as the model. Not covered (`uncovered` says why): pose noise, other laws than LbCS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..agents import _kernel
from ..agents.agent import report
from ..agents.peer_models import get as peer_model_of
from ..agents.plant import OwnPlant, true_geometry
from ..agents.stepping import Step, Stepper
from ..agents.violations import Violation
from ..scenario import Scenario
from ..scenario.plant_fields import N_PLANT
from ..world.assembler import Row
from ..world.rules import convergence
from .fastpath import MODELS, uncovered  # the fast path's: both run agent_period

CHUNK = 64  # periods of standard normals handed to the kernel at a time (values do not depend)
N_LINK = 11  # numbers per link (LK_* of agents/_kernel.c)
N_PSTATE = OwnPlant.N_STATE
_MASK = (1 << 64) - 1
_NONE = np.empty(0)


def _shape(sc: Scenario) -> tuple:
    """What every env of a batch shares (n, time steps, peer model, plant kind; the number of
    discs may differ, up to the batch's `max_obstacles`)."""
    plant = sc.robot_plant()
    return (sc.n, sc.dt, sc.H, sc.substeps, sc.comm.peer_model,
            plant.moves_as_model, plant.mismatched)  # fmt: skip


def _links(sc: Scenario) -> tuple[np.ndarray, int]:
    """(n, n, N_LINK) of every link [src][dst] for the kernel, and its longest delay + jitter."""
    comm = sc.comm_model()
    n = comm.n
    out = np.zeros((n, n, N_LINK))
    lag = 0
    for j in range(n):
        for i in range(n):
            lk = comm.link(j, i)
            b = lk.burst
            burst = (0.0,) * 6 if b is None else (
                1.0, b.to_bad, b.to_good, b.loss_good, b.loss_bad, b.p_bad)  # fmt: skip
            out[j, i] = (lk.delay, lk.jitter, lk.drop, *burst, lk.range, lk.range_exponent)
            if i != j:
                lag = max(lag, lk.delay + lk.jitter)
    return out, lag


@dataclass
class Batch:
    """The new rows of one `BatchFlock.step` (every array has the envs first)."""

    state: np.ndarray  # (K, n, 7)
    sigma: np.ndarray  # (K, n, 3) applied over the period
    peer_age: np.ndarray  # (K, n) int64, as Row.peer_age
    plant: np.ndarray | None  # (K, n, 6) actuator output and disturbance, or None
    bad_step: np.ndarray  # (K, n) each agent's first RK4 step outside the domain of L, or -1
    bad_state: np.ndarray  # (K, n, n, 7) the state after it (NaN: none)
    lyapunov: np.ndarray  # (K,) L of the new row
    clearance: np.ndarray  # (K, 12) kernel.clearances of the new row (true geometry)
    power: np.ndarray  # (K,) P over the period
    stop: np.ndarray  # (K,) bool: the row needs the stop rules (or is the last)


class BatchFlock:
    """K in-process flocks of one shape (module docstring); env e runs `scenarios[e]`."""

    def __init__(
        self, scenarios: Sequence[Scenario], laws: dict[str, str] | None = None, threads: int = 1,
        max_obstacles: int | None = None,
    ) -> None:  # fmt: skip
        """`laws`: each robot's kind of law as the world's `Lockstep(scenario, laws=...)` is
        told it (robot id -> "lbcs", "residual" or "sampled", e.g. the robots a learning
        environment acts for): with any but "lbcs", P is measured at every period, as Lockstep
        does (it is 0 without evaluation only under the paper's law as it is). `threads`: the
        envs of a step shared among that many threads (each env on one: the same bits).
        `max_obstacles`: the most discs an env may have (default the scenarios' largest count;
        a reset to a scenario with more is refused)."""
        if not scenarios:
            raise ValueError("no scenarios")
        for sc in scenarios:
            if (why := uncovered(sc)) is not None:
                raise ValueError(f"scenario {sc.name}: {why}")
        first = scenarios[0]
        self.shape = _shape(first)
        if any(_shape(sc) != self.shape for sc in scenarios):
            raise ValueError("the scenarios differ in shape (n, dt, H, peer model, plant)")
        self.K, self.n = len(scenarios), first.n
        self.threads = max(1, int(threads))
        self.H, self.dt, self.substeps = first.H, first.dt, first.substeps
        model = peer_model_of(first.comm.peer_model)
        kinds = {**{r: "lbcs" for r in first.ids}, **(laws or {})}
        lbcs = all(kind == "lbcs" for kind in kinds.values())
        self.code, self.exact_model = model.code, model.exact_when_current and lbcs
        self.planted = not first.robot_plant().moves_as_model
        self.mismatched = first.robot_plant().mismatched
        lag = max(_links(sc)[1] for sc in scenarios)
        # rows kept per env: every message that can still arrive, the next, and the oldest tick
        # a forwarding model starts from (the newest it knew before its oldest new row)
        self.R = lag + 3
        most = max(len(sc.obstacles) for sc in scenarios)
        q = most if max_obstacles is None else int(max_obstacles)
        if q < most:
            raise ValueError(f"max_obstacles {q}: a scenario has {most} discs")
        K, n, R = self.K, self.n, self.R
        self.scenarios: list[Scenario] = list(scenarios)
        self.tick = np.zeros(K, np.int64)
        self.state = np.zeros((K, n, 7))
        self._hist = np.zeros((K, R, n, 7))
        self._links = np.zeros((K, n, n, N_LINK))
        self._seeds = np.zeros(K, np.int64)
        self._chain = np.zeros((K, n, n))
        self._arrival = np.zeros((K, n, n, R))
        self._rows = np.zeros((K, n, n, 7))
        self._used = np.zeros((K, n, n), np.int64)
        self._sc = np.zeros((K, len(first.flock_params().packed()[0])))
        self._off, self._hd = np.zeros((K, n, 2)), np.zeros((K, n, 2))
        self._obst = np.zeros((K, q, 3))
        self._nobst = np.zeros(K, np.int64)  # each env's own count (its first rows of _obst)
        self._geom = np.zeros((K, n, 4)) if self.mismatched else _NONE
        self._hl = np.zeros((K, n))
        self._conv = np.zeros((K, 4))
        self._last = np.zeros(K, np.int64)
        self._params = np.zeros((K, n, N_PLANT)) if self.planted else _NONE
        self._pstate = np.zeros((K, n, N_PSTATE))
        self._xi = np.zeros((K, n, CHUNK, self.substeps, 3)) if self.planted else _NONE
        self._pos = np.zeros(K, np.int64)
        self.forwards = model.forwards  # Compensate's bookkeeping per agent (see _kernel.c Batch)
        fw = self.forwards
        self._known = np.zeros((K, n, R, n, 7)) if fw else _NONE
        self._known_tick = np.full((K, n, R), -1, np.int64)
        self._true_tick = np.full((K, n, R, n), -1, np.int64)
        self._last_used = np.full((K, n, n), -1, np.int64)
        self._keep = np.zeros((K, n), np.int64)
        self._owns: list[list[OwnPlant]] = [[] for _ in range(K)]
        self._steppers: list[Stepper] = [None] * K  # type: ignore[list-item]
        self._viewed = np.zeros(K, bool)  # views() done at the env's current tick
        self._stepped = np.zeros(K, bool)  # the last step's rows are the env's (not reset since)
        self._last_batch: Batch | None = None
        for e, sc in enumerate(scenarios):
            self.reset(e, sc)

    def reset(self, e: int, scenario: Scenario | None = None) -> None:
        """Env e back to tick 0, with `scenario` (of the same shape) if given."""
        sc = self.scenarios[e] if scenario is None else scenario
        if scenario is not None:
            if (why := uncovered(sc)) is not None:
                raise ValueError(f"scenario {sc.name}: {why}")
            if _shape(sc) != self.shape:
                raise ValueError(f"scenario {sc.name} differs in shape from the batch's")
        links, lag = _links(sc)
        if lag + 3 > self.R:
            raise ValueError(f"scenario {sc.name}: links longer than the batch's ring")
        self.scenarios[e] = sc
        p = sc.flock_params()
        packed = p.packed()
        self._steppers[e] = Stepper(p, sc.dt, sc.substeps)
        self._links[e] = links
        self._seeds[e] = np.array(sc.comm_model().seed & _MASK, np.uint64).view(np.int64)
        self._chain[e] = 0.0
        self._known_tick[e] = -1
        self._true_tick[e] = -1
        self._last_used[e] = -1
        self._keep[e] = 0
        self._arrival[e] = 0.0
        start = sc.start_state()
        self._hist[e, 0] = start
        self._rows[e] = start[None]
        self._used[e] = 0
        self.state[e] = start
        self.tick[e] = 0
        self._viewed[e] = False
        self._stepped[e] = False
        self._sc[e], self._off[e], self._hd[e] = packed[0], packed[1], packed[2]
        discs = packed[3].reshape(-1, 3)
        if len(discs) > self._obst.shape[1]:
            raise ValueError(f"scenario {sc.name}: {len(discs)} discs, more than the batch's "
                             f"{self._obst.shape[1]} (max_obstacles)")  # fmt: skip
        self._obst[e] = 0.0
        self._obst[e, : len(discs)] = discs
        self._nobst[e] = len(discs)
        plant = sc.robot_plant()
        geom = true_geometry(p, plant) if plant.mismatched else None
        if geom is not None:
            self._geom[e] = geom
        self._hl[e] = packed[0][0] if geom is None else geom[:, 0]
        self._conv[e] = convergence(p)
        self._last[e] = int(round(sc.t_max / sc.H))
        if self.planted:
            self._owns[e] = [OwnPlant.of(p, plant, i, sc.dt, sc.substeps) for i in range(self.n)]
            for i, own in enumerate(self._owns[e]):
                self._params[e, i] = own.params
                self._pstate[e, i] = own.state
            self._refill(e)

    def _refill(self, e: int) -> None:
        """Env e's next CHUNK periods of standard normals (`OwnPlant.xi_chunk`)."""
        for i, own in enumerate(self._owns[e]):
            self._xi[e, i] = own.xi_chunk(CHUNK)
        self._pos[e] = 0

    def views(self) -> tuple[np.ndarray, np.ndarray]:
        """Every agent's view (K, n, n, 7) and its rows' ticks (K, n, n) at its env's tick (each
        env's `AgentFlock.announce`); once per tick, before `step`."""
        if not self._viewed.all():  # the envs not viewed at their tick yet (e.g. just reset)
            _kernel.batch_views(self._hist, self.tick, self._links, self._seeds, self._chain,
                                self._arrival, self._rows, self._used, self.n, self.R,
                                (~self._viewed).astype(np.float64))  # fmt: skip
            self._viewed[:] = True
        return self._rows.copy(), self._used.copy()

    def step(
        self, actions: np.ndarray | None = None, add: np.ndarray | None = None,
        live: np.ndarray | None = None,
    ) -> Batch:  # fmt: skip
        """Every env's next row from the views of its tick: `actions` (K, n, 3), rows of NaN
        the robot's own law; `add` (K, n) bool, True: the action is added to the law's sigma at
        every RK4 stage, False: held as its sigma. Advances every env by one tick, or with
        `live` (K,) bool only those it marks (the others' rows in the Batch are NaN, their stop
        False: e.g. envs whose episode ended, until they are reset)."""
        if not self._viewed.all():
            self.views()
        K, n = self.K, self.n
        on = np.ones(K, bool) if live is None else np.asarray(live, dtype=bool)
        if on.shape != (K,):
            raise ValueError(f"live: expected shape {(K,)}, got {on.shape}")
        if actions is None:
            act, plus = _NONE, np.zeros((K, n))
        else:
            act = np.ascontiguousarray(actions, dtype=np.float64)
            if act.shape != (K, n, 3):
                raise ValueError(f"actions: expected shape {(K, n, 3)}, got {act.shape}")
            missing = np.isnan(act)
            if (missing.any(axis=2) != missing.all(axis=2)).any():
                raise ValueError("actions: a row is either all NaN (the law's) or has no NaN")
            plus = np.zeros((K, n)) if add is None else np.ascontiguousarray(add, np.float64)
            if plus.shape != (K, n):
                raise ValueError(f"add: expected shape {(K, n)}, got {plus.shape}")
        if self.planted:
            for e in np.flatnonzero(self._pos >= CHUNK).tolist():
                self._refill(e)
        nan = np.nan
        out = Batch(
            np.full((K, n, 7), nan), np.full((K, n, 3), nan), np.zeros((K, n), np.int64),
            np.full((K, n, 6), nan) if self.planted else None, np.full((K, n), nan),
            np.full((K, n, n, 7), nan), np.full(K, nan), np.full((K, 12), nan),
            np.full(K, nan), np.zeros(K),
        )  # fmt: skip
        plant_out = out.plant if out.plant is not None else np.empty((K, n, 6))
        _kernel.batch_step(
            self._hist, self.tick, self._rows, self._used, n, self.R,
            self._sc, self._off, self._hd, self._obst, self.code, self.exact_model,
            self.dt, self.substeps, act, plus, self._params, self._pstate, self._xi,
            self._pos, self._geom, self._hl, self._conv, self._last,
            out.state, out.sigma, out.peer_age, out.bad_step, out.bad_state, out.lyapunov,
            out.clearance, out.power, out.stop, plant_out,
            self._known, self._known_tick, self._true_tick, self._last_used, self._keep,
            self.threads, on.astype(np.float64), self._nobst,
        )  # fmt: skip
        out.stop = out.stop != 0.0
        if self.planted:
            self._pos += on
        self.tick += on
        self.state[on] = out.state[on]
        self._viewed[on] = False
        self._stepped[:] = on
        self._last_batch = out
        return out

    def row(self, e: int) -> Row:
        """Env e's last new row as the world's Row (its agents' reports of their bad steps, as
        experiment/fastpath.py gives them), for `Lockstep.take`."""
        b = self._last_batch
        if b is None or not self._stepped[e]:
            raise RuntimeError(f"env {e} has no new row (reset since, or not live in the step)")
        sc, k1 = self.scenarios[e], int(self.tick[e])
        reports: list[Violation] = []
        for i in range(self.n):
            if b.bad_step[e, i] >= 0:
                step = Step(b.state[e].copy(), b.sigma[e].copy(), int(b.bad_step[e, i]),
                            b.bad_state[e, i].copy())  # fmt: skip
                reports += map(Violation.from_dict, report(sc, self._steppers[e], i, k1 - 1, step))
        plant = None if b.plant is None else b.plant[e].copy()
        return Row(k1, k1 * self.H, b.state[e].copy(), b.sigma[e].copy(), b.peer_age[e].copy(),
                   reports, plant=plant)  # fmt: skip


__all__ = ["CHUNK", "MODELS", "Batch", "BatchFlock", "uncovered"]
