"""Chaos trials: kill one random process of a distributed run at a random tick; nothing is lost.

    python benchmarks/chaos.py --trials 20 --seed 1 [--t-max 30] [--scenario arrowhead]

Each trial starts `trailerflock run`, waits until the world's journal holds a randomly drawn tick,
then sends SIGKILL or SIGTERM to one randomly drawn process: the world, an agent, the recorder
or the launcher. A trial passes when, within `--deadline` seconds (5) of the kill, every process
of the run has ended; summary.json names the expected outcome (world SIGKILL: world_lost, world
SIGTERM or launcher: interrupted, agent: agent_lost, recorder: recorder_lost); trajectory.npz
holds every tick up to summary's t_end (one row per H, all finite); recording.rrd passes
`rerun rrd verify`. Draws are seeded; timings are not. Prints one line per trial and a tally per
killed role, signal and outcome; exits 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from procs import alive, descendants  # benchmarks/procs.py, beside this script

from trailerflock.recorder.recording import verify_rrd
from trailerflock.scenario import load
from trailerflock.world.journal import JOURNAL_NAME, count_records

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]
ROLES = ("world", "agent", "recorder", "launcher")
SIGNALS = ("SIGKILL", "SIGTERM")
EXPECTED = {
    ("world", "SIGKILL"): "world_lost",
    ("world", "SIGTERM"): "interrupted",
    ("agent", "SIGKILL"): "agent_lost",
    ("agent", "SIGTERM"): "agent_lost",
    ("recorder", "SIGKILL"): "recorder_lost",
    ("recorder", "SIGTERM"): "recorder_lost",
    ("launcher", "SIGKILL"): "interrupted",
    ("launcher", "SIGTERM"): "interrupted",
}


@dataclass
class Trial:
    """One trial: what was killed and when (`killed_tick`: journal records at the kill), how the
    run ended, seconds from the kill until its last process was gone (`exits`: per process;
    `world_end_s`: until the world decided the ending), what went wrong. `missed`: the run had
    ended on its own before the kill landed (no evidence either way; the trial is drawn again)."""

    index: int
    role: str
    signal: str
    target_tick: int
    victim: str = ""
    killed_tick: int | None = None
    outcome: str = "missed"
    ticks: int | None = None
    end_s: float | None = None
    world_end_s: float | None = None
    exits: dict[str, float] = field(default_factory=dict)
    leftovers: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    missed: bool = False

    @property
    def ok(self) -> bool:
        return not self.problems


def _check_folder(out: Path, H: float, trial: Trial, killed_unix: float) -> None:
    try:
        summary = json.loads((out / "summary.json").read_text())
        with np.load(out / "trajectory.npz") as z:
            t, state = z["t"], z["state"]
    except (OSError, ValueError, KeyError) as exc:
        trial.problems.append(f"folder does not load: {exc}")
        return
    trial.outcome, trial.ticks = summary["outcome"], summary["ticks"]
    ended = summary.get("ended_at_unix")
    if ended is not None:
        trial.world_end_s = round(ended - killed_unix, 3)
        if summary["outcome"] in ("t_max", "converged") and ended <= killed_unix:
            trial.missed = True
    if t.shape[0] != summary["ticks"] + 1 or abs(t[-1] - summary["t_end"]) > 1e-9:
        trial.problems.append(f"trajectory has {t.shape[0]} rows, summary {summary['ticks']} ticks")
    if t.shape[0] > 1 and np.max(np.abs(np.diff(t) - H)) > 1e-9:
        trial.problems.append("trajectory misses rows")
    if not np.isfinite(state).all():
        trial.problems.append("trajectory holds non-finite states")
    ok, text = verify_rrd(out / "recording.rrd")
    if not ok:
        trial.problems.append(f"recording does not verify: {text[-200:]}")


def run_trial(trial: Trial, args: argparse.Namespace, out: Path, rng: random.Random) -> Trial:
    """Start a run, kill the drawn process at the drawn tick, check what the run left."""
    sc = load(args.scenario)
    log = open(out.with_suffix(".log"), "wb")  # noqa: SIM115 (closed below)
    cmd = [*CLI, "run", args.scenario, "--t-max", str(args.t_max), "--out", str(out), "--quiet"]
    launcher = subprocess.Popen(cmd, stdout=log, stderr=log, stdin=subprocess.DEVNULL)
    seen: set[int] = {launcher.pid}
    try:
        info = None
        deadline = time.monotonic() + args.startup
        while info is None and time.monotonic() < deadline and launcher.poll() is None:
            seen |= descendants(launcher.pid)
            with contextlib.suppress(OSError, ValueError):
                info = json.loads((out / "run.json").read_text())
            time.sleep(0.02)
        if info is None:
            trial.problems.append("the run did not start")
            return trial
        pids: dict[str, int] = info["pids"]
        seen |= set(pids.values())
        agents = sorted(name for name in pids if name.startswith("agent"))
        trial.victim = {"world": "world", "recorder": "recorder", "launcher": "launcher"}.get(
            trial.role
        ) or rng.choice(agents)
        victim = launcher.pid if trial.role == "launcher" else pids[trial.victim]
        journal = out / JOURNAL_NAME
        reached, scanned = 0, 0.0
        while launcher.poll() is None:
            now_count = count_records(journal)
            if now_count < reached:  # the world removed its journal: the run is over
                break
            reached = now_count
            if reached >= trial.target_tick + 1:
                break
            if time.monotonic() > deadline + 120:
                trial.problems.append("the target tick was not reached")
                return trial
            if time.monotonic() > scanned:
                seen |= descendants(launcher.pid)
                scanned = time.monotonic() + 0.3
            time.sleep(0.002)
        if launcher.poll() is not None or reached < trial.target_tick + 1:
            trial.missed = True
            trial.problems.append("missed: the run ended before the kill")
            return trial
        trial.killed_tick = reached - 1
        names = {pid: name for name, pid in pids.items()} | {launcher.pid: "launcher"}
        killed, killed_unix = time.monotonic(), time.time()
        os.kill(victim, getattr(signal, trial.signal))
        limit = killed + args.patience
        while time.monotonic() < limit:
            if launcher.poll() is None and time.monotonic() > scanned:
                seen |= descendants(launcher.pid)
                scanned = time.monotonic() + 0.3
            for pid, name in names.items():
                if name not in trial.exits and not alive(pid):
                    trial.exits[name] = round(time.monotonic() - killed, 3)
            if launcher.poll() is not None and not any(alive(p) for p in seen):
                break
            time.sleep(0.01)
        trial.end_s = round(time.monotonic() - killed, 3)
        trial.leftovers = sorted(p for p in seen if alive(p))
    finally:
        for pid in seen:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            launcher.wait(timeout=10)
        log.close()
    if trial.leftovers:
        trial.problems.append(f"processes left: {trial.leftovers}")
    if trial.end_s > args.deadline:
        trial.problems.append(f"ended {trial.end_s:.2f} s after the kill (> {args.deadline:g})")
    _check_folder(out, sc.H, trial, killed_unix)
    expected = EXPECTED[(trial.role, trial.signal)]
    if trial.missed:
        trial.problems.append(f"missed: the run ended ({trial.outcome}) before the kill")
    elif trial.outcome != expected:
        trial.problems.append(f"outcome {trial.outcome}, expected {expected}")
    return trial


def draw(args: argparse.Namespace, rng: random.Random) -> list[Trial]:
    """The seeded draws: role, signal and target tick of every trial."""
    last = int(round(args.t_max / load(args.scenario).H))
    hi = max(6, int(0.6 * last))
    if args.one_per_role:
        roles = [ROLES[i % len(ROLES)] for i in range(args.trials)]
        rng.shuffle(roles)
    else:
        roles = [rng.choice(ROLES) for _ in range(args.trials)]
    return [Trial(i, r, rng.choice(SIGNALS), rng.randint(5, hi)) for i, r in enumerate(roles)]


def tally(trials: list[Trial]) -> str:
    """One line per killed role and signal: how many trials, their outcomes, the slowest end."""
    groups: dict[tuple[str, str], list[Trial]] = collections.defaultdict(list)
    for t in trials:
        groups[(t.role, t.signal)].append(t)
    lines = [f"{'role':9s} {'signal':8s} {'n':>2s} {'ok':>2s}  {'max end s':>9s}  outcomes"]
    for (role, sig), ts in sorted(groups.items()):
        outcomes = collections.Counter(t.outcome for t in ts)
        ends = [t.end_s for t in ts if t.end_s is not None]
        worst = f"{max(ends):9.2f}" if ends else f"{'-':>9s}"
        what = ", ".join(f"{o} x{c}" for o, c in sorted(outcomes.items()))
        lines.append(f"{role:9s} {sig:8s} {len(ts):2d} {sum(t.ok for t in ts):2d}  {worst}  {what}")
    ok = sum(t.ok for t in trials)
    lines.append(f"{ok}/{len(trials)} trials passed")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default="arrowhead")
    ap.add_argument("--t-max", type=float, default=30.0)
    ap.add_argument("--deadline", type=float, default=5.0, help="seconds a trial may take to end")
    ap.add_argument("--patience", type=float, default=30.0, help="seconds to wait before giving up")
    ap.add_argument("--startup", type=float, default=120.0, help="seconds a run may take to start")
    ap.add_argument("--one-per-role", action="store_true", help="cycle through the roles evenly")
    ap.add_argument("--out", type=Path, help="folder for the trial folders (default: a temp one)")
    ap.add_argument("--keep", action="store_true", help="keep the trial folders")
    ap.add_argument("--json", type=Path, help="also write the trials as JSON here")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    base = args.out or Path(tempfile.mkdtemp(prefix="chaos-"))
    base.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    trials = draw(args, rng)
    done = []
    for trial in trials:
        out = base / f"trial-{trial.index:02d}-{trial.role}-{trial.signal}"
        for attempt in range(3):  # a miss says nothing: draw an earlier tick and go again
            if out.exists():
                shutil.rmtree(out)
            run_trial(trial, args, out, rng)
            if not trial.missed or attempt == 2:
                break
            print(f"     #{trial.index:02d} missed (run over before the kill): again", flush=True)
            trial = Trial(trial.index, trial.role, trial.signal, max(5, trial.target_tick // 2))
        done.append(trial)
        status = "ok  " if trial.ok else "FAIL"
        print(
            f"{status} #{trial.index:02d} {trial.signal} {trial.victim or trial.role:9s}"
            f" at tick {trial.killed_tick} -> {trial.outcome} (tick {trial.ticks}),"
            f" ended in {trial.end_s} s (world decided at {trial.world_end_s} s,"
            f" last exit {max(trial.exits, key=trial.exits.get, default='-')})"
            + (f"; {'; '.join(trial.problems)}" if trial.problems else ""),
            flush=True,
        )
        if trial.ok and not args.keep and args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    print(tally(done))
    if args.json:
        args.json.write_text(json.dumps([asdict(t) | {"ok": t.ok} for t in done], indent=2))
    if args.out is None and not args.keep:
        print(f"trial folders (failed ones kept): {base}")
    return 0 if all(t.ok for t in done) else 1


if __name__ == "__main__":
    sys.exit(main())
