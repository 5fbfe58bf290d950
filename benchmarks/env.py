"""Benchmark: the learning environments' steps per second (docs/env.md), beside tf.run.

Usage: python benchmarks/env.py [SCENARIO] [--ticks 1500] [--rounds 3] [--envs 8 32]
       [--peer-model predict] [--delay 0.2] [--drop 0.1]

In one run, best of --rounds each, on SCENARIO (default the arrowhead, 6 robots) with the given
links, the last robot learning (a constant residual, so every path computes the same thing):
- tf.run's ticks/s with that robot under the same residual as a law (`lbcs-residual`: the
  agents' path, the same sampled-law semantics: the residual held over each tick);
- FlockEnv (one learner) and FlockParallelEnv (every robot learns) steps/s, and their ratio to
  tf.run (target: the single environment within 2x, ratio >= 0.5);
- FlockVectorEnv with K = --envs flocks: environment steps/s (K steps per call) on its compiled
  path (and the loop path for reference), and the ratio to the single environment (target >= 5).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import trailerflock as tf
from trailerflock.agents.controllers import LbCSResidual
from trailerflock.env import FlockEnv, FlockParallelEnv, FlockVectorEnv
from trailerflock.experiment import inprocess

R = np.array([0.01, 0.0, 0.0])


def best(fn, rounds: int) -> float:
    """The best of `rounds` rates (steps per second) `fn()` returns as (steps, seconds)."""
    return max(s / w for s, w in (fn() for _ in range(rounds)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/env.py")
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--envs", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--peer-model", default="predict")
    ap.add_argument("--delay", type=float, default=0.2)
    ap.add_argument("--drop", type=float, default=0.1)
    a = ap.parse_args(argv)
    base = tf.load(a.scenario).with_comm(delay=a.delay, drop=a.drop, peer_model=a.peer_model)
    sc = base.with_time(t_max=a.ticks * base.H)
    me = sc.n - 1
    rid = sc.ids[me]

    def run():
        t = time.perf_counter()
        res = inprocess.run(sc, controllers={me: LbCSResidual(tuple(R))})
        return len(res.arrays["t"]) - 1, time.perf_counter() - t

    def single():
        env = FlockEnv(sc, robot=rid)
        env.reset()
        steps, t, done = 0, time.perf_counter(), False
        while not done:
            _, _, term, trunc, _ = env.step(R)
            steps, done = steps + 1, term or trunc
        return steps, time.perf_counter() - t

    def parallel():
        env = FlockParallelEnv(sc)
        env.reset()
        steps, t = 0, time.perf_counter()
        while env.agents:
            env.step({x: R for x in env.agents})
            steps += 1
        return steps, time.perf_counter() - t

    def vector(K: int, compiled: bool):
        def go():
            env = FlockVectorEnv(sc, num_envs=K, robot=rid, compiled=compiled)
            env.reset(seed=0)
            acts = np.tile(R, (K, 1))
            t = time.perf_counter()
            for _ in range(a.ticks - 1):  # no episode ends: every step is K flocks' tick
                env.step(acts)
            return K * (a.ticks - 1), time.perf_counter() - t, env.path

        out = [go() for _ in range(a.rounds)]
        return max(s / w for s, w, _ in out), out[0][2]

    print(f"{sc.name}: {sc.n} robots, delay {a.delay} s, drop {a.drop}, {a.peer_model}, "
          f"{a.ticks} ticks, {rid} learns (a constant residual), best of {a.rounds}")  # fmt: skip
    r_run = best(run, a.rounds)
    print(f"tf.run, {rid} under lbcs-residual (agents' path)   {r_run:9.0f} ticks/s")
    r_one = best(single, a.rounds)
    print(f"FlockEnv (one learner)                        {r_one:9.0f} steps/s   "
          f"ratio to tf.run {r_one / r_run:.2f} (target >= 0.5)")  # fmt: skip
    r_par = best(parallel, a.rounds)
    print(f"FlockParallelEnv ({sc.n} learners)                 {r_par:9.0f} steps/s   "
          f"ratio to tf.run {r_par / r_run:.2f}")  # fmt: skip
    for K in a.envs:
        rate, path = vector(K, True)
        print(f"FlockVectorEnv K={K:<3d} ({path:8s})            {rate:9.0f} env-steps/s "
              f"ratio to FlockEnv {rate / r_one:.1f} (target >= 5)")  # fmt: skip
    rate, path = vector(a.envs[0], False)
    print(f"FlockVectorEnv K={a.envs[0]:<3d} (loop, reference)    {rate:9.0f} env-steps/s "
          f"ratio to FlockEnv {rate / r_one:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
