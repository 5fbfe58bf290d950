"""Scenario families: random scenarios, valid by construction, any one reproducible on its own.

`generate_one(family, seed, index, **knobs)` is scenario number `index` of (family, knobs, seed),
drawn from its own `np.random.Generator(PCG64(SeedSequence([seed, code, index])))`, so a study
can make scenario j without the others; `generate(family, n, seed, **knobs)` is the first n.
Every family copies the robot, limits, gains, time step and comm settings of the built-in
arrowhead and places robots and discs on grids whose spacing leaves, by arithmetic rather than
by rejection, a body clearance of at least START_MARGIN at the start and FINAL_MARGIN between
the final bodies (see `problems`); the result then passes the scenario validator (`from_dict`).
docs/scenarios.md ("Generated families") documents the families and their knobs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from ..agents.lyapunov import body_positions
from .format import Scenario, ScenarioError, from_dict, load, to_dict

START_MARGIN = 0.2  # m: least body clearance at the start (robot-robot and robot-disc)
FINAL_MARGIN = 0.5  # m: least clearance between final bodies, and from a disc to one
EDGE = 1.0  # m: free space between the start footprint, the disc field and the final footprint
SIDE = 3.0  # m: how far the disc field reaches sideways beyond the formation's bodies
DIGITS = 4  # decimals of every generated number (readable TOML; margins dwarf the rounding)


class GeneratorError(ScenarioError):
    """An unknown family or knob, a knob out of range, or knobs that cannot fit together."""


@dataclass(frozen=True)
class Knob:
    """One setting of a family: its default, its valid range (or choices) and its meaning."""

    name: str
    default: Any
    low: float | None = None
    high: float | None = None
    meaning: str = ""
    integer: bool = False
    choices: tuple[str, ...] = ()
    auto: str = ""  # what the default None means ("" : None is not allowed)

    @property
    def range_text(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        if self.low == self.high:
            return f"{self.low:g} (fixed)"
        return f"[{self.low:g}, {self.high:g}]" + (" or auto" if self.auto else "")

    @property
    def default_text(self) -> str:
        return "auto" if self.default is None else f"{self.default:g}" if not self.choices else (
            self.default
        )

    def check(self, family: str, value: Any) -> Any:
        """The value, checked (and converted from text, as the CLI gives it)."""
        where = f"{family}: knob '{self.name}'"
        if value is None or (isinstance(value, str) and value == "auto" and self.auto):
            if self.auto:
                return None
            raise GeneratorError(f"{where} must be in {self.range_text}, got None")
        if self.choices:
            if value not in self.choices:
                raise GeneratorError(f"{where} must be one of {self.range_text}, got {value!r}")
            return value
        if isinstance(value, str):
            try:
                value = int(value) if self.integer else float(value)
            except ValueError:
                kind = "an integer" if self.integer else "a number"
                raise GeneratorError(f"{where} must be {kind}, got {value!r}") from None
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise GeneratorError(f"{where} must be a number, got {value!r}")
        if self.integer and value != int(value):
            raise GeneratorError(f"{where} must be an integer, got {value!r}")
        if not (math.isfinite(value) and self.low <= value <= self.high):
            within = "be" if self.low == self.high else "be in"
            raise GeneratorError(f"{where} must {within} {self.range_text}, got {value!r}")
        return int(value) if self.integer else float(value)


@dataclass(frozen=True)
class Family:
    name: str
    code: int  # the second word of the seed sequence: families draw independent streams
    description: str
    knobs: tuple[Knob, ...]
    build: Callable[[Family, np.random.Generator, dict[str, Any]], dict[str, Any]]

    def resolve(self, knobs: dict[str, Any]) -> dict[str, Any]:
        """Every knob's value, the given ones checked, the others their defaults."""
        names = [k.name for k in self.knobs]
        for key in knobs:
            if key not in names:
                raise GeneratorError(
                    f"{self.name}: unknown knob {key!r}; valid: {', '.join(names)}"
                )
        return {k.name: k.check(self.name, knobs.get(k.name, k.default)) for k in self.knobs}


# ---------------------------------------------------------------- geometry shared by families


