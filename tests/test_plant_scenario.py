"""The scenario's [plant] section (issue 16): read, resolved per robot, written back, refused
with one error naming the field and the robot; the plant flags of the command line."""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

import trailerflock
from trailerflock import scenario as S
from trailerflock.agents.plant import IDEAL, Plant, RobotPlant
from trailerflock.agents.violations import violations
from trailerflock.experiment import cli

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--inprocess", "--no-record", "--quiet"]

FULL = {  # every key, per-robot overrides and alternation
    "seed": 7,
    "disturbance_std": [0.02, 0.01, 0.01],
    "disturbance_bias": 0.001,
    "correlation_time": 0.5,
    "lag": 0.1,
    "gain_error": 0.02,
    "saturation": [1.5, math.inf, 0.8],
    "L1_error": 0.01,
    "L2_error": -0.01,
    "pose_noise": [0.01, 0.01, 0.002, 0.002, 0.001, 0.0, 0.0],
    "alternate": ["gain_error", "L1_error"],
    "robots": [
        {"id": "A2", "gain_error": [0.03, -0.01, 0.0], "lag": 0.2},
        {"id": "A5", "pose_noise": 0.05, "L2_error": 0.02},
    ],
}


def err(data: dict) -> str:
    with pytest.raises(S.ScenarioError) as info:
        S.from_dict(data, source="test.toml")
    return str(info.value)


def with_plant(arrowhead_dict: dict, plant: dict) -> dict:
    data = copy.deepcopy(arrowhead_dict)
    data["plant"] = copy.deepcopy(plant)
    return data


# ---------------------------------------------------------------- absent, read, resolved


