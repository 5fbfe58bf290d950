"""In-process runs of the built-in scenarios: converged, collision-free, L non-increasing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from trailerflock import scenario as S
from trailerflock.experiment import inprocess
from trailerflock.world.events import detect_split_rejoin

FORMATION_LIMIT = {"arrowhead": 0.6, "double_platoon": 0.5, "line": 0.5, "column": 0.5}


def test_the_four_paper_scenarios_are_built_in():
    assert set(S.builtin_names()) >= set(FORMATION_LIMIT)


@pytest.fixture(scope="module")
def results():
    return {}


@pytest.mark.parametrize("name", sorted(FORMATION_LIMIT))
def test_builtin_converges_in_formation(name, results):
    sc = S.load(name)
    r = inprocess.run(sc)
    s = r.summary
    assert s["outcome"] == "converged", s["reason"]
    assert "contact" not in s
    arr = r.arrays
    K = arr["t"].shape[0]
    assert arr["state"].shape == (K, sc.n, 7) and arr["sigma"].shape == (K, sc.n, 3)
    assert np.all(np.isfinite(arr["state"])) and np.all(np.isfinite(arr["sigma"]))
    np.testing.assert_allclose(arr["t"], np.arange(K) * sc.H, rtol=0, atol=1e-9)
    L = arr["lyapunov"]
    assert np.all(np.diff(L) <= 1e-9 * np.abs(L[:-1])), "L rose between ticks"
    assert s["min_clearance_robot"] > 0 and s["min_clearance_obstacle"] > 0
    assert s["formation_error"] < FORMATION_LIMIT[name]
    lead = arr["state"][-1, 0]
    p = sc.flock_params()
    assert np.hypot(lead[0] - p.target[0], lead[1] - p.target[1]) <= p.target_radius
    assert np.max(np.abs(arr["state"][-1, :, 4:7])) < 1e-3
    # the flock formed, split around the obstacles, and rejoined (world/events.py's rule)
    kinds = [kind for _, kind in detect_split_rejoin(arr["t"], arr["state"], p)]
    assert "split" in kinds and "rejoin" in kinds[kinds.index("split") :], kinds


def test_arrowhead_reaches_target_when_the_paper_says(arrowhead):
    """model.md §8: the leader enters its target disc after about 3,600 time units."""
    r = inprocess.run(arrowhead)
    assert 3000 < r.summary["t_end"] < 4500
    assert r.summary["lyapunov_start"] == pytest.approx(2579.09, abs=0.01)


def test_hold_peer_model_ends_cleanly_with_follower_contact(arrowhead):
    """Frozen peers over H = 0.1 let two followers touch between the obstacles near t = 600."""
    sc = arrowhead.with_overrides(peer_model="hold", t_max=1000.0)
    r = inprocess.run(sc)
    s = r.summary
    assert s["outcome"] == "contact"
    assert np.all(np.isfinite(r.arrays["state"]))
    assert sorted(s["violation"]["robots"]) == ["A2", "A3"]
    assert 550 < s["t_end"] < 700
    assert 35 < r.arrays["state"][-1, 1, 0] < 45  # in the gap between the obstacles at x = 40


def test_delay_is_deterministic_and_changes_the_run(arrowhead):
    sc = arrowhead.with_overrides(t_max=30.0, delay=0.3, jitter=0.2, drop=0.1, seed=5)
    a = inprocess.run(sc).arrays["state"]
    b = inprocess.run(sc).arrays["state"]
    c = inprocess.run(arrowhead.with_overrides(t_max=30.0)).arrays["state"]
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    other_seed = inprocess.run(sc.with_overrides(seed=6)).arrays["state"]
    assert not np.array_equal(a, other_seed)


def test_predict_with_ideal_links_equals_per_agent_stepping(arrowhead):
    """The centralized shortcut must equal what every agent computes from its own view, bit for
    bit, in every array and in the ending."""
    sc = arrowhead.with_overrides(t_max=5.0)
    assert inprocess.shortcut_applies(sc)
    fast = inprocess.run(sc)
    slow = inprocess.run(sc, shortcut=False)
    for key in fast.arrays:
        assert np.array_equal(fast.arrays[key], slow.arrays[key], equal_nan=True), key
    assert fast.ending == slow.ending
    # a 1e-300 drop probability never drops, but the links are not ideal: no shortcut either
    lossy = sc.with_overrides(drop=1e-300)
    assert not inprocess.shortcut_applies(lossy)
    assert np.array_equal(fast.arrays["state"], inprocess.run(lossy).arrays["state"])


def test_shortcut_and_agents_report_the_same_violations(arrowhead):
    """A period that leaves the domain of L inside the integration: the centralized step and the
    agents on the bus give the same row, with the same reports (made by `agent.report`)."""
    from trailerflock.world.assembler import start_row
    from trailerflock.world.lockstep import Lockstep

    d = S.to_dict(arrowhead)
    r1 = arrowhead.flock_params().radii[0]
    d["robots"][0]["start"].update(x=40 - 2.5 - r1 - 0.02, y=20.0, theta1=0.0, theta2=0.0, v=0.6)
    sc = S.from_dict(d)  # the leader just short of obstacle 1, heading into it
    central = inprocess.CentralFlock(sc, Lockstep(sc)).step(start_row(sc))
    agents = inprocess.AgentFlock(sc).step(start_row(sc))
    assert central.reports and central.reports == agents.reports
    assert {v.detected_by for v in agents.reports} == {"A1"}
    assert 0 < agents.reports[0].t <= sc.H
    for key in ("state", "sigma", "peer_age"):
        assert np.array_equal(getattr(central, key), getattr(agents, key)), key


def test_cli_inprocess_writes_outputs(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "trailerflock.experiment.cli",
            "run",
            "arrowhead",
            "--inprocess",
            "--out",
            str(out),
            "--t-max",
            "20",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr  # t_max is not convergence
    with np.load(out / "trajectory.npz") as z:
        assert z["state"].shape == (201, 6, 7)
        assert z["t"][-1] == pytest.approx(20.0)
        assert z["lyapunov"][0] == pytest.approx(2579.09, abs=0.01)
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "outcome",
        "t_end",
        "ticks",
        "wall_s",
        "ticks_per_s",
        "min_clearance_obstacle",
        "min_clearance_robot",
        "formation_error",
        "peer_model",
        "delay",
        "dropped_messages",
    ):
        assert key in summary
    assert summary["outcome"] == "t_max" and summary["ticks"] == 200
    again = S.load(str(out / "scenario.toml"))
    assert again.t_max == 20.0 and again.robots == S.load("arrowhead").robots


def test_cli_refuses_bad_scenario_with_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((S.to_toml(S.load("arrowhead"))).replace("v = 0.9", "v = 9.0", 1))
    proc = subprocess.run(
        [sys.executable, "-m", "trailerflock.experiment.cli", "run", str(bad), "--inprocess"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "violates |v| < v_max" in proc.stderr and "robot A2" in proc.stderr
