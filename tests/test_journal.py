"""The world's journal: every complete tick readable back, whatever cut the file short."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib

import numpy as np
import pytest

from trailerflock.world.journal import (
    MAGIC,
    Journal,
    JournalError,
    JournalHeader,
    count_records,
    read_journal,
    record_dtype,
)
from trailerflock.world.trajectory import TrajectoryLog

N = 3


def header(**kw) -> JournalHeader:
    return JournalHeader(
        run_id=kw.get("run_id", "r1"), scenario="test", n=N, H=0.1, scenario_toml="name = 'x'\n"
    )


def grow(log: TrajectoryLog, rng: np.random.Generator, ticks: int) -> None:
    """Append rows to `log` as Lockstep does: sigma, power (and plant rows) of the period first,
    then the row."""
    for _ in range(ticks):
        k = len(log.t)
        if k:
            plant = rng.normal(size=(N, 6)) if log.carries_plant else None
            log.applied(rng.normal(size=(N, 3)), rng.normal(), plant)
        clear = rng.uniform(0, 5, 5)
        log.append(k * 0.1, rng.normal(size=(N, 7)), rng.uniform(), clear, rng.integers(0, 4, N))


def test_follow_reads_back_what_the_log_holds(tmp_path):
    rng = np.random.default_rng(1)
    log = TrajectoryLog(N)
    path = tmp_path / "j.bin"
    with Journal(path, header()) as j:
        for _ in range(20):
            grow(log, rng, 7)
            j.follow(log)
    got = read_journal(path)
    final = rng.normal(size=(N, 3))
    want = log.arrays(final_sigma=final)
    arrays = got.arrays(final_sigma=final)
    assert got.ticks == 140 and got.torn_bytes == 0
    assert got.header.run_id == "r1" and got.header.scenario_toml == "name = 'x'\n"
    for key, value in want.items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)
    assert np.all(np.isnan(got.arrays()["sigma"][-1]))
    assert set(arrays) == set(want) and "actuator" not in arrays
    assert np.isnan(arrays["power"][-1]) and np.isfinite(arrays["power"][:-1]).all()


def test_the_plant_rows_and_dissipation_read_back(tmp_path):
    rng = np.random.default_rng(5)
    delta = (0.5, 0.25, 0.125)
    log = TrajectoryLog(N, delta, carries_plant=True)
    path = tmp_path / "j.bin"
    head = JournalHeader("r2", "test", N, 0.1, "", plant=True)
    with Journal(path, head) as j:
        for _ in range(6):
            grow(log, rng, 5)
            j.follow(log)
    got = read_journal(path)
    assert got.header.plant and got.ticks == 30
    final = rng.normal(size=(N, 3))
    want = log.arrays(final_sigma=final)
    arrays = got.arrays(final_sigma=final, delta=delta)
    assert {"power", "dissipation", "actuator", "disturbance"} <= set(want) == set(arrays)
    for key, value in want.items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)
    assert np.isnan(arrays["actuator"][-1]).all() and np.isfinite(arrays["actuator"][:-1]).all()
    assert record_dtype(N, plant=True).itemsize == record_dtype(N).itemsize + N * 6 * 8


def test_a_version_1_journal_still_reads(tmp_path):
    """Journals written before the power field: every tick, with P unknown."""
    dtype = record_dtype(N, version=1)
    assert "power_before" not in dtype.names
    meta = {"version": 1, "run_id": "old", "scenario": "s", "n": N, "H": 0.1,
            "created_unix": 1.0, "record_size": dtype.itemsize, "scenario_toml": ""}  # fmt: skip
    body = json.dumps(meta).encode()
    rec = np.zeros(4, dtype)
    rec["tick"] = np.arange(4)
    rec["state"] = np.arange(4)[:, None, None]
    raw = bytearray(rec.tobytes())
    at = dtype.fields["crc"][1]
    for k in range(4):
        base = k * dtype.itemsize
        struct.pack_into("<I", raw, base + at, zlib.crc32(raw[base : base + at]))
    (tmp_path / "old.bin").write_bytes(MAGIC + struct.pack("<I", len(body)) + body + raw)
    got = read_journal(tmp_path / "old.bin")
    assert got.ticks == 4 == count_records(tmp_path / "old.bin")
    arrays = got.arrays()
    assert np.isnan(arrays["power"]).all() and arrays["state"][3, 0, 0] == 3.0


def test_a_file_cut_anywhere_reads_as_its_complete_ticks(tmp_path):
    rng = np.random.default_rng(2)
    log = TrajectoryLog(N)
    path = tmp_path / "j.bin"
    with Journal(path, header()) as j:
        grow(log, rng, 10)
        j.follow(log)
    data = path.read_bytes()
    size = record_dtype(N).itemsize
    start = len(data) - 10 * size
    for cut in sorted({start, start + 1, start + size - 1, start + 4 * size + 17, len(data) - 1}):
        (tmp_path / "cut.bin").write_bytes(data[:cut])
        got = read_journal(tmp_path / "cut.bin")
        assert got.ticks == (cut - start) // size == count_records(tmp_path / "cut.bin"), cut
        assert got.torn_bytes == (cut - start) % size
        want = np.array(log.state).reshape(-1, N, 7)[: got.ticks]
        np.testing.assert_array_equal(got.arrays()["state"], want)


def test_a_corrupt_record_ends_the_readable_part(tmp_path):
    rng = np.random.default_rng(3)
    log = TrajectoryLog(N)
    path = tmp_path / "j.bin"
    with Journal(path, header()) as j:
        grow(log, rng, 10)
        j.follow(log)
    data = bytearray(path.read_bytes())
    size = record_dtype(N).itemsize
    data[len(data) - 4 * size + 40] ^= 0xFF  # inside record 6's state
    path.write_bytes(bytes(data))
    got = read_journal(path)
    assert got.ticks == 6 and got.torn_bytes == 4 * size


def test_records_out_of_order_are_not_taken(tmp_path):
    path = tmp_path / "j.bin"
    with Journal(path, header()) as j:
        for tick in (0, 1, 3):
            j.append(tick, tick * 0.1, np.zeros((N, 7)), None, None, 1.0, (1.0, 1.0))
    assert read_journal(path).ticks == 2


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "not a trailerflock journal"),
        (b"PK\x03\x04 a zip file", "not a trailerflock journal"),
        (MAGIC + b"\x05", "header cut short"),
        (MAGIC + b"\x05\x00\x00\x00{bad}", "unreadable header"),
    ],
)
def test_not_a_journal_is_one_clear_error(tmp_path, data, message):
    (tmp_path / "j.bin").write_bytes(data)
    assert count_records(tmp_path / "j.bin") == 0
    with pytest.raises(JournalError, match=message):
        read_journal(tmp_path / "j.bin")


def test_records_reach_the_file_within_a_second_without_close(tmp_path):
    rng = np.random.default_rng(4)
    log = TrajectoryLog(N)
    path = tmp_path / "j.bin"
    j = Journal(path, header(), flush_interval=0.25)
    try:
        grow(log, rng, 5)
        j.follow(log)
        deadline = time.monotonic() + 1.0
        while read_journal(path).ticks < 5:
            assert time.monotonic() < deadline, "not flushed within 1 s"
            time.sleep(0.02)
    finally:
        j.close(remove=True)
    assert not path.exists()


def test_sigkill_of_the_writer_keeps_every_tick_flushed_before_it(tmp_path):
    """A child journals one tick every 5 ms and prints each tick number once it is flushed;
    after its SIGKILL the file reads as at least the ticks it reported, with no error."""
    path = tmp_path / "j.bin"
    script = textwrap.dedent(
        f"""
        import sys, time
        import numpy as np
        from trailerflock.world.journal import Journal, JournalHeader
        from trailerflock.world.trajectory import TrajectoryLog
        h = JournalHeader(run_id="k", scenario="s", n={N}, H=0.1, scenario_toml="")
        log = TrajectoryLog({N})
        j = Journal(sys.argv[1], h, flush_interval=0.1)
        k = 0
        while True:
            if k:
                log.applied(np.full(({N}, 3), float(k)))
            log.append(k * 0.1, np.full(({N}, 7), float(k)), 1.0, np.ones(5))
            j.follow(log)
            if k % 20 == 0:
                print(j.written, flush=True)
            k += 1
            time.sleep(0.005)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        reported = 0
        while reported < 50:
            line = proc.stdout.readline()
            assert line, "the writer ended early"
            reported = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    got = read_journal(path)
    assert got.ticks >= reported
    state = got.arrays()["state"]
    np.testing.assert_array_equal(state[:, 0, 0], np.arange(got.ticks, dtype=float))


def test_bad_flush_interval_is_refused(tmp_path):
    with pytest.raises(ValueError, match="flush_interval"):
        Journal(tmp_path / "j.bin", header(), flush_interval=5.0)
