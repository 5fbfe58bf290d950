"""The experiment core (experiment/core.py): sweep, study and margin give the same row for the
same run; a study resumed under other result columns refuses; tf.margin is what the CLI gives."""

from __future__ import annotations

import json
import subprocess

import pytest
from helpers import CLI

import trailerflock as tf
from trailerflock.experiment import cli, core

T_MAX = 5.0
SETTINGS = {"peer_model": "hold", "delay": 0.1, "drop": 0.1}  # drops: the seed matters


def spec(out_of: str = "line") -> dict:
    return {"name": "same-row", "seeds": 2, "scenarios": {"names": [out_of]},
            "grid": {k: [v] for k, v in SETTINGS.items()}, "run": {"t_max": T_MAX}}  # fmt: skip


def test_sweep_study_and_margin_give_the_same_row(tmp_path):
    """Seed 1 of (line, hold, delay 0.1, drop 0.1, t_max 5): the sweep's row, the study's and the
    margin search's failure row (drop 0.1 is the mildest end of the bracket, and reaching t_max
    unconverged is a failure without accept_t_max) are one row, column for column."""
    sw = tf.sweep("line", **SETTINGS, seeds=2, t_max=T_MAX, jobs=1, out=tmp_path / "sweep")
    st = tf.study(spec(), tmp_path / "study", jobs=1)
    mg = tf.margin("line", "hold", over="drop", low=0.1, high=0.2, delay=0.1, seed=1,
                   t_max=T_MAX, jobs=1)  # fmt: skip
    (a,) = [r for r in sw.rows if r["seed"] == 1]
    (b,) = [r for r in st.rows if r["seed"] == 1]
    assert mg.margin is None and mg.first_fail == 0.1
    c = mg.failure
    assert list(c) == list(core.COLUMNS)
    assert {k: a[k] for k in core.COLUMNS} == {k: b[k] for k in core.COLUMNS} == c
    assert (c["seed"], c["plant_seed"], c["outcome"]) == (1, 1, "t_max")  # one seed, both draws
    seed0 = [r for r in sw.rows if r["seed"] == 0][0]
    assert seed0["formation_error_end"] != c["formation_error_end"]  # the seed did matter


def test_a_study_resumed_under_other_columns_refuses_with_one_line(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "study"
    spec_file = tmp_path / "spec.toml"
    import tomli_w

    spec_file.write_text(tomli_w.dumps({**spec(), "seeds": 1}))
    assert cli.main(["study", str(spec_file), "--out", str(folder), "--jobs", "1", "--quiet"]) == 0
    manifest = json.loads((folder / "study.json").read_text())
    assert manifest["columns"] == list(core.COLUMNS)
    before = (folder / "study.parquet").read_bytes()
    capsys.readouterr()

    monkeypatch.setattr(core, "COLUMNS", (*core.COLUMNS, "an_extra_column"))
    rc = cli.main(["study", str(spec_file), "--out", str(folder), "--jobs", "1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err == (f"trailerflock: error: {folder} holds a table with other result columns (this"
                   " version adds an_extra_column): use another --out, or the version that wrote"
                   " it\n")  # fmt: skip
    assert (folder / "study.parquet").read_bytes() == before  # nothing mixed in

    monkeypatch.undo()
    del manifest["columns"]  # a folder written before the columns were versioned
    (folder / "study.json").write_text(json.dumps(manifest))
    with pytest.raises(tf.ExperimentError, match="written before result columns were versioned"):
        tf.study(spec_file, folder, jobs=1)


def test_tf_margin_is_what_the_cli_gives():
    args = ["margin", "line", "--peer-model", "hold", "--max-delay", "2", "--t-max", str(T_MAX),
            "--accept-t-max", "--jobs", "1"]  # fmt: skip
    out = subprocess.run([*CLI, *args, "--json", "-"], capture_output=True, text=True,
                         timeout=300, check=True)  # fmt: skip
    text, line = out.stdout.rsplit("\n", 2)[:2]
    got = json.loads(line)
    api = tf.margin("line", "hold", max_delay=2, t_max=T_MAX, accept_t_max=True, jobs=1).to_json()
    for key in set(api) - {"wall", "text"}:
        assert got[key] == api[key], key
    assert got["text"].rsplit("wall", 1)[0] == api["text"].rsplit("wall", 1)[0]
    assert text.rsplit("wall", 1)[0] == api["text"].rsplit("wall", 1)[0]
    assert got["runs"] == [[1, "t_max"], [2, "t_max"]] and got["capped"] and got["margin"] == 2


def test_an_unknown_peer_model_gets_a_colour_of_its_own():
    from trailerflock.experiment import plots

    assert plots.model_color("hold") == "tab:orange"
    new = plots.model_color("extrapolate")
    assert new in plots.SPARE_COLORS and new == plots.model_color("extrapolate")
    assert plots.model_order(["extrapolate", "predict", "hold"]) == ["hold", "predict",
                                                                     "extrapolate"]  # fmt: skip


def test_path_length_leader_is_the_leaders_tractor_path():
    """The column of docs/extending.md §4's worked example: from the run's own arrays."""
    import numpy as np

    from trailerflock.experiment import inprocess

    sc = tf.load("line").with_time(t_max=T_MAX)
    res = inprocess.run(sc)
    row = core.make_row(sc, res.arrays, res.summary)
    xy = res.arrays["state"][:, 0, :2]
    steps = [float(np.hypot(*(b - a))) for a, b in zip(xy[:-1], xy[1:], strict=True)]
    assert row["path_length_leader"] == pytest.approx(sum(steps), rel=1e-12)
    assert row["path_length_leader"] >= float(np.hypot(*(xy[-1] - xy[0]))) > 0


@pytest.mark.parametrize("command", [["sweep", "line"], ["margin", "line", "--peer-model", "hold"]])
def test_plant_seed_is_refused_where_the_seed_drives_the_plant(command, tmp_path, capsys):
    rc = cli.main([*command, "--plant-seed", "3", "--t-max", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith("trailerflock: error: --plant-seed: the seed of a run drives its links")
