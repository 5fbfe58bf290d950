"""trailerflock as a learning environment: PettingZoo, Gymnasium and a vectorized form
(docs/env.md). Needs the `env` extra: pip install 'trailerflock[env]'."""

from __future__ import annotations

import importlib
from typing import Any

_NAMES = {
    "FlockParallelEnv": "trailerflock.env.parallel",
    "FlockEnv": "trailerflock.env.single",
    "FlockVectorEnv": "trailerflock.env.vector",
    "Episode": "trailerflock.env.episode",
    "PolicyLaw": "trailerflock.env.observation",
    "Reward": "trailerflock.env.reward",
    "StepData": "trailerflock.env.reward",
    "layout": "trailerflock.env.observation",
    "encode": "trailerflock.env.observation",
}


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        try:
            module = importlib.import_module(_NAMES[name])
        except ModuleNotFoundError as exc:
            if exc.name in ("gymnasium", "pettingzoo"):
                raise ImportError(f"trailerflock.env needs {exc.name}: pip install "
                                  "'trailerflock[env]'") from None  # fmt: skip
            raise
        return getattr(module, name)
    raise AttributeError(f"module 'trailerflock.env' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_NAMES])
