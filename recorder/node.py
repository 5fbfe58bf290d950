"""The recorder process: subscribes to a run and writes its Rerun recording.

`python -m trailerflock.recorder.node --run-id R --scenario FILE --connect tcp/HOST:PORT --out
DIR` (or `trailerflock record ...`) takes the rows of the flock from the world's row stream
(`P/world/row`: every row as the world took it, with the robots' plants where they do not move
as the model, which the power P needs; the same on every wire and in free-running runs) and logs
every tick to `DIR/recording.rrd` (and live to a viewer with --connect-viewer/--serve-web/--spawn).
It reads the stream with history and recovery (`session.declare_history_subscriber`), so a row
missed on the way is fetched again from the world's cache. Handlers only queue rows; the main
thread writes them. Its liveliness token tells the world that it is listening (the world
announces tick 0 only then) and, when it disappears after the end, that every tick is in the file.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from ..agents.stepping import Stepper
from ..protocol import keys, lifecycle, session
from ..protocol.session import SessionOptions
from ..scenario import load
from ..world.assembler import Row
from ..world.lockstep import PowerMeter
from ..world.rowqueue import RowQueue
from .levels import event_kind

if TYPE_CHECKING:
    from .recording import Recorder

WRITE_PERIOD_S = 0.2  # the main thread logs queued rows this often
LAST_ROWS_WAIT_S = 5.0  # after the Stop, how long the last rows may take to arrive


@dataclass(frozen=True)
class RecorderOptions:
    """run_id: the run's id; scenario: the resolved scenario file; out: folder for
    recording.rrd; connect_viewer / serve_web / spawn: live viewing (viewer URLs, a web viewer
    served from this process, a native viewer; `trailerflock run` serves its web viewer and
    spawns its native viewer itself and passes their URLs in connect_viewer)."""

    run_id: str
    scenario: str
    out: Path
    session: SessionOptions = field(default_factory=SessionOptions)
    connect_viewer: tuple[str, ...] = ()
    serve_web: bool = False
    spawn: bool = False
    parent_pid: int | None = None

    @staticmethod
    def from_args(args: argparse.Namespace) -> RecorderOptions:
        return RecorderOptions(
            run_id=keys.validate_run_id(args.run_id),
            scenario=args.scenario,
            out=Path(args.out),
            session=SessionOptions.from_args(args),
            connect_viewer=tuple(args.connect_viewer or ()),
            serve_web=args.serve_web,
            spawn=args.spawn,
            parent_pid=args.parent_pid,
        )


class RowLogger:
    """Logs rows to a Recorder. Row k is logged once row k + 1 brings the sigma applied over
    [t_k, t_k + H) (and what the robots really did over it, for P); the last row gets sigma
    evaluated on the final state, as in-process, and no P (NaN: no period starts there)."""

    def __init__(self, recorder: Recorder, stepper: Stepper, meter: PowerMeter | None = None):
        self.recorder = recorder
        self.stepper = stepper
        self.meter = meter or PowerMeter.of(recorder.scenario, stepper.packed)
        self.pending: Row | None = None
        self.logged = -1

    def add(self, row: Row) -> None:
        if self.pending is not None:
            self._log(self.pending, row.sigma, self.meter(self.pending.state, row.accel))
        self.pending = row

    def finish(self, last_tick: int | None = None) -> None:
        """Log the held-back row, unless it lies past the world's last tick."""
        if self.pending is not None and last_tick is not None and self.pending.tick > last_tick:
            self.pending = None
        if self.pending is not None:
            self._log(self.pending, self.stepper.sigma(self.pending.state), math.nan)
            self.pending = None

    def _log(self, row: Row, sigma: np.ndarray, P: float) -> None:
        L = self.stepper.lyapunov(row.state)
        self.recorder.log_tick(row.tick, row.t, row.state, sigma, L, P)
        self.logged = row.tick


