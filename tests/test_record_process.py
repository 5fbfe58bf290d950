"""The recorder process in distributed runs: every tick recorded, nothing lost on Ctrl-C."""

from __future__ import annotations

import os
import signal

import numpy as np
from helpers import Launch, load_run
from test_recording import tick_rows

from trailerflock.recorder.recording import TICK_ENTITIES, verify_rrd


def test_distributed_run_records_every_tick(tmp_path):
    out = tmp_path / "rec"
    run = Launch(["arrowhead", "--t-max", "20"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", err
    ok, text = verify_rrd(out / "recording.rrd")
    assert ok, text
    rows = tick_rows(out / "recording.rrd")
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(201)), entity


def test_sigint_half_way_leaves_readable_files(tmp_path):
    out = tmp_path / "int"
    run = Launch(["arrowhead", "--t-max", "2000"], out)
    try:
        run.info()
        run.wait_tick(100)
        os.kill(run.proc.pid, signal.SIGINT)
        rc, _, err = run.wait(timeout=120)
    finally:
        run.cleanup()
    assert rc != 0
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    assert summary["outcome"] == "interrupted", err
    K = arrays["t"].shape[0]
    assert K > 100 and np.all(np.isfinite(arrays["state"]))
    ok, text = verify_rrd(out / "recording.rrd")
    assert ok, text
    rows = tick_rows(out / "recording.rrd")
    assert sorted(rows["workspace/tractors"]) == list(range(K))
