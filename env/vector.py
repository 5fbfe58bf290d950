"""K independent flocks as one Gymnasium `VectorEnv`, for throughput: every step advances all K.

    env = FlockVectorEnv("line", num_envs=16, robot="A3")
    obs, infos = env.reset(seed=0)              # env e's episodes: seeds 0 + e, then its sequence
    obs, rewards, terms, truncs, infos = env.step(actions)     # actions (16, 3)

Environment e is `FlockEnv` reset with seed `seed + e` (then without a seed after each of its
episodes): the same episodes, observations and rewards, bit for bit. Where the compiled batch
covers the scenario (experiment/batch.py: LbCS robots, every link model, the plants without pose
noise, the peer models it implements) the K flocks advance in one C call per tick ("compiled");
otherwise they are K episodes stepped in turn ("loop"); `path` says which. With several
learning robots (`robots`), an environment's observation is (m, d), its action (m, 3) and its
reward the mean of theirs. Autoreset is Gymnasium's next-step mode: the step after an episode
ended returns that environment's first observation of the next episode, reward 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..experiment.api import OptionError
from ..experiment.batch import uncovered
from .compiled import Compiled, track
from .episode import learner_laws
from .parallel import TRUNCATIONS, final_observation
from .setup import Seeds, Setup, info_of, last_robot


class FlockVectorEnv(VectorEnv):
    """`num_envs` flocks of `scenario` whose robot `robot` (or robots `robots`) learn; the
    other keyword arguments are `Setup`'s (no rendering). `compiled=False` always loops;
    `threads`: the compiled batch's envs shared among that many threads (the same bits)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        scenario: Any,
        num_envs: int = 8,
        robot: str | None = None,
        robots: Sequence[str] | None = None,
        compiled: bool = True,
        threads: int = 1,
        **settings: Any,
    ):
        if settings.get("render_mode") is not None:
            raise OptionError("FlockVectorEnv does not render: record one FlockEnv instead")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise OptionError(f"num_envs must be a positive integer, got {num_envs!r}")
        if robots is None and robot is None:
            robot = last_robot(scenario, settings)
        chosen = robots if robots is not None else [robot]
        self.setup = Setup(scenario, robots=chosen, **settings)
        self.num_envs, self.threads = num_envs, int(threads)
        m, d = len(self.setup.learners), self.setup.obs_size
        self.m = m
        shape = (d,) if m == 1 else (m, d)
        low = np.broadcast_to(self.setup.obs_low, shape).copy()
        high = np.broadcast_to(self.setup.obs_high, shape).copy()
        self.single_observation_space = spaces.Box(low, high, dtype=np.float64)
        b = np.broadcast_to(self.setup.bound, (3,) if m == 1 else (m, 3)).copy()
        self.single_action_space = spaces.Box(-b, b, dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.seeds = [Seeds() for _ in range(num_envs)]
        self.episodes: list[Any] = [None] * num_envs  # Episode (loop) or compiled.Track
        self.ended = np.zeros(num_envs, dtype=bool)
        first = self.setup.scenario(None if self.setup.family is None else 0)[0]
        why = "compiled=False" if not compiled else uncovered(first)
        self.path, self.why_loop = ("loop", why) if why else ("compiled", None)
        self.batch: Compiled | None = None

    # ------------------------------------------------------------------ episodes

    def _seed_list(self, seed: int | Sequence[int] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, int | np.integer):
            return [int(seed) + e for e in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise OptionError(f"reset: {len(seeds)} seeds for {self.num_envs} environments")
        return seeds

    def _laws(self) -> dict[str, str]:
        return learner_laws(self.setup.ids, self.setup.learners, self.setup.action)

    def _start(self, e: int, seed: int | None) -> None:
        old = self.episodes[e]
        if old is not None:
            old.close()
        s = self.seeds[e].next(seed)
        if self.path == "loop":
            self.episodes[e] = self.setup.episode(s)
        else:
            sc = self.setup.scenario(s)[0]
            if (why := uncovered(sc)) is not None:
                raise OptionError(f"scenario {sc.name} of seed {s}: the compiled batch cannot "
                                  f"run it ({why}): give compiled=False")  # fmt: skip
            self.episodes[e] = track(sc, self._laws(), self.setup.q)
            if self.batch is not None:
                self.batch.restart(e, self.episodes[e])
        self.ended[e] = self.episodes[e].done

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Every environment's new episode (`seed`: an int, env e gets seed + e; or one per
        environment; None: each its next)."""
        super().reset(seed=None if not isinstance(seed, int) else seed)
        self.batch = None
        for e, s in enumerate(self._seed_list(seed)):
            self._start(e, s)
        if self.path == "compiled":
            self.batch = Compiled(self.episodes, self.setup, self._laws(), final_observation,
                                  self.threads)  # fmt: skip
        obs = self._observe()
        return obs, self._infos(np.ones(self.num_envs, dtype=bool))

    def _observe(self) -> np.ndarray:
        if self.batch is not None:
            out = self.batch.observe()
            return out[:, 0] if self.m == 1 else out
        out = np.empty((self.num_envs, self.m, self.setup.obs_size))
        for e, ep in enumerate(self.episodes):
            for j, i in enumerate(self.setup.learners):
                if ep.done:
                    out[e, j] = final_observation(ep, i)
                else:
                    ep.observe(i, out[e, j])
        return out[:, 0] if self.m == 1 else out

    def _infos(self, mask: np.ndarray) -> dict[str, Any]:
        """Gymnasium's vector infos: arrays over the environments, `_key` the mask of those
        that have the key at this step."""
        infos: dict[str, Any] = {}
        for e in np.flatnonzero(mask):
            infos = self._add_info(infos, info_of(self.episodes[e]), int(e))
        return infos

    # ------------------------------------------------------------------ stepping

    def step(self, actions: Any):
        K, setup = self.num_envs, self.setup
        a = np.asarray(actions, dtype=np.float64).reshape(K, self.m, 3)
        if not np.isfinite(a).all():
            bad = sorted({int(e) for e in np.argwhere(~np.isfinite(a))[:, 0]})
            raise OptionError(f"actions of environments {bad}: not finite")
        a = np.clip(a, -setup.bound, setup.bound)
        restart = self.ended.copy()
        rewards = np.zeros(K)
        terms, truncs = np.zeros(K, dtype=bool), np.zeros(K, dtype=bool)
        live = ~restart
        if self.batch is not None:
            rewards = self.batch.step(a, live)
        else:
            for e in np.flatnonzero(live):
                ep = self.episodes[e]
                data = ep.step({i: a[e, j] for j, i in enumerate(setup.learners)})
                rewards[e] = setup.rewards(data)[list(setup.learners)].mean()
        for e in np.flatnonzero(live):
            ending = self.episodes[e].ending
            if ending is not None:
                self.ended[e] = True
                truncs[e] = ending.outcome in TRUNCATIONS
                terms[e] = not truncs[e]
        for e in np.flatnonzero(restart):
            self._start(int(e), None)
        infos = self._infos(np.ones(K, dtype=bool))  # a restarted env: its reset infos
        return self._observe(), rewards, terms, truncs, infos

    def close_extras(self, **kwargs: Any) -> None:
        for ep in self.episodes:
            if ep is not None:
                ep.close()
