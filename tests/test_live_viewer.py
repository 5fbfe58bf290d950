"""Live viewing through `trailerflock run`, in both modes (distributed, the default, and
--inprocess): the web viewer's address on the terminal at once; after the run, the server keeps
the whole run until Ctrl-C (SIGINT/SIGTERM) or --keep-viewer; the run's files and exit status are
the run's whatever the wait; no process is left; --spawn and --connect-viewer say the same one
line in both modes. The browser check needs the tools of tests/viewer/README.md."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
import urllib.parse
from pathlib import Path

import pytest
from helpers import CLI, Launch, descendants, load_run
from test_recording import tick_rows, wait_listening, web_viewer_shows_every_robot

from trailerflock.recorder.live import free_port
from trailerflock.recorder.recording import TICK_ENTITIES, rerun_cli, verify_rrd

URL_LINE = re.compile(r"^trailerflock: web viewer at (http://127\.0\.0\.1:\d+/\?url=\S+)$")
STAYS = "the web viewer stays up at"
T_MAX = "20"  # 201 rows, a few seconds distributed: over long before anyone opens the page


class Terminal:
    """A `trailerflock run` (helpers.Launch: stdin not a terminal, every process it starts
    killed in `cleanup()`) whose stderr lines are read as they come."""

    def __init__(self, args: list[str], out: Path, env: dict | None = None):
        self.run = Launch(args, out, env=env)
        self.proc = self.run.proc
        self.err: list[str] = []
        self.out: list[str] = []
        self.threads = [
            threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    @staticmethod
    def _read(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.decode(errors="replace").rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float = 180.0) -> str:
        """The first stderr line holding `pattern` (fails on exit or timeout)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.run.snapshot()
            for line in list(self.err):
                if pattern in line:
                    return line
            if self.proc.poll() is not None and not self.threads[0].is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} line (exit {self.proc.poll()}): {self.text()}")

    def text(self) -> str:
        return "\n".join(self.err + self.out)

    def finish(self, timeout: float = 60.0) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
            for thread in self.threads:
                thread.join(timeout=10)
            return rc
        finally:
            self.run.cleanup()


@contextlib.contextmanager
def terminal(args: list[str], out: Path, env: dict | None = None):
    term = Terminal(args, out, env)
    try:
        yield term
    finally:
        term.run.cleanup()


def web_url(term: Terminal) -> tuple[str, str]:
    """The web viewer's address, the terminal's first line, and its gRPC server's."""
    line = term.wait_for("web viewer at", timeout=60)
    assert term.err[0] == line, f"the address is not the first line: {term.text()}"
    match = URL_LINE.match(line)
    assert match, line
    url = match.group(1)
    return url, urllib.parse.unquote(urllib.parse.urlsplit(url).query.removeprefix("url="))


def port_of(url: str) -> int:
    return int(urllib.parse.urlsplit(url).port)


