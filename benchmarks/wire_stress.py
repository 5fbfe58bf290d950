"""Wire stress: the conformance listener against many short distributed runs; every tick must come.

    python benchmarks/wire_stress.py --runs 100 [--t-max 20] [--wire both] [--busy 0.5]
        [--loops N] [--nice N] [--stall MS [--stall-at K]] [--scenario arrowhead]
        [--listener PATH [--received ticks]] [--seed 1] [--out DIR] [--json F]

Each run is a distributed lockstep run of `--scenario` with `--t-max` (20 s: 200 ticks), not
recorded, watched by the listener of tests/wire_programs/ (or `--listener PATH`, a program with
the same command line and output) as in tests/test_wire_conformance.py: the listener starts once
run.json is there, and the launcher's `wrap` hook holds agent A1 back until the listener has
touched its ready file, so it hears the run from the start states on. `--wire both` alternates
relay and p2p; `--busy F` puts a fraction F of the runs (spread evenly over both wires) under one
busy-loop process per core (or `--loops N` of them), started before the run and killed after
it. `--nice N` starts the listener at niceness N (a listener in the background: it then falls
behind when the machine is busy); `--stall MS` stops it (SIGSTOP, SIGCONT) for MS ms at random
moments, every 2 to 6 times MS, as a machine too busy to run it would, or with `--stall-at K`
once, when the world announces Tick T-K (this script subscribes to the run's ticks for that), so
that the Stop comes while the listener is stopped. `--seed` shuffles the order in which the
planned runs are carried out (and draws the stalls).

A run passes when the world ended it at `t_max` after T ticks and the listener exited 0 with the
Stop of tick T, having taken (its saved array `received`, in the order taken) every row 0..T of
the world's row stream exactly once and in increasing order, with every row it wrote (state, t,
sigma) bit for bit trajectory.npz's, no message dropped, and no process left.
`--received ticks` checks a listener of schema 2 instead (`--listener` of the code before the
row stream; its `received` are the Ticks 0..T-1, its rows 1..T-1 come with them on relay, on p2p
from the AgentStates or not at all), which is how the old code's figures were measured. Prints
one line per run (what was missing, duplicated or out of order), then the failures by kind with
a Wilson 95 % interval of the failure rate, overall and per wire and load. Exits 1 if any run
failed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from procs import alive, busy_loops, descendants, stop  # benchmarks/procs.py, beside this

from trailerflock.experiment.launcher import run_distributed
from trailerflock.experiment.options import RunOptions
from trailerflock.experiment.study import wilson
from trailerflock.protocol import keys, session
from trailerflock.scenario import load

ROOT = Path(__file__).resolve().parents[1]
LISTENER = ROOT / "tests" / "wire_programs" / "listener.py"
# holds a child back until the file "$0" exists (at most 30 s), then execs it in the same process
GATE = 'i=0; while [ ! -e "$0" ] && [ $i -lt 1500 ]; do sleep 0.02; i=$((i+1)); done; exec "$@"'
KINDS = ("missing", "duplicated", "out_of_order", "no_stop", "rows", "drops", "run", "left")


@dataclass
class Trial:
    """One run: its settings, what the listener took, what went wrong (`problems` by kind)."""

    index: int
    wire: str
    busy: bool
    outcome: str = ""
    ticks: int = -1
    stop_tick: int | None = None
    received: int = 0  # rows (or Ticks, --received ticks) the listener took
    rows: int = 0  # rows the listener wrote
    missing: list[int] = field(default_factory=list)
    duplicated: list[int] = field(default_factory=list)
    out_of_order: list[int] = field(default_factory=list)  # ticks taken after a greater one
    stalls: int = 0  # times the listener was stopped (--stall)
    wall_s: float = 0.0
    problems: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


def plan(runs: int, wires: list[str], busy: float, seed: int) -> list[Trial]:
    """Run i has wire `wires[i % len(wires)]`; the busy ones are spread evenly over the groups
    of one run per wire (group j is busy when floor((j + 1) F) > floor(j F)). The list is in the
    seeded order of execution."""
    trials = []
    for i in range(runs):
        j = i // len(wires)
        loaded = math.floor((j + 1) * busy) > math.floor(j * busy)
        trials.append(Trial(i, wires[i % len(wires)], loaded))
    random.Random(seed).shuffle(trials)
    return trials


def ranges(ticks: list[int]) -> str:
    """`[196, 197, 198, 199, 5]` -> "5, 196-199"."""
    out: list[str] = []
    for k in sorted(set(ticks)):
        if out and out[-1].split("-")[-1] == str(k - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{k}"
        else:
            out.append(str(k))
    return ", ".join(out)


class Listener:
    """Starts the listener once `out`/run.json exists (from a thread, while the main thread runs
    the launcher) and, with `stall_ms`, stops it (SIGSTOP) for that long: once, when the world
    announces Tick `stall_tick` (this process subscribes to the run's ticks), or else at random
    moments, once every 2 to 6 stalls' time. `finish()` waits for its exit (it exits on the
    Stop) and kills it if late."""

    def __init__(self, program: Path, out: Path, poses: Path, flag: Path, log: Path,
                 nice: int = 0, stall_ms: float = 0.0, seed: int = 0,
                 stall_tick: int | None = None) -> None:  # fmt: skip
        self.cmd = [sys.executable, "-I", str(program), str(out / "run.json"), "--out", str(poses),
                    "--ready-file", str(flag), "--timeout", "60"]  # fmt: skip
        if nice:
            self.cmd = ["nice", "-n", str(nice), *self.cmd]  # nice execs: the PID is the listener's
        self.out, self.log, self.stall = out, log, stall_ms / 1e3
        self.rng, self.stall_tick = random.Random(seed), stall_tick
        self.proc: subprocess.Popen | None = None
        self.stalls = 0
        self.done = threading.Event()  # no listener is started after it is set
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while self.proc is None and not self.done.is_set():
            if (self.out / "run.json").exists():  # written whole (atomic) once the world listens
                with self.lock, open(self.log, "wb") as fh:
                    if not self.done.is_set():
                        self.proc = subprocess.Popen(
                            self.cmd, stdout=fh, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
            else:
                time.sleep(0.01)
        if self.stall and self.stall_tick is not None and self.proc is not None:
            self._stall_at_tick()
            return
        while self.stall and self.proc is not None and self.proc.poll() is None:
            time.sleep(self.rng.uniform(1.0, 5.0) * self.stall)
            with self.lock:
                if self.proc.poll() is not None:
                    break
                self.proc.send_signal(signal.SIGSTOP)
                try:
                    time.sleep(self.stall)
                    self.stalls += 1
                finally:
                    self.proc.send_signal(signal.SIGCONT)

    def _stall_at_tick(self) -> None:
        """Stop the listener for `stall` s on the first Tick >= `stall_tick` the world puts."""
        info = json.loads((self.out / "run.json").read_text())
        resumed = threading.Event()

        def resume() -> None:
            with self.lock:
                if self.proc.poll() is None:
                    self.proc.send_signal(signal.SIGCONT)
            resumed.set()

        def on_tick(sample: zenoh.Sample) -> None:
            tick = msgpack.unpackb(sample.payload.to_bytes())["tick"]
            with self.lock:
                if tick < self.stall_tick or self.stalls or self.proc.poll() is not None:
                    return
                self.proc.send_signal(signal.SIGSTOP)
                self.stalls += 1
            threading.Timer(self.stall, resume).start()

        opts = session.SessionOptions(connect=(info["endpoint"],))
        with (
            session.open_node(opts, "client") as zs,
            session.declare_subscriber(zs, keys.tick_key(info["run_id"]), on_tick),
        ):
            while self.proc.poll() is None and not self.done.is_set():
                time.sleep(0.02)
        if self.stalls:
            resumed.wait()

    def finish(self, timeout: float) -> int | None:
        """The listener's exit status (None: it never started or did not exit in time)."""
        self.done.set()
        with self.lock:  # started by now, or never
            proc = self.proc
        rc = None
        if proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                rc = proc.wait(timeout=timeout)
        self.kill()
        return rc

    def kill(self) -> None:
        self.done.set()
        with self.lock:
            if self.proc is not None:
                stop([self.proc])
        self.thread.join()


