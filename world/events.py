"""Formation metrics of a run and the split/rejoin events they define.

Everything here is a pure function of the flock's states (vectorized over any leading axes), so
the recorder (tick by tick), the plots (whole trajectory) and tests all agree.

The split/rejoin rule
---------------------
The *formation distortion* at a tick is how far the followers are from the formation's shape,
ignoring where the formation is: with g_i = (x_1 - a_i, y_1 - b_i) the ghost target of follower
i and e_i = p_i - g_i its error, the followers' common lag behind the leader is the mean error
ē over the followers, and

    distortion = max over followers i of |e_i - ē|.

The common lag is removed because with the paper's gains every follower trails its ghost target by
several metres whenever the leader moves fast, without the shape changing. The distortion is
0 for a rigid translation of the formation and grows when robots leave their places, e.g. to
squeeze between two obstacles or to pass one on different sides.

A hysteresis state machine turns it into events (thresholds default to the tractor's protective
radius r1, `hold` seconds of persistence filter out brief excursions):

- ``formed``: the first time the distortion stays below ``rejoin_at`` (r1/2) for ``hold`` seconds
  ("desired formation achieved").
- ``split``: after that, the distortion stays above ``split_at`` (r1) for ``hold`` seconds while
  some robot body is within ``near`` (4 r1) clearance of an obstacle.
- ``rejoin``: after a split, the distortion stays below ``rejoin_at`` again for ``hold`` seconds.

Each event is reported at the first tick of the window that confirmed it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..agents.lyapunov import body_positions as bodies
from ..agents.lyapunov import targets
from ..agents.params import FlockParams, X, Y

FORMED, SPLIT, REJOIN = "formed", "split", "rejoin"


def ghost_targets(state: np.ndarray, p: FlockParams) -> np.ndarray:
    """(..., n, 2): the leader's fixed target (row 0) and every follower's ghost target."""
    return targets(np.asarray(state, dtype=np.float64)[..., X : Y + 1], p)


def target_errors(
    state: np.ndarray, p: FlockParams, ghosts: np.ndarray | None = None
) -> np.ndarray:
    """(..., n, 2): each tractor minus its target (the leader's fixed one, the followers' ghost
    targets); `ghosts` are `ghost_targets(state, p)` when the caller has them already."""
    s = np.asarray(state, dtype=np.float64)
    return s[..., X : Y + 1] - (ghost_targets(s, p) if ghosts is None else ghosts)


def robot_errors(state: np.ndarray, p: FlockParams, ghosts: np.ndarray | None = None) -> np.ndarray:
    """(..., n): each tractor's distance from its target (row 0: the leader's)."""
    e = target_errors(state, p, ghosts)
    return np.sqrt((e * e).sum(axis=-1))


def formation_error(
    state: np.ndarray, p: FlockParams, ghosts: np.ndarray | None = None
) -> np.ndarray:
    """(..., n - 1): distance of each follower's tractor from its ghost target."""
    return robot_errors(state, p, ghosts)[..., 1:]


def distortion(state: np.ndarray, p: FlockParams, ghosts: np.ndarray | None = None) -> np.ndarray:
    """(...): max over followers of |e_i - mean error| (see the module docstring); 0 if n < 2."""
    s = np.asarray(state, dtype=np.float64)
    if s.shape[-2] < 2:
        return np.zeros(s.shape[:-2])
    e = target_errors(s, p, ghosts)[..., 1:, :]
    e = e - e.mean(axis=-2, keepdims=True)
    return np.sqrt((e * e).sum(axis=-1)).max(axis=-1)