def served_ticks(grpc_url: str, tmp_path: Path, ticks: int) -> dict[str, list[int]]:
    """The rows a late viewer gets from the server at `grpc_url` (`rerun URL --save`), once
    every per-tick entity has `ticks` rows or 60 s have passed."""
    save, port = tmp_path / "served.rrd", free_port()
    cmd = [rerun_cli(), grpc_url, "--save", str(save), "--bind", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows: dict[str, list[int]] = {}
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            time.sleep(1.0)
            with contextlib.suppress(Exception):  # a file still being written
                rows = tick_rows(save)
            if all(len(rows.get(e, ())) >= ticks for e in TICK_ENTITIES):
                break
    finally:
        proc.kill()
        proc.wait(timeout=30)
    return rows


def files_are_complete(out: Path, rows: int) -> None:
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max" and arrays["t"].shape[0] == rows
    ok, text = verify_rrd(out / "recording.rrd")
    assert ok, text
    assert sorted(tick_rows(out / "recording.rrd")["workspace/tractors"]) == list(range(rows))


# ---------------------------------------------------------------- the web viewer outlives the run


def test_cli_web_viewer_outlives_a_distributed_run_in_headless_chromium(tmp_path):
    """`trailerflock run line --serve-web` (distributed): the address is the terminal's first
    line; once the run is over (summary.json) and every run process is gone, the page still
    shows every robot; SIGINT ends the wait with the run's status (t_max: 1), nothing left."""
    out = tmp_path / "run"
    with terminal(["line", "--t-max", T_MAX, "--serve-web"], out) as term:
        url, grpc = web_url(term)
        assert term.run.info()["web_viewer"] == url  # run.json, for scripts
        deadline = time.monotonic() + 180
        while not (out / "summary.json").exists():
            assert time.monotonic() < deadline and term.proc.poll() is None, term.text()
            time.sleep(0.1)
        term.wait_for(STAYS)
        files_are_complete(out, 201)
        assert descendants(term.proc.pid) == [], "a run process outlives the run"
        web_viewer_shows_every_robot(url, tmp_path / "web.png")
        os.kill(term.proc.pid, signal.SIGINT)
        rc = term.finish()
        assert rc == 1, term.text()
        assert not term.run.leftovers(), "processes left behind"
        assert "trailerflock: web viewer stopped" in term.err, term.text()
        assert term.out[0].startswith("t_max at t = 20.0"), term.text()
        files_are_complete(out, 201)
        with pytest.raises(AssertionError):
            wait_listening(port_of(grpc), timeout=1)


@pytest.mark.parametrize(
    "mode, sig",
    [(["--inprocess"], signal.SIGTERM), ([], signal.SIGINT)],
    ids=["inprocess", "distributed"],
)
def test_web_viewer_serves_the_whole_run_after_it_until_a_signal(tmp_path, mode, sig):
    """The same in both modes without a browser: the server listens when its address is shown;
    after the run a late viewer gets every tick of every entity; a signal ends the wait with the
    run's status, the files as they were, and the server closed."""
    out = tmp_path / "run"
    with terminal(["line", "--t-max", T_MAX, "--serve-web", *mode], out) as term:
        url, grpc = web_url(term)
        wait_listening(port_of(grpc), timeout=1)
        wait_listening(port_of(url), timeout=1)
        stays = term.wait_for(STAYS)
        assert stays == f"trailerflock: the run is over; {STAYS} {url}; Ctrl-C to stop"
        files_are_complete(out, 201)
        before = (out / "recording.rrd").read_bytes()
        assert descendants(term.proc.pid) == [], "a run process outlives the run"
        rows = served_ticks(grpc, tmp_path, 201)
        for entity in TICK_ENTITIES:
            assert sorted(rows.get(entity, ())) == list(range(201)), entity
        assert term.proc.poll() is None, "the viewer did not wait for a signal"
        os.kill(term.proc.pid, sig)
        assert term.finish() == 1, term.text()
        assert not term.run.leftovers()
        assert term.err[-1] == "trailerflock: web viewer stopped", term.text()
        assert (out / "recording.rrd").read_bytes() == before
        with pytest.raises(AssertionError):
            wait_listening(port_of(grpc), timeout=1)


def test_keep_viewer_seconds_ends_the_wait_by_itself(tmp_path):
    out = tmp_path / "run"
    with terminal(["line", "--t-max", "2", "--serve-web", "--inprocess", "--keep-viewer", "1.5"],
                  out) as term:  # fmt: skip
        url, _ = web_url(term)
        start = time.monotonic()
        term.wait_for(f"{STAYS} {url}; for 1.5 s; Ctrl-C to stop sooner")
        assert term.finish(timeout=30) == 1, term.text()
        assert time.monotonic() - start >= 1.4
        assert term.err[-1] == "trailerflock: web viewer stopped"


def test_keep_viewer_zero_stops_at_the_end(tmp_path):
    out = tmp_path / "run"
    with terminal(["line", "--t-max", "2", "--serve-web", "--inprocess", "--keep-viewer", "0"],
                  out) as term:  # fmt: skip
        assert term.finish(timeout=60) == 1, term.text()
        assert not any(STAYS in line for line in term.err), term.text()
        assert URL_LINE.match(term.err[0]), term.text()


# ---------------------------------------------------------------- the same lines in both modes


MODES = pytest.mark.parametrize("mode", [["--inprocess"], []], ids=["inprocess", "distributed"])


@MODES
def test_spawn_without_a_display_is_one_line_and_the_run_goes_on(tmp_path, mode):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = tmp_path / "run"
    done = subprocess.run(
        [*CLI, "run", "line", "--t-max", "1", "--spawn", "--quiet", "--out", str(out), *mode],
        capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=180,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    said = [line for line in done.stderr.splitlines() if "display" in line]
    assert said == [
        "trailerflock: no display ($DISPLAY and $WAYLAND_DISPLAY unset): not opening a viewer;"
        f" open the recording later with `rerun {out / 'recording.rrd'}`"
    ], done.stderr
    assert "Traceback" not in done.stderr
    assert verify_rrd(out / "recording.rrd")[0]


@MODES
def test_connect_viewer_to_nothing_is_one_line_on_the_terminal(tmp_path, mode):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    out = tmp_path / "run"
    done = subprocess.run(
        [*CLI, "run", "line", "--t-max", "1", "--connect-viewer", url, "--quiet",
         "--out", str(out), *mode],
        capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=180,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    said = [line for line in done.stderr.splitlines() if url in line]
    assert said == [
        f"trailerflock: no Rerun viewer listening at {url}: not streaming live (start one first,"
        " e.g. `rerun --port PORT`)"
    ], done.stderr
    assert verify_rrd(out / "recording.rrd")[0]


def test_live_viewing_without_the_recording_is_refused(tmp_path):
    done = subprocess.run(
        [*CLI, "run", "line", "--serve-web", "--no-record", "--out", str(tmp_path / "r")],
        capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.startswith("trailerflock: error: live viewing (connect_viewer, serve_web,")
    assert len(done.stderr.splitlines()) == 1 and not (tmp_path / "r").exists()


def test_api_result_keeps_the_web_viewer_until_closed(tmp_path):
    """`tf.run(..., serve_web=True)` in both modes: the Result's viewer serves after the run and
    until `close()` (the `with` block); a distributed run has no process left meanwhile."""
    code = textwrap.dedent(f"""
        import os, socket, sys, urllib.parse
        import trailerflock as tf
        from helpers import descendants

        def listening(url):
            port = urllib.parse.urlsplit(url).port
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return True
            except OSError:
                return False

        for distributed in (False, True):
            out = {str(tmp_path)!r} + f"/r{{int(distributed)}}"
            sc = tf.load("line").with_time(t_max=5)
            with tf.run(sc, out=out, distributed=distributed, serve_web=True) as res:
                grpc = urllib.parse.unquote(res.viewer.url.split("url=")[1])
                assert res.outcome == "t_max" and listening(grpc), res.viewer.url
                assert descendants(os.getpid()) == [], descendants(os.getpid())
            assert res.viewer.closed and not listening(grpc)
        print("OK")
    """)
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=300,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parent)},
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == "OK", done.stderr[-3000:]
