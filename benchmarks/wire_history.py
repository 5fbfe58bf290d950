"""Benchmark: what the wire's history (docs/wire.md §9) costs a distributed run.

Alternates, round after round in the same minutes, the lockstep rate of `trailerflock run`
(arrowhead, recorder on, `--t-max` ticks) of two installs (`--old PYTHON`: e.g. a venv of the code
before the history; `--new PYTHON`: this one), each without and with a listener attached from
tick 0 (`--old-listener` / `--new-listener`: the conformance listener of each version, started on
run.json; the launcher's first agent is held back until it is subscribed, as in
tests/test_wire_conformance.py). Prints each round's `lockstep_ticks_per_s` (summary.json), the
medians, and new/old ratios.

Usage: python benchmarks/wire_history.py --old /path/old/.venv/bin/python
           [--new PYTHON] [--old-listener PATH] [--new-listener PATH] [--ticks 3000]
           [--rounds 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
LISTENER = HERE.parent / "tests" / "wire_programs" / "listener.py"

LAUNCH = r"""
import sys
from pathlib import Path
from trailerflock import scenario as S
from trailerflock.experiment.launcher import run_distributed
from trailerflock.experiment.options import RunOptions

out, flag, t_max = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
GATE = 'i=0; while [ ! -e "$0" ] && [ $i -lt 1500 ]; do sleep 0.02; i=$((i+1)); done; exec "$@"'

def wrap(name, cmd):
    return ["sh", "-c", GATE, flag, *cmd] if flag != "-" and name == "agent A1" else cmd

sc = S.load("arrowhead").with_time(t_max=t_max)
summary = run_distributed(sc, RunOptions(record=True, progress=False), out, wrap=wrap)
print(summary["outcome"])
"""


def one_run(python: str, listener: str | None, ticks: int, folder: Path) -> float:
    """The lockstep ticks/s of one run (and its listener's exit status checked)."""
    out, flag = folder / "run", folder / "listening"
    t_max = ticks * 0.1
    launcher = subprocess.Popen(
        [python, "-c", LAUNCH, str(out), str(flag) if listener else "-", repr(t_max)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lis = None
    try:
        if listener:
            deadline = time.monotonic() + 60
            while not (out / "run.json").exists():
                if time.monotonic() > deadline or launcher.poll() is not None:
                    raise RuntimeError(f"no run.json: {launcher.stderr.read()}")
                time.sleep(0.02)
            lis = subprocess.Popen(
                [python, listener, str(out / "run.json"), "--out", str(folder / "rows.npz"),
                 "--ready-file", str(flag), "--timeout", "60"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
        _, err = launcher.communicate(timeout=900)
        if lis is not None:
            _, lerr = lis.communicate(timeout=60)
            if lis.returncode != 0:
                raise RuntimeError(f"listener failed: {lerr}")
    finally:
        for proc in (launcher, lis):
            if proc is not None and proc.poll() is None:
                proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    if summary["outcome"] != "t_max":
        raise RuntimeError(f"run ended {summary['outcome']}: {summary['reason']} {err}")
    return float(summary["lockstep_ticks_per_s"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wire_history")
    ap.add_argument("--old", required=True, help="python of the install to compare against")
    ap.add_argument("--new", default=sys.executable, help="python of this install")
    ap.add_argument("--old-listener", help="the old install's listener (default: no listener)")
    ap.add_argument("--new-listener", default=str(LISTENER))
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", help="append the figures as one JSON line")
    args = ap.parse_args(argv)
    cases = [("old", args.old, None), ("new", args.new, None)]
    if args.old_listener:
        cases.append(("old + listener", args.old, args.old_listener))
    cases.append(("new + listener", args.new, args.new_listener))
    rates: dict[str, list[float]] = {name: [] for name, _, _ in cases}
    for r in range(args.rounds):
        for name, python, listener in cases:
            with tempfile.TemporaryDirectory(prefix="tf-hist-") as tmp:
                rate = one_run(python, listener, args.ticks, Path(tmp))
            rates[name].append(rate)
            print(f"round {r + 1}: {name:15s} {rate:8.1f} ticks/s", flush=True)
    med = {name: statistics.median(v) for name, v in rates.items()}
    print(f"\narrowhead, recorder on, {args.ticks} ticks, {args.rounds} rounds (median):")
    for name, value in med.items():
        print(f"  {name:15s} {value:8.1f} ticks/s  (min {min(rates[name]):.1f}, max"
              f" {max(rates[name]):.1f})")  # fmt: skip
    print(f"  new / old                {med['new'] / med['old']:.3f}")
    if "old + listener" in med:
        print(f"  new+L / old+L            {med['new + listener'] / med['old + listener']:.3f}")
    print(f"  new+L / old              {med['new + listener'] / med['old']:.3f}")
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps({"ticks": args.ticks, "rates": rates, "median": med}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
