"""Generated scenario families (scenario/generate.py, `trailerflock generate`): valid by
construction for many seeds, reproducible to the byte, one scenario at a time, and bad input
is one error line."""

from __future__ import annotations

import numpy as np
import pytest

import trailerflock as tf
from trailerflock.agents.lyapunov import domain_violations
from trailerflock.experiment import cli, inprocess
from trailerflock.scenario import loads, to_toml
from trailerflock.scenario.generate import (
    FAMILIES,
    FINAL_MARGIN,
    START_MARGIN,
    GeneratorError,
    final_state,
    generate,
    generate_one,
    problems,
)

SEEDS = 500


@pytest.mark.parametrize("family", list(FAMILIES))
def test_500_seeds_give_valid_scenarios(family):
    for seed in range(SEEDS):
        sc = generate_one(family, seed, seed % 7)
        text = to_toml(sc)
        back = loads(text, source=sc.name)  # the project's validator: domain of L at the start
        assert to_toml(back) == text
        assert domain_violations(sc.start_state(), sc.flock_params(), sc.ids) == []
        assert problems(sc, final_bodies=family != "paper") == [], sc.name
        assert sc.name == f"{family}-s{seed}-{seed % 7:04d}"
        assert f"family {family}, seed {seed}, index {seed % 7}" in sc.description


def test_the_final_bodies_are_apart_and_off_the_discs():
    """The guarantee `problems` checks, measured directly for the two free-form families."""
    r1, r2 = tf.load("arrowhead").flock_params().radii
    for family in ("discs", "shapes"):
        for seed in range(40):
            sc = generate_one(family, seed, 0)
            p = sc.flock_params()
            from trailerflock.agents.lyapunov import body_positions

            b = body_positions(final_state(sc), p).reshape(-1, 2)
            rad = np.tile([r1, r2], sc.n)
            owner = np.repeat(np.arange(sc.n), 2)
            d = np.linalg.norm(b[:, None] - b[None], axis=-1) - rad[:, None] - rad[None]
            d[owner[:, None] == owner[None]] = np.inf
            assert d.min() >= FINAL_MARGIN
            for o in sc.obstacles:
                assert (np.linalg.norm(b - [o.x, o.y], axis=1) - rad - o.radius).min() >= (
                    FINAL_MARGIN
                )


def test_problems_catches_a_broken_guarantee():
    sc = generate_one("discs", 0, 0, density=18)
    assert sc.obstacles and problems(sc) == []
    d = sc.to_dict()
    o = d["obstacles"][0]
    d["obstacles"].append({"x": o["x"] + 0.5, "y": o["y"], "radius": o["radius"]})
    assert any("discs overlap" in p for p in problems(tf.from_dict(d)))
    d = sc.to_dict()
    d["robots"][1]["start"]["x"] = d["robots"][2]["start"]["x"]  # a row of 3: A2 beside A3
    d["robots"][1]["start"]["y"] = d["robots"][2]["start"]["y"] - 2.9
    assert any("start robot-robot" in p for p in problems(tf.from_dict(d)))
    assert START_MARGIN > 0


def test_same_arguments_same_bytes_and_seeds_differ():
    for family in FAMILIES:
        a = to_toml(generate_one(family, 7, 3))
        assert a == to_toml(generate_one(family, 7, 3))
        assert a != to_toml(generate_one(family, 8, 3))
        assert a != to_toml(generate_one(family, 7, 4))
    knobs = {"density": 15, "robots": 5}
    assert to_toml(generate_one("discs", 1, 2, **knobs)) == to_toml(
        generate_one("discs", 1, 2, **knobs)
    )


def test_generate_one_is_generate_at_j():
    for family in FAMILIES:
        many = generate(family, 6, seed=11)
        assert [to_toml(s) for s in many] == [
            to_toml(generate_one(family, 11, j)) for j in range(6)
        ]
        assert len({s.name for s in many}) == 6


@pytest.mark.parametrize("family", ["discs", "shapes"])
@pytest.mark.parametrize("robots", [2, 32])
def test_any_number_of_robots(family, robots):
    for seed in range(20):
        sc = generate_one(family, seed, 0, robots=robots)
        assert sc.n == robots
        assert problems(sc) == []


