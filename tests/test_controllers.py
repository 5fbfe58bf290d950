"""Controllers (agents/controllers.py, docs/controllers.md): the paper's law through the
interface is today's run bit for bit; a law written here runs in-process and distributed with
the same bits; bad laws end with their named outcome and one line; external robots join."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from helpers import CLI, Launch, load_run
from pace import within
from test_plant_zero import GOLDEN, digest

import trailerflock as tf
from trailerflock import scenario as S
from trailerflock.agents.controllers import ControllerSpec, LbCS, spec_of
from trailerflock.experiment import inprocess
from trailerflock.experiment.api import with_laws

LAWS = '''
from dataclasses import dataclass

import numpy as np


@dataclass
class Match:
    """Match the leader's speed as this robot sees it; damp the turn rates."""

    k: float = 0.5

    def sigma(self, kn):
        x, y, th1, th2, v, w1, w2 = kn.state
        lead_v = kn.flock[0, 4]
        return [-self.k * (v - lead_v), -self.k * w1, -self.k * w2 - self.k * (th2 - th1)]


class Seen:
    """Records what it was told (not a dataclass: runs in-process only)."""

    def __init__(self):
        self.calls = []

    def sigma(self, kn):
        self.calls.append((kn.tick, kn.t, kn.ages.copy(), kn.flock.copy(), kn.target.copy(),
                           kn.flock.flags.writeable))
        return np.zeros(3)


@dataclass
class Bad:
    mode: str = "nan"
    after: float = 1.0

    def sigma(self, kn):
        if kn.t < self.after:
            return np.zeros(3)
        if self.mode == "nan":
            return [np.nan, 0.0, 0.0]
        if self.mode == "shape":
            return [1.0, 2.0]
        raise ZeroDivisionError("boom in the law")
