"""What every environment of this package is built from: the scenario (or a family drawn per
seed), the learning robots, the action form and bounds, the other robots' laws, the reward,
the rendering; and the scenario of each episode's seed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..experiment.api import OptionError, as_scenario, with_laws
from ..scenario import Scenario
from . import observation
from .episode import MODES, Episode
from .reward import Reward, StepData

RENDER_MODES = ("rerun",)
ScenarioSource = Scenario | str | Path | dict | Callable[[int], Scenario]


class Setup:
    """`scenario`: a Scenario, a built-in name, a TOML path, a dict, or a callable seed ->
    Scenario (e.g. `lambda s: tf.generate_one("discs", 0, s)`: a new scenario per episode).
    `robots`: the ids of the learning robots (default every robot). `action`: "residual" or
    "sigma" (Episode). `bound` (3,): |action| limits, m/s², rad/s², rad/s² (default the
    scenario's [referee] rise: what the world accepts of a robot's motion); actions are clipped
    to them. `controllers`: robot id or "*" -> the law of a robot that does not learn (as
    `tf.run`). `reward`: callable StepData -> n numbers or {id: number} (default `Reward()`).
    `render_mode` "rerun": each episode is recorded to `render_dir/episode-NNNN.rrd`, and to
    the viewers at `connect` (rerun+http://HOST:PORT/proxy) or a web viewer (`serve_web`).
    `max_obstacles`: the discs an observation holds (default the first scenario's count; give
    it for a family whose count varies: fewer discs are padded, observation.py)."""

    def __init__(
        self,
        scenario: ScenarioSource,
        *,
        robots: Sequence[str] | None = None,
        action: str = "residual",
        bound: Sequence[float] | None = None,
        controllers: Mapping[str, Any] | None = None,
        reward: Callable[[StepData], Any] | None = None,
        render_mode: str | None = None,
        render_dir: Path | str = "runs/env",
        connect: str | None = None,
        serve_web: bool = False,
        max_obstacles: int | None = None,
    ):
        self.family = scenario if callable(scenario) else None
        self.base = None if callable(scenario) else as_scenario(scenario)
        if action not in MODES:
            raise OptionError(f"action must be one of {', '.join(MODES)}, got {action!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise OptionError(f"render_mode must be one of {RENDER_MODES} or None: {render_mode!r}")
        self.action, self.controllers = action, dict(controllers or {})
        self.reward = reward or Reward()
        self.render_mode, self.render_dir = render_mode, Path(render_dir)
        self.connect, self.serve_web = connect, serve_web
        self.episodes = 0
        first = self.scenario_of(None if self.family is None else 0)
        self.ids = tuple(first.ids)
        self.robots = tuple(robots) if robots is not None else self.ids
        for rid in self.robots:
            if rid not in self.ids:
                raise OptionError(f"robots: no robot {rid!r} in scenario {first.name} "
                                  f"(robots: {', '.join(self.ids)})")  # fmt: skip
            if rid in self.controllers:
                raise OptionError(f"robots: {rid} learns, so controllers cannot give it a law")
        if not self.robots or len(set(self.robots)) != len(self.robots):
            raise OptionError("robots: give one or more distinct robot ids")
        self.learners = tuple(self.ids.index(r) for r in self.robots)
        if "*" in self.controllers:  # every robot that does not learn
            law = self.controllers.pop("*")
            for rid in self.ids:
                if rid not in self.robots:
                    self.controllers.setdefault(rid, law)
        self.n = first.n
        self.q = len(first.obstacles) if max_obstacles is None else int(max_obstacles)
        if self.q < len(first.obstacles):
            raise OptionError(f"max_obstacles: scenario {first.name} has "
                              f"{len(first.obstacles)} discs, more than {self.q}")  # fmt: skip
        b = first.referee.rise if bound is None else tuple(float(x) for x in bound)
        if len(b) != 3 or not all(np.isfinite(x) and x > 0 for x in b):
            raise OptionError(f"bound: expected 3 positive numbers, got {bound!r}")
        self.bound = np.array(b, dtype=np.float64)
        self.obs_size = observation.size(self.n, self.q)
        self.obs_low, self.obs_high = observation.bounds(self.n, self.q)

    def scenario_of(self, seed: int | None) -> Scenario:
        """The scenario an episode of `seed` runs (None: the scenario as given). For a fixed
        scenario a seed is its [comm] seed (and its [plant] seed, if it has a plant section):
        `tf.run(env.scenario_of(s))` is the episode of seed s with no actions."""
        if self.family is not None:
            sc = as_scenario(self.family(0 if seed is None else int(seed)))
        elif seed is None:
            sc = self.base
        else:
            sc = self.base.with_comm(seed=int(seed))
            if not self.base.plant.is_default:
                sc = sc.with_plant(seed=int(seed))
        return sc

    def scenario(self, seed: int | None) -> tuple[Scenario, dict[int, Any]]:
        """The scenario of an episode of `seed` with the other robots' laws written into it,
        and the law objects only this process can run (experiment.api.with_laws); checked to
        fit the spaces."""
        sc = self.scenario_of(seed)
        self.check(sc, seed)
        return with_laws(sc, self.controllers, False)

    def episode(self, seed: int | None) -> Episode:
        """A new episode of `seed`, recorded if rendering."""
        sc, objects = self.scenario(seed)
        observers = []
        if self.render_mode == "rerun":
            observers.append(self._recording(sc))
        self.episodes += 1
        return Episode(sc, self.learners, self.action, objects, observers, q=self.q)

    def check(self, sc: Scenario, seed: int | None) -> None:
        """OptionError if the scenario of an episode does not fit the spaces."""
        if sc.n != self.n or tuple(sc.ids) != self.ids:
            raise OptionError(f"scenario {sc.name} of seed {seed}: its robots differ from the "
                              "first episode's (the spaces would change)")  # fmt: skip
        if len(sc.obstacles) > self.q:
            raise OptionError(f"scenario {sc.name} of seed {seed}: {len(sc.obstacles)} discs, "
                              f"more than the observation holds ({self.q}): give "
                              "max_obstacles")  # fmt: skip

    def _recording(self, sc: Scenario):
        from ..recorder.node import InProcessRecording
        from ..recorder.recording import Recorder

        self.render_dir.mkdir(parents=True, exist_ok=True)
        k = self.episodes
        while True:  # never overwrite another recording: the name is claimed by creating it
            path = self.render_dir / f"episode-{k:04d}.rrd"
            try:
                path.open("x").close()
                break
            except FileExistsError:
                k += 1
        rec = Recorder(sc, path, connect=self.connect, serve_web=self.serve_web)
        return InProcessRecording(rec)

    def clip(self, action: Any, rid: str) -> np.ndarray:
        """A learner's action as 3 finite float64 numbers within the bounds (clipped)."""
        try:
            a = np.asarray(action, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise OptionError(f"action of {rid}: expected 3 numbers, got {action!r}") from None
        if not np.isfinite(a).all():
            raise OptionError(f"action of {rid}: not finite: {a.tolist()}")
        return np.clip(a, -self.bound, self.bound)

    def rewards(self, data: StepData) -> np.ndarray:
        """The reward callable's n numbers (robot order) of one step."""
        out = self.reward(data)
        if isinstance(out, Mapping):
            return np.array([float(out.get(r, 0.0)) for r in self.ids])
        r = np.asarray(out, dtype=np.float64).reshape(-1)
        if r.shape != (self.n,):
            raise OptionError(f"reward: expected {self.n} numbers or a dict by robot id, got "
                              f"shape {r.shape}")  # fmt: skip
        return r


def last_robot(scenario: ScenarioSource, settings: Mapping[str, Any]) -> str:
    """The learner FlockEnv and FlockVectorEnv take when none is named: the last robot (its id,
    from the scenario alone: the other robots' laws are not looked at)."""
    return Setup(scenario, **{**settings, "controllers": None}).ids[-1]


class Seeds:
    """The seed of each episode of one environment: a given seed restarts the sequence, None
    takes its next number (the scenario's own seeds before any seed was given)."""

    def __init__(self) -> None:
        self.rng: np.random.Generator | None = None

    def next(self, seed: int | None) -> int | None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            return int(seed)
        if self.rng is not None:
            return int(self.rng.integers(2**31))
        return None


def info_of(ep: Episode) -> dict[str, Any]:
    """What `infos` carries for a robot at a step: the tick, t, and once the episode ended its
    outcome, reason and the deciding violation (a dict, or None)."""
    info: dict[str, Any] = {"tick": ep.tick, "t": ep.row.t}
    if ep.ending is not None:
        v = ep.ending.violation
        info.update(outcome=ep.ending.outcome, reason=ep.ending.reason,
                    violation=None if v is None else v.as_dict())  # fmt: skip
    return info
