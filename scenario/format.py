"""Scenario files: a documented TOML format, strict validation, and the built-in scenarios.

A scenario fixes the robots (shared geometry, limits, gains), their start states, the formation
(ghost-target offsets), the leader's target, the obstacles, the time stepping, the communication
settings and the plant (how the robots really move, when that differs from the model). Every
error names the field (and the robot, where there is one). See
`docs/scenario-format.md` for the format.
"""

from __future__ import annotations

import ast
import math
import operator
import re
import tomllib
from dataclasses import asdict, dataclass, field, make_dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..agents.controllers import ControllerSpec, spec_problem
from ..agents.delay import Burst, CommModel, LinkModel, seconds_to_ticks
from ..agents.lyapunov import domain_violations
from ..agents.params import STATE_FIELDS, FlockParams
from ..agents.peer_models import PEER_MODELS
from ..agents.plant import Plant, RobotPlant, true_geometry
from ..agents.violations import true_violations
from .plant_fields import ALTERNATING, FIELDS, PLANT_FIELDS, PLANT_KEYS


class InputError(ValueError):
    """Bad input of any kind (scenario, run folder, run option); the message names the field.

    The CLI prints it as one `trailerflock: error:` line and exits with status 2."""


class ScenarioError(InputError):
    """A malformed or infeasible scenario; the message names the field and robot."""


MAX_MAGNITUDE = 1e9  # largest |number| accepted: beyond it squares of lengths lose all precision
MAX_SUBSTEPS = 100_000  # largest H / dt: more RK4 steps per period would never finish a tick
RUN_KEYS = ("t_max", "dt", "H")
MAX_ID_LEN = 32  # a robot id names files (logs/agent-<ID>.log, client-agent-<ID>.json5) and users
ROBOT_ID = re.compile(rf"[A-Za-z0-9_-]{{1,{MAX_ID_LEN}}}")
MAX_EXPR_LEN = 200  # characters of a number written as an expression, checked before parsing
MAX_EXPR_DEPTH = 32  # operators nested in one another in such an expression


@dataclass(frozen=True)
class Geometry:
    L1: float
    L2: float
    w: float
    eps1: float
    eps2: float
    c: float


@dataclass(frozen=True)
class Limits:
    v_max: float
    phi_max: float
    omega2_max: float
    theta_max: float


@dataclass(frozen=True)
class Gains:
    alpha: float
    beta: float
    gamma: tuple[float, float, float, float]
    delta: tuple[float, float, float]


@dataclass(frozen=True)
class Target:
    x: float
    y: float
    radius: float
    theta1: float = 0.0
    theta2: float = 0.0


@dataclass(frozen=True)
class Obstacle:
    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class Robot:
    id: str
    start: tuple[float, ...]  # x, y, theta1, theta2, v, omega1, omega2
    offset: tuple[float, float] | None  # (a_i, b_i); None for the leader
    headings: tuple[float, float]  # final headings (p_i3, p_i4)
    controller: ControllerSpec | None = None  # its own law; None: the scenario's [controller]


@dataclass(frozen=True)
class Link:
    """Overrides for one directed link src -> dst (what dst receives from src)."""

    src: str
    dst: str
    delay: float | None = None
    jitter: float | None = None
    drop: float | None = None
    burst: Burst | None = None
    range: float | None = None
    range_exponent: float | None = None


@dataclass(frozen=True)
class Comm:
    peer_model: str = "predict"
    delay: float = 0.0  # seconds, rounded to whole ticks of H
    jitter: float = 0.0  # seconds: extra delay drawn uniformly in [0, jitter], whole ticks
    drop: float = 0.0  # probability that one message on a link is lost
    seed: int = 0
    links: tuple[Link, ...] = ()
    burst: Burst | None = None  # Gilbert-Elliott burst loss on every link
    range: float | None = None  # m: messages from a robot farther away are lost (None: no limit)
    range_exponent: float = 0.0  # > 0: inside the range, lost with probability (d/range)^this


Triple = tuple[float, float, float]


@dataclass(frozen=True)
class RefereeSpec:
    """[referee]: what the world accepts as a robot's motion over one period (docs/model.md,
    "What the world accepts as a robot's motion"; world/referee.py): the largest rise of |v|,
    |omega1|, |omega2| per second (m/s², rad/s², rad/s²) over any period but the first
    (`rise`) and over the first, from the scenario's start state (`start_rise`), and the
    tolerance on every limit L (a motion is implausible beyond L (1 + rel_tol) + abs_tol)."""

    rise: Triple = (3.0, 6.0, 8.0)
    start_rise: Triple = (6.0, 20.0, 10.0)
    rel_tol: float = 0.05
    abs_tol: float = 1e-9

    @property
    def is_default(self) -> bool:
        return self == RefereeSpec()


PlantOverride = make_dataclass(
    "PlantOverride",
    [("id", str)] + [(f.key, f.value_type | None, None) for f in PLANT_FIELDS],
    frozen=True,
)
PlantOverride.__module__ = __name__
PlantOverride.__doc__ = """[[plant.robots]]: robot `id`'s own values of [plant] keys (None: the
section's); one field per row of the plant-field table (scenario/plant_fields.py)."""


