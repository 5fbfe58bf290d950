"""The world's ordinary tick in compiled calls (`world_state`, `world_tick` in agents/_kernel.c).

On the relay wire in lockstep, a tick of the world is: every agent's AgentState of the row it
collects (read, checked, kept), then the row taken (clearances, L, P, the stop rules, the
referee's judgement), logged, published on P/world/row and announced in the next Tick.
`FastLane` does the reading, keeping, measuring, judging and encoding of that ordinary tick in
C and leaves the log, the journal and the puts to Python.
Anything else (a state it does not accept: malformed, late, early, refused, with a report or a
plant; a row the stop rules may end; the referee's doubt) goes to the Python path with every
payload of the row so far, replayed in the order they came: so the lane can only make the tick
cheaper, never different (tests/test_world_tick.py).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..agents import _kernel
from ..agents.peer_models import get as peer_model_of
from .rules import convergence


class FastLane:
    """The row being collected (its states, sigmas and peer ticks, the payloads as they came)
    and the compiled calls that take it. `node` is the WorldNode it serves (lock held)."""

    def __init__(self, node) -> None:
        sc, book = node.sc, node.book
        n = sc.n
        self.node = node
        self.n, self.H, self.run_id = n, float(sc.H), node.run_id
        self.states = np.zeros((n, 7))
        self.sigmas = np.zeros((n, 3))
        self.peer = np.zeros((n, n), dtype=np.int32)
        self.have = np.zeros(n, dtype=np.bool_)
        self.pending: list[tuple[str, bytes]] = []  # (key, payload) of the row, as they came
        self.count = 0  # states of the row kept
        self.taken = 0  # rows taken on the ordinary path
        self.tick = -1  # the row being collected
        packed = book.stepper.packed
        self.law = packed
        self.hl = np.full(n, float(packed[0][0]))  # P's L1/2 and the referee's: the nominal
        self.conv = np.ascontiguousarray(convergence(book.p), dtype=np.float64)
        self.exact_trait = peer_model_of(sc.comm.peer_model).exact_when_current and book.ideal
        self.lbcs = bool(book.lbcs)
        self.last_tick = int(book.last_tick)
        self.clr = np.empty(12)
        self.out = np.empty(2)

    @staticmethod
    def applies(node) -> bool:
        """The world's ticks can be ordinary: lockstep on the relay wire, robots that move as
        the model (no plant rows), the nominal geometry."""
        book = node.book
        nominal = float(book.stepper.packed[0][0])
        return (node.relay and not node.opts.realtime and not book.carries_plant
                and book.geometry is None
                and bool(np.all(node.referee.bounds.half_l1 == nominal)))  # fmt: skip

    def _reset(self, tick: int) -> None:
        self.tick = tick
        self.have[:] = False
        self.pending.clear()
        self.count = 0

    def offer(self, index: int, key: str, payload: bytes,
              python: Callable[[str, int, bytes], None]) -> None:  # fmt: skip
        """(lock held) Agent `index`'s payload on `key`: kept, or taken with its row, or (with
        the row's earlier payloads first) given to `python(key, index, payload)`."""
        node = self.node
        nxt = node.assembler.next_tick
        usable = (node.ending is None and nxt >= 1 and node.announced == nxt - 1
                  and node.assembler.empty and 0 <= index < self.n)  # fmt: skip
        if usable and self.tick != nxt:
            self._reset(nxt)
        got = 0
        if usable:
            got = _kernel.world_state(payload, self.run_id, self.n, self.H, nxt, index,
                                      self.states, self.sigmas, self.peer, self.have)  # fmt: skip
        if got == 0:
            self.spill(python)
            python(key, index, payload)
            return
        if got == 3:
            return  # a well-formed state of a row already taken: the Python path ignores it too
        self.pending.append((key, payload))
        self.count += got == 1
        if got == 1 and self.count == self.n and not self._take():
            self.spill(python)

    def spill(self, python: Callable[[str, int, bytes], None]) -> None:
        """The row's payloads so far to the Python path, in the order they came."""
        pending = list(self.pending)
        self._reset(-1)
        for key, payload in pending:
            python(key, self.node.agent_keys.index(key), payload)

    def _take(self) -> bool:
        """The complete row taken on the ordinary path; False: the Python path must take it."""
        node, k = self.node, self.tick
        book = node.book
        before = book.log.state[-1]
        age = np.empty(self.n, dtype=np.int64)
        ref = node.referee
        if ref.rows != len(book.log.t):
            return False  # (never on a run's rows: the referee accepted every logged row)
        allowed, scale = ref.per_robot[ref.rows == 1]
        hitches = np.empty((2, self.n))
        got = _kernel.world_tick(
            k, before, self.states, self.sigmas, self.peer, *self.law, self.hl, self.exact_trait,
            self.lbcs, self.conv, self.last_tick, self.run_id, self.H, self.clr, self.out, age,
            ref.hitches, allowed, scale, ref.worst, hitches,
        )  # fmt: skip
        if got is None:
            return False  # the stop rules may end the run here, or the referee doubts the row
        state = self.states.copy()  # the referee and the log keep it
        ref.accepted(state, hitches)
        row_bytes, tick_bytes = got
        log = book.log
        log.applied(self.sigmas, float(self.out[1]), None)
        log.append(k * self.H, state, float(self.out[0]), self.clr, age)
        node.took_fast(k, row_bytes, tick_bytes)
        self.taken += 1
        self._reset(-1)
        return True
