"""Agents as processes over Zenoh: bitwise equality with in-process runs, delay, faults, garbage."""

from __future__ import annotations

import os
import signal
import time

import msgpack
import numpy as np
import pytest
from helpers import Launch, builtin_dict, load_run

from trailerflock import scenario as S
from trailerflock.experiment import fastpath, inprocess
from trailerflock.protocol import codec, keys, session
from trailerflock.protocol.messages import AgentState, Tick


def inprocess_state(name: str, **overrides) -> np.ndarray:
    return inprocess.run(S.load(name).with_overrides(**overrides)).arrays["state"]


def distributed(tmp_path, name: str, *extra: str, timeout: float = 300.0):
    out = tmp_path / f"{name}-{len(list(tmp_path.iterdir()))}"
    run = Launch([name, "--no-record", *extra], out)
    rc, _, err = run.wait(timeout=timeout)
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    return rc, arrays, summary, err


def test_zero_delay_predict_equals_inprocess_bitwise(tmp_path):
    rc, arrays, summary, err = distributed(tmp_path, "arrowhead", "--t-max", "30")
    assert summary["outcome"] == "t_max" and rc == 1, err
    ref = inprocess.run(S.load("arrowhead").with_overrides(t_max=30.0)).arrays
    assert arrays["state"].shape == (301, 6, 7)
    for key in ("state", "sigma", "lyapunov", "t"):
        assert np.array_equal(arrays[key], ref[key]), key
    assert summary["mode"] == "distributed" and summary["dropped_messages"] == {}


def test_other_builtin_equals_inprocess_bitwise(tmp_path):
    name = next(n for n in S.builtin_names() if n != "arrowhead")
    _, arrays, _, _ = distributed(tmp_path, name, "--t-max", "20")
    assert np.array_equal(arrays["state"], inprocess_state(name, t_max=20.0))


def test_delay_is_repeatable_and_matters(tmp_path):
    args = ("--t-max", "20", "--delay", "0.3", "--jitter", "0.1", "--drop", "0.1", "--seed", "3")
    _, a, sa, _ = distributed(tmp_path, "arrowhead", *args)
    _, b, _, _ = distributed(tmp_path, "arrowhead", *args)
    assert np.array_equal(a["state"], b["state"])
    zero = inprocess_state("arrowhead", t_max=20.0)
    assert not np.array_equal(a["state"], zero)
    twin = inprocess_state("arrowhead", t_max=20.0, delay=0.3, jitter=0.1, drop=0.1, seed=3)
    assert np.array_equal(a["state"], twin)
    assert sa["delay"] == 0.3 and sa["peer_age_ticks"]["max"] >= 3


