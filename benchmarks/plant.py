"""Benchmark: the distributed lockstep with imperfect robots against the same run with ideal ones.

Usage: python benchmarks/plant.py [SCENARIO] [--ticks 2000] [--rounds 3] [--plant realistic]
       [--wire relay]

Runs `trailerflock run SCENARIO --no-record` with and without `--plant PLANT`, alternating, in
the same session (the machine's speed drifts), and prints each run's lockstep ticks/s (from tick
0's announcement to the ending, summary.json), the medians and their ratio (target: the
imperfect flock within 10 % of the ideal one).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CLI = [sys.executable, "-m", "trailerflock.experiment.cli", "run"]


def one(scenario: str, ticks: int, plant: str | None, wire: str, out: Path) -> float:
    args = [scenario, "--no-record", "--quiet", "--t-max", str(ticks * 0.1), "--wire", wire,
            "--out", str(out)]  # fmt: skip
    if plant:
        args += ["--plant", plant]
    subprocess.run(CLI + args, check=False, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    if summary["outcome"] not in ("t_max", "converged"):
        raise SystemExit(f"{scenario} ({plant or 'ideal'}): {summary['outcome']}")
    return float(summary["lockstep_ticks_per_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--plant", default="realistic")
    ap.add_argument("--wire", default="relay", choices=("relay", "p2p"))
    a = ap.parse_args()
    rates: dict[str, list[float]] = {"ideal": [], "imperfect": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            for label, plant in (("ideal", None), ("imperfect", a.plant)):
                rate = one(a.scenario, a.ticks, plant, a.wire, Path(tmp) / f"{label}-{r}")
                rates[label].append(rate)
                print(f"round {r + 1} {label:9s}: {rate:7.1f} lockstep ticks/s", flush=True)
    ideal, bent = (statistics.median(rates[k]) for k in ("ideal", "imperfect"))
    print(f"median: ideal {ideal:.1f}, imperfect ({a.plant}) {bent:.1f} ticks/s;"
          f" ratio {bent / ideal:.3f} (target >= 0.90), {a.scenario}, {a.wire},"
          f" {a.ticks} ticks")  # fmt: skip


if __name__ == "__main__":
    main()
