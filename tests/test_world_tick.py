"""The world process's compiled tick (world/fastlane.py: `world_state`, `world_tick` in
agents/_kernel.c) against the Python path it replaces (decode, refusals, Assembler, Lockstep.take
with the stop rules and the referee, the log, the journal, the Row and Tick messages): the same
bytes published, the same log, journal, drops, refusals and ending, over ordinary runs and runs
with every kind of bad, late, repeated or refused state and every ending it can meet."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import FakeSample, SentPuts

from trailerflock.agents.agent import Agent
from trailerflock.protocol import codec, keys
from trailerflock.protocol.messages import AgentState, StateBlock, Tick
from trailerflock.scenario import load, to_toml
from trailerflock.world.journal import JOURNAL_NAME, Journal, JournalHeader, read_journal
from trailerflock.world.node import WorldNode, WorldOptions

RUN = "world-tick-test"


def _states(sc, ticks: int) -> list[list[bytes]]:
    """Every agent's encoded AgentState of ticks 0..ticks-1 of a relayed lockstep run."""
    agents = [Agent(sc, i, RUN) for i in range(sc.n)]
    states = [a.first_message() for a in agents]
    out = []
    for k in range(ticks):
        out.append([codec.encode(s, check=False) for s in states])
        tick = codec.encode(Tick(RUN, k, k * sc.H, StateBlock.of(states)), check=False)
        for a in agents:
            a.on_tick(codec.decode(tick, expect=Tick, run_id=RUN, n_agents=sc.n))
        states = [a.advance() for a in agents]
    return out


def _world(sc, tmp: Path, fast: bool) -> WorldNode:
    path = tmp / "scenario.toml"
    path.write_text(to_toml(sc))
    out = tmp / ("fast" if fast else "python")
    out.mkdir()
    w = WorldNode(WorldOptions(RUN, str(path), out, progress=False))
    if not fast:
        w.fast = None
    w.tick_pub, w.row_pub = SentPuts(), SentPuts()
    hdr = JournalHeader(RUN, sc.name, sc.n, sc.H, to_toml(sc), plant=w.book.carries_plant)
    w.journal = Journal(out / JOURNAL_NAME, hdr)
    return w


def _feed(w: WorldNode, samples: list[tuple[str, bytes]]) -> dict:
    """Every sample to the world's handler; what it published, logged, counted and decided."""
    for key, payload in samples:
        w.on_state(FakeSample(payload, key))
    w.journal.flush()
    arrays = w.book.log.arrays(final_sigma=np.zeros((w.sc.n, 3)))
    return {
        "ticks": w.tick_pub.sent,
        "rows": w.row_pub.sent,
        "log": {k: v.tobytes() for k, v in arrays.items() if isinstance(v, np.ndarray)},
        "journal": {k: v.tobytes() for k, v in read_journal(w.opts.out / JOURNAL_NAME).arrays()
                    .items()},  # fmt: skip
        "drops": w.drops.counts(),
        "refused": repr(w.refused.__dict__),
        "referee": (w.referee.worst.tobytes(), w.referee.rows, w.referee.hitches.tobytes()),
        "ending": None if w.ending is None else (w.ending.outcome, w.ending.tick, w.ending.reason),
        "announced": w.announced,
        "next": w.assembler.next_tick,
    }


def _both(sc, tmp_path, samples) -> dict:
    worlds = {fast: _world(sc, tmp_path, fast) for fast in (True, False)}
    got = {fast: _feed(w, samples) for fast, w in worlds.items()}
    for field in got[True]:
        assert got[True][field] == got[False][field], field
    return got[True] | {"taken": worlds[True].fast.taken}


def _ordinary(sc, rows: list[list[bytes]], order=None) -> list[tuple[str, bytes]]:
    out = []
    for row in rows:
        for i in order or range(sc.n):
            out.append((keys.state_key(RUN, i), row[i]))
    return out


def test_an_ordinary_run_is_the_python_run_bit_for_bit(tmp_path):
    sc = load("arrowhead")
    rows = _states(sc, 60)
    got = _both(sc, tmp_path, _ordinary(sc, rows, order=[3, 0, 5, 1, 4, 2]))
    assert len(got["ticks"]) == 60 and len(got["rows"]) == 60 and got["ending"] is None
    assert got["taken"] == 59  # every row but row 0 (the start, the Python path's)


def _state_map(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)


