"""`trailerflock run --inprocess` takes the fast path with its recording (experiment/inprocess.py):
the recorder is a chunked observer, fed the fast path's rows after each chunk, and the run folder
is the same as the agents' path's (`fast=False, shortcut=False`): trajectory.npz bit for bit,
summary.json but its wall-clock fields and `path`, scenario.toml, and the recording's content
(its decoded rows, events included, but the ids and timestamps the SDK makes fresh each time).
An observer that is not chunked keeps the agents' path; summary.json's `path` says which ran."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Launch, load_run
from pace import within
from test_recording import event_texts, rrd_content, tick_rows

from trailerflock.experiment import fastpath, inprocess, launcher
from trailerflock.experiment.options import RunOptions
from trailerflock.recorder.recording import TICK_ENTITIES

WALL = ("wall_s", "ticks_per_s", "path")  # what may differ between the paths' summary.json


def run_both(sc, tmp_path: Path) -> tuple[Path, Path]:
    """The in-process run folder of `sc` on the fast path and on the agents' path."""
    opts = RunOptions(distributed=False, progress=False)
    fast = launcher.run_inprocess(sc, opts, tmp_path / "fast")
    agents = launcher.run_inprocess(sc, opts, tmp_path / "agents", fast=False, shortcut=False)
    assert (fast["path"], agents["path"]) == ("fast", "agents")
    return tmp_path / "fast", tmp_path / "agents"


def assert_same_folder(a: Path, b: Path) -> None:
    ta, tb = np.load(a / "trajectory.npz"), np.load(b / "trajectory.npz")
    assert sorted(ta.files) == sorted(tb.files)
    for key in ta.files:
        assert ta[key].dtype == tb[key].dtype and ta[key].tobytes() == tb[key].tobytes(), key
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert list(sa) == list(sb)  # the same keys in the same order
    assert {k: v for k, v in sa.items() if k not in WALL} == {
        k: v for k, v in sb.items() if k not in WALL
    }
    assert (a / "scenario.toml").read_text() == (b / "scenario.toml").read_text()
    ra, rb = rrd_content(a / "recording.rrd"), rrd_content(b / "recording.rrd")
    assert ra.keys() == rb.keys()
    for key in ra:
        assert ra[key] == rb[key], key
    assert sorted(event_texts(a / "recording.rrd")) == sorted(event_texts(b / "recording.rrd"))


def test_arrowhead_records_the_same_on_the_fast_path(arrowhead, tmp_path):
    sc = arrowhead.with_overrides(t_max=5.0)
    a, b = run_both(sc, tmp_path)
    assert_same_folder(a, b)
    summary = json.loads((a / "summary.json").read_text())
    assert summary["ticks"] == 50 and summary["outcome"] == "t_max"
    assert list(summary).index("path") == list(summary).index("mode") + 1
    assert any("t_max" in text for text in event_texts(a / "recording.rrd"))  # the ending


def test_constant_delay_hold_records_the_same(arrowhead, tmp_path):
    """Past a chunk (fastpath.CHUNK ticks) and the recorder's batch, so rows arrive in pieces."""
    sc = arrowhead.with_overrides(peer_model="hold", delay=0.2, t_max=45.0)
    assert fastpath.delay_ticks(sc) == 2
    a, b = run_both(sc, tmp_path)
    assert_same_folder(a, b)
    assert np.load(a / "trajectory.npz")["t"].shape == (451,)


def test_imperfect_plant_records_the_same(arrowhead, tmp_path):
    """The mild plant: P (and so dL/dt + P in the recording) measured with the real actuators."""
    sc = arrowhead.with_plant_file("mild").with_overrides(
        peer_model="compensate", delay=0.1, t_max=8.0
    )
    a, b = run_both(sc, tmp_path)
    assert_same_folder(a, b)
    assert np.isfinite(np.load(a / "trajectory.npz")["power"][:-1]).all()


class Ticks(inprocess.Observer):
    """Remembers every tick it is given, and how many it had when `should_stop` asked."""

    def __init__(self, chunked: bool):
        self.chunked, self.rows, self.seen = chunked, [], []

    def tick(self, k, t, state, sigma, L, power=None):
        self.rows.append(repr((k, t, state.tobytes(), sigma.tobytes(), L, power)))

    def stop(self) -> bool:
        self.seen.append(len(self.rows))
        return False


