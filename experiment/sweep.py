"""`trailerflock sweep`: delay and loss studies over a grid of communication settings.

    trailerflock sweep arrowhead --delay 0,0.1,0.2,0.5 --drop 0,0.1 \\
        --peer-model predict,hold,compensate [--jitter 0] [--burst none,0.025:0.225] \\
        [--range inf,30] [--seeds 3] [--jobs N] [--t-max T] [--strict-delay] [--distributed] \\
        --out DIR

A sweep is a study over one given scenario (experiment/core.py): every combination of peer
model x delay x jitter x drop x burst x range is a cell, run with seeds 0..K-1 (the seed of
every draw, links and plant alike; a run without random draws runs once, with seed 0), each run
the unit of work of every experiment: in-process, spread over `--jobs` worker processes
(default: all cores), or with `--distributed` as `trailerflock run FILE --no-record` child
processes (world + agents over Zenoh) on the run's resolved scenario, one at a time. A burst is
TO_BAD:TO_GOOD of a Gilbert-Elliott model whose bad state loses every message
(docs/scenario-format.md); a burst of none and a range of inf keep the scenario's own (none and
unlimited in every built-in scenario).

Outputs in DIR:

- `sweep.csv`: one row per run (the columns of docs/studies.md "The columns", core.COLUMNS),
  sorted by the settings, floats written with `repr`, empty cells for "does not apply". No
  wall-clock column: two sweeps with the same settings write identical bytes.
- `sweep_timing.csv`: the settings, ticks and wall_s of each run.
- `sweep.png`: minimum clearance vs delay and time to converge vs delay, one line per peer model
  and link setting; runs that ended at a broken barrier are marked with a cross
  (plots.plot_sweep).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Iterable
from itertools import product
from pathlib import Path

from ..scenario import PEER_MODELS, Scenario
from ..world.rules import FAILURES
from . import core
from .core import COLUMNS, SETTING_COLUMNS, ExperimentError
from .executors import Executor, executor
from .lawflags import add_controller_arguments, controllers_from_args
from .plantflags import add_plant_arguments, plant_from_args
from .plots import plot_sweep

TIMING_COLUMNS = (*SETTING_COLUMNS, *core.COST_COLUMNS)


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
    """Raise ExperimentError for a negative delay or jitter, or a drop rate outside [0, 1)."""
    for name, values in (("--delay", delays), ("--jitter", jitters)):
        bad = [v for v in values if v < 0]
        if bad:
            raise ExperimentError(f"{name} must not be negative, got {bad[0]!r}")
    bad = [p for p in drops if not 0 <= p < 1]
    if bad:
        raise ExperimentError(f"--drop must be in [0, 1), got {bad[0]!r}")




def cells(
    peer_models: Iterable[str],
    delays: Iterable[float],
    jitters: Iterable[float] = (0.0,),
    drops: Iterable[float] = (0.0,),
    bursts: Iterable[tuple[float, ...]] = ((),),
    ranges: Iterable[float] = (math.inf,),
) -> list[dict]:
    """The sweep's grid as cells (core.configure's keys), every combination once."""
    grid = product(peer_models, delays, jitters, drops, bursts, ranges)
    out = [{"peer_model": m, "delay": float(d), "jitter": float(j), "drop": float(p),
            "burst": tuple(b), "range": float(r)} for m, d, j, p, b, r in grid]  # fmt: skip
    return list({core.cell_text(c): c for c in out}.values())


def plan(base: Scenario, grid: list[dict], seeds: int, *, strict: bool = False) -> list[core.Task]:
    """Every run of the sweep (core.plan over the one scenario); ExperimentError naming the
    flag or cell for a bad one, before any run starts."""
    if seeds < 1:
        raise ExperimentError(f"--seeds must be at least 1, got {seeds}")
    return core.plan([({}, base)], grid, seeds, strict=strict)


def order(row: dict) -> tuple:
    """The sort key of sweep.csv's rows: peer model, delay, jitter, drop, burst, range, seed."""
    burst = tuple(float(v) for v in row["burst"].split(":")) if row["burst"] else ()
    rng = math.inf if row["range"] is None else row["range"]
    return (row["peer_model"], row["delay"], row["jitter"], row["drop"], burst, rng, row["seed"])


