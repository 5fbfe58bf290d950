"""A short wire stress (benchmarks/wire_stress.py): the conformance listener of tests/wire_programs/
against four short distributed runs, relay and p2p, with and without a busy loop per core, each
with the listener stopped (SIGSTOP) for 1 s from Tick T-20 on, as a machine too busy to run it
would, so that the Stop comes while twenty rows are still on their way to it. Every run: every
row 0..T taken exactly once and in order, the Stop of tick T, rows bit for bit trajectory.npz's,
on both wires."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from helpers import alive, descendants, load_run

ROOT = Path(__file__).resolve().parents[1]
T = 200  # t_max 20 s at H = 0.1 s


def run_to_end(cmd: list[str], timeout: float) -> tuple[int, str]:
    """Run `cmd` in a session of its own; every process it started (seen while it ran) is killed
    afterwards, even when it fails or overruns `timeout`."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    seen: set[int] = set()
    deadline = time.monotonic() + timeout
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            seen.update(descendants(proc.pid))
            time.sleep(0.2)
    finally:
        for pid in [proc.pid, *seen]:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
        out = proc.communicate()[0].decode(errors="replace")
    return proc.returncode, out


def test_a_stalled_listener_still_gets_every_row_in_order(tmp_path):
    runs, report = tmp_path / "runs", tmp_path / "stress.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "wire_stress.py"), "--runs", "4",
           "--t-max", "20", "--wire", "both", "--busy", "0.5", "--stall", "1000",
           "--stall-at", "20", "--seed", "1", "--out", str(runs),
           "--json", str(report)]  # fmt: skip
    rc, out = run_to_end(cmd, timeout=240)
    assert report.exists(), out
    trials = json.loads(report.read_text())["trials"]
    assert {(t["wire"], t["busy"]) for t in trials} == {
        (w, b) for w in ("relay", "p2p") for b in (False, True)
    }, out
    assert all(t["stalls"] == 1 for t in trials), out
    # checked here again from the files, not only by the script
    for t in trials:
        name = f"run-{t['index']:03d}"
        arrays, summary = load_run(runs / name)
        assert summary["outcome"] == "t_max" and summary["ticks"] == T, summary["reason"]
        with np.load(runs / f"{name}-listener.npz") as z:
            got = {k: z[k] for k in z.files}
        where = f"{name} ({t['wire']}, {'busy' if t['busy'] else 'idle'})"
        assert str(got["outcome"]) == "t_max" and int(got["stop_tick"]) == T, where
        # every row once, in the order the listener took them, on both wires
        assert got["received"].tolist() == list(range(T + 1)), (where, t["problems"])
        ticks = got["ticks"]
        assert ticks.tolist() == list(range(T + 1)), where
        assert got["state"].tobytes() == arrays["state"][ticks].tobytes(), where
        assert got["t"].tobytes() == arrays["t"][ticks].tobytes(), where
        assert json.loads(str(got["drops"])) == {}, where
    assert all(not t["problems"] for t in trials), out
    assert rc == 0, out
