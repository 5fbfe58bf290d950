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


@pytest.mark.parametrize(
    "bad",
    ["A 3/x*", "x" * 300, "x" * 33, "", "../up", "a.b", "A:1", "Ü1", "a\nb", "a*", 7, ["A1"]],
)
def test_a_robot_id_must_be_safe_as_a_file_name_and_a_key(arrowhead_dict, bad):
    """An id names logs/agent-<ID>.log, client-agent-<ID>.json5 and a Zenoh user: 1-32 of
    [A-Za-z0-9_-], refused otherwise with the field and the (shortened) value named."""
    arrowhead_dict["robots"][2]["id"] = bad
    msg = err(arrowhead_dict)
    assert "'robots[2].id'" in msg, msg
    assert len(msg) < 250 and "\n" not in msg, msg
    if isinstance(bad, str) and bad:
        assert "must be 1-32 letters, digits, '_' or '-'" in msg, msg
        assert repr(bad)[:40] in msg, msg


def test_every_id_of_the_builtins_and_unusual_safe_ids_are_accepted(arrowhead_dict):
    for name in S.builtin_names():
        assert all(S.format.ROBOT_ID.fullmatch(rid) for rid in S.load(name).ids), name
    ids = ["robot_3-b", "x" * 32, "0", "-", "_", "Z9"]
    for robot, rid in zip(arrowhead_dict["robots"], ids, strict=True):
        robot["id"] = rid
    assert S.from_dict(arrowhead_dict).ids == ids


def test_a_link_naming_a_huge_id_is_one_short_line(arrowhead_dict):
    arrowhead_dict["comm"]["links"] = [{"from": "A1", "to": "y" * 100_000}]
    msg = err(arrowhead_dict)
    assert "'comm.links[0].to' names robot 'yyy" in msg and len(msg) < 200, msg


@pytest.mark.parametrize(
    "text,reason",
    [
        ("-" * 100_000 + "1", "(100001 characters, at most 200)"),
        ("1" + " " * 200, "(201 characters, at most 200)"),
        ("-" * 33 + "1", "(33 operators nested, at most 32)"),
        ("(" * 40 + "1" + "+1)" * 40, "(40 operators nested, at most 32)"),
    ],
)
def test_an_expression_is_bounded_before_it_is_parsed(arrowhead_dict, text, reason):
    arrowhead_dict["robots"][1]["start"]["v"] = text
    msg = err(arrowhead_dict)
    assert "'robots[1].start.v' (robot A2) must be a number or a short expression" in msg, msg
    assert msg.endswith(reason) and len(msg) < 250, msg


@pytest.mark.parametrize(
    "text,value",
    [
        ("pi/360", math.pi / 360),
        ("pi/2", math.pi / 2),
        ("-" * 32 + "1", 1.0),  # as deep as allowed
        ("1." + "0" * 198, 1.0),  # as long as allowed
        ("2*pi/720 + 0", math.pi / 360),
        ("(((1e-3)))", 1e-3),
    ],
)
def test_expressions_within_the_limits_still_work(arrowhead_dict, text, value):
    arrowhead_dict["robots"][0]["start"]["omega1"] = text
    assert S.from_dict(arrowhead_dict).robots[0].start[5] == pytest.approx(value, rel=1e-15)


@pytest.mark.parametrize("text", ["9**9**9**9", "pi/0", "1e999", "(-8)**0.5", "x", "__import__"])
def test_hostile_expressions_short_enough_are_one_line(arrowhead_dict, text):
    arrowhead_dict["robots"][1]["start"]["v"] = text
    msg = err(arrowhead_dict)
    assert "'robots[1].start.v' (robot A2) must be" in msg and len(msg) < 200, msg