def check_ticks(trial: Trial, received: list[int], last: int) -> None:
    """Every tick 0..last-1 taken once, in increasing order (`received`: in the order taken; for
    rows pass last = T + 1)."""
    counts = Counter(received)
    trial.missing = [k for k in range(last) if k not in counts]
    trial.duplicated = sorted(k for k, c in counts.items() if c > 1)
    top = -1
    for k in received:
        if k < top:
            trial.out_of_order.append(k)
        top = max(top, k)
    foreign = sorted(k for k in counts if not 0 <= k < last)
    if trial.missing:
        trial.problems["missing"] = f"ticks {ranges(trial.missing)} never taken"
    if trial.duplicated:
        trial.problems["duplicated"] = f"ticks {ranges(trial.duplicated)} taken twice or more"
    if trial.out_of_order or foreign:
        seq = f"ticks {ranges(trial.out_of_order)} taken after a greater one" * bool(
            trial.out_of_order
        )
        trial.problems["out_of_order"] = seq + f"; ticks {foreign} outside 0..{last - 1}" * bool(
            foreign
        )


def check_rows(trial: Trial, got, arrays: dict, last: int, old: bool = False) -> None:
    """Every row the listener wrote is trajectory.npz's bit for bit; the rows it must have: all
    of 0..last (schema 2, `old`: on p2p rows 1..last-1 from the AgentStates, all or none)."""
    ticks = got["ticks"]
    trial.rows = len(ticks)
    problems = []
    inner = [k for k in ticks.tolist() if 0 < k < last]
    need = set(range(last + 1)) if not old or trial.wire == "relay" or inner else {0, last}
    if lost := sorted(need - set(ticks.tolist())):
        problems.append(f"rows {ranges(lost)} missing")
    if ticks.size and (ticks.min() < 0 or ticks.max() > last):
        problems.append(f"rows outside 0..{last}")
    else:
        for name, want in (("state", arrays["state"][ticks]), ("t", arrays["t"][ticks])):
            if got[name].tobytes() != want.tobytes():
                problems.append(f"{name} differs from trajectory.npz")
        # a row's sigma is the one applied over the period before it (row 0 has none)
        later = ticks[1:] if ticks.size and ticks[0] == 0 else ticks
        sigma = got["sigma"][len(ticks) - len(later) :]
        if sigma.tobytes() != arrays["sigma"][later - 1].tobytes():
            problems.append("sigma differs from trajectory.npz")
    if problems:
        trial.problems["rows"] = "; ".join(problems)


