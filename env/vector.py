"""K independent flocks as one Gymnasium `VectorEnv`, for throughput: every step advances all K.

    env = FlockVectorEnv("line", num_envs=16, robot="A3")
    obs, infos = env.reset(seed=0)              # env e's episodes: seeds 0 + e, then its sequence
    obs, rewards, terms, truncs, infos = env.step(actions)     # actions (16, 3)

Environment e is `FlockEnv` reset with seed `seed + e` (then without a seed after each of its
episodes): the same episodes, observations and rewards, bit for bit. Where the compiled batch
covers the scenario (agents/batch.py: LbCS robots, every link model, the plants without pose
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
from .episode import Episode
from .parallel import TRUNCATIONS, final_observation
from .setup import Seeds, Setup, info_of


class FlockVectorEnv(VectorEnv):
    """`num_envs` flocks of `scenario` whose robot `robot` (or robots `robots`) learn; the
    other keyword arguments are `Setup`'s (no rendering). `compiled=False` always loops."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        scenario: Any,
        num_envs: int = 8,
        robot: str | None = None,
        robots: Sequence[str] | None = None,
        compiled: bool = True,
        **settings: Any,
    ):
        if settings.get("render_mode") is not None:
            raise OptionError("FlockVectorEnv does not render: record one FlockEnv instead")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise OptionError(f"num_envs must be a positive integer, got {num_envs!r}")
        probe = Setup(scenario, **settings)
        chosen = robots if robots is not None else [robot or probe.ids[-1]]
        self.setup = Setup(scenario, robots=chosen, **settings)
        self.num_envs, self.compiled = num_envs, compiled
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
        self.episodes: list[Episode | None] = [None] * num_envs
        self.ended = np.zeros(num_envs, dtype=bool)
        self.path = "loop"
        self.batch = None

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

    def _start(self, e: int, seed: int | None) -> None:
        ep = self.episodes[e]
        if ep is not None:
            ep.close()
        self.episodes[e] = self.setup.episode(self.seeds[e].next(seed))
        self.ended[e] = False

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Every environment's new episode (`seed`: an int, env e gets seed + e; or one per
        environment; None: each its next)."""
        super().reset(seed=None if not isinstance(seed, int) else seed)
        for e, s in enumerate(self._seed_list(seed)):
            self._start(e, s)
        self.batch = self._batch() if self.compiled else None
        self.path = "compiled" if self.batch is not None else "loop"
        obs = self._observe()
        return obs, self._infos(np.ones(self.num_envs, dtype=bool))

    def _batch(self):
        try:
            from ..agents import batch
        except ImportError:  # not built yet
            return None
        scenarios = [ep.sc for ep in self.episodes]
        if any(batch.uncovered(sc) for sc in scenarios) or any(ep.done for ep in self.episodes):
            return None
        try:
            return _Compiled(batch.BatchFlock(scenarios), self)
        except ValueError:
            return None

    def _observe(self) -> np.ndarray:
        if self.batch is not None:
            return self.batch.observe()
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
            rewards[live] = self.batch.step(a, live)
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
        infos = self._infos(np.ones(K, dtype=bool))
        for e in np.flatnonzero(restart):
            self._start(e, None)
            if self.batch is not None:
                self.batch.restart(int(e))
        return self._observe(), rewards, terms, truncs, infos

    def close_extras(self, **kwargs: Any) -> None:
        for ep in self.episodes:
            if ep is not None:
                ep.close()


class _Compiled:
    """The K episodes advanced by one `BatchFlock` (agents/batch.py): the batch computes the
    rows, each episode's Lockstep names the ending at the rows the batch flags (as the fast
    path does), and the observations and the default reward are computed for all K at once."""

    def __init__(self, flock, env: FlockVectorEnv):
        self.flock, self.env = flock, env
        setup = env.setup
        self.learners = np.array(setup.learners)
        sc = env.episodes[0].sc
        self.p = sc.flock_params()
        self.H = sc.H
        self.obst = np.asarray(self.p.obstacles, dtype=np.float64).reshape(-1)
        self.add = setup.action == "residual"
        self.view = self.used = None

    def observe(self) -> np.ndarray:
        """Every learner's observation (observation.encode, for all K at once)."""
        from .reward import formation_error  # noqa: F401  (kept beside the reward's imports)

        env, p = self.env, self.p
        view, used = self.flock.views()
        self.view, self.used = view, used
        K, n, m = env.num_envs, self.flock.n, env.m
        L = self.learners
        d = env.setup.obs_size
        out = np.empty((K, m, d))
        v = view[:, L]  # (K, m, n, 7): learner j's view
        out[:, :, 0:7] = v[:, np.arange(m), L]
        tgt = out[:, :, 7:11]
        tgt[..., 0] = v[:, :, 0, 0] - p.offsets[L, 0]
        tgt[..., 1] = v[:, :, 0, 1] - p.offsets[L, 1]
        lead = L == 0
        if lead.any():
            tgt[:, lead, 0], tgt[:, lead, 1] = p.target[0], p.target[1]
        tgt[..., 2:4] = p.headings[L]
        at = 11 + 7 * n
        out[:, :, 11:at] = v.reshape(K, m, 7 * n)
        k = self.flock.tick.astype(np.int64)
        out[:, :, at : at + n] = k[:, None, None] - used[:, L]
        out[:, :, at + n : at + n + len(self.obst)] = self.obst
        out[:, :, -1] = (k * self.H)[:, None]
        for e, ep in enumerate(env.episodes):  # an ended episode: its final observation
            if ep.done:
                for j, i in enumerate(env.setup.learners):
                    out[e, j] = final_observation(ep, i)
        return out[:, 0] if m == 1 else out

    def step(self, a: np.ndarray, live: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def restart(self, e: int) -> None:
        self.flock.reset(e, self.env.episodes[e].sc)
