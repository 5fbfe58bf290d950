"""Nothing lost, whatever dies: recovery from the world's journal, the world's and the launcher's
deaths in whole runs, and a few seeded chaos trials (benchmarks/chaos.py)."""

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
from helpers import CLI, Launch, alive, load_run
from pace import within

from trailerflock.experiment import inprocess
from trailerflock.experiment.recover import RecoverError, recover
from trailerflock.recorder.recording import verify_rrd
from trailerflock.scenario import load, to_toml
from trailerflock.world.journal import JOURNAL_NAME, Journal, JournalHeader, record_dtype

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reference():
    """An in-process arrowhead to t = 3 (31 rows): the trajectory a journal must give back."""
    sc = load("arrowhead").with_overrides(t_max=3.0)
    return sc, inprocess.run(sc).arrays


def write_journal(path: Path, sc, arrays: dict, rows: int) -> None:
    """Journal the first `rows` rows of `arrays` as the world does (with the plant rows when
    the arrays have them)."""
    plant = "actuator" in arrays
    header = JournalHeader("run-x", sc.name, sc.n, sc.H, to_toml(sc), plant=plant)
    with Journal(path, header) as j:
        for k in range(rows):
            j.append(
                k,
                arrays["t"][k],
                arrays["state"][k],
                arrays["sigma"][k - 1] if k else None,
                arrays["peer_age"][k],
                arrays["lyapunov"][k],
                arrays["clearance"][k],
                arrays["power"][k - 1] if k else np.nan,
                np.concatenate([arrays["actuator"][k - 1], arrays["disturbance"][k - 1]], axis=1)
                if plant and k
                else None,
            )


def test_recover_gives_back_the_reference_trajectory(tmp_path, reference):
    sc, ref = reference
    K = ref["t"].shape[0]
    write_journal(tmp_path / JOURNAL_NAME, sc, ref, K)
    r = recover(tmp_path)
    assert (r.status, r.outcome, r.ticks, r.recording) == (
        "recovered",
        "world_lost",
        K - 1,
        "missing",
    )
    arrays, summary = load_run(tmp_path)
    for key, value in ref.items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)
    assert summary["outcome"] == "world_lost" and summary["ticks"] == K - 1
    assert summary["t_end"] == pytest.approx(ref["t"][-1]) and summary["recovered"] is True
    assert summary["run_id"] == "run-x"
    assert load(tmp_path / "scenario.toml") == sc
    assert not (tmp_path / JOURNAL_NAME).exists()


def test_recover_keeps_the_power_and_the_plant_rows(tmp_path, reference):
    """A run whose plant is not the model: P and each robot's actuator and disturbance rows come
    back from the journal as the world logged them (the last row's NaN)."""
    sc, ref = reference
    rng = np.random.default_rng(2)
    K, n = ref["t"].shape[0], sc.n
    fake = dict(ref, power=np.append(rng.normal(size=K - 1), np.nan))
    for key in ("actuator", "disturbance"):
        fake[key] = np.concatenate([rng.normal(size=(K - 1, n, 3)), np.full((1, n, 3), np.nan)])
    write_journal(tmp_path / JOURNAL_NAME, sc, fake, K)
    recover(tmp_path)
    arrays, summary = load_run(tmp_path)
    assert set(arrays) == set(fake)
    for key, value in fake.items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)
    assert summary["power_max"] == np.nanmax(fake["power"])


