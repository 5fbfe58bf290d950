"""Process trees from /proc, for the benchmarks that check no process is left (chaos, startup),
and the busy loops that load the machine under them (startup, wire_stress)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
    return out


def descendants(pid: int) -> set[int]:
    """Every descendant of `pid` that /proc lists now (zombies included: see `alive`)."""
    found, todo = set(), [pid]
    while todo:
        for c in _children(todo.pop()):
            if c not in found:
                found.add(c)
                todo.append(c)
    return found


def alive(pid: int) -> bool:
    """Whether `pid` runs (exists and is not a zombie)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def busy_loops(n: int) -> list[subprocess.Popen]:
    """`n` busy-loop processes, each the leader of a session of its own (`stop` ends them)."""
    code = "while True:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                             start_new_session=True) for _ in range(n)]  # fmt: skip


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGKILL each of `procs` (each leads a session of its own) and reap it."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
        p.wait()
