"""Free-running runs (`--realtime RATE`): every tick the world completed is in the recording, the
run ends as soon as the recorder has it, and the rate is what was asked where the flock keeps up.

No assertion depends on this machine's speed: the lockstep capacity of the same run (the line,
recorded) is measured first in the same session, the fastest rate asked is a fraction of it (at
most 50 x real time), and the rate beyond the flock is a multiple of it (at least 1000 x); the
tail after the last tick is bounded by a multiple of the same run's own startup."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Launch, load_run
from test_recording import tick_rows

from trailerflock.recorder.recording import TICK_ENTITIES

H = 0.1  # the line's period
HEADROOM = 0.5  # the fastest rate asked: at most this fraction of the measured capacity


@pytest.fixture(scope="module")
def capacity(tmp_path_factory) -> float:
    """Ticks per second this machine gives a lockstep run of the line (recorded), now."""
    out = tmp_path_factory.mktemp("capacity") / "lockstep"
    run = Launch(["line", "--t-max", "30"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers(), "child processes left behind"
    summary = load_run(out)[1]
    assert summary["outcome"] == "t_max" and summary["lockstep_ticks_per_s"] > 0, err
    return summary["lockstep_ticks_per_s"]


def fastest(capacity: float) -> float:
    """50 x real time, or less where the machine's lockstep cannot give twice that."""
    return min(50.0, HEADROOM * capacity * H)


@pytest.mark.parametrize("rate,ticks", [(1, 30), (5, 100), (20, 300), ("fastest", 500)])
def test_realtime_recording_holds_every_tick(tmp_path, capacity, rate, ticks):
    # a rate beyond what this machine's lockstep gives with headroom is asked at that instead
    rate = fastest(capacity) if rate == "fastest" else min(rate, fastest(capacity))
    out = tmp_path / f"rt{rate:g}"
    run = Launch(["line", "--realtime", repr(rate), "--t-max", f"{ticks * H:g}"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max" and summary["ticks"] == ticks, err
    assert arrays["state"].shape[0] == ticks + 1 and np.isfinite(arrays["state"]).all()
    rows = tick_rows(out / "recording.rrd")
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(ticks + 1)), entity
    log = (out / "logs" / "recorder.log").read_text()
    assert f"up to tick {ticks}" in log, log
    # the run ends right after its last tick: startup + lockstep + a short tail for the files
    # (a tail this machine gives: bounded by its own startup's pace)
    lockstep_s = ticks / summary["lockstep_ticks_per_s"]
    tail = summary["wall_s"] - summary["startup_s"] - lockstep_s
    assert tail < max(5.0, 3 * summary["startup_s"]), (tail, summary)
    asked = rate / H
    assert summary["realtime_requested_ticks_per_s"] == round(asked, 1)
    achieved = summary["realtime_achieved_ticks_per_s"]
    assert 0.7 * asked <= achieved <= 1.05 * asked, summary
    assert summary["realtime_kept_up"] == (achieved >= 0.95 * asked)
    assert 0 <= summary["realtime_late_ticks"] <= summary["realtime_announced_ticks"] == ticks
    assert set(summary["rate_basis"]) >= {"ticks_per_s", "lockstep_ticks_per_s"}


def test_realtime_beyond_the_flock_says_so(tmp_path, capacity):
    """At 1000 x real time (10,000 ticks/s asked), or 20 times what this machine's lockstep
    gives if that is more, the flock cannot keep up: the summary says so, counts the late ticks,
    and the trajectory still holds every tick."""
    rate = max(1000.0, 20 * capacity * H)
    out = tmp_path / "fast"
    run = Launch(["line", "--realtime", repr(rate), "--t-max", "30", "--no-record"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers()
    arrays, summary = load_run(out)
    asked = rate / H
    assert summary["outcome"] == "t_max" and summary["ticks"] == 300, err
    assert summary["realtime_requested_ticks_per_s"] == round(asked, 1)
    assert summary["realtime_kept_up"] is False
    assert summary["realtime_late_ticks"] > 100
    assert summary["realtime_achieved_ticks_per_s"] < 0.5 * asked
