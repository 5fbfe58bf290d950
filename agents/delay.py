"""The communication model applied by a receiving agent: per-link delay, jitter and loss.

Everything is a pure function of (seed, link, tick), so lockstep runs are deterministic and the
in-process reference reproduces a distributed run exactly. The message of peer j for tick k
reaches agent i at tick k + D_ji + J_ji(k) unless it is dropped (probability p_ji); the start
state (tick 0) is known to everyone from the scenario and is never dropped. At tick k agent i
uses, for each peer, the newest message that has arrived by then; a drop means it keeps the last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_MASK = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(seed: int, stream: int, src: int, dst: int, tick: int) -> float:
    """A reproducible uniform number in [0, 1) for one (stream, link, tick)."""
    x = _splitmix64(seed & _MASK)
    for part in (stream, src, dst, tick):
        x = _splitmix64(x ^ (part & _MASK))
    return (x >> 11) * (1.0 / (1 << 53))


STREAM_DROP, STREAM_JITTER = 1, 2


@dataclass(frozen=True)
class LinkModel:
    delay: int = 0  # ticks
    jitter: int = 0  # ticks: extra delay uniform in {0, ..., jitter}
    drop: float = 0.0

    @property
    def ideal(self) -> bool:
        return self.delay == 0 and self.jitter == 0 and self.drop == 0.0


def seconds_to_ticks(seconds: float, H: float, *, strict: bool = False, what: str = "delay") -> int:
    """Round seconds to whole ticks of H; with strict, refuse a value that is not a multiple."""
    if seconds < 0 or not math.isfinite(seconds):
        raise ValueError(f"{what} must be a finite non-negative number of seconds, got {seconds}")
    ticks = int(round(seconds / H))
    if strict and abs(ticks * H - seconds) > 1e-9 * max(1.0, seconds):
        raise ValueError(f"{what} {seconds} s is not a whole multiple of H = {H} s")
    return ticks


@dataclass(frozen=True)
class CommModel:
    """The link model of every directed link src -> dst, and the seed of all draws."""

    links: tuple[tuple[LinkModel, ...], ...]  # links[src][dst]
    seed: int = 0

    @property
    def n(self) -> int:
        return len(self.links)

    @property
    def ideal(self) -> bool:
        return all(lk.ideal for row in self.links for lk in row)

    def link(self, src: int, dst: int) -> LinkModel:
        return self.links[src][dst]

    def dropped(self, src: int, dst: int, tick: int) -> bool:
        p = self.links[src][dst].drop
        return tick > 0 and p > 0 and uniform(self.seed, STREAM_DROP, src, dst, tick) < p

    def arrival(self, src: int, dst: int, tick: int) -> int | None:
        """Tick at which dst can first use src's message of `tick`; None if it is lost."""
        if tick == 0:
            return 0
        if self.dropped(src, dst, tick):
            return None
        lk = self.links[src][dst]
        extra = 0
        if lk.jitter:
            extra = int(uniform(self.seed, STREAM_JITTER, src, dst, tick) * (lk.jitter + 1))
        return tick + lk.delay + extra

    @staticmethod
    def uniform_links(n: int, link: LinkModel, seed: int = 0) -> CommModel:
        return CommModel(tuple(tuple(link for _ in range(n)) for _ in range(n)), seed)


class PeerBuffer:
    """What one agent knows of its peers: received messages, and the newest usable one of each.

    `receive` stores a peer's state for a tick; `view(k)` returns the flock as this agent sees it
    at tick k (its own row is filled in by the caller) and the tick of every row it used.
    """

    def __init__(self, me: int, comm: CommModel, start: np.ndarray):
        self.me = me
        self.comm = comm
        n = start.shape[0]
        self.rows = np.array(start, dtype=np.float64, copy=True)
        self.used = np.zeros(n, dtype=np.int64)
        self.pending: list[dict[int, np.ndarray]] = [{} for _ in range(n)]
        self._received: dict[int, int] = {}  # tick -> peers whose message of that tick is in
        self._expected: dict[int, int] = {}  # tick -> peers whose message of that tick is not lost

    def receive(self, src: int, tick: int, state) -> None:
        if src == self.me or tick <= self.used[src] or tick in self.pending[src]:
            return
        arrival = self.comm.arrival(src, self.me, tick)
        if arrival is not None:
            self.pending[src][tick] = np.asarray(state, dtype=np.float64)
            self._received[tick] = self._received.get(tick, 0) + 1

    def view(self, tick: int, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flock view (n, 7), tick of each row used) at `tick`, with `own` as this agent's row."""
        for src, box in enumerate(self.pending):
            if src == self.me or not box:
                continue
            ready = [m for m in box if self.comm.arrival(src, self.me, m) <= tick]
            if ready:
                newest = max(ready)
                if newest > self.used[src]:
                    self.rows[src] = box[newest]
                    self.used[src] = newest
                for m in [m for m in box if m <= self.used[src]]:
                    del box[m]
        self.rows[self.me] = own
        self.used[self.me] = tick
        return self.rows.copy(), self.used.copy()

    def complete(self, tick: int) -> bool:
        """True when every peer message of `tick` that is not lost has been received (lockstep
        waits for this); O(1), since it runs on every incoming message."""
        if tick == 0:
            return True
        if tick not in self._expected:
            n, me = self.comm.n, self.me
            self._expected[tick] = sum(
                1 for j in range(n) if j != me and not self.comm.dropped(j, me, tick)
            )
            for old in [k for k in self._expected if k < tick]:
                del self._expected[old]
                self._received.pop(old, None)
        return self._received.get(tick, 0) >= self._expected[tick]
