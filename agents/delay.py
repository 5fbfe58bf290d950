"""The communication model applied by a receiving agent: per-link delay, jitter and loss.

Everything is a pure function of (seed, link, tick), so lockstep runs are deterministic and the
in-process reference reproduces a distributed run exactly. The message of peer j for tick k
reaches agent i at tick k + D_ji + J_ji(k) unless it is lost; the start state (tick 0) is known to
everyone from the scenario and is never lost. At tick k agent i uses, for each peer, the newest
message that has arrived by then; a loss means it keeps the last.

A message is lost by any of
- an independent drop (probability p_ji);
- a Gilbert-Elliott burst: a two-state Markov chain per link (good/bad, one step per tick) with a
  loss probability in each state (`Burst`);
- range: the sender's tractor (in the message) farther than `range` from the receiver's own
  tractor at that tick, or inside it with probability (d / range) ** range_exponent.
Drops and bursts depend on (seed, link, tick) only, so the receiver knows in advance which
messages will never come (`PeerBuffer.complete` stays exact); a range loss needs the message, so
the transport delivers it and the receiver discards it on reading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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


STREAM_DROP, STREAM_JITTER, STREAM_BURST, STREAM_BURST_LOSS, STREAM_RANGE = 1, 2, 3, 4, 5


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott loss on one link: per tick the chain moves good -> bad with probability
    `to_bad` and bad -> good with `to_good`; a message is lost with `loss_good` / `loss_bad`."""

    to_bad: float
    to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("to_bad", "to_good", "loss_good", "loss_bad"):
            v = getattr(self, name)
            if not (isinstance(v, float | int) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.to_bad + self.to_good <= 0:
            raise ValueError("to_bad and to_good cannot both be 0")
        if self.mean_loss >= 1:
            raise ValueError("loses every message (mean loss 1)")

    @property
    def p_bad(self) -> float:
        """Stationary probability of the bad state."""
        return self.to_bad / (self.to_bad + self.to_good)

    @property
    def mean_loss(self) -> float:
        """Stationary loss rate."""
        return (1 - self.p_bad) * self.loss_good + self.p_bad * self.loss_bad

    @property
    def mean_burst(self) -> float:
        """Stationary mean length (messages) of a run of consecutive losses:
        P(loss) / P(loss, then no loss)."""
        pb = self.p_bad
        lg, lb = self.loss_good, self.loss_bad
        nxt_g = (1 - self.to_bad) * (1 - lg) + self.to_bad * (1 - lb)  # P(no loss next | good)
        nxt_b = self.to_good * (1 - lg) + (1 - self.to_good) * (1 - lb)
        end = (1 - pb) * lg * nxt_g + pb * lb * nxt_b
        return math.inf if end == 0 else self.mean_loss / end


@dataclass(frozen=True)
class LinkModel:
    delay: int = 0  # ticks
    jitter: int = 0  # ticks: extra delay uniform in {0, ..., jitter}
    drop: float = 0.0
    burst: Burst | None = None
    range: float = math.inf  # m: messages from a sender farther than this are lost
    range_exponent: float = 0.0  # > 0: inside the range, lost with probability (d/range)^this

    @property
    def ideal(self) -> bool:
        return (
            self.delay == 0
            and self.jitter == 0
            and self.drop == 0.0
            and self.burst is None
            and math.isinf(self.range)
        )

    @property
    def ranged(self) -> bool:
        return not math.isinf(self.range)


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
    _chains: dict = field(default_factory=dict, compare=False, repr=False)  # (src, dst) -> bad

    @property
    def n(self) -> int:
        return len(self.links)

    @property
    def ideal(self) -> bool:
        return all(lk.ideal for row in self.links for lk in row)

    def link(self, src: int, dst: int) -> LinkModel:
        return self.links[src][dst]

    def bad_state(self, src: int, dst: int, tick: int) -> bool:
        """The Gilbert-Elliott state of link src -> dst at `tick` (>= 1): True for bad. The
        chain starts from its stationary law at tick 1; states are kept as they are drawn."""
        b = self.links[src][dst].burst
        chain = self._chains.setdefault((src, dst), bytearray(b"\x00"))  # index 0 unused
        while len(chain) <= tick:
            k = len(chain)
            u = uniform(self.seed, STREAM_BURST, src, dst, k)
            p_next_bad = b.p_bad if k == 1 else (1 - b.to_good if chain[k - 1] else b.to_bad)
            chain.append(1 if u < p_next_bad else 0)
        return bool(chain[tick])

    def burst_lost(self, src: int, dst: int, tick: int) -> bool:
        b = self.links[src][dst].burst
        if b is None or tick <= 0:
            return False
        p = b.loss_bad if self.bad_state(src, dst, tick) else b.loss_good
        return p > 0 and uniform(self.seed, STREAM_BURST_LOSS, src, dst, tick) < p

    def dropped(self, src: int, dst: int, tick: int) -> bool:
        """True if src's message of `tick` never reaches dst (independent drop or burst); known
        in advance, from (seed, link, tick) alone."""
        if tick <= 0:
            return False
        p = self.links[src][dst].drop
        if p > 0 and uniform(self.seed, STREAM_DROP, src, dst, tick) < p:
            return True
        return self.burst_lost(src, dst, tick)

    def out_of_range(self, src: int, dst: int, tick: int, distance: float) -> bool:
        """True if src's message of `tick`, sent from `distance` m away, is lost by range."""
        lk = self.links[src][dst]
        if tick <= 0 or not lk.ranged:
            return False
        if not distance <= lk.range:
            return True
        if lk.range_exponent > 0:
            p = (distance / lk.range) ** lk.range_exponent
            return uniform(self.seed, STREAM_RANGE, src, dst, tick) < p
        return False

    def arrival(self, src: int, dst: int, tick: int) -> int | None:
        """Tick at which dst can first use src's message of `tick`; None if it is dropped."""
        if tick == 0:
            return 0
        if self.dropped(src, dst, tick):
            return None
        lk = self.links[src][dst]
        extra = 0
        if lk.jitter:
            extra = int(uniform(self.seed, STREAM_JITTER, src, dst, tick) * (lk.jitter + 1))
        return tick + lk.delay + extra

    def loss_stats(self, ticks: int) -> LossStats | None:
        """Measured drop-and-burst loss over ticks 1..`ticks` of every link with a burst model,
        beside the stationary values; None when no link has one."""
        bursty = [(j, i) for j in range(self.n) for i in range(self.n)
                  if j != i and self.links[j][i].burst is not None]  # fmt: skip
        if not bursty or ticks < 1:
            return None
        lost = runs = total = 0
        for j, i in bursty:
            prev = False
            for k in range(1, ticks + 1):
                cur = self.dropped(j, i, k)
                lost += cur
                runs += cur and not prev
                prev = cur
            total += ticks
        bs = [self.links[j][i].burst for j, i in bursty]
        return LossStats(
            links=len(bursty),
            messages=total,
            loss=lost / total,
            mean_burst=lost / runs if runs else 0.0,
            stationary_loss=float(np.mean([b.mean_loss for b in bs])),
            stationary_burst=float(np.mean([b.mean_burst for b in bs])),
        )

    @staticmethod
    def uniform_links(n: int, link: LinkModel, seed: int = 0) -> CommModel:
        return CommModel(tuple(tuple(link for _ in range(n)) for _ in range(n)), seed)


@dataclass(frozen=True)
class LossStats:
    """Loss by drops and bursts on the links with a burst model, as measured over a run and as
    the parameters' stationary values (means over those links); bursts are runs of losses."""

    links: int
    messages: int
    loss: float
    mean_burst: float
    stationary_loss: float
    stationary_burst: float


class PeerBuffer:
    """What one agent knows of its peers: received messages, and the newest usable one of each.

    `receive` stores a peer's state for a tick; `view(k)` returns the flock as this agent sees it
    at tick k (its own row is filled in by the caller) and the tick of every row it used. A
    ranged link's message is judged when it becomes usable, against this agent's own position
    at the message's tick (so `view` should be called at every tick, as the agents do).
    """

    def __init__(self, me: int, comm: CommModel, start: np.ndarray):
        self.me = me
        self.comm = comm
        n = start.shape[0]
        self.rows = np.array(start, dtype=np.float64, copy=True)
        self.used = [0] * n  # tick of each row (a list: read on every message)
        self.pending: list[dict[int, np.ndarray]] = [{} for _ in range(n)]
        self._received: dict[int, int] = {}  # tick -> peers whose message of that tick is in
        self._expected: dict[int, int] = {}  # tick -> peers whose message of that tick is not lost
        into_me = [comm.link(j, me) for j in range(n) if j != me]
        # an ideal link delivers every message at its own tick: no draws, no range test
        self._ideal = [j != me and comm.link(j, me).ideal for j in range(n)]
        self._lossy = [j for j in range(n) if j != me and not self._ideal[j]]
        self._ranged_from = [j != me and comm.link(j, me).ranged for j in range(n)]
        self._ranged = any(self._ranged_from)
        self._lag = max((lk.delay + lk.jitter for lk in into_me), default=0) + 2
        self._own_xy: dict[int, tuple[float, float]] = {}  # tick -> own tractor (ranged links)
        self.range_lost = 0  # messages discarded by range
        self._row: tuple[int, np.ndarray] | None = None  # a whole lockstep row (receive_row)

    @property
    def all_ideal(self) -> bool:
        """Every link into this agent is ideal: each peer's message of a tick is usable at it."""
        return not self._lossy

    def receive(self, src: int, tick: int, state) -> None:
        if self._row is not None:
            self._spill()
        if src == self.me or tick <= self.used[src] or tick in self.pending[src]:
            return
        if self._ideal[src] or self.comm.arrival(src, self.me, tick) is not None:
            self.pending[src][tick] = np.asarray(state, dtype=np.float64)
            self._received[tick] = self._received.get(tick, 0) + 1

    def receive_row(self, tick: int, states: np.ndarray) -> None:
        """Every robot's state at `tick` (n rows, in robot order; a lockstep bundle): the same
        as `receive` of each peer's row, kept whole when every link into this agent is ideal
        and nothing else is buffered, so that `view` takes it with one copy."""
        if self._lossy or self._row is not None or any(self.pending) or max(self.used) >= tick:
            for src in range(len(states)):
                if src != self.me:
                    self.receive(src, tick, states[src])
            return
        self._row = (tick, states)
        self._received[tick] = self._received.get(tick, 0) + len(states) - 1

    def _spill(self) -> None:
        """The kept row as per-peer messages, before anything else is buffered."""
        tick, states = self._row
        self._row = None
        for src, box in enumerate(self.pending):
            if src != self.me:
                box[tick] = np.asarray(states[src], dtype=np.float64)

    def _in_range(self, src: int, m: int, msg: np.ndarray, now: tuple[float, float]) -> bool:
        x, y = self._own_xy.get(m, now)
        lost = self.comm.out_of_range(src, self.me, m, math.hypot(msg[0] - x, msg[1] - y))
        self.range_lost += lost
        return not lost

    def view(self, tick: int, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flock view (n, 7), tick of each row used) at `tick`, with `own` as this agent's row."""
        now = (float(own[0]), float(own[1])) if self._ranged else None
        if self._ranged:
            self._own_xy[tick] = now
            for old in [k for k in self._own_xy if k < tick - self._lag]:
                del self._own_xy[old]
        arrival, me, used = self.comm.arrival, self.me, self.used
        if self._row is not None and self._row[0] <= tick:
            k, states = self._row
            self._row = None
            self.rows[:] = states
            self.used[:] = [k] * len(used)
        for src, box in enumerate(self.pending):
            if src == me or not box:
                continue
            if self._ideal[src]:
                ready = sorted(m for m in box if m <= tick)
            else:
                ready = sorted(m for m in box if arrival(src, me, m) <= tick)
            if ready and self._ranged_from[src]:
                for m in ready:
                    if not self._in_range(src, m, box[m], now):
                        del box[m]
                ready = [m for m in ready if m in box]
            if ready:
                newest = ready[-1]
                if newest > used[src]:
                    self.rows[src] = box[newest]
                    used[src] = newest
                for m in [m for m in box if m <= used[src]]:
                    del box[m]
        self.rows[me] = own
        used[me] = tick
        return self.rows.copy(), np.array(used, dtype=np.int64)

    def complete(self, tick: int) -> bool:
        """True when every peer message of `tick` that is not lost has been received (lockstep
        waits for this); O(1), since it runs on every incoming message."""
        if tick == 0:
            return True
        if tick not in self._expected:
            me, dropped = self.me, self.comm.dropped
            lost = sum(1 for j in self._lossy if dropped(j, me, tick))
            self._expected[tick] = self.comm.n - 1 - lost
            for old in [k for k in self._expected if k < tick]:
                del self._expected[old]
                self._received.pop(old, None)
        return self._received.get(tick, 0) >= self._expected[tick]
