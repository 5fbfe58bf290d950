"""The vector environment's compiled engine: K episodes advanced by one `BatchFlock`
(experiment/batch.py: every agent's view and period, and the world's numbers, in one C call per
tick), each episode's ending named by its own `Lockstep` at the rows the batch flags (as the
in-process fast path does), and the observations and the default reward computed for all K at
once, with the same bits as the single environment's (tests/test_env.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..experiment.batch import BatchFlock
from ..scenario import Scenario
from ..world.assembler import Row, start_row
from ..world.lockstep import Lockstep
from ..world.rules import Ending
from . import observation
from .episode import Place
from .reward import Reward, StepData, formation_error, nearest_clearance


def _same_geometry(a, b) -> bool:
    """The same robot lengths and disc radii (the default reward computed once for all)."""
    return a.radii == b.radii and a.L1 == b.L1 and a.h == b.h


@dataclass
class Track(Place):
    """What the vector environment keeps of one compiled episode: its scenario, its world's
    bookkeeping (for the ending), the last row and the ending (what `infos` and the final
    observation read, as of an `Episode`)."""

    sc: Scenario
    book: Lockstep
    row: Row
    q: int
    ending: Ending | None = None

    @property
    def params(self):
        return self.book.p

    def close(self) -> None:
        return None


def track(sc: Scenario, laws: dict[str, str], q: int) -> Track:
    book = Lockstep(sc, laws=laws)
    row = start_row(sc)
    return Track(sc, book, row, q, book.take(row))


class Compiled:
    """The K episodes of `tracks` on one BatchFlock, for the environments' `setup` (env/setup.py:
    the learners, the action form, the discs per observation, the reward); `laws` as Lockstep's;
    `final(track, i)`: robot i's observation after the ending."""

    def __init__(
        self, tracks: list[Track], setup: Any, laws: dict[str, str], final, threads: int = 1
    ) -> None:
        self.tracks, self.setup = tracks, setup
        self.flock = BatchFlock([t.sc for t in tracks], laws=laws, threads=threads,
                                max_obstacles=setup.q)  # fmt: skip
        self.L = np.array(setup.learners)
        self.add, self.q, self.final = setup.action == "residual", setup.q, final
        self.reward = setup.reward
        self.H = tracks[0].sc.H
        K, n = len(tracks), tracks[0].sc.n
        # each env's targets and discs (a family's episodes differ; the discs padded with
        # radius -inf rows, which no clearance reaches), and whether every robot geometry is
        # the first's (the default reward is then computed for all K at once)
        self.offsets, self.target = np.zeros((K, n, 2)), np.zeros((K, 2))
        self.headings = np.zeros((K, n, 2))
        self.discs = np.zeros((K, self.q, 3))
        for e, t in enumerate(tracks):
            self._params(e, t)
        self._geometry()

    def _params(self, e: int, t: Track) -> None:
        p = t.params
        self.offsets[e], self.target[e], self.headings[e] = p.offsets, p.target, p.headings
        self.discs[e] = (0.0, 0.0, -np.inf)
        self.discs[e, : len(p.obstacles)] = p.obstacles

    def _geometry(self) -> None:
        first = self.tracks[0].params
        self.same = all(_same_geometry(x.params, first) for x in self.tracks)

    def restart(self, e: int, t: Track) -> None:
        self.tracks[e] = t
        self.flock.reset(e, t.sc)
        self._params(e, t)
        self._geometry()

    def observe(self) -> np.ndarray:
        """(K, m, d) every learner's observation (`observation.encode`, all K at once)."""
        L, flock = self.L, self.flock
        view, used = flock.views()
        K, n, m = flock.K, flock.n, len(L)
        part = observation.layout(n, self.q)
        out = np.empty((K, m, observation.size(n, self.q)))
        v = view[:, L]  # (K, m, n, 7): learner j's view
        out[:, :, part["own"]] = v[:, np.arange(m), L]
        x, y = part["target"].start, part["target"].start + 1  # then the two final headings
        out[:, :, x] = v[:, :, 0, 0] - self.offsets[:, L, 0]
        out[:, :, y] = v[:, :, 0, 1] - self.offsets[:, L, 1]
        lead = L == 0
        if lead.any():  # the leader's target is fixed
            out[:, lead, x] = self.target[:, None, 0]
            out[:, lead, y] = self.target[:, None, 1]
        out[:, :, y + 1 : part["target"].stop] = self.headings[:, L]
        out[:, :, part["flock"]] = v.reshape(K, m, 7 * n)
        k = flock.tick
        out[:, :, part["ages"]] = k[:, None, None] - used[:, L]
        out[:, :, part["obstacles"]] = flock._obst.reshape(K, 1, 3 * self.q)  # padded: zeros
        out[:, :, part["t"]] = (k * self.H)[:, None, None]
        for e, t in enumerate(self.tracks):  # an ended episode: its final observation
            if t.done:
                for j, i in enumerate(L.tolist()):
                    out[e, j] = self.final(t, i)
        return out

    def step(self, a: np.ndarray, live: np.ndarray) -> np.ndarray:
        """Every live episode's tick with the learners' actions `a` (K, m, 3), clipped; the
        rewards (K,) (the mean of the learners')."""
        flock, L = self.flock, self.L
        K, n = flock.K, flock.n
        acts = np.full((K, n, 3), np.nan)
        acts[:, L] = a
        add = np.full((K, n), self.add)
        before = flock.state.copy()
        b = flock.step(acts, add, live)
        rewards = np.zeros(K)
        on = np.flatnonzero(live)
        for e in on:
            t = self.tracks[e]
            row = flock.row(int(e)) if b.stop[e] else None
            if row is not None:
                t.ending = t.book.take(row)
            if row is None or t.ending is None or t.ending.tick == row.tick:
                t.row = row if row is not None else Row(
                    int(flock.tick[e]), int(flock.tick[e]) * self.H, b.state[e].copy(),
                    b.sigma[e].copy(), b.peer_age[e].copy(), [],
                )  # fmt: skip
        if isinstance(self.reward, Reward) and self.same:
            p = self.tracks[0].params
            state, off, tgt = b.state[on], self.offsets[on], self.target[on]
            r = self.reward.terms(formation_error(before[on], p, off, tgt),
                                  formation_error(state, p, off, tgt),
                                  nearest_clearance(state, p, self.discs[on]))  # fmt: skip
            for j, e in enumerate(on):
                ending = self.tracks[e].ending
                if ending is not None:
                    r[j] = r[j] + self.reward.end_bonus(ending.outcome)
            rewards[on] = r[:, L].mean(axis=1)
            return rewards
        for e in on:
            rewards[e] = self.setup.rewards(self.data(e, before[e], acts[e], b))[L].mean()
        return rewards

    def data(self, e: int, before: np.ndarray, actions: np.ndarray, b) -> StepData:
        t = self.tracks[e]
        return StepData.of(
            t.params, t.row.tick - 1, t.row.t, before, t.row.state, b.sigma[e], actions,
            float(b.lyapunov[e]), b.clearance[e, [0, 4]], t.ending, tuple(t.sc.ids),
        )  # fmt: skip
