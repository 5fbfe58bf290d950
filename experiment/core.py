"""The experiment core under `sweep`, `study` and `margin` (docs/studies.md): one cell -> one row.

- `configure(scenario, cell, seed)`: a cell (grid key -> value: peer_model, delay, plant keys,
  t_max, ...) and a seed applied to a scenario, validated like TOML;
- `plan(scenarios, cells, seeds)`: every run, in order (scenario, cell, seed), keyed by the hash
  of its resolved scenario TOML; a run without random draws runs once, with seed 0;
- `run_cell(toml)`: the unit of work, one in-process run of a resolved scenario -> its row
  (`COLUMNS`, then `ticks` and `wall_s`); `run_cell_distributed` the same as
  `trailerflock run --no-record` processes; `execute` runs tasks on an executor.

**One seed meaning**: a cell's seed s is the seed of every draw of the run, `comm.seed` (drops,
jitter, bursts, ranged loss) and `plant.seed` (disturbance, pose noise) alike.

Result columns (`COLUMNS`) are versioned by their list: a study's manifest records it and a
study resumed under another list refuses (`column_change`). Errors are `ExperimentError`, one
line naming the flag, key or cell, printed by the CLI without a traceback.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..agents.delay import Burst
from ..agents.plant import Plant
from ..agents.violations import Violation
from ..scenario import InputError, Scenario, ScenarioError, loads, to_toml
from ..scenario.plant_fields import PLANT_KEYS
from ..world import events
from ..world.rules import FAILURES
from ..world.trajectory import atomic_write
from .executors import Executor


class ExperimentError(InputError):
    """Bad input of a sweep, study or margin search (the message names the flag, key or cell),
    or a run that produced no result."""


COMM_COLUMNS = ("scenario", "peer_model", "delay", "jitter", "drop", "burst", "range", "seed")
PLANT_COLUMNS = ("plant_seed", *PLANT_KEYS)  # plant_seed: Plant.seed
SETTING_COLUMNS = (*COMM_COLUMNS, *PLANT_COLUMNS)
RESULT_COLUMNS = (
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
    "path_length_leader",
)
COLUMNS = (*SETTING_COLUMNS, *RESULT_COLUMNS)  # a row of one run; its list is the schema
COST_COLUMNS = ("ticks", "wall_s")


def column_change(recorded: Sequence[str] | None) -> str:
    """'' when `recorded` is this version's COLUMNS, else the difference in a few words."""
    if recorded is None:
        return "it was written before result columns were versioned"
    if list(recorded) == list(COLUMNS):
        return ""
    added = [c for c in COLUMNS if c not in recorded]
    gone = [c for c in recorded if c not in COLUMNS]
    parts = [f"this version adds {', '.join(added)}"] if added else []
    parts += [f"this version has no {', '.join(gone)}"] if gone else []
    return "; ".join(parts) or "its columns are in another order"


# ---------------------------------------------------------------- a cell -> a scenario


def burst_text(burst: Sequence[float]) -> str:
    """(to_bad, to_good) -> 'TO_BAD:TO_GOOD'; () -> ''."""
    return ":".join(repr(float(v)) for v in burst)


def _burst(value: Any) -> dict | None:
    """A grid's burst: 'none' / '' / () for none, 'TO_BAD:TO_GOOD', a pair, or a table."""
    if value in ("none", "", None, ()):
        return None
    if isinstance(value, dict):
        return value
    if isinstance(value, str) and ":" in value:
        value = value.split(":")
    try:
        to_bad, to_good = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ScenarioError(f"burst: expected 'none' or 'TO_BAD:TO_GOOD', got {value!r}") from None
    Burst(to_bad, to_good)  # validates
    return {"to_bad": to_bad, "to_good": to_good}


def configure(sc: Scenario, cell: dict, seed: int, t_max: float | None = None) -> Scenario:
    """The scenario with a cell's settings (grid key -> value, docs/studies.md "The spec") and
    `seed` as the seed of every draw, links and plant alike; validated like TOML."""
    from ..agents.controllers import ControllerSpec

    if cell.get("plant") not in (None, "", "ideal", "none"):
        sc = sc.with_plant_file(str(cell["plant"]))
    if "controller" in cell:  # every robot's law: a built-in name or package.module:Class
        sc = sc.with_controllers({"*": ControllerSpec(str(cell["controller"]))})
    if t_max is not None:
        sc = sc.with_time(t_max=t_max)
    over: dict[str, Any] = {}
    for key, value in cell.items():
        if key in ("plant", "controller"):
            continue
        if key == "burst":
            value = _burst(value)
        if key == "range" and value in ("inf", math.inf):
            continue  # unlimited: the scenario's own range
        over[key] = value
    return sc.with_overrides(**over, seed=seed, plant_seed=seed)


