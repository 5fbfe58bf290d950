"""trailerflock: a flock of steerable 1-trailer robots under the Lyapunov-based control scheme.

`import trailerflock` gives the Python API (see the README). Names are loaded on first use, so
that importing a subpackage (an agent process imports `trailerflock.agents.node`) stays lean.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_API = {  # name -> module that defines it (the experiment layer's API)
    name: "trailerflock.experiment.api"
    for name in (
        "ExperimentError",
        "GeneratorError",
        "InputError",
        "OptionError",
        "Result",
        "RunFolderError",
        "RunOptions",
        "Scenario",
        "ScenarioError",
        "StudyResult",
        "SweepResult",
        "as_scenario",
        "builtin_names",
        "from_dict",
        "generate",
        "generate_one",
        "load",
        "loads",
        "margin",
        "open_run",
        "options",
        "run",
        "run_with",
        "study",
        "sweep",
        "to_dict",
        "to_toml",
    )
}


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'trailerflock' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
