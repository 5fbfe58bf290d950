"""Benchmark: `trailerflock export RUN --mcap FILE` on a full run (target: the full arrowhead,
36,208 ticks, in under 30 s).

Usage: python benchmarks/export.py [SCENARIO] [--ticks N] [--rounds 3] [--run DIR]

Runs SCENARIO in-process without recording (to its end, or N ticks with --ticks), or takes the
finished run folder --run DIR, then exports it `--rounds` times in this process and prints each
export's seconds, messages/s and MB, and the median (the machine's speed drifts: compare only
figures of one session).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = [sys.executable, "-m", "trailerflock.experiment.cli", "run"]


def make_run(scenario: str, ticks: int | None, out: Path) -> None:
    args = [scenario, "--inprocess", "--no-record", "--quiet", "--out", str(out)]
    if ticks is not None:
        from trailerflock import as_scenario

        args += ["--t-max", repr(ticks * as_scenario(scenario).H)]
    done = subprocess.run(CLI + args, capture_output=True, text=True)
    if not (out / "trajectory.npz").is_file():
        raise SystemExit(f"the run failed: {done.stderr.strip()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--ticks", type=int, default=None, help="cut the run (default: to its end)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--run", type=Path, default=None, help="export this run folder instead")
    args = ap.parse_args()

    from trailerflock.ros2.export import export_mcap

    with tempfile.TemporaryDirectory(prefix="tf-export-") as tmp:
        folder = args.run
        if folder is None:
            folder = Path(tmp) / "run"
            start = time.perf_counter()
            make_run(args.scenario, args.ticks, folder)
            print(f"run: {folder} ({time.perf_counter() - start:.1f} s)")
        seconds = []
        for r in range(args.rounds):
            path = Path(tmp) / f"export{r}.mcap"
            start = time.perf_counter()
            stats = export_mcap(folder, path)
            s = time.perf_counter() - start
            seconds.append(s)
            print(f"export {r + 1}: {s:.2f} s, {stats['messages'] / s:,.0f} messages/s,"
                  f" {stats['bytes'] / 1e6:.1f} MB, {stats['messages']:,} messages,"
                  f" {stats['rows']:,} rows")  # fmt: skip
            path.unlink()
        med = statistics.median(seconds)
        print(f"median: {med:.2f} s, {stats['messages'] / med:,.0f} messages/s,"
              f" {stats['bytes'] / 1e6:.1f} MB ({stats['bytes'] / stats['rows']:,.0f} B/row)"
              f" [target: full arrowhead < 30 s]")  # fmt: skip


if __name__ == "__main__":
    main()