def test_no_section_is_the_ideal_plant_and_writes_nothing():
    for name in S.builtin_names():
        sc = S.load(name)
        assert sc.plant == S.PlantSpec() and sc.plant.is_default
        assert sc.robot_plant() == Plant.ideal_for(sc.n) and sc.robot_plant().ideal
        assert "plant" not in sc.to_dict() and "[plant" not in sc.to_toml()
    text = subprocess.run(
        [sys.executable, "-c", "from trailerflock.scenario import load;"
         " s=load('arrowhead'); print(s.to_toml())"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert "plant" not in text and "[comm]" in text


def test_an_empty_or_all_zero_section_is_the_ideal_plant(arrowhead_dict):
    for plant in ({}, {"lag": 0, "gain_error": [0, 0, 0], "saturation": math.inf}):
        sc = S.from_dict(with_plant(arrowhead_dict, plant))
        assert sc.robot_plant() == Plant.ideal_for(6)
        assert sc.robot_plant().robots[0] is not None and sc.robot_plant().ideal


def test_section_resolved_per_robot_with_overrides_and_alternation(arrowhead_dict):
    sc = S.from_dict(with_plant(arrowhead_dict, FULL))
    plant = sc.robot_plant()
    assert plant.seed == 7 and len(plant.robots) == 6
    a1, a2, a3, a4, a5, a6 = plant.robots
    assert a1 == RobotPlant(
        disturbance_bias=(0.001,) * 3,
        disturbance_std=(0.02, 0.01, 0.01),
        correlation_time=0.5,
        lag=0.1,
        gain_error=(0.02,) * 3,
        saturation=(1.5, math.inf, 0.8),
        L1_error=0.01,
        L2_error=-0.01,
        pose_noise=(0.01, 0.01, 0.002, 0.002, 0.001, 0.0, 0.0),
    )
    # robot k (from 0) gets -value for odd k on the `alternate` keys, +value for even k
    assert [r.L1_error for r in plant.robots] == [0.01, -0.01] * 3
    assert a3.gain_error == a5.gain_error == (0.02,) * 3 and a4.gain_error == a6.gain_error
    assert a4.gain_error == (-0.02,) * 3 and a4.L2_error == -0.01  # not alternated
    # an override wins as written, not alternated; the others keep the section's values
    assert a2.gain_error == (0.03, -0.01, 0.0) and a2.lag == 0.2 and a2.L1_error == -0.01
    assert a5.pose_noise == (0.05,) * 4 + (0.0,) * 3 and a5.L2_error == 0.02
    assert a5.lag == 0.1 and a6 == dataclasses.replace(a4)
    assert a1.disturbance_bias == a2.disturbance_bias  # a key not in `alternate`
    assert plant.mismatched and not plant.moves_as_model and plant.noisy


def test_alternated_zero_stays_positive_zero(arrowhead_dict):
    sc = S.from_dict(with_plant(arrowhead_dict, {"lag": 0.1, "alternate": ["gain_error"]}))
    for r in sc.robot_plant().robots:
        assert all(math.copysign(1.0, g) == 1.0 for g in r.gain_error)


def test_pose_noise_forms(arrowhead_dict):
    for value, want in (
        (0.1, (0.1,) * 4 + (0.0,) * 3),
        ([0.1, 0.2, 0.01, 0.02], (0.1, 0.2, 0.01, 0.02, 0.0, 0.0, 0.0)),
        ([1, 2, 3, 4, 5, 6, 7], (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)),
    ):
        sc = S.from_dict(with_plant(arrowhead_dict, {"pose_noise": value}))
        assert all(r.pose_noise == want for r in sc.robot_plant().robots)


def test_round_trip_toml_and_dict(arrowhead_dict):
    sc = S.from_dict(with_plant(arrowhead_dict, FULL))
    text = sc.to_toml()
    assert "[plant]" in text and "saturation = [" in text
    for again in (S.loads(text, "roundtrip"), S.from_dict(sc.to_dict())):
        assert again == sc and again.robot_plant() == sc.robot_plant()
    assert S.loads(text).to_toml() == text  # a fixed point
    written = tomllib.loads(text)["plant"]
    assert written["gain_error"] == 0.02 and written["pose_noise"][4] == 0.001
    assert written["robots"][1] == {"id": "A5", "L2_error": 0.02, "pose_noise": 0.05}


def test_run_folder_scenario_reloads_to_an_equal_plant(line, tmp_path):
    sc = line.with_time(t_max=0.3).with_plant(
        lag=0.1, gain_error=0.02, alternate=["gain_error"], robots=[{"id": "A3", "L1_error": 0.01}]
    )
    res = trailerflock.run(sc, out=tmp_path / "r", record=False)
    again = S.load(res.folder / "scenario.toml")
    assert again == sc and again.robot_plant() == sc.robot_plant()


@pytest.fixture(scope="module")
def line() -> S.Scenario:
    return S.load("line")


# ---------------------------------------------------------------- copies


def test_with_plant_keeps_replaces_and_validates(arrowhead):
    sc = arrowhead.with_plant(lag=0.1, gain_error=[0.01, 0.02, 0.03], robots=[{"id": "A3"}])
    assert sc.plant.lag == 0.1 and sc.plant.gain_error == (0.01, 0.02, 0.03)
    kept = sc.with_plant(lag=None, pose_noise=0.01, seed=np.int64(3))
    assert kept.plant.lag == 0.1 and kept.plant.seed == 3 and kept.plant.robots == sc.plant.robots
    over = sc.with_plant(robots=[S.PlantOverride(id="A2", lag=0.3)])
    assert [o.id for o in over.plant.robots] == ["A2"] and over.robot_plant().robots[1].lag == 0.3
    assert over.with_plant(robots=[]).plant.robots == ()
    assert arrowhead.plant.is_default  # a copy: the original is unchanged
    assert sc.with_comm(delay=0.2).plant == sc.plant and sc.with_time(t_max=9).plant == sc.plant
    with pytest.raises(S.ScenarioError, match=r"unknown key\(s\) \['lagg'\] in 'plant'"):
        sc.with_plant(lagg=0.1)
    with pytest.raises(S.ScenarioError, match="'plant.lag' must not be negative"):
        sc.with_plant(lag=-0.1)


def test_with_overrides_routes_plant_keys(arrowhead):
    sc = arrowhead.with_overrides(t_max=5, delay=0.2, seed=4, lag=0.1, plant_seed=9)
    assert sc.t_max == 5 and sc.comm.delay == 0.2 and sc.comm.seed == 4
    assert sc.plant.lag == 0.1 and sc.plant.seed == 9
    assert arrowhead.with_overrides(delay=0.1).plant.is_default


def test_plant_file_and_the_realistic_profile(arrowhead, tmp_path):
    assert "realistic" in S.plant_profiles()
    for name in S.builtin_names():
        sc = S.load(name).with_plant_file("realistic")
        plant = sc.robot_plant()
        assert not plant.ideal and plant.robots[0].lag > 0
        signs = [np.sign(r.gain_error[0]) for r in plant.robots]
        assert signs == [(-1) ** k for k in range(sc.n)], name
        assert S.loads(sc.to_toml()) == sc
    path = tmp_path / "mine.toml"
    path.write_text(tomli_w.dumps({"plant": {"lag": 0.2, "robots": [{"id": "A4", "lag": 0.3}]}}))
    sc = arrowhead.with_plant(gain_error=0.1).with_plant_file(path)
    assert sc.plant.gain_error == (0.0,) * 3, "the file's section replaces the scenario's"
    assert [r.lag for r in sc.robot_plant().robots] == [0.2, 0.2, 0.2, 0.3, 0.2, 0.2]


@pytest.mark.parametrize(
    "content,needle",
    [
        ({"plant": {"lag": 0.1}, "robot": {}}, "only a [plant] table, got the keys ['robot']"),
        ({"plnt": {}}, "must hold only a [plant] table"),
        ({"plant": {"lag": -1.0}}, "'plant.lag' must not be negative"),
        ({"plant": {"robots": [{"id": "B9"}]}}, "'plant.robots[0].id' names robot 'B9'"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[plant\nlag = ", "not valid TOML"),
    ],
)
def test_bad_plant_file_names_the_file(arrowhead, tmp_path, content, needle):
    path = tmp_path / "bad.toml"
    path.write_bytes(content if isinstance(content, bytes) else tomli_w.dumps(content).encode())
    with pytest.raises(S.ScenarioError) as info:
        arrowhead.with_plant_file(path)
    assert needle in str(info.value) and str(path) in str(info.value)
    with pytest.raises(S.ScenarioError, match="no plant profile named 'nosuch'"):
        arrowhead.with_plant_file("nosuch")


# ---------------------------------------------------------------- refused


BAD = [  # (the [plant] section, field, robot or None, words)
    ({"disturbance_std": -0.1}, "plant.disturbance_std", None, "must not be negative"),
    ({"disturbance_std": [0.1, -0.1, 0.0]}, "plant.disturbance_std[1]", None, "not be negative"),
    ({"lag": -0.01}, "plant.lag", None, "must not be negative"),
    ({"lag": 0.005}, "plant.lag", "A1", "shorter than half the RK4 step"),
    ({"robots": [{"id": "A3", "lag": 0.001}]}, "plant.lag", "A3", "shorter than half"),
    ({"correlation_time": -1.0}, "plant.correlation_time", None, "must not be negative"),
    ({"pose_noise": -0.01}, "plant.pose_noise", None, "must not be negative"),
    ({"pose_noise": [0.1, 0.1, 0.0, 0.0, 0.0, -1.0, 0.0]}, "plant.pose_noise[5]", None, "negative"),
    ({"gain_error": -1.0}, "plant.gain_error", None, "must be greater than -1"),
    ({"gain_error": [0.0, -1.5, 0.0]}, "plant.gain_error[1]", None, "greater than -1"),
    ({"saturation": 0.0}, "plant.saturation", None, "must be positive"),
    ({"saturation": [1.0, 1.0, -math.inf]}, "plant.saturation[2]", None, "must be finite"),
    ({"L1_error": -1.0}, "plant.L1_error", None, "must be greater than -1"),
    ({"L2_error": -1.0}, "plant.L2_error", None, "must be greater than -1"),
    ({"L2_error": -0.95}, "plant.L2_error", "A1", "too short for the hitch"),
    ({"lag": math.nan}, "plant.lag", None, "must be finite"),
    ({"lag": "fast"}, "plant.lag", None, "must be a number"),
    ({"lag": [0.1, 0.2]}, "plant.lag", None, "must be a number"),
    ({"seed": -1}, "plant.seed", None, "must be an integer in [0, 2**63)"),
    ({"seed": 1.5}, "plant.seed", None, "must be an integer"),
    ({"gain_error": [0.1, 0.2]}, "plant.gain_error", None, "must be a number or a list of 3"),
    ({"disturbance_bias": [1, 2, 3, 4]}, "plant.disturbance_bias", None, "a list of 3 numbers"),
    ({"pose_noise": [0.1, 0.1, 0.1]}, "plant.pose_noise", None, "a list of 4 or 7 numbers"),
    ({"colour": "red"}, "plant", None, "unknown key(s) ['colour']"),
    ({"alternate": ["lag"]}, "plant.alternate", None, "must be a list of keys from"),
    ({"alternate": "gain_error"}, "plant.alternate", None, "must be a list of keys from"),
    ({"alternate": ["L1_error", "L1_error"]}, "plant.alternate", None, "names a key twice"),
    (  # the sign alternation makes the odd robots' value invalid
        {"gain_error": 1.0, "alternate": ["gain_error"]},
        "plant.gain_error", "A2", "its sign alternated) must be greater than -1",
    ),
    (
        {"L2_error": 0.95, "alternate": ["L2_error"]},
        "plant.L2_error", "A2", "too short for the hitch",
    ),
    ({"robots": [{"id": "B7"}]}, "plant.robots[0].id", None, "names robot 'B7', which is not in"),
    ({"robots": [{"lag": 0.1}]}, "plant.robots[0].id", None, "is missing"),
    (
        {"robots": [{"id": "A3"}, {"id": "A3", "lag": 0.1}]},
        "plant.robots[1].id", None, "duplicates the id 'A3' of plant.robots[0]",
    ),
    ({"robots": [{"id": "A3", "lag": -1.0}]}, "plant.robots[0].lag", "A3", "must not be negative"),
    (
        {"robots": [{"id": "A4", "gain_error": [0.1, 0.1]}]},
        "plant.robots[0].gain_error", "A4", "a list of 3 numbers",
    ),
    ({"robots": [{"id": "A4", "seed": 3}]}, "plant.robots[0]", "A4", "unknown key(s) ['seed']"),
    (
        {"robots": [{"id": "A6", "L2_error": -0.92}]},
        "plant.robots[0].L2_error", "A6", "too short for the hitch",
    ),
    ({"robots": {"id": "A2"}}, "plant.robots", None, "must be an array of tables"),
    ({"robots": [3]}, "plant.robots[0]", None, "must be a table"),
]  # fmt: skip


@pytest.mark.parametrize("plant,field,robot,words", BAD, ids=[f"{b[1]}-{b[3]}" for b in BAD])
def test_bad_plant_is_one_error_naming_field_and_robot(arrowhead_dict, plant, field, robot, words):
    msg = err(with_plant(arrowhead_dict, plant))
    assert msg.startswith("test.toml: ") and "\n" not in msg, msg
    assert f"'{field}'" in msg and words in msg, msg
    if robot is not None:
        assert f"(robot {robot}" in msg, msg
    else:
        assert "(robot " not in msg, msg


def test_plant_not_a_table(arrowhead_dict):
    data = copy.deepcopy(arrowhead_dict)
    data["plant"] = 0.1
    assert "'plant' must be a table" in err(data)


def test_start_must_be_contact_free_in_the_true_geometry(arrowhead_dict):
    """The arrowhead's robots start 3 m apart: with L1 20 % longer, the tractors' true discs
    (r1 = 0.5 sqrt((1.2 L1 + 2 eps1)^2 + (w + 2 eps2)^2) = 1.55 m) overlap; the nominal
    start (r1 = 1.36 m) is fine, and so are 10 %."""
    assert S.from_dict(with_plant(arrowhead_dict, {"L1_error": 0.1}))
    msg = err(with_plant(arrowhead_dict, {"L1_error": 0.2}))
    assert "contacts in the true geometry" in msg and "'plant.L1_error'" in msg
    assert "robots A1 and A2: tractor of A1 touches tractor of A2 (MO <= 0)" in msg
    assert "more" in msg and len(msg) < 600  # at most three named
    one = {"robots": [{"id": "A3", "L1_error": 0.4}]}  # one robot only: the pair with it
    msg = err(with_plant(arrowhead_dict, one))
    assert "robots A1 and A3" in msg and "A2" not in msg


def test_true_contacts_agree_with_the_nominal_check_at_nominal_lengths(arrowhead):
    """true_contacts with a negligible length error finds the contacts `violations` finds."""
    rng = np.random.default_rng(5)
    sc = arrowhead.with_plant(L1_error=1e-15, L2_error=1e-15)
    p = sc.flock_params()
    found = 0
    for _ in range(200):
        shift = np.c_[rng.normal(0, 1.5, (6, 2)), rng.normal(0, 1, (6, 2)), np.zeros((6, 3))]
        start = arrowhead.start_state() + shift
        robots = tuple(
            dataclasses.replace(r, start=tuple(s)) for r, s in zip(sc.robots, start, strict=True)
        )
        moved = dataclasses.replace(sc, robots=robots)
        want = [v.describe() for v in violations(start, p, sc.ids) if v.kind == "contact"]
        assert S.true_contacts(moved) == want
        found += bool(want)
    assert found > 20


def test_plant_spec_default_is_ideal():
    assert S.PlantSpec().resolve(["a", "b"]) == Plant((IDEAL, IDEAL))


# ---------------------------------------------------------------- command line


def run(capsys, *args: str) -> tuple[int, str, str]:
    rc = cli.main(["run", *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


FLAG_CASES = [
    (["--lag", "-1"], "--lag '-1': ", "'plant.lag' must not be negative"),
    (["--lag", "abc"], "--lag must be a number", "got 'abc'"),
    (["--lag", "0.1,0.2"], "--lag '0.1,0.2'", "'plant.lag' must be a number"),
    (["--disturbance-std", "0.1,-1,0"], "--disturbance-std", "'plant.disturbance_std[1]'"),
    (["--disturbance-bias", "1,2"], "--disturbance-bias", "'plant.disturbance_bias'"),
    (["--correlation-time", "nan"], "--correlation-time", "must be finite"),
    (["--gain-error", "-1"], "--gain-error", "'plant.gain_error' must be greater than -1"),
    (["--saturation", "0,1,1"], "--saturation", "'plant.saturation[0]' must be positive"),
    (["--L1-error", "-2"], "--L1-error", "'plant.L1_error' must be greater than -1"),
    (["--L2-error", "-0.95"], "--L2-error", "'plant.L2_error' (robot A1)"),
    (["--pose-noise", "1,2,3"], "--pose-noise", "'plant.pose_noise' must be a number or a list"),
    (["--plant-seed", "x"], "--plant-seed must be an integer", "got 'x'"),
    (["--plant-seed", "-3"], "--plant-seed '-3'", "'plant.seed' must be an integer in"),
    (["--plant", "nosuch"], "--plant 'nosuch'", "no plant profile named 'nosuch'"),
    (["--plant", "realistic", "--gain-error", "1"], "--gain-error '1'", "(robot A2, its sign"),
    (["--L1-error", "1"], "--L1-error '1'", "contacts in the true geometry"),
]


@pytest.mark.parametrize("flags,first,second", FLAG_CASES, ids=[c[0][0] for c in FLAG_CASES])
def test_bad_plant_flag_is_one_line_and_nothing_starts(tmp_path, capsys, flags, first, second):
    out = tmp_path / "r"
    rc, stdout, err = run(capsys, "line", *flags, "--out", str(out), *QUICK)
    assert rc == 2 and stdout == "", err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("trailerflock: error: "), err
    assert first in lines[0] and second in lines[0], lines[0]
    assert "Traceback" not in err and not out.exists()


def test_bad_plant_flag_in_a_real_distributed_run_starts_nothing(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "trailerflock.experiment.cli", "run", "line", "--lag", "-0.5"],
        capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == [
        "trailerflock: error: --lag '-0.5': line (with overrides): 'plant.lag' must not be"
        " negative, got -0.5"
    ]
    assert list(tmp_path.iterdir()) == [], "a folder was made"


def test_plant_flags_reach_the_run_folder(tmp_path, capsys):
    out = tmp_path / "r"
    flags = [
        "--plant", "realistic", "--lag", "0.05", "--saturation", "inf,2,1",
        "--disturbance-bias", "0.01,0,-0.01", "--pose-noise", "0.02", "--plant-seed", "11",
        "--L2-error", "0.02",
    ]  # fmt: skip
    rc, stdout, err = run(capsys, "line", "--t-max", "0.3", *flags, "--out", str(out), *QUICK)
    assert rc in (0, 1) and f"wrote {out}/" in stdout, err
    sc = S.load(out / "scenario.toml")
    profile = S.load("line").with_plant_file("realistic").plant
    assert sc.plant == dataclasses.replace(
        profile,
        lag=0.05,
        saturation=(math.inf, 2.0, 1.0),
        disturbance_bias=(0.01, 0.0, -0.01),
        pose_noise=(0.02,) * 4 + (0.0,) * 3,
        seed=11,
        L2_error=0.02,
    )
    assert [r.L2_error for r in sc.robot_plant().robots] == [0.02, -0.02] * 3  # alternating


def test_run_help_documents_every_plant_flag(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = capsys.readouterr().out
    for flag in (
        "--plant ", "--disturbance-std", "--disturbance-bias", "--correlation-time", "--lag",
        "--gain-error", "--saturation", "--L1-error", "--L2-error", "--pose-noise", "--plant-seed",
    ):  # fmt: skip
        assert flag in text, flag
    assert "realistic" in text


@pytest.mark.parametrize("command", [["sweep", "line"], ["margin", "line", "--peer-model", "hold"]])
def test_sweep_and_margin_take_the_plant_flags(command, capsys):
    assert cli.main([*command, "--t-max", "1", "--gain-error", "-1.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--gain-error '-1.5'" in err and "'plant.gain_error'" in err


def test_resolve_scenario_writes_the_plant(capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("resolve", ROOT / "deploy/resolve_scenario.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["line", "--lag", "0.1", "--plant-seed", "2"]) == 0
    data = tomllib.loads(capsys.readouterr().out)
    assert data["plant"]["lag"] == 0.1 and data["plant"]["seed"] == 2
    assert module.main(["line"]) == 0
    assert "plant" not in tomllib.loads(capsys.readouterr().out)
