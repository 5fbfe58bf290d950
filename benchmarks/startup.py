"""Startup stress: many short distributed runs, children started in every order; all must start.

    python benchmarks/startup.py --runs 200 --busy 2 [--seed 1] [--scenario line] [--json F]

Run i has the wire `relay` or `p2p` (i % 2), the recorder on or off ((i // 2) % 2), and one
process started late ((i // 4) % 4: none, the world, one drawn agent, the recorder) by a seeded
draw of 0.5 to 3 s (its command becomes `sh -c 'sleep S; exec CMD'`, so its PID is the child's).
Every run lasts a few ticks (`--t-max`, 0.5 s of sim time: 5 ticks). A run passes when it ends
at `t_max` with every tick in trajectory.npz (and, recording, in recording.rrd up to the last
tick) and no process of it is left. `--busy N` keeps N busy-loop processes running throughout,
one per core to load the machine. Prints one line per run and a tally; exits 1 if any failed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from procs import alive, busy_loops, descendants, stop  # benchmarks/procs.py, beside this

from trailerflock.experiment.launcher import run_distributed
from trailerflock.experiment.options import RunOptions
from trailerflock.scenario import load

LATE = ("none", "world", "agent", "recorder")


@dataclass
class Trial:
    """One short run: its settings, who started late and by how much, how it ended."""

    index: int
    wire: str
    record: bool
    late: str
    late_s: float
    outcome: str = ""
    ticks: int = -1
    recorded_to: int | None = None
    startup_s: float | None = None
    wall_s: float = 0.0
    left: int = 0
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


def plan(runs: int, seed: int, ids: list[str]) -> list[tuple[Trial, str | None]]:
    """Every run's settings and the name of its late child ("agent A3", ...), seeded."""
    rng = random.Random(seed)
    out = []
    for i in range(runs):
        late = LATE[(i // 4) % 4]
        trial = Trial(i, ("relay", "p2p")[i % 2], (i // 2) % 2 == 0, late, 0.0)
        if late == "none":
            out.append((trial, None))
            continue
        trial.late_s = round(rng.uniform(0.5, 3.0), 2)
        if late == "recorder" and not trial.record:
            late = "agent"  # no recorder to start late
        name = late if late != "agent" else f"agent {rng.choice(ids)}"
        trial.late = name
        out.append((trial, name))
    return out


def recorded_to(path: Path) -> int | None:
    """The newest tick in a recording's time series of L (None: no such rows)."""
    import warnings

    from rerun.chunk import RrdReader

    ticks: list[int] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(path).stream():
            if chunk.is_static or chunk.entity_path.lstrip("/") != "plots/lyapunov/L":
                continue
            ticks += chunk.to_record_batch().column("tick").to_pylist()
    return max(ticks) if ticks else None


def one(trial: Trial, late_name: str | None, sc, out: Path, ignore: set[int]) -> Trial:
    """Run `trial` into `out` and check it."""

    def wrap(name: str, cmd: list[str]) -> list[str]:
        if name != late_name:
            return cmd
        return ["sh", "-c", 'sleep "$0"; exec "$@"', str(trial.late_s), *cmd]

    opts = RunOptions(record=trial.record, wire=trial.wire, progress=False)
    t0 = time.perf_counter()
    try:
        summary = run_distributed(sc, opts, out, wrap=wrap)
    except Exception as exc:  # a failed start is a failed trial, reported, not a crash
        trial.error = f"{type(exc).__name__}: {exc}"
        return trial
    finally:
        trial.wall_s = round(time.perf_counter() - t0, 2)
        trial.left = len([p for p in descendants(os.getpid()) if alive(p) and p not in ignore])
    trial.outcome, trial.ticks = summary["outcome"], summary["ticks"]
    trial.startup_s = summary.get("startup_s")
    last = round(sc.t_max / sc.H)
    problems = []
    if trial.outcome != "t_max" or trial.ticks != last:
        problems.append(f"ended {trial.outcome} after {trial.ticks} ticks: {summary['reason']}")
    if trial.record:
        trial.recorded_to = recorded_to(out / "recording.rrd")
        if trial.recorded_to != last:
            problems.append(f"recording ends at tick {trial.recorded_to}, not {last}")
    if trial.left:
        problems.append(f"{trial.left} processes left")
    trial.error = "; ".join(problems)
    return trial


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes (one per core)")
    ap.add_argument("--scenario", default="line")
    ap.add_argument("--t-max", type=float, default=0.5)
    ap.add_argument("--out", type=Path, help="keep the run folders here (default: a temp dir)")
    ap.add_argument("--json", type=Path, help="write the trials here")
    args = ap.parse_args(argv)
    sc = load(args.scenario).with_time(t_max=args.t_max)
    base = args.out or Path(tempfile.mkdtemp(prefix="trailerflock-startup-"))
    loops = busy_loops(args.busy)
    ignore = {p.pid for p in loops}
    trials = []
    try:
        for trial, late in plan(args.runs, args.seed, sc.ids):
            trials.append(one(trial, late, sc, base / f"run-{trial.index:03d}", ignore))
            t = trials[-1]
            late_text = f"{t.late} +{t.late_s:g} s" if t.late != "none" else "none late"
            print(f"run {t.index:3d} {t.wire:5s} {'rec' if t.record else '---'} {late_text:16s}"
                  f" {t.outcome or '-':10s} ticks={t.ticks} startup={t.startup_s}"
                  f" wall={t.wall_s:.1f} s {'ok' if t.ok else 'FAILED: ' + t.error}",
                  flush=True)  # fmt: skip
    finally:
        stop(loops)
    failed = [t for t in trials if not t.ok]
    starts = sorted(t.startup_s for t in trials if t.startup_s is not None)
    median = starts[len(starts) // 2] if starts else None
    print(f"{len(trials) - len(failed)} passed, {len(failed)} failed"
          f" (startup median {median} s, max {starts[-1] if starts else None} s;"
          f" busy loops {args.busy}; folders in {base})")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps([asdict(t) for t in trials], indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
