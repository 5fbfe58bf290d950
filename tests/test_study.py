"""`trailerflock study`: the plan, the table, resume after SIGKILL, Wilson intervals, the figure,
bad input, and a real Dask cluster (scheduler and workers started from the shell) that gives the
local executor's rows bit for bit, also when one of its workers is SIGKILLed mid-study."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from helpers import CLI, alive, descendants
from pace import within

import trailerflock as tf
from trailerflock.experiment import study as st
from trailerflock.protocol.session import free_port

SPEC = """\
name = "small"
seeds = 2
[scenarios]
names = ["arrowhead", "line"]
[grid]
peer_model = ["hold", "compensate"]
delay = [0.0, 0.2]
drop = [0.0, 0.1]
[run]
t_max = 40.0
"""
RUNS = 24  # 2 scenarios x 2 models x 2 delays x (1 deterministic + 2 seeds of drop 0.1)


def _rows(folder: Path) -> list[dict]:
    """The table without its one non-deterministic column (wall time)."""
    return pq.read_table(folder / "study.parquet").drop(["wall_s"]).to_pylist()


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "small.toml"
    path.write_text(SPEC)
    return path


@pytest.fixture(scope="module")
def reference(spec_file, tmp_path_factory) -> Path:
    """The study run uninterrupted by the local executor."""
    out = tmp_path_factory.mktemp("ref") / "small"
    res = tf.study(spec_file, out, jobs=2)
    assert res.complete and len(res.rows) == RUNS
    return out


def test_wilson_known_values():
    # Wilson score intervals, 95 % (z = 1.96): Newcombe (1998), Table I, and by hand
    for k, n, lo, hi in ((0, 10, 0.0, 0.2775), (1, 10, 0.0179, 0.4042), (5, 10, 0.2366, 0.7634),
                         (10, 10, 0.7225, 1.0), (81, 263, 0.2553, 0.3662)):  # fmt: skip
        a, b = st.wilson(k, n)
        assert (round(a, 4), round(b, 4)) == (lo, hi), (k, n, a, b)
    assert st.wilson(0, 0) == (0.0, 1.0)


def test_plan_keys_and_seeds(spec_file):
    spec, _ = st.read_spec(spec_file)
    tasks = st.plan(spec)
    assert len(tasks) == RUNS
    assert len({t.key for t in tasks}) == RUNS
    assert [t.run for t in tasks] == list(range(RUNS))
    again = st.plan(st.read_spec(spec_file)[0])
    assert [t.key for t in again] == [t.key for t in tasks]  # keys come from spec alone
    # a deterministic cell runs once, a cell with drops once per seed
    drops = [tf.loads(t.toml).comm for t in tasks if t.origin["scenario_index"] == 0]
    assert sorted((c.drop, c.seed) for c in drops if c.peer_model == "hold" and c.delay == 0) == [
        (0.0, 0), (0.1, 0), (0.1, 1)]  # fmt: skip


def test_table_statistics_and_figure(reference, spec_file):
    rows = pq.read_table(reference / "study.parquet").to_pylist()
    assert [r["run"] for r in rows] == list(range(RUNS))
    spec, _ = st.read_spec(spec_file)
    assert [r["key"] for r in rows] == [t.key for t in st.plan(spec)]
    for r in rows:
        assert r["outcome"] in st.FAILURES or r["outcome"] in ("t_max", "converged")
        assert r["ticks"] >= 1 and r["wall_s"] > 0
        assert r["scenario"] in ("arrowhead", "line") and r["family"] == "named"
    csv_lines = (reference / "study.csv").read_text().splitlines()
    assert len(csv_lines) == RUNS + 1 and csv_lines[0].startswith('"key","run","cell"')
    cells = st.core.read_csv(reference / "cells.csv")
    assert len(cells) == 8 and sum(int(c["runs"]) for c in cells) == RUNS
    for c in cells:
        k, n = int(c["failures"]), int(c["runs"])
        lo, hi = st.wilson(k, n)
        assert float(c["wilson_low"]) == lo and float(c["wilson_high"]) == hi
    png = reference / "study.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_api_result_arrays(reference, spec_file):
    res = tf.study(spec_file, reference)  # complete: nothing runs, the same rows come back
    assert res.complete and len(res.rows) == RUNS
    t_end = res.column("t_end")
    assert t_end.dtype.kind == "f" and t_end.shape == (RUNS,) and (t_end <= 40.0 + 1e-9).all()
    assert set(res.column("peer_model")) == {"hold", "compensate"}


def _run_cli(args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, stdin=subprocess.DEVNULL,
                          timeout=120, **kw)  # fmt: skip


def test_resume_after_sigkill(spec_file, reference, tmp_path):
    out = tmp_path / "killed"
    # --flush-every 0: a row is on disk as soon as its run ends, so the kill comes mid-study
    # even when the whole study takes less than the default 2 s between writes
    proc = subprocess.Popen([*CLI, "study", str(spec_file), "--out", str(out), "--jobs", "2",
                             "--quiet", "--flush-every", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)  # fmt: skip
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            seen.update(descendants(proc.pid))
            with contextlib.suppress(OSError, Exception):
                if pq.read_metadata(out / "study.parquet").num_rows >= 2:
                    break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.02)
        seen.update(descendants(proc.pid))
        assert seen, "the study started no worker process"
        proc.kill()
        proc.wait(10)
        kept = pq.read_metadata(out / "study.parquet").num_rows
        assert 2 <= kept < RUNS
        deadline = time.monotonic() + 10
        while any(alive(p) for p in seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in seen if alive(p)], "workers outlived the SIGKILLed study"
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        for pid in seen:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
    again = _run_cli(["study", str(spec_file), "--out", str(out), "--jobs", "2", "--quiet"])
    assert again.returncode == 0, again.stderr
    assert f"{RUNS - kept} ran now" in again.stdout
    assert _rows(out) == _rows(reference)


ONE_LINE = "trailerflock: error: "


@pytest.mark.parametrize(
    "edit, says",
    [
        (("names = [\"arrowhead\", \"line\"]", "family = \"nosuch\"\ncount = 2"), "unknown family"),
        (("names = [\"arrowhead\", \"line\"]", "family = \"discs\"\nknobs = { nosuch = 1 }"),
         "nosuch"),
        (("drop = [0.0, 0.1]", "dorp = [0.0]"), "unknown setting 'dorp'"),
        (("drop = [0.0, 0.1]", "drop = []"), "grid.drop is empty"),
        (("[grid]\npeer_model = [\"hold\", \"compensate\"]\ndelay = [0.0, 0.2]\n"
          "drop = [0.0, 0.1]\n", "[grid]\n"), "the [grid] table is empty"),
        (("delay = [0.0, 0.2]", "delay = [-1.0]"), "delay"),
        (("names = [\"arrowhead\", \"line\"]", "names = [\"nosuch\"]"), "no scenario named"),
    ],
)
def test_bad_spec_is_one_error_line(tmp_path, edit, says):
    old, new = edit
    assert old in SPEC
    spec = tmp_path / "bad.toml"
    spec.write_text(SPEC.replace(old, new))
    res = _run_cli(["study", str(spec), "--out", str(tmp_path / "out"), "--quiet"])
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(ONE_LINE) and says in lines[0], res.stderr
    assert not (tmp_path / "out" / "study.parquet").exists()


@pytest.mark.parametrize("value", ["-1", "nan"])
def test_bad_flush_interval_is_one_error_line(spec_file, tmp_path, value):
    res = _run_cli(["study", str(spec_file), "--out", str(tmp_path / "out"), "--quiet",
                    "--flush-every", value])  # fmt: skip
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(ONE_LINE) and "flush interval" in lines[0]
    assert not (tmp_path / "out").exists()


def test_folder_of_another_spec_is_refused(reference, tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(SPEC.replace("t_max = 40.0", "t_max = 41.0"))
    before = {p.name: p.read_bytes() for p in reference.iterdir()}
    res = _run_cli(["study", str(other), "--out", str(reference), "--quiet"])
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "holds the table of another spec" in lines[0]
    assert {p.name: p.read_bytes() for p in reference.iterdir()} == before  # nothing touched
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    res = _run_cli(["study", str(other), "--out", str(junk), "--quiet"])
    assert res.returncode == 2 and "not empty and holds no study" in res.stderr
    assert sorted(p.name for p in junk.iterdir()) == ["notes.txt"]


def test_unreachable_scheduler_is_one_error_line(spec_file, tmp_path):
    t0 = time.monotonic()
    port = free_port()
    res = _run_cli(["study", str(spec_file), "--out", str(tmp_path / "o"), "--quiet",
                    "--cluster", f"tcp://127.0.0.1:{port}"])  # fmt: skip
    took = time.monotonic() - t0
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the Dask scheduler" in lines[0], res.stderr
    assert took < within(15), took
    res = _run_cli(["study", str(spec_file), "--out", str(tmp_path / "o2"), "--quiet",
                    "--cluster", "nowhere"])  # fmt: skip
    assert res.returncode == 2 and "expected a scheduler address" in res.stderr


# ---------------------------------------------------------------- a real Dask cluster


def _dask() -> str:
    exe = shutil.which("dask", path=os.path.dirname(sys.executable)) or shutil.which("dask")
    if not exe:
        pytest.fail("the `dask` command is missing: pip install -e '.[test]' (the cluster extra)")
    return exe


class Cluster:
    """`dask scheduler` and `dask worker` processes on loopback; every one killed at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.file = tmp / "scheduler.json"  # the other way to name the cluster
        self.procs: list[subprocess.Popen] = []
        self.scheduler = self._start(
            [_dask(), "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
             "--no-dashboard", "--no-show", "--scheduler-file", str(self.file)],
            "scheduler")  # fmt: skip
        self.workers = [self._worker(i) for i in range(2)]
        self.wait_workers(2)

    def _start(self, cmd: list[str], name: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
        self.procs.append(proc)
        return proc

    def _worker(self, i: int) -> subprocess.Popen:
        return self._start(
            [_dask(), "worker", self.address, "--nthreads", "1", "--nworkers", "1",
             "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
             "--name", f"w{i}"], f"worker{i}")  # fmt: skip

    def wait_workers(self, n: int, timeout: float = 90.0) -> None:
        from distributed import Client

        deadline = time.monotonic() + timeout
        with Client(self.address, timeout=30, set_as_default=False) as client:
            while len(client.scheduler_info()["workers"]) < n:
                assert time.monotonic() < deadline, "the dask workers did not join"
                time.sleep(0.2)

    def close(self) -> None:
        for proc in self.procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            with contextlib.suppress(Exception):
                proc.wait(10)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("dask"))
    try:
        yield c
    finally:
        c.close()
    assert not [p.pid for p in c.procs if alive(p.pid)]


