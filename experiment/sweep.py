"""`trailerflock sweep`: delay and loss studies over a grid of communication settings.

    trailerflock sweep arrowhead --delay 0,0.1,0.2,0.5 --drop 0,0.1 \\
        --peer-model predict,hold,compensate [--jitter 0] [--burst none,0.025:0.225] \\
        [--range inf,30] [--seeds 3] [--jobs N] [--t-max T] [--strict-delay] [--distributed] \\
        --out DIR

Every combination of peer model x delay x jitter x drop x burst x range x seed is one run:
in-process by default, spread over `--jobs` worker processes (default: all cores); with
`--distributed`, each run is a `trailerflock run FILE --no-record` child process (world + agents
over Zenoh) on the run's resolved scenario, one at a time. A burst is TO_BAD:TO_GOOD of a
Gilbert-Elliott model whose bad state loses every message (docs/scenario-format.md).

Seeds only drive the random draws of drops, bursts and jitter. A combination with none of them
is deterministic, so it runs once, with seed 0, whatever `--seeds` says; every other combination
runs with seeds 0..K-1.

Outputs in DIR:

- `sweep.csv`: one row per run (columns `COLUMNS`), sorted by the settings, floats written with
  `repr`, empty cells for "does not apply". No wall-clock column: two sweeps with the same
  settings write identical bytes.
- `sweep_timing.csv`: the settings, ticks and wall_s of each run.
- `sweep.png`: minimum clearance vs delay and time to converge vs delay, one line per peer model
  and link setting; runs that ended at a broken barrier are marked with a cross.

Columns of `sweep.csv` (times in s, lengths in m; clearance = distance minus protective radii):

- settings: scenario, peer_model, delay, jitter, drop, burst (TO_BAD:TO_GOOD, empty for none),
  range (m, empty for unlimited), seed; outcome and t_end as in summary.json.
- plant settings (scenario-format.md [plant]): plant_seed, disturbance_std, disturbance_bias,
  correlation_time, lag, gain_error, saturation (empty: no limit), L1_error, L2_error,
  pose_noise: one number when every robot and component has it, the components joined by ':'
  when they differ (x:y:theta1:theta2:v:omega1:omega2 for pose_noise), and `ID=value` per robot,
  space-separated, when the robots differ.
- outcome: as in summary.json: converged, t_max, or a failure: contact (bodies overlap in the
  true flock), constraint (a dynamic bound reached), prediction (two robots overlap only in an
  agent's integration from a stale view), not_finite.
- t_contact: time of the failure (inside an agent's RK4 step when an agent caught it).
- contact_robots, contact_bodies: who ("A2 A3", "tractor tractor"); a broken dynamic constraint
  names one robot and no body, and contact_constraint names the bound (e.g. |v| < v_max).
  contact_obstacle: the obstacle touched, if any. contact_detected_by: "world" or the agent
  whose integration met it. contact_x, contact_y: midpoint of the touching bodies when it
  happened (a robot's tractor for a constraint); contact_near_obstacles: the obstacles nearest
  that point, nearest first (every one within r1 of the nearest, so a contact in a gap names
  both sides). contact_reason: the summary's reason.
- min_clearance_robot / _obstacle (and the _t of each): over the whole run, the contact tick
  included (so negative for a contact the world caught).
- t_converge: t_end of a converged run.
- t_split, t_rejoin: the first `split` and the last `rejoin` of `events.detect_split_rejoin`
  (formation distortion above r1 near an obstacle for 2 s; back below r1/2 for 2 s).
  max_formation_error_after_rejoin: largest distance of a follower from its ghost target from
  the rejoin to the end (it includes the followers' common lag behind a moving leader);
  max_distortion_after_rejoin: the same for the shape error with that lag removed.
- formation_error_end: summary.json's formation_error; lyapunov_max_rel_rise: the largest rise
  of L between two ticks relative to L (negative: L fell at every tick); lyapunov_max_rise: the
  same, absolute; power_max: the largest power P the imperfections (and stale views) fed into L
  (summary.json's, model.md §9). disturbance_mean, disturbance_std_realised: the realised
  disturbance per component (v', omega1', omega2'; "a:b:c"), pooled over the logged ticks (each
  period's first RK4 step) of every disturbed robot; empty when no robot is disturbed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from itertools import product
from pathlib import Path

import numpy as np

from ..agents.delay import Burst
from ..agents.plant import Plant
from ..agents.violations import Violation
from ..scenario import (
    PEER_MODELS,
    PLANT_KEYS,
    Scenario,
    ScenarioError,
    from_dict,
    to_dict,
    to_toml,
)
from ..world import events
from ..world.rules import FAILURES
from .lawflags import add_controller_arguments, controllers_from_args
from .plantflags import add_plant_arguments, plant_from_args

COMM_COLUMNS = ("scenario", "peer_model", "delay", "jitter", "drop", "burst", "range", "seed")
PLANT_COLUMNS = ("plant_seed", *PLANT_KEYS)  # RobotPlant fields (plant_seed: Plant.seed)
COLUMNS = (
    *COMM_COLUMNS,
    *PLANT_COLUMNS,
    "outcome",
    "t_end",
    "t_contact",
    "contact_robots",
    "contact_bodies",
    "contact_obstacle",
    "contact_constraint",
    "contact_detected_by",
    "contact_near_obstacles",
    "contact_x",
    "contact_y",
    "contact_reason",
    "min_clearance_robot",
    "min_clearance_robot_t",
    "min_clearance_obstacle",
    "min_clearance_obstacle_t",
    "t_converge",
    "t_split",
    "t_rejoin",
    "max_formation_error_after_rejoin",
    "max_distortion_after_rejoin",
    "formation_error_end",
    "lyapunov_max_rel_rise",
    "lyapunov_max_rise",
    "power_max",
    "disturbance_mean",
    "disturbance_std_realised",
)
SETTING_COLUMNS = (*COMM_COLUMNS, *PLANT_COLUMNS)
TIMING_COLUMNS = (*SETTING_COLUMNS, "ticks", "wall_s")


class SweepError(ScenarioError):
    """Invalid sweep arguments, or a run that produced no result."""


@dataclass(frozen=True, order=True)
class Setting:
    """The communication settings of one run (the sort order of the CSV rows)."""

    peer_model: str
    delay: float
    jitter: float
    drop: float
    burst: tuple[float, ...] = ()  # (to_bad, to_good) of a Gilbert-Elliott model; () for none
    range: float = math.inf  # m
    seed: int = 0

    @property
    def deterministic(self) -> bool:
        return self.drop == 0 and self.jitter == 0 and not self.burst

    def columns(self) -> dict:
        """The setting columns of the CSV."""
        return {
            "peer_model": self.peer_model,
            "delay": self.delay,
            "jitter": self.jitter,
            "drop": self.drop,
            "burst": burst_text(self.burst),
            "range": None if math.isinf(self.range) else self.range,
            "seed": self.seed,
        }


# ---------------------------------------------------------------- arguments


def float_list(text: str) -> tuple[float, ...]:
    """'0,0.1,0.2' -> (0.0, 0.1, 0.2); argparse type (malformed lists are usage errors)."""
    items = [s.strip() for s in text.split(",")]
    if not items or any(not s for s in items):
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of numbers, got {text!r}"
        )
    try:
        values = tuple(float(s) for s in items)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of numbers, got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"every value must be finite, got {text!r}")
    return values


def burst_text(burst: Sequence[float]) -> str:
    """(to_bad, to_good) -> 'TO_BAD:TO_GOOD'; () -> ''."""
    return ":".join(repr(float(v)) for v in burst)


def burst_list(text: str) -> tuple[tuple[float, ...], ...]:
    """'none,0.05:0.5' -> ((), (0.05, 0.5)); argparse type. Each burst is TO_BAD:TO_GOOD (the
    probabilities of entering and leaving the bad state; every message lost in it)."""
    out = []
    for item in (s.strip() for s in text.split(",")):
        if item == "none":
            out.append(())
            continue
        try:
            vals = tuple(float(v) for v in item.split(":"))
        except ValueError:
            vals = ()
        if len(vals) != 2 or not all(0 <= v <= 1 for v in vals) or sum(vals) == 0:
            raise argparse.ArgumentTypeError(
                f"a burst is 'none' or TO_BAD:TO_GOOD with probabilities in [0, 1], got {item!r}"
            )
        out.append(vals)
    return tuple(out)


def range_list(text: str) -> tuple[float, ...]:
    """'inf,30' -> (inf, 30.0): link ranges in m (inf: unlimited); argparse type."""
    try:
        values = tuple(float(s) for s in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive ranges in m (or inf), got {text!r}")
    return values


def model_list(text: str) -> tuple[str, ...]:
    """'predict,hold' -> ('predict', 'hold'); refuses a peer model that does not exist."""
    items = tuple(s.strip() for s in text.split(","))
    if any(not s for s in items):
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of peer models: {text!r}"
        )
    unknown = [s for s in items if s not in PEER_MODELS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown peer model(s) {unknown}; choose from {', '.join(PEER_MODELS)}"
        )
    return items


def check_ranges(delays: Iterable[float], jitters: Iterable[float], drops: Iterable[float]) -> None:
    """Raise SweepError for a negative delay or jitter, or a drop rate outside [0, 1)."""
    for name, values in (("--delay", delays), ("--jitter", jitters)):
        bad = [v for v in values if v < 0]
        if bad:
            raise SweepError(f"{name} must not be negative, got {bad[0]!r}")
    bad = [p for p in drops if not 0 <= p < 1]
    if bad:
        raise SweepError(f"--drop must be in [0, 1), got {bad[0]!r}")


def plan(
    peer_models: Iterable[str],
    delays: Iterable[float],
    jitters: Iterable[float],
    drops: Iterable[float],
    seeds: int,
    bursts: Iterable[tuple[float, ...]] = ((),),
    ranges: Iterable[float] = (math.inf,),
) -> list[Setting]:
    """Every run of the grid, sorted; deterministic combinations (no random draws) once."""
    if seeds < 1:
        raise SweepError(f"--seeds must be at least 1, got {seeds}")
    grid = product(peer_models, delays, jitters, drops, bursts, ranges, range(seeds))
    out = {
        Setting(m, float(d), float(j), float(p), tuple(b), float(r), s)
        for m, d, j, p, b, r, s in grid
    }
    return sorted(st for st in out if st.seed == 0 or not st.deterministic)


def configure(base: Scenario, setting: Setting) -> Scenario:
    """The base scenario with this run's communication settings (validated like TOML)."""
    comm = replace(
        base.comm,
        peer_model=setting.peer_model,
        delay=setting.delay,
        jitter=setting.jitter,
        drop=setting.drop,
        seed=setting.seed,
        burst=Burst(*setting.burst) if setting.burst else None,
        range=None if math.isinf(setting.range) else setting.range,
    )
    return from_dict(to_dict(replace(base, comm=comm)), source=f"{base.name} ({setting})")