class _PlantSpecMethods:
    __slots__ = ()

    @property
    def is_default(self) -> bool:
        """Nothing set (the section is not written to scenario.toml)."""
        return self == PlantSpec()

    def robot(self, k: int, rid: str) -> RobotPlant:
        """Robot `rid`'s plant, the k-th robot of the scenario."""
        values = {key: getattr(self, key) for key in PLANT_KEYS}
        if k % 2:
            for key in self.alternate:
                values[key] = _negated(values[key])
        for o in self.robots:
            if o.id == rid:
                values.update(
                    {key: getattr(o, key) for key in PLANT_KEYS if getattr(o, key) is not None}
                )
        return RobotPlant(**values)

    def resolve(self, ids: list[str]) -> Plant:
        """The Plant of robots `ids` (scenario order)."""
        return Plant(tuple(self.robot(k, rid) for k, rid in enumerate(ids)), self.seed)


PlantSpec = make_dataclass(
    "PlantSpec",
    [("seed", int, 0)]
    + [(f.key, f.value_type, f.neutral) for f in PLANT_FIELDS]
    + [("alternate", tuple[str, ...], ()), ("robots", tuple[PlantOverride, ...], ())],
    bases=(_PlantSpecMethods,),
    frozen=True,
)
PlantSpec.__module__ = __name__
PlantSpec.__doc__ = """The [plant] section as read: the values every robot gets (one field per
row of the plant-field table, scenario/plant_fields.py), the keys whose sign alternates from
robot to robot (robot k in scenario order, from 0: +value for even k, -value for odd k), and the
per-robot overrides (which win, sign as written). Triples are expanded to three numbers,
`pose_noise` to seven. The default is the ideal plant (the plant is the model)."""


