"""`trailerflock sweep`: the CSV and PNG it writes, determinism, agreement with `run`, bad input."""

from __future__ import annotations

import argparse
import csv
import json
import math
import struct
import subprocess
import sys
from math import inf
from pathlib import Path

import pytest

from trailerflock import scenario as S
from trailerflock.agents.delay import Burst
from trailerflock.agents.plant import Plant, RobotPlant
from trailerflock.agents.violations import Violation
from trailerflock.experiment import cli, core, plots, sweep

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]
SMALL = ["--delay", "0,0.2", "--peer-model", "predict,hold", "--t-max", "30", "--quiet"]


def run_sweep(out: Path, *args: str) -> int:
    return cli.main(["sweep", "arrowhead", *args, "--out", str(out)])


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "small"
    assert run_sweep(out, *SMALL, "--jobs", "1") == 0
    return out


def test_small_sweep_writes_one_row_per_combination(small):
    header, rows = read_rows(small / "sweep.csv")
    assert header == list(sweep.COLUMNS)
    got = [(r["peer_model"], r["delay"]) for r in rows]
    assert got == [("hold", "0.0"), ("hold", "0.2"), ("predict", "0.0"), ("predict", "0.2")]
    for r in rows:
        assert r["scenario"] == "arrowhead"
        assert (r["jitter"], r["drop"], r["seed"]) == ("0.0", "0.0", "0")
        assert r["outcome"] == "t_max" and float(r["t_end"]) == 30.0
        assert r["t_contact"] == "" and r["t_converge"] == "" and r["contact_robots"] == ""
        assert 0 < float(r["min_clearance_robot"]) < 1
        assert float(r["min_clearance_obstacle"]) > 0
        ideal = {"plant_seed": "0", "saturation": "", "pose_noise": "0.0", "lag": "0.0"}
        assert {k: r[k] for k in ideal} == ideal
        assert all(r[k] == "0.0" for k in core.PLANT_COLUMNS if k not in ideal)
        assert float(r["lyapunov_max_rise"]) < 0  # L fell at every tick
        # P at each tick's start: none from current views, some from stale ones
        assert (float(r["power_max"]) > 0) == (r["delay"] != "0.0")
    _, timing = read_rows(small / "sweep_timing.csv")
    assert [(r["peer_model"], r["delay"]) for r in timing] == got
    assert all(float(r["wall_s"]) >= 0 and r["ticks"] == "300" for r in timing)


def test_small_sweep_writes_the_figure(small):
    png = small / "sweep.png"
    assert png.stat().st_size > 10_000
    assert png_size(png) == tuple(round(v * plots.SWEEP_DPI) for v in plots.SWEEP_FIGSIZE)


def test_same_seeds_give_identical_csv_bytes(small, tmp_path):
    again = tmp_path / "again"
    assert run_sweep(again, *SMALL, "--jobs", "2") == 0
    assert (again / "sweep.csv").read_bytes() == (small / "sweep.csv").read_bytes()


def test_seeds_apply_only_where_draws_are_made(tmp_path):
    args = ["--delay", "0.1", "--drop", "0,0.1", "--seeds", "2", "--t-max", "30", "--quiet"]
    assert run_sweep(tmp_path / "a", *args, "--jobs", "1") == 0
    assert run_sweep(tmp_path / "b", *args, "--jobs", "1") == 0
    a = (tmp_path / "a" / "sweep.csv").read_bytes()
    assert a == (tmp_path / "b" / "sweep.csv").read_bytes()
    _, rows = read_rows(tmp_path / "a" / "sweep.csv")
    assert [(r["drop"], r["seed"]) for r in rows] == [("0.0", "0"), ("0.1", "0"), ("0.1", "1")]
    key = "min_clearance_robot"
    assert rows[1][key] != rows[2][key], "the two seeds drew the same losses"


