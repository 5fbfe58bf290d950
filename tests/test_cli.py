"""The CLI as a thin layer over the API: run, scenarios, plot; no run overwrites another."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from trailerflock.experiment import cli
from trailerflock.scenario import builtin_names

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--inprocess", "--no-record", "--quiet"]


def run(capsys, *args: str) -> tuple[int, str, str]:
    rc = cli.main(["run", *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_same_out_twice_is_refused_then_overwritten(tmp_path, capsys):
    out = tmp_path / "r"
    rc, stdout, _ = run(capsys, "line", "--t-max", "1", "--out", str(out), *QUICK)
    assert rc == 1 and f"wrote {out}/" in stdout
    first = (out / "summary.json").read_bytes()
    rc, stdout, err = run(capsys, "line", "--t-max", "2", "--out", str(out), *QUICK)
    assert rc == 2 and stdout == ""
    assert err == (
        f"trailerflock: error: --out {out} already holds a run (summary.json, trajectory.npz,"
        " scenario.toml): choose a new --out folder, or pass --overwrite to replace it\n"
    )
    assert (out / "summary.json").read_bytes() == first
    rc, _, _ = run(capsys, "line", "--t-max", "2", "--out", str(out), "--overwrite", *QUICK)
    assert rc == 1
    assert b'"t_end": 2.0' in (out / "summary.json").read_bytes()


def test_default_folders_in_the_same_second_differ(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(time, "strftime", lambda fmt: "20250101-120000")
    wrote = []
    for _ in range(2):
        rc, stdout, _ = run(capsys, "line", "--t-max", "0.5", *QUICK)
        assert rc == 1
        wrote += [line for line in stdout.splitlines() if line.startswith("wrote")]
    assert wrote == ["wrote runs/line-20250101-120000/", "wrote runs/line-20250101-120000-2/"]
    assert (tmp_path / "runs" / "line-20250101-120000" / "summary.json").is_file()
    assert (tmp_path / "runs" / "line-20250101-120000-2" / "summary.json").is_file()


HOLD = """
import sys, time
from trailerflock.experiment import runfolder
c = runfolder.claim(sys.argv[1], "line")
print("claimed", flush=True)
time.sleep(60)
"""


def test_a_folder_held_by_a_live_run_is_refused(tmp_path, capsys):
    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"claimed"
        rc, _, err = run(capsys, "line", "--t-max", "0.5", "--out", str(out), "--overwrite", *QUICK)
    finally:
        proc.kill()
        proc.wait()
    assert rc == 2
    assert err == (
        f"trailerflock: error: --out {out} is in use by a run that is still going"
        f" (pid {proc.pid}): choose a new --out folder\n"
    )
    rc, _, _ = run(capsys, "line", "--t-max", "0.5", "--out", str(out), *QUICK)
    assert rc == 1, "the dead holder's claim should be stale"


def test_option_out_of_range_is_one_line(tmp_path, capsys):
    rc, _, err = run(capsys, "line", "--agent-timeout", "0", "--out", str(tmp_path / "r"))
    assert rc == 2
    assert err == "trailerflock: error: agent_timeout must be > 0 seconds, got 0.0\n"
    assert not (tmp_path / "r").exists()


def test_scenarios_lists_the_builtins(capsys):
    assert cli.main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == builtin_names()
    assert any(line.startswith("line") and "6 robots, 2 obstacles" in line for line in lines)


def test_plot_writes_the_figures_of_a_run(tmp_path, capsys):
    out = tmp_path / "r"
    run(capsys, "line", "--t-max", "1", "--out", str(out), *QUICK)
    assert cli.main(["plot", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(Path(p).name for p in printed) == sorted(
        ["workspace.png", "lyapunov.png", "speeds.png", "sigma_leader.png", "headings.png"]
    )
    assert all(Path(p).stat().st_size > 1000 for p in printed)
    assert cli.main(["plot", str(tmp_path)]) == 2
    assert "holds no finished run" in capsys.readouterr().err


def _resolve_main():
    spec = importlib.util.spec_from_file_location("resolve", ROOT / "deploy/resolve_scenario.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def test_resolve_scenario_takes_the_same_overrides(capsys):
    main = _resolve_main()
    assert main(["line", "--delay", "0.2", "--t-max", "9", "--peer-model", "hold"]) == 0
    data = tomllib.loads(capsys.readouterr().out)
    assert data["comm"]["delay"] == 0.2 and data["comm"]["peer_model"] == "hold"
    assert data["run"]["t_max"] == 9.0
    assert main(["line", "--drop", "2"]) == 2
    assert "'comm.drop' must be in [0, 1)" in capsys.readouterr().err


def test_resolve_scenario_uses_no_private_cli_name():
    text = (ROOT / "deploy/resolve_scenario.py").read_text()
    assert "cli._" not in text


@pytest.mark.parametrize("flag", ["--dt", "--H"])
def test_time_overrides_are_validated(flag, tmp_path, capsys):
    rc, _, err = run(capsys, "line", flag, "0.07", "--out", str(tmp_path / "r"), *QUICK)
    assert rc == 2 and "must be a whole multiple of 'run.dt'" in err
    assert not (tmp_path / "r").exists()


def _line_with(tmp_path: Path, name: str, edit) -> Path:
    """The built-in `line` with `edit(data)` applied, written to tmp_path/NAME.toml."""
    import tomli_w

    data = tomllib.loads((ROOT / "scenario/builtins/line.toml").read_text())
    data["run"]["t_max"] = 1.0
    edit(data)
    path = tmp_path / f"{name}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _set(path: tuple, value):
    def edit(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    "name,where,value,needle",
    [
        ("slash", ("robots", 2, "id"), "A 3/x*", "'robots[2].id' must be 1-32 letters"),
        ("long", ("robots", 2, "id"), "x" * 300, "'robots[2].id' must be 1-32 letters"),
        (
            "minus",
            ("robots", 1, "start", "v"),
            "-" * 100_000 + "1",
            "'robots[1].start.v' (robot A2) must be a number or a short expression",
        ),
    ],
    ids=["slash-id", "300-character-id", "100000-signs"],
)
def test_what_broke_the_launcher_is_one_line_in_distributed_mode(
    tmp_path, name, where, value, needle
):
    """`trailerflock run FILE` (distributed, the default) with an id that is no file name, or
    an expression of 100,000 signs: one error line, exit 2, nothing started, no folder made."""
    path = _line_with(tmp_path, name, _set(where, value))
    for out in ([], ["--out", str(tmp_path / "out")]):
        proc = subprocess.run(
            [sys.executable, "-m", "trailerflock.experiment.cli", "run", str(path), *out],
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
            timeout=120,
            cwd=tmp_path,
        )
        assert proc.returncode == 2, proc.stderr[-2000:]
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("trailerflock: error: "), proc.stderr[-2000:]
        assert needle in lines[0] and str(path) in lines[0] and len(lines[0]) < 300, lines[0]
        assert "Traceback" not in proc.stderr and proc.stdout == ""
        assert sorted(p.name for p in tmp_path.iterdir()) == [path.name], "a folder was made"
