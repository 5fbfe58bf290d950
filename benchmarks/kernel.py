"""Benchmark: each compiled kernel on the arrowhead's six robots (with and without obstacles).

Usage: python benchmarks/kernel.py [--against PATH] [--rounds N]
Prints the best of N rounds per function, in microseconds of this thread's CPU time per call (on a
shared machine CPU time leaves out the time spent waiting for a core). `--against` loads another
build of the extension (e.g. a saved copy of the previous one) into the same process and
alternates the rounds between the two, through the same Python wrappers, so both see the same
load.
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


def once(fn, reps: int) -> float:
    t0 = time.thread_time()
    for _ in range(reps):
        fn()
    return (time.thread_time() - t0) / reps * 1e6


def cases(sc):
    p = sc.flock_params()
    yield "arrowhead", p
    yield "no obstacles", dataclasses.replace(p, obstacles=np.zeros((0, 3)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--against", help="path of another build of _kernel to time alongside")
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    builds = {"this": kernel._kernel}
    if args.against:
        builds["other"] = load_so(args.against)
    for label, mod in builds.items():
        print(f"{label}: {mod.__file__}")
    sc = S.load("arrowhead")
    s = sc.start_state()
    n = sc.n
    allm = np.ones(n, dtype=np.bool_)
    print(f"{'us per call':22s}" + "".join(f"{b:>10s}" for b in builds))
    for label, p in cases(sc):
        pk = p.packed()
        st = Stepper(p, sc.dt, sc.substeps)
        rows = {
            "sigma": (lambda pk=pk: kernel.sigma(s, *pk), 1000),
            "gradient": (lambda pk=pk: kernel.gradient(s, *pk), 1000),
            "derivative": (lambda pk=pk: kernel.derivative(s, *pk, allm), 1000),
            "lyapunov": (lambda pk=pk: kernel.lyapunov(s, *pk), 1000),
            "clearances": (lambda pk=pk: kernel.clearances(s, pk[0], pk[3]), 1000),
            "feasible": (lambda pk=pk: kernel.feasible(s, pk[0], pk[3]), 1000),
            "flock (predict)": (lambda st=st: st.flock(s), 200),
            "hold (leader)": (lambda st=st: st.alone(s, 0), 300),
            "hold (follower)": (lambda st=st: st.alone(s, 3), 300),
        }
        print(f"-- {label}, n = {n}")
        for name, (fn, reps) in rows.items():
            best = dict.fromkeys(builds, float("inf"))
            for _ in range(args.rounds):
                for b, mod in builds.items():
                    kernel._kernel = mod
                    best[b] = min(best[b], once(fn, reps))
            kernel._kernel = builds["this"]
            cells = "".join(f"{best[b]:10.2f}" for b in builds)
            ratio = f"   x{best['other'] / best['this']:.2f}" if "other" in best else ""
            print(f"{name:22s}{cells}{ratio}")


if __name__ == "__main__":
    main()
