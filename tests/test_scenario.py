"""Scenario files: every validation case gives a clear error naming the field and the robot."""

from __future__ import annotations

import math

import pytest

from trailerflock import scenario as S


def err(data: dict) -> str:
    with pytest.raises(S.ScenarioError) as info:
        S.from_dict(data, source="test.toml")
    return str(info.value)


def test_builtins_load_and_roundtrip():
    assert "arrowhead" in S.builtin_names()
    for name in S.builtin_names():
        sc = S.load(name)
        again = S.loads(S.to_toml(sc), source="roundtrip")
        assert again == sc


def test_arrowhead_is_table1(arrowhead):
    sc = arrowhead
    assert sc.n == 6 and [o.radius for o in sc.obstacles] == [2.5, 2.5]
    assert sc.robots[1].start[4] == 0.9 and sc.robots[0].start[4] == 0.5
    assert sc.robots[0].start[5] == pytest.approx(math.pi / 360, rel=1e-15)
    assert [r.offset for r in sc.robots[1:]] == [(3, -2), (3, 2), (9, 0), (9, -4), (9, 4)]
    assert sc.gains.beta == 1e-5 and sc.gains.delta == (110, 10, 10)
    r1, r2 = sc.flock_params().radii
    assert r1 == pytest.approx(1.3601, abs=1e-4) and r2 == pytest.approx(1.2806, abs=1e-4)


def test_unknown_top_level_key(arrowhead_dict):
    arrowhead_dict["colour"] = "red"
    assert "unknown key(s) ['colour']" in err(arrowhead_dict)


def test_unknown_nested_key_names_robot(arrowhead_dict):
    arrowhead_dict["robots"][2]["start"]["z"] = 1.0
    msg = err(arrowhead_dict)
    assert "['z']" in msg and "robots[2].start" in msg


def test_missing_key(arrowhead_dict):
    del arrowhead_dict["robot"]["L2"]
    assert "'robot.L2' is missing" in err(arrowhead_dict)


def test_missing_start_field_names_robot(arrowhead_dict):
    del arrowhead_dict["robots"][3]["start"]["theta2"]
    msg = err(arrowhead_dict)
    assert "robots[3].start.theta2" in msg and "robot A4" in msg and "missing" in msg


def test_wrong_type(arrowhead_dict):
    arrowhead_dict["gains"]["alpha"] = "strong"
    assert "'gains.alpha' must be a number" in err(arrowhead_dict)


def test_wrong_type_bool_is_not_a_number(arrowhead_dict):
    arrowhead_dict["target"]["x"] = True
    assert "'target.x' must be a number" in err(arrowhead_dict)


def test_non_positive_length(arrowhead_dict):
    arrowhead_dict["robot"]["L1"] = 0.0
    assert "'robot.L1' must be positive" in err(arrowhead_dict)


def test_non_positive_radius(arrowhead_dict):
    arrowhead_dict["obstacles"][1]["radius"] = -2.5
    assert "'obstacles[1].radius' must be positive" in err(arrowhead_dict)


def test_non_positive_gain(arrowhead_dict):
    arrowhead_dict["gains"]["delta"] = [110.0, 0.0, 10.0]
    assert "'gains.delta[1]' must be positive" in err(arrowhead_dict)


def test_offsets_do_not_match_robots(arrowhead_dict):
    arrowhead_dict["formation"]["offsets"].pop()
    msg = err(arrowhead_dict)
    assert "'formation.offsets' has 4 entries but the scenario has 6 robots" in msg


def test_duplicate_ids(arrowhead_dict):
    arrowhead_dict["robots"][4]["id"] = "A2"
    msg = err(arrowhead_dict)
    assert "'robots[4].id'" in msg and "duplicates the id 'A2' of robots[1]" in msg


def test_start_touching_obstacle(arrowhead_dict):
    arrowhead_dict["robots"][1]["start"].update(x=40.0, y=17.0)
    msg = err(arrowhead_dict)
    assert "outside the domain of L" in msg and "robot A2: tractor touches obstacle 1" in msg