def test_recover_drops_a_torn_last_record(tmp_path, reference):
    sc, ref = reference
    write_journal(tmp_path / JOURNAL_NAME, sc, ref, 20)
    with open(tmp_path / JOURNAL_NAME, "ab") as fh:
        fh.write(b"\x00" * (record_dtype(sc.n).itemsize // 2))
    r = recover(tmp_path)
    assert r.ticks == 19 and r.torn_bytes == record_dtype(sc.n).itemsize // 2
    arrays, summary = load_run(tmp_path)
    np.testing.assert_array_equal(arrays["state"], ref["state"][:20])
    np.testing.assert_array_equal(arrays["sigma"][:19], ref["sigma"][:19])
    assert np.isfinite(arrays["sigma"][19]).all() and summary["torn_bytes"] == r.torn_bytes


def test_recover_leaves_a_finished_run_alone(tmp_path, reference):
    sc, ref = reference
    write_journal(tmp_path / JOURNAL_NAME, sc, ref, 10)
    recover(tmp_path)
    before = (tmp_path / "summary.json").read_bytes()
    r = recover(tmp_path, outcome="interrupted")
    assert r.status == "finished" and r.outcome == "world_lost"
    assert (tmp_path / "summary.json").read_bytes() == before


def test_recover_without_a_journal_keeps_the_start(tmp_path, reference):
    sc, _ = reference
    (tmp_path / "scenario.toml").write_text(to_toml(sc))
    r = recover(tmp_path)
    assert r.status == "start_only" and r.ticks == 0
    arrays, summary = load_run(tmp_path)
    np.testing.assert_array_equal(arrays["state"][0], sc.start_state())
    assert summary["outcome"] == "world_lost"
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecoverError, match="nothing to recover"):
        recover(tmp_path / "empty")
    with pytest.raises(RecoverError, match="no such run folder"):
        recover(tmp_path / "missing")


def test_recover_command(tmp_path, reference):
    sc, ref = reference
    write_journal(tmp_path / JOURNAL_NAME, sc, ref, 12)
    done = subprocess.run([*CLI, "recover", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "world_lost at t = 1.1 after 11 ticks (recovered)" in done.stdout
    again = subprocess.run([*CLI, "recover", str(tmp_path)], capture_output=True, text=True)
    assert "nothing to recover" in again.stdout and again.returncode == 0
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = subprocess.run([*CLI, "recover", str(empty)], capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        f"trailerflock: error: {empty}: neither {JOURNAL_NAME} nor scenario.toml: nothing to"
        " recover"
    ]
    (empty / JOURNAL_NAME).write_bytes(b"garbage")
    bad = subprocess.run([*CLI, "recover", str(empty)], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a trailerflock journal" in bad.stderr
    assert "Traceback" not in bad.stderr


# ---------------------------------------------------------------- whole runs


def _check_folder(out: Path, outcome: str, err: str) -> tuple[dict, dict]:
    arrays, summary = load_run(out)
    assert summary["outcome"] == outcome, (summary["outcome"], summary["reason"], err)
    K = arrays["t"].shape[0]
    assert summary["ticks"] == K - 1 and arrays["t"][-1] == pytest.approx(summary["t_end"])
    np.testing.assert_allclose(np.diff(arrays["t"]), 0.1, atol=1e-9)
    assert np.isfinite(arrays["state"]).all()
    ok, text = verify_rrd(out / "recording.rrd")
    assert ok, text
    return arrays, summary


def test_world_sigkill_is_world_lost_with_every_journaled_tick(tmp_path):
    out = tmp_path / "world"
    run = Launch(["arrowhead", "--t-max", "2000"], out)
    try:
        info = run.info()
        run.wait_tick(60)
        killed = time.monotonic()
        os.kill(info["pids"]["world"], signal.SIGKILL)
        rc, _, err = run.wait(timeout=60)
        ended = time.monotonic() - killed
    finally:
        run.cleanup()
    assert rc == 1, err
    assert "Traceback" not in err, err
    assert not run.leftovers(), "child processes left behind"
    assert ended < within(5.0), ended
    arrays, summary = _check_folder(out, "world_lost", err)
    assert summary["ticks"] >= 60 and summary["recovered"] is True


def test_launcher_sigkill_ends_the_run_as_interrupted(tmp_path):
    out = tmp_path / "launcher"
    run = Launch(["arrowhead", "--t-max", "2000"], out)
    try:
        info = run.info()
        run.wait_tick(60)
        pids = list(info["pids"].values())
        killed = time.time()
        os.kill(run.proc.pid, signal.SIGKILL)
        run.proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.02)
        gone = time.time() - killed
    finally:
        run.cleanup()
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = _check_folder(out, "interrupted", "")
    assert "launcher" in summary["reason"]
    assert summary["ended_at_unix"] - killed < within(2.0)
    assert gone < within(5.0), gone


def test_chaos_trials(tmp_path):
    """Four seeded trials of benchmarks/chaos.py, one per role; each checks its own folder."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "chaos.py"), "--trials", "4", "--seed", "7"]
        + ["--one-per-role", "--out", str(tmp_path), "--json", str(tmp_path / "chaos.json")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    trials = json.loads((tmp_path / "chaos.json").read_text())
    assert sorted(t["role"] for t in trials) == ["agent", "launcher", "recorder", "world"]
    for t in trials:
        assert t["ok"], t
        assert t["end_s"] < within(5.0) and not t["leftovers"] and t["outcome"] != "missed", t
