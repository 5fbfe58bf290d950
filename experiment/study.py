"""`trailerflock study SPEC`: a grid of settings x scenarios x seeds, one table row per run.

    trailerflock study studies/discs-delay.toml [--out DIR] [--jobs N] [--cluster tcp://H:8786]

The spec (docs/studies.md) names the scenarios (a generated family with its knobs, count and
seed, or built-in names or files), the grid (any run override: peer_model, delay, drop, burst,
plant profiles and plant keys, t_max, ...) and `seeds`. Every combination of a grid cell, a
scenario and a seed is one run of the experiment core (experiment/core.py: `configure`, `plan`,
`run_cell`), deterministic, keyed by the hash of its resolved scenario TOML, so any executor
gives the same rows and a restart with the same spec and folder runs only the keys the table
lacks.

Files in DIR: `spec.toml` (the spec as given) and `study.json` (its hash, the plan's size and
the result columns, core.COLUMNS: a folder of other columns is refused, not mixed);
`study.parquet` and its copy `study.csv`, rewritten whole and atomically as runs finish (at most
every FLUSH_S seconds), so a kill loses no finished row but those of the last seconds, which a
restart runs again; `cells.csv` (per cell: runs, failures, the failure rate with its Wilson 95 %
interval, converged, median time to converge) and `study.png` at the end.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..scenario import Scenario, load
from ..scenario.plant_fields import PLANT_KEYS
from ..world.rules import FAILURES
from ..world.trajectory import atomic_write
from . import core
from .core import ExperimentError, Task, cell_text, column_change, plain
from .executors import Executor, executor
from .plots import plot_study

FLUSH_S = 2.0
Z95 = 1.959963984540054  # the 97.5 % quantile of the standard normal
COMM_GRID = ("peer_model", "delay", "jitter", "drop", "burst", "range", "range_exponent")
RUN_GRID = ("t_max", "dt", "H")
GRID_KEYS = (*COMM_GRID, "plant", "controller", *PLANT_KEYS, "alternate", *RUN_GRID)
SPEC_KEYS = ("name", "description", "seeds", "scenarios", "grid", "run")


StudyError = ExperimentError  # a bad spec, or a study folder of another spec or columns

# ---------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Source:
    """Where the scenarios come from: a generated family, or named scenarios."""

    family: str = ""  # a generator family; "" for named scenarios
    count: int = 0
    seed: int = 0
    knobs: dict = field(default_factory=dict)
    names: tuple[str, ...] = ()  # built-in names or TOML paths

    def scenarios(self) -> list[tuple[dict, Scenario]]:
        """(origin columns, scenario) of every scenario, in order."""
        if not self.family:
            out = []
            for i, name in enumerate(self.names):
                origin = {"family": "named", "knobs": "", "generator_seed": None,
                          "scenario_index": i}  # fmt: skip
                out.append((origin, load(name)))
            return out
        from ..scenario.generate import generate_one

        knobs = json.dumps(self.knobs, sort_keys=True)
        return [
            (
                {"family": self.family, "knobs": knobs, "generator_seed": self.seed,
                 "scenario_index": i},  # fmt: skip
                generate_one(self.family, self.seed, i, **self.knobs),
            )
            for i in range(self.count)
        ]


@dataclass(frozen=True)
class Spec:
    name: str
    source: Source
    grid: dict[str, tuple]  # key -> values, in the spec's order
    seeds: int = 1
    t_max: float | None = None
    raw: dict = field(default_factory=dict, compare=False)

    @property
    def digest(self) -> str:
        """The hash of the parsed spec (comments and layout of the file do not count)."""
        text = json.dumps(self.raw, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def cells(self) -> list[dict]:
        """Every combination of the grid's values, in the spec's order (the last key fastest)."""
        keys = list(self.grid)
        return [dict(zip(keys, combo, strict=True)) for combo in
                itertools.product(*self.grid.values())]  # fmt: skip


def _fail(where: str, what: str) -> StudyError:
    return StudyError(f"{where}: {what}")


def parse_spec(data: dict, source: str = "study spec") -> Spec:
    """A Spec from a parsed TOML table; StudyError naming the field for anything wrong."""
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise _fail(source, f"unknown key {unknown[0]!r}; expected {', '.join(SPEC_KEYS)}")
    name = data.get("name", "study")
    if not isinstance(name, str) or not name.strip():
        raise _fail(source, "name must be a non-empty string")
    seeds = data.get("seeds", 1)
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise _fail(source, f"seeds must be an integer >= 1, got {seeds!r}")
    src = data.get("scenarios")
    if not isinstance(src, dict):
        raise _fail(source, "missing [scenarios] table (a family with count and seed, or names)")
    scen = _parse_source(src, source)
    grid_raw = data.get("grid")
    if not isinstance(grid_raw, dict) or not grid_raw:
        raise _fail(source, "the [grid] table is empty: give at least one setting, e.g."
                    " peer_model = [\"hold\", \"predict\"]")  # fmt: skip
    grid: dict[str, tuple] = {}
    for key, values in grid_raw.items():
        if key not in GRID_KEYS:
            raise _fail(source, f"grid: unknown setting {key!r}; expected one of"
                        f" {', '.join(GRID_KEYS)}")  # fmt: skip
        vals = tuple(values) if isinstance(values, list) else (values,)
        if not vals:
            raise _fail(source, f"grid.{key} is empty: give at least one value")
        grid[key] = vals
    run = data.get("run", {})
    if not isinstance(run, dict) or set(run) - {"t_max"}:
        raise _fail(source, "[run] takes only t_max")
    t_max = run.get("t_max")
    if t_max is not None and (not isinstance(t_max, int | float) or not t_max > 0):
        raise _fail(source, f"run.t_max must be a positive number, got {t_max!r}")
    return Spec(name.strip(), scen, grid, seeds, None if t_max is None else float(t_max), data)


def _parse_source(src: dict, source: str) -> Source:
    where = f"{source}: [scenarios]"
    if "family" in src:
        allowed = {"family", "count", "seed", "knobs"}
        extra = sorted(set(src) - allowed)
        if extra:
            raise StudyError(f"{where}: unknown key {extra[0]!r}; expected {sorted(allowed)}")
        from ..scenario.generate import FAMILIES

        family = src["family"]
        if family not in FAMILIES:
            raise StudyError(f"{where}: unknown family {family!r}; expected one of"
                             f" {', '.join(FAMILIES)}")  # fmt: skip
        count, seed = src.get("count", 8), src.get("seed", 0)
        for key, v in (("count", count), ("seed", seed)):
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if key == "count" else 0):
                raise StudyError(f"{where}: {key} must be an integer"
                                 f" {'>= 1' if key == 'count' else '>= 0'}, got {v!r}")  # fmt: skip
        knobs = src.get("knobs", {})
        if not isinstance(knobs, dict):
            raise StudyError(f"{where}: knobs must be a table")
        return Source(family, count, seed, dict(knobs))
    names = src.get("names")
    if set(src) - {"names"} or not isinstance(names, list) or not names:
        raise StudyError(f"{where}: give family (with count, seed, knobs) or names = [...]"
                         " (built-in names or TOML files)")  # fmt: skip
    return Source(names=tuple(str(n) for n in names))


def read_spec(path: Path | str) -> tuple[Spec, str]:
    """The spec of a TOML file and its text."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise StudyError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{path}: not valid TOML: {exc}") from None
    if "name" not in data:
        data = {"name": path.stem, **data}
    return parse_spec(data, str(path)), text


