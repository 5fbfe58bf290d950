"""Benchmark: the full in-process arrowhead run, and the cost of one control-law evaluation.

Usage: python benchmarks/inprocess.py [SCENARIO]
Prints kernel timings, wall time and RK4 steps/s of the whole run to its end.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents import kernel
from trailerflock.agents.stepping import warm_up
from trailerflock.experiment import inprocess


def per_call(fn, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "arrowhead"
    t0 = time.perf_counter()
    warm_up()
    print(f"compile/load kernels: {time.perf_counter() - t0:.2f} s")
    sc = S.load(name)
    s = sc.start_state()
    pk = sc.flock_params().packed()
    moving = np.ones(sc.n, dtype=np.bool_)
    print(f"sigma, n={sc.n}: {per_call(lambda: kernel.sigma(s, *pk), 20000) * 1e6:.2f} us/call")
    us = per_call(lambda: kernel.rk4(s, *pk, moving, sc.dt, sc.substeps, True), 5000) * 1e6
    print(f"one tick (H={sc.H}, {sc.substeps} RK4 steps, checked): {us:.1f} us")
    for model in ("predict", "hold"):
        run_sc = sc if model == "predict" else sc.with_overrides(peer_model="hold", t_max=500.0)
        t0 = time.perf_counter()
        r = inprocess.run(run_sc)
        wall = time.perf_counter() - t0
        steps = r.summary["ticks"] * sc.substeps
        print(
            f"{name} {model:7s}: {r.summary['outcome']} at t = {r.summary['t_end']:.1f},"
            f" wall {wall:.2f} s, {r.summary['ticks'] / wall:,.0f} ticks/s,"
            f" {steps / wall:,.0f} RK4 steps/s (flock of {sc.n})"
        )


if __name__ == "__main__":
    main()
