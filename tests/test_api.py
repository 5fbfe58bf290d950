"""The Python API: scenario copies, runs and their results, run folders, sweeps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import trailerflock as tf
from trailerflock.experiment import cli, inprocess, runfolder

T_MAX = 3.0


@pytest.fixture(scope="module")
def line() -> tf.Scenario:
    return tf.load("line").with_time(t_max=T_MAX)


@pytest.fixture(scope="module")
def reference(line) -> dict:
    return inprocess.run(line).arrays


def _imported(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"import sys; {code}; print(' '.join(sys.modules))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return set(out.split())


def test_import_is_lazy():
    """`import trailerflock` loads nothing else; an agent process does not pay for the API."""
    bare = _imported("import trailerflock")
    assert "numpy" not in bare and "trailerflock.experiment.api" not in bare
    agent = _imported("import trailerflock.agents.node")
    assert "trailerflock.experiment.api" not in agent
    assert "pandas" not in agent
    api = _imported("import trailerflock; trailerflock.run")
    assert "trailerflock.experiment.api" in api and "pandas" not in api


def test_the_command_line_and_the_recorder_process_stay_light(tmp_path):
    """`trailerflock --help` (every subcommand's parser) imports no rerun; the recorder process
    keeps pandas out (pyarrow would import it on rerun's first string) and still records."""
    cli = _imported("from trailerflock.experiment import cli; cli.build_parser()")
    assert "trailerflock.recorder.node" in cli and "rerun" not in cli
    code = (
        "from trailerflock.recorder.node import hide_pandas; hide_pandas();"
        " from trailerflock.recorder.recording import Recorder; from trailerflock import load;"
        f" rec = Recorder(load('line'), {str(tmp_path / 'r.rrd')!r}); rec.close()"
    )
    recorder = _imported(code)
    assert "rerun" in recorder and "pandas" not in recorder


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        _ = tf.nonesuch


def test_with_comm_and_with_time_are_validated_copies(line):
    sc = line.with_comm(delay=0.2, drop=0.1, peer_model="hold", seed=3)
    assert (sc.comm.delay, sc.comm.drop, sc.comm.peer_model, sc.comm.seed) == (0.2, 0.1, "hold", 3)
    assert line.comm.delay == 0.0 and line.comm.peer_model == "predict"
    sc = line.with_time(t_max=7.0, dt=0.05)
    assert (sc.t_max, sc.dt, sc.H, sc.substeps) == (7.0, 0.05, 0.1, 2)
    assert line.with_comm(delay=np.float64(0.3)).comm.delay == 0.3
    links = [{"from": "A1", "to": "A2", "delay": 0.5}]
    assert line.with_comm(links=links).comm.links[0].delay == 0.5


@pytest.mark.parametrize(
    "change,flag,needle",
    [
        ({"delay": -1.0}, ["--delay", "-1"], "'comm.delay' must not be negative"),
        ({"drop": 1.5}, ["--drop", "1.5"], "'comm.drop' must be in [0, 1)"),
        ({"H": 0.25}, ["--H", "0.25"], "'run.H' = 0.25 must be a whole multiple"),
        ({"t_max": -5.0}, ["--t-max", "-5"], "'run.t_max' must be positive"),
        ({"seed": -1}, ["--seed", "-1"], "'comm.seed' must be an integer in [0, 2**63)"),
    ],
)
def test_copy_errors_are_the_cli_messages(line, change, flag, needle, capsys):
    time_keys = {"t_max", "dt", "H"}
    with pytest.raises(tf.ScenarioError) as exc:
        if set(change) <= time_keys:
            line.with_time(**change)
        else:
            line.with_comm(**change)
    assert needle in str(exc.value)
    base = tf.load("line")
    with pytest.raises(tf.ScenarioError) as exc_base:
        (base.with_time if set(change) <= time_keys else base.with_comm)(**change)
    rc = cli.main(["run", "line", "--inprocess", *flag])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == f"trailerflock: error: {exc_base.value}\n"


def test_unknown_comm_key_is_refused(line):
    with pytest.raises(tf.ScenarioError, match=r"unknown key\(s\) \['dleay'\] in 'comm'"):
        line.with_comm(dleay=0.2)


def test_run_inprocess_equals_the_reference(line, reference, tmp_path):
    res = tf.run(line, out=tmp_path / "r", record=False)
    assert isinstance(res, tf.Result)
    assert res.folder == tmp_path / "r"
    assert res.outcome == res.summary["outcome"] == "t_max"
    assert res.reason == res.summary["reason"]
    for name in ("t", "state", "sigma", "lyapunov", "clearance", "peer_age"):
        assert np.array_equal(getattr(res, name), reference[name]), name
    assert res.state.shape == (31, 6, 7)
    assert res.recording is None
    again = tf.open_run(res.folder)
    assert again.summary == res.summary and np.array_equal(again.state, res.state)
    assert again.scenario == line


def test_run_a_toml_path_with_recording(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(tf.load("line").with_time(t_max=1.0).to_toml())
    res = tf.run(path, out=tmp_path / "rec")
    assert res.t[-1] == pytest.approx(1.0)
    assert res.recording == tmp_path / "rec" / "recording.rrd"
    assert res.recording.stat().st_size > 1000


def test_dataframe_is_one_row_per_tick_and_robot(line, tmp_path):
    res = tf.run(line, out=tmp_path / "r", record=False)
    df = res.to_dataframe()
    K, n = res.state.shape[:2]
    assert len(df) == K * n
    row = df[(df.tick == 7) & (df.robot == "A3")].iloc[0]
    assert row.x == res.state[7, 2, 0] and row.omega2 == res.state[7, 2, 6]
    assert row.sigma2 == res.sigma[7, 2, 1] and row.lyapunov == res.lyapunov[7]
    assert row.clearance_robot == res.clearance[7, 1] and row.t == res.t[7]


def test_dataframe_without_pandas_says_what_to_install(line, tmp_path, monkeypatch):
    res = tf.run(line, out=tmp_path / "r", record=False)
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match="needs pandas.*pip install pandas"):
        res.to_dataframe()


def test_plot_writes_the_figures(line, tmp_path):
    res = tf.run(line, out=tmp_path / "r", record=False, plots=True)
    names = sorted(p.name for p in res.figures)
    assert names == sorted(
        ["workspace.png", "lyapunov.png", "speeds.png", "sigma_leader.png", "headings.png"]
    )
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in res.figures)


def test_show_explains_what_is_missing(line, tmp_path):
    res = tf.run(line, out=tmp_path / "r", record=False)
    with pytest.raises(tf.RunFolderError, match="holds no recording.rrd"):
        res.show()
    from rerun import notebook

    if not notebook.HAS_NOTEBOOK:
        res = tf.run(line.with_time(t_max=0.5), out=tmp_path / "rec")
        with pytest.raises(ImportError, match="pip install rerun-notebook"):
            res.show()


def test_open_run_of_a_folder_without_a_run(tmp_path):
    with pytest.raises(tf.RunFolderError, match="holds no finished run"):
        tf.open_run(tmp_path)


def test_bad_options_raise_option_error(line, tmp_path):
    with pytest.raises(tf.OptionError, match="agent_timeout"):
        tf.run(line, out=tmp_path / "r", agent_timeout=-1)
    with pytest.raises(tf.OptionError, match="wire"):
        tf.run(line, out=tmp_path / "r", wire="smoke")
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------- no overwrite


def test_out_holding_a_run_is_refused_and_overwrite_replaces_it(line, tmp_path):
    out = tmp_path / "r"
    first = tf.run(line.with_time(t_max=1.0), out=out)
    before = (out / "summary.json").read_bytes()
    with pytest.raises(tf.RunFolderError) as exc:
        tf.run(line, out=out, record=False)
    msg = str(exc.value)
    assert str(out) in msg and "already holds a run" in msg and "--overwrite" in msg
    assert (out / "summary.json").read_bytes() == before
    (out / "notes.txt").write_text("mine")
    res = tf.run(line, out=out, record=False, overwrite=True)
    assert res.t[-1] == pytest.approx(T_MAX) and first.t[-1] == pytest.approx(1.0)
    assert not (out / "recording.rrd").exists(), "the old run's recording was left behind"
    assert (out / "notes.txt").read_text() == "mine", "a file that is not a run file was removed"
    assert not (out / runfolder.LOCK_NAME).exists()


def test_default_folders_never_collide(tmp_path, monkeypatch):
    monkeypatch.setattr(time, "strftime", lambda fmt: "20250101-120000")
    claims: list[runfolder.Claim] = []
    lock = threading.Lock()

    def take() -> None:
        c = runfolder.claim(None, "line", root=tmp_path)
        with lock:
            claims.append(c)

    threads = [threading.Thread(target=take) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    names = sorted(c.path.name for c in claims)
    assert len(set(names)) == 8
    assert "line-20250101-120000" in names and "line-20250101-120000-8" in names
    for c in claims:
        c.release()


def test_default_folder_name_is_one_safe_component(tmp_path):
    with runfolder.claim(None, "../../etc/x y", root=tmp_path) as c:
        assert c.path.parent == tmp_path and c.path.name.startswith("_.._etc_x_y-")


HOLD = """
import sys, time
from pathlib import Path
from trailerflock.experiment import runfolder
c = runfolder.claim(Path(sys.argv[1]), "line")
print("claimed", flush=True)
time.sleep(60)
"""


def test_a_folder_in_use_is_refused_and_a_dead_claim_is_stale(tmp_path):
    out = tmp_path / "r"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "claimed"
        with pytest.raises(tf.RunFolderError, match=rf"in use by a run .*\(pid {proc.pid}\)"):
            runfolder.claim(out, "line")
        with pytest.raises(tf.RunFolderError, match="in use"):
            runfolder.claim(out, "line", overwrite=True)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert (out / runfolder.LOCK_NAME).exists(), "the killed holder's lock file stays"
    with runfolder.claim(out, "line") as c:
        assert c.path == out
        pid = int((out / runfolder.LOCK_NAME).read_text().split()[0])
        assert pid == os.getpid()


def test_one_folder_two_claims_in_one_process(tmp_path):
    with (
        runfolder.claim(tmp_path / "r", "line"),
        pytest.raises(tf.RunFolderError, match="in use"),
    ):
        runfolder.claim(tmp_path / "r", "line")
    with runfolder.claim(tmp_path / "r", "line"):
        pass


# ---------------------------------------------------------------- sweeps and distributed


def test_sweep_returns_its_rows(tmp_path):
    res = tf.sweep(
        "line", delay=[0.0, 0.3], peer_model="hold", t_max=2.0, jobs=1, out=tmp_path / "s"
    )
    assert [(r["peer_model"], r["delay"]) for r in res.rows] == [("hold", 0.0), ("hold", 0.3)]
    assert all(r["outcome"] == "t_max" and r["t_end"] == pytest.approx(2.0) for r in res.rows)
    assert res.figure.is_file() and (res.folder / "sweep.csv").is_file()
    df = res.to_dataframe()
    assert list(df.delay) == [0.0, 0.3]
    single = tf.run(
        tf.load("line").with_time(t_max=2.0).with_comm(peer_model="hold", delay=0.3),
        out=tmp_path / "one",
        record=False,
    )
    assert res.rows[1]["min_clearance_robot"] == single.summary["min_clearance_robot"]
    with pytest.raises(tf.ExperimentError, match="unknown peer model"):
        tf.sweep("line", peer_model="guess", out=tmp_path / "bad")


def test_distributed_run_through_the_api_is_bitwise_the_reference(line, reference, tmp_path):
    res = tf.run(line, distributed=True, out=tmp_path / "d", record=False)
    assert res.summary["mode"] != "inprocess"
    assert np.array_equal(res.state, reference["state"])
    assert json.loads((tmp_path / "d" / "summary.json").read_text())["outcome"] == "t_max"


def test_the_package_root_offers_exactly_the_api():
    """`trailerflock`'s lazy names are the API module's public names, no more, no fewer."""
    import trailerflock
    from trailerflock.experiment import api

    assert set(trailerflock._API) == set(api.__all__)
    assert all(getattr(trailerflock, name) is getattr(api, name) for name in api.__all__)
