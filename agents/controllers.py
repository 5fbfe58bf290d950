"""Control laws: what a robot does with what it knows (docs/controllers.md).

A controller maps robot i's knowledge at tick k (`Knowledge`: its own true state, its view of its
peers with their ages, its ghost target, the obstacles, the nominal parameters, t) to its
accelerations sigma_i = (sigma_i1, sigma_i2, sigma_i3). Any object with a method
`sigma(knowledge) -> array of 3 floats` is one. It is a sampled-data law, as a controller on a
robot runs: evaluated at the start of every RK4 step (the control rate 1/dt, `run.dt`) on the
robot's fresh own state and its peers' rows as its peer model carries them between messages
(which arrive once per period H), and held over the step.

The paper's LbCS law (`LbCS`, the default) is the exception that keeps its compiled path: the
kernel re-evaluates it at every RK4 stage (model.md §8), so a flock without other laws runs
exactly as before. `LbCSSampled` is the same law sampled like any other controller (the fair
baseline for a sampled-data law); `apf` is the second built-in law (agents/laws/apf.py).

A residual law (`ResidualLaw`: a method `residual(knowledge)`) keeps LbCS and adds a correction:
its residual is evaluated once per period, at the tick, on the robot's knowledge, held over the
period and added to the LbCS sigma at every RK4 stage (the compiled path; `LbCSResidual`, the
built-in `lbcs-residual`, adds a constant). It is what a learning environment's residual
action is (trailerflock.env): the robot's own correction, which its peers do not know, so an
agent models a peer under a residual law as plain LbCS.

A scenario names a robot's law by a built-in name or a dotted path `package.module:Class`,
with its parameters as a table (`ControllerSpec`); `build` imports and constructs it. What
goes wrong with a controller is a `ControllerFault` whose `outcome` names the run's ending.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..protocol.messages import FAULT_KINDS
from . import kernel
from .params import FlockParams

LBCS = "lbcs"
RESIDUAL = "lbcs-residual"
OUTCOMES = FAULT_KINDS  # what a ControllerFault ends a run as
MAX_PARAMS = 64


@dataclass(frozen=True)
class Knowledge:
    """What robot `me` knows at `tick` when it chooses sigma for the coming period.

    `state` (7,) is its own true state (x, y, theta1, theta2, v, omega1, omega2; model.md §1);
    `flock` (n, 7) its view of the flock: its own row true, each peer's row as its peer model
    gives it (the last received row under `hold`/`predict`, brought forward to now under
    `compensate`); `ages` (n,) how many ticks old each row's information is (0 for its own).
    `params` are the nominal model's parameters (geometry, gains, limits, targets, offsets,
    obstacles), `ids` the robots' ids."""

    me: int
    tick: int
    t: float
    H: float
    dt: float
    flock: np.ndarray
    ages: np.ndarray
    params: FlockParams
    ids: tuple[str, ...]

    @property
    def state(self) -> np.ndarray:
        return self.flock[self.me]

    @property
    def n(self) -> int:
        return int(self.flock.shape[0])

    @property
    def obstacles(self) -> np.ndarray:
        """(q, 3): x, y, radius of every disc obstacle."""
        return self.params.obstacles

    @property
    def target(self) -> np.ndarray:
        """(p_i1, p_i2, p_i3, p_i4): the leader's fixed target, or a follower's ghost target
        (x_1 - a_i, y_1 - b_i) from its view of the leader (model.md §2), and final headings."""
        p = self.params
        hd = p.headings[self.me]
        if self.me == 0:
            return np.array([p.target[0], p.target[1], hd[0], hd[1]])
        lead, off = self.flock[0], p.offsets[self.me]
        return np.array([lead[0] - off[0], lead[1] - off[1], hd[0], hd[1]])

    @property
    def target_velocity(self) -> np.ndarray:
        """d/dt of the target's position: 0 for the leader, the leader's centre velocity
        (model.md §1) for a follower's ghost target."""
        if self.me == 0:
            return np.zeros(2)
        x, y, th1, _, v, w1, _ = self.flock[0]
        hl = self.params.L1 / 2
        c, s = np.cos(th1), np.sin(th1)
        return np.array([v * c - hl * w1 * s, v * s + hl * w1 * c])


@runtime_checkable
class Controller(Protocol):
    """A control law: sigma (3,) of robot `knowledge.me` for the coming period."""

    def sigma(self, knowledge: Knowledge) -> Any: ...


