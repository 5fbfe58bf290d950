"""`trailerflock recover DIR`: finish a run folder whose world process died before writing its
files, from the world's journal (world/journal.py).

The launcher calls `finish_run` after every distributed run; a user can call the command on a
folder left by a killed launcher or a lost host. From the journal's complete ticks it writes
trajectory.npz, summary.json (outcome `world_lost` unless told otherwise, `t_end` the last
complete tick, `recovered: true`) and scenario.toml, and repairs a recording.rrd whose writer was
killed. A folder that already holds a finished run is left as it is.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..scenario import Scenario, ScenarioError, load, loads
from ..world.journal import JOURNAL_NAME, JournalError, read_journal
from ..world.lockstep import Lockstep
from ..world.rules import Ending
from ..world.trajectory import summarize, write_run

SUMMARY = "summary.json"
RECORDING = "recording.rrd"


class RecoverError(ValueError):
    """A folder that cannot be recovered: no journal and no scenario, or an unreadable journal."""


@dataclass(frozen=True)
class Recovered:
    """What `recover` did: `status` is "recovered" (files written from the journal),
    "start_only" (no journal: the start state alone) or "finished" (the run had its files);
    the outcome and last tick in summary.json; the recording's state (see `_recording_state`);
    bytes of a torn last record that were dropped."""

    out: Path
    status: str
    outcome: str
    ticks: int
    t_end: float
    recording: str
    torn_bytes: int = 0


def _recording_state(out: Path, check: str) -> str:
    """What became of recording.rrd. `check`: "verify" (verify, repair if needed), "repair"
    (its writer was killed: rewrite it at once, one `rerun` call of the three a verified repair
    costs), "none". Returns "ok", "repaired", "unreadable", "missing" or "unchecked"."""
    path = out / RECORDING
    if not path.exists():
        return "missing"
    if check == "none":
        return "unchecked"  # (and no import of rerun, seconds on a busy machine)
    from ..recorder.recording import repair_rrd, rerun_cli

    if check == "verify":
        return "ok" if repair_rrd(path) else "unreadable"
    if check == "repair":
        tmp = path.with_suffix(".repair.rrd")
        done = subprocess.run(
            [rerun_cli(), "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True
        )
        if done.returncode != 0:
            tmp.unlink(missing_ok=True)
            return "unreadable"
        tmp.replace(path)
        return "repaired"
    return "unchecked"


def recover(
    out: Path,
    outcome: str = "world_lost",
    reason: str | None = None,
    *,
    recording: str = "verify",
) -> Recovered:
    """Write the run files of `out` from its journal unless summary.json is there already;
    `recording` says what to do with recording.rrd (see `_recording_state`)."""
    out = Path(out)
    if not out.is_dir():
        raise RecoverError(f"{out}: no such run folder")
    journal = out / JOURNAL_NAME
    summary_path = out / SUMMARY
    if summary_path.exists():
        try:
            done = json.loads(summary_path.read_text())
        except (OSError, ValueError) as exc:
            raise RecoverError(f"{summary_path}: unreadable ({exc})") from exc
        return Recovered(
            out,
            "finished",
            str(done.get("outcome")),
            int(done.get("ticks", 0)),
            float(done.get("t_end", 0.0)),
            _recording_state(out, recording),
        )
    torn, wall, created = 0, 0.0, None
    if journal.exists():
        try:
            contents = read_journal(journal)
            sc = loads(contents.header.scenario_toml, source=f"{journal} (its scenario)")
        except (JournalError, ScenarioError, OSError) as exc:
            raise RecoverError(f"{journal}: {exc}") from exc
        run_id = contents.header.run_id
        created = contents.header.created_unix
        torn = contents.torn_bytes
        status = "recovered" if contents.ticks else "start_only"
        if contents.ticks:
            wall = float(contents.records["wall"][-1])
    elif (out / "scenario.toml").exists():
        try:
            sc = load(out / "scenario.toml")
        except ScenarioError as exc:
            raise RecoverError(str(exc)) from exc
        contents, run_id, status = None, _run_id(out), "start_only"
    else:
        raise RecoverError(f"{out}: neither {JOURNAL_NAME} nor scenario.toml: nothing to recover")
    arrays = _arrays(sc, contents)
    K = arrays["t"].shape[0]
    tick, t = K - 1, float(arrays["t"][-1])
    why = reason or (
        f"the world process was lost after tick {tick} (t = {t:.1f});"
        f" files recovered from its {'journal' if status == 'recovered' else 'scenario'}"
    )
    extra = {
        "run_id": run_id,
        "recovered": True,
        "recovered_from": JOURNAL_NAME if status == "recovered" else "scenario.toml",
        "torn_bytes": torn,
        "ended_at_unix": created + wall if created is not None else None,
        "dropped_messages": {},
    }
    summary = summarize(arrays, Ending(outcome, tick, t, why), sc, wall_s=wall, mode="distributed")
    summary.update(extra)
    write_run(out, arrays, summary, sc)
    journal.unlink(missing_ok=True)
    return Recovered(out, status, outcome, tick, t, _recording_state(out, recording), torn)


def _arrays(sc: Scenario, contents) -> dict[str, np.ndarray]:
    """The journal's ticks in trajectory.npz form, or the start row alone (as the world logs it:
    Lockstep, so in the true geometry where it differs)."""
    book = Lockstep(sc)
    if contents is not None and contents.ticks:
        final = contents.records["state"][-1]
        sigma = book.stepper.sigma(final) if np.isfinite(final).all() else None
        return contents.arrays(final_sigma=sigma, delta=book.p.delta)
    book.start()
    return book.arrays()


def _run_id(out: Path) -> str | None:
    try:
        return json.loads((out / "run.json").read_text()).get("run_id")
    except (OSError, ValueError, AttributeError):
        return None


def finish_run(out: Path, *, recorder_killed: bool = False, interrupted: str | None = None) -> dict:
    """The launcher's last step: recover the folder if the world wrote no summary (outcome
    `world_lost`, or `interrupted` with reason `interrupted` when the launcher was stopped
    before the world could write), rewrite the recording if its writer was killed; returns
    summary.json's contents."""
    outcome = "interrupted" if interrupted else "world_lost"
    mode = "repair" if recorder_killed else "none"
    recover(out, outcome, interrupted, recording=mode)
    return json.loads((Path(out) / SUMMARY).read_text())


def cmd_recover(args: argparse.Namespace) -> int:
    try:
        r = recover(Path(args.dir), outcome=args.outcome)
    except RecoverError as exc:
        print(f"trailerflock: error: {exc}", file=sys.stderr)
        return 2
    if r.status == "finished":
        print(f"{r.out}: a finished run ({r.outcome} at t = {r.t_end:.1f}); nothing to recover")
    else:
        torn = f"; dropped a torn record ({r.torn_bytes} bytes)" if r.torn_bytes else ""
        print(
            f"{r.out}: {r.outcome} at t = {r.t_end:.1f} after {r.ticks} ticks"
            f" ({r.status}{torn}); recording {r.recording}"
        )
    return 0 if r.recording != "unreadable" else 1


def register(sub) -> None:
    """Add the `recover` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "recover", help="write a run folder's files from the world's journal after a crash"
    )
    p.add_argument("dir", help="the run folder (holding journal.bin)")
    p.add_argument(
        "--outcome", default="world_lost", help="outcome to record (default: world_lost)"
    )
    p.set_defaults(func=cmd_recover)
