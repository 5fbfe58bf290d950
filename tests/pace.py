"""Time bounds relative to this machine's pace, so that no test depends on the machine's speed.

A test that says "it ends within N seconds" (a process noticed gone, a run recovered, a CLI that
gives up) means N on the machine the bound was set on; `within(N)` is N stretched by how much
slower this machine is now, measured once per session as the best of three starts of a Python
process importing the world's and the agent's nodes (what those bounds are mostly made of),
against REFERENCE_S, the same on the reference machine. It is never below N: a fast machine keeps
the bound as written. Rates are handled the same way in tests/test_realtime.py (a fraction of
the lockstep capacity measured first).
"""

from __future__ import annotations

import subprocess
import sys
import time
from functools import cache

REFERENCE_S = 0.4
"""Seconds of `python -c "import trailerflock.world.node, trailerflock.agents.node"` on the
reference machine where the bounds were set (2 cores, 2026-12: 0.37-0.52 s at load 3, 1.3-1.8 s
at load 6.5)."""

IMPORT = "import trailerflock.world.node, trailerflock.agents.node"


def _start() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", IMPORT], check=True, timeout=300)
    return time.perf_counter() - t0


@cache
def slowdown() -> float:
    """How many times slower than the reference machine this one is now (at least 1)."""
    return max(1.0, min(_start() for _ in range(3)) / REFERENCE_S)


def within(seconds: float) -> float:
    """`seconds`, a bound set on the reference machine, at this machine's pace."""
    return seconds * slowdown()
