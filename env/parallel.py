"""The flock as a PettingZoo `ParallelEnv`: every learning robot acts at every tick (H).

    from trailerflock.env import FlockParallelEnv
    env = FlockParallelEnv(tf.load("line").with_comm(delay=0.2), action="residual")
    obs, infos = env.reset(seed=1)
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: policy(obs[a]) for a in env.agents})

Agents are the robots' ids. An episode ends for every agent at once (the run's ending):
terminated for converged and the failures (contact, constraint, not_finite, prediction, a law's
fault), truncated at t_max. docs/env.md has the spaces, the reward and the seeding.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..agents.controllers import Knowledge, frozen
from .episode import Episode
from .observation import encode
from .setup import RENDER_MODES, Seeds, Setup, info_of

TRUNCATIONS = ("t_max", "interrupted")  # the endings that cut an episode short


class FlockParallelEnv(ParallelEnv):
    """A flock whose `robots` learn (default: all); the keyword arguments are `Setup`'s."""

    metadata = {"name": "trailerflock_v0", "render_modes": list(RENDER_MODES),
                "is_parallelizable": True}  # fmt: skip

    def __init__(self, scenario: Any, **settings: Any):
        self.setup = Setup(scenario, **settings)
        self.render_mode = self.setup.render_mode
        self.possible_agents = list(self.setup.robots)
        self.agents: list[str] = []
        obs = spaces.Box(self.setup.obs_low, self.setup.obs_high, dtype=np.float64)
        act = spaces.Box(-self.setup.bound, self.setup.bound, dtype=np.float64)
        self._obs_space = {a: obs for a in self.possible_agents}
        self._act_space = {a: act for a in self.possible_agents}
        self.episode: Episode | None = None
        self._seeds = Seeds()
        self._last_path: str | None = None
        self.seed_used: int | None = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space[agent]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """A new episode: `seed` picks its links' and plant's draws (Setup.scenario_of); None
        takes the next of the last seed's sequence (the scenario's own seeds before any)."""
        seed = self._seeds.next(seed)
        self._close_episode()
        self.episode = self.setup.episode(seed)
        self.seed_used = seed
        self.agents = list(self.possible_agents)
        return self._observations(), {a: info_of(self.episode) for a in self.agents}

    def _observations(self) -> dict[str, np.ndarray]:
        ep, ids = self.episode, self.setup.ids
        return {a: ep.observe(ids.index(a)) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        ep, setup = self.episode, self.setup
        if ep is None or not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        idx = {a: setup.ids.index(a) for a in self.agents}
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step: no action for {', '.join(missing)}")
        data = ep.step({idx[a]: setup.clip(actions[a], a) for a in self.agents})
        r = setup.rewards(data)
        rewards = {a: float(r[idx[a]]) for a in self.agents}
        ended = ep.ending is not None
        trunc = ended and ep.ending.outcome in TRUNCATIONS
        terms = {a: ended and not trunc for a in self.agents}
        truncs = {a: trunc for a in self.agents}
        infos = {a: info_of(ep) for a in self.agents}
        obs = self._observations() if not ended else {a: self._final(a) for a in self.agents}
        if ended:
            self.agents = []
            self._close_episode(keep=True)
        return obs, rewards, terms, truncs, infos

    def _final(self, agent: str) -> np.ndarray:
        """The observation at the episode's last row (its true flock: nothing comes after)."""
        ep, i = self.episode, self.setup.ids.index(agent)
        return final_observation(ep, i)

    def render(self) -> str | None:
        """The path of the episode's recording (render_mode "rerun"), else None."""
        if self.render_mode is None or self.episode is None:
            return None
        for ob in self.episode.observers:
            ob.recorder.flush()
            return str(ob.recorder.path)
        return self._last_path

    def _close_episode(self, keep: bool = False) -> None:
        ep = self.episode
        if ep is None:
            return
        paths = [str(ob.recorder.path) for ob in ep.observers]
        self._last_path = paths[0] if paths else self._last_path
        ep.close()
        if not keep:
            self.episode = None

    def close(self) -> None:
        self._close_episode()


def final_observation(ep: Episode, i: int) -> np.ndarray:
    """Robot i's observation at the episode's last row: the true flock at that tick (every row
    current), since no agent is told of a tick after the ending."""
    sc = ep.sc
    state, age = frozen(ep.row.state, None)
    k = ep.row.tick
    kn = Knowledge(i, k, k * sc.H, sc.H, sc.dt, state, age, ep.params, tuple(sc.ids))
    return encode(kn, q=ep.q)
