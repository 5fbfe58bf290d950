"""The ROS 2 bridge with real rclpy: a run's topics as separate subscriber processes see them,
a robot played by a ROS 2 node, a node that never answers, a bridge killed mid-run, bad input.

No rclpy in this process beyond the import check: every ROS 2 program (tests/ros2_programs/,
examples/ros2_play_robot.py) runs in its own process, in its own ROS domain and namespace, and
writes what it received to a file. Without rclpy these tests skip with the install line (they
fail when CI is set); the one about a missing rclpy runs everywhere.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from helpers import CLI, Launch, alive, load_run

from trailerflock import scenario as S
from trailerflock.agents.lyapunov import body_positions
from trailerflock.experiment import inprocess
from trailerflock.ros2.topics import health_labels, marker_rows

HERE = Path(__file__).parent
PROGRAMS = HERE / "ros2_programs"
PLAY = HERE.parent / "examples" / "ros2_play_robot.py"
INSTALL = "pip install 'trailerflock[ros2]'"
SC = S.load("arrowhead")
IDS = list(SC.ids)
T_MAX = 3.0
ROWS = round(T_MAX / SC.H) + 1
EXACT = ("state", "sigma", "lyapunov", "clearance", "peer_age", "power")


def need_rclpy() -> None:
    """Skip (fail when CI is set) when rclpy or a message package cannot be imported."""
    from trailerflock.ros2.bridge import BridgeError, require_rclpy

    try:
        require_rclpy()
    except BridgeError as exc:
        msg = f"{exc} (tests need: {INSTALL})"
        if os.environ.get("CI"):
            pytest.fail(f"{msg} [CI is set: a missing rclpy fails]", pytrace=False)
        pytest.skip(msg)


@dataclass
class Ros:
    """One test's ROS 2 world: its own domain and namespace, the programs it started."""

    tmp: Path
    ns: str = field(default_factory=lambda: f"/tftest_{os.urandom(4).hex()}")
    env: dict = field(default_factory=lambda: {
        "ROS_DOMAIN_ID": str(random.randrange(1, 101)),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_LOCALHOST_ONLY": "1",
    })  # fmt: skip
    procs: list[subprocess.Popen] = field(default_factory=list)

    def start(self, script: Path, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"{script.stem}-{len(self.procs)}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen([sys.executable, str(script), *map(str, args)], stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, **self.env})  # fmt: skip
        log.close()
        self.procs.append(proc)
        return proc

    def listen(self, group: str, ns: str | None = None, deadline: float = 60) -> Path:
        out = self.tmp / f"{group}-{len(self.procs)}.json"
        self.start(PROGRAMS / "listen.py", out, ns or self.ns, ",".join(IDS), group,
                   "--deadline", deadline)  # fmt: skip
        return out

    def launch(self, *args: str, out: str = "run") -> Launch:
        return Launch(["arrowhead", "--no-record", "--ros2", "--ros2-namespace", self.ns, *args],
                      self.tmp / out, env=self.env)  # fmt: skip

    def cleanup(self) -> None:
        for proc in self.procs:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait()


@pytest.fixture
def ros(tmp_path):
    need_rclpy()
    r = Ros(tmp_path)
    try:
        yield r
    finally:
        r.cleanup()


def received(path: Path, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert path.exists(), f"{path.name}: the subscriber wrote nothing"
    data = json.loads(path.read_text())
    assert data["done"], f"{path.name}: incomplete: {[(k, len(v)) for k, v in data['got'].items()]}"
    return data["got"]


def ready(*paths: Path, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(Path(f"{p}.ready").exists() for p in paths):
        assert time.monotonic() < deadline, "a subscriber did not start"
        time.sleep(0.05)


def stamps(rows: int) -> list[list[int]]:
    ns = [round(k * SC.H * 1e9) for k in range(rows)]
    return [[n // 1_000_000_000, n % 1_000_000_000] for n in ns]


def heading_error(q: list[float], theta: float) -> float:
    return abs(math.remainder(2 * math.atan2(q[2], q[3]) - theta, 2 * math.pi))


def bridge_pid(run: Launch, timeout: float = 30.0) -> int:
    """The bridge's PID from run.json (the launcher starts the bridge before it writes it)."""
    deadline = time.monotonic() + timeout
    while "ros2 bridge" not in (info := run.info())["pids"]:
        assert time.monotonic() < deadline, "run.json names no ros2 bridge"
        time.sleep(0.05)
    return info["pids"]["ros2 bridge"]


def finished(run: Launch, timeout: float = 120.0) -> tuple[int, dict, dict, str]:
    rc, _, err = run.wait(timeout=timeout)
    assert not run.leftovers(), "child processes left behind"
    arrays, summary = load_run(run.out)
    return rc, arrays, summary, err


# ---------------------------------------------------------------- the run on ROS 2 topics


def test_every_tick_on_ros2_equals_the_trajectory(ros):
    bodies, world = ros.listen("bodies"), ros.listen("world")
    ready(bodies, world)
    run = ros.launch("--t-max", str(T_MAX), "--ros2-wait", "2")
    rc, arr, summary, err = finished(run)
    assert summary["outcome"] == "t_max" and rc == 1, err
    b, w = received(bodies), received(world)
    ns, state = ros.ns, arr["state"]
    assert state.shape[0] == ROWS
    trailer = body_positions(state, SC.flock_params())[..., 1, :]
    want = stamps(ROWS)
    for i, rid in enumerate(IDS):
        odom, poses = b[f"{ns}/{rid}/odom"], b[f"{ns}/{rid}/trailer"]
        assert [m["stamp"] for m in odom] == want and [m["stamp"] for m in poses] == want, rid
        assert {m["frame"] for m in odom + poses} == {"map"}
        assert {m["child"] for m in odom} == {f"{rid}/tractor"}
        s = state[:, i]
        for col, key in ((0, "x"), (1, "y"), (4, "v"), (5, "w1")):
            got = np.array([m[key] for m in odom])
            assert got.tobytes() == s[:, col].tobytes(), (rid, key)
        for k in range(ROWS):
            assert heading_error(odom[k]["q"], s[k, 2]) <= 1e-15, (rid, k, "theta1")
            assert heading_error(poses[k]["q"], s[k, 3]) <= 1e-15, (rid, k, "theta2")
        xy = np.array([[m["x"], m["y"]] for m in poses])
        assert xy.tobytes() == trailer[:, i].tobytes(), (rid, "trailer position")
    assert w["/clock"] == want and sorted(set(map(tuple, want))) == list(map(tuple, want))
    health = w[f"{ns}/health"]
    assert {tuple(h["label"]) for h in health} == {(",".join(health_labels(IDS)),)}
    h = np.array([m["data"] for m in health])
    diss, power = arr["dissipation"], arr["power"]
    expect = np.column_stack([arr["t"], arr["lyapunov"], diss + power, diss, power,
                              arr["clearance"], arr["peer_age"]])  # fmt: skip
    assert np.isnan(h[-1, 4]) and not np.isnan(h[:-1, 4]).any()
    for j, label in enumerate(health_labels(IDS)):
        assert np.array_equal(h[:, j], expect[:, j], equal_nan=True), label
    # the flock every 5th row, at most one per batch of the bridge (the newest), and the last
    markers = w[f"{ns}/markers"]
    marked = [want.index(list(array[0]["stamp"])) for array in markers]
    assert marked == sorted(set(marked)) and set(marked) <= set(marker_rows(ROWS - 1))
    assert len(marked) > 0 and marked[-1] == ROWS - 1
    for k, array in zip(marked, markers, strict=True):
        assert sorted((m["ns"], m["id"]) for m in array) == [(r, j) for r in IDS for j in range(8)]
        assert {tuple(m["stamp"]) for m in array} == {tuple(want[k])}
        assert {m["frame"] for m in array} == {"map"}
    (obstacles,) = w[f"{ns}/obstacles"]
    obst = [m for m in obstacles if m["ns"] == "obstacles"]
    assert [m["id"] for m in obst] == list(range(len(SC.obstacles)))
    p = SC.flock_params()
    assert [[m["x"], m["y"]] for m in obst] == np.asarray(p.obstacles)[:, :2].tolist()
    assert [(m["ns"], m["x"], m["y"]) for m in obstacles if m["ns"] != "obstacles"] == [
        ("target", float(p.target[0]), float(p.target[1]))]  # fmt: skip
    (end,) = w[f"{ns}/end"]
    assert json.loads(end)["outcome"] == "t_max" and json.loads(end)["tick"] == ROWS - 1
    (prov,) = w[f"{ns}/run"]
    assert json.loads(prov)["run_id"] == json.loads((run.out / "run.json").read_text())["run_id"]


def test_late_subscriber_gets_the_latched_topics(ros):
    run = ros.launch("--t-max", "6", "--realtime", "1")
    try:
        run.info()
        run.wait_tick(10)
        late = ros.listen("latched", deadline=20)
        deadline = time.monotonic() + 20
        while not late.exists() and time.monotonic() < deadline:
            assert run.proc.poll() is None, "the run ended before the late subscriber got them"
            time.sleep(0.05)
        still_running = run.proc.poll() is None
    finally:
        rc, arr, summary, err = finished(run)
    got = received(late)
    assert still_running
    (obstacles,) = got[f"{ros.ns}/obstacles"]
    assert len(obstacles) == len(SC.obstacles) + 1
    assert json.loads(got[f"{ros.ns}/run"][0])["scenario"] == "arrowhead"
    assert summary["outcome"] == "t_max", err


# ---------------------------------------------------------------- a robot played by a ROS 2 node


@pytest.mark.parametrize("wire", ["relay", "p2p"])
def test_a_node_plays_a3_bit_for_bit(ros, wire):
    run = ros.launch("--t-max", str(T_MAX), "--external", "A3", "--wire", wire)
    try:
        info = run.info()
        assert info["ros2"] == {"namespace": ros.ns, "node": info["ros2"]["node"],
                                "play": ["A3"]}  # fmt: skip
        ros.start(PLAY, run.out, "A3", ros.ns)
    finally:
        rc, arr, summary, err = finished(run)
    ref = inprocess.run(SC.with_overrides(t_max=T_MAX))
    assert summary["outcome"] == ref.summary["outcome"] == "t_max", err
    for key in EXACT:
        assert np.array_equal(arr[key], ref.arrays[key], equal_nan=True), key


def test_a_node_plays_a3_free_running(ros):
    """Under --realtime the world announces ticks on its clock; the node still answers every
    one, in order, and the run is complete (its views may be older than in lockstep)."""
    run = ros.launch("--t-max", str(T_MAX), "--external", "A3", "--realtime", "5")
    try:
        run.info()
        ros.start(PLAY, run.out, "A3", ros.ns)
    finally:
        rc, arr, summary, err = finished(run)
    assert summary["outcome"] == "t_max" and summary["ticks"] == ROWS - 1, (summary, err)
    assert summary["realtime_requested_ticks_per_s"] == 50.0
    assert np.isfinite(arr["state"]).all() and arr["state"].shape == (ROWS, SC.n, 7)
    assert not np.array_equal(arr["state"][-1, 2], arr["state"][0, 2])  # A3 moved


def test_a_node_that_never_answers_times_out(ros):
    run = ros.launch("--t-max", str(T_MAX), "--external", "A3", "--agent-timeout", "3")
    try:
        bridge = bridge_pid(run)
        views = ros.tmp / "views.txt"
        silent = ros.start(PROGRAMS / "silent.py", views, ros.ns, "A3")
    finally:
        rc, _, summary, err = finished(run)
    assert summary["outcome"] == "agent_timeout" and "A3" in summary["reason"], (summary, err)
    assert not alive(bridge)
    assert silent.poll() is None  # it is the test's to stop
    assert json.loads(views.read_text()) == [0.0]  # asked tick 0, once, and never answered


def test_killing_the_bridge_that_plays_a3_loses_a3(ros):
    run = ros.launch("--t-max", "10", "--realtime", "2", "--external", "A3",
                     "--agent-timeout", "10")  # fmt: skip
    try:
        bridge = bridge_pid(run)
        ros.start(PLAY, run.out, "A3", ros.ns)
        run.wait_tick(5)
        os.kill(bridge, signal.SIGKILL)
    finally:
        rc, arr, summary, err = finished(run)
    assert summary["outcome"] == "agent_lost" and "A3" in summary["reason"], (summary, err)
    assert 5 <= summary["ticks"] < 100 and (run.out / "trajectory.npz").exists()


def test_killing_a_bridge_that_plays_nobody_ends_nothing(ros):
    run = ros.launch("--t-max", "5", "--realtime", "2")
    try:
        bridge = bridge_pid(run)
        run.wait_tick(3)
        os.kill(bridge, signal.SIGKILL)
    finally:
        rc, arr, summary, err = finished(run)
    assert summary["outcome"] == "t_max" and rc == 1, (summary, err)
    assert arr["state"].shape[0] == 51
    log = (run.out / "logs" / "world.log").read_text()
    assert "the ROS 2 bridge was lost" in log


# ---------------------------------------------------------------- bad input


def cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL, env={**os.environ, **(env or {})})  # fmt: skip


def one_error(proc: subprocess.CompletedProcess) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "error:" in lines[0], proc.stderr
    return lines[0]


def test_bridge_bad_input(ros):
    line = one_error(cli("ros2", "/nonexistent/run.json"))
    assert "/nonexistent/run.json" in line
    folder = ros.tmp / "fake"
    folder.mkdir()
    (folder / "scenario.toml").write_text(S.to_toml(SC))
    run_json = folder / "run.json"
    run_json.write_text(json.dumps({"run_id": "fake-run", "endpoint": "tcp/127.0.0.1:1",
                                    "wire": "relay"}))  # fmt: skip
    line = one_error(cli("ros2", str(run_json), "--play", "Z9"))
    assert "Z9" in line
    line = one_error(cli("run", "arrowhead", "--ros2", "--inprocess", "--out",
                         str(ros.tmp / "never")))  # fmt: skip
    assert "--inprocess" in line and not (ros.tmp / "never").exists()


def test_run_ros2_without_rclpy(tmp_path):
    fake = tmp_path / "fake" / "rclpy"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(  # as rclpy says it when its C libraries are not found
        "raise ImportError('librcl_action.so: cannot open shared object file\\n"
        "The C extension failed to be imported while being present on the system')\n")
    run = Launch(["arrowhead", "--ros2", "--no-record"], tmp_path / "run",
                 env={"PYTHONPATH": str(fake.parent)})  # fmt: skip
    rc, _, err = run.wait(timeout=60)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and INSTALL in lines[0], err
    assert not run.leftovers() and not (tmp_path / "run").exists()