def validate(base: Scenario, settings: Sequence[Setting], *, strict: bool) -> None:
    """Check every run's scenario before any run starts (strict: delays multiples of H)."""
    for st in settings:
        try:
            configure(base, st).comm_model(strict=strict)
        except ScenarioError as exc:
            raise SweepError(str(exc)) from None


# ---------------------------------------------------------------- one run -> one row


def plant_cell(values: Sequence[object], ids: Sequence[str]) -> float | str | None:
    """One plant setting over the robots as a CSV cell (see the module docstring)."""

    def one(v) -> float | str | None:
        comps = [float(x) for x in (v if isinstance(v, tuple) else (v,))]
        if all(c == comps[0] for c in comps):
            return None if math.isinf(comps[0]) else comps[0]
        return ":".join(repr(c) for c in comps)

    cells = [one(v) for v in values]
    if all(c == cells[0] for c in cells):
        return cells[0]
    return " ".join(f"{rid}={cell(c) or 'inf'}" for rid, c in zip(ids, cells, strict=True))


def plant_columns(plant: Plant, ids: Sequence[str]) -> dict:
    """The plant setting columns of the CSV."""
    out: dict = {"plant_seed": plant.seed}
    for name in PLANT_COLUMNS[1:]:
        out[name] = plant_cell([getattr(rp, name) for rp in plant.robots], ids)
    return out