@lru_cache(maxsize=1)
def _base() -> dict[str, Any]:
    """The built-in arrowhead as a dict: its robot, limits, gains, run and comm sections."""
    return to_dict(load("arrowhead"))


@lru_cache(maxsize=1)
def _dims() -> tuple[float, float, float]:
    """(r1, r2, reach): protective radii and tractor-to-trailer-centre distance L1/2 + h."""
    p = load("arrowhead").flock_params()
    r1, r2 = p.radii
    return r1, r2, p.L1 / 2 + p.h


def _num(x: float) -> float:
    return round(float(x), DIGITS) + 0.0  # + 0.0: no -0.0 in the TOML


def _slot_room(spacing: float, row_spacing: float) -> float:
    """Least body clearance between two robots of one heading in different cells of a grid
    (`spacing` sideways, `row_spacing` along the heading): r1 >= r2, so side by side it is
    spacing - 2 r1, one behind the other row_spacing - reach - r1 - r2 (front trailer, back
    tractor)."""
    r1, r2, reach = _dims()
    return min(spacing - 2 * r1, row_spacing - reach - r1 - r2)


def _start_drift(start_jitter: float, heading_jitter: float) -> float:
    """Largest distance a body's centre moves from its slot at the start: position jitter up to
    `start_jitter` on each axis, both headings up to `heading_jitter` off (the trailer centre
    swings by at most reach * heading_jitter)."""
    return math.sqrt(2) * start_jitter + _dims()[2] * heading_jitter


def _need_room(family: str, room: float, need: float, what: str) -> None:
    if room < need:
        raise GeneratorError(
            f"{family}: {what} leave a body clearance of {room:.3f} m, below the {need} m needed"
        )