def has_draws(sc: Scenario) -> bool:
    """True when the run draws random numbers (drops, jitter, bursts, ranged loss, disturbance,
    pose noise), so that its seed matters."""
    for c in (sc.comm, *sc.comm.links):
        if getattr(c, "drop", 0) or getattr(c, "jitter", 0) or getattr(c, "burst", None):
            return True
        if getattr(c, "range_exponent", 0):
            return True
    plant = sc.robot_plant()
    return plant.noisy or any(r.random for r in plant.robots)


def cell_text(cell: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in cell.items())


def plain(v: Any) -> Any:
    """A cell's value as a table holds it: a number, text, bool or None (else its text)."""
    return v if isinstance(v, int | float | str | bool) or v is None else str(v)


# ---------------------------------------------------------------- the plan


@dataclass(frozen=True)
class Task:
    """One run: its key (hash of its resolved scenario), its place in the plan, its resolved
    scenario TOML, where the scenario came from, and its cell's index."""

    key: str
    run: int
    toml: str
    origin: dict
    cell: int


def task(sc: Scenario, run: int = 0, origin: dict | None = None, cell: int = 0) -> Task:
    text = to_toml(sc)
    return Task(hashlib.sha256(text.encode()).hexdigest()[:20], run, text, origin or {}, cell)


def plan(
    scenarios: Iterable[tuple[dict, Scenario]],
    cells: Sequence[dict],
    seeds: int | Sequence[int] = 1,
    *,
    t_max: float | None = None,
    strict: bool = False,
) -> list[Task]:
    """Every run, in order: scenario, then cell, then seed (`seeds`: K for 0..K-1, or the
    seeds). A run without random draws runs once, with the first seed; two runs with the same
    resolved scenario run once. `strict`: delays must be whole multiples of H."""
    seed_list = range(seeds) if isinstance(seeds, int) else tuple(seeds)
    if not seed_list:
        raise ExperimentError(f"seeds must be at least 1, got {seeds}")
    tasks: list[Task] = []
    seen: set[str] = set()
    for origin, base in scenarios:
        for ci, cell in enumerate(cells):
            for n, seed in enumerate(seed_list):
                try:
                    sc = configure(base, cell, seed, t_max)
                    sc.comm_model(strict=strict)
                except ScenarioError as exc:
                    where = f"grid cell {cell_text(cell)} on {base.name}"
                    raise ExperimentError(f"{where}: {exc}") from None
                if n > 0 and not has_draws(sc):
                    break
                t = task(sc, len(tasks), origin, ci)
                if t.key not in seen:
                    seen.add(t.key)
                    tasks.append(t)
    if not tasks:
        raise ExperimentError("the plan has no run")
    return tasks


# ---------------------------------------------------------------- the unit of work


def run_cell(toml: str) -> dict:
    """One in-process run of a resolved scenario: its row (COLUMNS, then ticks and wall_s).
    Module-level, so local workers and Dask workers import it."""
    from . import inprocess

    sc = loads(toml, source="experiment cell")
    t0 = time.perf_counter()
    result = inprocess.run(sc)
    wall = time.perf_counter() - t0
    row = make_row(sc, result.arrays, result.summary)
    return {**row, "ticks": int(result.summary["ticks"]), "wall_s": round(wall, 4)}


def run_cell_distributed(toml: str, workdir: Path) -> dict:
    """`run_cell` as `trailerflock run FILE --no-record` (world + agents as child processes)."""
    sc = loads(toml, source="experiment cell")
    tag = hashlib.sha256(toml.encode()).hexdigest()[:20]
    out, scenario_file = workdir / tag, workdir / f"{tag}.toml"
    scenario_file.write_text(toml)
    cmd = [sys.executable, "-m", "trailerflock.experiment.cli", "run", str(scenario_file),
           "--out", str(out), "--no-record", "--quiet"]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    if not (out / "summary.json").exists() or not (out / "trajectory.npz").exists():
        raise ExperimentError(
            f"run {sc.name} ({tag}) wrote no result (exit {proc.returncode}): {proc.stderr[-800:]}"
        )
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    row = make_row(sc, arrays, summary)
    return {**row, "ticks": int(summary["ticks"]), "wall_s": round(wall, 4)}


