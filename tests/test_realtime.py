"""Free-running runs (`--realtime RATE`): every tick the world completed is in the recording, the
run ends as soon as the recorder has it, and the rate is what was asked where the flock keeps up."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Launch, load_run
from test_recording import tick_rows

from trailerflock.recorder.recording import TICK_ENTITIES

H = 0.1  # the line's period


@pytest.mark.parametrize("rate,t_max", [(1, 3), (5, 10), (20, 30), (50, 50)])
def test_realtime_recording_holds_every_tick(tmp_path, rate, t_max):
    out = tmp_path / f"rt{rate}"
    run = Launch(["line", "--realtime", str(rate), "--t-max", str(t_max)], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    ticks = round(t_max / H)
    assert summary["outcome"] == "t_max" and summary["ticks"] == ticks, err
    assert arrays["state"].shape[0] == ticks + 1 and np.isfinite(arrays["state"]).all()
    rows = tick_rows(out / "recording.rrd")
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(ticks + 1)), entity
    log = (out / "logs" / "recorder.log").read_text()
    assert f"up to tick {ticks}" in log, log
    # the run ends right after its last tick: startup + lockstep + a short tail for the files
    lockstep_s = ticks / summary["lockstep_ticks_per_s"]
    tail = summary["wall_s"] - summary["startup_s"] - lockstep_s
    assert tail < 5.0, (tail, summary)
    asked = rate / H
    assert summary["realtime_requested_ticks_per_s"] == asked
    achieved = summary["realtime_achieved_ticks_per_s"]
    assert 0.7 * asked <= achieved <= 1.05 * asked, summary
    assert summary["realtime_kept_up"] == (achieved >= 0.95 * asked)
    assert 0 <= summary["realtime_late_ticks"] <= summary["realtime_announced_ticks"] == ticks
    assert set(summary["rate_basis"]) >= {"ticks_per_s", "lockstep_ticks_per_s"}


def test_realtime_beyond_the_flock_says_so(tmp_path):
    """At 1000 x real time (10,000 ticks/s asked) the flock cannot keep up: the summary says so,
    counts the late ticks, and the trajectory still holds every tick."""
    out = tmp_path / "fast"
    run = Launch(["line", "--realtime", "1000", "--t-max", "30", "--no-record"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max" and summary["ticks"] == 300, err
    assert summary["realtime_requested_ticks_per_s"] == 10_000
    assert summary["realtime_kept_up"] is False
    assert summary["realtime_late_ticks"] > 100
    assert summary["realtime_achieved_ticks_per_s"] < 0.5 * 10_000
