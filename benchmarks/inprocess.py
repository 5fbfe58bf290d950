"""Benchmark: the full in-process arrowhead run, the cost of one control-law evaluation, and what
imperfect robots cost (model.md §9).

Usage: python benchmarks/inprocess.py [SCENARIO] [--plant-ticks 3000]
Prints kernel timings, wall time and RK4 steps/s of the whole run to its end; then one agent's
period with the model and with every imperfection on (disturbance draws, lag states, clipping,
the true geometry, pose noise), their ratio (target: at most 1.15), the world's per-tick check
with and without the true geometry, and the in-process run's cost under `predict` with an
imperfect flock (one integration per agent) against the ideal one (one shared integration).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents import kernel
from trailerflock.agents.plant import OwnPlant, Plant, PoseNoise, RobotPlant
from trailerflock.agents.stepping import Stepper, warm_up
from trailerflock.experiment import inprocess
from trailerflock.world.lockstep import Lockstep

EVERYTHING = RobotPlant(
    disturbance_bias=(1e-3, 0.0, 0.0), disturbance_std=(0.02, 0.02, 0.02), correlation_time=1.0,
    lag=0.1, gain_error=(0.02, -0.02, 0.02), saturation=(1.0, 1.0, 1.0), L1_error=0.03,
    L2_error=-0.03, pose_noise=(0.005, 0.005, 0.0087, 0.0087, 0.0, 0.0, 0.0),
)  # fmt: skip


def per_call(fn, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def best_of(fn, reps: int, rounds: int = 5) -> float:
    """The fastest of `rounds` timings of `reps` calls (seconds per call): drift-resistant."""
    return min(per_call(fn, reps) for _ in range(rounds))


def plant_costs(sc, ticks: int) -> None:
    """One agent's period with the model and with every imperfection, in the same run."""
    p = sc.flock_params()
    plant = Plant(tuple(EVERYTHING for _ in range(sc.n)), seed=1)
    model = Stepper(p, sc.dt, sc.substeps)
    real = Stepper(p, sc.dt, sc.substeps, OwnPlant.of(p, plant, 1, sc.dt, sc.substeps))
    noise = PoseNoise(plant, 1)
    view = sc.start_state()
    used = np.zeros(sc.n, np.int64)
    tick = iter(range(10**9))

    def noisy():
        used[:] = next(tick)
        return noise.apply(view.copy(), used)

    base = best_of(lambda: model.flock(view), 3000)
    cost = best_of(lambda: real.flock(view), 3000)
    heard = best_of(noisy, 3000)
    print(f"agent period, model:                  {base * 1e6:6.1f} us")
    print(f"agent period, its plant imperfect:    {cost * 1e6:6.1f} us  ratio {cost / base:.3f}"
          f" (target <= 1.15: OU draws, lag states, gain, clipping, true L1)")  # fmt: skip
    print(f"pose noise on the {sc.n - 1} peer rows it uses: {heard * 1e6:6.1f} us"
          f" ({heard / base:.0%} of the model's period)")  # fmt: skip
    nominal, true = Lockstep(sc), Lockstep(sc.with_plant(robots=[
        {"id": rid, "L1_error": 0.03, "L2_error": -0.03} for rid in sc.ids]))  # fmt: skip
    s = sc.start_state()
    wb = best_of(lambda: nominal.clearances(s), 3000)
    wt = best_of(lambda: true.clearances(s), 3000)
    print(f"world check per tick: nominal {wb * 1e6:.1f} us, true geometry {wt * 1e6:.1f} us")
    short = sc.with_time(t_max=ticks * sc.H)
    walls = {}
    bent = short.with_plant(lag=0.1, gain_error=0.02, disturbance_std=0.02)
    for label, run_sc in (("ideal (one shared step)", short), ("imperfect (per agent)", bent)):
        t0 = time.perf_counter()
        r = inprocess.run(run_sc)
        walls[label] = time.perf_counter() - t0
        print(f"predict, {label}: {r.summary['ticks'] / walls[label]:,.0f} ticks/s"
              f" ({r.summary['outcome']} after {r.summary['ticks']} ticks)")  # fmt: skip
    ideal, imperfect_wall = walls.values()
    print(f"in-process factor under predict, imperfect / ideal: {imperfect_wall / ideal:.2f}"
          f" (n = {sc.n} agents)")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--plant-ticks", type=int, default=3000)
    ap.add_argument("--no-full", action="store_true", help="skip the full runs")
    args = ap.parse_args()
    name = args.scenario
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
    plant_costs(sc, args.plant_ticks)
    if args.no_full:
        return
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