def first_violation(summary: dict) -> Violation | None:
    """The violation that ended a run (summary.json's `violation`), or None."""
    d = summary.get("violation")
    return Violation.from_dict(d) if d else None


def contact_place(
    state: np.ndarray, p, ids: Sequence[str], robots: Sequence[str], bodies: Sequence[str]
) -> tuple[float, float]:
    """(x, y) of the touching bodies' midpoint in `state` (a robot's tractor without bodies)."""
    b = events.bodies(state, p)
    names = bodies or ["tractor"] * len(robots)
    pts = [b[ids.index(r), 0 if m == "tractor" else 1] for r, m in zip(robots, names, strict=False)]
    x, y = (float(v) for v in np.mean(pts, axis=0))
    return x, y


def near_obstacles(x: float, y: float, p) -> str:
    """The obstacles near (x, y) by number (1-based), nearest first: every obstacle whose surface
    is within r1 of the nearest one's, so a contact in the gap between two discs names both."""
    obst = np.asarray(p.obstacles, dtype=np.float64).reshape(-1, 3)
    if not obst.shape[0]:
        return ""
    gap = np.hypot(obst[:, 0] - x, obst[:, 1] - y) - obst[:, 2]
    near = [int(k) + 1 for k in np.argsort(gap, kind="stable") if gap[k] <= gap.min() + p.radii[0]]
    return " ".join(map(str, near))