def _negated(value: float | tuple[float, ...]) -> float | tuple[float, ...]:
    """-value (0.0 - x: a zero stays +0.0, so an alternated zero is bit for bit no error)."""
    if isinstance(value, tuple):
        return tuple(0.0 - x for x in value)
    return 0.0 - value


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    geometry: Geometry
    limits: Limits
    gains: Gains
    target: Target
    robots: tuple[Robot, ...]
    obstacles: tuple[Obstacle, ...]
    dt: float = 0.02
    H: float = 0.1
    t_max: float = 6000.0
    comm: Comm = field(default_factory=Comm)
    plant: PlantSpec = field(default_factory=PlantSpec)
    controller: ControllerSpec = field(default_factory=ControllerSpec)  # every robot's default
    referee: RefereeSpec = field(default_factory=RefereeSpec)

    @property
    def n(self) -> int:
        return len(self.robots)

    @property
    def ids(self) -> list[str]:
        return [r.id for r in self.robots]

    @property
    def substeps(self) -> int:
        """RK4 steps of size dt in one communication period H."""
        return int(round(self.H / self.dt))

    def start_state(self) -> np.ndarray:
        return np.array([r.start for r in self.robots], dtype=np.float64)

    def flock_params(self) -> FlockParams:
        g, lim, gn = self.geometry, self.limits, self.gains
        offsets = np.array([r.offset or (0.0, 0.0) for r in self.robots], dtype=np.float64)
        headings = np.array([r.headings for r in self.robots], dtype=np.float64)
        obstacles = np.array([[o.x, o.y, o.radius] for o in self.obstacles], dtype=np.float64)
        return FlockParams(
            L1=g.L1,
            L2=g.L2,
            w=g.w,
            eps1=g.eps1,
            eps2=g.eps2,
            c=g.c,
            alpha=gn.alpha,
            beta=gn.beta,
            gamma=gn.gamma,
            delta=gn.delta,
            v_max=lim.v_max,
            phi_max=lim.phi_max,
            omega2_max=lim.omega2_max,
            theta_max=lim.theta_max,
            target=(self.target.x, self.target.y),
            target_radius=self.target.radius,
            offsets=offsets,
            headings=headings,
            obstacles=obstacles.reshape(-1, 3),
        )

    def comm_model(self, *, strict: bool = False) -> CommModel:
        """Per-link delay/jitter in ticks and drop rates, with the scenario's per-link overrides."""
        c = self.comm

        def ticks(sec: float, what: str) -> int:
            try:
                return seconds_to_ticks(sec, self.H, strict=strict, what=what)
            except ValueError as exc:
                raise ScenarioError(f"scenario {self.name}: {exc}") from None

        base = LinkModel(
            ticks(c.delay, "comm.delay"),
            ticks(c.jitter, "comm.jitter"),
            c.drop,
            c.burst,
            math.inf if c.range is None else c.range,
            c.range_exponent,
        )
        links = [[base] * self.n for _ in range(self.n)]
        index = {rid: k for k, rid in enumerate(self.ids)}
        for lk in c.links:
            old = links[index[lk.src]][index[lk.dst]]
            links[index[lk.src]][index[lk.dst]] = LinkModel(
                old.delay if lk.delay is None else ticks(lk.delay, "comm.links.delay"),
                old.jitter if lk.jitter is None else ticks(lk.jitter, "comm.links.jitter"),
                old.drop if lk.drop is None else lk.drop,
                old.burst if lk.burst is None else lk.burst,
                old.range if lk.range is None else lk.range,
                old.range_exponent if lk.range_exponent is None else lk.range_exponent,
            )
        return CommModel(tuple(tuple(row) for row in links), c.seed)

    def controllers(self) -> list[ControllerSpec]:
        """Each robot's law (scenario order): its own `controller`, else the [controller]."""
        return [r.controller or self.controller for r in self.robots]

    @property
    def all_lbcs(self) -> bool:
        """True when every robot runs the paper's law (the compiled path, nothing sampled)."""
        return all(spec.is_lbcs for spec in self.controllers())

    def with_controllers(self, laws: dict[str, ControllerSpec]) -> Scenario:
        """A copy with these robots' laws replaced (robot id -> spec; "*": the default)."""
        bad = sorted(set(laws) - {*self.ids, "*"})
        if bad:
            raise ScenarioError(
                f"scenario {self.name}: controllers for unknown robot(s) {bad}; robots are"
                f" {', '.join(self.ids)}"
            )
        data = to_dict(self)
        if "*" in laws:
            data["controller"] = _plain(laws["*"].as_dict())
            for r in data["robots"]:
                r.pop("controller", None)
        for r in data["robots"]:
            if r["id"] in laws:
                r["controller"] = _plain(laws[r["id"]].as_dict())
        return from_dict(data, source=f"{self.name} (with controllers)")

    def robot_plant(self) -> Plant:
        """The plant of every robot (scenario order): the [plant] section resolved, triples
        expanded, pose noise as 7 numbers; `Plant.ideal` when the section is absent."""
        return self.plant.resolve(self.ids)

    def with_time(
        self, *, t_max: float | None = None, dt: float | None = None, H: float | None = None
    ) -> Scenario:
        """A copy with the [run] settings replaced (None keeps one), validated like TOML."""
        return self._with({"run": {"t_max": t_max, "dt": dt, "H": H}})

    def with_comm(self, **settings: Any) -> Scenario:
        """A copy with [comm] keys replaced (peer_model, delay, jitter, drop, seed, links, ...;
        None keeps one), validated like TOML: an unknown key or a bad value raises ScenarioError."""
        return self._with({"comm": settings})

    def with_plant(self, **settings: Any) -> Scenario:
        """A copy with [plant] keys replaced (seed, disturbance_std, ..., pose_noise, alternate;
        None keeps one; `robots=[{"id": "A2", "gain_error": 0.02}, ...]` replaces the per-robot
        overrides), validated like TOML: an unknown key or a bad value raises ScenarioError."""
        if settings.get("robots") is not None:
            settings["robots"] = [_override_dict(o) for o in settings["robots"]]
        return self._with({"plant": settings})

    def with_plant_file(self, name_or_path: str | Path) -> Scenario:
        """A copy whose [plant] section is that of a plant file: a built-in profile name (see
        `plant_profiles()`) or the path of a TOML file holding only a [plant] table."""
        section, source = read_plant_file(name_or_path)
        data = to_dict(self)
        data["plant"] = section
        return from_dict(data, source=f"{source} applied to scenario {self.name}")

    def with_overrides(self, **settings: Any) -> Scenario:
        """A copy with run settings (t_max, dt, H), plant settings (the keys of PLANT_KEYS,
        `alternate`, and `plant_seed` for the plant's seed) and comm settings (any other key)
        replaced (None keeps one)."""
        run = {k: v for k, v in settings.items() if k in RUN_KEYS}
        plant = {k: v for k, v in settings.items() if k in PLANT_KEYS or k == "alternate"}
        if "plant_seed" in settings:
            plant["seed"] = settings["plant_seed"]
        not_comm = {*RUN_KEYS, *PLANT_KEYS, "alternate", "plant_seed"}
        comm = {k: v for k, v in settings.items() if k not in not_comm}
        return self._with({"run": run, "comm": comm, "plant": plant})

    def _with(self, sections: dict[str, dict[str, Any]]) -> Scenario:
        data = to_dict(self)
        for section, values in sections.items():
            data.setdefault(section, {}).update(
                {k: _plain(v) for k, v in values.items() if v is not None}
            )
        return from_dict(data, source=f"{self.name} (with overrides)")

    def to_dict(self) -> dict:
        """The fully resolved scenario as a TOML-ready dict."""
        return to_dict(self)

    def to_toml(self) -> str:
        """The fully resolved scenario as TOML text (what a run writes to scenario.toml)."""
        return to_toml(self)


def _plain(value: Any) -> Any:
    """numpy scalars and tuples as the Python values TOML would give (so validation sees them)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


# ---------------------------------------------------------------- reading and validation

_OPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
    ast.USub: operator.neg,
    ast.UAdd: operator.pos,
}


class ExprLimitError(ValueError):
    """An expression string over MAX_EXPR_LEN characters or MAX_EXPR_DEPTH nested operators."""


def _depth(tree: ast.AST) -> int:
    """How many operators are nested in one another in `tree` (iterative: no recursion)."""
    deepest, todo = 0, [(tree, 0)]
    while todo:
        node, depth = todo.pop()
        if isinstance(node, ast.BinOp | ast.UnaryOp):
            depth += 1
        deepest = max(deepest, depth)
        todo.extend((child, depth) for child in ast.iter_child_nodes(node))
    return deepest


def _eval_expr(text: str) -> float:
    """A number written as a short arithmetic expression with `pi`, e.g. "pi/360".

    The text is bounded before it is parsed (at most MAX_EXPR_LEN characters, MAX_EXPR_DEPTH
    nested operators): a huge or deeply nested one would exhaust the parser's memory or stack."""
    if len(text) > MAX_EXPR_LEN:
        raise ExprLimitError(f"{len(text)} characters, at most {MAX_EXPR_LEN}")
    tree = ast.parse(text, mode="eval")
    depth = _depth(tree)
    if depth > MAX_EXPR_DEPTH:
        raise ExprLimitError(f"{depth} operators nested, at most {MAX_EXPR_DEPTH}")

    def ev(node: ast.AST) -> float:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, int | float):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.operand))
        raise ValueError(text)

    return ev(tree)


