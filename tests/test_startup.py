"""Startup: a start state is never lost, whatever the order in which processes come up; the world
names whom it waits for and ends a start that does not come with `agent_timeout` naming them."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from helpers import alive, load_run
from test_deploy import IDS, Procs, agent_cmd, resolved, world_cmd

from trailerflock import scenario as S
from trailerflock.protocol import codec, keys, session
from trailerflock.protocol.messages import AgentState

ROOT = Path(__file__).resolve().parents[1]


def test_a_start_state_put_before_the_world_listens_is_published_again(tmp_path):
    """The agent connects to a router that has no state subscriber yet, so a start state it puts
    now is lost. Once the world's subscriber is declared, and then its token, the agent's start
    state arrives: it publishes it after seeing the token, and again until the first Tick."""
    run_id, scenario = keys.new_run_id(), resolved(tmp_path, 1.0)
    endpoint = session.tcp_endpoint(session.free_port())
    procs = Procs(tmp_path / "logs")
    got: list[AgentState] = []
    seen = threading.Event()
    agent_up = threading.Event()

    def on_state(sample: zenoh.Sample) -> None:
        got.append(codec.decode(sample.payload.to_bytes(), expect=AgentState, run_id=run_id))
        seen.set()

    def on_agent(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            agent_up.set()

    try:
        with (
            session.open_session("router", [endpoint]) as zs,
            session.watch_liveliness(zs, keys.liveliness_key(run_id, "agent", 0), on_agent),
        ):
            cmd = agent_cmd(run_id, IDS[0], scenario, "--connect", endpoint, "--idle-timeout", "30")
            agent = procs.start("agent", cmd)
            assert agent_up.wait(60), procs.log("agent")
            time.sleep(1.0)  # the agent is fully declared and waiting; nobody has subscribed
            with session.declare_subscriber(zs, keys.state_key(run_id, 0), on_state):
                time.sleep(1.0)
                assert not got, "the agent published before the world's token was there"
                with session.declare_token(zs, keys.liveliness_key(run_id, "world")):
                    assert seen.wait(10), "the start state never came"
                    time.sleep(1.0)  # still no Tick: it keeps coming
            assert agent.poll() is None
    finally:
        procs.kill()
    assert {(m.agent, m.tick) for m in got} == {(0, 0)}
    assert len(got) >= 2, "the start state was not repeated while no Tick came"
    assert (got[0].state == S.load(scenario).start_state()[0]).all()


def test_a_start_that_does_not_come_ends_as_agent_timeout_naming_the_robots(tmp_path):
    """Five of the six agents start; the world waits, says for whom (world.log), and its
    startup timeout ends the run as agent_timeout naming A3, before any agent gives up."""
    run_id, scenario = keys.new_run_id(), resolved(tmp_path, 1.0)
    endpoint = session.tcp_endpoint(session.free_port())
    out = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    others = [rid for rid in IDS if rid != "A3"]
    try:
        w = procs.start("world", world_cmd(run_id, scenario, out, "--listen", endpoint,
                                           "--startup-timeout", "8"))  # fmt: skip
        agents = [procs.start(f"agent-{rid}", agent_cmd(run_id, rid, scenario, "--connect",
                                                        endpoint, "--idle-timeout", "30"))
                  for rid in others]  # fmt: skip
        assert w.wait(timeout=60) == 1
        for a in agents:
            a.wait(timeout=30)
    finally:
        procs.kill()
    _, summary = load_run(out)
    assert summary["outcome"] == "agent_timeout", summary["reason"]
    assert summary["reason"] == "no state for start from A3 within 8 s"
    log = (out / "logs" / "world.log").read_text()
    assert "waiting for start states from A3 (" in log, log
    assert "ended: agent_timeout" in log, log
    for rid in others:
        text = procs.log(f"agent-{rid}")
        assert "the world ended the run: agent_timeout" in text, text
    assert not any(alive(p.pid) for p in procs.procs.values())


def test_startup_stress_every_order_starts(tmp_path):
    """16 short runs of benchmarks/startup.py under a busy loop per core: relay and p2p, with and
    without the recorder, none / the world / an agent / the recorder started 0.5-3 s late; every
    one starts, ends at t_max with every tick recorded, and leaves no process."""
    report = tmp_path / "startup.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "startup.py"), "--runs", "16", "--busy",
           "2", "--seed", "3", "--out", str(tmp_path / "runs"), "--json", str(report)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    trials = json.loads(report.read_text())
    assert len(trials) == 16 and all(not t["error"] for t in trials)
    assert {t["late"].split()[0] for t in trials} == {"none", "world", "agent", "recorder"}
    assert {(t["wire"], t["record"]) for t in trials} == {
        (w, r) for w in ("relay", "p2p") for r in (True, False)
    }
    assert all(t["outcome"] == "t_max" and t["ticks"] == 5 for t in trials)
    assert all(t["recorded_to"] == 5 for t in trials if t["record"])


@pytest.mark.parametrize("wire", ["relay", "p2p"])
def test_world_log_is_written_for_every_run(tmp_path, wire):
    """A run started with its output discarded still says why it ended: logs/world.log."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "trailerflock.experiment.cli", "run", "line", "--t-max", "1",
           "--no-record", "--quiet", "--wire", wire, "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stderr  # t_max is not converged
    log = (out / "logs" / "world.log").read_text()
    for line in (f"line, 6 agents, {wire} wire, lockstep", "listening on tcp/127.0.0.1:",
                 "tick 0 announced", "ended: t_max at tick 10", "wrote the run's files: t_max"):
        assert line in log, (line, log)  # fmt: skip