class RecorderNode:
    """Handlers (`on_*`, Zenoh threads) turn samples into rows and queue them in tick order;
    `serve()`'s main thread logs the queue to the recording a few times a second."""

    def __init__(self, opts: RecorderOptions):
        self.opts = opts
        self.sc = sc = load(opts.scenario)
        self.run_id = opts.run_id
        self.stepper = Stepper(sc.flock_params(), sc.dt, sc.substeps)
        self.stepper.lyapunov(sc.start_state())  # load the kernels now
        self.rows = RowQueue(opts.run_id, sc.n)
        self.done = threading.Event()
        self.cut_short = False  # the launcher died: finish without compacting the file

    # ---------------------------------------------------------------- handlers (any thread)

    def on_row(self, sample: zenoh.Sample) -> None:
        self.rows.on_row(sample.payload)
        if self.rows.complete.is_set():
            self.done.set()

    def on_stop(self, sample: zenoh.Sample) -> None:
        self.rows.on_stop(sample.payload)
        if self.rows.complete.is_set():
            self.done.set()

    def on_world(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.done.set()

    def _launcher_gone(self) -> None:
        """Finish fast; end on our own if the world's Stop does not come within a grace."""
        self.cut_short = True
        lifecycle.start_timer(lifecycle.PARENT_GRACE_S, self.done.set)

    # ---------------------------------------------------------------- main thread

    def write(self, rows: RowLogger) -> None:
        """Log the queued rows (main thread)."""
        for row in self.rows.take():
            rows.add(row)

    def serve(self) -> int:
        """Record until the run is complete, the world disappears, or a signal."""
        rid, opts = self.run_id, self.opts
        opts.out.mkdir(parents=True, exist_ok=True)
        lifecycle.install_signal_handlers(lambda _name: self.done.set())
        from .recording import Recorder  # rerun, here only: `trailerflock --help` needs none

        with (
            Recorder(self.sc, opts.out / "recording.rrd", connect=opts.connect_viewer,
                     serve_web=opts.serve_web, spawn=opts.spawn, recording_id=rid) as recorder,
            session.open_node(opts.session, "client") as zs,
            session.declare_history_subscriber(
                zs, keys.row_key(rid), self.on_row, on_miss=self.rows.on_miss
            ),
            session.declare_history_subscriber(zs, keys.stop_key(rid), self.on_stop),
            session.watch_liveliness(zs, keys.liveliness_key(rid, "world"), self.on_world),
            session.declare_token(zs, keys.liveliness_key(rid, "recorder")),
        ):  # fmt: skip
            rows = RowLogger(recorder, self.stepper)
            watches = lifecycle.watch(
                zs,
                opts.parent_pid,
                on_router_lost=self.done.set,
                on_parent_gone=self._launcher_gone,
            )
            while not self.done.wait(WRITE_PERIOD_S):
                self.write(rows)
            deadline = time.monotonic() + LAST_ROWS_WAIT_S
            while (self.rows.stop is not None and not self.rows.complete.is_set()
                   and time.monotonic() < deadline):  # fmt: skip
                time.sleep(0.01)  # the last rows may still be on their way
            self.write(rows)
            watches.stop()
            self.finish(rows, recorder)
        # the token is gone now: the world, which waits for that, knows everything is in the file
        misses = self.rows.misses
        lost = f"; {misses} rows the world could not give back" if misses else ""
        print(f"recorder: wrote {opts.out / 'recording.rrd'} up to tick {rows.logged}{lost}",
              file=sys.stderr)  # fmt: skip
        return 0

    def finish(self, rows: RowLogger, recorder: Recorder) -> None:
        """The last row, the ending as an event, and the file closed."""
        stop = self.rows.stop
        if stop is None or stop.outcome == "interrupted" or self.cut_short:
            recorder.compact = False  # cut short (world or launcher lost, a signal): end now
        rows.finish(stop.tick if stop else None)
        if stop is not None and stop.outcome != "converged":
            text = f"{stop.outcome}: {stop.reason}"
            recorder.log_event(stop.tick, stop.t, event_kind(stop.outcome), text)
        recorder.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    lifecycle.add_arguments(p)
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", required=True, help="scenario file (the resolved scenario.toml)")
    p.add_argument("--out", required=True, help="folder for recording.rrd")
    session.add_session_arguments(p, connect_required=True)
    p.add_argument(
        "--connect-viewer",
        metavar="URL",
        action="append",
        help="also stream live to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy"
        " (repeatable)",
    )
    p.add_argument("--serve-web", action="store_true", help="serve the Rerun web viewer")
    p.add_argument("--spawn", action="store_true", help="open a native viewer (needs a display)")


def serve(args: argparse.Namespace) -> int:
    """`trailerflock record`: the parsed command line to a running recorder."""
    hide_pandas()
    return RecorderNode(RecorderOptions.from_args(args)).serve()


def hide_pandas() -> None:
    """Keep pandas out of the recorder process: pyarrow imports it on the first `pa.array` of a
    list (rerun's first string, in the blueprint) when it is installed, 0.5 to 0.8 s of the
    recorder's startup, which the world waits for. Only for a process that is only a recorder."""
    if not any(isinstance(f, _NoPandas) for f in sys.meta_path):
        sys.meta_path.insert(0, _NoPandas())


class _NoPandas:
    """An import finder that reports pandas as not installed."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"{name} is kept out of the recorder process", name=name)
        return None


class InProcessRecording:
    """An in-process run's observer that logs to a Recorder, exactly as the recorder process.

    `tick` gets sigma applied over the period starting at tick k, and P over that period when
    the run knows it; without P it is computed with accel = sigma, which is right only for a
    plant that moves as the model (a run with another plant must pass P). It is `chunked`: the
    in-process fast path may give it a chunk of ticks at once (`ticks`, P always known), which
    makes the same recording as one `tick` each (experiment/inprocess.py)."""

    chunked = True

    def __init__(self, recorder: Recorder):
        self.recorder = recorder
        self.meter = PowerMeter.of(recorder.scenario, recorder.params.packed())

    def tick(self, k: int, t: float, state, sigma, L: float, power: float | None = None) -> None:
        P = self.meter(state, sigma) if power is None else power
        self.recorder.log_tick(k, t, state, sigma, L, P)

    def ticks(self, k0: int, t, state, sigma, L, power) -> None:
        self.recorder.log_ticks(k0, t, state, sigma, L, power)

    def event(self, k: int, t: float, kind: str, text: str) -> None:
        self.recorder.log_event(k, t, event_kind(kind), f"{kind}: {text}")

    def close(self) -> None:
        self.recorder.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock record")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
