"""Helpers shared by the tests: built-in scenarios as dicts, random feasible states, child
processes, and `need_tool` for tests that need a system tool."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest

from trailerflock.agents.lyapunov import domain_violations


def builtin_dict(name: str = "arrowhead") -> dict:
    text = (resources.files("trailerflock.scenario.builtins") / f"{name}.toml").read_text()
    return tomllib.loads(text)


def random_feasible_state(p, rng: np.random.Generator, spread: float = 1.0) -> np.ndarray:
    """A random state inside the domain of L: robots scattered around a grid, random speeds."""
    n = p.n
    for _ in range(10_000):
        s = np.zeros((n, 7))
        base = np.array([[30.0 + 6.0 * (i % 3), 10.0 + 5.0 * (i // 3)] for i in range(n)])
        s[:, :2] = base + rng.normal(0, spread, (n, 2))
        s[:, 2] = rng.uniform(-np.pi, np.pi, n)
        s[:, 3] = s[:, 2] + rng.uniform(-0.9, 0.9, n) * p.theta_max
        s[:, 4] = rng.uniform(-0.9, 0.9, n) * p.v_max
        w1 = p.omega1_max if np.isfinite(p.omega1_max) else 2.0
        s[:, 5] = rng.uniform(-0.9, 0.9, n) * w1
        s[:, 6] = rng.uniform(-0.9, 0.9, n) * p.omega2_max
        if not domain_violations(s, p):
            return s
    raise RuntimeError("no feasible random state found")


# ---------------------------------------------------------------- system tools

INSTALL_TOOLS = "bash tests/install-tools.sh"
T = TypeVar("T")


def apt(*packages: str) -> str:
    """The Debian install line for `packages` (root; a fresh machine has no package lists)."""
    return "apt-get update && apt-get install -y --no-install-recommends " + " ".join(packages)


def need_tool(what: str, found: T | None, install: str) -> T:
    """`found` (a path, or True) when the system tool `what` is there. When it is missing the
    calling test skips, with the install line, so the tests pass on a machine without it; when
    the environment variable CI is set (non-empty, as `.ci/run` sets it) the test fails instead,
    so CI never passes on a skip. The one home of that rule."""
    if found:
        return found
    msg = f"{what} is missing; install it with: {install} (or all the tests need: {INSTALL_TOOLS})"
    if os.environ.get("CI"):
        pytest.fail(f"{msg} [CI is set: a missing tool fails]", pytrace=False)
    skip = pytest.skip.Exception(msg)
    skip._use_item_location = True  # report the test, not this line (pytest does so for fixtures)
    raise skip


# ---------------------------------------------------------------- child processes

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def descendants(pid: int) -> list[int]:
    """Every live descendant of `pid` (read from /proc)."""
    found, todo = [], [pid]
    while todo:
        for c in _children(todo.pop()):
            found.append(c)
            todo.append(c)
    return found


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


class Launch:
    """A `trailerflock run ...` child that the test can watch, signal and always clean up.

    Every descendant seen while it runs, and every PID listed in its run.json, is killed in
    `cleanup()` if still alive, so no process outlives a failing test.
    """

    def __init__(self, args: list[str], out: Path, env: dict | None = None, **popen):
        self.out = out
        self.seen: set[int] = set()
        self.proc = subprocess.Popen(
            [*CLI, "run", *args, "--out", str(out), "--quiet"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
            **popen,
        )

    def info(self, timeout: float = 60.0) -> dict:
        """run.json (run id, endpoint, PIDs) once the launcher has written it."""
        path = self.out / "run.json"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.snapshot()
            if path.exists():
                with contextlib.suppress(json.JSONDecodeError):
                    data = json.loads(path.read_text())
                    self.seen.update(data["pids"].values())
                    return data
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no run.json; launcher said: {self.proc.stderr.read().decode()}")

    def wait_tick(self, tick: int, timeout: float = 120.0) -> None:
        path = self.out / "progress.json"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.snapshot()
            with contextlib.suppress(OSError, json.JSONDecodeError, KeyError):
                if json.loads(path.read_text())["tick"] >= tick:
                    return
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace")
                raise AssertionError(f"the run ended early (exit {self.proc.returncode}): {err}")
            time.sleep(0.05)
        raise AssertionError(f"tick {tick} not reached")

    def snapshot(self) -> None:
        self.seen.update(descendants(self.proc.pid))

    def wait(self, timeout: float = 300.0) -> tuple[int, str, str]:
        try:
            out, err = self.proc.communicate(timeout=timeout)
        finally:
            self.cleanup()
        return self.proc.returncode, out.decode(), err.decode()

    def leftovers(self) -> list[int]:
        return [pid for pid in self.seen if alive(pid)]

    def cleanup(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            if self.proc.poll() is None:
                self.proc.kill()
        for pid in self.seen:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=10)


def load_run(out: Path) -> tuple[dict, dict]:
    """(trajectory arrays, summary) of a finished run folder."""
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((out / "summary.json").read_text())


def execute_notebook(notebook: Path, work: Path, timeout: float = 1200):
    """A copy of `notebook` executed in `work` (its runs/ and files go there) on an ipykernel;
    the executed notebook (nbformat)."""
    import nbclient
    import nbformat

    path = work / notebook.name
    shutil.copy(notebook, path)
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(work)}}
    )
    client.execute()
    return nb


def cell_problems(nb) -> list[str]:
    """What is wrong with an executed notebook: no code cell, a code cell that did not run, a
    cell that raised (its error); empty when every code cell ran without error."""
    codes = [c for c in nb.cells if c.cell_type == "code"]
    if not codes:
        return ["no code cell"]
    out = [f"code cell {i} did not run" for i, c in enumerate(codes) if not c.execution_count]
    return out + [f"code cell {i}: {o.get('ename')}: {o.get('evalue')}" for i, c in
                  enumerate(codes) for o in c.outputs if o.output_type == "error"]  # fmt: skip


def stream_text(cell) -> str:
    """What a notebook cell printed."""
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.output_type == "stream")


# ---------------------------------------------------------------- a node's handlers without Zenoh


class SentPuts:
    """Stands for a Zenoh publisher: keeps every payload put, as bytes."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload) -> None:
        self.sent.append(bytes(payload))


class FakeSample:
    """Stands for a zenoh.Sample given to a node's handler: its key and payload bytes."""

    def __init__(self, payload: bytes, key: str = "") -> None:
        self.key_expr, self.payload = key, _FakeZBytes(payload)


class _FakeZBytes:
    def __init__(self, b: bytes) -> None:
        self.b = b

    def to_bytes(self) -> bytes:
        return self.b