def test_observers_chunked_or_not(arrowhead):
    """A chunked observer is given, chunk by chunk during the run, exactly the ticks the agents'
    path gives an observer that is not chunked (which keeps the run on the agents' path)."""
    sc = arrowhead.with_overrides(peer_model="hold", delay=0.1, t_max=50.0)
    chunked, live = Ticks(True), Ticks(False)
    fast = inprocess.run(sc, observers=[chunked], should_stop=chunked.stop)
    slow = inprocess.run(sc, observers=[live], should_stop=live.stop)
    assert (fast.path, slow.path) == ("fast", "agents")
    assert chunked.rows == live.rows and len(live.rows) == 501  # ticks 0 .. 499 and the last
    assert chunked.seen == [200, 400]  # fed before each should_stop: the progress moved
    assert live.seen == list(range(1, 500))
    assert inprocess.run(sc, observers=[Ticks(True), Ticks(False)]).path == "agents"
    assert inprocess.run(arrowhead.with_overrides(t_max=1.0), fast=False).path == "shortcut"


class Interrupter(Ticks):
    """A chunked observer that sends this process SIGINT halfway through its second chunk."""

    def tick(self, k, t, state, sigma, L, power=None):
        super().tick(k, t, state, sigma, L, power)
        if k == 300:
            os.kill(os.getpid(), signal.SIGINT)


def test_ctrl_c_while_a_chunk_is_handed_over(arrowhead):
    """The signal waits for the chunk: every tick once, then the run ends as interrupted."""
    sc = arrowhead.with_overrides(peer_model="hold", delay=0.1, t_max=100.0)
    ob = Interrupter(True)
    r = inprocess.run(sc, observers=[ob])
    assert r.path == "fast" and r.ending.outcome == "interrupted"
    K = len(r.arrays["t"])
    assert [int(row[1 : row.index(",")]) for row in ob.rows] == list(range(K)), K
    assert K >= 401  # the chunk ended (rows to 400, fed up to 399) before the signal struck


def test_cli_inprocess_takes_the_fast_path(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "trailerflock.experiment.cli", "run", "arrowhead", "--inprocess",
           "--t-max", "2", "--out", str(out), "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1 and done.stderr == "t_max: reached t_max = 2\n", done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["path"] == "fast" and summary["ticks"] == 20
    assert (out / "recording.rrd").exists()


@pytest.mark.parametrize("record", [True, False])
def test_the_path_field_of_an_agents_run(arrowhead, tmp_path, record):
    """Pose noise is not deterministic per link: the agents run, and summary.json says so."""
    sc = arrowhead.with_overrides(delay=0.1, t_max=1.0, pose_noise=0.001)
    opts = RunOptions(distributed=False, progress=False, record=record)
    assert launcher.run_inprocess(sc, opts, tmp_path / "run")["path"] == "agents"


def test_sigint_mid_run_keeps_every_tick_in_the_recording(tmp_path):
    """Ctrl-C inside the fast path (dt 0.001: minutes long): the rows the kernel logged are all
    recorded, the last with its ending event. (`rerun rrd verify` would take 40 s on its 8 MB:
    the compacted file's footer is tests/test_recording.py's.)"""
    out = tmp_path / "run"
    run = Launch(["arrowhead", "--inprocess", "--dt", "0.001"], out, start_new_session=True)
    try:
        time.sleep(within(4.0))  # past the imports and into the fast path, on this machine too
        assert run.proc.poll() is None, run.proc.stderr.read().decode()
        run.proc.send_signal(signal.SIGINT)
        run.wait(timeout=60)
    finally:
        run.cleanup()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "interrupted" and summary["path"] == "fast"
    K = arrays["t"].shape[0]
    assert summary["ticks"] + 1 == K > 1
    rows = tick_rows(out / "recording.rrd")
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(K)), entity
    assert any("interrupted" in text for text in event_texts(out / "recording.rrd"))
