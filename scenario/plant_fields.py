"""The plant fields, declared once (docs/scenario-format.md [plant], docs/model.md §9).

One `PlantField` per [plant] key, in the order of the docs: its shape, unit, default, bound,
whether its sign may alternate, its CLI help, margin's default bracket (`knob`), what it does
to the robot (`role`) and the slots it fills in the C plant parameters (`slots`). Everything
else is derived from this table: the dataclasses (scenario.PlantSpec / PlantOverride,
agents.plant.RobotPlant), the TOML reader and writer, the CLI flags, margin's plant knobs, the
result columns, the C layout (`header()`, checked in as agents/_plant_layout.h) and the
[plant] table of docs/scenario-format.md (`docs_table()`).

This module imports nothing of the project: every layer may read it. Adding a plant term:
docs/extending.md §3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

LARGER, SMALLER = "larger", "smaller"  # which way a knob is harsher
LINEAR, GEOMETRIC = "linear", "geometric"  # how margin bisects a knob's bracket

# what a field does to its robot (agents.plant.RobotPlant's properties read it)
DISTURBANCE = "disturbance"  # an additive acceleration disturbance (RobotPlant.disturbed)
SHAPE = "shape"  # shapes another term; no effect on its own (correlation_time)
ACTUATOR = "actuator"  # the actuator is not the identity (RobotPlant.actuated)
GEOMETRY = "geometry"  # the true lengths differ (RobotPlant.mismatched)
PEERS = "peers"  # what peers receive of the robot (RobotPlant.noisy)
ROLES = (DISTURBANCE, SHAPE, ACTUATOR, GEOMETRY, PEERS)


@dataclass(frozen=True)
class Bound:
    """What one component of a field must be: above `lower` (strictly when `open`), or inf
    when `inf_ok`; `text` is the error's words ("... must not be negative, got -1.0")."""

    lower: float
    open: bool
    inf_ok: bool
    text: str

    def problem(self, x: float) -> str | None:
        """The error text for component value `x` (None: within the bound)."""
        if self.inf_ok and x == math.inf:
            return None
        if x < self.lower or (self.open and x == self.lower):
            return f"{self.text}, got {x}"
        return None


NONNEGATIVE = Bound(0.0, False, False, "must not be negative")
ABOVE_MINUS_ONE = Bound(-1.0, True, False, "must be greater than -1")
POSITIVE_OR_INF = Bound(0.0, True, True, "must be positive (or inf: no limit)")
ANY = Bound(-math.inf, False, False, "")


@dataclass(frozen=True)
class Knob:
    """margin's default bracket for a field: [low, high], bisected linearly or geometrically
    (then low > 0), harsher LARGER or SMALLER (the search runs from the mildest end)."""

    low: float
    high: float
    scale: str = LINEAR
    harsher: str = LARGER


@dataclass(frozen=True)
class Slot:
    """`size` consecutive doubles of the C plant parameters (agents/_plant_layout.h: P_<name>),
    packed by agents.plant.plant_vector: the field's value as it is, unless agents/plant.py
    derives the slot (e.g. GAIN = 1 + gain_error)."""

    name: str
    size: int = 1


@dataclass(frozen=True)
class PlantField:
    """One [plant] key (also the result column and margin's knob name).

    size: 1, 3 (per component of (v', omega1', omega2')) or 7 (pose_noise: x, y, theta1,
    theta2, v, omega1, omega2); fill: how many leading components one number sets (the rest
    keep the default 0), and the shortest list accepted besides `size` (pose_noise: 4);
    default: each component's value when unset (the field then has no effect)."""

    key: str
    size: int
    unit: str  # "1": dimensionless
    default: float
    bound: Bound
    alternating: bool  # may be listed in [plant] `alternate` (signed: + even robots, - odd)
    role: str
    help: str  # the CLI flag's help
    knob: Knob | None = None
    slots: tuple[Slot, ...] = ()
    fill: int = 0  # 0: size
    doc_unit: str = ""  # the unit column of docs/scenario-format.md's [plant] table
    doc: str = ""  # its meaning column

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"plant field {self.key}: unknown role {self.role!r}")

    @property
    def flag(self) -> str:
        """The CLI flag: --key with '_' as '-' (--L1-error keeps its capital)."""
        return "--" + self.key.replace("_", "-")

    @property
    def value_type(self) -> type:
        """The type of a value: a float, or a tuple of `size` floats."""
        return float if self.size == 1 else tuple[float, ...]

    @property
    def filled(self) -> int:
        """Components one number sets."""
        return self.fill or self.size

    @property
    def lengths(self) -> tuple[int, ...]:
        """List lengths accepted in TOML ((): a number only)."""
        if self.size == 1:
            return ()
        return (self.filled, self.size) if self.filled != self.size else (self.size,)

    @property
    def neutral(self) -> float | tuple[float, ...]:
        """The value with no effect: a number, or a tuple of `size` numbers."""
        return self.default if self.size == 1 else (self.default,) * self.size

    def expand(self, x: float) -> float | tuple[float, ...]:
        """One number as the field's value (the first `filled` components, the rest default)."""
        if self.size == 1:
            return x
        return (x,) * self.filled + (self.default,) * (self.size - self.filled)

    def compact(self, value: float | tuple[float, ...]) -> float | list[float]:
        """A value as written to TOML: one number when it is what one number gives, the
        shortest accepted list otherwise."""
        if self.size == 1 or not isinstance(value, tuple):
            return value
        short = value[: self.filled]
        if any(x != self.default for x in value[self.filled :]):
            return list(value)
        return short[0] if len(set(short)) == 1 else list(short)

    def differs(self, value: float | tuple[float, ...]) -> bool:
        """True when `value` has an effect (some component is not the default)."""
        xs = value if isinstance(value, tuple) else (value,)
        return any(x != self.default for x in xs)