# ---------------------------------------------------------------- the plan


def plan(spec: Spec) -> list[Task]:
    """Every run of the study (core.plan): scenario, then cell, then seed."""
    return core.plan(spec.source.scenarios(), spec.cells(), spec.seeds, t_max=spec.t_max)


# ---------------------------------------------------------------- the table


def full_row(task: Task, cell: dict, result: dict) -> dict:
    """A table row: the run's origin and cell (`spec.cells()[task.cell]`), then the result
    columns."""
    extra = {k: plain(v) for k, v in cell.items() if k not in result}
    return {"key": task.key, "run": task.run, "cell": cell_text(cell), **task.origin,
            **extra, **result, "failed": result["outcome"] in FAILURES}  # fmt: skip


def _column_type(values: Sequence[Any]):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if all(isinstance(v, bool) for v in present) and present:
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in present) and present:
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def to_arrow(rows: Sequence[dict]):
    """The rows as a pyarrow Table, columns in first-seen order; a column of numbers and text
    is text (numbers written with repr, so they round-trip)."""
    import pyarrow as pa

    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    arrays = {}
    for c in columns:
        values = [row.get(c) for row in rows]
        kind = _column_type(values)
        if kind == pa.string():
            values = [None if v is None else (repr(v) if isinstance(v, float) else str(v))
                      for v in values]  # fmt: skip
        arrays[c] = pa.array(values, type=kind)
    return pa.table(arrays)


def write_table(folder: Path, rows: Sequence[dict]) -> None:
    """study.parquet and study.csv, whole and atomic, rows in plan order."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    table = to_arrow(sorted(rows, key=lambda r: r["run"]))
    atomic_write(folder / "study.parquet", lambda p: pq.write_table(table, p))
    atomic_write(folder / "study.csv", lambda p: pcsv.write_csv(table, p))


def read_rows(folder: Path) -> list[dict]:
    """The rows of the study's table (none if it has none yet)."""
    path = folder / "study.parquet"
    if not path.exists():
        return []
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


