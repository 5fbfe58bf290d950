"""The world in a plant that differs from the model (model.md §9): contacts in the true
geometry (world/truth.py), the power P and the plant arrays the lockstep logs, the summary."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trailerflock.agents import kernel
from trailerflock.agents.plant import Plant, RobotPlant, dissipation, power, true_geometry
from trailerflock.agents.violations import Clearances, true_violations, violations
from trailerflock.world import rules, truth
from trailerflock.world.assembler import Row
from trailerflock.world.lockstep import Lockstep
from trailerflock.world.trajectory import TrajectoryLog, plant_summary

SCALE = np.array([3.0, 3.0, 1.0, 1.0, 0.5, 0.5, 0.5])


def states(sc, rng, count: int, spread: float):
    s0 = sc.start_state()
    for _ in range(count):
        yield s0 + rng.normal(size=s0.shape) * SCALE * rng.uniform(0, spread)


@pytest.mark.parametrize("name", ["arrowhead", "double_platoon", "line", "column"])
def test_clearances_with_nominal_geometry_are_the_kernels(name):
    from trailerflock.scenario import load

    sc = load(name)
    p = sc.flock_params()
    packed, obst = p.packed()[0], p.packed()[3]
    g = truth.nominal_geometry(packed, sc.n)
    np.testing.assert_array_equal(g, true_geometry(p, Plant.ideal_for(sc.n)))
    rng = np.random.default_rng(7)
    seen = {"feasible": 0, "infeasible": 0}
    cases = [*states(sc, rng, 150, 0.05), *states(sc, rng, 150, 3.0)]
    for k in range(20):  # a NaN somewhere: the kernel skips it in distances, keeps it in margins
        s = sc.start_state()
        s[k % sc.n, k % 7] = math.nan
        cases.append(s)
    for s in cases:
        want = kernel.clearances(s, packed, obst)
        got = truth.clearances(s, g, packed, obst)
        idx = [1, 2, 3, 5, 6, 7, 8, 10, 11]
        np.testing.assert_array_equal(got[idx], want[idx])
        np.testing.assert_allclose(got[[0, 4, 9]], want[[0, 4, 9]], rtol=0, atol=1e-12)
        if np.isfinite(s).all():
            seen["feasible" if Clearances.from_array(want).inside else "infeasible"] += 1
    assert min(seen.values()) > 20, seen


def test_true_violations_with_nominal_geometry_are_the_nominal_ones(arrowhead):
    p = arrowhead.flock_params()
    g = true_geometry(p, Plant.ideal_for(arrowhead.n))
    rng = np.random.default_rng(3)
    found = 0
    for s in states(arrowhead, rng, 100, 3.0):
        want = violations(s, p, arrowhead.ids)
        got = true_violations(s, p, g, arrowhead.ids)
        assert got == want
        found += len(want)
    assert found > 50


def near_miss(sc):
    """A2 beside A3 on the side away from A1, 0.05 m of nominal clearance between their tractors
    (same headings)."""
    p = sc.flock_params()
    s = sc.start_state()
    s[1, 2:4] = s[2, 2:4]
    r1 = p.radii[0]
    side = np.array([-math.sin(s[2, 2]), math.cos(s[2, 2])])
    s[1, :2] = s[2, :2] - (2 * r1 + 0.05) * side
    return s


def test_a_longer_tractor_touches_where_the_nominal_check_sees_a_gap(arrowhead):
    sc, p = arrowhead, arrowhead.flock_params()
    s = near_miss(sc)
    packed, _, _, obst = p.packed()
    nominal = Clearances.from_array(kernel.clearances(s, packed, obst))
    assert nominal.inside and nominal.robot == pytest.approx(0.05)
    plant = Plant((RobotPlant(), RobotPlant(L1_error=0.1), *[RobotPlant()] * (sc.n - 2)))
    g = true_geometry(p, plant)
    assert g[1, 2] > p.radii[0] + 0.05  # A2's true r1 is larger by more than the gap
    true = Clearances.from_array(truth.clearances(s, g, packed, obst))
    assert true.robot < 0 and (true.robot_i, true.body_i, true.robot_j, true.body_j) == (1, 0, 2, 0)
    assert true.robot == pytest.approx(0.05 - (g[1, 2] - p.radii[0]))
    # the records: the nominal check finds nothing, the true one names A2's and A3's tractors
    assert violations(s, p, sc.ids) == []
    (v,) = [v for v in true_violations(s, p, g, sc.ids) if v.kind == "contact"]
    assert (v.robots, v.bodies, v.value < 0) == (("A2", "A3"), ("tractor", "tractor"), True)
    # and the lockstep ends the run there only with the true geometry
    for book, outcome in ((Lockstep(sc), None), (Lockstep(sc, plant), "contact")):
        book.start()
        n = sc.n
        row = Row(1, sc.H, s, np.zeros((n, 3)), np.zeros(n, np.int64), [])
        ending = book.take(row)
        assert (ending.outcome if ending else None) == outcome
        if ending:
            assert ending.violation.robots == ("A2", "A3") and ending.violation.t == sc.H
            assert book.log.clearance[-1][1] == true.robot


def test_without_mismatch_the_lockstep_measures_with_the_kernel(arrowhead):
    book = Lockstep(arrowhead, Plant((RobotPlant(gain_error=(0.1, 0, 0)),) * arrowhead.n))
    assert book.geometry is None and book.half_l1 is None and book.carries_plant
    s = near_miss(arrowhead)
    assert np.array_equal(book.clearances(s), book.stepper.clearances(s))


def rows(sc, count: int, plant_rows: bool, seed: int = 0):
    """Rows 1..count: a slow drift of the start state, sigma of the law plus an offset, and
    (plant_rows) actuator and disturbance."""
    rng = np.random.default_rng(seed)
    n = sc.n
    s = sc.start_state()
    out = []
    for k in range(1, count + 1):
        s = s + rng.normal(scale=1e-3, size=s.shape)
        sigma = rng.normal(scale=0.1, size=(n, 3))
        plant = rng.normal(size=(n, 6)) if plant_rows else None
        age = np.ones(n, np.int64)  # stale views: their sigma is not the law's at the true flock
        out.append(Row(k, k * sc.H, s.copy(), sigma, age, [], plant=plant))
    return out


def test_power_of_an_ideal_plant_and_of_the_applied_sigma(arrowhead):
    sc = arrowhead
    book = Lockstep(sc)
    book.start()
    packed = book.stepper.packed
    s0 = sc.start_state()
    exact = Row(1, sc.H, s0, kernel.sigma(s0, *packed), np.zeros(sc.n, np.int64), [])
    book.take(exact)
    assert book.log.power == [0.0]  # the law's own sigma at the true state: nothing fed in
    later = rows(sc, 5, plant_rows=False)
    for row in later:
        before = book.log.state[-1]
        book.take(row)
        assert book.log.power[-1] == power(before, row.sigma, None, packed) != 0.0
    a = book.arrays()
    assert a["power"].shape == (7,) and math.isnan(a["power"][-1])
    assert a["power"][0] == 0.0 and np.array_equal(a["power"][1:-1], book.log.power[1:])
    want = [dissipation(s, sc.flock_params().delta) for s in a["state"]]
    np.testing.assert_array_equal(a["dissipation"], want)
    assert "actuator" not in a and "disturbance" not in a


def test_power_uses_the_plant_rows_and_the_true_half_l1(arrowhead):
    sc = arrowhead
    n = sc.n
    disturbed = RobotPlant(disturbance_std=(0.1, 0.1, 0.1), L1_error=0.02)
    plant = Plant((RobotPlant(lag=0.2), disturbed, *[RobotPlant()] * (n - 2)), seed=4)
    book = Lockstep(sc, plant)
    assert book.carries_plant
    np.testing.assert_array_equal(book.half_l1, true_geometry(sc.flock_params(), plant)[:, 0])
    book.start()
    given = rows(sc, 8, plant_rows=True, seed=1)
    for row in given:
        before = book.log.state[-1]
        book.take(row)
        accel = row.plant[:, :3] + row.plant[:, 3:]
        want = power(before, accel, book.half_l1, book.stepper.packed)
        assert book.log.power[-1] == want
        assert want != power(before, accel, None, book.stepper.packed)  # the lengths count
    a = book.arrays()
    assert a["actuator"].shape == a["disturbance"].shape == (9, n, 3)
    for k, row in enumerate(given):
        assert np.array_equal(a["actuator"][k], row.plant[:, :3])
        assert np.array_equal(a["disturbance"][k], row.plant[:, 3:])
    assert np.isnan(a["actuator"][-1]).all() and np.isnan(a["disturbance"][-1]).all()

    summary = plant_summary(a, plant, sc.ids)
    assert summary["power_max"] == np.nanmax(a["power"])
    assert summary["lyapunov_max_rise"] == np.max(np.diff(a["lyapunov"]))
    # only A2 is disturbed: its realised mean and std over the logged first-step values
    w = np.array([r.plant[1, 3:] for r in given])
    assert list(summary["disturbance_mean"]) == ["A2"]
    np.testing.assert_allclose(summary["disturbance_mean"]["A2"], w.mean(axis=0), rtol=1e-15)
    np.testing.assert_allclose(summary["disturbance_std"]["A2"], w.std(axis=0), rtol=1e-15)
    settings = summary["plant"]
    assert settings["ideal"] is False and settings["seed"] == 4
    assert settings["robots"]["A2"]["disturbance_std"] == [0.1, 0.1, 0.1]
    assert settings["robots"]["A1"]["lag"] == 0.2
    assert settings["robots"]["A3"]["saturation"] == [None, None, None]  # no limit
    json.dumps(summary, allow_nan=False)  # plain JSON


def test_the_summary_of_an_ideal_plant(arrowhead):
    log = TrajectoryLog(arrowhead.n)
    s = arrowhead.start_state()
    log.append(0.0, s, 2.0, np.ones(12))
    summary = plant_summary(log.arrays(), Plant.ideal_for(arrowhead.n), arrowhead.ids)
    assert summary == {"plant": {"ideal": True}, "power_max": None, "lyapunov_max_rise": 0.0}


def test_summarize_carries_the_plant_fields(arrowhead):
    from trailerflock.experiment import inprocess

    sc = arrowhead.with_overrides(t_max=2.0, delay=0.1, peer_model="hold")
    res = inprocess.run(sc)
    s, a = res.summary, res.arrays
    assert s["plant"] == {"ideal": True} and "disturbance_mean" not in s
    assert s["power_max"] == np.nanmax(a["power"]) > 0  # the stale views feed power in
    assert s["lyapunov_max_rise"] == np.max(np.diff(a["lyapunov"]))


def test_check_tick_with_geometry_on_a_non_finite_state(arrowhead):
    p = arrowhead.flock_params()
    s = arrowhead.start_state()
    s[3, 1] = math.inf
    g = true_geometry(p, Plant.ideal_for(arrowhead.n))
    clear = truth.clearances(s, g, *[p.packed()[k] for k in (0, 3)])
    ending = rules.check_tick(1, 0.1, s, clear, p, arrowhead.ids, 10, geometry=g)
    assert ending.outcome == "not_finite" and ending.violation.robots == ("A4",)


@pytest.mark.parametrize("name", ["arrowhead", "column"])
def test_kernel_clearances_in_a_mismatched_geometry_are_the_numpy_reference(name):
    """The world's check (kernel.clearances with a geometry) against truth.clearances, the numpy
    reference, with every robot's lengths off by up to 5 %."""
    from trailerflock.scenario import load

    sc = load(name)
    p = sc.flock_params()
    packed, obst = p.packed()[0], p.packed()[3]
    rng = np.random.default_rng(11)
    errors = [
        {"L1_error": float(a), "L2_error": float(b)} for a, b in rng.uniform(-0.05, 0.05, (sc.n, 2))
    ]
    plant = Plant(tuple(RobotPlant(**e) for e in errors))
    g = true_geometry(p, plant)
    assert not np.array_equal(g, truth.nominal_geometry(packed, sc.n))
    differ = 0
    for s in [*states(sc, rng, 150, 0.05), *states(sc, rng, 150, 3.0)]:
        want = truth.clearances(s, g, packed, obst)
        got = kernel.clearances(s, packed, obst, g)
        idx = [1, 2, 3, 5, 6, 7, 8, 10, 11]
        np.testing.assert_array_equal(got[idx], want[idx])
        np.testing.assert_allclose(got[[0, 4, 9]], want[[0, 4, 9]], rtol=0, atol=1e-12)
        differ += not np.allclose(got, kernel.clearances(s, packed, obst))
    assert differ > 100
