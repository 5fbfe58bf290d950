"""The plant flags of `trailerflock run`, `sweep` and `margin`: the [plant] section from the
command line (docs/scenario-format.md).

`--plant FILE|PROFILE` first replaces the scenario's [plant] section with a plant file's (a
built-in profile such as `realistic`, or a TOML file holding a [plant] table); each flag then
sets one key for every robot (keys in the section's `alternate` list keep alternating in sign).
Values are parsed here, as text, so that a bad one is one error line naming the flag."""

from __future__ import annotations

import argparse

from ..scenario import Scenario, ScenarioError
from ..scenario.plant_fields import PLANT_FIELDS


def _dest(key: str) -> str:
    return f"plant_{key}"


def add_plant_arguments(p: argparse.ArgumentParser) -> None:
    """The plant flags, as their own group of `p`'s help."""
    g = p.add_argument_group(
        "plant (how the robots really move; docs/scenario-format.md [plant], default: the"
        " scenario's)"
    )
    g.add_argument(
        "--plant",
        metavar="FILE|PROFILE",
        help="replace the scenario's [plant] section by that of a TOML file holding a [plant]"
        " table, or of a built-in profile (realistic, mild); the flags below then set single keys",
    )
    for f in PLANT_FIELDS:  # one flag per row of the plant-field table
        metavar = "X[,X...]" if f.size > 1 else "X"  # a triple or more takes a comma list
        g.add_argument(f.flag, dest=_dest(f.key), metavar=metavar, help=f.help)
    g.add_argument(
        "--plant-seed",
        metavar="INT",
        help="seed of the disturbance and pose-noise draws (run: the plant's, --seed is the"
        " links'; sweep and margin refuse it: their seed drives both)",
    )


def _text(text: str, limit: int = 60) -> str:
    """A flag's text as it is quoted in an error line (cut to stay one readable line)."""
    quoted = repr(text)
    return quoted if len(quoted) <= limit else quoted[: limit - 3] + "..."


def numbers(flag: str, text: str) -> float | list[float]:
    """A flag's value: one number, or a comma list of them (ScenarioError naming the flag);
    `inf` and `nan` pass as numbers, for the scenario's check to accept or name."""
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise ScenarioError(
            f"{flag} must be a number or a comma-separated list of numbers, got {_text(text)}"
        ) from None
    return values[0] if len(values) == 1 else values


def plant_from_args(sc: Scenario, args: argparse.Namespace) -> Scenario:
    """`sc` with the plant flags applied, each validated like TOML; an error names the flag."""
    profile = getattr(args, "plant", None)
    if profile is not None:
        try:
            sc = sc.with_plant_file(profile)
        except ScenarioError as exc:
            raise ScenarioError(f"--plant {_text(profile)}: {exc}") from None
    settings: list[tuple[str, str, str, object]] = []  # flag, its text, key, value
    for f in PLANT_FIELDS:
        text = getattr(args, _dest(f.key), None)
        if text is not None:
            settings.append((f.flag, text, f.key, numbers(f.flag, text)))
    seed = getattr(args, "plant_seed", None)
    if seed is not None:
        try:
            settings.append(("--plant-seed", seed, "seed", int(seed)))
        except ValueError:
            raise ScenarioError(f"--plant-seed must be an integer, got {_text(seed)}") from None
    for flag, text, key, value in settings:  # one at a time: the error names the flag at fault
        try:
            sc = sc.with_plant(**{key: value})
        except ScenarioError as exc:
            raise ScenarioError(f"{flag} {_text(text)}: {exc}") from None
    return sc
