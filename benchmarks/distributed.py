"""Benchmark: lockstep ticks/s of distributed runs for n = 6, 12 and 24 agent processes, against a
bare Zenoh tick/reply barrier with the same number of workers, and the full distributed arrowhead.

Usage: python benchmarks/distributed.py [--ticks 400] [--sizes 6,12,24] [--no-full] [--no-baseline]
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import tempfile
import time
import tomllib
from importlib import resources
from pathlib import Path

import tomli_w

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]
HERE = Path(__file__).resolve().parent


def grid_flock(n: int, ticks: int) -> dict:
    """The arrowhead's robots and gains, n of them in rows of three, each on its ghost target."""
    text = (resources.files("trailerflock.scenario.builtins") / "arrowhead.toml").read_text()
    sc = tomllib.loads(text)
    template = copy.deepcopy(sc["robots"][1])
    lead = (10.0 + 6.0 * ((n - 1) // 3 + 1), 14.0)
    robots = [dict(copy.deepcopy(sc["robots"][0]), start=dict(sc["robots"][0]["start"]))]
    robots[0]["start"].update(x=lead[0], y=lead[1])
    offsets = []
    for k in range(1, n):
        row, col = divmod(k - 1, 3)
        x, y = lead[0] - 6.0 * (row + 1), lead[1] + 3.5 * (col - 1)
        r = copy.deepcopy(template)
        r["id"] = f"A{k + 1}"
        r["start"] = dict(template["start"], x=x, y=y)
        robots.append(r)
        offsets.append([lead[0] - x, lead[1] - y])
    sc.update(name=f"grid{n}", robots=robots, formation={"offsets": offsets})
    sc["target"].update(x=lead[0] + 200.0)
    sc["obstacles"] = []
    sc["run"]["t_max"] = ticks * sc["run"]["H"]
    return sc


def run(scenario_arg: str, out: Path) -> dict:
    subprocess.run(
        [*CLI, "run", scenario_arg, "--no-record", "--quiet", "--out", str(out)],
        check=False,
        capture_output=True,
    )
    return json.loads((out / "summary.json").read_text())


def baseline(n: int, seconds: float) -> float:
    """Ticks/s of the bare Zenoh tick/reply barrier (benchmarks/zenoh_baseline.py) with n
    workers, each tick carrying the n replies of the last one (what the relay wire does)."""
    sys.path.insert(0, str(HERE))
    import zenoh_baseline

    rate, _cpu = zenoh_baseline.measure(n, zenoh_baseline.Settings(bundle=True), seconds)
    return rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=400)
    ap.add_argument("--sizes", default="6,12,24")
    ap.add_argument("--no-full", action="store_true", help="skip the full arrowhead run")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(
            f"{'n':>3} {'protocol ticks/s':>17} {'bare barrier':>13} {'ratio':>6} {'startup s':>10}"
        )
        for n in (int(x) for x in args.sizes.split(",")):
            path = tmp / f"grid{n}.toml"
            path.write_text(tomli_w.dumps(grid_flock(n, args.ticks)))
            s = run(str(path), tmp / f"out{n}")
            rate = s["lockstep_ticks_per_s"]
            base = None if args.no_baseline else baseline(n, 3.0)
            ratio = f"{base / rate:6.2f}" if base and rate else "     -"  # cost vs bare barrier
            base_s = f"{base:13.0f}" if base else f"{'-':>13}"
            print(f"{n:3d} {rate:17.0f} {base_s} {ratio} {s['startup_s']:10.1f}", flush=True)
        if not args.no_full:
            t0 = time.perf_counter()
            s = run("arrowhead", tmp / "full")
            wall = time.perf_counter() - t0
            print(
                f"full distributed arrowhead: {s['outcome']} at t = {s['t_end']:.1f},"
                f" {s['ticks']} ticks, {wall:.1f} s wall (launcher), {s['wall_s']:.1f} s world,"
                f" {s['lockstep_ticks_per_s']:.0f} ticks/s in lockstep"
            )


if __name__ == "__main__":
    main()
