"""`trailerflock margin`: the k-ary bisection, and a real case with a known answer."""

from __future__ import annotations

import pytest

from trailerflock import scenario as S
from trailerflock.experiment import cli
from trailerflock.experiment import margin as M
from trailerflock.scenario.plant_fields import PLANT_FIELDS


def fake(outcomes: dict[int, str], calls: list[int]):
    """A run function whose outcome per delay (in ticks) is given; default 'converged'."""

    def run(delays):
        calls.extend(delays)
        return {d: {"outcome": outcomes.get(d, "converged")} for d in delays}

    return run


@pytest.mark.parametrize("k", [1, 2, 5])
@pytest.mark.parametrize("threshold", [0, 1, 3, 7, 20])
def test_bisection_finds_the_threshold(k, threshold):
    calls: list[int] = []
    outcomes = {d: "contact" for d in range(threshold, 21)}
    margin, first, done, odd = M.search(fake(outcomes, calls), 20, k, accept_t_max=False)
    assert (margin, first, odd) == (threshold - 1, threshold, [])
    assert len(calls) == len(set(calls)) and len(calls) <= 21
    if k == 1:
        assert len(calls) <= 5  # log2(22) rounds of one run


def test_every_delay_succeeds_gives_a_capped_margin():
    margin, first, _, _ = M.search(fake({}, []), 6, 2, accept_t_max=False)
    assert (margin, first) == (6, None)


def test_t_max_counts_only_when_accepted():
    outcomes = {d: "t_max" for d in range(21)}
    assert M.search(fake(outcomes, []), 20, 2, accept_t_max=True)[:2] == (20, None)
    assert M.search(fake(outcomes, []), 20, 2, accept_t_max=False)[:2] == (-1, 0)


def test_a_success_above_a_failure_is_reported():
    outcomes = {d: "prediction" for d in range(2, 21)} | {17: "converged"}
    margin, first, _, odd = M.search(fake(outcomes, []), 20, 4, accept_t_max=False)
    assert (margin, first) == (1, 2) and odd == [17]


def test_probes_spread_over_the_open_interval():
    assert M.probes(-1, 21, 1) == [10]
    assert M.probes(-1, 3, 5) == [0, 1, 2]
    assert M.probes(4, 5, 3) == []
    assert all(4 < d < 40 for d in M.probes(4, 40, 6)) and len(M.probes(4, 40, 6)) == 6


def test_hold_on_the_arrowhead_has_no_margin(arrowhead):
    """Known: `hold` lets A2 and A3 touch in the gap near t = 600 even with no delay."""
    sc = arrowhead.with_overrides(t_max=700.0)
    got = M.margin(sc, "hold", max_delay=0, jobs=1)  # one run: delay 0
    assert (got.margin, got.first_fail, got.capped) == (-1, 0, False)
    assert got.failure["outcome"] == "contact"
    assert sorted(got.failure["contact_robots"].split()) == ["A2", "A3"]
    assert 550 < got.failure["t_contact"] < 700
    assert "no margin" in got.describe() and "A2" in got.describe()


