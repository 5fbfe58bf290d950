"""One learning robot among its peers as a Gymnasium `Env` (the others run their laws).

    env = FlockEnv("arrowhead", robot="A3", action="residual")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The same episode, spaces, reward and seeding as `FlockParallelEnv` with robots=[robot].
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from .parallel import FlockParallelEnv
from .setup import RENDER_MODES, last_robot


class FlockEnv(gym.Env):
    """Robot `robot` learns (default the last robot); the keyword arguments are `Setup`'s."""

    metadata = {"render_modes": list(RENDER_MODES)}

    def __init__(self, scenario: Any, robot: str | None = None, **settings: Any):
        if "robots" in settings:
            raise TypeError("FlockEnv takes one `robot`; FlockParallelEnv takes `robots`")
        robot = last_robot(scenario, settings) if robot is None else robot
        self.par = FlockParallelEnv(scenario, robots=[robot], **settings)
        self.robot = robot
        self.render_mode = self.par.render_mode
        self.observation_space = self.par.observation_space(robot)
        self.action_space = self.par.action_space(robot)

    @property
    def setup(self):
        return self.par.setup

    @property
    def episode(self):
        return self.par.episode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, infos = self.par.reset(seed=seed, options=options)
        return obs[self.robot], infos[self.robot]

    def step(self, action: Any):
        obs, rew, term, trunc, info = self.par.step({self.robot: action})
        r = self.robot
        return obs[r], rew[r], term[r], trunc[r], info[r]

    def render(self) -> str | None:
        return self.par.render()

    def close(self) -> None:
        self.par.close()


ENV_ID = "trailerflock/Flock-v0"
if ENV_ID not in gym.registry:  # gym.make("trailerflock/Flock-v0", scenario="line", robot="A3")
    gym.register(id=ENV_ID, entry_point="trailerflock.env.single:FlockEnv")