class LbCS:
    """The paper's law (model.md §5). Not called per tick: a robot under it is integrated by the
    compiled kernel, which re-evaluates it at every RK4 stage. `sigma` gives its value at the
    tick (what `LbCSSampled` holds)."""

    name = LBCS

    def sigma(self, knowledge: Knowledge) -> np.ndarray:
        packed = _packed(knowledge.params)
        return kernel.sigma(knowledge.flock, *packed)[knowledge.me]


@runtime_checkable
class ResidualLaw(Protocol):
    """A correction added to LbCS: residual (3,) of robot `knowledge.me` for the coming period
    (m/s², rad/s², rad/s²), held over it (module docstring)."""

    def residual(self, knowledge: Knowledge) -> Any: ...


def is_residual(law: Any) -> bool:
    """True for a residual law (module docstring): it has a method `residual`."""
    return callable(getattr(law, "residual", None))


@dataclass
class LbCSResidual:
    """LbCS plus the constant residual `r` (3,) (the built-in `lbcs-residual`)."""

    r: tuple[float, float, float] = (0.0, 0.0, 0.0)

    name = RESIDUAL

    def residual(self, knowledge: Knowledge) -> np.ndarray:
        return np.asarray(self.r, dtype=np.float64)


class LbCSSampled(LbCS):
    """The paper's law sampled like every other controller (evaluated at the start of each RK4
    step and held over it): the LbCS baseline under the sampling of a digital controller."""

    name = "lbcs-sampled"


_PACKED: dict[int, tuple] = {}


def _packed(params: FlockParams) -> tuple:
    key = id(params)
    hit = _PACKED.get(key)
    if hit is None or hit[0] is not params:
        hit = (params, params.packed())
        _PACKED.clear()
        _PACKED[key] = hit
    return hit[1]


def builtin_laws() -> dict[str, str]:
    """Built-in law names and the classes they stand for."""
    return {
        LBCS: "trailerflock.agents.controllers:LbCS",
        "lbcs-sampled": "trailerflock.agents.controllers:LbCSSampled",
        RESIDUAL: "trailerflock.agents.controllers:LbCSResidual",
        "apf": "trailerflock.agents.laws.apf:LeaderFollowerAPF",
    }


