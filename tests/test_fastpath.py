"""The in-process fast path (experiment/fastpath.py, `kernel.lockstep`) is the agents' run bit for
bit: every array of the result, the ending and the summary (but the wall time) equal those of the
agents on the bus (`inprocess.run(sc, fast=False, shortcut=False)`), for every peer model and
delay it takes, up to each kind of ending, with the ideal plant and with robots that do not move
as the model (disturbance, lag, gain error, saturation, length errors); every other case (pose
noise among them) falls back to the agents."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import random_feasible_state

from trailerflock import scenario as S
from trailerflock.agents.params import STATE_FIELDS
from trailerflock.experiment import fastpath, inprocess
from trailerflock.world import rules

TIMING = ("wall_s", "ticks_per_s")


def assert_same(fast: inprocess.RunResult, slow: inprocess.RunResult) -> None:
    assert fast.arrays.keys() == slow.arrays.keys()
    for key, a in fast.arrays.items():
        b = slow.arrays[key]
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert a.tobytes() == b.tobytes(), f"{key} differs (first row {_first_diff(a, b)})"
    assert fast.ending == slow.ending
    strip = lambda s: {k: v for k, v in s.items() if k not in TIMING}  # noqa: E731
    assert strip(fast.summary) == strip(slow.summary)


def _first_diff(a: np.ndarray, b: np.ndarray) -> int:
    rows = min(len(a), len(b))
    diff = np.flatnonzero((a[:rows] != b[:rows]).reshape(rows, -1).any(axis=1) & ~(
        np.isnan(a[:rows]) & np.isnan(b[:rows])).reshape(rows, -1).all(axis=1))  # fmt: skip
    return int(diff[0]) if diff.size else rows


def both(sc: S.Scenario, D: int | None = None) -> inprocess.RunResult:
    """The fast run, checked against the agents' run; `D`: the delay the fast path must take."""
    assert fastpath.delay_ticks(sc) == D
    fast = inprocess.run(sc)
    assert_same(fast, inprocess.run(sc, fast=False, shortcut=False))
    return fast


def with_start(sc: S.Scenario, state: np.ndarray) -> S.Scenario:
    d = S.to_dict(sc)
    for robot, row in zip(d["robots"], state, strict=True):
        robot["start"] = dict(zip(STATE_FIELDS, map(float, row), strict=True))
    return S.from_dict(d)


@pytest.mark.parametrize("model", fastpath.MODELS)
@pytest.mark.parametrize("delay", [0.0, 0.1, 0.2, 0.3])
def test_arrowhead_bitwise(arrowhead, model, delay):
    sc = arrowhead.with_overrides(peer_model=model, delay=delay, t_max=30.0)
    r = both(sc, round(delay / sc.H))
    assert r.ending.outcome == "t_max" and r.summary["ticks"] == 300


def test_t_max_on_a_chunk_boundary_and_one_tick(arrowhead):
    chunk = fastpath.CHUNK * arrowhead.H
    both(arrowhead.with_overrides(peer_model="compensate", delay=0.2, t_max=chunk), 2)
    both(arrowhead.with_overrides(peer_model="hold", delay=0.1, t_max=0.1), 1)


@pytest.fixture(scope="module")
def crowded(arrowhead) -> list[S.Scenario]:
    """Random crowded starts (helpers.random_feasible_state, seed 1), some of which end at once."""
    rng = np.random.default_rng(1)
    p = arrowhead.flock_params()
    return [with_start(arrowhead, random_feasible_state(p, rng, 1.5)) for _ in range(39)]


@pytest.mark.parametrize(
    "trial, model, delay, outcome",
    [
        (1, "predict", 0.5, "constraint"),
        (35, "predict", 0.2, "contact"),
        (35, "hold", 0.5, "prediction"),
        (38, "predict", 0.2, "prediction"),
        (8, "compensate", 0.5, "prediction"),
        (8, "inflate", 0.5, "contact"),
        (38, "inflate", 0.2, "contact"),
    ],
)
def test_failures_bitwise(crowded, trial, model, delay, outcome):
    """Endings at a broken barrier: in the world's check, and inside an agent's integration from
    a stale view (reports made by agent.report from the kernel's bad step and state)."""
    sc = crowded[trial].with_overrides(peer_model=model, delay=delay, t_max=60.0)
    r = both(sc, round(delay / sc.H))
    assert r.ending.outcome == outcome
    if outcome == "prediction":
        assert r.ending.violation.detected_by != "world"