def test_start_touching_robot(arrowhead_dict):
    arrowhead_dict["robots"][2]["start"].update(y=13.0)
    msg = err(arrowhead_dict)
    assert "robots A1 and A3" in msg and "MO <= 0" in msg


def test_speed_at_limit(arrowhead_dict):
    arrowhead_dict["robots"][5]["start"]["v"] = 2.2
    msg = err(arrowhead_dict)
    assert "robot A6: violates |v| < v_max" in msg


def test_paper_misprint_speed_nine_is_refused(arrowhead_dict):
    """Table 1 prints v_i = 9 (erratum 6): far outside v_max = 2.2."""
    arrowhead_dict["robots"][1]["start"]["v"] = 9.0
    assert "robot A2: violates |v| < v_max" in err(arrowhead_dict)


def test_trailer_rate_at_limit(arrowhead_dict):
    arrowhead_dict["robots"][3]["start"]["omega2"] = -1.0
    assert "robot A4: violates |omega2| < omega2_max" in err(arrowhead_dict)


def test_bending_at_limit(arrowhead_dict):
    arrowhead_dict["robots"][0]["start"]["theta2"] = 1.5
    assert "robot A1: violates |theta2 - theta1| < theta_max" in err(arrowhead_dict)


def test_tractor_rate_limit_when_steering_bounded(arrowhead_dict):
    arrowhead_dict["limits"]["phi_max"] = 0.5  # v_max tan(0.5) / L1 = 0.601
    arrowhead_dict["robots"][2]["start"]["omega1"] = 0.7
    assert "robot A3: violates |omega1| < v_max/|rho_min|" in err(arrowhead_dict)


def test_steering_angle_above_right_angle(arrowhead_dict):
    arrowhead_dict["limits"]["phi_max"] = 2.0
    assert "'limits.phi_max' must be in (0, pi/2]" in err(arrowhead_dict)


def test_H_must_be_multiple_of_dt(arrowhead_dict):
    arrowhead_dict["run"]["H"] = 0.05
    arrowhead_dict["run"]["dt"] = 0.02
    assert "'run.H' = 0.05 must be a whole multiple of 'run.dt' = 0.02" in err(arrowhead_dict)


def test_unknown_peer_model(arrowhead_dict):
    arrowhead_dict["comm"]["peer_model"] = "telepathy"
    msg = err(arrowhead_dict)
    assert f"'comm.peer_model' must be one of {list(S.PEER_MODELS)}, got 'telepathy'" in msg
    assert "'predict', 'hold'" in msg


def test_link_naming_unknown_robot(arrowhead_dict):
    arrowhead_dict["comm"]["links"] = [{"from": "A1", "to": "A9", "delay": 0.2}]
    assert "'comm.links[0].to' names robot 'A9', which is not in the scenario" in err(
        arrowhead_dict
    )


def test_not_toml():
    with pytest.raises(S.ScenarioError, match="not valid TOML"):
        S.loads("name = [", source="broken.toml")


def test_unknown_scenario_name():
    with pytest.raises(S.ScenarioError, match="no scenario named 'nowhere'"):
        S.load("nowhere")


def test_per_link_overrides(arrowhead_dict):
    arrowhead_dict["comm"].update(delay=0.2, drop=0.1)
    arrowhead_dict["comm"]["links"] = [{"from": "A1", "to": "A2", "delay": 0.5, "drop": 0.0}]
    comm = S.from_dict(arrowhead_dict).comm_model()
    assert comm.link(0, 1).delay == 5 and comm.link(0, 1).drop == 0.0
    assert comm.link(1, 0).delay == 2 and comm.link(1, 0).drop == 0.1


def test_strict_delay(arrowhead):
    sc = arrowhead.with_overrides(delay=0.25)
    assert sc.comm_model().link(0, 1).delay == 2  # rounds to ticks (0.25/0.1 -> 2)
    with pytest.raises(S.ScenarioError, match="not a whole multiple of H"):
        sc.comm_model(strict=True)