class _Reader:
    """Typed access to one TOML table that remembers its path for error messages."""

    def __init__(self, data: Any, path: str, source: str, robot: str | None = None):
        if not isinstance(data, dict):
            who = f" (robot {robot})" if robot else ""
            raise ScenarioError(
                f"{source}: '{path}'{who} must be a table, got {type(data).__name__}"
            )
        self.data, self.path, self.source, self.robot = data, path, source, robot
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, msg: str) -> ScenarioError:
        who = f" (robot {self.robot})" if self.robot else ""
        return ScenarioError(f"{self.source}: '{self.where(key)}'{who} {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "is missing")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, positive=False, nonneg=False) -> float:
        val = self.raw(key, default)
        return self.check_number(key, val, positive=positive, nonneg=nonneg)

    def check_number(self, key: str, val: Any, *, positive=False, nonneg=False) -> float:
        if isinstance(val, str):
            try:
                val = _eval_expr(val)
            except ExprLimitError as exc:
                raise self.fail(
                    key,
                    f"must be a number or a short expression, got the string {_short(val)} ({exc})",
                ) from None
            except (ValueError, SyntaxError, ZeroDivisionError, OverflowError, RecursionError):
                raise self.fail(key, f"must be a number, got the string {_short(val)}") from None
        if isinstance(val, bool) or not isinstance(val, int | float):
            raise self.fail(key, f"must be a number, got {type(val).__name__} {_short(val)}")
        if isinstance(val, float) and not math.isfinite(val):
            raise self.fail(key, f"must be finite, got {val}")
        if abs(val) > MAX_MAGNITUDE:
            raise self.fail(
                key, f"must be at most {MAX_MAGNITUDE:g} in magnitude, got {_short(val)}"
            )
        val = float(val)
        if positive and val <= 0:
            raise self.fail(key, f"must be positive, got {val}")
        if nonneg and val < 0:
            raise self.fail(key, f"must not be negative, got {val}")
        return val

    def vector(self, key: str, length: int, default: Any = ..., **kw) -> tuple[float, ...]:
        val = self.raw(key, default)
        if not isinstance(val, list) or len(val) != length:
            raise self.fail(key, f"must be a list of {length} numbers, got {_short(val)}")
        return tuple(self.check_number(f"{key}[{k}]", x, **kw) for k, x in enumerate(val))

    def string(self, key: str, default: Any = ...) -> str:
        val = self.raw(key, default)
        if not isinstance(val, str) or not val:
            raise self.fail(key, f"must be a non-empty string, got {_short(val)}")
        return val

    def integer(self, key: str, default: Any = ...) -> int:
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.fail(key, f"must be an integer, got {_short(val)}")
        if not 0 <= val < 2**63:
            raise self.fail(key, f"must be an integer in [0, 2**63), got {_short(val)}")
        return val

    def table(self, key: str, default: Any = ...) -> _Reader:
        return _Reader(self.raw(key, default), self.where(key), self.source, self.robot)

    def tables(self, key: str, default: Any = ...) -> list[_Reader]:
        val = self.raw(key, default)
        if not isinstance(val, list):
            raise self.fail(key, f"must be an array of tables, got {type(val).__name__}")
        return [_Reader(v, f"{self.where(key)}[{k}]", self.source) for k, v in enumerate(val)]

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            where = f"'{self.path}'" if self.path else "the top level"
            who = f" (robot {self.robot})" if self.robot else ""
            raise ScenarioError(f"{self.source}: unknown key(s) {extra} in {where}{who}")


def _short(value: Any, limit: int = 60) -> str:
    """repr of a bad value, cut so that an error stays one readable line."""
    if isinstance(value, int) and abs(value) >= 10**30:
        return f"an integer of {int(abs(value).bit_length() * math.log10(2)) + 1} digits"
    text = repr(value)
    text = text.replace("\n", "\\n")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def from_dict(data: dict, source: str = "scenario") -> Scenario:
    """Validate a parsed scenario; raise ScenarioError naming the field and robot on any problem."""
    top = _Reader(data, "", source)
    name = top.string("name")
    description = top.raw("description", "")
    if not isinstance(description, str):
        raise top.fail("description", f"must be a string, got {type(description).__name__}")

    t = top.table("robot")
    geometry = Geometry(
        *(t.number(k, positive=True) for k in ("L1", "L2", "w", "eps1", "eps2")),
        c=t.number("c", nonneg=True),
    )
    t.done()
    problem = _geometry_problem(geometry.L1, geometry.L2, geometry.c)
    if problem:
        raise t.fail("c", problem)

    t = top.table("limits")
    phi = t.number("phi_max", positive=True)
    if phi > math.pi / 2 + 1e-12:
        raise t.fail("phi_max", f"must be in (0, pi/2], got {phi}")
    theta_max = t.number("theta_max", positive=True)
    if theta_max >= math.pi / 2:
        raise t.fail("theta_max", f"must be below pi/2 (model.md §3), got {theta_max}")
    limits = Limits(
        v_max=t.number("v_max", positive=True),
        phi_max=min(phi, math.pi / 2),
        omega2_max=t.number("omega2_max", positive=True),
        theta_max=theta_max,
    )
    t.done()

    t = top.table("gains")
    gam = t.raw("gamma")
    gamma = (
        t.vector("gamma", 4, positive=True)
        if isinstance(gam, list)
        else (t.number("gamma", positive=True),) * 4
    )
    gains = Gains(
        alpha=t.number("alpha", positive=True),
        beta=t.number("beta", positive=True),
        gamma=gamma,
        delta=t.vector("delta", 3, positive=True),
    )
    t.done()

    t = top.table("target")
    target = Target(
        x=t.number("x"),
        y=t.number("y"),
        radius=t.number("radius", positive=True),
        theta1=t.number("theta1", 0.0),
        theta2=t.number("theta2", 0.0),
    )
    t.done()

    robot_tables = top.tables("robots")
    if len(robot_tables) < 1:
        raise ScenarioError(f"{source}: 'robots' must list at least one robot")
    f = top.table("formation", {"offsets": []})
    offs_raw = f.raw("offsets")
    if not isinstance(offs_raw, list):
        raise f.fail("offsets", "must be a list of [a, b] pairs, one per follower")
    n = len(robot_tables)
    if len(offs_raw) != n - 1:
        raise f.fail(
            "offsets",
            f"has {len(offs_raw)} entries but the scenario has {n} robots: one [a, b] pair is"
            f" needed for each of the {n - 1} followers (robots 2..{n})",
        )
    offsets: list[tuple[float, ...]] = []
    for k, o in enumerate(offs_raw):
        if not isinstance(o, list) or len(o) != 2:
            raise f.fail(f"offsets[{k}]", f"must be a pair [a, b], got {_short(o)}")
        offsets.append(tuple(f.check_number(f"offsets[{k}][{c}]", x) for c, x in enumerate(o)))
    f.done()

    robots: list[Robot] = []
    seen: dict[str, int] = {}
    for k, rt in enumerate(robot_tables):
        rid = rt.string("id")
        if ROBOT_ID.fullmatch(rid) is None:
            raise rt.fail(
                "id",
                f"must be 1-{MAX_ID_LEN} letters, digits, '_' or '-' (it is part of file"
                f" names and Zenoh names), got {_short(rid)}",
            )
        if rid in seen:
            raise rt.fail("id", f"duplicates the id {rid!r} of robots[{seen[rid]}]")
        seen[rid] = k
        rt.robot = rid
        st = rt.table("start")
        start = tuple(st.number(name) for name in STATE_FIELDS)
        st.done()
        headings = rt.vector("headings", 2, [target.theta1, target.theta2])
        law = _read_controller(rt.table("controller")) if rt.has("controller") else None
        rt.done()
        robots.append(
            Robot(id=rid, start=start, offset=offsets[k - 1] if k else None, headings=headings,
                  controller=law)  # fmt: skip
        )

    obstacles = []
    for ot in top.tables("obstacles", []):
        obstacles.append(
            Obstacle(x=ot.number("x"), y=ot.number("y"), radius=ot.number("radius", positive=True))
        )
        ot.done()

    t = top.table("run", {})
    dt = t.number("dt", 0.02, positive=True)
    H = t.number("H", 0.1, positive=True)
    t_max = t.number("t_max", 6000.0, positive=True)
    t.done()
    ratio = H / dt
    if ratio > MAX_SUBSTEPS:
        raise ScenarioError(
            f"{source}: 'run.H' / 'run.dt' = {H} / {dt} must be at most {MAX_SUBSTEPS} RK4 steps"
        )
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ScenarioError(f"{source}: 'run.H' = {H} must be a whole multiple of 'run.dt' = {dt}")

    comm = _read_comm(top.table("comm", {}), seen, source)
    plant = _read_plant(top.table("plant", {}), [r.id for r in robots], geometry)
    default_law = _read_controller(top.table("controller")) if top.has("controller") else None
    referee = _read_referee(top.table("referee", {}))
    top.done()

    sc = Scenario(
        name=name,
        description=description,
        geometry=geometry,
        limits=limits,
        gains=gains,
        target=target,
        robots=tuple(robots),
        obstacles=tuple(obstacles),
        dt=dt,
        H=H,
        t_max=t_max,
        comm=comm,
        plant=plant,
        controller=default_law or ControllerSpec(),
        referee=referee,
    )
    for rid, rp in zip(sc.ids, sc.robot_plant().robots, strict=True):
        if 0 < rp.lag < dt / 2:  # RK4 on a(t)' = (c - a) / tau is stable for dt / tau < 2.78
            raise ScenarioError(
                f"{source}: 'plant.lag' (robot {rid}) = {rp.lag} s is shorter than half the RK4"
                f" step, 'run.dt' / 2 = {dt / 2:g} s: RK4 would not resolve it (use 0 for no"
                " lag, or a smaller dt)"
            )
    problems = domain_violations(sc.start_state(), sc.flock_params(), sc.ids)
    if problems:
        raise ScenarioError(
            f"{source}: the start state is outside the domain of L: " + "; ".join(problems)
        )
    problems = true_contacts(sc)
    if problems:
        more = f"; and {len(problems) - 3} more" if len(problems) > 3 else ""
        raise ScenarioError(
            f"{source}: the start state has contacts in the true geometry of 'plant.L1_error' /"
            " 'plant.L2_error': " + "; ".join(problems[:3]) + more
        )
    return sc


def is_toml_value(value: Any) -> bool:
    """True if a scenario file can hold `value` (numpy scalars and arrays as plain values)."""
    import tomli_w

    try:
        tomli_w.dumps({"v": _plain(value)})
    except (TypeError, ValueError):
        return False
    return True


def _read_controller(t: _Reader) -> ControllerSpec:
    """A [controller] table: `law` (a built-in name or 'package.module:Class') and its
    parameters (every other key, passed to the law's constructor as they are)."""
    law = t.string("law")
    params = {k: v for k, v in t.data.items() if k != "law"}
    t.used.update(params)
    for k, v in params.items():
        if not is_toml_value(v):
            raise t.fail(k, f"must be a TOML value (number, string, bool, array, table), got"
                         f" {type(v).__name__}")  # fmt: skip
    spec = ControllerSpec(law, params)
    problem = spec_problem(spec)
    if problem:
        raise t.fail("law", problem)
    t.done()
    return spec


def _read_referee(t: _Reader) -> RefereeSpec:
    d = RefereeSpec()
    spec = RefereeSpec(
        rise=t.vector("rise", 3, list(d.rise), positive=True),
        start_rise=t.vector("start_rise", 3, list(d.start_rise), positive=True),
        rel_tol=t.number("rel_tol", d.rel_tol, nonneg=True),
        abs_tol=t.number("abs_tol", d.abs_tol, nonneg=True),
    )
    t.done()
    return spec


def _geometry_problem(L1: float, L2: float, c: float) -> str | None:
    """What makes lengths L1, L2 and hitch offset c no robot (None: they are one)."""
    if not (L1 > 0 and L2 > 0):
        return f"needs positive lengths, got L1 = {L1}, L2 = {L2}"
    if 2 * c >= L2:
        return f"must be smaller than L2/2 = {L2 / 2}, got {c}"
    return None


def _read_burst(t: _Reader) -> Burst | None:
    """[comm.burst] or a link's `burst`: to_bad, to_good, loss_good (0), loss_bad (1)."""
    if not t.has("burst"):
        return None
    b = t.table("burst")
    vals = {}
    for key, default in (("to_bad", ...), ("to_good", ...), ("loss_good", 0.0), ("loss_bad", 1.0)):
        vals[key] = b.number(key, default, nonneg=True)
        if vals[key] > 1:
            raise b.fail(key, f"must be a probability in [0, 1], got {vals[key]}")
    b.done()
    try:
        return Burst(**vals)
    except ValueError as exc:
        raise t.fail("burst", str(exc)) from None


def _read_range(t: _Reader, need_range: bool) -> tuple[float | None, float | None]:
    """`range` (m, positive) and `range_exponent` (>= 0; with need_range, only with a range)."""
    rng = t.number("range", positive=True) if t.has("range") else None
    exp = t.number("range_exponent", nonneg=True) if t.has("range_exponent") else None
    if exp and rng is None and need_range:
        raise t.fail("range_exponent", "needs a 'range'")
    return rng, exp


def _read_comm(t: _Reader, ids: dict[str, int], source: str) -> Comm:
    model = t.string("peer_model", "predict")
    if model not in PEER_MODELS:
        raise t.fail("peer_model", f"must be one of {list(PEER_MODELS)}, got {_short(model)}")
    drop = t.number("drop", 0.0, nonneg=True)
    if drop >= 1:
        raise t.fail("drop", f"must be in [0, 1), got {drop}")
    rng, exp = _read_range(t, True)
    links = []
    for lt in t.tables("links", []):
        src, dst = lt.string("from"), lt.string("to")
        for key, rid in (("from", src), ("to", dst)):
            if rid not in ids:
                raise lt.fail(key, f"names robot {_short(rid)}, which is not in the scenario")
        if src == dst:
            raise lt.fail("to", f"must differ from 'from' ({src!r})")
        ldrop = lt.number("drop", None, nonneg=True) if lt.has("drop") else None
        if ldrop is not None and ldrop >= 1:
            raise lt.fail("drop", f"must be in [0, 1), got {ldrop}")
        lrange, lexp = _read_range(lt, False)
        links.append(
            Link(
                src=src,
                dst=dst,
                delay=lt.number("delay", nonneg=True) if lt.has("delay") else None,
                jitter=lt.number("jitter", nonneg=True) if lt.has("jitter") else None,
                drop=ldrop,
                burst=_read_burst(lt),
                range=lrange,
                range_exponent=lexp,
            )
        )
        lt.done()
    comm = Comm(
        peer_model=model,
        delay=t.number("delay", 0.0, nonneg=True),
        jitter=t.number("jitter", 0.0, nonneg=True),
        drop=drop,
        seed=t.integer("seed", 0),
        links=tuple(links),
        burst=_read_burst(t),
        range=rng,
        range_exponent=0.0 if exp is None else exp,
    )
    t.done()
    return comm


def _plant_number(t: _Reader, key: str, val: Any, where: str | None = None) -> float:
    """One component (at `where`, default `key`) of [plant] key `key`, checked against its bound."""
    where = where or key
    bound = FIELDS[key].bound
    if bound.inf_ok and isinstance(val, float) and val == math.inf:
        return val  # TOML `inf`: no limit
    x = t.check_number(where, val)
    problem = bound.problem(x)
    if problem:
        raise t.fail(where, problem)
    return x


def _plant_values(t: _Reader) -> dict[str, Any]:
    """The [plant] keys present in table `t`, each expanded to its field's size."""
    out: dict[str, Any] = {}
    for f in PLANT_FIELDS:
        key = f.key
        if not t.has(key):
            continue
        val = t.raw(key)
        if not isinstance(val, list) or not f.lengths:
            out[key] = f.expand(_plant_number(t, key, val))
            continue
        if len(val) not in f.lengths:
            want = " or ".join(str(n) for n in f.lengths)
            raise t.fail(key, f"must be a number or a list of {want} numbers, got {_short(val)}")
        xs = tuple(_plant_number(t, key, x, f"{key}[{k}]") for k, x in enumerate(val))
        out[key] = xs + (f.default,) * (f.size - len(xs))
    return out


def _read_plant(t: _Reader, ids: list[str], geometry: Geometry) -> PlantSpec:
    """[plant] and its [[plant.robots]]; each robot's resolved plant must give a valid robot."""
    seed = t.integer("seed", 0)
    values = _plant_values(t)
    alt = t.raw("alternate", [])
    if not isinstance(alt, list) or any(a not in ALTERNATING for a in alt):
        raise t.fail(
            "alternate", f"must be a list of keys from {list(ALTERNATING)}, got {_short(alt)}"
        )
    if len(set(alt)) != len(alt):
        raise t.fail("alternate", f"names a key twice: {_short(alt)}")
    overrides, seen = [], {}
    for k, rt in enumerate(t.tables("robots", [])):
        rid = rt.string("id")
        if rid not in ids:
            raise rt.fail("id", f"names robot {_short(rid)}, which is not in the scenario")
        if rid in seen:
            raise rt.fail("id", f"duplicates the id {rid!r} of plant.robots[{seen[rid]}]")
        seen[rid] = k
        rt.robot = rid
        overrides.append(PlantOverride(id=rid, **_plant_values(rt)))
        rt.done()
    t.done()
    spec = PlantSpec(seed=seed, **values, alternate=tuple(alt), robots=tuple(overrides))
    for k, rid in enumerate(ids):
        rp = spec.robot(k, rid)
        fail = _PlantBlame(t.source, spec, seen, k, rid)
        for f in PLANT_FIELDS:  # alternation may have taken a value past its bound
            value = getattr(rp, f.key)
            if f.alternating and any(f.bound.problem(x) for x in _components(value)):
                raise fail(f.key, f"{f.bound.text}, got {_short(value)}")
        L1, L2 = geometry.L1 * (1.0 + rp.L1_error), geometry.L2 * (1.0 + rp.L2_error)
        problem = _geometry_problem(L1, L2, geometry.c)
        if problem:
            raise fail(
                "L2_error",
                f"= {rp.L2_error} gives the true L2 = {L2:.6g}, too short for the hitch:"
                f" 'robot.c' {problem}",
            )
    return spec


@dataclass(frozen=True)
class _PlantBlame:
    """The error about robot k's resolved plant value of a key: its override's field if it
    has one, else the section's (saying when the sign was alternated)."""

    source: str
    spec: PlantSpec
    seen: dict[str, int]  # robot id -> index of its [[plant.robots]] entry
    k: int
    rid: str

    def __call__(self, key: str, msg: str) -> ScenarioError:
        entry = self.seen.get(self.rid)
        mine = entry is not None and getattr(self.spec.robots[entry], key) is not None
        path = f"plant.robots[{entry}].{key}" if mine else f"plant.{key}"
        alternated = not mine and self.k % 2 and key in self.spec.alternate
        sign = ", its sign alternated" if alternated else ""
        return ScenarioError(f"{self.source}: '{path}' (robot {self.rid}{sign}) {msg}")


def true_contacts(sc: Scenario) -> list[str]:
    """The contacts of `sc`'s start state in each robot's true geometry (agents.plant), in
    words; [] without L1_error / L2_error (the nominal check covers that)."""
    plant = sc.robot_plant()
    if not plant.mismatched:
        return []
    p = sc.flock_params()
    found = true_violations(sc.start_state(), p, true_geometry(p, plant), sc.ids)
    return [v.describe() for v in found if v.kind == "contact"]


def _components(value: float | tuple[float, ...]) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (value,)


def _plant_dict(spec: PlantSpec) -> dict:
    out: dict[str, Any] = {"seed": spec.seed}
    for key in PLANT_KEYS:
        value = getattr(spec, key)
        out[key] = FIELDS[key].compact(value)
    if spec.alternate:
        out["alternate"] = list(spec.alternate)
    out["robots"] = [_override_dict(o) for o in spec.robots]
    return out


def _override_dict(o: PlantOverride | dict) -> dict:
    """A [[plant.robots]] table (a dict passes through, to be validated)."""
    if isinstance(o, dict):
        return o
    out: dict[str, Any] = {"id": o.id}
    for key in PLANT_KEYS:
        value = getattr(o, key)
        if value is not None:
            out[key] = FIELDS[key].compact(value)
    return out


def to_dict(sc: Scenario) -> dict:
    """The fully resolved scenario as a TOML-ready dict (inverse of `from_dict`)."""
    out: dict[str, Any] = {"name": sc.name, "description": sc.description}
    out["robot"] = asdict(sc.geometry)
    out["limits"] = asdict(sc.limits)
    out["gains"] = {
        "alpha": sc.gains.alpha,
        "beta": sc.gains.beta,
        "gamma": list(sc.gains.gamma),
        "delta": list(sc.gains.delta),
    }
    out["target"] = asdict(sc.target)
    out["formation"] = {"offsets": [list(r.offset) for r in sc.robots[1:]]}
    out["robots"] = [
        {
            "id": r.id,
            "headings": list(r.headings),
            "start": dict(zip(STATE_FIELDS, r.start, strict=True)),
            **({"controller": r.controller.as_dict()} if r.controller else {}),
        }
        for r in sc.robots
    ]
    out["obstacles"] = [asdict(o) for o in sc.obstacles]
    out["run"] = {"dt": sc.dt, "H": sc.H, "t_max": sc.t_max}
    comm = {
        k: v
        for k, v in asdict(sc.comm).items()
        if k != "links" and v is not None and not (k == "range_exponent" and v == 0)
    }
    comm["links"] = [
        {
            "from": lk.src,
            "to": lk.dst,
            **{
                k: v
                for k, v in asdict(lk).items()
                if k not in ("src", "dst") and v is not None
            },
        }
        for lk in sc.comm.links
    ]
    out["comm"] = comm
    if not sc.plant.is_default:  # absent: today's scenario.toml files, byte for byte
        out["plant"] = _plant_dict(sc.plant)
    if not sc.controller.is_lbcs:  # likewise
        out["controller"] = sc.controller.as_dict()
    if not sc.referee.is_default:  # likewise
        r = sc.referee
        out["referee"] = {**asdict(r), "rise": list(r.rise), "start_rise": list(r.start_rise)}
    return out


def to_toml(sc: Scenario) -> str:
    import tomli_w

    return tomli_w.dumps(to_dict(sc))


def builtin_names() -> list[str]:
    files = resources.files("trailerflock.scenario.builtins")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def loads(text: str, source: str = "scenario") -> Scenario:
    """A scenario from TOML text; any problem is a ScenarioError naming `source` and the field."""
    try:
        data = tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
        raise ScenarioError(f"{source}: not valid TOML: {_short(str(exc), 200)}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML: nested too deeply") from None
    try:
        return from_dict(data, source)
    except RecursionError:
        raise ScenarioError(f"{source}: a value is nested too deeply") from None


def plant_profiles() -> list[str]:
    """The built-in plant profiles (scenario/plants/*.toml), for `--plant NAME`."""
    files = resources.files("trailerflock.scenario.plants")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def read_plant_file(name_or_path: str | Path) -> tuple[Any, str]:
    """The [plant] table of a plant file, a built-in profile or a TOML path (only a [plant]
    table in it), with the name errors give it; validated when applied to a scenario."""
    text = str(name_or_path)
    if text in plant_profiles():
        source = f"built-in plant profile '{text}'"
        content = (resources.files("trailerflock.scenario.plants") / f"{text}.toml").read_text()
    else:
        source = f"plant file {text}"
        path = Path(text)
        try:
            content = path.read_bytes().decode("utf-8")
        except FileNotFoundError:
            raise ScenarioError(
                f"no plant profile named {_short(text)}: not a built-in"
                f" ({', '.join(plant_profiles())}) and no such file"
            ) from None
        except IsADirectoryError:
            raise ScenarioError(f"{source}: is a folder, not a TOML file") from None
        except OSError as exc:
            raise ScenarioError(f"{source}: cannot be read: {exc.strerror}") from None
        except UnicodeDecodeError as exc:
            raise ScenarioError(
                f"{source}: not a TOML text file: not UTF-8 at offset {exc.start}"
            ) from None
    try:
        data = tomllib.loads(content)
    except ValueError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {_short(str(exc), 200)}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML: nested too deeply") from None
    extra = sorted(set(data) - {"plant"})
    if extra or "plant" not in data:
        raise ScenarioError(f"{source}: must hold only a [plant] table, got the keys {extra}")
    return data["plant"], source


def load(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario file by path."""
    text = str(name_or_path)
    if text in builtin_names():
        res = resources.files("trailerflock.scenario.builtins") / f"{text}.toml"
        return loads(res.read_text(), source=f"built-in scenario '{text}'")
    path = Path(text)
    try:
        exists = path.exists()
    except (OSError, ValueError):
        exists = False
    if not exists:
        raise ScenarioError(
            f"no scenario named {_short(text)}: not a built-in ({', '.join(builtin_names())})"
            " and no such file"
        )
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, not a scenario file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read: {exc.strerror}") from None
    try:
        content = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            f"{path}: not a TOML text file: byte 0x{raw[exc.start]:02x} at offset {exc.start}"
            " is not UTF-8"
        ) from None
    return loads(content, source=str(path))