def one(trial: Trial, sc, base: Path, program: Path, args: argparse.Namespace) -> Trial:
    """Carry out `trial` in base/run-NNN and check it."""
    name = f"run-{trial.index:03d}"
    out, poses = base / name, base / f"{name}-listener.npz"
    flag, log = base / f"{name}.listening", base / f"{name}-listener.log"
    last = round(sc.t_max / sc.H)
    gated = f"agent {sc.ids[0]}"

    def wrap(child: str, cmd: list[str]) -> list[str]:
        return ["sh", "-c", GATE, str(flag), *cmd] if child == gated else cmd

    loops = busy_loops(args.loops) if trial.busy else []
    at = None if args.stall_at is None else last - args.stall_at
    listener = Listener(program, out, poses, flag, log, args.nice, args.stall,
                        seed=args.seed * 100_003 + trial.index, stall_tick=at)  # fmt: skip
    t0 = time.perf_counter()
    summary, rc = None, None
    try:
        opts = RunOptions(record=False, wire=trial.wire, progress=False)
        try:
            summary = run_distributed(sc, opts, out, wrap=wrap)
        except Exception as exc:  # a failed run is a failed trial, reported, not a crash
            trial.problems["run"] = f"{type(exc).__name__}: {exc}"
        rc = listener.finish(timeout=15)
    finally:
        listener.kill()
        trial.stalls = listener.stalls
        stop(loops)
        trial.wall_s = round(time.perf_counter() - t0, 2)
        left = [p for p in descendants(os.getpid()) if alive(p)]
        for pid in left:  # children of this run that outlived it: reported and ended
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        if left:
            trial.problems["left"] = f"{len(left)} processes left"
    if summary is not None:
        trial.outcome, trial.ticks = summary["outcome"], summary["ticks"]
        if trial.outcome != "t_max" or trial.ticks != last:
            trial.problems["run"] = f"ended {trial.outcome} after {trial.ticks} ticks"
    text = log.read_text(errors="replace").strip() if log.exists() else "never started"
    if rc != 0 or not poses.exists():
        trial.problems["no_stop"] = f"listener exit {rc}: {text[-300:]}"
        return trial
    with np.load(poses) as z:
        got = {k: z[k] for k in z.files}
    trial.stop_tick = int(got["stop_tick"])
    if str(got["outcome"]) != "t_max" or trial.stop_tick != last:
        trial.problems["no_stop"] = f"listener's Stop: {got['outcome']} at tick {trial.stop_tick}"
    received = got["received"].tolist()
    trial.received = len(received)
    old = args.received == "ticks"
    check_ticks(trial, received, last if old else last + 1)
    if (drops := json.loads(str(got["drops"]))) != {}:
        trial.problems["drops"] = f"listener dropped {drops}"
    if summary is not None:
        with np.load(out / "trajectory.npz") as z:
            arrays = {k: z[k] for k in z.files}
        check_rows(trial, got, arrays, last, old)
    return trial


def rate(trials: list[Trial], failed: int) -> str:
    lo, hi = wilson(failed, len(trials))
    return f"{failed}/{len(trials)} failed (95 % Wilson {100 * lo:.1f}-{100 * hi:.1f} %)"