# ---------------------------------------------------------------- statistics


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a proportion k/n (95 % by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def cells_table(spec: Spec, rows: Sequence[dict]) -> list[dict]:
    """Per grid cell (over scenarios and seeds): runs, failures, the failure rate and its
    Wilson 95 % interval, converged runs, the median time to converge, the worst clearance."""
    out = []
    for cell in spec.cells():
        text = cell_text(cell)
        at = [r for r in rows if r["cell"] == text]
        n = len(at)
        k = sum(r["outcome"] in FAILURES for r in at)
        lo, hi = wilson(k, n)
        conv = sorted(float(r["t_converge"]) for r in at if r["outcome"] == "converged")
        clear = [min(float(r["min_clearance_robot"]), float(r["min_clearance_obstacle"]))
                 for r in at]  # fmt: skip
        out.append({
            "cell": text, **{k_: plain(v) for k_, v in cell.items()},
            "runs": n, "failures": k,
            "failure_rate": k / n if n else math.nan, "wilson_low": lo, "wilson_high": hi,
            "converged": len(conv), "t_max": sum(r["outcome"] == "t_max" for r in at),
            "median_t_converge": _median(conv), "min_clearance": min(clear, default=math.nan),
            "wall_s": sum(float(r["wall_s"]) for r in at),
        })  # fmt: skip
    return out


def _median(values: Sequence[float]) -> float:
    if not values:
        return math.nan
    m = len(values) // 2
    return values[m] if len(values) % 2 else (values[m - 1] + values[m]) / 2


def summary_lines(cells: Sequence[dict]) -> list[str]:
    """The table printed at the end of a study."""
    head = f"{'cell':48s} {'runs':>5s} {'fail':>5s} {'rate':>6s}  {'Wilson 95 %':>15s}" \
           f" {'conv':>5s} {'median t_conv':>13s}"  # fmt: skip
    lines = [head, "-" * len(head)]
    for c in cells:
        lines.append(
            f"{c['cell'][:48]:48s} {c['runs']:5d} {c['failures']:5d} {c['failure_rate']:6.3f}"
            f"  [{c['wilson_low']:.3f}, {c['wilson_high']:.3f}] {c['converged']:5d}"
            f" {c['median_t_converge']:13.1f}"
        )
    return lines


# ---------------------------------------------------------------- the folder


def open_folder(folder: Path, spec: Spec, text: str, planned: int) -> list[dict]:
    """Claim `folder` for this spec, or resume it; returns the rows already in its table.

    Refuses a folder that holds another spec's table, or files that are not a study's."""
    meta_path = folder / "study.json"
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            raise StudyError(f"{meta_path}: unreadable; not a study folder") from None
        if meta.get("spec_digest") != spec.digest:
            raise StudyError(
                f"{folder} holds the table of another spec ({meta.get('name')!r}, digest"
                f" {meta.get('spec_digest')}; this spec's is {spec.digest}): use another --out"
            )
        change = column_change(meta.get("columns"))
        if change:
            raise StudyError(f"{folder} holds a table with other result columns ({change}):"
                             " use another --out, or the version that wrote it")  # fmt: skip
        for stale in folder.glob(".*.tmp-*"):  # a write cut short by a kill
            stale.unlink(missing_ok=True)
        if not (folder / "spec.toml").exists():
            atomic_write(folder / "spec.toml", lambda p: p.write_text(text))
        return read_rows(folder)
    if folder.exists() and any(folder.iterdir()):
        raise StudyError(f"{folder} is not empty and holds no study: use another --out")
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"name": spec.name, "spec_digest": spec.digest, "runs": planned,
            "columns": list(core.COLUMNS)}  # fmt: skip
    atomic_write(meta_path, lambda p: p.write_text(json.dumps(meta, indent=1) + "\n"))
    atomic_write(folder / "spec.toml", lambda p: p.write_text(text))
    return []


# ---------------------------------------------------------------- the driver


@dataclass
class StudyOutcome:
    """What `study` returns: the folder, the rows (plan order), the per-cell statistics, and
    whether every planned run is in the table."""

    folder: Path
    spec: Spec
    rows: list[dict]
    cells: list[dict]
    complete: bool
    ran: int  # runs done by this call
    wall_s: float
    workers: int


