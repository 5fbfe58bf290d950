"""The world as referee: what a robot may claim of itself (docs/model.md, "What the world accepts
as a robot's motion").

Two checks of what agents send, free of I/O:

- `refusal`: a state the world refuses (a counted drop, `REFUSALS`): a start state (tick 0) that
  is not bit for bit the robot's scenario start, or a `t` that is not `tick * H` computed as every
  trailerflock process computes it;
- `judge`: a complete row the robots cannot have reached from the previous accepted row in one
  period H. Each robot's motion over the period is measured in `QUANTITIES` (`motion`) and
  compared with the limits its dynamic bounds allow (`Bounds.limits`, with a relative and an
  absolute tolerance). The first robot beyond a limit gives an `Implausible`, which ends the run
  as `implausible` at the previous row.

Every check is vectorized numpy over the n robots of a row: a few tens of microseconds a row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..agents import _kernel
from ..agents.params import FlockParams
from ..agents.plant import Plant, true_geometry
from ..scenario import RefereeSpec

WRONG_START = "wrong_start"  # a tick-0 state that is not bit for bit the robot's scenario start
WRONG_TIME = "wrong_time"  # a state whose t is not tick * H
REFUSALS = (WRONG_START, WRONG_TIME)

QUANTITIES = (
    "hitch displacement",  # |Δ (x, y) − (L1ᵗ/2)(cos θ1, sin θ1)|: the rear axle's centre
    "trailer heading",  # |Δθ2|
    "tractor heading",  # |Δθ1| (unbounded with unbounded steering)
    "speed rise",  # rise of |v| over the period
    "tractor rate rise",  # rise of |ω1|
    "trailer rate rise",  # rise of |ω2|
)
UNITS = ("m", "rad", "rad", "m/s", "rad/s", "rad/s")

DEFAULTS = RefereeSpec()  # the scenario's [referee]: rises per second and the tolerance


def refusal(tick: int, t: float, state: np.ndarray, start: bytes, H: float) -> str | None:
    """The reason the world refuses a state of `tick` at `t` (`REFUSALS`), or None. `start`: the
    robot's scenario start state as float64 bytes (compared at tick 0 only)."""
    if t != tick * H:  # the product every trailerflock process writes (agents/agent.py)
        return WRONG_TIME
    if tick == 0 and state.tobytes() != start:
        return WRONG_START
    return None


@dataclass(frozen=True)
class Bounds:
    """What a robot's motion over one period H may be: each robot's true L1ᵗ/2 (`half_l1`, (n,)),
    the nominal dynamic bounds v_max, v_max/|ρ_min| (inf: unbounded steering), ω2_max, the rises
    of |v|, |ω1|, |ω2| per second (`rise`; `start_rise` over the first period, from the
    scenario's start state) and the tolerance: a value is beyond its limit L when it exceeds
    L (1 + rel_tol) + abs_tol. `lagged` (n,): robots whose actuator lags (plant `lag` > 0):
    their rates follow an actuator state the world does not see (the speed loop with a lag is a
    lightly damped oscillator, docs/model.md §10), so their rises are not judged, only their
    pose."""

    H: float
    half_l1: np.ndarray
    v_max: float
    omega1_max: float
    omega2_max: float
    rise: tuple[float, float, float] = DEFAULTS.rise
    start_rise: tuple[float, float, float] = DEFAULTS.start_rise
    rel_tol: float = DEFAULTS.rel_tol
    abs_tol: float = DEFAULTS.abs_tol
    lagged: np.ndarray | None = None

    @staticmethod
    def of(p: FlockParams, plant: Plant, H: float, spec: RefereeSpec = DEFAULTS) -> Bounds:
        """The bounds of a flock (`p`) whose robots move as `plant` (their true lengths), with
        the scenario's [referee] `spec`."""
        half_l1 = true_geometry(p, plant)[:, 0].copy()
        lagged = np.array([rp.lag > 0 for rp in plant.robots], bool)
        return Bounds(H, half_l1, p.v_max, p.omega1_max, p.omega2_max, spec.rise,
                      spec.start_rise, spec.rel_tol, spec.abs_tol,
                      lagged if lagged.any() else None)  # fmt: skip

    def limits(self, first: bool = False) -> np.ndarray:
        """(6,): the bare limit of each quantity over one period (no tolerance); `first`: the
        first period, from the start state."""
        H, (av, a1, a2) = self.H, self.start_rise if first else self.rise
        return np.array([H * self.v_max, H * self.omega2_max, H * self.omega1_max,
                         av * H, a1 * H, a2 * H])  # fmt: skip

    def allowed(self, first: bool = False) -> np.ndarray:
        """(6,), or (n, 6) with lagged robots (their rises: inf): each limit with the tolerance,
        beyond which a motion is implausible."""
        allowed = self.limits(first) * (1.0 + self.rel_tol) + self.abs_tol
        if self.lagged is None:
            return allowed
        out = np.tile(allowed, (len(self.lagged), 1))
        out[self.lagged, 3:] = np.inf
        return out