def rejoin_metrics(arrays: dict, p) -> dict:
    """t_split, t_rejoin and the formation error / distortion from the last rejoin on."""
    t, state = arrays["t"], arrays["state"]
    found = events.detect_split_rejoin(t, state, p)
    splits = [k for k, kind in found if kind == events.SPLIT]
    rejoins = [k for k, kind in found if kind == events.REJOIN]
    out: dict = {"t_split": float(t[splits[0]]) if splits else None}
    if not rejoins:
        return {
            **out,
            "t_rejoin": None,
            "max_formation_error_after_rejoin": None,
            "max_distortion_after_rejoin": None,
        }
    k = rejoins[-1]
    return {
        **out,
        "t_rejoin": float(t[k]),
        "max_formation_error_after_rejoin": float(events.formation_error(state[k:], p).max()),
        "max_distortion_after_rejoin": float(events.distortion(state[k:], p).max()),
    }


def make_row(scenario: Scenario, setting: Setting, arrays: dict, summary: dict) -> dict:
    """The CSV row of one finished run (pure: from its arrays and summary.json)."""
    p = scenario.flock_params()
    v = first_violation(summary)
    x = y = None
    near = ""
    if v is not None and all(r in scenario.ids for r in v.robots):
        if math.isfinite(v.x) and math.isfinite(v.y):
            x, y = v.x, v.y
        else:
            before = arrays["state"][-2] if len(arrays["state"]) > 1 else arrays["state"][-1]
            x, y = contact_place(before, p, scenario.ids, v.robots, v.bodies)
        near = near_obstacles(x, y, p)
    failed = summary["outcome"] in FAILURES
    return {
        "scenario": scenario.name,
        **setting.columns(),
        **plant_columns(scenario.robot_plant(), scenario.ids),
        "outcome": summary["outcome"],
        "t_end": float(summary["t_end"]),
        "t_contact": (v.t if math.isfinite(v.t) else float(summary["t_end"])) if v else None,
        "contact_robots": " ".join(v.robots) if v else "",
        "contact_bodies": " ".join(v.bodies) if v else "",
        "contact_obstacle": v.obstacle if v else None,
        "contact_constraint": v.constraint if v else "",
        "contact_detected_by": v.detected_by if v else "",
        "contact_near_obstacles": near,
        "contact_x": x,
        "contact_y": y,
        "contact_reason": summary["reason"] if failed else "",
        "min_clearance_robot": float(summary["min_clearance_robot"]),
        "min_clearance_robot_t": float(summary["min_clearance_robot_t"]),
        "min_clearance_obstacle": float(summary["min_clearance_obstacle"]),
        "min_clearance_obstacle_t": float(summary["min_clearance_obstacle_t"]),
        "t_converge": float(summary["t_end"]) if summary["outcome"] == "converged" else None,
        **rejoin_metrics(arrays, p),
        "formation_error_end": float(summary["formation_error"]),
        "lyapunov_max_rel_rise": float(summary["lyapunov_max_rel_rise"]),
        "lyapunov_max_rise": summary.get("lyapunov_max_rise"),
        "power_max": summary.get("power_max"),
        **realised_disturbance(arrays),
    }


