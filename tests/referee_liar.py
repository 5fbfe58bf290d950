"""A robot that lies to the world (tests/test_referee.py): trailerflock's own agent for the
external robot of a run started with `--external ID`, whose messages are altered as told.

    python tests/referee_liar.py RUN_JSON --lie KIND [--at TICK] [--times N] [--seed S]
        [--log states.npz]

KIND:
- `none`: honest;
- `start`: the start state one ulp off in x (N times, then the true one; N = 0: never);
- `time`: the state of tick --at with t one ulp past tick·H (N times before the true one; N = 0:
  never the true one);
- `x10`, `theta1`, `v1`: the state of tick --at with x + 10 m, θ1 + 1 rad, or |v| + 1 m/s;
- `fuzz`: after each honest state (before the start state), 20 AgentState maps of random values
  in every field on the robot's own key (from --seed). None of them is a valid state for a tick
  still to come: their `t` is random (or, for a tick already sent, tick·H), so the world must
  refuse or ignore each one and keep the honest rows.

`--log` writes the ticks and states the robot sent as its truth (the honest ones).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np

from trailerflock.agents.node import AgentNode, AgentOptions
from trailerflock.protocol import codec
from trailerflock.protocol.messages import SCHEMA_VERSION, AgentState
from trailerflock.protocol.session import SessionOptions

FUZZ_PER_TICK = 20


class Liar(AgentNode):
    def __init__(self, opts: AgentOptions, lie: str, at: int, times: int, seed: int):
        super().__init__(opts)
        self.lie, self.at, self.times = lie, at, times
        self.rng = np.random.default_rng(seed)
        self.bad_starts = 0
        self.sent: dict[int, np.ndarray] = {0: self.agent.own.copy()}

    def _publish_start(self) -> None:
        started = self.delivered["tick"] > 0
        if not (self.declared and self.world_seen and not started and not self.done.is_set()):
            return
        msg = self.agent.first_message()
        if self.lie == "start" and (self.times == 0 or self.bad_starts < self.times):
            self.bad_starts += 1
            state = msg.state.copy()
            state[0] = np.nextafter(state[0], math.inf)
            msg = replace(msg, state=state)
        elif self.lie == "fuzz":
            self.put_fuzz(0)
        self.pub.put(codec.encode(msg))

    def _pump(self) -> None:
        while self.agent.ready() and not self.done.is_set():
            for msg in self.told(self.agent.advance()):
                self.pub.put(codec.encode(msg, check=False))

    def told(self, msg: AgentState) -> list[AgentState]:
        """What is sent in place of the honest `msg`."""
        self.sent[msg.tick] = msg.state.copy()
        if self.lie == "fuzz":
            self.put_fuzz(msg.tick, after=msg)
            return []
        if msg.tick != self.at or self.lie in ("none", "start"):
            return [msg]
        if self.lie == "time":
            bad = replace(msg, t=float(np.nextafter(msg.t, math.inf)))
            return [bad] * max(self.times, 1) + ([msg] if self.times else [])
        state = msg.state.copy()
        if self.lie == "x10":
            state[0] += 10.0
        elif self.lie == "theta1":
            state[2] += 1.0
        elif self.lie == "v1":
            state[4] += math.copysign(1.0, state[4])
        else:
            raise SystemExit(f"referee_liar: unknown lie {self.lie!r}")
        self.sent[msg.tick] = state
        return [replace(msg, state=state)]

    def put_fuzz(self, tick: int, after: AgentState | None = None) -> None:
        """The honest state of `tick` (if any) first, then the random ones."""
        if after is not None:
            self.pub.put(codec.encode(after, check=False))
        if after is None:  # before the start: a well-formed start state of random values
            bad = self.state_map(0, 0.0, self.rng.normal(0, 10.0, 7), np.zeros(3), [0] * self.sc.n)
            self.pub.put(msgpack.packb(bad, use_bin_type=True))
        for _ in range(FUZZ_PER_TICK):
            self.pub.put(msgpack.packb(self.fuzz(tick), use_bin_type=True))

    def fuzz(self, sent: int) -> dict:
        """An AgentState map of random values: half of them well-formed (every field of its
        type, a random state, a random tick and mostly a random t), the others with random
        values of any type in any field, a field missing or one too many."""
        rng, n, H = self.rng, self.sc.n, self.sc.H
        tick = int(rng.integers(0, sent + 3))
        t = tick * H if tick <= sent and rng.integers(2) else float(rng.normal(0, 100.0))
        if rng.integers(2):  # well-formed: refused (wrong_t, wrong_start) or ignored (a repeat)
            return self.state_map(tick, t, rng.normal(0, 10.0, 7), rng.normal(0, 10.0, 3),
                                  rng.integers(-1, sent + 1, n))  # fmt: skip

        def floats(m: int):
            kind = rng.integers(4)
            if kind == 0:
                return rng.normal(0, 10.0 ** rng.integers(-3, 6), m).astype("<f8").tobytes()
            if kind == 1:
                return rng.choice([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308], m).tobytes()
            if kind == 2:
                return rng.bytes(int(rng.integers(0, 8 * m + 9)))
            return [float(x) for x in rng.normal(size=m)]

        def integer():
            return [int(rng.integers(-5, sent + 3)), int(rng.integers(-(2**40), 2**40)),
                    float(rng.normal()), "7", None, True][rng.integers(6)]  # fmt: skip

        reports = [[], [{"kind": "contact"}], [{"kind": str(rng.integers(9)), "robots": []}],
                   "x", [1] * 70]  # fmt: skip
        d = {
            "type": ["agent_state", "tick", 5][rng.integers(3)] if rng.integers(8) else "?",
            "schema": ([SCHEMA_VERSION] * 3 + [SCHEMA_VERSION - 1, str(SCHEMA_VERSION)])[
                rng.integers(5)
            ],
            "run_id": self.run_id if rng.integers(8) else "other",
            "agent": [self.me, self.me, integer()][rng.integers(3)],
            "tick": [tick, integer()][rng.integers(2)],
            "t": [t, float(rng.choice([np.nan, np.inf])), "0.1", 3][rng.integers(4)],
            "state": floats(7),
            "sigma": floats(3),
            "peer_ticks": rng.integers(-3, 50, int(rng.integers(0, n + 2))).astype("<i4").tobytes(),
            "report": reports[rng.integers(len(reports))] if rng.integers(3) == 0 else [],
        }
        if rng.integers(4) == 0:
            d["plant"] = floats(6)
        for key in list(d):
            if rng.integers(40) == 0:
                del d[key]  # a missing field
        if rng.integers(40) == 0:
            d["extra"] = 1
        return d

    def state_map(self, tick: int, t: float, state, sigma, peer_ticks) -> dict:
        """A well-formed AgentState map of the robot's."""
        return {"type": "agent_state", "schema": SCHEMA_VERSION, "run_id": self.run_id,
                "agent": self.me, "tick": tick, "t": float(t),
                "state": np.asarray(state, "<f8").tobytes(),
                "sigma": np.asarray(sigma, "<f8").tobytes(),
                "peer_ticks": np.asarray(peer_ticks, "<i4").tobytes(), "report": []}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="referee_liar")
    ap.add_argument("run_json")
    ap.add_argument("--lie", default="none")
    ap.add_argument("--at", type=int, default=20)
    ap.add_argument("--times", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log")
    args = ap.parse_args(argv)
    run = json.loads(Path(args.run_json).read_text())
    (entry,) = run["external"].values()
    opts = AgentOptions(
        run_id=entry["run_id"],
        robot=None,
        index=int(entry["index"]),
        scenario=entry["scenario"],
        session=SessionOptions(connect=(entry["endpoint"],), wire=entry["wire"]),
        realtime=bool(run.get("realtime")),
    )
    node = Liar(opts, args.lie, args.at, args.times, args.seed)
    code = node.serve()
    if args.log:
        ticks = sorted(node.sent)
        np.savez(args.log, ticks=np.array(ticks), state=np.array([node.sent[k] for k in ticks]))
    return code


if __name__ == "__main__":
    sys.exit(main())
