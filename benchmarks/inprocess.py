"""Benchmark: the full in-process arrowhead run, the cost of one control-law evaluation, and what
imperfect robots cost (model.md §9).

Usage: python benchmarks/inprocess.py [SCENARIO] [--plant-ticks 3000]
       python benchmarks/inprocess.py [SCENARIO] --fast-path [--ticks 3000] [--four]
Prints kernel timings, wall time and RK4 steps/s of the whole run to its end; then one agent's
period with the model and with every imperfection on (disturbance draws, lag states, clipping,
the true geometry, pose noise), their ratio (target: at most 1.15), the world's per-tick check
with and without the true geometry, and the in-process run's cost under `predict` with an
imperfect flock (one integration per agent) against the ideal one (one shared integration).

`--fast-path`: for predict, hold, compensate and inflate with delay 0 and 0.2 s, the whole in-
process run (`inprocess.run`, which takes the compiled fast path, experiment/fastpath.py) beside a
loop that only replays the kernel calls of the same run (every `_kernel` call the agents' path
makes, with the inputs recorded from it), their ratio (target: at most 1.5), and the agents' path
(`fast=False`) with the fast path's speed-up over it; then the same for the plant profile `mild`
(robots that do not move as the model, which the fast path takes when there is no pose noise)
under predict at delay 0 and compensate at 0.2 s. `--four`: also a 4-robot arrowhead.

`--agents`: the agents' path alone (`inprocess.run(fast=False, shortcut=False)`, every agent on
the bus) for predict, hold, compensate and inflate (and any other model `--models` names) at
delay 0 and 0.2 s, in ticks/s (best of `--rounds`); run it with two checkouts' interpreters,
alternately, to compare them on a shared machine.
"""

from __future__ import annotations

import argparse
import collections
import math
import time

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents import kernel
from trailerflock.agents.peer_models import PEER_MODELS
from trailerflock.agents.plant import OwnPlant, Plant, PoseNoise, RobotPlant
from trailerflock.agents.stepping import Stepper
from trailerflock.experiment import fastpath, inprocess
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


class Recorder:
    """Stands in for the `_kernel` module: records every call (name, copied arguments)."""

    def __init__(self, real):
        self.real = real
        self.calls: list[tuple[str, tuple]] = []
        self._seen: dict[tuple, np.ndarray] = {}  # equal small arrays stored once

    def _keep(self, a):
        if not isinstance(a, np.ndarray):
            return a
        key = (a.dtype.str, a.shape, a.tobytes())
        return self._seen.setdefault(key, a.copy())

    def __getattr__(self, name):
        fn = getattr(self.real, name)

        def call(*args):
            self.calls.append((name, tuple(self._keep(a) for a in args)))
            return fn(*args)

        return call


def recorded_calls(sc) -> list[tuple[str, tuple]]:
    """Every kernel call of the agents' in-process run of `sc`, with its inputs."""
    rec = Recorder(kernel._kernel)
    kernel._kernel = rec
    try:
        inprocess.run(sc, fast=False)
    finally:
        kernel._kernel = rec.real
    return rec.calls


def replay(calls, real) -> float:
    """Seconds to make just those calls, in order (outputs into the recorded buffers)."""
    fns = [(getattr(real, name), args) for name, args in calls]
    t0 = time.perf_counter()
    for fn, args in fns:
        fn(*args)
    return time.perf_counter() - t0


def wall(fn, rounds: int) -> float:
    best = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def four_robots(sc):
    """The scenario's first four robots (the leader and three followers)."""
    d = S.to_dict(sc)
    d["robots"] = d["robots"][:4]
    d["formation"]["offsets"] = d["formation"]["offsets"][:3]
    d["name"] = f"{sc.name}-4"
    return S.from_dict(d)


ALL_CASES = tuple((m, d) for m in fastpath.MODELS for d in (0.0, 0.2))
PLANT_CASES = (("predict", 0.0), ("compensate", 0.2))


def fast_path(sc, ticks: int, rounds: int = 5, cases=ALL_CASES, plant: str = "ideal") -> None:
    """The fast path's ratio to its kernel calls alone, and its speed-up over the agents' path."""
    print(f"\n{sc.name} (n = {sc.n}), plant {plant}, {ticks} ticks; wall: the whole"
          f" inprocess.run; kernel: replay of the same run's _kernel calls; best of {rounds}"
          " each, alternated")
    print(f"{'model':10s} {'delay':>5s} {'ticks':>5s} {'wall':>8s} {'kernel':>8s} {'ratio':>6s}"
          f" {'old':>8s} {'speed-up':>8s}  calls in the baseline")  # fmt: skip
    for model, delay in cases:
        run_sc = sc.with_overrides(peer_model=model, delay=delay, t_max=ticks * sc.H)
        assert fastpath.delay_ticks(run_sc) is not None
        r = inprocess.run(run_sc)
        calls = recorded_calls(run_sc)
        counts = collections.Counter(name for name, _ in calls)
        new = base = math.inf
        for _ in range(rounds):  # alternated, so that a busy spell hits both alike
            new = min(new, wall(lambda run_sc=run_sc: inprocess.run(run_sc), 1))
            base = min(base, replay(calls, kernel._kernel))
        old = wall(lambda run_sc=run_sc: inprocess.run(run_sc, fast=False), 1)
        what = ", ".join(f"{name} {c}" for name, c in sorted(counts.items()))
        print(f"{model:10s} {delay:5.1f} {r.summary['ticks']:5d} {new:8.3f} {base:8.3f}"
              f" {new / base:6.2f} {old:8.3f} {old / new:7.1f}x  {what}")  # fmt: skip


def agents_path(sc, ticks: int, rounds: int, models) -> None:
    """ticks/s of the agents' path (no fast path, no shortcut) per model and delay."""
    print(f"agents' path, {sc.name} (n = {sc.n}), {ticks} ticks, best of {rounds}")
    for model in models:
        for delay in (0.0, 0.2):
            run_sc = sc.with_overrides(peer_model=model, delay=delay, t_max=ticks * sc.H)
            run = lambda run_sc=run_sc: inprocess.run(run_sc, fast=False, shortcut=False)  # noqa: E731
            best = wall(run, rounds)
            print(f"{model:11s} {delay:4.1f} {ticks / best:9,.0f} ticks/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--plant-ticks", type=int, default=3000)
    ap.add_argument("--no-full", action="store_true", help="skip the full runs")
    ap.add_argument("--fast-path", action="store_true", help="only the fast path's ratios")
    ap.add_argument("--ticks", type=int, default=3000, help="ticks of the --fast-path runs")
    ap.add_argument("--four", action="store_true", help="--fast-path also on 4 robots")
    ap.add_argument("--agents", action="store_true", help="only the agents' path, ticks/s")
    ap.add_argument("--models", default=",".join(PEER_MODELS), help="--agents' models")
    ap.add_argument("--rounds", type=int, default=3, help="--agents: best of this many runs")
    args = ap.parse_args()
    name = args.scenario
    sc = S.load(name)
    if args.agents:
        agents_path(sc, args.ticks, args.rounds, args.models.split(","))
        return
    if args.fast_path:
        fast_path(sc, args.ticks)
        fast_path(sc.with_plant_file("mild"), args.ticks, cases=PLANT_CASES, plant="mild")
        if args.four:
            fast_path(four_robots(sc), args.ticks)
            mild = four_robots(sc).with_plant_file("mild")
            fast_path(mild, args.ticks, cases=PLANT_CASES, plant="mild")
        return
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
