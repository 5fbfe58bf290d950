"""Running a scenario: in this process, or as world + agents + recorder child processes.

`run_distributed(scenario, options)` and `run_inprocess(scenario, options)` take a Scenario and
experiment/options.RunOptions, write the run folder and return the summary. Live viewers
(recorder/live.Viewers: the web viewer, a native viewer, a viewer to connect to) are opened by
this process in both modes, before the run starts, so their addresses and problems are on the
terminal at once and the web viewer can outlive the run (the caller closes it). The distributed
launcher picks a fresh run id and a free loopback port, starts the world (a Zenoh
router on that port), then one agent process per robot and the recorder (Zenoh clients), shows
the world's progress line, and forwards Ctrl-C to the world so that it ends the run and writes
its files. Whatever happens, no child process outlives the launcher.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..protocol import keys, lifecycle, session
from ..protocol.messages import SCHEMA_VERSION
from ..scenario import Scenario, to_toml
from ..world.trajectory import atomic_write, write_run
from . import inprocess, recover
from .acl import acl_files
from .options import RunOptions

if TYPE_CHECKING:
    from ..agents.controllers import Controller
    from ..recorder.live import Viewers

NODE = [sys.executable, "-m"]  # each child runs its role's module: python -m trailerflock.ROLE.node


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


def _child_commands(
    scenario: Scenario,
    options: RunOptions,
    run_id: str,
    endpoint: str,
    resolved: Path,
    out: Path,
    viewer_urls: Sequence[str] = (),
) -> tuple[list[str], list[list[str]], list[str] | None]:
    """The command lines of the world, the agents and (if recording) the recorder, which
    streams to `viewer_urls` (the live viewers this process opened)."""
    common = ["--run-id", run_id, "--scenario", str(resolved), "--wire", options.wire]
    common += ["--parent-pid", str(os.getpid())]  # children end the run if the launcher dies
    acl = acl_files(options.acl, scenario.ids) if options.acl is not None else None

    def config(path: Path | None) -> list[str]:
        return [] if path is None else ["--zenoh-config", str(path)]

    world = [*NODE, "trailerflock.world.node", *common, "--listen", endpoint, "--out", str(out)]
    world += config(acl and acl.router)
    world += ["--agent-timeout", repr(options.agent_timeout)]
    if options.realtime:
        world += ["--realtime", repr(options.realtime)]
    if options.record:
        world.append("--expect-recorder")
    if options.ros2:
        world.append("--expect-bridge")
    if not options.progress:
        world.append("--quiet")
    if options.linger:
        world += ["--linger", repr(options.linger)]
    if options.external:  # the outside programs join within the agent timeout
        world += ["--startup-timeout", repr(options.agent_timeout)]
    agent = [*NODE, "trailerflock.agents.node", *common, "--connect", endpoint]
    agents = [[*agent, "--index", str(i)] + (["--realtime"] if options.realtime else [])
              + config(acl and acl.agents[i]) for i in range(scenario.n)]  # fmt: skip
    recorder = None
    if options.record:
        recorder = [*NODE, "trailerflock.recorder.node", *common, "--connect", endpoint]
        recorder += ["--out", str(out), *config(acl and acl.recorder)]
        for url in viewer_urls:
            recorder += ["--connect-viewer", url]
    return world, agents, recorder


Wrap = Callable[[str, list[str]], list[str]]  # (child's name, command line) -> command line


def run_distributed(
    scenario: Scenario,
    options: RunOptions,
    out: Path | None = None,
    viewers: Viewers | None = None,
    wrap: Wrap | None = None,
) -> dict:
    """Run `scenario` as world + one agent process per robot (+ the recorder) over Zenoh.

    The run folder is `out`, else `options.out`, else runs/NAME-TIMESTAMP; it receives
    scenario.toml, run.json (run id, endpoint, PIDs, the web viewer's address), progress.json,
    logs/ (one per process, world.log included), trajectory.npz, summary.json and (if
    `options.record`) recording.rrd. `viewers` are started here (the recorder streams to them)
    and left open. Returns the world's summary (the dict of summary.json). Ctrl-C (or SIGTERM)
    ends the run as `interrupted`, files written. `wrap(name, cmd)` may rewrite a child's command
    line ("world", "agent A3", "recorder"; e.g. to start it late or under a profiler); it must
    exec the command in the same process, so that the PIDs in run.json stay those of the
    children.
    """
    wrap = wrap or (lambda _name, cmd: cmd)
    out = Path(out or options.out or _default_out(scenario.name))
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    resolved = out / "scenario.toml"
    resolved.write_text(to_toml(scenario))
    run_id = keys.new_run_id()
    endpoint = session.tcp_endpoint(session.free_port())
    kids = Children()
    previous, interrupted = lifecycle.current_handlers(), None
    try:
        lifecycle.interrupt_once()  # SIGINT too, even if inherited as ignored
        urls = viewers.start(run_id, out / "recording.rrd") if viewers and options.record else []
        world_cmd, agent_cmds, recorder_cmd = _child_commands(
            scenario, options, run_id, endpoint, resolved, out, urls
        )
        world_cmd = wrap("world", world_cmd)
        world = kids.start("world", world_cmd, None, stdout=subprocess.PIPE, stderr=None)
        # the others start at once (their imports overlap the world's; as clients they retry the
        # endpoint until the world listens), and the world's READY is awaited afterwards
        for rid, cmd in zip(scenario.ids, agent_cmds, strict=True):
            if rid not in options.external:
                kids.start(f"agent {rid}", wrap(f"agent {rid}", cmd), logs / f"agent-{rid}.log")
        if recorder_cmd:
            kids.start("recorder", wrap("recorder", recorder_cmd), logs / "recorder.log")
        _await_ready(world, timeout=60)
        info = {"run_id": run_id, "endpoint": endpoint, "launcher_pid": os.getpid(),
                "pids": {name: proc.pid for name, proc in kids.procs},
                "wire": options.wire, "realtime": options.realtime or 0.0, "n": scenario.n,
                "robots": scenario.ids, "H": scenario.H, "dt": scenario.dt}  # fmt: skip
        if viewers is not None and viewers.web is not None:
            info["web_viewer"] = viewers.web.url
        if options.external:
            info["external"] = external_info(scenario, options, run_id, endpoint, resolved)
        if options.ros2:
            info["ros2"] = ros2_info(options, run_id)
        text = json.dumps(info, indent=2)  # whole or absent for a program that polls for it
        atomic_write(out / "run.json", lambda tmp: tmp.write_text(text))
        if options.ros2:  # it joins from run.json; the world waits for it before tick 0
            bridge = wrap("ros2 bridge", bridge_command(options, out / "run.json"))
            kids.start("ros2 bridge", bridge, logs / "ros2-bridge.log")
            info["pids"]["ros2 bridge"] = kids.procs[-1][1].pid  # run.json again, with its PID
            text = json.dumps(info, indent=2)
            atomic_write(out / "run.json", lambda tmp: tmp.write_text(text))
        for rid, join in info.get("external", {}).items():
            line = join_line(rid, join, out / "run.json")
            if options.ros2:
                ns = info["ros2"]["namespace"]
                line = (f"external robot {rid} is played by the ROS 2 bridge: a ROS 2 node answers"
                        f" {ns}/{rid}/view on {ns}/{rid}/answer (docs/ros2.md); waiting"
                        f" {join['agent_timeout']:g} s")  # fmt: skip
            print(line, file=sys.stderr, flush=True)
        try:
            world.wait()
        except KeyboardInterrupt:
            print("\ninterrupted: stopping the run and writing its files", file=sys.stderr)
            if world.poll() is None:
                os.killpg(world.pid, signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):  # stopped below
                world.wait(timeout=60)
        for name, proc in kids.procs:  # (a world that died wrote nothing: stop the rest now)
            if name == "recorder" and (out / "summary.json").exists():
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=60)
    except KeyboardInterrupt:
        interrupted = "interrupted while the run was starting"
        print(f"\n{interrupted}: stopping it", file=sys.stderr)
    finally:
        kids.stop()
        lifecycle.restore_handlers(previous)
    rec = [p for name, p in kids.procs if name == "recorder"]
    try:  # the world's files, or recovered from its journal (outcome world_lost)
        killed = bool(rec and rec[0].returncode != 0)
        return recover.finish_run(out, recorder_killed=killed, interrupted=interrupted)
    except recover.RecoverError as exc:
        raise RuntimeError(f"the run left no files: {exc} (see {logs})") from exc


def ros2_info(options: RunOptions, run_id: str) -> dict:
    """run.json's `ros2`: the bridge's namespace and node name, the robots it plays."""
    from ..ros2 import topics

    ns = options.ros2_namespace or topics.namespace(run_id)
    return {"namespace": ns, "node": topics.node_name(run_id), "play": list(options.external)}


def bridge_command(options: RunOptions, run_json: Path) -> list[str]:
    """The ROS 2 bridge's command line: it plays every external robot for ROS 2 nodes."""
    cmd = [*NODE, "trailerflock.ros2.bridge", str(run_json), "--parent-pid", str(os.getpid())]
    for rid in options.external:
        cmd += ["--play", rid]
    if options.ros2_namespace:
        cmd += ["--namespace", options.ros2_namespace]
    if options.ros2_wait:
        cmd += ["--wait-subscribers", str(options.ros2_wait)]
    return cmd


def external_info(
    scenario: Scenario, options: RunOptions, run_id: str, endpoint: str, resolved: Path
) -> dict[str, dict]:
    """What a program that is not trailerflock needs to take each external robot's place
    (docs/wire.md "Joining a run"), by robot id: run.json's `external`."""
    acl = acl_files(options.acl, scenario.ids) if options.acl is not None else None
    start = scenario.start_state()
    out = {}
    for rid in options.external:
        i = scenario.ids.index(rid)
        out[rid] = {
            "robot": rid,
            "index": i,
            "n": scenario.n,
            "run_id": run_id,
            "endpoint": endpoint,
            "wire": options.wire,
            "schema": SCHEMA_VERSION,
            "H": scenario.H,
            "dt": scenario.dt,
            "agent_timeout": options.agent_timeout,
            "start": start[i].tolist(),
            "scenario": str(resolved.resolve()),
            "zenoh_config": str(acl.agents[i]) if acl is not None else None,
            "keys": {
                "tick": keys.tick_key(run_id),
                "stop": keys.stop_key(run_id),
                "state": keys.state_key(run_id, i),
                "states": keys.states_wildcard(run_id),
                "token": keys.liveliness_key(run_id, "agent", i),
                "world_token": keys.liveliness_key(run_id, "world"),
            },
        }
    return out


def join_line(rid: str, join: dict, run_json: Path) -> str:
    """The line that tells the user where an external robot joins."""
    return (
        f"external robot {rid} (index {join['index']}): join run {join['run_id']} at"
        f" {join['endpoint']} ({join['wire']} wire), publish on {join['keys']['state']};"
        f" waiting {join['agent_timeout']:g} s; details in {run_json} under external.{rid}"
    )


def _default_out(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def run_inprocess(
    scenario: Scenario,
    options: RunOptions,
    out: Path | None = None,
    viewers: Viewers | None = None,
    controllers: Mapping[int, Controller] | None = None,
    *,
    fast: bool = True,
    shortcut: bool = True,
) -> dict:
    """Run `scenario` in this process (`inprocess.run`), recording if `options.record` (and
    streaming to `viewers`, started here and left open); writes trajectory.npz, summary.json,
    scenario.toml (and recording.rrd) into the run folder (`out`, else `options.out`, else
    runs/NAME-TIMESTAMP) and returns the summary. The recorder is a chunked observer, so a run
    that qualifies takes the fast path, recording included (the same files); `fast=False`
    never takes the fast path, `shortcut=False` not the shortcut either (`inprocess.run`'s)."""
    out = Path(out or options.out or _default_out(scenario.name))
    observers = []
    if options.record:
        from ..recorder.node import InProcessRecording
        from ..recorder.recording import Recorder

        out.mkdir(parents=True, exist_ok=True)
        recording_id, rrd = uuid.uuid4().hex, out / "recording.rrd"
        urls = viewers.start(recording_id, rrd) if viewers else []
        recorder = Recorder(scenario, rrd, connect=urls, recording_id=recording_id)
        observers.append(InProcessRecording(recorder))
    result = inprocess.run(
        scenario, observers=observers, progress=options.progress, controllers=controllers,
        fast=fast, shortcut=shortcut,
    )
    summary = with_path(result.summary, result.path)
    write_run(out, result.arrays, summary, scenario)
    return summary


def with_path(summary: dict, path: str) -> dict:
    """An in-process run's summary with `path` (which implementation ran: "fast", "shortcut",
    "agents") placed right after `mode`."""
    out = {}
    for key, value in summary.items():
        out[key] = value
        if key == "mode":
            out["path"] = path
    out.setdefault("path", path)
    return out
