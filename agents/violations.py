"""Leaving the domain of L, as data: which robots, which bodies, which bound, when, by how much.

`violations(state, p, ids)` lists every barrier of L (model.md §3) that a state breaks, as
`Violation` records; `Clearances` names the fields of `kernel.clearances`' closest approaches.
The place that detects a violation builds the record, and the summary, the sweep and the
recording read its fields: nothing downstream parses text.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..protocol.messages import BARRIER_KINDS, FAULT_KINDS
from .params import FlockParams

BODY_NAMES = ("tractor", "trailer")
DC_NAMES = (
    "|v| < v_max",
    "|omega1| < v_max/|rho_min|",
    "|omega2| < omega2_max",
    "|theta2 - theta1| < theta_max",
)
KINDS = BARRIER_KINDS
CONTROLLER_KINDS = FAULT_KINDS  # a control law that failed (agents/controllers.py), not a barrier
MAX_DETAIL = 200  # characters of a fault's text (the wire's limit for a report's strings)


@dataclass(frozen=True)
class Violation:
    """One broken barrier of L.

    kind: `contact` (two bodies, or a body and an obstacle, overlap), `constraint` (a dynamic
    bound DC_s reached: `constraint` names it) or `not_finite`. `robots` are robot ids (one, or
    the two that touch), `bodies` the body of each ("tractor"/"trailer"), `obstacle` the 1-based
    obstacle number of a robot-obstacle contact. `value` is the barrier's value (FO, MO or DC,
    <= 0 here). `t` is when, `detected_by` "world" or the id of the agent whose integration met it.
    `x`, `y`: where, the midpoint of the touching bodies (a robot's tractor for a constraint).
    A failed control law travels the same way: kind one of CONTROLLER_KINDS, `robots` the robot
    whose law failed, `detail` what happened.
    """

    kind: str
    robots: tuple[str, ...]
    bodies: tuple[str, ...] = ()
    obstacle: int | None = None
    constraint: str = ""
    value: float = math.nan
    t: float = math.nan
    detected_by: str = "world"
    x: float = math.nan
    y: float = math.nan
    detail: str = ""

    @property
    def between_robots(self) -> bool:
        """True for a contact between two robots (which an agent only sees in its prediction)."""
        return self.kind == "contact" and len(self.robots) == 2

    def describe(self) -> str:
        """The violation in words (for logs and the summary's `reason`)."""
        if self.kind in CONTROLLER_KINDS:
            return self.detail or f"robot {self.robots[0]}: {self.kind}"
        if self.kind == "not_finite":
            return f"robot {self.robots[0]}: state is not finite"
        if self.kind == "constraint":
            k = DC_NAMES.index(self.constraint) + 1 if self.constraint in DC_NAMES else "?"
            return f"robot {self.robots[0]}: violates {self.constraint} (DC_{k} <= 0)"
        if self.obstacle is not None:
            return (
                f"robot {self.robots[0]}: {self.bodies[0]} touches obstacle {self.obstacle}"
                " (FO <= 0)"
            )
        a, b = self.robots
        return (
            f"robots {a} and {b}: {self.bodies[0]} of {a} touches {self.bodies[1]} of {b}"
            " (MO <= 0)"
        )

    def at(self, t: float, detected_by: str) -> Violation:
        """The same violation, timed and attributed."""
        return Violation(**{**asdict(self), "t": float(t), "detected_by": detected_by})

    def as_dict(self) -> dict:
        """Plain types only (msgpack and JSON): lists for tuples, None for no obstacle or NaN."""
        d = asdict(self)
        d["robots"], d["bodies"] = list(self.robots), list(self.bodies)
        for key in ("value", "t", "x", "y"):
            if math.isnan(d[key]):
                d[key] = None
        if not d["detail"]:
            del d["detail"]  # absent unless a fault has one: barrier reports as before
        return d

    @staticmethod
    def from_dict(d: dict) -> Violation:
        def num(key: str) -> float:
            v = d.get(key)
            return math.nan if v is None else float(v)

        return Violation(
            kind=str(d["kind"]),
            robots=tuple(str(r) for r in d["robots"]),
            bodies=tuple(str(b) for b in d.get("bodies", ())),
            obstacle=None if d.get("obstacle") is None else int(d["obstacle"]),
            constraint=str(d.get("constraint", "")),
            value=num("value"),
            t=num("t"),
            detected_by=str(d.get("detected_by", "world")),
            x=num("x"),
            y=num("y"),
            detail=str(d.get("detail", "")),
        )


def violations(
    state: np.ndarray, p: FlockParams, ids=None, robot: int | None = None
) -> list[Violation]:
    """Every barrier of the domain of L that `state` breaks; with `robot`, only those that
    involve that robot. Non-finite rows are reported alone (nothing else can be evaluated)."""
    from .lyapunov import body_positions, potentials

    s = np.asarray(state, dtype=np.float64)
    n = s.shape[0]
    ids = list(ids) if ids is not None else [f"A{i + 1}" for i in range(n)]

    def mine(*idx: int) -> bool:
        return robot is None or robot in idx

    out = [
        Violation("not_finite", (ids[i],))
        for i in range(n)
        if mine(i) and not np.isfinite(s[i]).all()
    ]
    if out or not np.isfinite(s).all():
        return out
    pot = potentials(s, p)
    return barrier_violations(pot.FO, pot.MO, pot.DC, body_positions(s, p), ids, robot)


def barrier_violations(
    FO: np.ndarray,
    MO: np.ndarray,
    DC: np.ndarray,
    b: np.ndarray,
    ids,
    robot: int | None = None,
) -> list[Violation]:
    """The records of every barrier value <= 0: FO (n, 2, q), MO (n, 2, n, 2), DC (n, 4) as in
    `lyapunov.Potentials`, body centres b (n, 2, 2); with `robot`, those involving it. The one
    home of the records, whatever geometry gave the barriers (the world's true-geometry check
    passes its own FO and MO)."""
    n, q = FO.shape[0], FO.shape[2]
    out: list[Violation] = []

    def mine(*idx: int) -> bool:
        return robot is None or robot in idx

    def mid(*pairs: tuple[int, int]) -> tuple[float, float]:
        x, y = np.mean([b[i, m] for i, m in pairs], axis=0)
        return float(x), float(y)

    for i in range(n):
        for m in range(2):
            for lo in range(q):
                if mine(i) and FO[i, m, lo] <= 0:
                    out.append(
                        Violation(
                            "contact", (ids[i],), (BODY_NAMES[m],), lo + 1, "",
                            float(FO[i, m, lo]), *(math.nan, "world"), *mid((i, m)),
                        )
                    )  # fmt: skip
        for j in range(i + 1, n):
            for m in range(2):
                for u in range(2):
                    if mine(i, j) and MO[i, m, j, u] <= 0:
                        out.append(
                            Violation(
                                "contact", (ids[i], ids[j]), (BODY_NAMES[m], BODY_NAMES[u]),
                                None, "", float(MO[i, m, j, u]), *(math.nan, "world"),
                                *mid((i, m), (j, u)),
                            )
                        )  # fmt: skip
        for k in range(4):
            if mine(i) and DC[i, k] <= 0:
                out.append(
                    Violation("constraint", (ids[i],), (), None, DC_NAMES[k], float(DC[i, k]),
                              math.nan, "world", *mid((i, 0)))
                )  # fmt: skip
    return out


def true_violations(
    state: np.ndarray, p: FlockParams, geometry: np.ndarray, ids=None
) -> list[Violation]:
    """`violations` with the contacts in each robot's true geometry (`plant.true_geometry`:
    per robot L1/2, h, r1, r2; model.md §9), the dynamic constraints nominal; non-finite rows
    are reported alone, as there. The world's check and the scenario's start-state check."""
    from .lyapunov import bodies_at, contact_barriers, potentials

    s = np.asarray(state, dtype=np.float64)
    ids = list(ids) if ids is not None else [f"A{i + 1}" for i in range(s.shape[0])]
    if not np.isfinite(s).all():
        return violations(s, p, ids)
    g = np.asarray(geometry, dtype=np.float64)
    b = bodies_at(s, g[:, 0], g[:, 1])
    FO, MO = contact_barriers(b, g[:, 2:4], p.obstacles)
    return barrier_violations(FO, MO, potentials(s, p).DC, b, ids)


@dataclass(frozen=True)
class Clearances:
    """Closest approaches at one state (the fields of `kernel.clearances`' 12 numbers).

    obstacle: min distance minus radii between a body and an obstacle, with its robot, body and
    obstacle (0-based indices, -1 where there is none); robot: the same between two robots'
    bodies; dynamic: min over robots and bounds of 1 - x²/bound², with its robot and bound.
    """

    obstacle: float
    obstacle_robot: int
    obstacle_body: int
    obstacle_index: int
    robot: float
    robot_i: int
    body_i: int
    robot_j: int
    body_j: int
    dynamic: float
    dynamic_robot: int
    dynamic_bound: int

    @staticmethod
    def from_array(a: np.ndarray) -> Clearances:
        v = [float(x) for x in a]
        return Clearances(v[0], *map(int, v[1:4]), v[4], *map(int, v[5:9]), v[9],
                          int(v[10]), int(v[11]))  # fmt: skip

    @property
    def inside(self) -> bool:
        """True when the state is strictly inside every barrier of L."""
        return self.obstacle > 0 and self.robot > 0 and self.dynamic > 0


def agent_violations(
    bad_state: np.ndarray, p: FlockParams, ids, me: int, t: float
) -> list[Violation]:
    """What agent `me` reports when its own integration left the domain of L at time `t`: the
    violations that involve its robot, timed and attributed to it."""
    return [v.at(t, ids[me]) for v in violations(bad_state, p, ids, robot=me)]