def _frame(psi: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors along the travel direction psi and to its left."""
    return np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])


def _world(p: np.ndarray, origin: np.ndarray, psi: float) -> np.ndarray:
    """Points (k, 2) of (along, left) coordinates in the frame at `origin` heading psi."""
    u, n = _frame(psi)
    return origin + p[:, :1] * u + p[:, 1:2] * n


def _disc_grid(x0: float, x1: float, lane: float, reach: float, r_max: float, gap: float,
               rows: int = 1) -> tuple[float, int, int]:
    """(cell, nx, ny) of the disc field along [x0, x1]: squares of side 2 r_max + gap, nx along
    and ny (at least `rows`) on either side of the leader's lane, reaching at least `reach`
    sideways; a disc's surface stays gap/2 inside its cell, so its inner edge is lane - gap/2."""
    cell = 2 * r_max + gap
    nx = max(0, int((x1 - x0) // cell))
    ny = max(rows, math.ceil((reach - (lane - gap / 2)) / cell))
    return cell, nx, ny


def _disc_field(
    rng: np.random.Generator,
    family: str,
    count: int,
    x0: float,
    grid: tuple[float, int, int],
    lane: float,
    r_min: float,
    r_max: float,
    gap: float,
) -> np.ndarray:
    """`count` discs (k, 3: along, left, radius) in the field of `grid` (`_disc_grid`) from
    along = x0, every surface at least `lane` from the leader's track (left = 0) and at least
    `gap` from every other disc: one disc in each of `count` distinct cells, drawn without
    replacement, anywhere in its cell with gap/2 to spare, so no two come closer than `gap`
    (or 2 lane across the lane)."""
    cell, nx, ny = grid
    cells = 2 * nx * ny
    if count > cells:
        raise GeneratorError(
            f"{family}: {count} discs do not fit into the field (at most {cells} with"
            f" radius_max {r_max:g} and gap {gap:g}); fewer discs, smaller radii or a longer"
            " distance"
        )
    if count == 0:
        return np.zeros((0, 3))
    lo = lane - gap / 2
    pick = rng.choice(cells, size=count, replace=False)
    side, rest = np.divmod(pick, nx * ny)
    ix, iy = np.divmod(rest, ny)
    r = rng.uniform(r_min, r_max, size=count)
    slack = cell - 2 * (r + gap / 2)  # >= 0: room of the disc's centre inside its cell
    along = x0 + ix * cell + gap / 2 + r + rng.uniform(0, 1, count) * slack
    left = lo + iy * cell + gap / 2 + r + rng.uniform(0, 1, count) * slack
    left = np.where(side == 1, -left, left)
    return np.column_stack([along, left, r])


def _rows(n: int, row_width: int, spacing: float, row_spacing: float) -> np.ndarray:
    """(n, 2) slots (back, left) of the leader and n - 1 followers in rows of `row_width`
    behind it, each row centred on the leader's track; row 0 is the leader alone."""
    slots = [(0.0, 0.0)]
    rest = n - 1
    row = 1
    while rest > 0:
        k = min(row_width, rest)
        for j in range(k):
            slots.append((row * row_spacing, (j - (k - 1) / 2) * spacing))
        rest -= k
        row += 1
    return np.array(slots)


def _scenario(
    family: Family,
    seed: int,
    index: int,
    knobs: dict[str, Any],
    *,
    psi: float,
    leader: np.ndarray,
    target: np.ndarray,
    slots: np.ndarray,
    start_xy: np.ndarray,
    start_heading: np.ndarray,
    discs: np.ndarray,
    t_max: float,
    notes: str = "",
) -> dict[str, Any]:
    """The scenario dict: the arrowhead's robot, limits, gains and comm; `slots` (n, 2) (back,
    left) give the offsets; start positions (n, 2) and headings (n, 2) in the world frame."""
    base = _base()
    u, nrm = _frame(psi)
    offsets = slots[1:, :1] * u - slots[1:, 1:2] * nrm  # ghost = x_1 - (a, b)
    n = len(slots)
    robots = []
    for i in range(n):
        v = 0.5 if i == 0 else 0.9  # the built-ins' start speeds
        robots.append(
            {
                "id": f"A{i + 1}",
                "start": {
                    "x": _num(start_xy[i, 0]),
                    "y": _num(start_xy[i, 1]),
                    "theta1": _num(start_heading[i, 0]),
                    "theta2": _num(start_heading[i, 1]),
                    "v": v,
                    "omega1": "pi/360",
                    "omega2": "pi/360",
                },
            }
        )
    settings = " ".join(
        f"{k}={'auto' if v is None else v}" for k, v in knobs.items() if k not in ("t_max",)
    )
    return {
        "name": f"{family.name}-s{seed}-{index:04d}",
        "description": f"generated: family {family.name}, seed {seed}, index {index};"
        f" knobs {settings} t_max={t_max:g}" + (f"; {notes}" if notes else ""),
        "robot": dict(base["robot"]),
        "limits": dict(base["limits"]),
        "gains": dict(base["gains"]),
        "target": {
            "x": _num(target[0]),
            "y": _num(target[1]),
            "radius": base["target"]["radius"],
            "theta1": _num(psi),
            "theta2": _num(psi),
        },
        "formation": {"offsets": [[_num(a), _num(b)] for a, b in offsets]},
        "robots": robots,
        "obstacles": [
            {"x": _num(x), "y": _num(y), "radius": _num(r)} for x, y, r in discs
        ],
        "run": {"dt": base["run"]["dt"], "H": base["run"]["H"], "t_max": float(t_max)},
        "comm": {k: v for k, v in base["comm"].items() if k != "links"},
    }


def _jittered_start(
    rng: np.random.Generator, slots: np.ndarray, leader: np.ndarray, psi: float,
    start_jitter: float, heading_jitter: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Start positions: each robot at its slot behind `leader`, moved up to `start_jitter` on
    each axis; headings psi + up to `heading_jitter` (theta1 and theta2 drawn apart)."""
    n = len(slots)
    pos = _world(slots * [-1.0, 1.0], leader, psi)
    pos = pos + rng.uniform(-1, 1, (n, 2)) * start_jitter
    heading = psi + rng.uniform(-1, 1, (n, 2)) * heading_jitter
    return pos, heading


def _extent(slots: np.ndarray, drift: float) -> tuple[float, float]:
    """(back, side): how far the bodies of a formation at its slots reach behind the leader's
    tractor and sideways from its track, each body moved by up to `drift`."""
    r1, r2, reach = _dims()
    back = float(slots[:, 0].max()) + reach + r2 + drift
    side = float(np.abs(slots[:, 1]).max()) + r1 + drift
    return back, side


# ---------------------------------------------------------------- discs


def _build_discs(family: Family, rng: np.random.Generator, k: dict[str, Any]) -> dict[str, Any]:
    if k["radius_min"] > k["radius_max"]:
        raise GeneratorError(
            f"discs: knob 'radius_min' ({k['radius_min']:g}) must not exceed 'radius_max'"
            f" ({k['radius_max']:g})"
        )
    r1, _, _ = _dims()
    slots = _rows(k["robots"], k["row_width"], k["spacing"], k["row_spacing"])
    drift = _start_drift(k["start_jitter"], 0.0)
    room = _slot_room(k["spacing"], k["row_spacing"])
    _need_room("discs", room, FINAL_MARGIN, "'spacing' and 'row_spacing'")
    _need_room("discs", room - 2 * drift, START_MARGIN, "'spacing', 'row_spacing', 'start_jitter'")
    _, side = _extent(slots, drift)
    front = r1 + drift + EDGE  # the field begins here, ahead of the leader's start
    rear, _ = _extent(slots, 0.0)
    distance = k["distance"]
    if distance is None:
        distance = round(front + k["field"] + rear + EDGE, 1)
    x1 = distance - rear - EDGE  # the field ends here, before the final footprint
    shortest = front + rear + EDGE + (2 * k["radius_max"] + k["gap"] if k["density"] else 0.0)
    if distance < shortest:
        raise GeneratorError(
            f"discs: knob 'distance' = {distance:g} m leaves no disc field for {k['robots']}"
            f" robots: it needs at least {shortest:.1f}"
        )
    cell = 2 * k["radius_max"] + k["gap"]
    most = 1000.0 / cell**2  # one disc per cell
    if k["density"] > most:
        raise GeneratorError(
            f"discs: knob 'density' = {k['density']:g} needs discs closer than 'gap': at most"
            f" {most:.2f} per 1000 m2 with radius_max {k['radius_max']:g} and gap {k['gap']:g}"
        )
    grid = _disc_grid(front, x1, k["lane"], side + SIDE, k["radius_max"], k["gap"])
    cells = 2 * grid[1] * grid[2]
    area = cells * cell**2
    count = int(rng.binomial(cells, k["density"] / most)) if cells else 0
    discs = _disc_field(
        rng, "discs", count, front, grid, k["lane"], k["radius_min"], k["radius_max"], k["gap"]
    )
    psi = 0.0
    leader = np.zeros(2)
    pos, heading = _jittered_start(rng, slots, leader, psi, k["start_jitter"], 0.0)
    return dict(
        psi=psi,
        leader=leader,
        target=np.array([distance, 0.0]),
        slots=slots,
        start_xy=pos,
        start_heading=heading,
        discs=discs,
        t_max=k["t_max"],
        notes=f"distance {distance:g} m, {count} disc(s) in {cells} cells, {area:.0f} m2",
    )


# ---------------------------------------------------------------- shapes


def _shape_slots(rng: np.random.Generator, n: int, fill: float) -> np.ndarray:
    """(n, 2) grid cells (row, column) of the leader (0, 0) and n - 1 followers: a random
    subset of a grid of rows 0.. behind the leader and columns -m..m, sized so that the
    followers fill about `fill` of it; its width is drawn among the odd column counts that
    keep it neither much longer nor much wider than square."""
    need = math.ceil((n - 1) / fill) + 1
    widths = [
        c for c in range(1, need + 1, 2)
        if math.ceil(need / c) <= c + 2 and c <= 2 * math.ceil(need / c) + 1
    ]
    cols = int(widths[int(rng.integers(len(widths)))])
    m = cols // 2
    rows = math.ceil(need / cols)
    cells = [(r, c) for r in range(rows) for c in range(-m, m + 1) if (r, c) != (0, 0)]
    pick = rng.choice(len(cells), size=n - 1, replace=False)
    return np.array([(0, 0)] + [cells[j] for j in sorted(pick)], dtype=np.float64)


def _build_shapes(family: Family, rng: np.random.Generator, k: dict[str, Any]) -> dict[str, Any]:
    drift = _start_drift(k["start_jitter"], k["heading_jitter"])
    room = _slot_room(k["spacing"], k["row_spacing"]) - 2 * math.sqrt(2) * k["shape_jitter"]
    _need_room("shapes", room, FINAL_MARGIN, "'spacing', 'row_spacing' and 'shape_jitter'")
    _need_room(
        "shapes",
        room - 2 * drift,
        START_MARGIN,
        "'spacing', 'row_spacing', 'shape_jitter', 'start_jitter' and 'heading_jitter'",
    )
    cells = _shape_slots(rng, k["robots"], k["fill"])
    slots = cells * [k["row_spacing"], k["spacing"]]
    slots[1:] += rng.uniform(-1, 1, (len(slots) - 1, 2)) * k["shape_jitter"]
    slots[:, 0] = np.maximum(slots[:, 0], 0.0)  # nobody's ghost target ahead of the leader
    r1, _, _ = _dims()
    psi = float(rng.uniform(-math.pi, math.pi))
    leader = np.zeros(2)
    _, side = _extent(slots, drift)
    rear, _ = _extent(slots, 0.0)
    front = r1 + drift + EDGE
    gap = 2 * r1 + 1.0
    distance = k["distance"]
    if distance is None:
        distance = round(front + k["field"] + rear + EDGE, 1)
    x1 = distance - rear - EDGE
    count = k["obstacles"]
    shortest = front + rear + EDGE + (2 * k["radius_max"] + gap if count else 0.0)
    if distance < shortest:
        raise GeneratorError(
            f"shapes: knob 'distance' = {distance:g} m is too short for this formation"
            f" ({k['robots']} robots drawn {int(cells[:, 0].max()) + 1} rows deep): it needs at"
            f" least {shortest:.1f}; use auto"
        )
    grid = _disc_grid(front, x1, k["lane"], side + SIDE, k["radius_max"], gap, rows=2)
    discs = _disc_field(rng, "shapes", count, front, grid, k["lane"], 1.0, k["radius_max"], gap)
    if len(discs):
        discs[:, :2] = _world(discs[:, :2], leader, psi)
    pos, heading = _jittered_start(rng, slots, leader, psi, k["start_jitter"], k["heading_jitter"])
    u, _ = _frame(psi)
    return dict(
        psi=psi,
        leader=leader,
        target=leader + distance * u,
        slots=slots,
        start_xy=pos,
        start_heading=heading,
        discs=discs,
        t_max=k["t_max"],
        notes=f"distance {distance:g} m, heading {math.degrees(psi):.1f} deg",
    )


# ---------------------------------------------------------------- paper

PAPER = ("arrowhead", "double_platoon", "line", "column")


def _clearance_pairs(bodies: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(n,) each robot's least body clearance to every other robot's bodies (bodies (n, 2, 2))."""
    n = len(bodies)
    d = np.linalg.norm(bodies[:, :, None, None, :] - bodies[None, None, :, :, :], axis=-1)
    c = d - radii[None, :, None, None] - radii[None, None, None, :]
    c[np.arange(n), :, np.arange(n), :] = np.inf
    return c.min(axis=(1, 2, 3))


def _build_paper(family: Family, rng: np.random.Generator, k: dict[str, Any]) -> dict[str, Any]:
    """A paper formation with each robot's start and each disc moved by up to the jitters, every
    move scaled down where the room is less: a robot (disc) moves at most half its least
    clearance less the margin, so two moved things keep the margin between them."""
    name = k["formation"] if k["formation"] != "any" else PAPER[int(rng.integers(len(PAPER)))]
    sc = load(name)
    p = sc.flock_params()
    r1, r2, _ = _dims()
    radii = np.array([r1, r2])
    s0 = sc.start_state()
    n = sc.n
    start = body_positions(s0, p)  # (n, 2, 2)
    goal = np.array([sc.target.x, sc.target.y]) - p.offsets
    goal[0] = (sc.target.x, sc.target.y)
    fin = np.zeros((n, 7))
    fin[:, :2], fin[:, 2:4] = goal, p.headings
    final = body_positions(fin, p)
    obst = np.array([[o.x, o.y, o.radius] for o in sc.obstacles]).reshape(-1, 3)
    # robot -> disc and disc -> disc clearances of the built-in
    rd = np.linalg.norm(start[:, :, None, :] - obst[None, None, :, :2], axis=-1)
    rd = rd - radii[None, :, None] - obst[None, None, :, 2]  # (n, 2, q)
    fd = np.linalg.norm(final[:, :, None, :] - obst[None, None, :, :2], axis=-1)
    fd = fd - radii[None, :, None] - obst[None, None, :, 2]
    dd = np.linalg.norm(obst[:, None, :2] - obst[None, :, :2], axis=-1)
    dd = dd - obst[:, None, 2] - obst[None, :, 2]
    np.fill_diagonal(dd, np.inf)
    robot_room = np.minimum(_clearance_pairs(start, radii), rd.min(axis=(1, 2), initial=np.inf))
    # how far each disc may move: half its room to the (moving) start bodies and the other
    # (moving) discs, all of its room to the final bodies (which stay), less the margins
    disc_budget = np.minimum.reduce(
        [
            (rd.min(axis=(0, 1), initial=np.inf) - START_MARGIN) / 2,
            (fd.min(axis=(0, 1), initial=np.inf) - FINAL_MARGIN),
            dd.min(axis=1, initial=np.inf) / 2,
        ]
    )
    # robots: position up to start_jitter per axis, headings up to start_jitter / 10 rad
    sj, hj = k["start_jitter"], k["start_jitter"] / 10.0
    nominal = _start_drift(sj, hj)
    scale = np.clip((robot_room - START_MARGIN) / 2 / nominal, 0, 1) if nominal else np.zeros(n)
    st = s0.copy()
    st[:, :2] += rng.uniform(-1, 1, (n, 2)) * sj * scale[:, None]
    dh = rng.uniform(-1, 1, (n, 2)) * hj * scale[:, None]
    st[:, 2:4] += dh
    # discs: centre up to obstacle_jitter per axis, radius up to obstacle_jitter / 2 either way
    oj = k["obstacle_jitter"]
    nominal_o = (math.sqrt(2) + 0.5) * oj
    oscale = np.clip(disc_budget / nominal_o, 0, 1) if oj else np.zeros(len(obst))
    q = len(obst)
    ob = obst.copy()
    ob[:, :2] += rng.uniform(-1, 1, (q, 2)) * oj * oscale[:, None]
    ob[:, 2] += rng.uniform(-1, 1, q) * oj / 2 * oscale
    base = _base()
    data = to_dict(sc)
    data["robots"] = [
        {
            "id": r.id,
            "headings": list(r.headings),
            "start": {
                "x": _num(st[i, 0]),
                "y": _num(st[i, 1]),
                "theta1": _num(st[i, 2]),
                "theta2": _num(st[i, 3]),
                "v": s0[i, 4],
                "omega1": s0[i, 5],
                "omega2": s0[i, 6],
            },
        }
        for i, r in enumerate(sc.robots)
    ]
    data["obstacles"] = [{"x": _num(x), "y": _num(y), "radius": _num(r)} for x, y, r in ob]
    data["run"] = {"dt": base["run"]["dt"], "H": base["run"]["H"], "t_max": float(k["t_max"])}
    return {"data": data, "formation": name}


# ---------------------------------------------------------------- the families

_ROBOTS = Knob("robots", 4, 2, 32, "number of robots (the leader and its followers)", integer=True)
_T_MAX = "end time of the run, s"

FAMILIES: dict[str, Family] = {}


def _family(name: str, code: int, description: str, knobs: tuple[Knob, ...], build) -> None:
    FAMILIES[name] = Family(name, code, description, knobs, build)


_family(
    "discs",
    1,
    "rows of robots travel +x through a random field of discs off the leader's lane",
    (
        _ROBOTS,
        Knob(
            "density", 10.0, 0.0, 60.0,
            "mean discs per 1000 m2 of the field between start and target (at most"
            " 1000 / (2 radius_max + gap)^2: one per cell)",
        ),
        Knob("radius_min", 0.8, 0.3, 4.0, "smallest disc radius, m"),
        Knob("radius_max", 1.8, 0.3, 4.0, "largest disc radius, m"),
        Knob("gap", 3.72, 2.72, 10.0, "least gap between two discs, m (2 r1 = 2.72 lets one pass)"),
        Knob("lane", 3.0, 1.5, 10.0, "clear half-width around the leader's straight track, m"),
        Knob(
            "distance", None, 10.0, 1000.0, "leader start to target, m",
            auto="the field length plus the formation's start and final footprints",
        ),
        Knob("field", 12.0, 5.0, 500.0, "length of the disc field when distance is auto, m"),
        Knob("row_width", 3, 1, 6, "robots per row behind the leader", integer=True),
        Knob("spacing", 5.0, 3.3, 20.0, "sideways spacing in a row, m"),
        Knob("row_spacing", 6.5, 5.5, 30.0, "spacing of the rows along the track, m"),
        Knob("start_jitter", 0.3, 0.0, 2.0, "start position noise per axis, m"),
        Knob("t_max", 3000.0, 1.0, 100000.0, _T_MAX),
    ),
    _build_discs,
)
_family(
    "shapes",
    2,
    "random formation shapes heading in a random direction, with few discs",
    (
        _ROBOTS,
        Knob("spacing", 6.0, 3.3, 20.0, "sideways cell size of the shape grid, m"),
        Knob("row_spacing", 8.0, 5.5, 30.0, "cell size along the track, m"),
        Knob("fill", 0.5, 0.1, 1.0, "fraction of the shape grid's cells that hold a follower"),
        Knob("shape_jitter", 0.5, 0.0, 3.0, "offset noise per axis inside a cell, m"),
        Knob("start_jitter", 0.2, 0.0, 2.0, "start position noise per axis, m"),
        Knob("heading_jitter", 0.1, 0.0, 0.5, "start heading noise (theta1, theta2), rad"),
        Knob(
            "distance", None, 15.0, 1000.0, "leader start to target, m",
            auto="the field length plus the formation's start and final footprints",
        ),
        Knob("field", 15.0, 10.0, 500.0, "length of the disc field when distance is auto, m"),
        Knob("obstacles", 1, 0, 4, "discs between start and target", integer=True),
        Knob("radius_max", 2.0, 1.0, 3.0, "largest disc radius (smallest 1), m"),
        Knob("lane", 2.0, 1.5, 10.0, "clear half-width around the leader's straight track, m"),
        Knob("t_max", 3000.0, 1.0, 100000.0, _T_MAX),
    ),
    _build_shapes,
)
_family(
    "paper",
    3,
    "the paper's four formations with perturbed starts and discs",
    (
        Knob("robots", 6, 6, 6, "number of robots: the paper's formations have 6", integer=True),
        Knob("formation", "any", choices=(*PAPER, "any"), meaning="which built-in; any: drawn"),
        Knob("start_jitter", 0.5, 0.0, 2.0, "start position noise per axis, m (heading: /10 rad)"),
        Knob("obstacle_jitter", 0.5, 0.0, 3.0, "disc centre noise per axis, m (radius: half)"),
        Knob("t_max", 10000.0, 1.0, 100000.0, _T_MAX),
    ),
    _build_paper,
)


# ---------------------------------------------------------------- the API


def _family_of(family: str) -> Family:
    if family not in FAMILIES:
        raise GeneratorError(
            f"unknown scenario family {family!r}; valid: {', '.join(FAMILIES)}"
        )
    return FAMILIES[family]


def _check_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise GeneratorError(f"'{name}' must be a non-negative integer, got {value!r}")
    return int(value)


def generate_one(family: str, seed: int, index: int, **knobs: Any) -> Scenario:
    """Scenario number `index` of (family, knobs, seed), drawn on its own from
    SeedSequence([seed, family code, index]): the same arguments give the same TOML bytes."""
    fam = _family_of(family)
    seed, index = _check_int("seed", seed), _check_int("index", index)
    k = fam.resolve(knobs)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, fam.code, index])))
    parts = fam.build(fam, rng, k)
    if "data" in parts:  # paper: a perturbed built-in
        data = parts["data"]
        settings = " ".join(f"{key}={val}" for key, val in k.items() if key != "t_max")
        data["name"] = f"{fam.name}-s{seed}-{index:04d}"
        data["description"] = (
            f"generated: family {fam.name}, seed {seed}, index {index}; knobs {settings}"
            f" t_max={k['t_max']:g}; formation {parts['formation']}"
        )
    else:
        data = _scenario(fam, seed, index, k, **parts)
    try:
        sc = from_dict(data, source=data["name"])
    except ScenarioError as exc:  # a bug in a family: its arithmetic should rule this out
        raise GeneratorError(f"{family}: generated an invalid scenario: {exc}") from None
    found = problems(sc, final_bodies=fam.name != "paper")
    if found:
        raise GeneratorError(f"{data['name']}: generated an invalid scenario: {found[0]}")
    return sc


