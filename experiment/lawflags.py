"""The controller flags of `trailerflock run`, `sweep` and `margin` (docs/controllers.md).

`--controller LAW` gives every robot the law LAW, `--controller A3=LAW` robot A3 alone (both
repeatable; later ones win); LAW is a built-in name (`lbcs`, `lbcs-sampled`, `apf`) or a dotted
path `package.module:Class`. `--law-param KEY=VALUE` (repeatable) passes a parameter to every
law named by --controller (VALUE read as a TOML value: 0.5, true, "text", [1, 2])."""

from __future__ import annotations

import argparse
import tomllib

from ..agents.controllers import ControllerSpec, builtin_laws
from ..scenario import Scenario, ScenarioError


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller", action="append", metavar="[ROBOT=]LAW", default=[],
        help="control law of every robot (or of ROBOT): a built-in "
        f"({', '.join(builtin_laws())}) or package.module:Class (default: the scenario's)",
    )  # fmt: skip
    p.add_argument(
        "--law-param", action="append", metavar="KEY=VALUE", default=[],
        help="a parameter of the laws given by --controller (VALUE as TOML: 0.5, true, \"s\")",
    )  # fmt: skip


def _param(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ScenarioError(f"--law-param {text!r}: expected KEY=VALUE")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # a bare word is a string
    return key.strip(), parsed


def controllers_from_args(sc: Scenario, args: argparse.Namespace) -> Scenario:
    """`sc` with the laws of --controller (and --law-param) applied."""
    given = getattr(args, "controller", None) or []
    params = dict(_param(t) for t in getattr(args, "law_param", None) or [])
    if params and not given:
        raise ScenarioError("--law-param needs --controller (the law it is a parameter of)")
    laws: dict[str, ControllerSpec] = {}
    for text in given:
        robot, sep, law = text.partition("=")
        if not sep:
            robot, law = "*", text
        robot, law = robot.strip(), law.strip()
        if not law:
            raise ScenarioError(f"--controller {text!r}: expected LAW or ROBOT=LAW")
        laws[robot] = ControllerSpec(law, params)
    if "*" in laws:  # the default first, then the robots named after it
        laws = {"*": laws.pop("*"), **laws}
    return sc.with_controllers(laws) if laws else sc