_ACC = "m/s^2, rad/s^2"  # (v', omega1', omega2')

PLANT_FIELDS: tuple[PlantField, ...] = (
    PlantField(
        "disturbance_std", 3, _ACC, 0.0, NONNEGATIVE, False, DISTURBANCE,
        "std of the acceleration disturbance on (v', omega1', omega2') (m/s^2, rad/s^2,"
        " rad/s^2), >= 0: one number or three, comma-separated",
        Knob(1e-3, 1.0, GEOMETRIC), (Slot("STD", 3),),
        doc_unit="triple, m/s², rad/s², rad/s²; ≥ 0",
        doc=(
            "standard deviation of the acceleration disturbance w on (v', omega1', omega2'), held"
            " over each RK4 step"
        ),
    ),
    PlantField(
        "disturbance_bias", 3, _ACC, 0.0, ANY, True, DISTURBANCE,
        "constant part of the disturbance, any sign: one number or three",
        Knob(0.0, 0.5), (Slot("BIAS", 3),),
        doc_unit="triple, same units; any sign",
        doc="constant part of w",
    ),
    PlantField(
        "correlation_time", 1, "s", 0.0, NONNEGATIVE, False, SHAPE,
        "s, >= 0: 0 white per RK4 step, > 0 Ornstein-Uhlenbeck with this correlation time",
        Knob(0.02, 100.0, GEOMETRIC), (Slot("INNOV", 3), Slot("RHO"), Slot("MODE")),
        doc_unit="s, ≥ 0",
        doc=(
            "0: the noise is white (independent per RK4 step); > 0: Ornstein-Uhlenbeck with this"
            " correlation time"
        ),
    ),
    PlantField(
        "lag", 1, "s", 0.0, NONNEGATIVE, False, ACTUATOR,
        "first-order actuation lag tau, s: 0 (none) or >= dt/2",
        Knob(0.01, 5.0, GEOMETRIC), (Slot("TAU"),),  # low >= dt / 2
        doc_unit="s: 0 or ≥ dt/2",
        doc=(
            "first-order actuation lag tau: a' = (c − a) / tau (0: none; a shorter lag than dt/2"
            " is refused, RK4 would not resolve it)"
        ),
    ),
    PlantField(
        "gain_error", 3, "1", 0.0, ABOVE_MINUS_ONE, True, ACTUATOR,
        "actuator gain error eps, applied = (1 + eps) sigma, each > -1: one number or three",
        Knob(0.0, 1.0), (Slot("GAIN", 3),),
        doc_unit="triple, each > −1",
        doc="actuator gain error eps: c = (1 + eps) sigma",
    ),
    PlantField(
        "saturation", 3, _ACC, math.inf, POSITIVE_OR_INF, False, ACTUATOR,
        "limit on |applied acceleration| per component, > 0 (inf: none): one number or three",
        Knob(1e-2, 10.0, GEOMETRIC, SMALLER), (Slot("LIM", 3),),
        doc_unit="triple, each > 0 or `inf`",
        doc="limit on \\|c\\| per component (TOML `inf`: none)",
    ),
    PlantField(
        "deadband", 3, _ACC, 0.0, NONNEGATIVE, False, ACTUATOR,
        "actuator dead band d per component, >= 0: applied = sign(c) max(|c| - d, 0) of the"
        " clipped command c (0: none): one number or three",
        Knob(1e-6, 1.0, GEOMETRIC), (Slot("BAND", 3),),  # margins 1.2e-5..0.46 (built-ins)
        doc_unit="triple, m/s², rad/s², rad/s²; ≥ 0",
        doc=(
            "actuator dead band d on the clipped command: sign(c) max(\\|c\\| − d, 0), continuous"
            " (0: none)"
        ),
    ),
    PlantField(
        "L1_error", 1, "1", 0.0, ABOVE_MINUS_ONE, True, GEOMETRY,
        "relative tractor length error: true L1 = (1 + this) L1, > -1",
        Knob(0.0, 0.5), (Slot("HL"),),
        doc_unit="relative, > −1",
        doc=(
            "true tractor length (1 + L1_error) L1 (the kinematics and the world's contact checks"
            " use it)"
        ),
    ),
    PlantField(
        "L2_error", 1, "1", 0.0, ABOVE_MINUS_ONE, True, GEOMETRY,
        "relative trailer length error: true L2 = (1 + this) L2, > -1",
        Knob(0.0, 0.5),
        doc_unit="relative, > −1",
        doc="true trailer length (1 + L2_error) L2",
    ),
    PlantField(
        "pose_noise", 7, "m, rad", 0.0, NONNEGATIVE, False, PEERS,
        "std of what peers receive of each robot, >= 0: one number (on x, y, theta1 and theta2),"
        " 4 (x, y, theta1, theta2) or 7 (+ v, omega1, omega2), comma-separated",
        Knob(1e-4, 1.0, GEOMETRIC), fill=4,
        doc_unit="m, m, rad, rad (m/s, rad/s, rad/s); ≥ 0",
        doc=(
            "std of the Gaussian noise on what every peer receives of this robot: one number (the"
            " same on x, y, theta1, theta2), 4 numbers (x, y, theta1, theta2) or 7 (and v, omega1,"
            " omega2); the rates' noise is 0 unless 7 are given"
        ),
    ),
)  # fmt: skip

