"""trailerflock.scenario: the scenario format every process reads (docs/scenario-format.md).

A scenario fixes the robots, their start states, the formation, the target, the obstacles, the
time stepping and the communication settings. It sits just above the numerical core, so agents,
world, recorder and the experiment layer all import it without reaching upward.
"""

from .format import (
    PEER_MODELS,
    Comm,
    Gains,
    Geometry,
    InputError,
    Limits,
    Link,
    Obstacle,
    Robot,
    Scenario,
    ScenarioError,
    Target,
    builtin_names,
    from_dict,
    load,
    loads,
    to_dict,
    to_toml,
)

__all__ = [
    "PEER_MODELS",
    "Comm",
    "Gains",
    "Geometry",
    "InputError",
    "Limits",
    "Link",
    "Obstacle",
    "Robot",
    "Scenario",
    "ScenarioError",
    "Target",
    "builtin_names",
    "from_dict",
    "load",
    "loads",
    "to_dict",
    "to_toml",
]
