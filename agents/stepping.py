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
- `extrapolate`: each peer dead-reckoned from its last reported row at its reported velocities
  (the kinematics with zero accelerations, the same RK4) over the row's age and then over the
  period beside the agent's own robot.

All re-evaluate sigma at every RK4 stage (model.md §8) and check every barrier after every
RK4 step, so a contact between two ticks is caught, not skipped over.

Robots under another law than LbCS (agents/controllers.py; `Stepper.laws`) take their sigma
at the start of every RK4 step and hold it over the step: the agent's own law on its knowledge,
and (under the models that move the peers by the closed loop) each peer's declared law,
evaluated by the agent on its own view as if the peer knew what the agent knows. LbCS robots
are integrated by the compiled law as before; a flock without other laws is bitwise what it was
(docs/controllers.md, "Peer models").

Which model does what is declared once, in agents/peer_models.py (the registry: each model's
code and traits). For LbCS agents every model's period is one compiled routine,
`kernel.peer_period` (`agent_period` in agents/_kernel.c), which the in-process fast path
(`kernel.lockstep`, experiment/fastpath.py) runs too: the classes here keep only the
bookkeeping (which rows are known at which tick). An agent that integrates a sampled-data law
(its own, or a peer's under a closed-loop model) does it in Python, step by step, as the law
needs (the fast path is LbCS-only); `Compensate._sampled_period` then repeats inflate's margin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from . import kernel
from .controllers import Controller, Knowledge, frozen, sigma_of
from .params import R1, R2, FlockParams
from .plant import OwnPlant
from .violations import Clearances

HORIZON = 300  # ticks: Compensate does not revisit older rows
# what a peer model does with the peer rows over the period (agents/peer_models.py `peers`)
CLOSED_LOOP, HELD, DEAD_RECKONED = "closed_loop", "held", "dead_reckoned"


@dataclass(frozen=True)
class Action:
    """Robot `me`'s sigma over one period from outside its law (a learning environment's
    action, trailerflock.env; a residual law's residual, agents/controllers.py): `sigma` (3,)
    held over the period as the robot's sigma, or with `add` added to its LbCS sigma at every
    evaluation (a residual; its zero components add nothing, bit for bit). The robot's peers,
    as the agent models them, do not know it."""

    me: int
    sigma: np.ndarray
    add: bool

    def held(self, out: np.ndarray | None, n: int) -> np.ndarray | None:
        """`out` (n, 3 held rows, NaN: the law's, or None) with robot me's row the action
        (not `add`); unchanged for a residual."""
        if self.add:
            return out
        out = np.full((n, 3), np.nan) if out is None else out
        out[self.me] = self.sigma
        return out

    def added(self, n: int) -> np.ndarray | None:
        """The (n, 3) rows added to the law's sigma (NaN: none), or None (not `add`)."""
        if not self.add:
            return None
        out = np.full((n, 3), np.nan)
        out[self.me] = self.sigma
        return out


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
        seen, age = frozen(flock, ages)
        out = np.full((len(seen), 3), np.nan)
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

    def flock(
        self, view: np.ndarray, tick: int = 0, ages: np.ndarray | None = None,
        action: Action | None = None,
    ) -> Step:  # fmt: skip
        """The centralized step: every robot integrated from `view` (the 'predict' model);
        `action`: one robot's sigma from outside its law over the period, if any."""
        return self._run(view, self._all, tick=tick, ages=ages, action=action)

    def alone(
        self, view: np.ndarray, me: int, tick: int = 0, ages: np.ndarray | None = None,
        action: Action | None = None,
    ) -> Step:  # fmt: skip
        """Robot `me`'s step with every other robot frozen (a model that holds its peers)."""
        return self._run(view, self._only[me], tick=tick, ages=ages, action=action)

    def model_step(
        self, code: int, me: int, first: np.ndarray, age: np.ndarray,
        rows: np.ndarray | None = None, known: np.ndarray | None = None,
        trail: np.ndarray | None = None, action: Action | None = None,
    ) -> Step:
        """Robot `me`'s period under the peer model of `code` (agents/peer_models.py), by the
        compiled routine the fast path runs (`kernel.peer_period`): from `first`, brought
        forward over the ticks of `rows` / `known` if given; `age` (n,) of each row, ticks."""
        own, act = self.own, action
        if act is not None and act.me != me:
            raise ValueError(f"an action of robot {act.me} in robot {me}'s period")
        s, sg, bad, s_bad = kernel.peer_period(
            first, rows, known, age, self.packed, code, me, self.dt, self.substeps,
            None if own is None else (own.params, own.state, own.xi()), trail,
            None if act is None else act.sigma, act is not None and act.add,
        )  # fmt: skip
        started = None if own is None else own.started.copy()
        return Step(s, sg, bad, s_bad if bad >= 0 else None, started)

    def _run(
        self, view: np.ndarray, moving: np.ndarray, packed=None, tick: int = 0,
        ages: np.ndarray | None = None, coasting: np.ndarray | None = None,
        action: Action | None = None,
    ) -> Step:
        s0 = np.ascontiguousarray(view, dtype=np.float64)
        law = packed or self.packed
        if self.sampled(moving):
            return self._sampled(s0, moving, law, tick, ages, coasting=coasting, action=action)
        n = len(s0)
        held = None if action is None else action.held(None, n)
        add = None if action is None else action.added(n)
        if self.own is None:
            s, sg, bad, s_bad = kernel.rk4(
                s0, *law, moving, self.dt, self.substeps, True, held=held, add=add
            )
            return Step(s, sg, int(bad), s_bad if bad >= 0 else None)
        own = self.own
        s, sg, bad, s_bad = kernel.rk4_plant(
            s0, *law, moving, self.dt, self.substeps, True, own.me, own.params, own.state,
            own.xi(), held=held, add=add,
        )
        return Step(s, sg, int(bad), s_bad if bad >= 0 else None, own.started.copy())

    def _sampled(
        self, s0, moving, law, tick: int, ages, skip: int = -1, check: bool = True,
        coasting: np.ndarray | None = None, action: Action | None = None,
    ):
        """The period in RK4 steps of dt, each sampled-data law evaluated at the start of each
        step (the control rate is 1/dt, the communication rate 1/H) and held over it; the
        `coasting` robots (a mask) at zero accelerations; `action` over the period, if any."""
        own, dt = self.own, self.dt
        xi = own.xi() if own is not None else None
        s, sg0, bad, s_bad, started = s0, None, -1, None, None
        t0 = tick * dt * self.substeps
        add = None if action is None else action.added(len(s0))
        if action is not None and not action.add:
            skip = action.me  # its law is not asked: the action is its sigma
        for step in range(self.substeps):
            held = self.held(s, moving, tick, ages, skip, t0 + step * dt)
            if coasting is not None:
                held = np.full((len(s), 3), np.nan) if held is None else held
                held[coasting] = 0.0
            if action is not None:
                held = action.held(held, len(s))
            if own is None:
                s1, sg, b, sb = kernel.rk4(s, *law, moving, dt, 1, check, held=held, add=add)
            else:
                s1, sg, b, sb = kernel.rk4_plant(
                    s, *law, moving, dt, 1, check, own.me, own.params, own.state,
                    xi[step : step + 1], held=held, add=add,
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

    def coasted(self, view: np.ndarray, me: int, age: np.ndarray) -> np.ndarray:
        """`view` with every peer row dead-reckoned over its age (zero accelerations, the RK4
        of `kernel.peer_period`'s dead reckoning; for agents under a sampled-data law)."""
        s = np.array(view, dtype=np.float64)
        zero = np.zeros((len(s), 3))
        for j in np.flatnonzero(np.asarray(age) > 0).tolist():
            if j != me:
                steps = self.substeps * int(age[j])
                s = kernel.integrate(s, *self.packed, self._only[j], self.dt, steps, zero)[0]
        return s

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
    the tick of each row; `action`, the agent's robot's sigma from outside its law over the
    period (its peers, as the model integrates them, do not know it). Models may keep state
    between calls (e.g. the history of views)."""

    def advance(
        self, view: np.ndarray, used: np.ndarray, tick: int, action: Action | None = None
    ) -> Step: ...


class Traits(Protocol):
    """What a peer model's bookkeeping reads of its entry in agents/peer_models.py."""

    code: int
    peers: str  # CLOSED_LOOP, HELD or DEAD_RECKONED
    inflates: bool


class Stateless:
    """A model that keeps nothing between periods (e.g. predict, hold, extrapolate): the period
    from the view as it is."""

    def __init__(self, stepper: Stepper, me: int, model: Traits):
        self.stepper = stepper
        self.me = me
        self.model = model

    def advance(
        self, view: np.ndarray, used: np.ndarray, tick: int, action: Action | None = None
    ) -> Step:
        st, me = self.stepper, self.me
        age = tick - np.asarray(used, dtype=np.float64)
        if st.laws is None:
            return st.model_step(self.model.code, me, view, age, action=action)
        ages = st.ages(used, tick)  # a sampled-data law of its own: integrated in Python
        if self.model.peers == HELD:
            return st.alone(view, me, tick, ages, action)
        if self.model.peers == DEAD_RECKONED:
            coasting = np.ones(len(view), dtype=bool)
            coasting[me] = False
            return st._run(st.coasted(view, me, age), st._all, None, tick, ages, coasting, action)
        return st.flock(view, tick, ages, action)


class Compensate:
    """A model that forwards every stale row to the present first (compensate, inflate;
    module docstring), for agent `me`.

    `known[m]` is the flock as the agent knows it at tick m: true rows where it has them (its
    own, and the peer rows received for m), the forwarded estimate elsewhere. A call recomputes
    from the oldest tick that got a new row since the last call, so with a constant delay of D
    ticks it integrates D + 1 periods. Rows more than `horizon` ticks old are not revisited:
    the estimate forwarded so far stands for them (e.g. a peer out of range)."""

    def __init__(self, stepper: Stepper, me: int, model: Traits, horizon: int = HORIZON):
        self.stepper = stepper
        self.me = me
        self.model = model
        self.horizon = horizon
        self.known: dict[int, np.ndarray] = {}
        self.true: dict[int, dict[int, np.ndarray]] = {}  # tick -> robot -> true row
        self.last: np.ndarray | None = None  # the ticks of the rows of the previous call

    def _plan(self, view: np.ndarray, used: np.ndarray, tick: int) -> int | None:
        """Note the new true rows; the tick to forward from (None: every row is current)."""
        floor = tick - self.horizon
        new = np.ones(used.shape, dtype=bool) if self.last is None else used != self.last
        fresh = np.flatnonzero(new & (used >= floor)).tolist()
        for j in fresh:
            self.true.setdefault(int(used[j]), {})[j] = np.array(view[j], dtype=np.float64)
        self.last = used.copy()
        begin = min([int(used[j]) for j in fresh] + [tick])
        if begin == tick and int(used.min()) >= tick:  # every row current: nothing to forward
            self.known = {tick: np.array(view, dtype=np.float64)}
            self.true = {tick: self.true.get(tick, {})}
            return None
        if begin not in self.known:  # e.g. only its own row is new: forward the last estimate
            begin = max((m for m in self.known if m < begin), default=begin)
        return begin

    def _step(
        self, view: np.ndarray, used: np.ndarray, tick: int, action: Action | None
    ) -> tuple[Step, np.ndarray]:
        """The period and the flock brought forward to `tick` (LbCS: one compiled call)."""
        used = np.asarray(used, dtype=np.int64)
        st, me = self.stepper, self.me
        age = tick - used.astype(np.float64)
        begin = self._plan(view, used, tick)
        if begin is None:
            return st.model_step(self.model.code, me, view, age, action=action), view
        n, span = len(view), tick - begin
        rows, known = np.zeros((span + 1, n, 7)), np.zeros((span + 1, n), dtype=bool)
        for m in range(begin, tick + 1):
            for j, row in self.true.get(m, {}).items():
                rows[m - begin, j] = row
                known[m - begin, j] = True
        rows[span, me] = view[me]
        known[span, me] = True
        base = self.known.get(begin)
        first = view if base is None else base
        trail = np.empty_like(rows)
        step = st.model_step(self.model.code, me, first, age, rows, known, trail, action)
        for m in range(begin, tick + 1):
            self.known[m] = trail[m - begin]
        self._prune(used, tick)
        return step, trail[span]

    def _prune(self, used: np.ndarray, tick: int) -> None:
        keep = max(int(used.min()), tick - self.horizon)
        for old in [m for m in self.known if m < keep]:
            del self.known[old]
        for old in [m for m in self.true if m < keep]:
            del self.true[old]

    def advance(
        self, view: np.ndarray, used: np.ndarray, tick: int, action: Action | None = None
    ) -> Step:
        if self.stepper.laws is None:
            return self._step(view, used, tick, action)[0]
        flock = self._forward_sampled(view, np.asarray(used, dtype=np.int64), tick)
        return self._sampled_period(flock, used, tick, action)

    def _forward_sampled(self, view: np.ndarray, used: np.ndarray, tick: int) -> np.ndarray:
        """The view brought forward to `tick` period by period in Python, each peer's law as
        the agent models it."""
        begin = self._plan(view, used, tick)
        if begin is None:
            return view
        base = self.known.get(begin)
        flock = np.array(view if base is None else base, dtype=np.float64)
        for m in range(begin, tick + 1):
            if m > begin:
                flock = self.stepper.period(flock, m - 1, np.maximum(m - 1 - used, 0), self.me)
            for j, row in self.true.get(m, {}).items():
                flock[j] = row
            self.known[m] = flock.copy()
        self._prune(used, tick)
        flock[self.me] = view[self.me]
        return flock

    def _sampled_period(
        self, flock: np.ndarray, used: np.ndarray, tick: int, action: Action | None
    ) -> Step:
        """The period of an agent under a sampled-data law, from the forwarded flock (inflate:
        the margin of `agent_period` in agents/_kernel.c)."""
        age = tick - int(np.delete(used, self.me).min()) if used.size > 1 else 0
        st = self.stepper
        ages = st.ages(used, tick)
        if not self.model.inflates or age <= 0:
            return st.flock(flock, tick, ages, action)
        clear = Clearances.from_array(st.clearances(flock))
        margin = min(st.params.v_max * age * st.dt * st.substeps, clear.robot / 4)
        if margin <= 0:
            return st.flock(flock, tick, ages, action)
        return st._run(flock, st._all, st.inflated(margin), tick, ages, action=action)
