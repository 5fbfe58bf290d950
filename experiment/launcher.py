"""`trailerflock run`: the in-process run, or world + agents + recorder as child processes.

The distributed launcher picks a fresh run id and a free loopback port, starts the world (a Zenoh
router on that port), then one agent process per robot and the recorder (Zenoh clients), shows
the world's progress line, and forwards Ctrl-C to the world so that it ends the run and writes
its files. Whatever happens, no child process outlives the launcher.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..agents.stepping import warm_up
from ..protocol import keys, session
from ..scenario import Scenario, to_toml
from ..world.trajectory import write_run
from . import inprocess

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]


@dataclass
class Children:
    """The processes of one distributed run, so they can be stopped together."""

    procs: list[tuple[str, subprocess.Popen]] = field(default_factory=list)

    def start(self, name: str, cmd: list[str], log: Path | None, **kw) -> subprocess.Popen:
        out = open(log, "wb") if log else None  # noqa: SIM115 (closed by the child's exit)
        proc = subprocess.Popen(
            cmd,
            stdout=kw.pop("stdout", out),
            stderr=kw.pop("stderr", out),
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            **kw,
        )
        if out:
            out.close()
        self.procs.append((name, proc))
        return proc

    def signal_all(self, sig: int) -> None:
        for _, proc in self.procs:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, sig)

    def stop(self, grace: float = 5.0) -> None:
        """SIGTERM whatever still runs, then SIGKILL after `grace` seconds; reap everything."""
        self.signal_all(signal.SIGTERM)
        self.signal_all(signal.SIGCONT)  # a stopped process handles SIGTERM only once continued
        deadline = time.monotonic() + grace
        for _, proc in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        self.signal_all(signal.SIGKILL)
        for _, proc in self.procs:
            proc.wait()


def _await_ready(proc: subprocess.Popen, timeout: float) -> None:
    """Wait for the world's READY line, then keep draining its stdout in the background."""
    result: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            if not result:
                result.append(line.decode(errors="replace"))

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + timeout
    while not result and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    if not result or not result[0].startswith("READY"):
        raise RuntimeError(f"the world process did not start (exit status {proc.poll()})")


def _raise_interrupt(*_) -> None:
    raise KeyboardInterrupt


def run_distributed(args: argparse.Namespace, scenario: Scenario, out: Path) -> dict:
    """World + n agents (+ recorder) as child processes; returns the world's summary."""
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    resolved = out / "scenario.toml"
    resolved.write_text(to_toml(scenario))
    run_id = keys.new_run_id()
    endpoint = session.tcp_endpoint(session.free_port())
    record = not getattr(args, "no_record", True)
    realtime = getattr(args, "realtime", None)
    common = ["--run-id", run_id, "--scenario", str(resolved)]
    wire = ["--wire", getattr(args, "wire", "relay")]
    world_cmd = [*CLI, "world", *common, *wire, "--listen", endpoint, "--out", str(out)]
    world_cmd += ["--agent-timeout", str(getattr(args, "agent_timeout", 10.0))]
    if realtime:
        world_cmd += ["--realtime", str(realtime)]
    if record:
        world_cmd.append("--expect-recorder")
    if getattr(args, "quiet", False):
        world_cmd.append("--quiet")
    kids = Children()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        world = kids.start("world", world_cmd, None, stdout=subprocess.PIPE, stderr=None)
        _await_ready(world, timeout=60)
        for i, rid in enumerate(scenario.ids):
            cmd = [*CLI, "agent", *common, *wire, "--id", str(i), "--connect", endpoint]
            if realtime:
                cmd.append("--realtime")
            kids.start(f"agent {rid}", cmd, logs / f"agent-{rid}.log")
        if record:
            cmd = [*CLI, "record", *common, *wire, "--connect", endpoint, "--out", str(out)]
            for flag in ("connect_viewer", "serve_web", "spawn"):
                value = getattr(args, flag, None)
                if value:
                    cmd += [f"--{flag.replace('_', '-')}"] + ([] if value is True else [value])
            kids.start("recorder", cmd, logs / "recorder.log")
        (out / "run.json").write_text(
            json.dumps(
                {
                    "run_id": run_id,
                    "endpoint": endpoint,
                    "pids": {name: proc.pid for name, proc in kids.procs},
                    "launcher_pid": os.getpid(),
                },
                indent=2,
            )
        )
        try:
            world.wait()
        except KeyboardInterrupt:
            print("\ninterrupted: stopping the run and writing its files", file=sys.stderr)
            if world.poll() is None:
                os.killpg(world.pid, signal.SIGINT)
            world.wait(timeout=60)
        recorder = [p for name, p in kids.procs if name == "recorder"]
        if recorder:
            recorder[0].wait(timeout=60)
    finally:
        kids.stop()
        signal.signal(signal.SIGTERM, previous)
    rec = [p for name, p in kids.procs if name == "recorder"]
    if rec and rec[0].returncode != 0 and (out / "recording.rrd").exists():
        from ..recorder.recording import repair_rrd

        repair_rrd(out / "recording.rrd")  # the recorder was killed: keep what it wrote
    summary_path = out / "summary.json"
    if not summary_path.exists():
        raise RuntimeError(f"the world process wrote no summary (see {logs})")
    return json.loads(summary_path.read_text())


def run_inprocess(args: argparse.Namespace, scenario: Scenario, out: Path) -> dict:
    observers = []
    if not args.no_record:
        from ..recorder.node import InProcessRecording
        from ..recorder.recording import Recorder

        out.mkdir(parents=True, exist_ok=True)
        recorder = Recorder(
            scenario,
            out / "recording.rrd",
            connect=args.connect_viewer,
            serve_web=args.serve_web,
            spawn=args.spawn,
        )
        observers.append(InProcessRecording(recorder))
    result = inprocess.run(scenario, observers=observers, progress=not args.quiet)
    write_run(out, result.arrays, result.summary, scenario)
    return result.summary


def run_command(args: argparse.Namespace) -> int:
    from .cli import default_out, load_scenario

    scenario = load_scenario(args)
    out = args.out or default_out(scenario.name)
    warm_up()
    runner = run_inprocess if args.inprocess else run_distributed
    summary = runner(args, scenario, out)
    print(
        f"{summary['outcome']} at t = {summary['t_end']:.1f} after {summary['ticks']} ticks"
        f" ({summary['wall_s']:.1f} s); formation error {summary['formation_error']:.3f};"
        f" min clearance robot {summary['min_clearance_robot']:.4f},"
        f" obstacle {summary['min_clearance_obstacle']:.4f}"
    )
    print(f"wrote {out}/")
    if getattr(args, "plots", False):
        from .plots import plot_run

        for path in plot_run(out, scenario):
            print(f"wrote {path}")
    if summary["outcome"] != "converged":
        print(f"{summary['outcome']}: {summary['reason']}", file=sys.stderr)
    return 0 if summary["outcome"] == "converged" else 1