def test_bad_late_repeated_and_refused_states_are_handled_as_before(tmp_path):
    sc = load("arrowhead")
    rows = _states(sc, 30)
    samples = []
    good = _state_map(rows[7][2])
    bad = [
        b"\xc1",
        msgpack.packb([1]),
        msgpack.packb({**good, "schema": 9}),
        msgpack.packb({**good, "run_id": "other"}),
        msgpack.packb({k: v for k, v in good.items() if k != "sigma"}),
        msgpack.packb({**good, "agent": 3}),  # key mismatch
        msgpack.packb({**good, "t": good["t"] + 1e-9}),  # refused: wrong time
        msgpack.packb({**good, "tick": 40}),  # early
    ]
    for k, row in enumerate(rows):
        for i in range(sc.n):
            key = keys.state_key(RUN, i)
            samples.append((key, row[i]))
            if k % 5 == 2 and i == 2:
                samples.append((key, bad[(k // 5) % len(bad)]))
            if k % 4 == 1:
                samples.append((key, row[i]))  # a repeat
            if k > 1 and i == 0:
                samples.append((key, rows[k - 1][0]))  # late
    samples.insert(40, ("trailerflock/" + RUN + "/agent/99/state", rows[0][0]))
    for b in bad:
        samples.insert(100, (keys.state_key(RUN, 2), b))
    got = _both(sc, tmp_path, samples)
    assert got["next"] == 30 and {"key_mismatch", "wrong_time", "not_msgpack"} <= set(got["drops"])
    assert 10 < got["taken"] < 29  # the rows with a bad or refused state went the Python path


def _replace(payload: bytes, **fields) -> bytes:
    d = _state_map(payload)
    for k, v in fields.items():
        d[k] = v
    return msgpack.packb(d, use_bin_type=True)


def _moved(payload: bytes, at=None, dv: float = 0.0) -> bytes:
    d = _state_map(payload)
    s = np.frombuffer(d["state"], np.float64).copy()
    if at is not None:
        s[:2] = at
    s[4] += dv
    return _replace(payload, state=s.tobytes())


def _xy(payload: bytes) -> np.ndarray:
    return np.frombuffer(_state_map(payload)["state"], np.float64)[:2].copy()


@pytest.mark.parametrize("ending", ["t_max", "implausible", "contact", "report"])
def test_every_ending_is_decided_as_before(tmp_path, ending):
    sc = load("arrowhead")
    if ending == "t_max":
        sc = sc.with_time(t_max=20 * sc.H)
    rows = _states(sc, 25 if ending != "t_max" else 21)
    k = 12
    if ending == "implausible":
        rows[k][3] = _moved(rows[k][3], dv=0.5)  # a speed it cannot reach in one period
    if ending == "contact":
        rows[k][1] = _moved(rows[k][1], at=_xy(rows[k][2]) + [0.2, 0.0])
    if ending == "report":
        v = {"kind": "contact", "robots": ["A2", "A3"], "bodies": ["tractor", "tractor"],
             "obstacle": None, "constraint": None, "value": -0.1, "t": k * sc.H,
             "detected_by": "A2", "detail": ""}  # fmt: skip
        rows[k][1] = _replace(rows[k][1], report=[v])
    got = _both(sc, tmp_path, _ordinary(sc, rows))
    assert got["ending"] is not None
    want = {"t_max": "t_max", "implausible": "implausible", "contact": "contact",
            "report": ("contact", "prediction")}[ending]  # fmt: skip
    assert got["ending"][0] in (want if isinstance(want, tuple) else (want,)), got["ending"]


def test_the_lane_is_off_where_ticks_are_never_ordinary(tmp_path):
    sc = load("arrowhead")
    for what, s in {"a plant": sc.with_plant(L1_error=0.05),
                    "p2p": sc}.items():  # fmt: skip
        path = tmp_path / f"{what}.toml"
        path.write_text(to_toml(s))
        from trailerflock.protocol.session import SessionOptions

        opts = WorldOptions(RUN, str(path), tmp_path / what,
                            session=SessionOptions(wire="p2p" if what == "p2p" else "relay"))
        assert WorldNode(opts).fast is None, what
    assert isinstance(AgentState, type)


def test_the_compiled_referee_judges_as_the_referee_bit_for_bit():
    """Random rows around the referee's limits: `world_tick` accepts exactly the rows
    `Referee.take` accepts, with the same worst ratios and hitches, bit for bit."""
    from helpers import random_feasible_state

    from trailerflock.agents import _kernel
    from trailerflock.agents.stepping import Stepper
    from trailerflock.world.referee import Bounds, Referee
    from trailerflock.world.rules import convergence

    sc = load("arrowhead")
    p, n = sc.flock_params(), sc.n
    packed = Stepper(p, sc.dt, sc.substeps).packed
    bounds = Bounds.of(p, sc.robot_plant(), sc.H, sc.referee)
    rng = np.random.default_rng(5)
    hl = np.full(n, float(packed[0][0]))
    accepted = doubted = 0
    for _ in range(400):
        before = random_feasible_state(p, rng)
        after = before.copy()
        limits = np.where(np.isfinite(bounds.allowed()), bounds.allowed(), 0.1)
        step = rng.normal(0, 1, (n, 7)) * rng.choice([0.1, 0.3, 0.9], (n, 7))
        after[:, :2] += step[:, :2] * limits[0] / 1.5
        after[:, 2:4] += step[:, 2:4] * limits[[2, 1]] / 1.5
        after[:, 4:7] += step[:, 4:7] * limits[3:6] * 0.5
        py, c = Referee(bounds), Referee(bounds)
        for ref in (py, c):
            ref.take(before.copy())
            ref.take(before.copy())
        found = py.take(after.copy())
        allowed, scale = c.per_robot[c.rows == 1]
        hitches, worst = np.empty((2, n)), c.worst.copy()
        got = _kernel.world_tick(
            5, before, after, np.zeros((n, 3)), np.full((n, n), 4, np.int32), *packed, hl, True,
            True, convergence(p), 100, RUN, sc.H, np.empty(12), np.empty(2),
            np.empty(n, np.int64), c.hitches, allowed, scale, worst, hitches,
        )  # fmt: skip
        clear = Stepper(p, sc.dt, sc.substeps).clearances(after)
        if not (clear[0] > 0 and clear[4] > 0 and clear[9] > 0):
            continue  # the stop rules' row: not the referee's question
        if found is None:
            accepted += 1
            assert got is not None
            assert worst.tobytes() == py.worst.tobytes()
            assert hitches.tobytes() == py.hitches.tobytes()
        else:
            doubted += 1
            assert got is None and worst.tobytes() == c.worst.tobytes()
    assert accepted > 30 and doubted > 30, (accepted, doubted)