def summarise(trials: list[Trial]) -> dict:
    """The tally: failures overall, by kind, by (wire, busy), and the ticks lost."""
    failed = [t for t in trials if not t.ok]
    cells = {}
    for wire in sorted({t.wire for t in trials}):
        for busy in (False, True):
            cell = [t for t in trials if t.wire == wire and t.busy == busy]
            if cell:
                bad = sum(not t.ok for t in cell)
                cells[f"{wire}{' busy' if busy else ''}"] = {
                    "runs": len(cell), "failed": bad, "wilson95": wilson(bad, len(cell)),
                }  # fmt: skip
    return {
        "runs": len(trials),
        "failed": len(failed),
        "wilson95": wilson(len(failed), len(trials)),
        "by_kind": {k: sum(k in t.problems for t in trials) for k in KINDS},
        "by_cell": cells,
        "missing_ticks": dict(sorted(Counter(k for t in trials for k in t.missing).items())),
        "wall_s": round(sum(t.wall_s for t in trials), 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--t-max", type=float, default=20.0, help="sim seconds (20: 200 ticks)")
    ap.add_argument("--wire", choices=("relay", "p2p", "both"), default="both")
    ap.add_argument("--busy", type=float, default=0.5, help="fraction of runs under busy loops")
    ap.add_argument("--loops", type=int, default=len(os.sched_getaffinity(0)),
                    help="busy-loop processes of a busy run (default: one per core)")
    ap.add_argument("--nice", type=int, default=0, help="the listener's niceness (0..19)")
    ap.add_argument("--stall", type=float, default=0.0, metavar="MS",
                    help="stop the listener for MS ms at random moments (a listener that lags)")
    ap.add_argument("--stall-at", type=int, metavar="K",
                    help="one stall only, when the world announces Tick T-K (e.g. 4)")
    ap.add_argument("--scenario", default="arrowhead")
    ap.add_argument("--listener", type=Path, default=LISTENER, help="the listener program")
    ap.add_argument("--received", choices=("rows", "ticks"), default="rows",
                    help="what the listener's `received` holds: rows 0..T (schema 3, default)"
                    " or Ticks 0..T-1 (a schema 2 listener, with --listener)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=1, help="shuffles the order of the runs")
    ap.add_argument("--out", type=Path, help="keep the run folders here (default: a temp dir)")
    ap.add_argument("--json", type=Path, help="write the trials and the tally here")
    args = ap.parse_args(argv)
    if not 0.0 <= args.busy <= 1.0:
        ap.error("--busy is a fraction in [0, 1]")
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # so that `finally` cleans up
    sc = load(args.scenario).with_time(t_max=args.t_max)
    wires = ["relay", "p2p"] if args.wire == "both" else [args.wire]
    base = args.out or Path(tempfile.mkdtemp(prefix="trailerflock-wire-stress-"))
    base.mkdir(parents=True, exist_ok=True)
    program = args.listener.resolve()
    print(f"{sc.name}, {round(sc.t_max / sc.H)} ticks, busy runs with {args.loops} loops,"
          f" listener {program} (nice {args.nice}, stalls {args.stall:g} ms"
          f"{'' if args.stall_at is None else f' at Tick T-{args.stall_at}'}), folders in {base}",
          flush=True)  # fmt: skip
    trials: list[Trial] = []
    try:
        for trial in plan(args.runs, wires, args.busy, args.seed):
            t = one(trial, sc, base, program, args)
            trials.append(t)
            what = "; ".join(f"{k}: {v}" for k, v in t.problems.items())
            what = f"FAILED {what}" if what else "ok"
            print(f"run {t.index:3d} {t.wire:5s} {'busy' if t.busy else 'idle'}"
                  f" {t.outcome or '-':7s} ticks={t.ticks} taken={t.received} rows={t.rows}"
                  f"{f' stalls={t.stalls}' if args.stall else ''}"
                  f" wall={t.wall_s:.1f} s {what}", flush=True)  # fmt: skip
            if t.outcome == "interrupted":
                break
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    tally = summarise(trials)
    print(f"{len(trials)} runs: {rate(trials, tally['failed'])}; wall {tally['wall_s']} s")
    for kind, count in tally["by_kind"].items():
        if count:
            print(f"  {kind}: {rate(trials, count)}")
    for cell, c in tally["by_cell"].items():
        cell_trials = [t for t in trials if f"{t.wire}{' busy' if t.busy else ''}" == cell]
        print(f"  {cell:10s}: {rate(cell_trials, c['failed'])}")
    if tally["missing_ticks"]:
        lost = ", ".join(f"{k}: {c}" for k, c in tally["missing_ticks"].items())
        print(f"  ticks missing (tick: runs): {lost}")
    if args.json:
        report = {"settings": {k: str(v) for k, v in vars(args).items()}, "tally": tally,
                  "trials": [asdict(t) | {"ok": t.ok} for t in trials]}  # fmt: skip
        args.json.write_text(json.dumps(report, indent=1))
    return 1 if tally["failed"] or not trials else 0


if __name__ == "__main__":
    sys.exit(main())
