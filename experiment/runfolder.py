"""A run's output folder, claimed for the run's life so that no run overwrites another.

`claim(out, name)` returns a `Claim` (a context manager) on a folder:

- no `out`: a new folder runs/NAME-TIMESTAMP, made with one `mkdir` that fails when the name is
  taken, so two runs started in the same second get NAME-TIMESTAMP and NAME-TIMESTAMP-2;
- an `out` that already holds a run's files is refused (`RunFolderError`) unless `overwrite`,
  which removes those files (and only those) first;
- the claim itself is an exclusive `flock` on `out/.trailerflock.lock`, held until `release()`:
  a second run on the same folder is refused while the first one lives, and the kernel drops
  the lock when its process dies, so the claim of a killed run is stale at once.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ..scenario import InputError
from ..world.journal import JOURNAL_NAME

LOCK_NAME = ".trailerflock.lock"
RUN_FILES = (
    "summary.json",
    "trajectory.npz",
    "recording.rrd",
    "scenario.toml",
    "run.json",
    "progress.json",
    JOURNAL_NAME,
    "logs",
    "sweep.csv",
    "sweep_timing.csv",
    "sweep.png",
)
DEFAULT_ROOT = Path("runs")
HOW = "choose a new --out folder, or pass --overwrite to replace it"


class RunFolderError(InputError):
    """An output folder that cannot be used: a file, unwritable, in use, or holding a run."""


@dataclass
class Claim:
    """An output folder held by this process until `release()` (or the end of a `with`)."""

    path: Path
    fd: int | None

    def release(self) -> None:
        """Give the folder up: remove the lock file, then drop the lock."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path / LOCK_NAME)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def run_files(folder: Path) -> list[str]:
    """The run files that `folder` holds (empty for a folder that holds no run)."""
    return [name for name in RUN_FILES if os.path.lexists(folder / name)]


def safe_name(name: str) -> str:
    """A scenario name as one path component (no separators, no leading dot)."""
    text = re.sub(r"[^A-Za-z0-9._-]+", "_", name).lstrip(".")
    return text[:80] or "run"


def _lock(folder: Path) -> int:
    """An exclusive flock on folder/LOCK_NAME, or RunFolderError naming the live holder."""
    path = folder / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise RunFolderError(
                f"--out {folder}: cannot write into the folder ({exc.strerror})"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise RunFolderError(f"--out {folder}: cannot lock ({exc.strerror})") from None
            holder = ""
            with contextlib.suppress(OSError, ValueError):
                holder = f" (pid {int(path.read_text().split()[0])})"
            raise RunFolderError(
                f"--out {folder} is in use by a run that is still going{holder}:"
                " choose a new --out folder"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:  # else the previous holder removed the file between our open and our lock
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {time.time():.3f}\n".encode())
            return fd
        os.close(fd)


def _clear(folder: Path, names: list[str]) -> None:
    """Remove a previous run's files from `folder` (and nothing else)."""
    for name in names:
        target = folder / name
        try:
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            else:
                target.unlink()
        except OSError as exc:
            raise RunFolderError(f"--out {folder}: cannot remove {name} ({exc.strerror})") from None


def _explicit(out: Path, overwrite: bool) -> Claim:
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder: choose a new --out folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    claim = Claim(out, _lock(out))
    try:
        found = run_files(out)
        if found and not overwrite:
            raise RunFolderError(f"--out {out} already holds a run ({', '.join(found)}): {HOW}")
        _clear(out, found)
    except BaseException:
        claim.release()
        raise
    return claim


def _fresh(root: Path, name: str) -> Claim:
    stamp = f"{safe_name(name)}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"{root}: cannot create the folder ({exc.strerror})") from None
    for k in range(1, 10_000):
        path = root / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise RunFolderError(f"{path}: cannot create the folder ({exc.strerror})") from None
        return Claim(path, _lock(path))
    raise RunFolderError(f"{root}: no free folder name for {stamp}")


def claim(
    out: Path | str | None, name: str, *, overwrite: bool = False, root: Path = DEFAULT_ROOT
) -> Claim:
    """Claim the output folder of a run of scenario `name` (see the module docstring)."""
    if out is None:
        return _fresh(Path(root), name)
    return _explicit(Path(out), overwrite)
