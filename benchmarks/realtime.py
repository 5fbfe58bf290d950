"""Free-running runs: the tick rate asked for against the rate achieved, per RATE.

    python benchmarks/realtime.py [--rates 1,5,20,50,100,200] [--scenario line] [--ticks 300]
                                  [--no-record] [--lockstep]

For each RATE, `trailerflock run SCENARIO --realtime RATE` over `--ticks` ticks (RATE 1 and 5:
at most 10 s of wall time), then from its summary.json: ticks/s asked (RATE / H) and achieved
(from tick 0 to the ending), their ratio, whether the flock kept up (within 5 %), ticks
announced more than one period late, the recorder's last tick and the tail from the last tick
to the files. `--lockstep` adds the lockstep run of the same length in the same minutes: the
rate a free-running run can be expected to keep up to.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from trailerflock.scenario import load

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]


def run(scenario: str, t_max: float, out: Path, extra: list[str]) -> dict:
    cmd = [*CLI, "run", scenario, "--t-max", repr(t_max), "--quiet", "--out", str(out), *extra]
    subprocess.run(cmd, capture_output=True, timeout=900)
    return json.loads((out / "summary.json").read_text())


def recorded(out: Path) -> str:
    log = out / "logs" / "recorder.log"
    if not log.exists():
        return "-"
    lines = [x for x in log.read_text().splitlines() if "up to tick" in x]
    return lines[-1].rsplit(" ", 1)[1] if lines else "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", default="1,5,20,50,100,200")
    ap.add_argument("--scenario", default="line")
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--lockstep", action="store_true")
    args = ap.parse_args(argv)
    H = load(args.scenario).H
    base = Path(tempfile.mkdtemp(prefix="trailerflock-realtime-"))
    extra = ["--no-record"] if args.no_record else []
    print(f"{'RATE':>6} {'asked':>8} {'achieved':>9} {'ratio':>6} {'kept up':>8} {'late':>5}"
          f" {'recorded':>9} {'tail s':>7}")  # fmt: skip
    for rate in [float(r) for r in args.rates.split(",")]:
        ticks = min(args.ticks, int(10 * rate / H))  # slow rates: at most 10 s of wall time
        out = base / f"rate-{rate:g}"
        s = run(args.scenario, ticks * H, out, [*extra, "--realtime", repr(rate)])
        asked, got = s["realtime_requested_ticks_per_s"], s["realtime_achieved_ticks_per_s"]
        tail = s["wall_s"] - s["startup_s"] - s["ticks"] / got
        kept = str(s["realtime_kept_up"])
        print(f"{rate:6g} {asked:8.1f} {got:9.1f} {got / asked:6.3f} {kept:>8}"
              f" {s['realtime_late_ticks']:5d} {recorded(out):>9} {tail:7.2f}")  # fmt: skip
    if args.lockstep:
        s = run(args.scenario, args.ticks * H, base / "lockstep", extra)
        print(f"lockstep, same length: {s['lockstep_ticks_per_s']:.1f} ticks/s")
    print(f"folders in {base}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
