"""trailerflock: a flock of steerable 1-trailer robots under the Lyapunov-based control scheme.

`import trailerflock` gives the Python API (see the README). Names are loaded on first use, so
that importing a subpackage (an agent process imports `trailerflock.agents.node`) stays lean.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_API = {}  # name -> module that defines it; filled by the experiment layer's API


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'trailerflock' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
