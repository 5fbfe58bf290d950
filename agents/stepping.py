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

Robots under another law than LbCS (agents/controllers.py; `Stepper.laws`) take their sigma
at the start of every RK4 step and hold it over the step: the agent's own law on its knowledge,
and (under the models that move the peers) each peer's declared law evaluated by the agent on
its own view, as if the peer knew what the agent knows. LbCS robots are integrated by the
compiled law as before; a flock without other laws is bitwise what it was (docs/controllers.md,
"Peer models").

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
from .controllers import Controller, Knowledge, sigma_of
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
    plant (model.md §9) and takes the plant's inputs of one period: call one step per period.
    `laws[j]`: None for a robot under the compiled LbCS law, else (law object, its name) of a
    sampled-data law (module docstring); `ids` name the robots in a law's faults."""

    def __init__(
        self,
        params: FlockParams,
        dt: float,
        substeps: int,
        own: OwnPlant | None = None,
        laws: list[tuple[Controller, str] | None] | None = None,
        ids: tuple[str, ...] = (),
    ):
        self.params = params
        self.own = own
        self.packed = params.packed()
        self.dt = float(dt)
        self.substeps = int(substeps)
        n = params.n
        self._all = np.ones(n, dtype=np.bool_)
        self._only = [np.eye(n, dtype=np.bool_)[i] for i in range(n)]
        self.ids = tuple(ids) or tuple(f"A{i + 1}" for i in range(n))
        self.laws = laws if laws is not None and any(x is not None for x in laws) else None

    def held(
        self, flock: np.ndarray, moving: np.ndarray, tick: int, ages: np.ndarray | None,
        skip: int = -1, t: float | None = None,
    ) -> np.ndarray | None:
        """(n, 3) sigma of the moving robots under a sampled-data law (NaN rows: LbCS), each
        law evaluated on `flock` at `tick` (time t, default the tick's; robot `skip` left to
        LbCS); None if there are none. Raises `ControllerFault` for a law that fails."""
        rows = self._sampled_rows(moving, skip)
        if not rows:
            return None
        n = len(flock)
        seen = np.array(flock, dtype=np.float64)
        seen.flags.writeable = False
        age = np.zeros(n, np.int64) if ages is None else np.array(ages, dtype=np.int64)
        age.flags.writeable = False
        out = np.full((n, 3), np.nan)
        H = self.dt * self.substeps
        t = tick * H if t is None else t
        for j in rows:
            law, name = self.laws[j]
            know = Knowledge(j, int(tick), t, H, self.dt, seen, age, self.params, self.ids)
            out[j] = sigma_of(law, know, name)
        return out

    def _sampled_rows(self, moving: np.ndarray, skip: int = -1) -> list[int]:
        """The moving robots (but `skip`) under a sampled-data law."""
        if self.laws is None:
            return []
        return [j for j, x in enumerate(self.laws) if x is not None and moving[j] and j != skip]

    def sampled(self, moving: np.ndarray, skip: int = -1) -> bool:
        """True if a moving robot (not `skip`) runs a sampled-data law."""
        return bool(self._sampled_rows(moving, skip))

    def ages(self, used: np.ndarray, tick: int) -> np.ndarray | None:
        """How old each row of a view used at `tick` is (ticks), for the sampled-data laws
        (None when there are none: LbCS needs no ages)."""
        return None if self.laws is None else tick - np.asarray(used, dtype=np.int64)

    def flock(self, view: np.ndarray, tick: int = 0, ages: np.ndarray | None = None) -> Step:
        """The centralized step: every robot integrated from `view` (the 'predict' model)."""
        return self._run(view, self._all, tick=tick, ages=ages)

    def advance(
        self, view: np.ndarray, me: int, peer_model: str, tick: int = 0,
        ages: np.ndarray | None = None,
    ) -> Step:
        """Robot `me`'s step from its view under `peer_model` ('predict' or 'hold')."""
        if peer_model == "predict":
            return self._run(view, self._all, tick=tick, ages=ages)
        if peer_model == "hold":
            return self._run(view, self._only[me], tick=tick, ages=ages)
        raise ValueError(f"unknown peer model {peer_model!r}; expected one of {PEER_MODELS}")

    def _run(
        self, view: np.ndarray, moving: np.ndarray, packed=None, tick: int = 0,
        ages: np.ndarray | None = None,
    ) -> Step:
        s0 = np.ascontiguousarray(view, dtype=np.float64)
        law = packed or self.packed
        if self.sampled(moving):
            return self._sampled(s0, moving, law, tick, ages)
        if self.own is None:
            s, sg, bad, s_bad = kernel.rk4(s0, *law, moving, self.dt, self.substeps, True)
            return Step(s, sg, int(bad), s_bad if bad >= 0 else None)
        own = self.own
        s, sg, bad, s_bad = kernel.rk4_plant(
            s0, *law, moving, self.dt, self.substeps, True, own.me, own.params, own.state, own.xi()
        )
        return Step(s, sg, int(bad), s_bad if bad >= 0 else None, own.started.copy())

    def _sampled(self, s0, moving, law, tick: int, ages, skip: int = -1, check: bool = True):
        """The period in RK4 steps of dt, each sampled-data law evaluated at the start of each
        step (the control rate is 1/dt, the communication rate 1/H) and held over it."""
        own, dt = self.own, self.dt
        xi = own.xi() if own is not None else None
        s, sg0, bad, s_bad, started = s0, None, -1, None, None
        t0 = tick * dt * self.substeps
        for step in range(self.substeps):
            held = self.held(s, moving, tick, ages, skip, t0 + step * dt)
            if own is None:
                s1, sg, b, sb = kernel.rk4(s, *law, moving, dt, 1, check, held=held)
            else:
                s1, sg, b, sb = kernel.rk4_plant(
                    s, *law, moving, dt, 1, check, own.me, own.params, own.state,
                    xi[step : step + 1], held=held,
                )  # fmt: skip
            if step == 0:
                sg0 = sg
                started = None if own is None else own.started.copy()
            if b >= 0 and bad < 0:
                bad, s_bad = step, sb
            s = s1
        return Step(s, sg0, bad, s_bad, started)

    def period(
        self, flock: np.ndarray, tick: int = 0, ages: np.ndarray | None = None, skip: int = -1
    ) -> np.ndarray:
        """The whole flock's closed loop over one period H from `tick`, without barrier checks
        (robot `skip`'s own law is not asked: its row is replaced by the truth)."""
        s0 = np.ascontiguousarray(flock, dtype=np.float64)
        if self.sampled(self._all, skip):
            own, self.own = self.own, None  # the model only: the plant is its robot's alone
            try:
                return self._sampled(s0, self._all, self.packed, tick, ages, skip, False).state
            finally:
                self.own = own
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
        ages = self.stepper.ages(used, tick)
        return self.stepper.advance(view, self.me, self.name, tick, ages)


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
        laws = self.stepper.laws is not None
        for m in range(begin, tick + 1):
            if m > begin:
                ages = np.maximum(m - 1 - used, 0) if laws else None
                flock = self.stepper.period(flock, m - 1, ages, self.me)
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
        st = self.stepper
        ages = st.ages(used, tick)
        if not self.inflate or age <= 0:
            return st.flock(flock, tick, ages)
        p = st.params
        clear = Clearances.from_array(st.clearances(flock))
        margin = min(p.v_max * age * st.dt * st.substeps, clear.robot / 4)
        if margin <= 0:
            return st.flock(flock, tick, ages)
        return st._run(flock, st._all, st.inflated(margin), tick, ages)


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
