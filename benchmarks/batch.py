"""Benchmark: one AgentFlock (the agents' path) against BatchFlock (experiment/batch.py), K envs.

Usage: python benchmarks/batch.py [--ticks N] [--rounds R] [--k 1 8 32] [--threads T]
The arrowhead's six robots over links of delay 0.2 s and drop 0.1, under `predict` and `hold`
(the ideal plant; no actions). For each model: ticks/s of one AgentFlock (announce + answer),
then for each K the batch's ticks/s (one views() + step() of all K envs), its env-steps/s
(K times that) and the ratio of env-steps/s to the AgentFlock's ticks/s, all measured in the
same run (best of R rounds, this thread's CPU time; with --threads T also the batch on T
threads, in wall time, since its work is on other threads too).
"""

from __future__ import annotations

import argparse
import time

import trailerflock as tf
from trailerflock.experiment.batch import BatchFlock
from trailerflock.experiment.inprocess import AgentFlock
from trailerflock.world.assembler import start_row


def scenario(model: str, seed: int) -> tf.Scenario:
    return tf.load("arrowhead").with_comm(delay=0.2, drop=0.1, seed=seed, peer_model=model)


def agents_rate(model: str, ticks: int) -> float:
    """Ticks/s of one AgentFlock."""
    sc = scenario(model, 1)
    flock, row = AgentFlock(sc), start_row(sc)
    t0 = time.thread_time()
    for _ in range(ticks):
        row = flock.answer(flock.announce(row))
    return ticks / (time.thread_time() - t0)


def batch_rate(model: str, K: int, ticks: int, threads: int = 1) -> float:
    """Ticks/s of a BatchFlock of K envs (each its own comm seed), wall time when threaded."""
    bf = BatchFlock([scenario(model, 1 + e) for e in range(K)], threads=threads)
    clock = time.thread_time if threads == 1 else time.perf_counter
    t0 = clock()
    for _ in range(ticks):
        bf.views()
        bf.step(None, None)
    return ticks / (clock() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--k", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--threads", type=int, default=0, help="also BatchFlock(threads=N) (0: no)")
    args = ap.parse_args()
    print(f"arrowhead (6 robots), delay 0.2 s, drop 0.1, {args.ticks} ticks, best of"
          f" {args.rounds}")  # fmt: skip
    for model in ("predict", "hold"):
        base = max(agents_rate(model, args.ticks) for _ in range(args.rounds))
        print(f"{model}: AgentFlock {base:10.0f} ticks/s")
        for K in args.k:
            rate = max(batch_rate(model, K, args.ticks) for _ in range(args.rounds))
            steps = rate * K
            print(f"{model}: BatchFlock K={K:<3d} {rate:10.0f} ticks/s {steps:10.0f} env-steps/s"
                  f"  x{steps / base:6.1f} vs AgentFlock")  # fmt: skip
            if args.threads > 1 and K > 1:
                t = args.threads
                rate = max(batch_rate(model, K, args.ticks, t) for _ in range(args.rounds))
                print(f"{model}: BatchFlock K={K:<3d} {rate:10.0f} ticks/s {rate * K:10.0f}"
                      f" env-steps/s  x{rate * K / base:6.1f} vs AgentFlock ({t} threads,"
                      " wall time)")  # fmt: skip


if __name__ == "__main__":
    main()
