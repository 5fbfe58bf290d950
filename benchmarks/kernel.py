"""Benchmark: each compiled kernel on the arrowhead's six robots (with and without obstacles).

Usage: python benchmarks/kernel.py [--so PATH] [--rounds N]
`--so` times another build of the extension (e.g. a saved copy of the previous one) through the
same Python wrappers. Prints the best of N rounds per function, in microseconds of process CPU
time per call (on a shared machine CPU time leaves out the time spent waiting for a core).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.machinery
import importlib.util
import time

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents import kernel
from trailerflock.agents.stepping import Stepper


def load_so(path: str):
    name = "trailerflock.agents._kernel"
    loader = importlib.machinery.ExtensionFileLoader(name, path)
    spec = importlib.util.spec_from_file_location(name, path, loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def best(fn, reps: int, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.process_time()
        for _ in range(reps):
            fn()
        times.append((time.process_time() - t0) / reps)
    return min(times) * 1e6


def cases(sc):
    p = sc.flock_params()
    yield "arrowhead", p
    yield "no obstacles", dataclasses.replace(p, obstacles=np.zeros((0, 3)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--so", help="path of another build of _kernel to time")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    if args.so:
        kernel._kernel = load_so(args.so)
    print(f"kernel: {kernel._kernel.__file__}")
    sc = S.load("arrowhead")
    s = sc.start_state()
    n, r = sc.n, args.rounds
    allm = np.ones(n, dtype=np.bool_)
    for label, p in cases(sc):
        pk = p.packed()
        st = Stepper(p, sc.dt, sc.substeps)
        rows = {
            "sigma": (lambda pk=pk: kernel.sigma(s, *pk), 5000),
            "gradient": (lambda pk=pk: kernel.gradient(s, *pk), 5000),
            "derivative": (lambda pk=pk: kernel.derivative(s, *pk, allm), 5000),
            "lyapunov": (lambda pk=pk: kernel.lyapunov(s, *pk), 5000),
            "clearances": (lambda pk=pk: kernel.clearances(s, pk[0], pk[3]), 5000),
            "feasible": (lambda pk=pk: kernel.feasible(s, pk[0], pk[3]), 5000),
            "flock (predict)": (lambda st=st: st.flock(s), 1000),
            "hold (leader)": (lambda st=st: st.advance(s, 0, "hold"), 2000),
            "hold (follower)": (lambda st=st: st.advance(s, 3, "hold"), 2000),
        }
        print(f"-- {label}, n = {n}")
        for name, (fn, reps) in rows.items():
            print(f"{name:18s} {best(fn, reps, r):8.2f} us")


if __name__ == "__main__":
    main()