'''


@pytest.fixture(scope="module")
def laws(tmp_path_factory):
    """A module `flocklaws` on sys.path (and PYTHONPATH for the processes a test starts)."""
    folder = tmp_path_factory.mktemp("laws")
    (folder / "flocklaws.py").write_text(textwrap.dedent(LAWS))
    sys.path.insert(0, str(folder))
    try:
        import flocklaws

        yield flocklaws, {"PYTHONPATH": str(folder)}
    finally:
        sys.path.remove(str(folder))
        sys.modules.pop("flocklaws", None)


# ---------------------------------------------------------------- the paper's law


@pytest.mark.parametrize("name", ["arrowhead", "double_platoon", "line", "column"])
def test_lbcs_through_the_interface_is_bitwise_today(name):
    """Named in the scenario ([controller] law = "lbcs", per robot too) or given as an object
    in the API, LbCS runs on its compiled path: the golden digests of test_plant_zero."""
    base = S.load(name).with_time(t_max=40.0)
    text = base.to_toml() + '\n[controller]\nlaw = "lbcs"\n'
    named = S.loads(text)
    assert named.all_lbcs and named.to_toml() == base.to_toml()
    each = base.with_controllers({r: ControllerSpec("lbcs") for r in base.ids})
    api_sc, objects = with_laws(base, {"*": LbCS(), "A2": "lbcs"}, True)
    assert objects == {} and api_sc.all_lbcs
    for sc in (named, each, api_sc):
        for case, comm in (("predict", {}), ("hold_d1", {"peer_model": "hold", "delay": 0.1})):
            run = inprocess.run(sc.with_comm(**comm) if comm else sc, shortcut=bool(not comm))
            key = f"{name}/{case}/{'agents' if comm else 'central'}"
            assert (run.ending.outcome, digest(run.arrays)) == ("t_max", GOLDEN[key]), key


# ---------------------------------------------------------------- a law of the user's


def law_scenario(**comm) -> S.Scenario:
    sc = S.load("arrowhead").with_time(t_max=20.0)
    sc = sc.with_controllers({"A3": ControllerSpec("flocklaws:Match", {"k": 0.5})})
    return sc.with_comm(**comm) if comm else sc


@pytest.mark.parametrize(
    "comm", [{}, {"peer_model": "compensate", "delay": 0.2}, {"peer_model": "hold", "delay": 0.1}]
)
def test_a_law_written_here_runs_in_process_and_distributed_with_the_same_bits(
    laws, tmp_path, comm
):
    sc = law_scenario(**comm)
    ref = inprocess.run(sc)
    assert ref.ending.outcome == "t_max"
    assert ref.summary["controllers"]["A3"] == "flocklaws:Match(k=0.5)"
    # A3 really runs the law: not the LbCS run
    lbcs = inprocess.run(S.load("arrowhead").with_time(t_max=20.0).with_comm(**comm))
    assert not np.array_equal(ref.arrays["state"][:, 2], lbcs.arrays["state"][:, 2])
    # the sigma it applied is the law's at its own true state, once per RK4 step: at each tick
    # the first step's sigma is Match at the row and at its view of the leader (the row of
    # `delay` ticks ago; under compensate that row brought forward to now)
    st, sig = ref.arrays["state"], ref.arrays["sigma"]
    d = int(round(comm.get("delay", 0.0) / 0.1))
    for k in (5, 50, 150):
        got = sig[k, 2, 0]
        stale = -0.5 * (st[k, 2, 4] - st[k - d, 0, 4])
        assert (got == stale) == (comm.get("peer_model") != "compensate" or d == 0), k
    scenario_file = tmp_path / "sc.toml"
    scenario_file.write_text(sc.to_toml())
    out = tmp_path / "dist"
    run = Launch([str(scenario_file), "--no-record"], out, env=laws[1])
    rc, _, err = run.wait(timeout=180)
    assert not run.leftovers()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", err
    for key in ("state", "sigma", "lyapunov", "peer_age"):
        assert np.array_equal(arrays[key], ref.arrays[key], equal_nan=True), key


def test_the_api_takes_law_objects(laws):
    mod = laws[0]
    sc = S.load("arrowhead").with_time(t_max=10.0)
    by_spec = inprocess.run(law_scenario().with_time(t_max=10.0))
    with_obj = tf.run(sc, controllers={"A3": mod.Match(k=0.5)}, record=False)
    assert np.array_equal(with_obj.state, by_spec.arrays["state"])
    assert spec_of(mod.Match(k=0.5)) == ControllerSpec("flocklaws:Match", {"k": 0.5})
    # an object that cannot be rebuilt elsewhere runs here, and is the very object called
    seen = mod.Seen()
    res = tf.run(sc.with_comm(peer_model="hold", delay=0.2), controllers={"A2": seen},
                 record=False)  # fmt: skip
    assert res.outcome == "t_max" and len(seen.calls) == 100 * 5
    tick, t, ages, flock, target, writeable = seen.calls[5 * 30 + 2]  # tick 30, third step
    assert (tick, t) == (30, pytest.approx(3.04)) and not writeable
    assert ages.tolist() == [2, 0, 2, 2, 2, 2]
    assert np.array_equal(flock[0], res.state[28, 0])  # the leader's row of two ticks ago
    assert np.allclose(target[:2], flock[0, :2] - np.array([3.0, -2.0]))  # ghost target
    with pytest.raises(tf.OptionError, match=r"controllers\['A2'\].*cannot be rebuilt"):
        tf.run(sc, controllers={"A2": seen}, distributed=True, record=False)
    with pytest.raises(tf.OptionError, match="no robot 'B7'"):
        tf.run(sc, controllers={"B7": "apf"}, record=False)
    with pytest.raises(tf.OptionError, match="no method sigma"):
        tf.run(sc, controllers={"A2": 42}, record=False)


# ---------------------------------------------------------------- bad laws


@pytest.mark.parametrize(
    ("spec", "outcome", "words"),
    [
        (ControllerSpec("nosuchpkg.laws:Law"), "controller_import", "No module named 'nosuchpkg'"),
        (ControllerSpec("flocklaws:Missing"), "controller_import", "has no attribute 'Missing'"),
        (ControllerSpec("flocklaws:Match", {"gain": 1}), "controller_import", "cannot construct"),
        (ControllerSpec("flocklaws:Bad", {"mode": "shape"}), "controller_shape", "shape (2,)"),
        (ControllerSpec("flocklaws:Bad", {"mode": "nan"}), "controller_nonfinite", "non-finite"),
        (ControllerSpec("flocklaws:Bad", {"mode": "raise"}), "controller_error",
         "ZeroDivisionError: boom in the law"),
    ],
)  # fmt: skip
def test_a_bad_law_ends_the_run_with_its_outcome_and_keeps_every_tick(laws, spec, outcome, words):
    for comm in ({}, {"peer_model": "hold"}, {"peer_model": "compensate", "delay": 0.2}):
        sc = S.load("arrowhead").with_time(t_max=20.0).with_controllers({"A4": spec})
        res = inprocess.run(sc.with_comm(**comm) if comm else sc)
        assert res.ending.outcome == outcome, res.ending
        assert words in res.ending.reason and "robot A4" in res.ending.reason
        assert "\n" not in res.ending.reason
        fail_tick = 0 if outcome == "controller_import" else 10  # Bad fails from t = 1.0
        assert res.ending.tick == fail_tick and len(res.arrays["t"]) == fail_tick + 1
        assert res.summary["outcome"] == outcome


@pytest.mark.parametrize("law", ["nosuchpkg.laws:Law", "flocklaws:Bad"])
def test_a_bad_law_in_a_distributed_run_is_named_and_nothing_hangs(laws, tmp_path, law):
    out = tmp_path / "run"
    t0 = time.monotonic()
    params = ["--law-param", 'mode="raise"'] if law.endswith("Bad") else []
    run = Launch(["arrowhead", "--t-max", "20", "--no-record", "--controller", f"A4={law}",
                  *params], out, env=laws[1])  # fmt: skip
    rc, _, err = run.wait(timeout=120)
    assert time.monotonic() - t0 < within(60) and not run.leftovers()
    arrays, summary = load_run(out)
    want = "controller_import" if "nosuch" in law else "controller_error"
    assert rc == 1 and summary["outcome"] == want, err
    tick = 0 if want == "controller_import" else 10
    assert len(arrays["t"]) == tick + 1 and summary["ticks"] == tick
    assert [line for line in err.splitlines() if want in line] == [
        f"{want}: {summary['reason']}"
    ]
    ref = inprocess.run(S.load("arrowhead").with_time(t_max=20.0).with_controllers(
        {"A4": ControllerSpec(law, {"mode": "raise"} if params else {})}))  # fmt: skip
    assert np.array_equal(arrays["state"], ref.arrays["state"])


def test_controller_tables_in_the_scenario_and_their_errors():
    text = S.load("line").to_toml()
    sc = S.loads(text + '\n[controller]\nlaw = "apf"\nk_p = 0.4\n')
    assert [c.describe() for c in sc.controllers()] == ["apf(k_p=0.4)"] * sc.n
    again = S.loads(sc.to_toml())
    assert again.controllers() == sc.controllers()
    mixed = sc.with_controllers({"A2": ControllerSpec("lbcs")})
    assert [c.law for c in mixed.controllers()][:3] == ["apf", "lbcs", "apf"]
    assert not mixed.all_lbcs and S.loads(mixed.to_toml()).controllers() == mixed.controllers()
    with pytest.raises(S.ScenarioError, match=r"'controller.law'.*neither a built-in"):
        S.loads(text + '\n[controller]\nlaw = "not a path"\n')
    with pytest.raises(S.ScenarioError, match=r"'controller.law'.*missing"):
        S.loads(text + "\n[controller]\nk = 1\n")
    bad = text.replace('id = "A2"', 'id = "A2"\ncontroller = { law = 3 }', 1)
    with pytest.raises(S.ScenarioError, match=r"robots\[1\].controller.law'.*robot A2"):
        S.loads(bad)


def test_cli_controller_flags_errors_are_one_line(tmp_path):
    for args, words in (
        (["--law-param", "k=1"], "--law-param needs --controller"),
        (["--controller", "A9=apf"], "unknown robot(s) ['A9']"),
        (["--controller", "no way"], "neither a built-in"),
        (["--external", "A3"], "external robots join a distributed run"),
    ):
        extra = ["--inprocess"] if args[0] == "--external" else []
        out = subprocess.run(
            [*CLI, "run", "arrowhead", *extra,
             *args, "--out", str(tmp_path / "x")],  # fmt: skip
            capture_output=True, text=True, timeout=60,
        )
        assert out.returncode == 2, out
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("trailerflock: error:"), out.stderr
        assert words in lines[0]


# ---------------------------------------------------------------- external robots


def test_an_external_robot_joins_and_the_run_is_the_in_process_one(tmp_path):
    """`--external A3`: every process but A3's starts; run.json says how to join; an agent
    started by hand from that information takes A3's place, and the run is bitwise the
    in-process one (the wire programs of test_wire_conformance join without trailerflock)."""
    out = tmp_path / "run"
    run = Launch(["arrowhead", "--t-max", "10", "--no-record", "--external", "A3",
                  "--agent-timeout", "30"], out)  # fmt: skip
    joiner = None
    try:
        info = run.info()
        join = info["external"]["A3"]
        assert "agent A3" not in info["pids"] and "agent A2" in info["pids"]
        assert join["index"] == 2 and join["n"] == 6 and join["wire"] == "relay"
        assert join["keys"]["state"] == f"trailerflock/{join['run_id']}/agent/2/state"
        assert join["start"] == S.load("arrowhead").start_state()[2].tolist()
        joiner = subprocess.Popen(
            [sys.executable, "-m", "trailerflock.agents.node", "--run-id", join["run_id"],
             "--index", "2", "--scenario", join["scenario"], "--connect", join["endpoint"]],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        rc, _, err = run.wait(timeout=120)
        assert joiner.wait(timeout=30) == 0
    finally:
        if joiner is not None and joiner.poll() is None:
            joiner.kill()
            joiner.wait()
        run.cleanup()
    assert not run.leftovers()
    assert "external robot A3 (index 2): join run" in err
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max"
    ref = inprocess.run(S.load("arrowhead").with_time(t_max=10.0))
    assert np.array_equal(arrays["state"], ref.arrays["state"])


def test_an_external_robot_that_never_joins_is_named(tmp_path):
    out = tmp_path / "run"
    t0 = time.monotonic()
    run = Launch(["arrowhead", "--t-max", "10", "--no-record", "--external", "A5",
                  "--agent-timeout", "3"], out)  # fmt: skip
    rc, _, err = run.wait(timeout=60)
    assert time.monotonic() - t0 < within(30) and not run.leftovers()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "agent_timeout" and "A5" in summary["reason"], err
    with pytest.raises(tf.OptionError, match="no robot 'Z1'"):
        tf.run("arrowhead", distributed=True, external=["Z1"], record=False)


def test_a_sampled_law_stale_overlap_is_no_ending_a_true_contact_is():
    """`prediction` is LbCS's ending. Under apf (mild robots, hold, 0.4 s late) A4's own
    integration meets A6's stale trailer at t = 93.1; that ends nothing, and the true flock's
    contact of the same pair two ticks later does."""
    sc = S.load("double_platoon").with_time(t_max=100.0).with_plant_file("mild")
    sc = sc.with_controllers({"*": ControllerSpec("apf")}).with_comm(peer_model="hold", delay=0.4)
    res = inprocess.run(sc)
    assert (res.ending.outcome, round(res.ending.t, 1)) == ("contact", 93.3)
    v = res.ending.violation
    assert set(v.robots) == {"A4", "A6"} and v.detected_by == "world"
