"""trailerflock.scenario: the scenario format every process reads (docs/scenario-format.md).

A scenario fixes the robots, their start states, the formation, the target, the obstacles, the
time stepping, the communication settings and the plant. It sits just above the numerical core,
so agents, world, recorder and the experiment layer all import it without reaching upward.

Names are loaded from `format` on first use: `plant_fields` (the plant-field table) sits at the
bottom of the import graph, and the numerical core (agents.plant) reads it without loading the
format, which itself imports the core.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ALTERNATING",
    "PEER_MODELS",
    "PLANT_KEYS",
    "Comm",
    "Gains",
    "Geometry",
    "InputError",
    "Limits",
    "Link",
    "Obstacle",
    "PlantOverride",
    "PlantSpec",
    "RefereeSpec",
    "Robot",
    "Scenario",
    "ScenarioError",
    "Target",
    "builtin_names",
    "from_dict",
    "load",
    "loads",
    "plant_profiles",
    "read_plant_file",
    "to_dict",
    "to_toml",
    "true_contacts",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module(f"{__name__}.format"), name)
    if name in ("format", "generate", "plant_fields"):  # a submodule not yet imported
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
