"""Helpers shared by the tests: built-in scenarios as dicts, random feasible states."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np

from trailerflock.agents.lyapunov import domain_violations


def builtin_dict(name: str = "arrowhead") -> dict:
    text = (resources.files("trailerflock.world.scenarios") / f"{name}.toml").read_text()
    return tomllib.loads(text)


def random_feasible_state(p, rng: np.random.Generator, spread: float = 1.0) -> np.ndarray:
    """A random state inside the domain of L: robots scattered around a grid, random speeds."""
    n = p.n
    for _ in range(10_000):
        s = np.zeros((n, 7))
        base = np.array([[30.0 + 6.0 * (i % 3), 10.0 + 5.0 * (i // 3)] for i in range(n)])
        s[:, :2] = base + rng.normal(0, spread, (n, 2))
        s[:, 2] = rng.uniform(-np.pi, np.pi, n)
        s[:, 3] = s[:, 2] + rng.uniform(-0.9, 0.9, n) * p.theta_max
        s[:, 4] = rng.uniform(-0.9, 0.9, n) * p.v_max
        w1 = p.omega1_max if np.isfinite(p.omega1_max) else 2.0
        s[:, 5] = rng.uniform(-0.9, 0.9, n) * w1
        s[:, 6] = rng.uniform(-0.9, 0.9, n) * p.omega2_max
        if not domain_violations(s, p):
            return s
    raise RuntimeError("no feasible random state found")