def generate(family: str, n: int = 8, seed: int = 0, **knobs: Any) -> list[Scenario]:
    """The first n scenarios of (family, knobs, seed): generate_one(family, seed, i) for i < n."""
    n = _check_int("n", n)
    return [generate_one(family, seed, i, **knobs) for i in range(n)]


def final_state(sc: Scenario) -> np.ndarray:
    """(n, 7) every robot at rest at its final place: the leader on its target, each follower
    on its ghost target, with its final headings."""
    p = sc.flock_params()
    fin = np.zeros((sc.n, 7))
    fin[:, :2] = np.array([sc.target.x, sc.target.y]) - p.offsets
    fin[0, :2] = sc.target.x, sc.target.y
    fin[:, 2:4] = p.headings
    return fin


def problems(sc: Scenario, *, final_bodies: bool = True) -> list[str]:
    """What breaks the guarantees of a generated scenario, in words ([] : none): a start body
    clearance (robot-robot or robot-disc) below START_MARGIN, two discs overlapping, a disc
    within FINAL_MARGIN of a final body, and two final bodies (with `final_bodies`; else
    two final tractors, the ghost targets) closer than FINAL_MARGIN."""
    p = sc.flock_params()
    r1, r2 = p.radii
    radii = np.array([r1, r2])
    out = []
    obst = p.obstacles
    for what, state, margin in (
        ("start", sc.start_state(), START_MARGIN),
        ("final", final_state(sc), FINAL_MARGIN),
    ):
        b = body_positions(state, p)
        if what == "final" and not final_bodies:
            d = np.linalg.norm(b[:, None, 0] - b[None, :, 0], axis=-1) - 2 * r1
            np.fill_diagonal(d, np.inf)
            if d.min() < margin:
                out.append(f"final tractors {d.min():.3f} m apart, below {margin}")
        else:
            c = _clearance_pairs(b, radii).min()
            if c < margin:
                out.append(f"{what} robot-robot clearance {c:.3f} m, below {margin}")
        if len(obst):
            rd = np.linalg.norm(b[:, :, None, :] - obst[None, None, :, :2], axis=-1)
            rd = (rd - radii[None, :, None] - obst[None, None, :, 2]).min()
            if rd < margin:
                out.append(f"{what} robot-disc clearance {rd:.3f} m, below {margin}")
    if len(obst) > 1:
        dd = np.linalg.norm(obst[:, None, :2] - obst[None, :, :2], axis=-1)
        dd = dd - obst[:, None, 2] - obst[None, :, 2]
        np.fill_diagonal(dd, np.inf)
        if dd.min() < 0:
            out.append(f"two discs overlap by {-dd.min():.3f} m")
    return out


def describe_families() -> str:
    """The families and their knobs, as `trailerflock generate --list` prints them."""
    lines = []
    for fam in FAMILIES.values():
        lines.append(f"{fam.name}: {fam.description}")
        for kn in fam.knobs:
            extra = f" (auto: {kn.auto})" if kn.auto else ""
            lines.append(
                f"  {kn.name:15s} {kn.default_text:>8s}  {kn.range_text:22s} {kn.meaning}{extra}"
            )
    return "\n".join(lines)
