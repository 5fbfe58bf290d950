"""Where the runs of a study, a sweep or a margin search execute: here, in local worker
processes, or on a Dask distributed cluster (docs/design.md "Studies").

The unit of work is a module-level function applied to one picklable task (`core.run_cell`: an
in-process run of a resolved scenario's TOML); it is deterministic, so every executor gives the
same results bit for bit.
`Executor.map(fn, tasks)` yields `(index, result)` as runs finish, in any order; closing the
iterator early (an error, Ctrl-C) cancels what has not started.

    with executor(cluster="tcp://10.0.0.5:8786") as ex:   # or jobs=4, or a scheduler file
        for i, row in ex.map(core.run_cell, [t.toml for t in tasks]): ...

Dask is an extra (`pip install 'trailerflock[cluster]'`); the workers run `dask worker` with
trailerflock installed (deploy/README.md).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from ..protocol.lifecycle import die_with_parent
from ..scenario import InputError

CONNECT_TIMEOUT_S = 3.0  # an unreachable scheduler is one error line after this, not a hang
SCHEMES = ("tcp://", "tls://", "ucx://", "ws://", "wss://", "inproc://")


class ExecutorError(InputError):
    """A bad --jobs or --cluster, an unreachable scheduler, or workers that cannot run a task."""


def _worker_init() -> None:
    """A local worker: dies with its parent (a SIGKILLed study leaves no process behind)."""
    die_with_parent()


class Executor:
    """Runs `fn(task)` for every task; see the module docstring."""

    workers: int = 1
    description: str = "this process"

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        for i, task in enumerate(tasks):
            yield i, fn(task)

    def close(self) -> None:
        pass

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Local(Executor):
    """`jobs` spawned worker processes on this machine (the default: every core)."""

    def __init__(self, jobs: int):
        self.workers = jobs
        self.description = f"{jobs} local worker process{'es' if jobs > 1 else ''}"
        ctx = multiprocessing.get_context("spawn")
        self.pool = cf.ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init)

    def map(self, fn, tasks):
        futures = {self.pool.submit(fn, task): i for i, task in enumerate(tasks)}
        try:
            for fut in cf.as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class Dask(Executor):
    """A Dask distributed cluster: `target` is a scheduler address (tcp://HOST:PORT) or the path
    of a scheduler file (`dask scheduler --scheduler-file F`)."""

    def __init__(self, target: str, timeout: float = CONNECT_TIMEOUT_S):
        try:
            import distributed
        except ImportError:
            raise ExecutorError(
                "--cluster needs Dask distributed: pip install 'trailerflock[cluster]'"
            ) from None
        self._distributed = distributed
        kwargs: dict[str, Any] = {"timeout": timeout, "set_as_default": False}
        if target.startswith(SCHEMES):
            kwargs["address"] = target
        elif Path(target).is_file():
            kwargs["scheduler_file"] = target
        else:
            raise ExecutorError(
                f"--cluster: expected a scheduler address (tcp://HOST:PORT) or a scheduler file,"
                f" got {target!r}"
            )
        try:
            self.client = distributed.Client(**kwargs)
        except (OSError, TimeoutError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ExecutorError(f"cannot reach the Dask scheduler {target}: {first}") from None
        self.workers = max(1, sum(self.client.nthreads().values()))
        self.description = f"Dask cluster {target} ({self.workers} worker threads)"

    def map(self, fn, tasks):
        distributed = self._distributed
        futures = [self.client.submit(fn, task, pure=False) for task in tasks]
        index = {fut.key: i for i, fut in enumerate(futures)}
        try:
            for fut in distributed.as_completed(futures, loop=self.client.loop):
                try:
                    result = fut.result()
                except distributed.KilledWorker as exc:
                    why = f"Dask workers kept dying while running a task: {exc}"
                    raise ExecutorError(why) from None
                yield index[fut.key], result
        finally:
            self.client.cancel([f for f in futures if not f.done()])

    def close(self) -> None:
        self.client.close()


def executor(*, cluster: str | None = None, jobs: int | None = None, tasks: int = 2) -> Executor:
    """The executor of `--cluster` / `--jobs` (default: every core, here when one job or one
    task)."""
    if cluster:
        return Dask(cluster)
    if jobs is not None and jobs < 1:
        raise ExecutorError(f"--jobs must be at least 1, got {jobs}")
    jobs = jobs or os.cpu_count() or 1
    if jobs <= 1 or tasks <= 1:
        return Executor()
    return Local(min(jobs, tasks))