def test_dask_cluster_equals_local_bit_for_bit(cluster, spec_file, reference, tmp_path):
    out = tmp_path / "dask"
    res = _run_cli(["study", str(spec_file), "--out", str(out), "--quiet",
                    "--cluster", cluster.address])  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "2 worker(s)" in res.stdout
    assert _rows(out) == _rows(reference)  # every column, every float's bits (NaN-free cells)
    assert (out / "cells.csv").read_bytes() != b""
    ref_cells = (reference / "cells.csv").read_text().splitlines()
    got_cells = (out / "cells.csv").read_text().splitlines()
    # cells.csv differs only in the summed wall time (last column)
    assert [r.rsplit(",", 1)[0] for r in got_cells] == [r.rsplit(",", 1)[0] for r in ref_cells]


def test_dask_worker_sigkilled_mid_study(cluster, spec_file, reference, tmp_path):
    out = tmp_path / "dask-kill"
    proc = subprocess.Popen([*CLI, "study", str(spec_file), "--out", str(out), "--quiet",
                             "--flush-every", "0", "--cluster", cluster.address],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            with contextlib.suppress(Exception):
                if pq.read_metadata(out / "study.parquet").num_rows >= 1:
                    break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.02)
        at_kill = pq.read_metadata(out / "study.parquet").num_rows
        assert at_kill < RUNS
        victim = cluster.workers[0]
        victim.kill()  # SIGKILL, mid-study: its running task is lost and rescheduled
        victim.wait(10)
        out_text, err = proc.communicate(timeout=180)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        cluster.workers[0] = cluster._worker(0)  # the next test gets two workers again
        cluster.wait_workers(2)
    assert proc.returncode == 0, err.decode()
    rows = _rows(out)
    assert len(rows) == RUNS and len({r["key"] for r in rows}) == RUNS  # each run exactly once
    assert rows == _rows(reference)
    assert math.isfinite(sum(r["t_end"] for r in rows))