def hitch(state: np.ndarray, half_l1: np.ndarray) -> np.ndarray:
    """(2, n): the centre of each tractor's rear axle (x and y), where the trailer is hitched; it
    moves with velocity v (cos θ1, sin θ1) (docs/model.md §1), whatever the steering. Computed
    by the kernel (`referee_hitch`, the body the world's compiled tick judges rows with)."""
    s = np.ascontiguousarray(state, dtype=np.float64)
    out = np.empty((2, len(s)))
    _kernel.hitch(s, np.ascontiguousarray(half_l1, dtype=np.float64), out)
    return out


def motion(before: np.ndarray, after: np.ndarray, half_l1: np.ndarray) -> np.ndarray:
    """(n, 6): each robot's motion from row `before` to row `after` ((n, 7) each), in
    `QUANTITIES`. A rise of |x| is |after| − |before| on one side of 0, and |after| where the
    sign changed (it went through 0 on the way). Computed by the kernel (`referee_motion`, the
    world's compiled tick's own); tests/test_referee.py holds it to this definition written in
    numpy."""
    hl = np.ascontiguousarray(half_l1, dtype=np.float64)
    b = np.ascontiguousarray(before, dtype=np.float64)
    return _motion(b, hitch(b, hl), after, hl)[0]


def _motion(
    before: np.ndarray, hb: np.ndarray, after: np.ndarray, half_l1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(`motion`, the hitches of `after`) from `before` and its hitches `hb`, in one pass."""
    n = len(before)
    out, ha = np.empty((n, 6)), np.empty((2, n))
    _kernel.motion(np.ascontiguousarray(before, dtype=np.float64),
                   np.ascontiguousarray(hb, dtype=np.float64),
                   np.ascontiguousarray(after, dtype=np.float64),
                   np.ascontiguousarray(half_l1, dtype=np.float64), ha, out)  # fmt: skip
    return out, ha


def ratios(
    before: np.ndarray, after: np.ndarray, bounds: Bounds, first: bool = False
) -> np.ndarray:
    """(n, 6): each robot's motion over its bare limits (0 where a limit is infinite); `first`:
    over the first period."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = motion(before, after, bounds.half_l1) / bounds.limits(first)
    return np.where(np.isfinite(r), r, 0.0)


@dataclass(frozen=True)
class Implausible:
    """A robot's claimed motion beyond its limit: robot index, quantity (of `QUANTITIES`), the
    value and the limit (tolerance included), in the quantity's unit."""

    robot: int
    quantity: str
    value: float
    limit: float

    @property
    def unit(self) -> str:
        return UNITS[QUANTITIES.index(self.quantity)]

    def describe(self, ids: list[str]) -> str:
        u = self.unit
        return (f"robot {ids[self.robot]}: {self.quantity} of {self.value:.4g} {u} in one period,"
                f" beyond the {self.limit:.4g} {u} its bounds allow")  # fmt: skip

    def as_dict(self, ids: list[str]) -> dict:
        """summary.json's `implausible` entry (plain types)."""
        return {"robot": ids[self.robot], "quantity": self.quantity, "value": self.value,
                "limit": self.limit, "unit": self.unit}  # fmt: skip


def judge(
    before: np.ndarray, after: np.ndarray, bounds: Bounds, first: bool = False
) -> Implausible | None:
    """The first robot (in index order, then `QUANTITIES` order) whose motion from row `before`
    to row `after` is beyond its limit, or None (`first`: the first period, from the start
    state). NaN passes (the stop rules end a non-finite row as `not_finite`)."""
    return _beyond(motion(before, after, bounds.half_l1), bounds.allowed(first))


def _beyond(m: np.ndarray, allowed: np.ndarray) -> Implausible | None:
    """The first entry of the motion `m` (n, 6) beyond `allowed` (6,), or None."""
    beyond = m > allowed
    if not beyond.any():
        return None
    i, q = divmod(int(np.argmax(beyond.ravel())), len(QUANTITIES))
    limit = allowed[i, q] if allowed.ndim == 2 else allowed[q]
    return Implausible(i, QUANTITIES[q], float(m[i, q]), float(limit))


class Referee:
    """The world's judge of complete rows (world/node.py): `take(tick, state)` before the row is
    taken, against the last row it accepted. It keeps the worst ratio of each quantity to its
    bare limit over the rows it accepted (`worst`, summary.json's `referee`)."""

    def __init__(self, bounds: Bounds):
        self.bounds = bounds
        self.allowed = bounds.allowed(), bounds.allowed(first=True)
        with np.errstate(divide="ignore"):
            self.scale = tuple(np.where(np.isfinite(lim), 1.0 / lim, 0.0)
                               for lim in (bounds.limits(), bounds.limits(first=True)))  # fmt: skip
        if bounds.lagged is not None:  # unjudged rises do not count towards the worst ratios
            self.scale = tuple(np.where(bounds.lagged[:, None] & (np.arange(6) >= 3), 0.0, sc)
                               for sc in self.scale)  # fmt: skip
        # (allowed, scale) as (n, 6) contiguous arrays, for a later period and for the first:
        # the world's compiled tick (`world_tick`) judges rows with them
        n = len(bounds.half_l1)
        self.per_robot = tuple(
            tuple(np.ascontiguousarray(np.broadcast_to(a, (n, 6)), dtype=np.float64)
                  for a in (self.allowed[first], self.scale[first]))
            for first in (False, True)
        )  # fmt: skip
        self.before: np.ndarray | None = None  # the last accepted row
        self.hitches: np.ndarray | None = None  # its hitches (2, n)
        self.rows = 0  # rows accepted
        self.worst = np.zeros(len(QUANTITIES))

    def take(self, state: np.ndarray) -> Implausible | None:
        """None (and the row becomes the last accepted one) if every robot's motion to `state`
        is plausible; else the first implausible one (the row is not accepted)."""
        if self.before is None:
            now = hitch(state, self.bounds.half_l1)
        else:
            first = self.rows == 1
            m, now = _motion(self.before, self.hitches, state, self.bounds.half_l1)
            found = _beyond(m, self.allowed[first])
            if found is not None:
                return found
            with np.errstate(invalid="ignore"):
                np.fmax(self.worst, (m * self.scale[first]).max(axis=0), out=self.worst)
        self.accepted(state, now)
        return None

    def accepted(self, state: np.ndarray, hitches: np.ndarray) -> None:
        """What `take` keeps of a row it accepts (also for a row judged plausible by
        `world_tick`, which raised `worst` itself): the row, its hitches (2, n), the count."""
        self.before, self.hitches = state, hitches
        self.rows += 1

    def summary(self) -> dict[str, float]:
        """The worst ratio of each quantity to its bare limit (0 for an unbounded one)."""
        return {q: round(float(r), 4) for q, r in zip(QUANTITIES, self.worst, strict=True)}


class Refusals:
    """How many states of each robot the world refused, by reason, for each tick it has yet to
    complete (for the reason of an `agent_timeout`)."""

    HORIZON = 64  # ticks past the next one that are remembered (free-running runs ahead <= 50)

    def __init__(self) -> None:
        self._counts: dict[tuple[int, int], dict[str, int]] = {}

    def add(self, agent: int, tick: int, reason: str, next_tick: int) -> None:
        if tick < next_tick + self.HORIZON:
            got = self._counts.setdefault((agent, tick), {})
            got[reason] = got.get(reason, 0) + 1

    def forget_before(self, tick: int) -> None:
        """Drop what is known of ticks before `tick` (they are complete)."""
        if self._counts:
            self._counts = {key: c for key, c in self._counts.items() if key[1] >= tick}

    def describe(self, agent: int, tick: int) -> str:
        """E.g. "4 refused as wrong_start"; "" if none was refused."""
        got = self._counts.get((agent, tick))
        if not got:
            return ""
        return " and ".join(f"{c} refused as {reason}" for reason, c in sorted(got.items()))

    def note(self, robots: list[int], tick: int, ids: list[str]) -> str:
        """What was refused of `robots` for `tick`, for a timeout's reason: "" if nothing,
        ": 4 refused as wrong_start" for one robot, ": A2: 1 refused as ...; A3: ..." for more."""
        said = [(ids[i], self.describe(i, tick)) for i in robots]
        said = [(rid, text) for rid, text in said if text]
        if not said:
            return ""
        one = len(robots) == 1
        return ": " + "; ".join(text if one else f"{rid}: {text}" for rid, text in said)
