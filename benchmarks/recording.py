"""Cost of the Rerun recorder per tick: log 36,000 arrowhead ticks to an .rrd file.

    python benchmarks/recording.py [--ticks 36000] [--batch 500] [--out DIR] [--trajectory NPZ]
        [--verify]

Feeds `Recorder.log_tick` with a real arrowhead trajectory (integrated here for 1,000 ticks and
cycled, or read from a `trajectory.npz`), then closes the recorder. Prints wall-clock and CPU
time (all threads of this process, rerun's included) per tick and in total, and the file size.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from trailerflock import scenario
from trailerflock.agents import kernel
from trailerflock.recorder.recording import Recorder


def trajectory(sc: scenario.Scenario, ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state (K, n, 7), sigma (K, n, 3), L (K,)) of the first `ticks` ticks."""
    pk = sc.flock_params().packed()
    s, moving = sc.start_state(), np.ones(sc.n, dtype=bool)
    S, SG, L = [], [], []
    for _ in range(ticks):
        new, sg = kernel.integrate(s, *pk, moving, sc.dt, sc.substeps)
        S.append(s), SG.append(sg), L.append(kernel.lyapunov(s, *pk))
        s = new
    return np.array(S), np.array(SG), np.array(L)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=36_000)
    ap.add_argument("--batch", type=int, default=500, help="ticks per send (Recorder batch)")
    ap.add_argument("--out", type=Path, default=None, help="keep the .rrd in this folder")
    ap.add_argument("--trajectory", type=Path, default=None, help="a trajectory.npz to replay")
    ap.add_argument(
        "--verify", action="store_true", help="also run `rerun rrd verify` (slow on big files)"
    )
    args = ap.parse_args()

    sc = scenario.load("arrowhead")
    if args.trajectory:
        d = np.load(args.trajectory)
        S, SG, L = d["state"], d["sigma"], d["lyapunov"]
    else:
        S, SG, L = trajectory(sc, min(1000, args.ticks))
    with tempfile.TemporaryDirectory() as tmp:
        path = (args.out or Path(tmp)) / "recording.rrd"
        wall0, cpu0 = time.perf_counter(), time.process_time()
        rec = Recorder(sc, path, batch=args.batch)
        wall1, cpu1 = time.perf_counter(), time.process_time()
        m = len(L)
        for k in range(args.ticks):
            j = k % m
            rec.log_tick(k, k * sc.H, S[j], SG[j], float(L[j]))
        wall2, cpu2 = time.perf_counter(), time.process_time()
        rec.close()
        wall3, cpu3 = time.perf_counter(), time.process_time()
        size = path.stat().st_size
        cli = str(Path(sys.executable).with_name("rerun"))
        stats = subprocess.run(
            [cli, "rrd", "stats", "--no-decode", str(path)], capture_output=True, text=True
        ).stdout
        bound = re.search(r"theoretical lower bound:\s*(\d+)", stats)
        effective = re.search(r"effective:\s*(\d+)", stats)
        verify_rc: int | str = "skipped"
        if args.verify:
            verify_rc = subprocess.run(
                [cli, "rrd", "verify", str(path)], capture_output=True
            ).returncode
    per = 1e6 / args.ticks
    print(f"recorder: {args.ticks} ticks of {sc.name} (n = {sc.n}), batch {args.batch}")
    print(f"  open      {wall1 - wall0:8.3f} s wall  {cpu1 - cpu0:8.3f} s cpu")
    w, c = (wall2 - wall1) * per, (cpu2 - cpu1) * per
    print(f"  log_tick  {w:8.1f} µs/tick wall  {c:8.1f} µs/tick cpu")
    print(f"  close     {wall3 - wall2:8.3f} s wall  {cpu3 - cpu2:8.3f} s cpu")
    total_w, total_c = wall3 - wall1, cpu3 - cpu1
    print(
        f"  total     {total_w:8.3f} s wall ({total_w * per:.1f} µs/tick)  "
        f"{total_c:8.3f} s cpu ({total_c * per:.1f} µs/tick)"
    )
    print(f"  file      {size / 1e6:8.1f} MB   rerun rrd verify: rc {verify_rc}")
    if bound and effective:
        print(f"  chunks    {effective[1]} (lower bound {bound[1]}, `rerun rrd stats`)")
    return 0 if verify_rc in (0, "skipped") else 1


if __name__ == "__main__":
    sys.exit(main())