def test_sweep_and_margin_on_the_cluster_equal_local(cluster, tmp_path):
    args = ["sweep", "line", "--t-max", "20", "--delay", "0,0.2", "--peer-model",
            "hold,predict", "--drop", "0,0.1", "--seeds", "2", "--quiet"]  # fmt: skip
    local = _run_cli([*args, "--jobs", "2", "--out", str(tmp_path / "local")])
    remote = _run_cli([*args, "--cluster", str(cluster.file), "--out", str(tmp_path / "dask")])
    assert local.returncode == 0 and remote.returncode == 0, remote.stderr
    assert (tmp_path / "dask" / "sweep.csv").read_bytes() == \
        (tmp_path / "local" / "sweep.csv").read_bytes()  # fmt: skip
    margin = ["margin", "line", "--peer-model", "hold", "--t-max", "30", "--accept-t-max",
              "--max-delay", "6", "--json", "-"]  # fmt: skip
    local = _run_cli([*margin, "--jobs", "2"])
    remote = _run_cli([*margin, "--cluster", cluster.address])
    assert local.returncode == 0 and remote.returncode == 0, remote.stderr

    def result(out: str) -> dict:
        found = json.loads(out.strip().splitlines()[-1])
        found.pop("wall", None)
        found.pop("text", None)
        return found

    assert result(remote.stdout) == result(local.stdout)