def test_row_agrees_with_trailerflock_run_inprocess(small, tmp_path):
    out = tmp_path / "run"
    cmd = [*CLI, "run", "arrowhead", "--inprocess", "--t-max", "30", "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert (out / "summary.json").exists(), proc.stderr
    s = json.loads((out / "summary.json").read_text())
    _, rows = read_rows(small / "sweep.csv")
    (row,) = [r for r in rows if r["peer_model"] == "predict" and r["delay"] == "0.0"]
    assert row["outcome"] == s["outcome"]
    keys = ("t_end", "min_clearance_robot", "min_clearance_obstacle", "lyapunov_max_rel_rise",
            "lyapunov_max_rise", "power_max")  # fmt: skip
    for key in keys:
        assert float(row[key]) == s[key], key
    assert float(row["formation_error_end"]) == s["formation_error"]


def test_distributed_sweep_equals_the_inprocess_sweep(tmp_path):
    args = ["--delay", "0.1", "--peer-model", "predict", "--t-max", "5", "--quiet"]
    assert run_sweep(tmp_path / "inproc", *args, "--jobs", "1") == 0
    assert run_sweep(tmp_path / "dist", *args, "--distributed") == 0
    dist = (tmp_path / "dist" / "sweep.csv").read_bytes()
    assert dist == (tmp_path / "inproc" / "sweep.csv").read_bytes()


def test_plant_columns_write_the_settings_as_data():
    ids = ["A1", "A2", "A3"]
    same = RobotPlant(disturbance_std=(0.1, 0.1, 0.1), gain_error=(0.02, 0.0, 0.0))
    other = RobotPlant(disturbance_std=(0.1, 0.1, 0.1), L1_error=-0.03, saturation=(2.0, inf, inf))
    got = core.plant_columns(Plant((same, same, other), seed=7), ids)
    assert list(got) == list(core.PLANT_COLUMNS)
    assert got["plant_seed"] == 7 and got["disturbance_std"] == 0.1 and got["lag"] == 0.0
    assert got["gain_error"] == "A1=0.02:0.0:0.0 A2=0.02:0.0:0.0 A3=0.0"
    assert got["L1_error"] == "A1=0.0 A2=0.0 A3=-0.03"
    assert got["saturation"] == "A1=inf A2=inf A3=2.0:inf:inf"
    assert core.plant_columns(Plant.ideal_for(3), ids)["saturation"] is None  # no limit


# ---------------------------------------------------------------- invalid arguments


def refused(tmp_path: Path, capsys, *args: str) -> str:
    """Run the sweep command with bad arguments: it must fail fast, non-zero, and write nothing."""
    out = tmp_path / "out"
    try:
        rc = cli.main(["sweep", "arrowhead", "--t-max", "30", "--out", str(out), *args])
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    assert rc not in (0, None)
    assert not (out / "sweep.csv").exists() and not out.exists()
    err = capsys.readouterr().err
    assert "error" in err
    return err


def test_bad_arguments_exit_non_zero_from_the_shell(tmp_path):
    out = tmp_path / "out"
    cmd = [*CLI, "sweep", "arrowhead", "--delay", "-0.5", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "trailerflock: error: --delay must not be negative" in proc.stderr
    assert not out.exists()


def test_negative_delay_is_refused(tmp_path, capsys):
    assert "--delay must not be negative, got -0.1" in refused(
        tmp_path, capsys, "--delay", "0,-0.1"
    )


@pytest.mark.parametrize("drop", ["1", "1.5", "-0.1"])
def test_drop_outside_the_unit_interval_is_refused(tmp_path, capsys, drop):
    assert "--drop must be in [0, 1)" in refused(tmp_path, capsys, "--drop", f"0,{drop}")


def test_delay_off_the_tick_grid_is_refused_with_strict_delay(tmp_path, capsys):
    err = refused(tmp_path, capsys, "--delay", "0,0.15", "--strict-delay")
    assert "0.15 s is not a whole multiple of H = 0.1 s" in err


def test_unknown_peer_model_is_refused(tmp_path, capsys):
    err = refused(tmp_path, capsys, "--peer-model", "predict,oracle")
    assert "unknown peer model(s) ['oracle']" in err


@pytest.mark.parametrize("text", ["0,,0.1", "0,fast", ""])
def test_malformed_list_is_refused(tmp_path, capsys, text):
    assert "comma-separated list of numbers" in refused(tmp_path, capsys, "--delay", text)


# ---------------------------------------------------------------- pure parts


def comms(tasks) -> list:
    return [S.loads(t.toml).comm for t in tasks]


def test_plan_runs_deterministic_combinations_once(arrowhead):
    grid = sweep.cells(["predict", "hold"], [0.2, 0.0], [0.0], [0.1, 0.0])
    got = comms(sweep.plan(arrowhead, grid, seeds=2))
    assert len(got) == 2 * 2 * (1 + 2)
    assert all(c.seed == 0 for c in got if c.drop == 0)
    assert sorted((c.peer_model, c.delay, c.drop, c.seed) for c in got if c.drop) == sorted(
        (m, d, 0.1, s) for m in ("predict", "hold") for d in (0.2, 0.0) for s in (0, 1))


def test_first_violation_reads_the_summary_fields():
    v = Violation("contact", ("A2", "A3"), ("tractor", "trailer"), value=-0.01, t=603.14,
                  detected_by="A2", x=38.5, y=13.7)  # fmt: skip
    summary = json.loads(json.dumps({"violation": v.as_dict()}))
    assert core.first_violation(summary) == v
    assert core.first_violation({"outcome": "converged"}) is None


def test_contact_place_names_both_sides_of_a_gap(arrowhead):
    p, ids = arrowhead.flock_params(), arrowhead.ids
    state = arrowhead.start_state()
    state[1, :2], state[2, :2] = (38.5, 15.4), (38.5, 12.0)  # A2, A3 between the two discs
    state[4, :2] = (40.0, 24.0)  # A5 just above the upper disc
    x, y = core.contact_place(state, p, ids, ["A2", "A3"], [])
    assert (x, y) == pytest.approx((38.5, 13.7))
    assert core.near_obstacles(x, y, p) == "2 1"  # the lower disc nearer, the upper across
    assert core.near_obstacles(*core.contact_place(state, p, ids, ["A5"], ["tractor"]), p) == "1"


def test_burst_and_range_settings_plan_and_configure(arrowhead):
    assert sweep.burst_list("none,0.05:0.5") == ((), (0.05, 0.5))
    assert sweep.range_list("inf,30") == (math.inf, 30.0)
    for bad in ("0.5", "0.1:2", "0:0", "a:b"):
        with pytest.raises(argparse.ArgumentTypeError, match="TO_BAD:TO_GOOD"):
            sweep.burst_list(bad)
    grid = sweep.cells(["compensate"], [0.1], [0.0], [0.0], [(), (0.05, 0.5)], [math.inf, 30.0])
    tasks = sweep.plan(arrowhead, grid, 2)
    got = [core.comm_columns(S.loads(t.toml)) for t in tasks]
    assert [(c["burst"], c["range"], c["seed"]) for c in got] == [
        ("", None, 0), ("", 30.0, 0),
        ("0.05:0.5", None, 0), ("0.05:0.5", None, 1),
        ("0.05:0.5", 30.0, 0), ("0.05:0.5", 30.0, 1),
    ]  # fmt: skip
    sc = S.loads(tasks[4].toml)
    assert sc.comm.peer_model == "compensate" and sc.comm.range == 30.0
    assert sc.comm_model().link(0, 1).burst == Burst(0.05, 0.5)
    assert sc.comm.seed == sc.robot_plant().seed == 0  # one seed: links and plant


def test_sweep_rows_carry_the_realised_disturbance():
    """The CSV's realised disturbance: pooled over the disturbed robots' logged ticks."""
    from trailerflock import scenario as S
    from trailerflock.experiment import inprocess
    from trailerflock.experiment.core import realised_disturbance

    sc = S.load("line").with_time(t_max=30.0).with_plant(
        seed=3, robots=[{"id": "A2", "disturbance_std": [0.01, 0.002, 0.0]},
                        {"id": "A4", "disturbance_bias": [0.001, 0.0, 0.0]}])  # fmt: skip
    a = inprocess.run(sc).arrays
    got = realised_disturbance(a)
    w = a["disturbance"][:-1][:, [1, 3]].reshape(-1, 3)
    assert got["disturbance_mean"] == ":".join(f"{x:.4g}" for x in w.mean(axis=0))
    assert got["disturbance_std_realised"] == ":".join(f"{x:.4g}" for x in w.std(axis=0))
    std = [float(x) for x in got["disturbance_std_realised"].split(":")]
    assert 0.004 < std[0] < 0.009 and std[2] == 0.0  # A2's 0.01 and A4's none, pooled
    ideal = inprocess.run(S.load("line").with_time(t_max=5.0)).arrays
    assert realised_disturbance(ideal) == {"disturbance_mean": "", "disturbance_std_realised": ""}