FIELDS: dict[str, PlantField] = {f.key: f for f in PLANT_FIELDS}
PLANT_KEYS: tuple[str, ...] = tuple(FIELDS)
ALTERNATING: tuple[str, ...] = tuple(f.key for f in PLANT_FIELDS if f.alternating)


def layout() -> tuple[tuple[str, int, int], ...]:
    """(slot name, offset, size) of the C plant parameters, in the table's order."""
    out, at = [], 0
    for f in PLANT_FIELDS:
        for s in f.slots:
            out.append((s.name, at, s.size))
            at += s.size
    return tuple(out)


HEADER = Path(__file__).resolve().parents[1] / "agents" / "_plant_layout.h"
N_PLANT = sum(size for _, _, size in layout())
OFFSETS: dict[str, int] = {name: at for name, at, _ in layout()}


def header() -> str:
    """agents/_plant_layout.h: the C plant parameters' offsets (P_<slot>) and count N_PLANT."""
    lines = [
        "/* Generated by `python -m trailerflock.scenario.plant_fields` from the plant-field table",
        " * (scenario/plant_fields.py); do not edit. Offsets of the plant parameters (N_PLANT",
        " * doubles per robot) that agents/plant.py packs and agents/_kernel.c reads. */",
        "#ifndef TRAILERFLOCK_PLANT_LAYOUT_H",
        "#define TRAILERFLOCK_PLANT_LAYOUT_H",
    ]
    for f in PLANT_FIELDS:
        for s in f.slots:
            lines.append(f"#define P_{s.name} {OFFSETS[s.name]} /* {f.key}, {s.size} */")
    lines += [f"#define N_PLANT {N_PLANT}", "#endif", ""]
    return "\n".join(lines)


DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md"
DOCS_BEGIN = "<!-- plant-fields: generated by `python -m trailerflock.scenario.plant_fields` -->"
DOCS_END = "<!-- /plant-fields -->"


def docs_table() -> str:
    """docs/scenario-format.md's [plant] table (between DOCS_BEGIN and DOCS_END)."""
    keys = ", ".join(f"`{k}`" for k in ALTERNATING)
    rows = [
        "| key | unit | default | meaning |",
        "| --- | --- | --- | --- |",
        "| `seed` | integer in [0, 2^63) | 0 | seed of the disturbance and pose-noise draws"
        " (`comm.seed` seeds the links') |",
    ]
    for f in PLANT_FIELDS:
        default = "`inf`" if f.default == math.inf else f"{f.default:g}"
        rows.append(f"| `{f.key}` | {f.doc_unit} | {default} | {f.doc} |")
    rows.append(
        f"| `alternate` | list of keys | `[]` | keys of {keys} whose sign alternates: robot k of"
        " the scenario (k from 0, the leader first) gets +value for even k and −value for odd k |"
    )
    return "\n".join(rows)


def with_docs_table(text: str) -> str:
    """`text` (docs/scenario-format.md) with its generated block replaced by `docs_table()`."""
    a = text.index(DOCS_BEGIN) + len(DOCS_BEGIN)
    b = text.index(DOCS_END)
    return text[:a] + "\n" + docs_table() + "\n" + text[b:]


def main(argv: list[str] | None = None) -> None:
    """Write agents/_plant_layout.h next to agents/_kernel.c and the [plant] table of
    docs/scenario-format.md (the source tree's copies); with one argument, only the header, to
    that path."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if args:
        Path(args[0]).write_text(header())
        print(f"wrote {args[0]}")
        return
    HEADER.write_text(header())
    DOCS.write_text(with_docs_table(DOCS.read_text()))
    print(f"wrote {HEADER} and the table of {DOCS}")


if __name__ == "__main__":
    main()
