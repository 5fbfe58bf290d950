"""The wire as a contract (docs/wire.md): programs written from that page alone
(tests/wire_programs/, zenoh + msgpack + numpy, no trailerflock import) join real distributed
runs. A listener decodes every row bit for bit; an external agent drives robot A3 with a law of
its own and the run takes its states as A3's rows."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Launch, alive, descendants, load_run
from pace import within

from trailerflock import scenario as S
from trailerflock.protocol import codec, keys, session
from trailerflock.protocol.messages import SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = ROOT / "tests" / "wire_programs"
WIRE_DOC = ROOT / "docs" / "wire.md"

# Runs a wire program with `import trailerflock` made impossible, and fails it (exit 97) if any
# module of this repository outside tests/wire_programs was loaded all the same.
GUARD = r"""
import runpy, sys
from pathlib import Path

class NoTrailerflock:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "trailerflock":
            raise ModuleNotFoundError(f"a wire program may not import {name}", name=name)
        return None

sys.meta_path.insert(0, NoTrailerflock())
root, programs = Path(sys.argv[1]), Path(sys.argv[2]).parent
sys.argv = sys.argv[2:]
code = 0
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as exc:
    code = exc.code
ours = []
installed = {Path(p).resolve() for p in (sys.prefix, sys.base_prefix)}  # a venv inside the tree
for name, mod in list(sys.modules.items()):
    file = getattr(mod, "__file__", None)
    if not file:
        continue
    where = Path(file).resolve()
    if where.is_relative_to(root) and not where.is_relative_to(programs):
        if not any(where.is_relative_to(p) for p in installed):
            if "site-packages" not in where.parts:
                ours.append(name)
if ours or any(m.partition(".")[0] == "trailerflock" for m in sys.modules):
    print(f"wire program loaded trailerflock code: {sorted(ours)}", file=sys.stderr)
    code = 97