def test_margin_command_prints_a_capped_margin(capsys):
    rc = cli.main(["margin", "arrowhead", "--peer-model", "predict", "--t-max", "1",
                   "--accept-t-max", "--max-delay", "3", "--jobs", "2"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and "margin >= 3 ticks (0.3 s)" in out, out


def test_margin_command_refuses_bad_input(capsys):
    with pytest.raises(SystemExit):
        cli.main(["margin", "arrowhead", "--peer-model", "oracle"])
    assert cli.main(["margin", "arrowhead", "--peer-model", "hold", "--drop", "1.5"]) == 2
    assert "--drop must be in [0, 1)" in capsys.readouterr().err


# ---------------------------------------------------------------- --over KNOB

PLANT_KNOBS = tuple(f.key for f in PLANT_FIELDS if f.knob is not None)  # every one a knob
ROW = {"outcome": "contact", "contact_robots": "A2 A3", "contact_bodies": "tractor tractor",
       "contact_constraint": "", "contact_obstacle": None, "contact_x": 38.5757,
       "contact_y": 14.0794, "contact_near_obstacles": "1 2", "t_contact": 603.2,
       "contact_detected_by": "world",
       "contact_reason": "robots A2 and A3: tractor touches"}  # fmt: skip


def test_the_knob_table_covers_every_knob_with_a_direction():
    from dataclasses import fields

    from trailerflock.agents.plant import RobotPlant

    assert set(M.KNOBS) == {"delay", "jitter", "drop", *PLANT_KNOBS}
    assert {"disturbance_std", "saturation", "pose_noise"} <= set(PLANT_KNOBS)
    plant_keys = {f.name for f in fields(RobotPlant)}
    for name, k in M.KNOBS.items():
        assert k.name == name and k.unit
        assert k.harsher == (M.SMALLER if name == "saturation" else M.LARGER), name
        assert k.integer == (name in ("delay", "jitter")), name
        if k.section == "comm":
            assert name in ("delay", "jitter", "drop"), name
        else:
            assert k.section == "plant" and name in plant_keys, name
        if not k.integer:
            assert k.low < k.high and k.scale in (M.LINEAR, M.GEOMETRIC), name
            assert k.scale == M.LINEAR or k.low > 0, name


def fake_values(fails, calls: list[float]):
    """A run function over values: 'contact' where fails(value), else 'converged'."""

    def run(values):
        calls.extend(values)
        return {v: dict(ROW, outcome="contact" if fails(v) else "converged")
                for v in values}  # fmt: skip

    return run


@pytest.mark.parametrize("k", [1, 2, 4])
@pytest.mark.parametrize("scale", [M.LINEAR, M.GEOMETRIC])
@pytest.mark.parametrize("threshold", [0.0123, 0.5, 0.987])
def test_bisect_finds_a_threshold_to_within_tol_larger_is_harsher(k, scale, threshold):
    calls: list[float] = []
    got, first, done, odd = M.bisect(fake_values(lambda v: v >= threshold, calls), 0.01, 1.0,
                                     tol=1e-4, k=k, accept_t_max=False, scale=scale)  # fmt: skip
    assert got < threshold <= first and first - got <= 1e-4 and odd == []
    assert calls[:2] == [0.01, 1.0] and len(calls) == len(set(calls)) == len(done)
    if k == 1:  # the first midpoint: arithmetic, or geometric sqrt(0.01 * 1)
        assert calls[2] == pytest.approx(0.505 if scale == M.LINEAR else 0.1)
    assert len(calls) <= 2 + k * 20  # a (k+1)-fold narrower interval each round


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize("scale", [M.LINEAR, M.GEOMETRIC])
def test_bisect_runs_downwards_when_smaller_is_harsher(k, scale):
    run = fake_values(lambda v: v < 0.3, [])
    got, first, _, odd = M.bisect(run, 0.01, 10.0, tol=1e-3, k=k, accept_t_max=False,
                                  harsher=M.SMALLER, scale=scale)  # fmt: skip
    assert first < 0.3 <= got and got - first <= 1e-3 and odd == []


def test_bisect_ends_capped_or_with_no_margin():
    capped = M.bisect(fake_values(lambda v: False, []), 0.0, 1.0, tol=1e-3, k=2,
                      accept_t_max=False)  # fmt: skip
    assert capped[:2] == (1.0, None) and sorted(capped[2]) == [0.0, 1.0]
    none = M.bisect(fake_values(lambda v: True, []), 0.0, 1.0, tol=1e-3, k=2, accept_t_max=False)
    assert none[:2] == (None, 0.0)
    down = M.bisect(fake_values(lambda v: True, []), 0.1, 1.0, tol=1e-3, k=1,
                    accept_t_max=False, harsher=M.SMALLER)  # fmt: skip
    assert down[:2] == (None, 1.0)  # the mildest end of a smaller-is-harsher knob is --high


def test_bisect_reports_a_success_beyond_a_failure():
    calls: list[float] = []
    run = fake_values(lambda v: 0.3 <= v <= 0.9, calls)  # 1.0 succeeds again
    got, first, _, odd = M.bisect(run, 0.0, 1.0, tol=1e-3, k=3, accept_t_max=False)
    assert got < 0.3 <= first and first - got <= 1e-3 and odd == [1.0]
    assert calls[:3] == [0.0, 1.0, 0.5]


def test_delay_text_is_unchanged(arrowhead):
    """--over delay prints what it printed before there were other knobs (pinned text)."""

    def run(delays, configure):
        rows = {}
        for d in delays:
            sc = configure(d)
            assert sc.name == "arrowhead" and sc.comm.delay == d * 0.1 and sc.comm.drop == 0.1
            rows[d] = dict(ROW, outcome="contact" if d >= 3 else "converged")
        return rows

    got = M.margin(arrowhead, "hold", drop=0.1, max_delay=10, jobs=1, run=run)
    text = got.describe()
    assert text.rsplit("wall", 1)[0] == (
        "arrowhead, hold (drop 0.1): margin 2 ticks (0.2 s)\n"
        "first failure at 3 ticks (0.3 s): contact of A2 A3 (tractor tractor), t = 603.20 at"
        " (38.58, 14.08) near obstacle(s) 1 2, seen by world\n"
        "  robots A2 and A3: tractor touches\n"
        "runs (ticks:outcome): 2:converged 3:contact 4:contact 5:contact; "
    )
    js = got.to_json()
    assert (js["knob"], js["unit"], js["margin"], js["first_fail"], js["capped"]) == (
        "delay", "ticks", 2, 3, False)  # fmt: skip
    assert js["bracket"] == [0.0, 10.0] and js["runs"][0] == [2, "converged"]


def plant_run(name: str, fails, calls: list):
    def run(values, configure):
        out = {}
        for v in values:
            sc = configure(v)
            assert {getattr(p, name) for p in sc.robot_plant().robots} in ({v}, {(v, v, v)})
            calls.append(v)
            out[v] = dict(ROW, outcome="contact" if fails(v) else "converged")
        return out

    return run


def test_a_plant_knob_is_applied_to_every_robot(arrowhead):
    calls: list[float] = []
    run = plant_run("disturbance_std", lambda v: v > 0.05, calls)
    got = M.margin(arrowhead, "predict", over="disturbance_std", delay=0.1, jobs=2, run=run)
    assert (got.low, got.high, got.scale, got.harsher) == (1e-3, 1.0, M.GEOMETRIC, M.LARGER)
    assert got.tol == pytest.approx(1e-3 * 0.999)
    assert got.margin <= 0.05 < got.first_fail and got.first_fail - got.margin <= got.tol
    text = got.describe()
    assert text.startswith("arrowhead, predict (delay 0.1): disturbance_std margin 0.0")
    assert "m/s^2, rad/s^2 (bracket [0.001, 1] m/s^2, rad/s^2, geometric, tol 0.000999" in text
    assert "first failure at disturbance_std 0.05" in text and "contact of A2 A3" in text


def test_saturation_is_harsher_when_smaller(arrowhead):
    run = plant_run("saturation", lambda v: v < 0.3, [])
    got = M.margin(arrowhead, "compensate", over="saturation", tol=1e-3, jobs=1, run=run)
    assert got.harsher == M.SMALLER and got.first_fail < 0.3 <= got.margin
    assert got.margin - got.first_fail <= 1e-3
    assert "saturation margin 0.3" in got.describe()
    capped = M.margin(arrowhead, "compensate", over="saturation", low=0.5, jobs=1,
                      run=plant_run("saturation", lambda v: v < 0.3, []))  # fmt: skip
    assert capped.capped and capped.margin == 0.5
    assert "saturation margin <= 0.5" in capped.describe()


def test_a_non_monotone_result_is_in_the_description(arrowhead):
    run = plant_run("lag", lambda v: 0.05 <= v < 4.0, [])  # 0.0707 (middle) fails
    got = M.margin(arrowhead, "predict", over="lag", tol=0.01, jobs=3, run=run)
    assert got.non_monotone == (5.0,) and got.margin < 0.05 <= got.first_fail
    assert "not monotone: lag values [5.0] succeeded above a failure" in got.describe()


def test_margin_over_jitter_in_ticks(arrowhead):
    def run(ticks, configure):
        out = {}
        for d in ticks:
            sc = configure(d)
            assert sc.comm.jitter == d * 0.1 and sc.comm.delay == 0.2
            out[d] = dict(ROW, outcome="contact" if d >= 2 else "converged")
        return out

    got = M.margin(arrowhead, "hold", over="jitter", delay=0.2, max_delay=5, jobs=2, run=run)
    assert (got.margin, got.first_fail) == (1, 2)
    text = got.describe()
    assert text.startswith("arrowhead, hold (delay 0.2): jitter margin 1 ticks (0.1 s)\n")
    assert "first failure at jitter 2 ticks (0.2 s)" in text
    assert "runs (jitter ticks:outcome)" in text


@pytest.mark.parametrize(
    "args, message",
    [
        (["--over", "speed"], "unknown knob 'speed' for --over; choose from delay, jitter, drop"),
        (["--over", "drop", "--low", "0.5", "--high", "0.5"], "--low must be below --high"),
        (["--over", "drop", "--low", "0.6", "--high", "0.5"], "--low must be below --high"),
        (["--over", "drop", "--tol", "-0.01"], "--tol must be positive"),
        (["--over", "drop", "--tol", "0"], "--tol must be positive"),
        (["--over", "delay", "--low", "0"], "--low is for continuous knobs"),
        (["--low", "1"], "--low is for continuous knobs"),
        (["--over", "jitter", "--tol", "1"], "--tol is for continuous knobs"),
        (["--over", "drop", "--max-delay", "3"], "--max-delay is for --over delay and jitter"),
        (["--over", "drop", "--drop", "0.1"], "--drop fixes the knob of --over drop"),
        (["--over", "delay", "--delay", "0.1"], "--delay fixes the knob of --over delay"),
        (["--over", "drop", "--high", "1"], "--high 1.0 of --over drop: --drop must be in [0, 1)"),
        (["--over", "drop", "--scale", "geometric"], "--scale geometric needs --low > 0"),
        (["--over", "drop", "--high", "inf"], "--high must be finite"),
    ],
)
def test_bad_margin_input_is_one_line(args, message, capsys, monkeypatch):
    def no_run(*a):
        raise AssertionError("a run started")

    monkeypatch.setattr(M.core, "run_cell", no_run)
    rc = cli.main(["margin", "line", "--peer-model", "predict", "--jobs", "1", *args])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == ""
    assert captured.err.startswith("trailerflock: error: ") and captured.err.count("\n") == 1
    assert message in captured.err, captured.err


def test_margin_over_drop_on_the_line(tmp_path, capsys):
    """A real, short search: both ends of the bracket reach t_max with no failure."""
    import json
    import re

    out = tmp_path / "m.jsonl"
    rc = cli.main(["margin", "line", "--peer-model", "predict", "--over", "drop", "--high",
                   "0.5", "--t-max", "30", "--accept-t-max", "--jobs", "2", "--json",
                   str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0
    assert re.fullmatch(
        r"line, predict: drop margin >= 0\.5, every value tried succeeded \(bracket \[0, 0\.5\],"
        r" linear, tol 0\.0005, harsher: larger\)\n"
        r"runs \(drop:outcome\): 0:t_max 0\.5:t_max; wall \d+\.\d s\n",
        text,
    ), text
    (line,) = out.read_text().splitlines()
    js = json.loads(line)
    assert (js["knob"], js["unit"], js["bracket"], js["scale"], js["tol"]) == (
        "drop", "1", [0.0, 0.5], "linear", 0.0005)  # fmt: skip
    assert (js["margin"], js["capped"], js["first_fail"], js["failure"]) == (0.5, True, None, None)
    assert js["runs"] == [[0.0, "t_max"], [0.5, "t_max"]] and js["text"] == text.rstrip("\n")


def test_a_plant_flag_that_fixes_the_knob_is_refused(monkeypatch, capsys):
    """`--lag 0.2 --over lag` is one error line (the plant flags keep their value in plant_KEY)."""
    import argparse

    ns = argparse.Namespace(over="lag", jobs=1, t_max=None, delay=None, jitter=None, drop=None,
                            plant_lag="0.2")  # fmt: skip
    with pytest.raises(M.MarginError, match="--lag fixes the knob of --over lag"):
        M.cmd_margin(ns)
    ns = argparse.Namespace(over="L1_error", jobs=1, t_max=None, delay=None, jitter=None,
                            drop=None, plant_L1_error="0.1")  # fmt: skip
    with pytest.raises(M.MarginError, match="--L1-error fixes the knob of --over L1_error"):
        M.cmd_margin(ns)


def test_a_plant_knob_reaches_every_robot_through_the_real_with_plant():
    line = S.load("line").with_overrides(t_max=5.0)
    seen: list[float] = []

    def run(values, configure):
        out = {}
        for v in values:
            sc = configure(v)
            assert {p.saturation for p in sc.robot_plant().robots} == {(v, v, v)}
            seen.append(v)
            out[v] = dict(ROW, outcome="contact" if v < 0.2 else "t_max")
        return out

    got = M.margin(line, "predict", over="saturation", tol=0.01, accept_t_max=True, jobs=2,
                   run=run)  # fmt: skip
    assert got.first_fail < 0.2 <= got.margin and len(seen) > 2


def test_the_fixed_plant_is_named_beside_the_knob():
    line = S.load("line").with_plant(disturbance_std=0.1, robots=[{"id": "A2", "lag": 0.3}])

    def run(values, configure):
        return {v: dict(ROW, outcome="converged") for v in values}

    got = M.margin(line, "predict", over="lag", delay=0.1, jobs=1, run=run)
    head = got.describe().splitlines()[0]
    assert head.startswith("line, predict (delay 0.1, ") and "disturbance_std 0.1" in head
    assert "own plant A2" in head and got.to_json()["settings"]["own plant"] == "A2"
    assert "saturation" not in head and "plant_seed" not in head  # model values are left out