def sweep(
    base: Scenario,
    tasks: list[core.Task],
    out: Path,
    *,
    jobs: int,
    distributed: bool = False,
    progress: bool = True,
    cluster: str | None = None,
) -> list[dict]:
    """Run the planned tasks and write sweep.csv, sweep_timing.csv and sweep.png into `out`;
    the rows (COLUMNS, ticks, wall_s), sorted."""
    bar = core.progress_bar(len(tasks), f"sweep {base.name}", progress)
    rows: list[dict] = []
    try:
        ex = Executor() if distributed else executor(cluster=cluster, jobs=jobs, tasks=len(tasks))
        with ex:
            for _, row in core.execute(tasks, ex, distributed=distributed):
                rows.append(row)
                bar.set_postfix_str(f"{row['peer_model']} delay={row['delay']:g}"
                                    f" drop={row['drop']:g}: {row['outcome']}")  # fmt: skip
                bar.update(1)
    finally:
        bar.close()
    rows.sort(key=order)
    out.mkdir(parents=True, exist_ok=True)
    core.write_csv(out / "sweep.csv", COLUMNS, rows)
    timing = [{**r, "wall_s": round(r["wall_s"], 3)} for r in rows]
    core.write_csv(out / "sweep_timing.csv", TIMING_COLUMNS, timing)
    mode = "distributed" if distributed else "in-process"
    plot_sweep(core.read_csv(out / "sweep.csv"), out / "sweep.png",
               f"{base.name}: delay and loss sweep ({mode}, t_max {base.t_max:g} s)")  # fmt: skip
    return rows


def cmd_sweep(args: argparse.Namespace) -> int:
    """`trailerflock sweep`; bad input raises ExperimentError / ScenarioError, which the CLI
    prints as one `trailerflock: error:` line (exit 2) before any run starts."""
    from ..scenario import load

    check_ranges(args.delay, args.jitter, args.drop)
    if args.jobs is not None and args.jobs < 1:
        raise ExperimentError(f"--jobs must be at least 1, got {args.jobs}")
    if args.cluster and args.distributed:
        raise ExperimentError("--cluster runs in-process runs on Dask workers; drop --distributed")
    no_plant_seed(args)
    base = load(args.scenario)
    if args.t_max is not None:
        if args.t_max <= 0:
            raise ExperimentError(f"--t-max must be positive, got {args.t_max!r}")
        base = base.with_overrides(t_max=args.t_max)
    base = controllers_from_args(plant_from_args(base, args), args)
    grid = cells(args.peer_model, args.delay, args.jitter, args.drop, args.burst, args.range)
    tasks = plan(base, grid, args.seeds, strict=args.strict_delay)
    out = args.out or Path("runs") / f"sweep-{base.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    jobs = args.jobs or os.cpu_count() or 1
    rows = sweep(base, tasks, out, jobs=jobs, distributed=args.distributed,
                 progress=not args.quiet, cluster=args.cluster)  # fmt: skip
    counts = {k: sum(r["outcome"] == k for r in rows) for k in FAILURES}
    ended = ", ".join(f"{v} {k}" for k, v in counts.items() if v) or "none at a broken barrier"
    print(f"{len(rows)} runs ({ended}); wrote {out}/sweep.csv, sweep.png")
    return 0


def no_plant_seed(args: argparse.Namespace) -> None:
    """Refuse --plant-seed: a sweep's or margin's seed drives the links and the plant alike."""
    if getattr(args, "plant_seed", None) is not None:
        raise ExperimentError(
            "--plant-seed: the seed of a run drives its links and its plant alike"
            ' (docs/studies.md "Seeds"); give --seed(s) instead'
        )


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
        help="seeds 0..K-1 of every run that draws random numbers: the links' and the plant's"
        " (default 1)",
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