def execute(
    tasks: Sequence[Task], ex: Executor, *, distributed: bool = False
) -> Iterator[tuple[Task, dict]]:
    """(task, row) of every task as it finishes: on the executor, or one distributed run at a
    time."""
    if distributed:
        with tempfile.TemporaryDirectory(prefix="trailerflock-cells-") as tmp:
            for t in tasks:
                yield t, run_cell_distributed(t.toml, Path(tmp))
        return
    for i, row in ex.map(run_cell, [t.toml for t in tasks]):
        yield tasks[i], row


def progress_bar(total: int, desc: str, enabled: bool, initial: int = 0):
    """The tqdm bar of a sweep, study or margin search (on stderr; none when not `enabled`)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="run", desc=desc, disable=not enabled,
                file=sys.stderr, dynamic_ncols=True)  # fmt: skip


# ---------------------------------------------------------------- one run -> one row


def comm_columns(sc: Scenario) -> dict:
    """The communication setting columns of a run (docs/studies.md "The columns")."""
    c = sc.comm
    return {
        "peer_model": c.peer_model,
        "delay": float(c.delay),
        "jitter": float(c.jitter),
        "drop": float(c.drop),
        "burst": burst_text((c.burst.to_bad, c.burst.to_good) if c.burst else ()),
        "range": None if c.range is None or math.isinf(c.range) else float(c.range),
        "seed": c.seed,
    }


def plant_cell(values: Sequence[object], ids: Sequence[str]) -> float | str | None:
    """One plant setting over the robots as a cell: one number when every robot and component
    has it, the components joined by ':' when they differ, `ID=value` per robot when the robots
    differ; None (empty) for an unlimited value."""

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
    """The plant setting columns of a run (PLANT_COLUMNS)."""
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
        return {**out, "t_rejoin": None, "max_formation_error_after_rejoin": None,
                "max_distortion_after_rejoin": None}  # fmt: skip
    k = rejoins[-1]
    return {
        **out,
        "t_rejoin": float(t[k]),
        "max_formation_error_after_rejoin": float(events.formation_error(state[k:], p).max()),
        "max_distortion_after_rejoin": float(events.distortion(state[k:], p).max()),
    }


def realised_disturbance(arrays: dict) -> dict:
    """The pooled realised disturbance of the disturbed robots ("a:b:c" per component)."""
    none = {"disturbance_mean": "", "disturbance_std_realised": ""}
    w = arrays.get("disturbance")
    if w is None or w.shape[0] < 2:
        return none
    w = w[:-1]  # the last row has no period
    hit = np.any(w != 0, axis=(0, 2))
    if not hit.any():
        return none
    pooled = w[:, hit].reshape(-1, 3)

    def text(v: np.ndarray) -> str:
        return ":".join(f"{x:.4g}" for x in v)

    return {"disturbance_mean": text(pooled.mean(axis=0)),
            "disturbance_std_realised": text(pooled.std(axis=0))}  # fmt: skip


def path_length_leader(arrays: dict) -> float:
    """The length (m) of the leader's tractor path over the run, tick to tick (robot 0's x, y
    at every logged row): beside the straight distance to the target, how far the flock's
    detours (obstacles, splits) made it drive."""
    xy = arrays["state"][:, 0, :2]
    return float(np.hypot(*np.diff(xy, axis=0).T).sum())


def make_row(sc: Scenario, arrays: dict, summary: dict) -> dict:
    """The row (COLUMNS) of one finished run, pure: from its resolved scenario, its arrays
    (trajectory.npz) and summary.json."""
    p = sc.flock_params()
    v = first_violation(summary)
    x = y = None
    near = ""
    if v is not None and all(r in sc.ids for r in v.robots):
        if math.isfinite(v.x) and math.isfinite(v.y):
            x, y = v.x, v.y
        else:
            before = arrays["state"][-2] if len(arrays["state"]) > 1 else arrays["state"][-1]
            x, y = contact_place(before, p, sc.ids, v.robots, v.bodies)
        near = near_obstacles(x, y, p)
    failed = summary["outcome"] in FAILURES
    row = {
        "scenario": sc.name,
        **comm_columns(sc),
        **plant_columns(sc.robot_plant(), sc.ids),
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
        "path_length_leader": path_length_leader(arrays),
    }
    return {c: row[c] for c in COLUMNS}


# ---------------------------------------------------------------- CSV files


def cell(value) -> str:
    """A CSV cell: repr for floats (round-trips exactly), empty for None."""
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict]) -> None:
    """A CSV file with a header row, written atomically; '\\n' line ends so the bytes do not
    depend on the platform."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([cell(row[c]) for c in columns])
    atomic_write(path, lambda tmp: tmp.write_text(buf.getvalue()))


def read_csv(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