sys.exit(code)
"""


def program(path: Path, *args: str) -> list[str]:
    """The command line that runs the wire program `path` under GUARD (isolated mode)."""
    return [sys.executable, "-I", "-c", GUARD, str(ROOT), str(path), *map(str, args)]


class Processes:
    """Child processes of one test, each in its own session; `kill()` ends every one of them
    and everything they started (seen while they ran), even when the test failed."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.seen: set[int] = set()

    def start(self, name: str, cmd: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
        self.procs[name] = proc
        self.seen.add(proc.pid)
        return proc

    def snapshot(self) -> None:
        for proc in self.procs.values():
            self.seen.update(descendants(proc.pid))

    def wait(self, name: str, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        proc = self.procs[name]
        while proc.poll() is None and time.monotonic() < deadline:
            self.snapshot()
            time.sleep(0.05)
        return proc.wait(timeout=max(0.0, deadline - time.monotonic()))

    def leftovers(self) -> list[int]:
        self.snapshot()
        return sorted(pid for pid in self.seen if alive(pid))

    def kill(self) -> None:
        self.snapshot()
        for pid in self.seen:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
        for proc in self.procs.values():
            with contextlib.suppress(Exception):
                proc.wait(timeout=10)


def wait_for(path: Path, procs: Processes, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        procs.snapshot()
        failed = [n for n, p in procs.procs.items() if p.poll() not in (None, 0)]
        assert not failed and time.monotonic() < deadline, f"no {path.name}; failed: {failed}"
        time.sleep(0.02)


def test_the_guard_keeps_trailerflock_out(tmp_path):
    """A program that imports trailerflock fails under the guard; one that imports only zenoh,
    msgpack and numpy runs (so the conformance tests below prove what they claim)."""
    bad, good = tmp_path / "bad.py", tmp_path / "good.py"
    bad.write_text("import trailerflock.protocol\n")
    good.write_text("import sys, msgpack, numpy, zenoh\nsys.exit(int(sys.argv[1]))\n")
    out = subprocess.run(program(bad), capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "may not import trailerflock" in out.stderr, out.stderr
    out = subprocess.run(program(good, "5"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 5, out.stderr


def test_docs_name_every_key_reason_and_the_schema():
    """docs/wire.md keeps up with protocol/: every key expression, drop reason, the schema."""
    text = WIRE_DOC.read_text()
    prefix = keys.run_prefix("R")
    every = (
        keys.tick_key("R"), keys.state_key("R", 0), keys.stop_key("R"), keys.obstacles_key("R"),
        keys.liveliness_key("R", "world"), keys.liveliness_key("R", "agent", 0),
        keys.liveliness_key("R", "recorder"),
    )  # fmt: skip
    for key in every:
        suffix = key.removeprefix(prefix).replace("/0", "/<i>")
        assert f"`P{suffix}`" in text, suffix
    for reason in codec.REASONS:
        assert f"| `{reason}` |" in text, reason
    assert f"`{SCHEMA_VERSION}` (`protocol/messages.SCHEMA_VERSION`)" in text


# ---------------------------------------------------------------- the listener

# The launcher's `wrap` hook holds agent A1 back until the listener is subscribed (at most
# 30 s), so that it sees the run from its start states on, however slow the machine.
LAUNCH = r"""
import sys
from pathlib import Path
from trailerflock import scenario as S
from trailerflock.experiment.launcher import run_distributed
from trailerflock.experiment.options import RunOptions

out, flag, t_max = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
GATE = 'i=0; while [ ! -e "$0" ] && [ $i -lt 1500 ]; do sleep 0.02; i=$((i+1)); done; exec "$@"'

def wrap(name, cmd):
    return ["sh", "-c", GATE, flag, *cmd] if name == "agent A1" else cmd

sc = S.load("arrowhead").with_time(t_max=t_max)
summary = run_distributed(sc, RunOptions(record=False, progress=False), out, wrap=wrap)
print(summary["outcome"])
"""


def check_rows(got, out: Path, *, in_order: bool = True) -> None:
    """The listener's rows are trajectory.npz's, every tick 0..T exactly once (in arrival
    order too, with zenoh-ext), with the Stop, the obstacles and no drop."""
    arrays, summary = load_run(out)
    T = summary["ticks"]
    assert summary["outcome"] == "t_max" and T == 200, summary["reason"]
    assert str(got["outcome"]) == "t_max" and int(got["stop_tick"]) == T
    assert int(got["announced"]) == T - 1  # Ticks 0..199; row 200 ends the run
    ticks = got["ticks"]
    assert ticks.tolist() == list(range(T + 1)), ticks
    received = got["received"].tolist()
    if in_order:
        assert received == list(range(T + 1)), received
    else:
        assert sorted(set(received)) == list(range(T + 1))
    assert got["state"].tobytes() == arrays["state"].tobytes()
    assert got["pose"].tobytes() == arrays["state"][..., :4].tobytes()
    assert got["t"].tobytes() == arrays["t"].tobytes()
    # a row's sigma is the one applied over the period that ended at it (zeros at tick 0)
    assert got["sigma"][1:].tobytes() == arrays["sigma"][:-1].tobytes()
    assert not got["sigma"][0].any()
    assert np.array_equal(got["peer_age"], arrays["peer_age"])
    sc = S.load(str(out / "scenario.toml"))
    want = [(o.x, o.y, o.radius) for o in sc.obstacles]
    assert got["obstacles"].tolist() == [list(o) for o in want]
    assert json.loads(str(got["drops"])) == {} and int(got["misses"]) == 0


def listen(tmp_path: Path, out: Path, procs: Processes, name: str, *extra) -> list[str]:
    """The listener's command line, writing tmp_path/<name>.npz."""
    return program(PROGRAMS / "listener.py", out / "run.json", "--out", tmp_path / f"{name}.npz",
                   "--timeout", "60", *extra)  # fmt: skip


@pytest.mark.parametrize("mode", ["zenoh-ext", "plain"])
def test_a_listener_from_tick_0_gets_every_row_bit_for_bit(tmp_path, mode):
    out, flag = tmp_path / "run", tmp_path / "listening"
    extra = ["--plain"] if mode == "plain" else []
    procs = Processes()
    try:
        procs.start("launcher", [sys.executable, "-c", LAUNCH, str(out), str(flag), "20"],
                    tmp_path / "launcher.log")  # fmt: skip
        wait_for(out / "run.json", procs)
        cmd = listen(tmp_path, out, procs, "rows", "--ready-file", flag, *extra)
        procs.start("listener", cmd, tmp_path / "listener.log")
        assert procs.wait("launcher", 120) == 0, (tmp_path / "launcher.log").read_text()
        rc = procs.wait("listener", 30)  # it exits on the Stop, with every row
        log = (tmp_path / "listener.log").read_text()
        assert rc == 0, log
        assert not procs.leftovers(), "child processes left behind"
    finally:
        procs.kill()
    check_rows(np.load(tmp_path / "rows.npz"), out, in_order=mode == "zenoh-ext")


def test_a_listener_that_joins_at_tick_150_gets_the_whole_run(tmp_path):
    """An external A3 holds Tick 150 until the listener is subscribed: the listener gets rows
    0..150 from the world's history, then the rest live, each once and in order."""
    out, states = tmp_path / "run", tmp_path / "a3.npz"
    paused, resume, ready = tmp_path / "paused", tmp_path / "resume", tmp_path / "ready"
    run = Launch(["line", "--t-max", "20", "--no-record", "--external", "A3",
                  "--agent-timeout", "60"], out)  # fmt: skip
    procs = Processes()
    try:
        run.info()
        joined = (out / "scenario.toml").read_bytes()  # there before run.json, and final
        ext = program(PROGRAMS / "external_agent.py", out / "run.json", "--robot", "A3",
                      "--log", states, "--pause-at", "150", "--paused-file", paused,
                      "--resume-file", resume)  # fmt: skip
        procs.start("external", ext, tmp_path / "external.log")
        wait_for(paused, procs, timeout=120)
        procs.start("listener", listen(tmp_path, out, procs, "rows", "--ready-file", ready),
                    tmp_path / "listener.log")  # fmt: skip
        wait_for(ready, procs)
        time.sleep(0.5)  # the history's query is on its way; the run must not wait for it
        resume.touch()
        rc, _, err = run.wait(timeout=120)
        assert procs.wait("external", 15) == 0, (tmp_path / "external.log").read_text()
        assert procs.wait("listener", 30) == 0, (tmp_path / "listener.log").read_text()
        assert not run.leftovers() and not procs.leftovers(), "child processes left behind"
    finally:
        procs.kill()
        run.cleanup()
    check_rows(np.load(tmp_path / "rows.npz"), out)
    assert (out / "scenario.toml").read_bytes() == joined


def test_listeners_after_the_stop_get_the_whole_run_while_the_world_lingers(tmp_path):
    out = tmp_path / "run"
    run = Launch(["line", "--t-max", "20", "--no-record", "--linger", "60"], out)
    procs = Processes()
    try:
        run.info()
        wait_for(out / "summary.json", procs, timeout=120)
        assert run.proc.poll() is None  # the world still serves
        for mode in ("zenoh-ext", "plain"):
            extra = ["--plain"] if mode == "plain" else []
            procs.start(mode, listen(tmp_path, out, procs, mode, *extra), tmp_path / f"{mode}.log")
            assert procs.wait(mode, 30) == 0, (tmp_path / f"{mode}.log").read_text()
            check_rows(np.load(tmp_path / f"{mode}.npz"), out)
        t0 = time.monotonic()
        run.proc.send_signal(signal.SIGTERM)  # stops lingering at once; the files stay as they are
        rc, _, err = run.wait(timeout=30)
        assert time.monotonic() - t0 < within(15), err
        assert not run.leftovers() and not procs.leftovers(), "child processes left behind"
    finally:
        procs.kill()
        run.cleanup()
    assert load_run(out)[1]["outcome"] == "t_max"


# ---------------------------------------------------------------- the external agent


def check_external(out: Path, states: Path, log: str, me: int) -> None:
    """The run reached an ending of its own (not a timeout or a lost agent), robot `me`'s rows
    are exactly the states the external program published (`states`), and it ended on the
    Stop."""
    arrays, summary = load_run(out)
    assert summary["outcome"] not in ("agent_timeout", "agent_lost", "interrupted"), summary
    assert re.search(rf"the world ended the run: {summary['outcome']} at tick", log), log
    got = np.load(states)
    K = summary["ticks"]
    assert K > 0 and got["ticks"].tolist() == list(range(K + 1))
    assert arrays["state"][:, me].tobytes() == got["state"].tobytes()
    assert arrays["sigma"][:-1, me].tobytes() == got["sigma"][1:].tobytes()
    assert summary["dropped_messages"] == {}
    # its own law drove it: sigma = -K (v, omega1, omega2) damped it, unlike its LbCS twin
    assert abs(got["state"][-1, 4]) < 0.1 * abs(got["state"][0, 4])
    assert np.array_equal(got["sigma"][1:], -0.2 * got["state"][:-1, 4:7])


def test_an_external_agent_takes_a_robots_place(tmp_path):
    """`trailerflock run arrowhead --external A3`: the program joins from run.json's entry;
    every other process is gone afterwards."""
    out, states = tmp_path / "run", tmp_path / "a3.npz"
    run = Launch(["arrowhead", "--t-max", "20", "--no-record", "--external", "A3",
                  "--agent-timeout", "30"], out)  # fmt: skip
    procs = Processes()
    try:
        info = run.info()
        assert "agent A3" not in info["pids"] and info["external"]["A3"]["index"] == 2
        ext = program(PROGRAMS / "external_agent.py", out / "run.json", "--robot", "A3",
                      "--log", states)  # fmt: skip
        procs.start("external", ext, tmp_path / "external.log")
        rc, _, err = run.wait(timeout=120)
        assert procs.wait("external", 15) == 0, (tmp_path / "external.log").read_text()
        assert not run.leftovers() and not procs.leftovers(), "child processes left behind"
    finally:
        procs.kill()
        run.cleanup()
    assert "external robot A3 (index 2): join run" in err
    check_external(out, states, (tmp_path / "external.log").read_text(), 2)


def join_entry(sc: S.Scenario, index: int, run_id: str, endpoint: str, scenario: Path) -> dict:
    """The join information of robot `index` (run.json's `external` entry, written here)."""
    return {
        "index": index, "endpoint": endpoint, "run_id": run_id, "wire": "relay", "n": sc.n,
        "H": sc.H, "dt": sc.dt, "start": sc.start_state()[index].tolist(),
        "scenario": str(scenario),
    }  # fmt: skip


def test_an_external_agent_joins_a_world_started_by_hand(tmp_path):
    """World and five agents started by hand (`python -m trailerflock.world.node`, `...agents.node`
    as on several hosts, deploy/README.md), A3 the external program given only the entry's
    essentials: the keys it derives from docs/wire.md."""
    sc = S.load("arrowhead").with_time(t_max=20)
    me = sc.ids.index("A3")
    scenario, out, states = tmp_path / "scenario.toml", tmp_path / "run", tmp_path / "a3.npz"
    scenario.write_text(sc.to_toml())
    run_id, endpoint = keys.new_run_id(), session.tcp_endpoint(session.free_port())
    (tmp_path / "join.json").write_text(
        json.dumps(join_entry(sc, me, run_id, endpoint, scenario))
    )
    common = ["--run-id", run_id, "--scenario", str(scenario)]
    procs = Processes()
    try:
        # the program first: it retries the endpoint until the world listens
        ext = program(PROGRAMS / "external_agent.py", tmp_path / "join.json", "--log", states)
        procs.start("external", ext, tmp_path / "external.log")
        procs.start("world", [sys.executable, "-m", "trailerflock.world.node", *common,
                              "--listen", endpoint, "--out", str(out), "--agent-timeout", "30",
                              "--quiet"], tmp_path / "world.log")  # fmt: skip
        for i in range(sc.n):
            if i != me:
                cmd = [sys.executable, "-m", "trailerflock.agents.node", *common,
                       "--index", str(i), "--connect", endpoint]  # fmt: skip
                procs.start(f"agent {sc.ids[i]}", cmd, tmp_path / f"agent-{sc.ids[i]}.log")
        rc = procs.wait("world", 120)
        assert procs.wait("external", 15) == 0, (tmp_path / "external.log").read_text()
        for name in procs.procs:
            procs.wait(name, 15)
        assert not procs.leftovers(), "child processes left behind"
    finally:
        procs.kill()
    check_external(out, states, (tmp_path / "external.log").read_text(), me)
    _, summary = load_run(out)
    assert rc == (0 if summary["outcome"] == "converged" else 1)
