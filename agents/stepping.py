"""Advancing robots over one communication period H: the peer models of design.md.

- `predict`: integrate the whole flock's closed loop from the agent's view, keep its own row.
  With no delay every agent computes the centralized RK4 solution bit for bit.
- `hold`: peers frozen at their last received state; only the agent's own robot moves.
- `compensate`: like `predict`, after bringing every stale row forward to the present: the
  agent keeps the flock as it last knew it at each past tick, starts from the oldest row of its
  view, and integrates the whole flock's closed loop tick by tick up to now, setting at every
  tick the true rows it knows for that tick (its own, and each peer row received for it). With
  no delay it is `predict` bit for bit; when the peers' true motion is the model's, the
  forwarded rows are exact.
- `inflate`: `compensate`, with every robot's protective discs grown by what the stalest peer
  row can be off (v_max times its age, at most a quarter of the agent's current closest
  robot-robot clearance), so the agent keeps a wider berth while its information is old.
  Obstacle discs shrink by as much, so robot-obstacle barriers are unchanged.

All re-evaluate sigma at every RK4 stage (model.md §8) and check every barrier after every
RK4 step, so a contact between two ticks is caught, not skipped over.

Under a constant delay of D ticks on every link (nothing lost) agent i's view at tick k is the
flock's row b = max(k - D, 0) with its own row of tick k, and `compensate` (and `inflate`)
integrates k - b periods from that whole row b (its own true row set at every tick), then the
period itself (with `own`, that last period follows the robot's plant). The in-process fast path
(`kernel.lockstep`, experiment/fastpath.py) is the compiled twin of these models for such links,
pinned to them bit for bit by tests/test_fastpath.py: a change here must be made there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from . import kernel
from .params import R1, R2, FlockParams
from .plant import OwnPlant
from .violations import Clearances

PEER_MODELS = ("predict", "hold", "compensate", "inflate")
HORIZON = 300  # ticks: Compensate does not revisit older rows


@dataclass(frozen=True)
class Step:
    """The outcome of one period: the integrated flock, the sigma applied at its start, and the
    first RK4 step (if any) at which the integrated flock left the domain of L."""

    state: np.ndarray  # (n, 7); under 'hold' only the agent's own row changed
    sigma: np.ndarray  # (n, 3) sigma at the start of the period
    bad_step: int  # index of the first RK4 step outside the domain of L, or -1
    bad_state: np.ndarray | None  # the state right after that step
    plant: np.ndarray | None = None  # (6,) own robot's actuator output and disturbance at start


class Stepper:
    """Advances views of the flock over H with the run's dt; holds the packed parameters.

    With `own` (an agent's `OwnPlant`), every step integrates that robot's row with its true
    plant (model.md §9) and takes the plant's inputs of one period: call one step per period."""

    def __init__(self, params: FlockParams, dt: float, substeps: int, own: OwnPlant | None = None):
        self.params = params
        self.own = own
        self.packed = params.packed()
        self.dt = float(dt)
        self.substeps = int(substeps)
        n = params.n
        self._all = np.ones(n, dtype=np.bool_)
        self._only = [np.eye(n, dtype=np.bool_)[i] for i in range(n)]

    def flock(self, view: np.ndarray) -> Step:
        """The centralized step: every robot integrated from `view` (the 'predict' model)."""
        return self._run(view, self._all)

    def advance(self, view: np.ndarray, me: int, peer_model: str) -> Step:
        """Robot `me`'s step from its view under `peer_model` ('predict' or 'hold')."""
        if peer_model == "predict":
            return self._run(view, self._all)
        if peer_model == "hold":
            return self._run(view, self._only[me])
        raise ValueError(f"unknown peer model {peer_model!r}; expected one of {PEER_MODELS}")

    def _run(self, view: np.ndarray, moving: np.ndarray, packed=None) -> Step:
        s0 = np.ascontiguousarray(view, dtype=np.float64)
        law = packed or self.packed
        if self.own is None:
            s, sg, bad, s_bad = kernel.rk4(s0, *law, moving, self.dt, self.substeps, True)
            return Step(s, sg, int(bad), s_bad if bad >= 0 else None)
        own = self.own
        s, sg, bad, s_bad = kernel.rk4_plant(
            s0, *law, moving, self.dt, self.substeps, True, own.me, own.params, own.state, own.xi()
        )
        return Step(s, sg, int(bad), s_bad if bad >= 0 else None, own.started.copy())

    def period(self, flock: np.ndarray) -> np.ndarray:
        """The whole flock's closed loop over one period H, without barrier checks."""
        s0 = np.ascontiguousarray(flock, dtype=np.float64)
        return kernel.integrate(s0, *self.packed, self._all, self.dt, self.substeps)[0]

    def inflated(self, margin: float) -> tuple[np.ndarray, ...]:
        """Packed parameters with both protective radii grown by `margin` and the obstacles'
        radii shrunk by as much (robot-obstacle barriers unchanged)."""
        sc, off, hd, obst = self.packed
        sc, obst = sc.copy(), obst.copy()
        sc[R1] += margin
        sc[R2] += margin
        obst[:, 2] -= margin
        return sc, off, hd, obst

    def sigma(self, state: np.ndarray) -> np.ndarray:
        return kernel.sigma(np.ascontiguousarray(state, dtype=np.float64), *self.packed)

    def lyapunov(self, state: np.ndarray) -> float:
        return float(kernel.lyapunov(np.ascontiguousarray(state, dtype=np.float64), *self.packed))

    def clearances(self, state: np.ndarray) -> np.ndarray:
        sc, _, _, obst = self.packed
        return kernel.clearances(np.ascontiguousarray(state, dtype=np.float64), sc, obst)


class PeerModel(Protocol):
    """How one agent advances over a period from its view of the flock.

    `view` (n, 7) is the flock as the agent knows it at `tick` (its own row true), `used` (n,)
    the tick of each row. Models may keep state between calls (e.g. the history of views)."""

    def advance(self, view: np.ndarray, used: np.ndarray, tick: int) -> Step: ...


@dataclass
class _Stateless:
    stepper: Stepper
    me: int
    name: str

    def advance(self, view: np.ndarray, used: np.ndarray, tick: int) -> Step:
        return self.stepper.advance(view, self.me, self.name)


class Compensate:
    """The `compensate` peer model of agent `me` (module docstring); `inflate` with `inflate`.

    `known[m]` is the flock as the agent knows it at tick m: true rows where it has them (its
    own, and the peer rows received for m), the forwarded estimate elsewhere. A call recomputes
    from the oldest tick that got a new row since the last call, so with a constant delay of D
    ticks it integrates D + 1 periods. Rows more than `horizon` ticks old are not revisited:
    the estimate forwarded so far stands for them (e.g. a peer out of range)."""

    def __init__(
        self, stepper: Stepper, me: int, inflate: bool = False, horizon: int = HORIZON
    ):
        self.stepper = stepper
        self.me = me
        self.inflate = inflate
        self.horizon = horizon
        self.known: dict[int, np.ndarray] = {}
        self.true: dict[int, dict[int, np.ndarray]] = {}  # tick -> robot -> true row
        self.last: np.ndarray | None = None  # the ticks of the rows of the previous call

    def forward(self, view: np.ndarray, used: np.ndarray, tick: int) -> np.ndarray:
        """The flock at `tick`: every stale row of `view` brought forward to the present."""
        used = np.asarray(used, dtype=np.int64)
        floor = tick - self.horizon
        new = np.ones(used.shape, dtype=bool) if self.last is None else used != self.last
        fresh = [j for j in np.flatnonzero(new & (used >= floor)).tolist()]
        for j in fresh:
            self.true.setdefault(int(used[j]), {})[j] = np.array(view[j], dtype=np.float64)
        self.last = used.copy()
        begin = min([int(used[j]) for j in fresh] + [tick])
        if begin == tick and int(used.min()) >= tick:  # every row current: nothing to forward
            self.known = {tick: np.array(view, dtype=np.float64)}
            self.true = {tick: self.true.get(tick, {})}
            return view
        if begin not in self.known:  # e.g. only its own row is new: forward the last estimate
            begin = max((m for m in self.known if m < begin), default=begin)
        base = self.known.get(begin)
        flock = np.array(view if base is None else base, dtype=np.float64)
        for m in range(begin, tick + 1):
            if m > begin:
                flock = self.stepper.period(flock)
            for j, row in self.true.get(m, {}).items():
                flock[j] = row
            self.known[m] = flock.copy()
        keep = max(int(used.min()), floor)
        for old in [m for m in self.known if m < keep]:
            del self.known[old]
        for old in [m for m in self.true if m < keep]:
            del self.true[old]
        flock[self.me] = view[self.me]
        return flock

    def advance(self, view: np.ndarray, used: np.ndarray, tick: int) -> Step:
        flock = self.forward(view, used, tick)
        age = tick - int(np.delete(used, self.me).min()) if used.size > 1 else 0
        if not self.inflate or age <= 0:
            return self.stepper.flock(flock)
        p = self.stepper.params
        clear = Clearances.from_array(self.stepper.clearances(flock))
        margin = min(p.v_max * age * self.stepper.dt * self.stepper.substeps, clear.robot / 4)
        if margin <= 0:
            return self.stepper.flock(flock)
        return self.stepper._run(flock, self.stepper._all, self.stepper.inflated(margin))


def make_peer_model(name: str, stepper: Stepper, me: int) -> PeerModel:
    """Agent `me`'s peer model `name` (one of PEER_MODELS), ready to advance views."""
    if name not in PEER_MODELS:
        raise ValueError(f"unknown peer model {name!r}; expected one of {PEER_MODELS}")
    if name in ("compensate", "inflate"):
        return Compensate(stepper, me, inflate=name == "inflate")
    return _Stateless(stepper, me, name)


def warm_up() -> None:
    """Compile or load every kernel once (call before timing, or before spawning processes)."""
    kernel.warm_up()
