"""Signals, parent death and router loss (protocol/lifecycle.py), and runs started in the
background: SIGINT inherited as ignored must still interrupt a run, with its files written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from helpers import CLI, Launch, alive, load_run
from pace import within

from trailerflock.protocol import lifecycle, session


def _ignore_and_block_sigint() -> None:
    """What a background job (`cmd &` in a non-interactive shell) inherits, and worse."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})


WAITER = textwrap.dedent(
    """
    import sys, threading
    from trailerflock.protocol import lifecycle
    done = threading.Event()
    if sys.argv[1] == "install":
        lifecycle.install_signal_handlers(lambda name: (print("got", name, flush=True), done.set()))
    print("READY", flush=True)
    done.wait(20)
    """
)


@pytest.mark.parametrize("install", [True, False])
def test_handlers_work_when_sigint_is_inherited_ignored_and_blocked(install):
    """With the handlers installed SIGINT ends the child; without them (the control) it does not."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WAITER, "install" if install else "plain"],
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_and_block_sigint,
    )
    try:
        assert proc.stdout.readline().strip() == "READY"
        proc.send_signal(signal.SIGINT)
        if install:
            assert proc.wait(timeout=5) == 0
            assert proc.stdout.read().strip() == "got SIGINT"
        else:
            with pytest.raises(subprocess.TimeoutExpired):
                proc.wait(timeout=1.0)
    finally:
        proc.kill()
        proc.wait()


def test_interrupt_once_raises_only_the_first_time_and_restores():
    before = {s: signal.getsignal(s) for s in lifecycle.SIGNALS}
    previous = lifecycle.interrupt_once()
    try:
        assert previous == before
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        os.kill(os.getpid(), signal.SIGINT)  # noted, not raised
        time.sleep(0.05)
    finally:
        lifecycle.restore_handlers(previous)
    assert {s: signal.getsignal(s) for s in lifecycle.SIGNALS} == before


@pytest.mark.parametrize("pidfd", [True, False])
def test_parent_watch_fires_once_the_process_dies(monkeypatch, pidfd):
    if not pidfd:
        monkeypatch.delattr(os, "pidfd_open", raising=False)
    proc = subprocess.Popen(["sleep", "30"])
    fired = threading.Event()
    calls = []
    try:
        watch = lifecycle.ParentWatch(proc.pid, lambda: (calls.append(1), fired.set()))
        assert not fired.wait(0.5), "fired while the process lives"
        proc.kill()
        t0 = time.monotonic()
        proc.wait()
        assert fired.wait(within(2.0))
        assert time.monotonic() - t0 < within(0.5)
        time.sleep(0.3)
        assert calls == [1] and watch.fired
    finally:
        proc.kill()
        proc.wait()


def test_parent_watch_of_a_dead_pid_fires_at_once_and_none_watches_nothing():
    proc = subprocess.Popen(["true"])
    proc.wait()
    fired = threading.Event()
    lifecycle.ParentWatch(proc.pid, fired.set)
    assert fired.wait(1.0)
    assert not lifecycle.ParentWatch(None, fired.set).fired
    with pytest.raises(ValueError, match="parent pid"):
        lifecycle.ParentWatch(0, fired.set)


def test_process_age_counts_from_the_process_start():
    """A world's startup figure counts its interpreter start and imports: process_age() of a
    process that slept 0.6 s before asking is at least that (clock ticks are 10 ms)."""
    code = "import time; time.sleep(0.6); from trailerflock.protocol import lifecycle;" \
        " print(lifecycle.process_age())"
    age = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               check=True, timeout=60).stdout)  # fmt: skip
    assert 0.58 <= age < 30.0, age
    assert 0.0 < lifecycle.process_age() < time.monotonic()


ROUTER = textwrap.dedent(
    """
    import threading
    from trailerflock.protocol import session
    zs, endpoint = session.open_router()
    print(endpoint, flush=True)
    threading.Event().wait(60)
    """
)


def test_router_watch_notices_a_sigkilled_router_within_2_s():
    router = subprocess.Popen([sys.executable, "-c", ROUTER], stdout=subprocess.PIPE, text=True)
    try:
        endpoint = router.stdout.readline().strip()
        client = session.open_session("client", connect=[endpoint])
        lost = threading.Event()
        watch = lifecycle.RouterWatch(client, lost.set)
        assert not lost.wait(0.5), "reported lost while the router lives"
        router.kill()
        t0 = time.monotonic()
        assert lost.wait(within(2.0))
        elapsed = time.monotonic() - t0
        assert elapsed < within(2.0) and watch.fired
        client.close()
    finally:
        router.kill()
        router.wait()


def test_router_watch_is_silent_on_stop_and_on_close():
    zs, endpoint = session.open_router()
    try:
        lost = threading.Event()
        a = session.open_session("client", connect=[endpoint])
        b = session.open_session("client", connect=[endpoint])
        wa, wb = lifecycle.RouterWatch(a, lost.set), lifecycle.RouterWatch(b, lost.set)
        time.sleep(0.3)
        wa.stop()
        b.close()
        a.close()
        time.sleep(0.5)
        assert not lost.is_set() and not wa.fired and not wb.fired
    finally:
        zs.close()


# ---------------------------------------------------------------- whole runs in the background


def _run_interrupted(tmp_path, how: str, sig: int):
    out = tmp_path / how
    run = Launch(["arrowhead", "--t-max", "2000"], out, preexec_fn=_ignore_and_block_sigint)
    try:
        run.info()
        run.wait_tick(30)
        sent = time.time()
        os.kill(run.proc.pid, sig)
        rc, _, err = run.wait(timeout=60)
    finally:
        run.cleanup()
    return out, run, rc, err, sent


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_background_run_is_interrupted_with_files_written(tmp_path, sig):
    """A run whose launcher inherited SIGINT ignored (and blocked) still stops on kill -INT."""
    out, run, rc, err, sent = _run_interrupted(tmp_path, sig.name, sig)
    assert rc == 1, err
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    assert summary["outcome"] == "interrupted", err
    assert summary["ended_at_unix"] - sent < within(2.0)
    assert arrays["t"].shape[0] > 30 and np.all(np.isfinite(arrays["state"]))


def test_background_inprocess_run_is_interrupted(tmp_path):
    """The in-process run (dt 0.001: minutes long) stops on SIGINT although it is ignored."""
    out = tmp_path / "inproc"
    proc = subprocess.Popen(
        [*CLI, "run", "arrowhead", "--inprocess", "--no-record", "--dt", "0.001", "--quiet"]
        + ["--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=_ignore_and_block_sigint,
    )
    try:
        time.sleep(6.0)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert not alive(proc.pid)
    arrays, summary = load_run(out)
    assert summary["outcome"] == "interrupted" and summary["ticks"] > 0
    assert arrays["t"].shape[0] == summary["ticks"] + 1