def clearances(
    state: np.ndarray, p: FlockParams, body: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(min robot-obstacle clearance, min robot-robot clearance), each (...); +inf if none.

    Clearance is distance between centres minus both protective radii (obstacle: its radius),
    the same quantity as `kernel.clearances`, for a whole batch of states at once. `body`: the
    body centres (..., n, 2, 2) if the caller has them (`bodies(state, p)`).

    Every pair of bodies of one kind (an obstacle, or a robot body u, against robot body m)
    subtracts the same radii, and sqrt and subtraction are monotonic in floating point, so the
    least clearance of a kind is that of its least squared distance: one sqrt per kind.
    """
    b = bodies(state, p) if body is None else body
    lead, n = b.shape[:-3], b.shape[-3]
    r = np.asarray(p.radii, dtype=np.float64)
    obst = np.asarray(p.obstacles, dtype=np.float64).reshape(-1, 3)
    c_obst, c_robot = np.full(lead, np.inf), np.full(lead, np.inf)
    x, y = b[..., 0], b[..., 1]  # (..., n, 2): body m of robot i
    if n:
        for ox, oy, orad in obst:
            dx, dy = x - ox, y - oy
            d2 = (dx * dx + dy * dy).min(axis=-2)  # (..., 2)
            for m in range(2):
                c_obst = np.minimum(c_obst, np.sqrt(d2[..., m]) - orad - r[m])
    iu, ju = np.triu_indices(n, k=1)  # robots i < j
    if iu.size:
        for m in range(2):
            for u in range(2):
                dx, dy = x[..., iu, m] - x[..., ju, u], y[..., iu, m] - y[..., ju, u]
                d2 = (dx * dx + dy * dy).min(axis=-1)
                c_robot = np.minimum(c_robot, np.sqrt(d2) - r[m] - r[u])
    return c_obst, c_robot


@dataclass
class SplitRejoinTracker:
    """The split/rejoin state machine of the module docstring, fed a batch of ticks at a time."""

    params: FlockParams
    H: float
    split_at: float | None = None
    rejoin_at: float | None = None
    hold: float = 2.0
    near: float | None = None
    phase: str = field(default="forming", init=False)
    _run: int = field(default=0, init=False)
    _start: tuple[int, float] = field(default=(0, 0.0), init=False)

    def __post_init__(self) -> None:
        r1 = self.params.radii[0]
        self.split_at = r1 if self.split_at is None else self.split_at
        self.rejoin_at = r1 / 2 if self.rejoin_at is None else self.rejoin_at
        self.near = 4 * r1 if self.near is None else self.near
        self.hold_ticks = max(1, math.ceil(self.hold / self.H - 1e-9))

    def update(self, ticks: np.ndarray, states: np.ndarray) -> list[tuple[int, str]]:
        """Feed ticks (B,) with states (B, n, 7); return the events confirmed in this batch."""
        return [(k, kind) for k, kind, _ in self.update_timed(ticks, states)]

    def update_timed(
        self, ticks: np.ndarray, states: np.ndarray, times: np.ndarray | None = None
    ) -> list[tuple[int, str, float]]:
        """Like `update`, with the time of each event's tick: [(tick, kind, time)]."""
        t = np.asarray(ticks, dtype=np.float64) if times is None else times
        return self.feed(
            ticks, t, distortion(states, self.params), clearances(states, self.params)[0]
        )

    def feed(
        self, ticks: np.ndarray, times: np.ndarray, dist: np.ndarray, obstacle_clearance: np.ndarray
    ) -> list[tuple[int, str, float]]:
        """`update_timed` on precomputed `distortion` and robot-obstacle `clearances`."""
        near = (np.asarray(obstacle_clearance) < self.near).tolist()
        out: list[tuple[int, str, float]] = []
        rows = zip(
            np.asarray(ticks).tolist(),
            np.asarray(times, dtype=np.float64).tolist(),
            np.asarray(dist).tolist(),
            near,
            strict=True,
        )
        for k, tk, d, close in rows:
            if self.phase == SPLIT or self.phase == "forming":
                hit = d < self.rejoin_at
            else:
                hit = d > self.split_at and close
            if not hit:
                self._run = 0
                continue
            if self._run == 0:
                self._start = (int(k), float(tk))
            self._run += 1
            if self._run >= self.hold_ticks:
                kind = {"forming": FORMED, FORMED: SPLIT, REJOIN: SPLIT, SPLIT: REJOIN}[self.phase]
                out.append((self._start[0], kind, self._start[1]))
                self.phase = kind
                self._run = 0
        return out


def detect_split_rejoin(
    t: np.ndarray,
    state: np.ndarray,
    params: FlockParams,
    *,
    split_at: float | None = None,
    rejoin_at: float | None = None,
    hold: float = 2.0,
    near: float | None = None,
) -> list[tuple[int, str]]:
    """Events [(tick index, "formed" | "split" | "rejoin")] of a trajectory (module docstring).

    `t` (K,) times, `state` (K, n, 7); thresholds in metres, `hold` in seconds.
    """
    t = np.asarray(t, dtype=np.float64)
    H = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    tracker = SplitRejoinTracker(
        params, H, split_at=split_at, rejoin_at=rejoin_at, hold=hold, near=near
    )
    return tracker.update(np.arange(t.size), np.asarray(state))