@dataclass(frozen=True)
class ControllerSpec:
    """A robot's law as a scenario names it: `law` a built-in name (`builtin_laws`) or a
    dotted path `package.module:Class`; `params` the keyword arguments of its constructor."""

    law: str = LBCS
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def is_lbcs(self) -> bool:
        return self.law == LBCS and not self.params

    @property
    def path(self) -> str:
        return builtin_laws().get(self.law, self.law)

    def describe(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{self.law}({args})" if args else self.law

    def as_dict(self) -> dict[str, Any]:
        return {"law": self.law, **dict(self.params)}


def spec_problem(spec: ControllerSpec) -> str | None:
    """Why `spec` cannot name a law (its form only: nothing is imported), or None."""
    if spec.law in builtin_laws():
        return None
    module, sep, name = spec.law.partition(":")
    parts = module.split(".") + name.split(".")
    if not sep or not all(p.isidentifier() for p in parts):
        known = ", ".join(builtin_laws())
        return f"law {spec.law!r} is neither a built-in law ({known}) nor 'package.module:Class'"
    if len(spec.params) > MAX_PARAMS:
        return f"more than {MAX_PARAMS} parameters"
    return None


def law_kind(spec: ControllerSpec) -> str:
    """"lbcs" (the paper's law as it is), "residual" (a residual law: LbCS plus a correction)
    or "sampled" (any other law): what the world needs to know of a robot's law. A dotted
    path's class is imported (not constructed) to tell; one that cannot be imported counts
    as sampled (its agent then ends the run as controller_import)."""
    if spec.is_lbcs:
        return "lbcs"
    try:
        cls = _resolve(spec)
    except Exception:  # noqa: BLE001 - the agent reports it; here it is just not residual
        return "sampled"
    return "residual" if is_residual(cls) else "sampled"


def residual_kinds(ids: Sequence[str], objects: Mapping[int, Any]) -> dict[str, str]:
    """robot id -> "residual" for the law objects of this process that are residual laws (the
    `laws` a Lockstep cannot tell from the scenario's specs when the class cannot be imported)."""
    return {ids[i]: "residual" for i, law in objects.items() if is_residual(law)}


def _resolve(spec: ControllerSpec) -> Any:
    """The class (or factory) `spec.path` names, imported."""
    module, _, name = spec.path.partition(":")
    obj: Any = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


class ControllerFault(Exception):
    """A controller that cannot run: `outcome` (one of OUTCOMES) names the run's ending,
    `robot` the index of the robot whose law failed, the message says what happened."""

    def __init__(self, outcome: str, robot: int, message: str):
        super().__init__(message)
        self.outcome = outcome
        self.robot = robot


def build(spec: ControllerSpec, robot: int = 0, rid: str = "") -> Controller:
    """Import and construct the law `spec` names (robot, rid: the index and id of the robot
    it drives, for the fault)."""
    if spec.is_lbcs:
        return LbCS()
    who = f"robot {rid or robot}'s controller: "
    problem = spec_problem(spec)
    if problem:
        raise ControllerFault("controller_import", robot, who + problem)
    try:
        obj = _resolve(spec)
    except Exception as exc:  # noqa: BLE001 - any failure to import is the same ending
        raise ControllerFault(
            "controller_import", robot,
            f"{who}cannot import {spec.path}: {type(exc).__name__}: {exc}",
        ) from None  # fmt: skip
    try:
        law = obj(**dict(spec.params))
    except Exception as exc:  # noqa: BLE001
        raise ControllerFault(
            "controller_import", robot,
            f"{who}cannot construct {spec.describe()}: {type(exc).__name__}: {exc}",
        ) from None  # fmt: skip
    if not callable(getattr(law, "sigma", None)) and not is_residual(law):
        raise ControllerFault(
            "controller_import", robot,
            f"{who}{spec.path} has no method sigma(knowledge) or residual(knowledge)"
        )
    return law


def spec_of(obj: Any) -> ControllerSpec | None:
    """The spec that rebuilds a controller object in another process: a built-in, a
    ControllerSpec or a law's dotted path as they are; an instance of a dataclass as its class's
    path and its fields; anything else None (it can only run in this process)."""
    if isinstance(obj, ControllerSpec):
        return obj
    if isinstance(obj, str):
        return ControllerSpec(obj)
    cls = type(obj)
    path = f"{cls.__module__}:{cls.__qualname__}"
    name = {known: name for name, known in builtin_laws().items()}.get(path, path)
    if dataclasses.is_dataclass(obj) and "<" not in cls.__qualname__:
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}
        return ControllerSpec(name, fields)
    return ControllerSpec(name) if name != path else None  # a built-in without parameters


def frozen(flock: np.ndarray, ages: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """A Knowledge's arrays: read-only copies of a view (float64) and of its rows' ages (int64;
    None: all 0), which a law may read but not change."""
    seen = np.array(flock, dtype=np.float64)
    seen.flags.writeable = False
    age = np.zeros(len(seen), np.int64) if ages is None else np.array(ages, dtype=np.int64)
    age.flags.writeable = False
    return seen, age


def fresh(law: Controller) -> Controller:
    """An independent copy of a law object (a peer's model must not share its state)."""
    return copy.deepcopy(law)


def sigma_of(
    law: Controller, knowledge: Knowledge, name: str, what: str = "sigma"
) -> np.ndarray:
    """`law.sigma(knowledge)` (or its `what` method, e.g. "residual") checked: 3 finite floats,
    else a ControllerFault naming `name`."""
    me = knowledge.me
    who = f"robot {knowledge.ids[me]}'s controller {name}"
    try:
        out = getattr(law, what)(knowledge)
    except Exception as exc:  # noqa: BLE001 - the law's own failure ends the run, named
        raise ControllerFault(
            "controller_error", me,
            f"{who} raised {type(exc).__name__}: {exc} at t = {knowledge.t:g}",
        ) from None  # fmt: skip
    try:
        sig = np.asarray(out, dtype=np.float64)
    except (TypeError, ValueError):
        sig = None
    if sig is None or sig.shape != (3,):
        shape = "not numbers" if sig is None else f"shape {sig.shape}"
        raise ControllerFault(
            "controller_shape", me,
            f"{who} returned {shape}, expected 3 accelerations at t = {knowledge.t:g}",
        )  # fmt: skip
    if not np.isfinite(sig).all():
        raise ControllerFault(
            "controller_nonfinite", me,
            f"{who} returned a non-finite {what} {sig.tolist()} at t = {knowledge.t:g}",
        )  # fmt: skip
    return sig