def realised_disturbance(arrays: dict) -> dict:
    """The pooled realised disturbance of the disturbed robots ("a:b:c" per component)."""
    w = arrays.get("disturbance")
    if w is None or w.shape[0] < 2:
        return {"disturbance_mean": "", "disturbance_std_realised": ""}
    w = w[:-1]  # the last row has no period
    hit = np.any(w != 0, axis=(0, 2))
    if not hit.any():
        return {"disturbance_mean": "", "disturbance_std_realised": ""}
    pooled = w[:, hit].reshape(-1, 3)

    def text(v: np.ndarray) -> str:
        return ":".join(f"{x:.4g}" for x in v)

    return {"disturbance_mean": text(pooled.mean(axis=0)),
            "disturbance_std_realised": text(pooled.std(axis=0))}  # fmt: skip


@dataclass(frozen=True)
class Done:
    setting: Setting
    row: dict
    ticks: int
    wall_s: float


def run_inprocess(base: Scenario, setting: Setting) -> Done:
    """One run in this process (the worker function of the pool)."""
    from . import inprocess

    sc = configure(base, setting)
    t0 = time.perf_counter()
    result = inprocess.run(sc)
    wall = time.perf_counter() - t0
    row = make_row(sc, setting, result.arrays, result.summary)
    return Done(setting, row, int(result.summary["ticks"]), wall)


