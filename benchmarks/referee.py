"""Benchmark: what the world's referee costs per row (world/referee.py; docs/model.md §10).

Usage: python benchmarks/referee.py [--calls 20000] [--rounds 5]

Times, best of --rounds, one `Referee.take` (the per-row judgement the world makes before it
takes a complete row: the motion of every robot, its limits, the worst ratios) and one `judge`
(the pure check alone) for n = 6 and 24 robots on honest rows of the arrowhead, and one
`refusal` (the per-state check of t, and at tick 0 of the start state).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from trailerflock import scenario as S
from trailerflock.experiment import inprocess
from trailerflock.world.referee import Bounds, Referee, judge, refusal


def best_us(fn, calls: int, rounds: int) -> float:
    """The best over `rounds` of the mean time of one call, in microseconds."""
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/referee.py")
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    sc = S.load("arrowhead").with_time(t_max=30)
    rows = inprocess.run(sc).arrays["state"]
    base = Bounds.of(sc.flock_params(), sc.robot_plant(), sc.H, sc.referee)
    print(f"per-row referee, best of {args.rounds} x {args.calls} calls:")
    for n in (6, 24):
        reps = n // sc.n
        flock = np.concatenate([rows + [40.0 * r, 0, 0, 0, 0, 0, 0] for r in range(reps)], axis=1)
        b = replace(base, half_l1=np.tile(base.half_l1, reps))
        a, c = flock[100], flock[101]
        assert judge(a, c, b) is None
        ref = Referee(b)
        ref.take(a)
        take = best_us(lambda ref=ref, c=c: ref.take(c), args.calls, args.rounds)  # c to c
        pure = best_us(lambda a=a, c=c, b=b: judge(a, c, b), args.calls, args.rounds)
        print(f"  n = {n:2d}: Referee.take {take:6.1f} us   judge {pure:6.1f} us")
    start = sc.start_state()[2]
    raw = start.tobytes()
    t = best_us(lambda: refusal(7, 7 * sc.H, start, raw, sc.H), args.calls, args.rounds)
    t0 = best_us(lambda: refusal(0, 0.0, start, raw, sc.H), args.calls, args.rounds)
    print(f"  refusal (per state): {t:.2f} us, at tick 0 (start compared) {t0:.2f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
