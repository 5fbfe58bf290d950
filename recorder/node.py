"""The recorder process: subscribes to a run and writes its Rerun recording.

`trailerflock record --run-id R --scenario FILE --connect tcp/HOST:PORT --out DIR` assembles the
agents' states into rows (the same `Assembler` the world uses), and logs every tick to
`DIR/recording.rrd` (and live to a viewer with --connect-viewer/--serve-web/--spawn). Its
liveliness token tells the world that it is listening (the world announces tick 0 only then) and,
when it disappears after the end, that every tick is in the file.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ..agents.stepping import Stepper
from ..protocol import codec, keys, session
from ..protocol.messages import AgentState, Stop, Tick
from ..scenario import load
from ..world.assembler import Assembler, Row
from .recording import Recorder


class RowLogger:
    """Logs rows to a Recorder. Row k is logged once row k + 1 brings the sigma applied over
    [t_k, t_k + H); the last row gets sigma evaluated on the final state, as in-process."""

    def __init__(self, recorder: Recorder, stepper: Stepper):
        self.recorder = recorder
        self.stepper = stepper
        self.pending: Row | None = None
        self.logged = -1

    def add(self, row: Row) -> None:
        if self.pending is not None:
            self._log(self.pending, row.sigma)
        self.pending = row

    def finish(self, last_tick: int | None = None) -> None:
        """Log the held-back row, unless it lies past the world's last tick."""
        if self.pending is not None and last_tick is not None and self.pending.tick > last_tick:
            self.pending = None
        if self.pending is not None:
            self._log(self.pending, self.stepper.sigma(self.pending.state))
            self.pending = None

    def _log(self, row: Row, sigma) -> None:
        L = self.stepper.lyapunov(row.state)
        self.recorder.log_tick(row.tick, row.t, row.state, sigma, L)
        self.logged = row.tick


def serve(args: argparse.Namespace) -> int:
    sc = load(args.scenario)
    run_id = keys.validate_run_id(args.run_id)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stepper = Stepper(sc.flock_params(), sc.dt, sc.substeps)
    stepper.lyapunov(sc.start_state())
    recorder = Recorder(
        sc,
        out / "recording.rrd",
        connect=args.connect_viewer,
        serve_web=args.serve_web,
        spawn=args.spawn,
        recording_id=run_id,
    )
    rows = RowLogger(recorder, stepper)
    # the start state is in the scenario; agents published theirs before we subscribed
    n = sc.n
    rows.add(Row(0, 0.0, sc.start_state(), np.zeros((n, 3)), np.zeros(n, np.int64), []))
    assembler = Assembler(n, sc.H, first_tick=1)
    lock = threading.Lock()
    done = threading.Event()
    stop: list[Stop] = []
    drops = codec.DropCounter()

    def take(states) -> None:
        """Assemble and log rows (lock held), never past the world's last tick."""
        for st in states:
            assembler.add(st)
        while (row := assembler.pop()) is not None:
            if stop and row.tick > stop[0].tick:
                break
            rows.add(row)
        if stop and (rows.pending is None or rows.pending.tick >= stop[0].tick):
            done.set()

    def on_state(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(
            sample.payload, drops, expect=AgentState, run_id=run_id, n_agents=sc.n
        )
        if msg is None or keys.agent_index_from_key(run_id, str(sample.key_expr)) != msg.agent:
            return
        with lock:
            take((msg,))

    def on_tick(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(sample.payload, drops, expect=Tick, run_id=run_id, n_agents=n)
        if msg is not None:
            with lock:
                take(msg.states)

    def on_stop(sample: zenoh.Sample) -> None:
        msg = codec.decode_or_count(sample.payload, drops, expect=Stop, run_id=run_id, n_agents=n)
        if msg is not None:
            with lock:
                stop.append(msg)
                take(msg.states)

    def on_world(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())

    zs = session.open_session("client", connect=args.connect, config_file=args.zenoh_config)
    try:
        subs = [
            zs.declare_subscriber(keys.tick_key(run_id), on_tick),
            zs.declare_subscriber(keys.stop_key(run_id), on_stop),
            zs.liveliness().declare_subscriber(keys.liveliness_key(run_id, "world"), on_world),
        ]
        if args.wire == "p2p":  # ticks carry no states: listen to the agents themselves
            subs.append(zs.declare_subscriber(keys.states_wildcard(run_id), on_state))
        token = zs.liveliness().declare_token(keys.liveliness_key(run_id, "recorder"))
        while not done.wait(0.5):
            pass
        if stop:  # the last rows may still be on their way
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                with lock:
                    if rows.pending is None or rows.pending.tick >= stop[0].tick:
                        break
                time.sleep(0.01)
        with lock:
            rows.finish(stop[0].tick if stop else None)
            if stop and stop[0].outcome != "converged":
                recorder.log_event(
                    stop[0].tick,
                    stop[0].t,
                    _event_kind(stop[0].outcome),
                    f"{stop[0].outcome}: {stop[0].reason}",
                )
            recorder.close()
        del subs
        token.undeclare()
        print(f"recorder: wrote {out / 'recording.rrd'} up to tick {rows.logged}", file=sys.stderr)
        return 0
    finally:
        recorder.close()
        zs.close()


def _event_kind(outcome: str) -> str:
    return outcome if outcome in ("contact", "agent_lost") else "info"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", required=True, help="scenario file (the resolved scenario.toml)")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        required=True,
        help="Zenoh endpoint of the router/world",
    )
    p.add_argument("--out", required=True, help="folder for recording.rrd")
    p.add_argument("--zenoh-config", help="extra Zenoh json5 config (TLS, auth, ...)")
    p.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="also stream live to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.add_argument("--serve-web", action="store_true", help="serve the Rerun web viewer")
    session.add_wire_argument(p)
    p.add_argument("--spawn", action="store_true", help="open a native viewer (needs a display)")


class InProcessRecording:
    """An in-process run's observer that logs to a Recorder, exactly as the recorder process."""

    def __init__(self, recorder: Recorder):
        self.recorder = recorder

    def tick(self, k: int, t: float, state, sigma, L: float) -> None:
        self.recorder.log_tick(k, t, state, sigma, L)

    def event(self, k: int, t: float, kind: str, text: str) -> None:
        self.recorder.log_event(k, t, _event_kind(kind), f"{kind}: {text}")

    def close(self) -> None:
        self.recorder.close()
