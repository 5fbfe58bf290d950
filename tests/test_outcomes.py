"""Each ending kind from a constructed case, named in the summary (world/rules.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trailerflock.agents.stepping import Stepper
from trailerflock.agents.violations import Violation, agent_violations
from trailerflock.world import rules
from trailerflock.world.trajectory import TrajectoryLog, summarize


def end(sc, state, reports=(), exact=False) -> tuple[rules.Ending | None, dict]:
    """check_tick at tick 1 on `state`, and the summary.json a run ending there writes."""
    p = sc.flock_params()
    st = Stepper(p, sc.dt, sc.substeps)
    clear = st.clearances(state)
    ending = rules.check_tick(1, sc.H, state, clear, p, sc.ids, 10**6, reports, exact=exact)
    if ending is None:
        return None, {}
    log = TrajectoryLog(sc.n)
    start = sc.start_state()
    log.append(0.0, start, st.lyapunov(start), st.clearances(start))
    log.applied(np.zeros((sc.n, 3)))
    log.append(sc.H, state, 0.0, clear)
    summary = summarize(log.arrays(np.zeros((sc.n, 3))), ending, sc, wall_s=1.0, mode="test")
    return ending, json.loads(json.dumps(summary))


def test_world_contact_between_two_robots(arrowhead):
    s = arrowhead.start_state()
    s[1, :2] = s[2, :2] + (0.1, 0.0)
    ending, summary = end(arrowhead, s)
    assert summary["outcome"] == "contact"
    v = summary["violation"]
    assert v["kind"] == "contact" and v["robots"] == ["A2", "A3"] and v["detected_by"] == "world"
    assert v["bodies"] == ["tractor", "tractor"] and v["value"] < 0 and v["t"] == arrowhead.H
    assert (v["x"], v["y"]) == pytest.approx((s[2, 0] + 0.05, s[2, 1]))
    assert Violation.from_dict(v) == ending.violation


def test_world_constraint_names_the_bound(arrowhead):
    s = arrowhead.start_state()
    s[3, 4] = 1.1 * arrowhead.limits.v_max
    _, summary = end(arrowhead, s)
    assert summary["outcome"] == "constraint"
    assert summary["violation"]["constraint"] == "|v| < v_max"
    assert summary["violation"]["robots"] == ["A4"]


def test_not_finite(arrowhead):
    s = arrowhead.start_state()
    s[2, 0] = math.nan
    _, summary = end(arrowhead, s)
    assert summary["outcome"] == "not_finite" and summary["violation"]["robots"] == ["A3"]


def test_own_robot_on_an_obstacle_inside_an_agent_integration_is_a_contact(arrowhead):
    p = arrowhead.flock_params()
    bad = arrowhead.start_state()
    o = arrowhead.obstacles[0]
    bad[1, :2] = (o.x, o.y - o.radius)  # A2's tractor on the rim of obstacle 1
    reports = agent_violations(bad, p, arrowhead.ids, 1, 0.04)
    assert reports and {(v.kind, v.obstacle, v.detected_by) for v in reports} == {
        ("contact", 1, "A2")
    }
    assert "tractor" in {v.bodies[0] for v in reports}
    _, summary = end(arrowhead, arrowhead.start_state(), reports)
    assert summary["outcome"] == "contact"
    assert "inside A2's integration" in summary["reason"]
    assert summary["violation"]["t"] == 0.04


def test_agent_constraint(arrowhead):
    rep = [Violation("constraint", ("A3",), constraint="|v| < v_max", t=0.06, detected_by="A3")]
    _, summary = end(arrowhead, arrowhead.start_state(), rep)
    assert summary["outcome"] == "constraint" and summary["violation"]["detected_by"] == "A3"


def test_robot_overlap_in_a_stale_prediction_is_a_prediction_ending(arrowhead):
    touch = Violation("contact", ("A2", "A3"), ("trailer", "trailer"), t=0.08, detected_by="A2")
    _, summary = end(arrowhead, arrowhead.start_state(), [touch], exact=False)
    assert summary["outcome"] == "prediction"
    assert "A2's prediction" in summary["reason"]
    _, summary = end(arrowhead, arrowhead.start_state(), [touch], exact=True)
    assert summary["outcome"] == "contact"  # every view current: the prediction is the truth


def test_a_true_contact_outranks_a_prediction_in_the_same_period(arrowhead):
    reports = [
        Violation("contact", ("A2", "A3"), ("tractor", "tractor"), t=0.02, detected_by="A2"),
        Violation("contact", ("A5",), ("trailer",), 2, t=0.08, detected_by="A5"),
    ]
    ending, summary = end(arrowhead, arrowhead.start_state(), reports)
    assert summary["outcome"] == "contact" and summary["violation"]["robots"] == ["A5"]
    assert [v.robots for v in ending.violations] == [("A5",), ("A2", "A3")]


def test_views_exact():
    assert rules.views_exact("predict", np.zeros(3, int))
    assert rules.views_exact("compensate", np.zeros(3, int))
    assert not rules.views_exact("hold", np.zeros(3, int))
    assert not rules.views_exact("predict", np.array([0, 1, 0]))