def test_bad_step_without_a_report_goes_on(crowded, monkeypatch):
    """Under 'predict' an agent's integration may leave the domain between two other robots: it
    reports nothing about its own robot, and the run goes on past that row, as the agents' does."""
    from trailerflock.agents import kernel

    stops: list[tuple[int, bool]] = []
    real = kernel.lockstep

    def spy(*args):
        k = real(*args)
        stops.append((k, bool((args[5] >= 0).any())))
        return k

    monkeypatch.setattr(kernel, "lockstep", spy)
    r = both(crowded[1].with_overrides(peer_model="predict", delay=0.5, t_max=60.0), 5)
    bad = [k for k, was_bad in stops if was_bad]
    assert bad and bad[0] < r.ending.tick  # a bad step that did not end the run


def test_obstacle_in_the_way(arrowhead):
    """The leader just short of obstacle 1, heading into it: its integration leaves the domain
    in period 1 (its report is in the row) and the world's check of row 1 ends the run."""
    d = S.to_dict(arrowhead)
    r1 = arrowhead.flock_params().radii[0]
    d["robots"][0]["start"].update(x=40 - 2.5 - r1 - 0.02, y=20.0, theta1=0.0, theta2=0.0, v=0.6)
    sc = S.from_dict(d)
    for model in fastpath.MODELS:
        for delay in (0.0, 0.2):
            r = both(sc.with_overrides(peer_model=model, delay=delay), round(delay / sc.H))
            assert r.ending.tick == 1 and r.ending.violation.detected_by == "world"


@pytest.fixture(scope="module")
def late(arrowhead) -> S.Scenario:
    """Arrowhead 150 ticks before it converges (its 'predict' run, the fast path's own)."""
    r = inprocess.run(arrowhead)
    assert r.ending.outcome == "converged"
    return with_start(arrowhead, r.arrays["state"][r.ending.tick - 150])


@pytest.mark.parametrize(
    "model, delay, outcome",
    [
        ("predict", 0.0, "converged"),
        ("hold", 0.0, "converged"),
        ("compensate", 0.0, "converged"),
        ("compensate", 0.2, "converged"),
        ("inflate", 0.2, "contact"),
        ("predict", 0.2, "contact"),  # close to rest, a stale view still steers into a peer
        ("hold", 0.2, "contact"),
    ],
)
def test_near_the_target_bitwise(late, model, delay, outcome):
    """Convergence (the kernel's pre-test near the target, then check_tick's), or not."""
    r = both(late.with_overrides(peer_model=model, delay=delay), round(delay / late.H))
    assert r.ending.outcome == outcome


@pytest.mark.parametrize("model", fastpath.MODELS)
@pytest.mark.parametrize("delay", [0.0, 0.1, 0.2])
def test_mild_plant_bitwise(arrowhead, model, delay):
    """The `mild` profile (OU disturbance, +-2 % gain, saturation): each agent's own row follows
    its plant (no step shared between agents, even at delay 0), the logged actuator output and
    disturbance and the P measured with them are the agents' bits."""
    sc = arrowhead.with_plant_file("mild").with_overrides(
        peer_model=model, delay=delay, t_max=25.0
    )
    r = both(sc, round(delay / sc.H))
    assert r.ending.outcome == "t_max" and r.summary["ticks"] == 250
    dist, P = r.arrays["disturbance"][:-1], r.arrays["power"][:-1]
    assert np.isfinite(dist).all() and (np.diff(dist, axis=0) != 0).all(axis=0).all()
    assert np.isfinite(P).all() and (P != 0).all()  # never "exact": the plant is not the model


PLANTS = {
    "lag": {"lag": 0.1, "disturbance_std": 0.02, "correlation_time": 1.0},
    "white": {"disturbance_std": 0.05, "correlation_time": 0.0},
    "bias": {"disturbance_bias": [0.01, -0.02, 0.005]},
    "saturation": {"saturation": 0.4, "gain_error": 0.05, "alternate": ["gain_error"]},
    "lengths": {"L1_error": 0.03, "L2_error": -0.03, "alternate": ["L1_error", "L2_error"]},
}


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("model, delay", [("predict", 0.0), ("hold", 0.1), ("compensate", 0.2),
                                          ("inflate", 0.1)])  # fmt: skip
def test_each_imperfection_bitwise(arrowhead, plant, model, delay):
    """Lag, white noise, a bias, saturation, and L1/L2 errors (the world's clearances in the true
    geometry, P with the true L1/2)."""
    sc = arrowhead.with_overrides(peer_model=model, delay=delay, t_max=25.0, **PLANTS[plant])
    assert not sc.robot_plant().moves_as_model
    r = both(sc, round(delay / sc.H))
    assert r.ending.outcome == "t_max" and "actuator" in r.arrays


@pytest.mark.parametrize("model, delay", [("predict", 0.0), ("hold", 0.0), ("compensate", 0.1),
                                          ("inflate", 0.2)])  # fmt: skip
