"""Advancing robots over one communication period H: the two peer models of design.md.

- `predict`: integrate the whole flock's closed loop from the agent's view, keep its own row.
  With no delay every agent computes the centralized RK4 solution bit for bit.
- `hold`: peers frozen at their last received state; only the agent's own robot moves.

Both re-evaluate sigma at every RK4 stage (model.md §8) and check every barrier after every
RK4 step, so a contact between two ticks is caught, not skipped over.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from . import kernel
from .params import FlockParams

PEER_MODELS = ("predict", "hold")


@dataclass(frozen=True)
class Step:
    """The outcome of one period: the integrated flock, the sigma applied at its start, and the
    first RK4 step (if any) at which the integrated flock left the domain of L."""

    state: np.ndarray  # (n, 7); under 'hold' only the agent's own row changed
    sigma: np.ndarray  # (n, 3) sigma at the start of the period
    bad_step: int  # index of the first RK4 step outside the domain of L, or -1
    bad_state: np.ndarray | None  # the state right after that step


class Stepper:
    """Advances views of the flock over H with the run's dt; holds the packed parameters."""

    def __init__(self, params: FlockParams, dt: float, substeps: int):
        self.params = params
        self.packed = params.packed()
        self.dt = float(dt)
        self.substeps = int(substeps)
        n = params.n
        self._all = np.ones(n, dtype=np.bool_)
        self._only = [np.eye(n, dtype=np.bool_)[i] for i in range(n)]

    def flock(self, view: np.ndarray) -> Step:
        """The centralized step: every robot integrated from `view` (the 'predict' model)."""
        return self._run(view, self._all)

    def advance(self, view: np.ndarray, me: int, peer_model: str) -> Step:
        """Robot `me`'s step from its view under `peer_model` ('predict' or 'hold')."""
        if peer_model == "predict":
            return self._run(view, self._all)
        if peer_model == "hold":
            return self._run(view, self._only[me])
        raise ValueError(f"unknown peer model {peer_model!r}; expected one of {PEER_MODELS}")

    def _run(self, view: np.ndarray, moving: np.ndarray) -> Step:
        s0 = np.ascontiguousarray(view, dtype=np.float64)
        s, sg, bad, s_bad = kernel.rk4(s0, *self.packed, moving, self.dt, self.substeps, True)
        return Step(state=s, sigma=sg, bad_step=int(bad), bad_state=s_bad if bad >= 0 else None)

    def sigma(self, state: np.ndarray) -> np.ndarray:
        return kernel.sigma(np.ascontiguousarray(state, dtype=np.float64), *self.packed)

    def lyapunov(self, state: np.ndarray) -> float:
        return float(kernel.lyapunov(np.ascontiguousarray(state, dtype=np.float64), *self.packed))

    def clearances(self, state: np.ndarray) -> np.ndarray:
        sc, _, _, obst = self.packed
        return kernel.clearances(np.ascontiguousarray(state, dtype=np.float64), sc, obst)


class PeerModel(Protocol):
    """How one agent advances over a period from its view of the flock.

    `view` (n, 7) is the flock as the agent knows it at `tick` (its own row true), `used` (n,)
    the tick of each row. Models may keep state between calls (e.g. the history of views)."""

    def advance(self, view: np.ndarray, used: np.ndarray, tick: int) -> Step: ...


@dataclass
class _Stateless:
    stepper: Stepper
    me: int
    name: str

    def advance(self, view: np.ndarray, used: np.ndarray, tick: int) -> Step:
        return self.stepper.advance(view, self.me, self.name)


def make_peer_model(name: str, stepper: Stepper, me: int) -> PeerModel:
    """Agent `me`'s peer model `name` (one of PEER_MODELS), ready to advance views."""
    if name not in PEER_MODELS:
        raise ValueError(f"unknown peer model {name!r}; expected one of {PEER_MODELS}")
    return _Stateless(stepper, me, name)


def warm_up() -> None:
    """Compile or load every kernel once (call before timing, or before spawning processes)."""
    kernel.warm_up()