def test_two_runs_at_once_do_not_see_each_other(tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    runs = [
        Launch(["arrowhead", "--no-record", "--t-max", "15"], outs[0]),
        Launch(["arrowhead", "--no-record", "--t-max", "15", "--delay", "0.2"], outs[1]),
    ]
    try:
        results = [r.wait(timeout=300) for r in runs]
    finally:
        for r in runs:
            r.cleanup()
    for r in runs:
        assert not r.leftovers()
    assert all(rc == 1 for rc, _, _ in results), results
    a, _ = load_run(outs[0])
    b, _ = load_run(outs[1])
    assert np.array_equal(a["state"], inprocess_state("arrowhead", t_max=15.0))
    assert np.array_equal(b["state"], inprocess_state("arrowhead", t_max=15.0, delay=0.2))


def test_sigkill_of_an_agent_is_agent_lost(tmp_path):
    out = tmp_path / "kill"
    run = Launch(["arrowhead", "--no-record", "--t-max", "500"], out)
    try:
        info = run.info()
        run.wait_tick(40)
        killed_at = time.time()
        os.kill(info["pids"]["agent A3"], signal.SIGKILL)
        rc, _, err = run.wait(timeout=60)
    finally:
        run.cleanup()
    assert rc != 0
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    assert summary["outcome"] == "agent_lost"
    assert "A3" in summary["reason"]
    assert summary["ended_at_unix"] - killed_at < 2.0
    K = arrays["t"].shape[0]
    assert K - 1 == summary["ticks"] >= 40
    assert np.all(np.isfinite(arrays["state"]))
    ref = inprocess_state("arrowhead", t_max=(K - 1) * 0.1)
    assert np.array_equal(arrays["state"], ref)


def test_sigstop_of_an_agent_times_out(tmp_path):
    out = tmp_path / "stop"
    run = Launch(["arrowhead", "--no-record", "--t-max", "500", "--agent-timeout", "2"], out)
    try:
        info = run.info()
        run.wait_tick(20)
        os.kill(info["pids"]["agent A5"], signal.SIGSTOP)
        rc, _, err = run.wait(timeout=60)
    finally:
        run.cleanup()
    assert rc != 0
    assert not run.leftovers()
    _, summary = load_run(out)
    assert summary["outcome"] == "agent_timeout"
    assert "from A5 within 2 s" in summary["reason"]


def test_garbage_on_the_wire_is_dropped_and_counted(tmp_path):
    out = tmp_path / "garbage"
    run = Launch(["arrowhead", "--no-record", "--t-max", "900"], out)  # outlasts the puts
    try:
        info = run.info()
        rid = info["run_id"]
        zs = session.open_session("client", connect=[info["endpoint"]])
        try:
            run.wait_tick(5)
            # a new session sends a put only once it knows a matching subscriber (writer-side
            # filtering): wait until it has learned of the world's, or the first puts are lost
            probe = zs.declare_publisher(keys.state_key(rid, 2))
            deadline = time.monotonic() + 30
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            assert probe.matching_status.matching, "the world's subscriber never became known"
            good = AgentState(rid, 1, 99999, 0.0, (0.0,) * 7, (0.0,) * 3, (0,) * 6)
            wrong_version = msgpack.packb({**msgpack.unpackb(codec.encode(good)), "schema": 99})
            unknown = codec.encode(AgentState(rid, 9, 10, 1.0, (0.0,) * 7, (0.0,) * 3, (0,) * 6))
            for _ in range(3):
                zs.put(keys.state_key(rid, 2), b"\x00garbage\xff")
                zs.put(keys.state_key(rid, 1), wrong_version)
                zs.put(keys.state_key(rid, 9), unknown)
                zs.put(keys.tick_key(rid), b"not a tick")
                zs.put(keys.tick_key(rid), codec.encode(Tick("someone-else", 3, 0.3)))
                time.sleep(0.05)
        finally:
            zs.close()
        rc, _, err = run.wait(timeout=300)
    finally:
        run.cleanup()
    assert not run.leftovers()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", err
    assert np.array_equal(arrays["state"], inprocess_state("arrowhead", t_max=900.0))
    drops = summary["dropped_messages"]
    assert sum(drops.values()) >= 12, drops
    assert len(drops) >= 3, drops


@pytest.mark.parametrize("rate", [10.0])
def test_realtime_run_reports_age_of_peer_information(tmp_path, rate):
    rc, arrays, summary, err = distributed(tmp_path, "arrowhead", "--t-max", "10",
                                           "--realtime", str(rate))  # fmt: skip
    assert summary["outcome"] == "t_max", err
    age = summary["peer_age_ticks"]
    assert set(age) == {"median", "max"}
    assert age["max"] >= age["median"] >= 0
    assert summary["realtime"] == rate
    assert arrays["state"].shape[0] == 101
    assert np.all(np.isfinite(arrays["state"]))
    # paced by the wall clock: at RATE x real time, never more than RATE / H ticks per second
    assert summary["lockstep_ticks_per_s"] <= 1.05 * rate / 0.1


def test_p2p_wire_with_delay_equals_inprocess(tmp_path):
    """Agents subscribing to each other directly give the same bits as the relayed wire."""
    args = ("--t-max", "15", "--delay", "0.2", "--drop", "0.05", "--seed", "2", "--wire", "p2p")
    rc, arrays, summary, err = distributed(tmp_path, "arrowhead", *args)
    assert summary["outcome"] == "t_max", err
    twin = inprocess_state("arrowhead", t_max=15.0, delay=0.2, drop=0.05, seed=2)
    assert np.array_equal(arrays["state"], twin)


@pytest.mark.parametrize("model", ["hold", "compensate"])
def test_constant_delay_equals_the_inprocess_fast_path(tmp_path, model):
    """A constant delay on every link: the in-process run takes its compiled fast path
    (experiment/fastpath.py), and the agent processes give the same bits."""
    args = ("--t-max", "10", "--delay", "0.2", "--peer-model", model)
    rc, arrays, summary, err = distributed(tmp_path, "arrowhead", *args)
    assert summary["outcome"] == "t_max", err
    sc = S.load("arrowhead").with_overrides(t_max=10.0, delay=0.2, peer_model=model)
    assert fastpath.delay_ticks(sc) == 2
    ref = inprocess.run(sc).arrays
    for key in ("state", "sigma", "lyapunov", "clearance", "peer_age", "power"):
        assert arrays[key].tobytes() == ref[key].tobytes(), key


def _deliveries(out) -> dict[str, dict[str, str]]:
    """Each agent's final `delivered tick=.. state=.. state_per_tick=lo-hi` line, parsed."""
    found = {}
    for log in sorted((out / "logs").glob("agent-*.log")):
        line = next(x for x in log.read_text().splitlines() if ": delivered " in x)
        found[log.stem] = dict(kv.split("=") for kv in line.split(": delivered ")[1].split())
    return found


@pytest.mark.parametrize("wire", ["relay", "p2p"])
def test_each_agent_receives_each_message_once(tmp_path, wire):
    """Counted in the agent processes: relay, one Tick per tick and no peer state; p2p, also
    exactly n - 1 peer states for every tick (a duplicate subscription doubles them)."""
    out = tmp_path / wire
    run = Launch(["arrowhead", "--no-record", "--t-max", "5", "--wire", wire], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers()
    _, summary = load_run(out)
    assert summary["outcome"] == "t_max" and summary["ticks"] == 50, err
    counts = _deliveries(out)
    assert len(counts) == 6, counts
    for agent, c in counts.items():
        assert int(c["tick"]) == 50, (agent, c)  # Ticks 0..49 (tick 50 ends the run)
        if wire == "relay":
            assert c["state"] == "0" and c["state_per_tick"] == "0-0", (agent, c)
        else:
            assert c["state_per_tick"] == "5-5", (agent, c)  # n - 1 = 5, never more
            assert 5 * 49 <= int(c["state"]) <= 5 * 51, (agent, c)



def _renamed(tmp_path, name: str, ids: list[str], t_max: float):
    """The built-in `name` with its robots renamed `ids`, written as a file (and loaded)."""
    import tomli_w

    data = builtin_dict(name)
    for robot, rid in zip(data["robots"], ids, strict=True):
        robot["id"] = rid
    data["run"]["t_max"] = t_max
    path = tmp_path / f"{name}-renamed.toml"
    path.write_text(tomli_w.dumps(data))
    return path, S.load(path)


def _agents_of_logs(out) -> dict[str, set[str]]:
    """Which robot each logs/agent-<ID>.log speaks for (its `agent <id>: ...` lines)."""
    return {
        log.name: {x.split(":")[0].removeprefix("agent ") for x in log.read_text().splitlines()
                   if x.startswith("agent ")}
        for log in (out / "logs").glob("agent-*.log")
    }  # fmt: skip


@pytest.mark.parametrize(
    "ids",
    [["3", "5", "0", "2", "1", "4"], ["robot_3-b", "R" * 32, "-", "_x", "Z9", "a-1"]],
    ids=["permuted-digits", "unusual-ids"],
)
def test_any_valid_ids_run_as_in_process_bit_for_bit(tmp_path, ids):
    """Robots named by digits in another order than their indices (the launcher names each
    agent by its index, never by a string that could also be an id), or by unusual but valid
    ids: the run reaches t_max with the in-process trajectory, each log speaking for its robot."""
    path, sc = _renamed(tmp_path, "line", ids, t_max=5.0)
    out = tmp_path / "run"
    run = Launch([str(path), "--no-record"], out)
    rc, _, err = run.wait(timeout=300)
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(out)
    assert rc == 1 and summary["outcome"] == "t_max" and summary["ticks"] == 50, err
    ref = inprocess.run(sc).arrays
    for key in ("state", "sigma", "lyapunov", "t"):
        assert np.array_equal(arrays[key], ref[key]), key
    assert _agents_of_logs(out) == {f"agent-{rid}.log": {rid} for rid in ids}
    assert sorted(summary["formation_errors"]) == sorted(ids)


def test_an_agent_is_named_by_index_or_by_id():
    """`--index K` is the K-th robot even when a robot's id is the digit K; `--id X` is the
    robot called X, else (no robot called X) X read as an index."""
    from trailerflock.agents.node import resolve_index

    sc, data = S.load("line"), builtin_dict("line")
    for robot, rid in zip(data["robots"], "150234", strict=True):
        robot["id"] = rid
    digits = S.from_dict(data)
    assert [resolve_index(digits, None, k) for k in range(6)] == list(range(6))
    assert [resolve_index(digits, str(k), None) for k in range(6)] == [2, 0, 3, 4, 5, 1]
    assert resolve_index(sc, "A3", None) == 2 and resolve_index(sc, "4", None) == 4
    for robot, index in (("A9", None), ("6", None), (None, 6), (None, -1)):
        with pytest.raises(SystemExit, match="trailerflock agent: --"):
            resolve_index(sc, robot, index)


def test_an_agent_process_imports_only_the_wire_the_core_and_the_scenario():
    """`python -m trailerflock.agents.node` stays lean: no experiment layer, world, recorder,
    Rerun, plotting or progress bars in an agent process."""
    code = (
        "import sys, runpy\n"
        "sys.argv = ['agent', '--help']\n"
        "try:\n    runpy.run_module('trailerflock.agents.node', run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "heavy = ('rerun', 'matplotlib', 'tqdm', 'pyarrow', 'pandas')\n"
        "up = ('trailerflock.experiment', 'trailerflock.world', 'trailerflock.recorder')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy or m.startswith(up)))\n"
    )
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
    assert "trailerflock.agents.node" in out.stdout or "--run-id" in out.stdout
