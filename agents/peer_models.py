"""The peer models, registered: how an agent advances its view of the flock over one period H.

Each model is one `PeerModelSpec` entry below, declared once: its name, the code of its case in
`agent_period` (agents/_kernel.c, the one compiled body that both the agents' path and the
fast path run), and its traits, which every other module asks instead of testing names:

- `peers`: what it does with the peer rows over the period: moves them by the whole flock's
  closed loop (`CLOSED_LOOP`), holds them (`HELD`) or dead-reckons them at their reported
  velocities (`DEAD_RECKONED`). Only a closed-loop model needs its peers' control laws.
- `forwards`: brings every stale row forward to the present first (`Compensate`).
- `inflates`: grows the protective discs by what the stalest row can be off.
- `stale_predictions`: a robot-robot overlap met inside an agent's integration from a stale
  view ends the run as `prediction`, not `contact` (world/rules.py `outcome_of`).
- `exact_when_current`: when every row of every view is current, every agent integrated the
  true flock: the world may take its views as exact (rules.views_exact, Lockstep.exact: such
  overlaps are contacts and P is logged as 0), and the fast path steps the flock once.
- `shortcut`: with ideal links one centralized step is every agent's (inprocess.CentralFlock).
- `fast_path`: experiment/fastpath.py runs it over constant-delay links.

docs/extending.md §2 is the recipe for a new model; docs/design.md describes the built-ins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .stepping import CLOSED_LOOP, DEAD_RECKONED, HELD, Compensate, PeerModel, Stateless, Stepper

__all__ = ["CLOSED_LOOP", "DEAD_RECKONED", "HELD", "PEER_MODELS", "REGISTRY", "PeerModelSpec",
           "get", "make_peer_model", "register"]  # fmt: skip


@dataclass(frozen=True)
class PeerModelSpec:
    """One registered peer model: its name, its C code, its traits (module docstring)."""

    name: str
    code: int  # its case in agent_period (agents/_kernel.c)
    peers: str = CLOSED_LOOP
    forwards: bool = False
    inflates: bool = False
    stale_predictions: bool = True
    exact_when_current: bool = True
    shortcut: bool = False
    fast_path: bool = True

    @property
    def closed_loop(self) -> bool:
        """True if it integrates its peers by their control laws (it needs their laws)."""
        return self.peers == CLOSED_LOOP

    def make(self, stepper: Stepper, me: int) -> PeerModel:
        """Agent `me`'s instance of the model, ready to advance views."""
        factory: Callable[..., PeerModel] = Compensate if self.forwards else Stateless
        return factory(stepper, me, self)


REGISTRY: dict[str, PeerModelSpec] = {}


def register(model: PeerModelSpec) -> PeerModelSpec:
    """Add `model` to the registry (names and codes are unique)."""
    if model.name in REGISTRY or any(m.code == model.code for m in REGISTRY.values()):
        raise ValueError(f"peer model {model.name!r} (code {model.code}) is registered already")
    REGISTRY[model.name] = model
    return model


# the built-ins (design.md, "Time stepping"); what each does is its case of agent_period
register(PeerModelSpec("predict", 0, shortcut=True))
register(PeerModelSpec("hold", 1, peers=HELD, exact_when_current=False))
register(PeerModelSpec("compensate", 2, forwards=True))
register(PeerModelSpec("inflate", 3, forwards=True, inflates=True))
register(PeerModelSpec("extrapolate", 4, peers=DEAD_RECKONED, exact_when_current=False))

PEER_MODELS = tuple(REGISTRY)  # every name, in registration order


def get(name: str) -> PeerModelSpec:
    """The registered model `name`; ValueError naming the choices otherwise."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown peer model {name!r}; expected one of {PEER_MODELS}") from None


def make_peer_model(name: str, stepper: Stepper, me: int) -> PeerModel:
    """Agent `me`'s peer model `name` (one of PEER_MODELS), ready to advance views."""
    return get(name).make(stepper, me)