def test_per_robot_plants_bitwise(arrowhead, model, delay):
    """[[plant.robots]] overrides: two robots with their own plants, the others ideal."""
    sc = arrowhead.with_plant(robots=[{"id": "A2", "gain_error": 0.05, "lag": 0.1},
                                      {"id": "A4", "disturbance_std": 0.03}])  # fmt: skip
    robots = sc.robot_plant().robots
    assert [r.ideal for r in robots] == [True, False, True, False, True, True][: sc.n]
    r = both(sc.with_overrides(peer_model=model, delay=delay, t_max=25.0), round(delay / sc.H))
    assert np.isfinite(r.arrays["disturbance"][:-1]).all()


@pytest.mark.parametrize(
    "model, delay, outcome",
    [("predict", 0.0, "constraint"), ("compensate", 0.1, "constraint"), ("hold", 0.2, "contact")],
)
def test_failure_under_a_plant_bitwise(arrowhead, model, delay, outcome):
    """A disturbance the flock does not tolerate: a dynamic bound broken after the first chunk
    (a contact early under 'hold')."""
    sc = arrowhead.with_overrides(
        peer_model=model, delay=delay, disturbance_std=0.2, correlation_time=1.0
    )
    r = both(sc, round(delay / sc.H))
    assert r.ending.outcome == outcome
    assert r.ending.tick > fastpath.CHUNK or model == "hold"


def test_realistic_without_pose_noise_bitwise(arrowhead):
    """Every imperfection of `realistic` but its pose noise, to its failure ending."""
    sc = arrowhead.with_plant_file("realistic").with_plant(pose_noise=[0.0] * 4)
    r = both(sc.with_overrides(peer_model="compensate", delay=0.1), 1)
    assert r.ending.outcome in rules.FAILURES


def test_stops_inside_a_chunk_keep_the_normals(crowded, monkeypatch):
    """The kernel stops at rows that need the stop rules and the run goes on (bad steps without
    a report): the normals of the periods it did not reach are the next chunk's, so the
    disturbance stays OwnPlant.xi()'s period by period. Prediction and contact endings."""
    from trailerflock.agents import kernel

    calls: list[tuple[int, int, int]] = []
    real = kernel.lockstep

    def spy(*args, **kw):
        k = real(*args, **kw)
        calls.append((args[15], args[16], k))
        return k

    monkeypatch.setattr(kernel, "lockstep", spy)
    for trial, outcome in ((15, "contact"), (30, "prediction")):
        calls.clear()
        sc = crowded[trial].with_plant_file("mild").with_overrides(
            peer_model="predict", delay=0.5, t_max=40.0
        )
        r = both(sc, 5)
        assert r.ending.outcome == outcome
        assert [c for c in calls[:-1] if c[2] < c[1]]  # stopped early, and went on


@pytest.mark.parametrize(
    "change",
    [
        {"drop": 0.05},
        {"drop": 1e-300},  # never drops, but the links are not ideal
        {"jitter": 0.1},
        {"range": 50.0},
        {"pose_noise": 0.001},
        {"pose_noise": 0.001, "disturbance_std": 0.01},
    ],
)
def test_other_cases_fall_back_to_the_agents(arrowhead, change):
    sc = arrowhead.with_overrides(delay=0.1, t_max=5.0, **change)
    assert fastpath.delay_ticks(sc) is None
    assert_same(inprocess.run(sc), inprocess.run(sc, fast=False, shortcut=False))


def test_realistic_falls_back_for_its_pose_noise(arrowhead):
    sc = arrowhead.with_plant_file("realistic").with_overrides(delay=0.1, t_max=3.0)
    assert sc.robot_plant().noisy and fastpath.delay_ticks(sc) is None
    assert_same(inprocess.run(sc), inprocess.run(sc, fast=False, shortcut=False))


def test_links_of_different_delays_fall_back(arrowhead):
    sc = arrowhead.with_overrides(t_max=5.0, delay=0.1).with_comm(
        links=[{"from": "A1", "to": "A2", "delay": 0.3}]
    )
    assert fastpath.delay_ticks(sc) is None
    same = arrowhead.with_overrides(t_max=5.0, delay=0.1).with_comm(
        links=[{"from": "A1", "to": "A2", "delay": 0.1}]
    )
    both(same, 1)


def test_should_stop_ends_at_a_chunk(arrowhead):
    """should_stop is asked after every chunk; what was logged is the agents' run so far."""
    sc = arrowhead.with_overrides(peer_model="compensate", delay=0.1, t_max=60.0)
    r = inprocess.run(sc, should_stop=lambda: True)
    assert r.ending.outcome == "interrupted" and r.ending.tick == fastpath.CHUNK
    ref = inprocess.run(sc.with_overrides(t_max=fastpath.CHUNK * sc.H), fast=False)
    for key, a in r.arrays.items():
        assert a.tobytes() == ref.arrays[key].tobytes(), key