def study(
    spec: Spec,
    text: str,
    folder: Path,
    *,
    jobs: int | None = None,
    cluster: str | None = None,
    progress: bool = True,
    ex: Executor | None = None,
    flush_s: float = FLUSH_S,
) -> StudyOutcome:
    """Run what the folder's table lacks, then write cells.csv and study.png (complete only);
    the table is rewritten when a run finishes and `flush_s` seconds have passed since the last
    write (0: after every run), and at the end."""
    if not (math.isfinite(flush_s) and flush_s >= 0):
        raise StudyError(f"flush interval must be a number of seconds >= 0, got {flush_s}")
    tasks = plan(spec)
    rows = open_folder(folder, spec, text, len(tasks))
    keys = {t.key for t in tasks}
    stray = [r["key"] for r in rows if r["key"] not in keys]
    if stray:
        raise StudyError(f"{folder}/study.parquet has rows of runs this spec does not plan")
    done = {r["key"]: r for r in rows}
    todo = [t for t in tasks if t.key not in done]
    t0 = time.perf_counter()
    ran = 0
    workers = 1
    if todo:
        ran, workers = _execute(spec, folder, tasks, todo, done, jobs, cluster, progress, ex,
                                 flush_s)
    rows = sorted(done.values(), key=lambda r: r["run"])
    complete = len(rows) == len(tasks)
    cells = cells_table(spec, rows)
    if complete:
        core.write_csv(folder / "cells.csv", list(cells[0]), cells)
        plot_study(spec.name, spec.grid, cells, folder / "study.png")
    return StudyOutcome(folder, spec, rows, cells, complete, ran,
                        time.perf_counter() - t0, workers)  # fmt: skip


def _execute(spec, folder, tasks, todo, done, jobs, cluster, progress, ex,
             flush_s) -> tuple[int, int]:  # fmt: skip
    owned = ex is None
    ex = ex or executor(cluster=cluster, jobs=jobs, tasks=len(todo))
    bar = core.progress_bar(len(tasks), f"study {spec.name}", progress, initial=len(done))
    cells = spec.cells()
    ran, last = 0, time.monotonic()
    failures = sum(r["outcome"] in FAILURES for r in done.values())
    try:
        for task, result in core.execute(todo, ex):
            done[task.key] = full_row(task, cells[task.cell], result)
            ran += 1
            failures += result["outcome"] in FAILURES
            bar.set_postfix_str(f"{failures} failed; last {result['outcome']}", refresh=False)
            bar.update(1)
            if time.monotonic() - last >= flush_s:
                write_table(folder, list(done.values()))
                last = time.monotonic()
    finally:
        bar.close()
        if ran:
            write_table(folder, list(done.values()))
        if owned:
            ex.close()
    return ran, ex.workers


def default_folder(spec_path: Path) -> Path:
    return Path("runs") / f"study-{Path(spec_path).stem}"


def cmd_study(args: argparse.Namespace) -> int:
    try:
        spec, text = read_spec(args.spec)
        folder = args.out or default_folder(args.spec)
        result = study(spec, text, folder, jobs=args.jobs, cluster=args.cluster,
                       progress=not args.quiet, flush_s=args.flush_every)  # fmt: skip
    except KeyboardInterrupt:
        print("study interrupted: every finished run is in the table; run the same command"
              " again to resume", file=sys.stderr)  # fmt: skip
        return 130
    for line in summary_lines(result.cells):
        print(line)
    rate = result.ran / result.wall_s if result.wall_s > 0 and result.ran else 0.0
    print(f"{len(result.rows)} runs in {folder}/study.parquet (and study.csv, cells.csv,"
          f" study.png); {result.ran} ran now in {result.wall_s:.1f} s on {result.workers}"
          f" worker(s), {rate:.2f} runs/s")  # fmt: skip
    return 0


def register(sub) -> None:
    """Add the `study` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "study",
        help="a grid of settings x generated scenarios x seeds: a resumable Parquet table",
        description="Run every run of a study spec (docs/studies.md) that DIR's table lacks,"
        " then write the per-cell failure rates with Wilson 95%% intervals (cells.csv) and"
        " study.png. Killed and started again with the same spec and DIR, it runs only what"
        " is missing.",
    )
    p.add_argument("spec", type=Path, help="the study spec (TOML)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="the study folder (default: runs/study-SPECNAME)")  # fmt: skip
    p.add_argument("--jobs", type=int, metavar="N",
                   help="local worker processes (default: every core)")  # fmt: skip
    p.add_argument("--cluster", metavar="ADDR",
                   help="run on a Dask cluster: tcp://HOST:8786 or a scheduler file")  # fmt: skip
    p.add_argument("--flush-every", type=float, default=FLUSH_S, metavar="S",
                   help="rewrite the table when a run finishes and S seconds have passed since"
                   f" the last write (default {FLUSH_S:g}; 0: after every run)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_study)