def test_shapes_headings_and_paper_formations():
    psis = {round(generate_one("shapes", s, 0).target.theta1, 3) for s in range(20)}
    assert len(psis) == 20  # a random travel direction per scenario
    names = {generate_one("paper", s, 0).description.rsplit(" ", 1)[1] for s in range(40)}
    assert names == {"arrowhead", "double_platoon", "line", "column"}
    line = tf.load("line")
    sc = generate_one("paper", 0, 0, formation="line", start_jitter=0.0, obstacle_jitter=0.0)
    assert sc.start_state().tolist() == line.start_state().tolist()
    assert sc.obstacles == line.obstacles
    moved = generate_one("paper", 0, 0, formation="line")
    assert moved.obstacles != line.obstacles and moved.start_state()[0, 0] != 10.0


def test_generated_scenarios_run_to_an_ending():
    """Short runs end at t_max without a failure; one full run converges (~2000 s, ~1-2 s)."""
    for family in FAMILIES:
        sc = generate_one(family, 1, 0, t_max=60.0)
        assert inprocess.run(sc).summary["outcome"] == "t_max"
    res = inprocess.run(generate_one("discs", 0, 0))
    assert res.summary["outcome"] == "converged"
    assert res.summary["t_end"] < 2100


@pytest.mark.parametrize(
    "call, words",
    [
        (lambda: generate_one("disks", 0, 0), "unknown scenario family 'disks'; valid: discs"),
        (lambda: generate_one("discs", 0, 0, dens=1), "unknown knob 'dens'; valid: robots,"),
        (lambda: generate_one("discs", 0, 0, robots=33), "'robots' must be in [2, 32], got 33"),
        (lambda: generate_one("paper", 0, 0, robots=5), "'robots' must be 6 (fixed), got 5"),
        (lambda: generate_one("paper", 0, 0, formation="v"), "'formation' must be one of"),
        (lambda: generate_one("discs", -1, 0), "'seed' must be a non-negative integer"),
        (lambda: generate_one("discs", 0, 0, radius_min=3), "'radius_min' (3) must not exceed"),
        (lambda: generate_one("discs", 0, 0, distance=12), "'distance' = 12 m leaves no disc"),
    ],
)
def test_bad_input_is_one_line(call, words):
    with pytest.raises(GeneratorError) as err:
        call()
    assert words in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value, tf.InputError)


def test_cli_writes_prints_lists_and_never_overwrites(tmp_path, capsys):
    out = tmp_path / "g"
    assert cli.main(["generate", "discs", "--n", "2", "--seed", "7", "--out", str(out)]) == 0
    paths = capsys.readouterr().out.split()
    assert paths == [str(out / "discs-s7-0000.toml"), str(out / "discs-s7-0001.toml")]
    assert (out / "discs-s7-0001.toml").read_text() == to_toml(generate_one("discs", 7, 1))
    assert tf.load(out / "discs-s7-0000.toml").name == "discs-s7-0000"
    # the same files again: nothing changes; other content: refused, nothing written
    assert cli.main(["generate", "discs", "--n", "2", "--seed", "7", "--out", str(out)]) == 0
    capsys.readouterr()
    rc = cli.main(["generate", "discs", "--n", "3", "--seed", "7", "--out", str(out),
                   "--set", "density=3"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("trailerflock: error: ") and err.count("\n") == 1
    assert "exists with other content" in err and not (out / "discs-s7-0002.toml").exists()
    assert (out / "discs-s7-0000.toml").read_text() == to_toml(generate_one("discs", 7, 0))

    assert cli.main(["generate", "shapes", "--n", "1", "--seed", "3", "--robots", "5"]) == 0
    assert capsys.readouterr().out == to_toml(generate_one("shapes", 3, 0, robots=5))
    assert cli.main(["generate", "--list"]) == 0
    listing = capsys.readouterr().out
    assert all(f"{name}:" in listing for name in FAMILIES) and "obstacle_jitter" in listing


@pytest.mark.parametrize(
    "args, words",
    [
        (["generate", "disks", "--n", "1"], "unknown scenario family 'disks'"),
        (["generate", "discs", "--n", "1", "--set", "foo=1"], "unknown knob 'foo'"),
        (["generate", "discs", "--n", "1", "--set", "density=99"], "must be in [0, 60]"),
        (["generate", "discs", "--n", "1", "--set", "density"], "--set takes KNOB=VALUE"),
        (["generate", "discs", "--n", "1", "--robots", "1"], "'robots' must be in [2, 32]"),
        (["generate", "discs", "--n", "2"], "--out DIR is needed"),
    ],
)
def test_cli_bad_input(args, words, capsys):
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("trailerflock: error: ") and err.count("\n") == 1 and words in err