def run_distributed(base: Scenario, setting: Setting, workdir: Path) -> Done:
    """One run as `trailerflock run FILE --no-record` (world + agents as child processes), with
    this run's resolved scenario as FILE."""
    sc = configure(base, setting)
    tag = (
        f"{setting.peer_model}-d{setting.delay!r}-j{setting.jitter!r}-p{setting.drop!r}"
        f"-b{burst_text(setting.burst) or 'none'}-r{setting.range!r}-s{setting.seed}"
    )
    out = workdir / tag
    scenario_file = workdir / f"{tag}.toml"
    scenario_file.write_text(to_toml(sc))
    cmd = [
        sys.executable,
        "-m",
        "trailerflock.experiment.cli",
        "run",
        str(scenario_file),
        "--out",
        str(out),
        "--no-record",
        "--quiet",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    if not (out / "summary.json").exists() or not (out / "trajectory.npz").exists():
        raise SweepError(
            f"run {tag} wrote no result (exit {proc.returncode}): {proc.stderr[-800:]}"
        )
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return Done(setting, make_row(sc, setting, arrays, summary), int(summary["ticks"]), wall)


def run_pair(pair: tuple[Scenario, Setting]) -> Done:
    """`run_inprocess` of one (base scenario, setting): the unit of work of the executors."""
    return run_inprocess(*pair)


def run_all(
    base: Scenario,
    settings: Sequence[Setting],
    *,
    jobs: int,
    distributed: bool,
    progress: bool,
    cluster: str | None = None,
) -> list[Done]:
    """Run every setting: in-process on local workers or a Dask cluster (experiment/executors),
    or one distributed run at a time."""
    from tqdm import tqdm

    from .executors import executor

    bar = tqdm(
        total=len(settings),
        unit="run",
        desc=f"sweep {base.name}",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    done: list[Done] = []

    def finished(d: Done) -> None:
        done.append(d)
        bar.set_postfix_str(
            f"{d.setting.peer_model} delay={d.setting.delay:g} "
            f"drop={d.setting.drop:g}: {d.row['outcome']}"
        )
        bar.update(1)

    try:
        if distributed:
            with tempfile.TemporaryDirectory(prefix="trailerflock-sweep-") as tmp:
                for st in settings:
                    finished(run_distributed(base, st, Path(tmp)))
        else:
            with executor(cluster=cluster, jobs=jobs, tasks=len(settings)) as ex:
                for _, d in ex.map(run_pair, [(base, st) for st in settings]):
                    finished(d)
    finally:
        bar.close()
    return sorted(done, key=lambda d: d.setting)


# ---------------------------------------------------------------- files


def cell(value) -> str:
    """A CSV cell: repr for floats (round-trips exactly), empty for None."""
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_table(path: Path, columns: Sequence[str], rows: Iterable[dict]) -> None:
    """A CSV file with a header row; '\\n' line ends so the bytes do not depend on the platform."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        for row in rows:
            w.writerow([cell(row[c]) for c in columns])


def read_table(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(text: str) -> float:
    return float(text) if text else math.nan


def _clearance(row: dict) -> float:
    """The run's closest approach: min of robot-robot and robot-obstacle clearance."""
    return min(_num(row["min_clearance_robot"]), _num(row["min_clearance_obstacle"]))


def series(rows: Sequence[dict]) -> tuple[list[float], list[float], list[float]]:
    """(delays, worst clearance over seeds, mean time to converge over converged seeds)."""
    delays = sorted({float(r["delay"]) for r in rows})
    worst, conv = [], []
    for d in delays:
        at = [r for r in rows if float(r["delay"]) == d]
        worst.append(min(_clearance(r) for r in at))
        tc = [_num(r["t_converge"]) for r in at if r["t_converge"]]
        conv.append(float(np.mean(tc)) if tc else math.nan)
    return delays, worst, conv


FIGSIZE, DPI = (12.0, 5.4), 110
COLORS = {"predict": "tab:blue", "hold": "tab:orange", "compensate": "tab:green",
          "inflate": "tab:purple"}  # fmt: skip
STYLES = ("-", "--", ":", "-.")


def link_label(row: dict) -> str:
    """'drop 0.1', with the burst and range settings where they apply."""
    out = f"drop {float(row['drop']):g}"
    if row.get("burst"):
        out += f", burst {row['burst']}"
    if row.get("range"):
        out += f", range {float(row['range']):g} m"
    return out


def plot(rows: Sequence[dict], path: Path, title: str = "") -> None:
    """sweep.png: min clearance and time to converge vs delay, one line per (peer model, drop).

    Lines go through the worst clearance and the mean convergence time over seeds; each run is
    a dot, and a run that ended in a contact is a cross (in the right panel at its contact time).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=FIGSIZE, dpi=DPI)
    links = sorted({link_label(r) for r in rows})
    groups = sorted({(r["peer_model"], link_label(r)) for r in rows})
    for k, (model, link) in enumerate(groups):
        group = [r for r in rows if r["peer_model"] == model and link_label(r) == link]
        color = COLORS.get(model, f"C{k + 2}")
        style = STYLES[links.index(link) % len(STYLES)]
        delays, worst, conv = series(group)
        ax1.plot(delays, worst, style, color=color, lw=1.5, label=f"{model}, {link}")
        ax2.plot(delays, conv, style, color=color, lw=1.5)
        for r in group:
            d = float(r["delay"])
            if r["outcome"] in FAILURES:
                mark = dict(marker="X", color=color, ms=10, mec="black", mew=0.8, ls="none")
                ax1.plot(d, _clearance(r), **mark)
                ax2.plot(d, _num(r["t_contact"]), **mark)
            else:
                ax1.plot(d, _clearance(r), "o", color=color, ms=5)
                ax2.plot(d, _num(r["t_converge"]), "o", color=color, ms=5)
    ax1.axhline(0.0, color="black", lw=0.8)
    ax1.set_yscale("symlog", linthresh=1e-5)
    ax1.margins(y=0.06)
    ax1.set_ylabel("min clearance over the run [m] (symlog)")
    ax1.set_title("closest approach (robot-robot or robot-obstacle)")
    ax2.set_ylabel("time [s]")
    ax2.set_title("time to converge (X: contact, at its time)")
    n_conv = sum(r["outcome"] == "converged" for r in rows)
    ax2.text(0.98, 0.5, f"converged: {n_conv} of {len(rows)} runs", transform=ax2.transAxes,
             ha="right", va="center", fontsize=9, bbox=dict(fc="white", ec="0.7"))  # fmt: skip
    for ax in (ax1, ax2):
        ax.set_xlabel("delay on every link [s]")
        ax.grid(True, alpha=0.3)
    handles, labels = ax1.get_legend_handles_labels()
    handles.append(plt.Line2D([], [], marker="X", color="0.6", mec="black", ms=9, ls="none"))
    labels.append("run ended at a broken barrier (contact, constraint, prediction)")
    handles.append(plt.Line2D([], [], marker="o", color="0.4", ms=5, ls="none"))
    labels.append("run without contact")
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=9)
    jit = sorted({float(r["jitter"]) for r in rows})
    extra = f", jitter {', '.join(f'{j:g}' for j in jit)} s" if jit != [0.0] else ""
    fig.suptitle(title + extra)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------- command


def sweep(
    base: Scenario,
    settings: Sequence[Setting],
    out: Path,
    *,
    jobs: int,
    distributed: bool = False,
    progress: bool = True,
    cluster: str | None = None,
) -> list[dict]:
    """Run the sweep and write sweep.csv, sweep_timing.csv and sweep.png into `out`."""
    done = run_all(base, settings, jobs=jobs, distributed=distributed, progress=progress,
                   cluster=cluster)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    rows = [d.row for d in done]
    write_table(out / "sweep.csv", COLUMNS, rows)
    timing = [
        {**{c: d.row[c] for c in SETTING_COLUMNS}, "ticks": d.ticks, "wall_s": round(d.wall_s, 3)}
        for d in done
    ]
    write_table(out / "sweep_timing.csv", TIMING_COLUMNS, timing)
    mode = "distributed" if distributed else "in-process"
    plot(
        read_table(out / "sweep.csv"),
        out / "sweep.png",
        f"{base.name}: delay and loss sweep ({mode}, t_max {base.t_max:g} s)",
    )
    return rows


def cmd_sweep(args: argparse.Namespace) -> int:
    from ..scenario import load

    try:
        check_ranges(args.delay, args.jitter, args.drop)
        if args.jobs is not None and args.jobs < 1:
            raise SweepError(f"--jobs must be at least 1, got {args.jobs}")
        base = load(args.scenario)
        if args.t_max is not None:
            if args.t_max <= 0:
                raise SweepError(f"--t-max must be positive, got {args.t_max!r}")
            base = base.with_overrides(t_max=args.t_max)
        base = plant_from_args(base, args)
        base = controllers_from_args(base, args)
        settings = plan(
            args.peer_model, args.delay, args.jitter, args.drop, args.seeds, args.burst, args.range
        )
        validate(base, settings, strict=args.strict_delay)
        if args.cluster and args.distributed:
            raise SweepError("--cluster runs in-process runs on Dask workers; drop --distributed")
    except (SweepError, ScenarioError) as exc:
        print(f"trailerflock sweep: error: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"sweep-{base.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    jobs = args.jobs or os.cpu_count() or 1
    rows = sweep(
        base, settings, out, jobs=jobs, distributed=args.distributed, progress=not args.quiet,
        cluster=args.cluster,
    )
    counts = {k: sum(r["outcome"] == k for r in rows) for k in FAILURES}
    ended = ", ".join(f"{v} {k}" for k, v in counts.items() if v) or "none at a broken barrier"
    print(f"{len(rows)} runs ({ended}); wrote {out}/sweep.csv, sweep.png")
    return 0


def register(sub) -> None:
    """Add the `sweep` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "sweep",
        help="delay/loss study: run a grid of communication settings, write sweep.csv and .png",
        description="Run every combination of peer model, delay, jitter, drop rate and seed"
        " (in-process in parallel, or distributed one at a time) and write DIR/sweep.csv,"
        " DIR/sweep_timing.csv and DIR/sweep.png.",
    )
    p.add_argument("scenario", help="a built-in name (see `trailerflock scenarios`) or a TOML path")
    p.add_argument(
        "--delay",
        type=float_list,
        default=(0.0,),
        metavar="LIST",
        help="delays on every link, seconds, comma-separated (default 0)",
    )
    p.add_argument(
        "--jitter",
        type=float_list,
        default=(0.0,),
        metavar="LIST",
        help="extra random delay up to this many seconds, comma-separated (default 0)",
    )
    p.add_argument(
        "--drop",
        type=float_list,
        default=(0.0,),
        metavar="LIST",
        help="message loss probabilities in [0, 1), comma-separated (default 0)",
    )
    p.add_argument(
        "--burst",
        type=burst_list,
        default=((),),
        metavar="LIST",
        help="Gilbert-Elliott burst loss on every link, comma-separated: 'none' or TO_BAD:TO_GOOD"
        " (per-message probabilities of entering / leaving the bad state, which loses every"
        " message), e.g. none,0.02:0.2 (default none)",
    )
    p.add_argument(
        "--range",
        type=range_list,
        default=(math.inf,),
        metavar="LIST",
        help="link ranges in m, comma-separated: a message from a robot farther away is lost"
        " (default inf)",
    )
    p.add_argument(
        "--peer-model",
        type=model_list,
        default=("predict",),
        metavar="LIST",
        help=f"peer models, comma-separated, from {', '.join(PEER_MODELS)} (default predict)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="K",
        help="seeds 0..K-1 for runs with drop or jitter (default 1)",
    )
    p.add_argument(
        "--jobs", type=int, metavar="N", help="in-process worker processes (default: all cores)"
    )
    p.add_argument("--t-max", type=float, help="end time of every run (default: the scenario's)")
    p.add_argument(
        "--strict-delay",
        action="store_true",
        help="refuse a delay or jitter that is not a whole multiple of H",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="each run as `trailerflock run --no-record` processes, one at a time",
    )
    p.add_argument(
        "--cluster",
        metavar="ADDR",
        help="run on a Dask cluster: tcp://HOST:8786 or a scheduler file (the cluster extra)",
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output folder (default: runs/sweep-NAME-TIMESTAMP)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_plant_arguments(p)
    add_controller_arguments(p)
    p.set_defaults(func=cmd_sweep)
