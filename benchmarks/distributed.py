"""Benchmark: distributed runs for n = 6, 12 and 24 agent processes, against a bare Zenoh
tick/reply barrier with the same number of workers, and the full distributed arrowhead.

Per n (and peer model): lockstep ticks/s of the protocol, the bare barrier's ticks/s in the same
run (benchmarks/zenoh_baseline.py), their ratio, the floor (the barrier whose workers each
integrate the n-robot flock over H, as a `predict` agent does) and the run's share of it,
startup, CPU ms per tick of each role (world, one agent, recorder; from /proc/<pid>/stat over
the lockstep phase), and resident MB per agent (/proc/<pid>/status VmRSS). Then `trailerflock
run arrowhead --quiet` timed as a user runs it, with its CPU ms per tick by role (world, each
agent, all agents, recorder, launcher) beside the floor's measured in the same run: the bundled
barrier whose workers each integrate the flock over H (`zenoh_baseline.py --bundle --kernel`;
its coordinator stands for the world, a worker for an agent), once before and once after the
run, and the ratios of the two.
PIDs come from the run folder's run.json; ticks from its journal (else progress.json).

Usage: python benchmarks/distributed.py [--ticks 1500] [--sizes 6,12,24] [--models 24:hold]
                                         [--no-record] [--no-full] [--no-baseline]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import tomli_w

CLI = [sys.executable, "-m", "trailerflock.experiment.cli"]
HERE = Path(__file__).resolve().parent
TARGETS = "targets: full arrowhead <= 30 s; ratio <= 1.5x (n=6), <= 2x (n=12); n=24 hold >= 300," \
    " predict >= 100 ticks/s; startup <= 3 s; agent <= 120 MB"

# issue 28's targets for the full arrowhead, as multiples of the floor's total CPU per tick (3.5,
# 0.6 and 0.35 ms against the 2.38 ms it measured for the floor on its machine), and its rate
FULL_TARGETS = {"total": 3.5 / 2.38, "world": 0.6 / 2.38, "agent": 0.35 / 2.38, "rate": 0.5}


def grid_flock(n: int, ticks: int, peer_model: str = "predict") -> dict:
    """The arrowhead's robots and gains, n of them in rows of three, each on its ghost target."""
    text = (resources.files("trailerflock.scenario.builtins") / "arrowhead.toml").read_text()
    sc = tomllib.loads(text)
    template = copy.deepcopy(sc["robots"][1])
    lead = (10.0 + 6.0 * ((n - 1) // 3 + 1), 14.0)
    robots = [dict(copy.deepcopy(sc["robots"][0]), start=dict(sc["robots"][0]["start"]))]
    robots[0]["start"].update(x=lead[0], y=lead[1])
    offsets = []
    for k in range(1, n):
        row, col = divmod(k - 1, 3)
        x, y = lead[0] - 6.0 * (row + 1), lead[1] + 3.5 * (col - 1)
        r = copy.deepcopy(template)
        r["id"] = f"A{k + 1}"
        r["start"] = dict(template["start"], x=x, y=y)
        robots.append(r)
        offsets.append([lead[0] - x, lead[1] - y])
    sc.update(name=f"grid{n}", robots=robots, formation={"offsets": offsets})
    sc["target"].update(x=lead[0] + 200.0)
    sc["obstacles"] = []
    sc["run"]["t_max"] = ticks * sc["run"]["H"]
    sc.setdefault("comm", {})["peer_model"] = peer_model
    return sc


# ---------------------------------------------------------------- /proc


def cpu_s(pid: int) -> float | None:
    """user + system CPU seconds of a live process, None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def role(name: str) -> str:
    """world, agent, recorder, launcher (or the name itself) from a run.json process name."""
    low = name.lower()
    for r in ("agent", "recorder", "world", "router", "launcher"):
        if r in low:
            return r
    return low


def ticks_done(out: Path) -> int:
    """Completed ticks: the journal's records, else the tick of progress.json."""
    try:
        from trailerflock.world.journal import JOURNAL_NAME, count_records

        k = count_records(out / JOURNAL_NAME)
        if k:
            return k
    except ImportError:
        pass
    try:
        return int(json.loads((out / "progress.json").read_text())["tick"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


@dataclass
class Sample:
    t: float
    tick: int
    cpu: dict[int, float]
    rss: dict[int, float]


@dataclass
class Measured:
    summary: dict
    wall: float
    cpu_ms: dict[str, float] = field(default_factory=dict)  # role -> ms per tick (per process)
    rss: dict[str, float] = field(default_factory=dict)  # role -> MB (mean over its processes)
    rss_max_agent: float = 0.0


def watched_run(args: list[str], out: Path, warm_ticks: int = 20) -> Measured:
    """Run the CLI with `args`, sampling /proc of every process named in run.json."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([*CLI, "run", *args, "--quiet", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pids: dict[str, int] = {}
    launcher = {"launcher": proc.pid}  # the CLI process runs the launcher
    samples: list[Sample] = []
    while proc.poll() is None:
        time.sleep(0.2)
        if not pids:
            try:
                pids = {k: int(v) for k, v in json.loads((out / "run.json").read_text())["pids"]
                        .items()} | launcher
            except (OSError, ValueError, KeyError):
                continue
        tick = ticks_done(out)
        cpu = {p: c for p in pids.values() if (c := cpu_s(p)) is not None}
        rss = {p: r for p in pids.values() if (r := rss_mb(p)) is not None}
        if len(cpu) == len(rss) == len(pids):  # all alive (a zombie has no VmRSS)
            samples.append(Sample(time.perf_counter(), tick, cpu, rss))
    err = proc.stderr.read() if proc.stderr else ""
    wall = time.perf_counter() - t0
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        raise RuntimeError(f"run {args} left no summary.json: {err[-2000:]}") from None
    m = Measured(summary, wall)
    lock = [s for s in samples if s.tick >= warm_ticks]
    if len(lock) >= 2 and lock[-1].tick > lock[0].tick:
        a, b = lock[0], lock[-1]
        per: dict[str, list[float]] = {}
        mem: dict[str, list[float]] = {}
        for name, pid in pids.items():
            ms = 1e3 * (b.cpu[pid] - a.cpu[pid]) / (b.tick - a.tick)
            per.setdefault(role(name), []).append(ms)
            if pid in b.rss:
                mem.setdefault(role(name), []).append(b.rss[pid])
        m.cpu_ms = {r: sum(v) / len(v) for r, v in per.items()}
        m.cpu_ms["total"] = sum(sum(v) for v in per.values())
        m.cpu_ms["agents"] = sum(per.get("agent", []))
        m.rss = {r: sum(v) / len(v) for r, v in mem.items()}
        m.rss_max_agent = max(mem.get("agent", [0.0]))
    return m


def baseline(n: int, seconds: float) -> float:
    """Ticks/s of the bare Zenoh tick/reply barrier (benchmarks/zenoh_baseline.py) with n
    workers, each tick carrying the n replies of the last one (what the relay wire does)."""
    sys.path.insert(0, str(HERE))
    import zenoh_baseline

    rate, _cpu = zenoh_baseline.measure(n, zenoh_baseline.Settings(bundle=True), seconds)
    return rate


def floor(n: int, seconds: float) -> dict[str, float]:
    """The floor (benchmarks/zenoh_baseline.py --bundle --kernel) with n workers, each
    integrating the n-robot flock (the arrowhead for 6, else the grid flock): ticks/s and CPU ms
    per tick of all its processes, of its coordinator and of one worker (mean)."""
    sys.path.insert(0, str(HERE))
    import zenoh_baseline

    roles: dict[str, float] = {}
    rate, cpu = zenoh_baseline.measure(
        n, zenoh_baseline.Settings(bundle=True, kernel=True, flock=n), seconds, roles
    )
    return {"ticks_per_s": rate, "total": cpu, **roles}


def mean_floor(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    return {k: (a[k] + b[k]) / 2 for k in a}


def full_report(m: Measured, fl: dict[str, float], n: int) -> list[str]:
    """The full run's CPU ms per tick by role beside the floor's, and the ratios."""
    c = m.cpu_ms
    rate = m.summary.get("lockstep_ticks_per_s")
    rows = [
        ("total", c.get("total"), fl["total"], FULL_TARGETS["total"]),
        ("world", c.get("world"), fl["coordinator"], FULL_TARGETS["world"]),
        ("agent (each)", c.get("agent"), fl["worker"], FULL_TARGETS["agent"]),
        (f"agents (all {n})", c.get("agents"), n * fl["worker"], None),
        ("recorder", c.get("recorder"), None, None),
        ("launcher", c.get("launcher"), None, None),
    ]
    out = [f"{'CPU ms per tick':>18} {'run':>7} {'floor':>7} {'run/floor':>9}"
           f" {'/floor total':>12} {'target':>7}"]
    for name, run, base, target in rows:
        ratio = run / base if run is not None and base else None
        share = run / fl["total"] if run is not None else None
        out.append(f"{name:>18} {fmt(run, '7.3f')} {fmt(base, '7.3f')} {fmt(ratio, '9.2f')}"
                   f" {fmt(share, '12.2f')} {fmt(target, '7.2f')}")
    out.append(f"lockstep ticks/s {fmt(rate, '.0f')} against the floor's {fl['ticks_per_s']:.0f}:"
               f" {fmt(rate / fl['ticks_per_s'] if rate else None, '.2f')} of the floor"
               f" (target {FULL_TARGETS['rate']:.2f})")
    return out


def fmt(x: float | None, spec: str) -> str:
    return format(x, spec) if x is not None else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--sizes", default="6,12,24")
    ap.add_argument("--models", default="24:hold",
                    help="extra n:peer_model runs besides predict (comma separated)")
    ap.add_argument("--no-record", action="store_true", help="runs without the recorder")
    ap.add_argument("--no-full", action="store_true", help="skip the full arrowhead run")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()
    runs = [(int(x), "predict") for x in args.sizes.split(",") if x]
    for item in filter(None, args.models.split(",")):
        n, model = item.split(":")
        runs.append((int(n), model))
    record = ["--no-record"] if args.no_record else []
    print(TARGETS)
    print(f"{'n':>3} {'model':>7} {'ticks/s':>8} {'barrier':>8} {'ratio':>6} {'floor':>6}"
          f" {'/floor':>6} {'startup s':>9} {'world ms':>8} {'agent ms':>8} {'rec ms':>7}"
          f" {'agent MB':>8} {'max MB':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bases: dict[int, float] = {}
        floors: dict[int, float] = {}  # the floor with each worker's RK4 of the n-robot flock
        for n, model in runs:
            path = tmp / f"grid{n}-{model}.toml"
            path.write_text(tomli_w.dumps(grid_flock(n, args.ticks, model)))
            m = watched_run([str(path), *record], tmp / f"out{n}-{model}")
            rate = m.summary.get("lockstep_ticks_per_s")
            if not args.no_baseline and n not in bases:
                bases[n] = baseline(n, 3.0)
                floors[n] = floor(n, 3.0)["ticks_per_s"]
            base, low = bases.get(n), floors.get(n)
            ratio = base / rate if base and rate else None
            share = rate / low if low and rate else None
            print(f"{n:3d} {model:>7} {fmt(rate, '8.0f')} {fmt(base, '8.0f')} {fmt(ratio, '6.2f')}"
                  f" {fmt(low, '6.0f')} {fmt(share, '6.2f')}"
                  f" {fmt(m.summary.get('startup_s'), '9.1f')}"
                  f" {fmt(m.cpu_ms.get('world'), '8.2f')} {fmt(m.cpu_ms.get('agent'), '8.2f')}"
                  f" {fmt(m.cpu_ms.get('recorder'), '7.2f')} {fmt(m.rss.get('agent'), '8.0f')}"
                  f" {fmt(m.rss_max_agent or None, '7.0f')}", flush=True)
        if not args.no_full:
            before = floor(6, 4.0)
            m = watched_run(["arrowhead"], tmp / "full")
            fl = mean_floor(before, floor(6, 4.0))
            s = m.summary
            print(
                f"full distributed arrowhead (recorder on): {s['outcome']} at t = {s['t_end']:.1f},"
                f" {s['ticks']} ticks, {m.wall:.1f} s wall (CLI), startup {s['startup_s']:.1f} s,"
                f" {s['lockstep_ticks_per_s']:.0f} ticks/s in lockstep; CPU ms/tick"
                f" world {fmt(m.cpu_ms.get('world'), '.2f')}, agent"
                f" {fmt(m.cpu_ms.get('agent'), '.2f')}, recorder"
                f" {fmt(m.cpu_ms.get('recorder'), '.2f')}; agent {fmt(m.rss.get('agent'), '.0f')}"
                f" MB",
                flush=True,
            )
            print("\n".join(full_report(m, fl, 6)), flush=True)


if __name__ == "__main__":
    main()
