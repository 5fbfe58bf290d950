"""`trailerflock margin`: the margin of a setting, the harshest value a formation tolerates.

    trailerflock margin arrowhead --peer-model compensate [--over delay] [--delay S] [--drop P]
        [--jitter S] [--burst TO_BAD:TO_GOOD] [--range R] [--seed 0] [--max-delay 20]
        [--low X --high Y --tol T --scale linear|geometric --harsher larger|smaller]
        [--t-max T] [--accept-t-max] [--jobs N] [--json FILE]

The margin over a knob (`KNOBS`: a [comm] or [plant] setting, every other setting fixed) is the
harshest value for which the run ends `converged` (with `--accept-t-max`, also `t_max`: no
failure up to t_max), found by a k-ary bisection over full in-process runs: each round runs `jobs`
values of the open interval at once, on all cores.

- Whole-tick knobs (delay, jitter): values 0..--max-delay ticks of H, as `search`.
- Continuous knobs: a bracket [--low, --high] bisected to --tol (absolute, in the knob's unit;
  default 1e-3 of the bracket) by `bisect`, linearly or geometrically (midpoints sqrt(a b); for
  scale knobs such as a std, low > 0). Both ends are run first: a failing mildest end is "no
  margin", a succeeding harshest end a capped margin. For most knobs larger is harsher; for
  `saturation` smaller is (a tighter limit), and the search runs from --high down.

It assumes failure is monotone in the knob (a value that succeeds beyond a failure is reported
as `non_monotone`). Prints the margin and the first failing value's ending: which robots and
bodies, which bound, when and where; `--json FILE` appends the same as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

from ..agents.plant import RobotPlant
from ..scenario import PEER_MODELS, InputError, Scenario
from ..scenario.plant_fields import GEOMETRIC, LARGER, LINEAR, PLANT_FIELDS, SMALLER
from . import core, sweep
from .core import ExperimentError
from .executors import Executor, executor
from .lawflags import add_controller_arguments, controllers_from_args
from .plantflags import add_plant_arguments, plant_from_args

MarginError = ExperimentError  # the experiment layer's one error type




@dataclass(frozen=True)
class Knob:
    """A setting `margin` can bisect over.

    section: "comm" (a [comm] key) or "plant" (a [plant] key, applied as a cell's value by
    core.configure: a scalar for every component and every robot without its own value; every
    plant field with a knob is one, scenario/plant_fields.py); integer: whole
    ticks of H (bracket 0..--max-delay); harsher: LARGER or SMALLER; low, high, scale: the
    default bracket and how it is bisected (continuous knobs)."""

    name: str
    section: str
    unit: str  # of the value ("ticks" for integer knobs; "1": dimensionless)
    harsher: str = LARGER
    integer: bool = False
    low: float = 0.0
    high: float = 1.0
    scale: str = LINEAR


KNOBS: dict[str, Knob] = {
    k.name: k
    for k in (
        Knob("delay", "comm", "ticks", integer=True),
        Knob("jitter", "comm", "ticks", integer=True),
        Knob("drop", "comm", "1", high=0.95),
        *(Knob(f.key, "plant", f.unit, f.knob.harsher, False, f.knob.low, f.knob.high,
               f.knob.scale) for f in PLANT_FIELDS if f.knob is not None),  # fmt: skip
    )
}
DEFAULT_MAX_DELAY = 20
DEFAULT_REL_TOL = 1e-3  # default --tol: this fraction of the bracket


def knob(name: str) -> Knob:
    """The knob of `--over NAME` (MarginError naming the known ones for any other)."""
    if name not in KNOBS:
        raise MarginError(f"unknown knob {name!r} for --over; choose from {', '.join(KNOBS)}")
    return KNOBS[name]


def unit_text(unit: str) -> str:
    """' m/s^2' to follow a number; '' for a dimensionless one."""
    return "" if unit in ("", "1") else f" {unit}"


@dataclass(frozen=True)
class Margin:
    """The result of a margin search.

    margin: the harshest value that succeeded -- for integer knobs in ticks, -1 when even 0
    fails; for continuous knobs None when even the mildest end of the bracket fails. capped:
    every value up to the harshest end succeeded, so the margin is at least that. first_fail:
    the mildest failing value found (None when capped) and `failure` its row (core.COLUMNS).
    runs: (value, outcome) of every run made, by value. low, high: the bracket (0 and
    --max-delay for integer knobs); tol, scale, harsher: how it was bisected.
    """

    scenario: str
    peer_model: str
    H: float
    margin: float | None
    capped: bool
    first_fail: float | None
    failure: dict | None
    runs: tuple[tuple[float, str], ...]
    non_monotone: tuple[float, ...] = ()
    wall_s: float = 0.0
    settings: dict = field(default_factory=dict)
    knob: str = "delay"
    low: float = 0.0
    high: float = float(DEFAULT_MAX_DELAY)
    tol: float = 1.0
    scale: str = "ticks"
    harsher: str = LARGER

    @property
    def unit(self) -> str:
        return KNOBS[self.knob].unit

    @property
    def integer(self) -> bool:
        return KNOBS[self.knob].integer

    @property
    def margin_s(self) -> float:
        """The margin of an integer knob in seconds (0 when there is none)."""
        return max(self.margin or 0, 0) * self.H

    def describe(self) -> str:
        """The result in a few lines (what the command prints)."""
        link = ", ".join(f"{k} {v}" for k, v in self.settings.items() if v not in ("", None))
        head = f"{self.scenario}, {self.peer_model}" + (f" ({link})" if link else "")
        lines = self._ticks_head(head) if self.integer else self._continuous_head(head)
        if self.failure is not None:
            lines.append(f"first failure at {self._value(self.first_fail)}: {ending(self.failure)}")
            if self.failure["contact_reason"]:
                lines.append(f"  {self.failure['contact_reason']}")
        if self.non_monotone:
            odd = list(self.non_monotone)
            what = "delays" if self.knob == "delay" else f"{self.knob} values"
            beyond = "above" if self.harsher == LARGER else "below"
            lines.append(f"not monotone: {what} {odd} succeeded {beyond} a failure")
        if self.integer:
            key = "ticks" if self.knob == "delay" else f"{self.knob} ticks"
            tried = " ".join(f"{d:d}:{o}" for d, o in self.runs)
        else:
            key, tried = self.knob, " ".join(f"{v:.6g}:{o}" for v, o in self.runs)
        lines.append(f"runs ({key}:outcome): {tried}; wall {self.wall_s:.1f} s")
        return "\n".join(lines)

    def _value(self, v: float) -> str:
        """'3 ticks (0.3 s)' (as today for delay), 'jitter 3 ticks (0.3 s)', 'drop 0.125'."""
        if self.integer:
            name = "" if self.knob == "delay" else f"{self.knob} "
            return f"{name}{v:d} ticks ({v * self.H:g} s)"
        return f"{self.knob} {v:.6g}{unit_text(self.unit)}"

    def _ticks_head(self, head: str) -> list[str]:
        name = "" if self.knob == "delay" else f"{self.knob} "
        if self.capped:
            return [f"{head}: {name}margin >= {self.margin} ticks ({self.margin_s:g} s), every"
                    f" {self.knob} tried succeeded"]  # fmt: skip
        if self.margin < 0:
            return [f"{head}: no {name}margin: fails at {self.knob} 0"]
        return [f"{head}: {name}margin {self.margin} ticks ({self.margin_s:g} s)"]

    def _continuous_head(self, head: str) -> list[str]:
        u = unit_text(self.unit)
        bracket = (f"bracket [{self.low:.6g}, {self.high:.6g}]{u}, {self.scale}, tol"
                   f" {self.tol:.3g}, harsher: {self.harsher}")  # fmt: skip
        if self.margin is None:
            mild = self.low if self.harsher == LARGER else self.high
            return [f"{head}: no {self.knob} margin: fails at the mildest end, {self.knob}"
                    f" {mild:.6g}{u} ({bracket})"]  # fmt: skip
        if self.capped:
            sign = ">=" if self.harsher == LARGER else "<="
            return [f"{head}: {self.knob} margin {sign} {self.margin:.6g}{u}, every value tried"
                    f" succeeded ({bracket})"]  # fmt: skip
        return [f"{head}: {self.knob} margin {self.margin:.6g}{u} ({bracket})"]

    def to_json(self) -> dict:
        """The result as one JSON-ready dict (what `--json` appends as a line)."""
        return {
            "scenario": self.scenario,
            "peer_model": self.peer_model,
            "knob": self.knob,
            "unit": self.unit,
            "H": self.H,
            "bracket": [self.low, self.high],
            "scale": self.scale,
            "tol": self.tol,
            "harsher": self.harsher,
            "settings": self.settings,
            "margin": self.margin,
            **({"margin_s": self.margin_s} if self.integer else {}),
            "capped": self.capped,
            "first_fail": self.first_fail,
            "runs": [list(r) for r in self.runs],
            "non_monotone": list(self.non_monotone),
            "failure": self.failure,
            "wall": self.wall_s,
            "text": self.describe(),
        }


def ending(f: dict) -> str:
    """A failed run's ending from its CSV row: who, how, when, where, and who saw it (for a run
    that reached t_max unconverged, without --accept-t-max: when)."""
    if f["t_contact"] is None:
        return f"{f['outcome']} at t = {f['t_end']:.2f} without converging"
    who = f["contact_robots"] or "?"
    if f["contact_bodies"]:
        who += f" ({f['contact_bodies']})"
    what = f["contact_constraint"] or (
        f"obstacle {f['contact_obstacle']}" if f["contact_obstacle"] not in (None, "") else ""
    )
    where = ""
    if f["contact_x"] is not None:
        where = f" at ({f['contact_x']:.2f}, {f['contact_y']:.2f})"
        if f["contact_near_obstacles"]:
            where += f" near obstacle(s) {f['contact_near_obstacles']}"
    return (f"{f['outcome']} of {who}{' ' + what if what else ''}, t = {f['t_contact']:.2f}"
            f"{where}, seen by {f['contact_detected_by']}")  # fmt: skip


def ok(outcome: str, accept_t_max: bool) -> bool:
    return outcome == "converged" or (accept_t_max and outcome == "t_max")


def probes(lo: int, hi: int, k: int) -> list[int]:
    """Up to k delays strictly between lo and hi, evenly spread (the next bisection round)."""
    inside = hi - lo - 1
    if inside <= 0:
        return []
    if inside <= k:
        return list(range(lo + 1, hi))
    return sorted({lo + round((hi - lo) * (i + 1) / (k + 1)) for i in range(k)})


def search(
    run: Callable[[Sequence[int]], dict[int, dict]],
    max_delay: int,
    k: int,
    accept_t_max: bool,
) -> tuple[int, int | None, dict[int, dict], list[int]]:
    """k-ary bisection for the largest succeeding delay in 0..max_delay.

    `run(delays)` runs each delay (in ticks) and returns its row. Returns (margin, first failing
    delay or None, every row by delay, delays that succeeded above a failure)."""
    lo, hi = -1, max_delay + 1  # lo: largest known success, hi: smallest known failure
    done: dict[int, dict] = {}
    while todo := probes(lo, hi, k):
        done.update(run(todo))
        fails = [d for d in todo if not ok(done[d]["outcome"], accept_t_max)]
        if fails:
            hi = min(fails)
        lo = max([lo] + [d for d in todo if d < hi and ok(done[d]["outcome"], accept_t_max)])
    odd = sorted(d for d, x in done.items() if d > hi and ok(x["outcome"], accept_t_max))
    return lo, (hi if hi <= max_delay else None), done, odd


def bisect(
    run: Callable[[Sequence[float]], dict[float, dict]],
    low: float,
    high: float,
    *,
    tol: float,
    k: int,
    accept_t_max: bool,
    harsher: str = LARGER,
    scale: str = LINEAR,
) -> tuple[float | None, float | None, dict[float, dict], list[float]]:
    """k-ary bisection of [low, high] for the harshest succeeding value, to within `tol`.

    The search runs in s in [0, 1], harsher as s grows: s = 0 is the mildest end (low, or high
    when SMALLER is harsher); the value is linear in s, or geometric (low > 0). The first round
    runs both ends (and k - 2 values between), every later one k values evenly spread in s
    strictly inside (last success, first failure), until the two differ by at most tol.
    `run(values)` returns each value's row. Returns (margin or None when the mildest end fails,
    first failing value or None when every value succeeded, every row by value, values that
    succeeded beyond a failure)."""
    mild, harsh = (low, high) if harsher == LARGER else (high, low)

    def at(s: float) -> float:
        if s <= 0 or s >= 1:
            return mild if s <= 0 else harsh
        if scale == GEOMETRIC:
            return mild * (harsh / mild) ** s
        return mild + (harsh - mild) * s

    def good(s: float) -> bool:
        return ok(done[at(s)]["outcome"], accept_t_max)

    done: dict[float, dict] = {}
    tried: list[float] = []
    lo: float | None = None  # largest s known to succeed
    hi: float | None = None  # smallest s known to fail
    todo = [0.0, 1.0] + [(i + 1) / (k - 1) for i in range(k - 2)]
    while todo:
        done.update(run([at(s) for s in todo]))
        tried += todo
        fails = [s for s in tried if not good(s)]
        hi = min(fails) if fails else None
        wins = [s for s in tried if good(s) and (hi is None or s < hi)]
        lo = max(wins) if wins else None
        if lo is None or hi is None or abs(at(hi) - at(lo)) <= tol:
            break
        todo = sorted({lo + (hi - lo) * (i + 1) / (k + 1) for i in range(k)} - set(tried))
        todo = [s for s in todo if at(s) not in done]  # none left: floats exhausted
    odd = sorted(at(s) for s in tried if hi is not None and s > hi and good(s))
    return (None if lo is None else at(lo)), (None if hi is None else at(hi)), done, odd


Configure = Callable[[float], Scenario]  # a knob's value -> the run's resolved scenario
Run = Callable[[Sequence[float], Configure], dict[float, dict]]  # values -> their rows


def margin(
    base: Scenario,
    peer_model: str,
    *,
    over: str = "delay",
    low: float | None = None,
    high: float | None = None,
    tol: float | None = None,
    scale: str | None = None,
    harsher: str | None = None,
    delay: float = 0.0,
    drop: float = 0.0,
    jitter: float = 0.0,
    burst: tuple[float, ...] = (),
    range_m: float = math.inf,
    seed: int = 0,
    max_delay: int | None = None,
    t_max: float | None = None,
    accept_t_max: bool = False,
    jobs: int | None = None,
    run: Run | None = None,
    cluster: str | None = None,
) -> Margin:
    """The margin of `base` under `peer_model` over the knob `over` (module doc), with the other
    settings fixed: delay and jitter in s, drop, burst, range, seed (of every draw, links and
    plant alike), t_max (None: the scenario's), and the scenario's [plant]. A search over the
    experiment core's unit of work: each value is a cell (core.configure) run by core.run_cell.
    `run(values, configure)` runs each value's scenario and returns its row (default: in-process
    runs on `jobs` worker processes, or on the Dask cluster `cluster`, with as many probes per
    round as it has worker threads)."""
    kn = knob(over)
    if jobs is not None and jobs < 1:
        raise MarginError(f"jobs must be at least 1, got {jobs}")
    if t_max is not None:
        if not t_max > 0:
            raise MarginError(f"t_max must be positive, got {t_max!r}")
        base = base.with_overrides(t_max=t_max)
    if peer_model not in PEER_MODELS:
        known = ", ".join(PEER_MODELS)
        raise MarginError(f"unknown peer model {peer_model!r}; choose from {known}")
    fixed_comm = {"delay": delay, "jitter": jitter, "drop": drop}
    if fixed_comm.get(kn.name):
        raise MarginError(f"--{kn.name} is fixed at {fixed_comm[kn.name]!r} but it is the knob of"
                          f" --over {kn.name}; leave it out")  # fmt: skip
    sweep.check_ranges([delay], [jitter], [drop])
    fixed = {"peer_model": peer_model, "delay": delay, "jitter": jitter, "drop": drop,
             "burst": tuple(burst), "range": range_m}  # fmt: skip
    jobs = jobs or os.cpu_count() or 1

    def configure(v: float) -> Scenario:
        value = v * base.H if kn.integer else float(v)
        return core.configure(base, {**fixed, kn.name: value}, seed)

    if kn.integer:
        given = {"--low": low, "--high": high, "--tol": tol, "--scale": scale, "--harsher": harsher}
        extra = [flag for flag, v in given.items() if v is not None]
        if extra:
            raise MarginError(f"{extra[0]} is for continuous knobs; --over {kn.name} is bisected"
                              f" in whole ticks from 0 to --max-delay")  # fmt: skip
        max_delay = DEFAULT_MAX_DELAY if max_delay is None else max_delay
        if max_delay < 0:
            raise MarginError(f"--max-delay must not be negative, got {max_delay}")
        lo_v, hi_v, sc_, tol_, harsher_ = 0.0, float(max_delay), "ticks", 1.0, LARGER
    else:
        if max_delay is not None:
            raise MarginError(f"--max-delay is for --over delay and jitter; give --over {kn.name}"
                              f" its bracket with --low and --high")  # fmt: skip
        lo_v, hi_v, sc_, tol_, harsher_ = bracket(kn, low, high, tol, scale, harsher)
    ends = (0, max_delay) if kn.integer else (lo_v, hi_v)
    for flag, v in zip(("--low", "--high"), ends, strict=True):
        try:
            if kn.section == "comm":
                at = {**fixed, kn.name: v * base.H if kn.integer else v}
                sweep.check_ranges([at["delay"]], [at["jitter"]], [at["drop"]])
            configure(v).comm_model(strict=False)
        except InputError as exc:
            if kn.integer:
                raise
            raise MarginError(f"{flag} {v!r} of --over {kn.name}: {exc}") from None
    t0 = time.perf_counter()
    ex = Executor() if run is not None else executor(cluster=cluster, jobs=jobs, tasks=jobs)
    jobs = ex.workers if cluster and run is None else jobs
    runner = run or (lambda values, conf: run_values(ex, values, conf))
    with ex:
        if kn.integer:
            found = search(lambda ds: runner(ds, configure), max_delay, jobs, accept_t_max)
        else:
            found = bisect(lambda vs: runner(vs, configure), lo_v, hi_v, tol=tol_, k=jobs,
                           accept_t_max=accept_t_max, harsher=harsher_, scale=sc_)  # fmt: skip
    got, first, done, odd = found
    settings = {
        "delay": delay or "",
        "drop": drop or "",
        "jitter": jitter or "",
        "burst": core.burst_text(tuple(burst)),
        "range": "" if math.isinf(range_m) else range_m,
        **plant_settings(base),
    }
    return Margin(
        scenario=base.name,
        peer_model=peer_model,
        H=base.H,
        margin=got,
        capped=first is None,
        first_fail=first,
        failure=row_only(done[first]) if first is not None else None,
        runs=tuple((v, done[v]["outcome"]) for v in sorted(done)),
        non_monotone=tuple(odd),
        wall_s=time.perf_counter() - t0,
        settings={k: v for k, v in settings.items() if k != kn.name},
        knob=kn.name,
        low=lo_v,
        high=hi_v,
        tol=tol_,
        scale=sc_,
        harsher=harsher_,
    )


def row_only(row: dict) -> dict:
    """A run's row without its cost (ticks, wall_s): what `failure` holds."""
    return {k: v for k, v in row.items() if k not in core.COST_COLUMNS}


def bracket(
    kn: Knob,
    low: float | None,
    high: float | None,
    tol: float | None,
    scale: str | None,
    harsher: str | None,
) -> tuple[float, float, str, float, str]:
    """(low, high, scale, tol, harsher) of a continuous knob: the given ones, else its defaults;
    MarginError naming the flag for a bracket that cannot be bisected."""
    low = kn.low if low is None else float(low)
    high = kn.high if high is None else float(high)
    scale = scale or kn.scale
    harsher = harsher or kn.harsher
    for flag, v in (("--low", low), ("--high", high)):
        if not math.isfinite(v):
            raise MarginError(f"{flag} must be finite, got {v!r}")
    if not low < high:
        raise MarginError(f"--low must be below --high, got --low {low!r} --high {high!r}")
    if scale not in (LINEAR, GEOMETRIC):
        raise MarginError(f"--scale must be {LINEAR} or {GEOMETRIC}, got {scale!r}")
    if harsher not in (LARGER, SMALLER):
        raise MarginError(f"--harsher must be {LARGER} or {SMALLER}, got {harsher!r}")
    if scale == GEOMETRIC and not low > 0:
        raise MarginError(f"--scale {GEOMETRIC} needs --low > 0, got {low!r} (or --scale"
                          f" {LINEAR})")  # fmt: skip
    tol = DEFAULT_REL_TOL * (high - low) if tol is None else float(tol)
    if not (math.isfinite(tol) and tol > 0):
        raise MarginError(f"--tol must be positive (absolute, in the knob's unit), got {tol!r}")
    return low, high, scale, tol, harsher


def plant_settings(base: Scenario) -> dict:
    """The scenario's [plant] keys that differ from the model's, as fixed settings ({} for the
    ideal plant): 'plant_seed' for a non-zero seed, 'own plant' naming the robots with
    overrides."""
    ideal = {f.name: f.default for f in fields(RobotPlant)}
    out = {}
    for key, value in (base.to_dict().get("plant") or {}).items():
        if key == "robots":
            out["own plant"] = " ".join(str(r.get("id")) for r in value)
        elif key == "seed":
            out["plant_seed"] = value or ""
        elif key in ideal:
            model = set(ideal[key]) if isinstance(ideal[key], tuple) else {ideal[key]}
            if not set(value if isinstance(value, list | tuple) else [value]) <= model:
                out[key] = value
        elif value not in ([], (), None, ""):
            out[key] = value
    return out


def run_values(ex: Executor, values: Sequence[float], configure: Configure) -> dict[float, dict]:
    """The rows of a round's values, run by the unit of work (core.run_cell) on `ex`."""
    values = list(values)
    tasks = [core.task(configure(v), i) for i, v in enumerate(values)]
    return {values[t.run]: row for t, row in core.execute(tasks, ex)}


def cmd_margin(args: argparse.Namespace) -> int:
    """`trailerflock margin`; bad input raises ExperimentError / ScenarioError, which the CLI
    prints as one `trailerflock: error:` line (exit 2) before any run starts. A thin layer over
    `trailerflock.margin` (experiment/api.py)."""
    from ..scenario import load
    from . import api

    kn = knob(args.over)
    if args.jobs is not None and args.jobs < 1:
        raise MarginError(f"--jobs must be at least 1, got {args.jobs}")
    if args.t_max is not None and not args.t_max > 0:
        raise MarginError(f"--t-max must be positive, got {args.t_max!r}")
    given = {"delay": args.delay, "jitter": args.jitter, "drop": args.drop}
    # the plant flags (experiment/plantflags.py) keep a key's value in args.plant_KEY
    if given.get(kn.name, getattr(args, f"plant_{kn.name}", None)) is not None:
        raise MarginError(
            f"--{kn.name.replace('_', '-')} fixes the knob of --over {kn.name}; leave it out"
            + ("" if kn.integer else " and give its bracket with --low/--high")
        )
    sweep.no_plant_seed(args)
    base = controllers_from_args(plant_from_args(load(args.scenario), args), args)
    (burst,) = args.burst
    (range_m,) = args.range
    result = api.margin(
        base,
        args.peer_model,
        over=kn.name,
        low=args.low,
        high=args.high,
        tol=args.tol,
        scale=args.scale,
        harsher=args.harsher,
        delay=args.delay or 0.0,
        drop=args.drop or 0.0,
        jitter=args.jitter or 0.0,
        burst=burst,
        range_m=range_m,
        seed=args.seed,
        max_delay=args.max_delay,
        t_max=args.t_max,
        accept_t_max=args.accept_t_max,
        jobs=args.jobs,
        cluster=args.cluster,
    )
    print(result.describe())
    if args.json is not None:
        record = result.to_json()
        if not base.all_lbcs:  # which law each robot ran (absent: the paper's, everywhere)
            laws = [c.describe() for c in base.controllers()]
            record["controllers"] = dict(zip(base.ids, laws, strict=True))
        line = json.dumps(record) + "\n"
        if args.json == "-":
            sys.stdout.write(line)
        else:
            with open(args.json, "a") as fh:
                fh.write(line)
    return 0


def _one(parse: Callable[[str], tuple]) -> Callable[[str], tuple]:
    def one(text: str) -> tuple:
        values = parse(text)
        if len(values) != 1:
            raise argparse.ArgumentTypeError(f"expected one value, got {text!r}")
        return values

    return one


def knob_table() -> str:
    """The knobs, one line each (the --help epilog)."""
    lines = ["knobs (--over): name, section, unit, harsher, default bracket"]
    for k in KNOBS.values():
        rng = "0..--max-delay ticks of H" if k.integer else f"[{k.low:g}, {k.high:g}] {k.scale}"
        lines.append(f"  {k.name:17s} {k.section:5s} {k.unit:15s} {k.harsher:8s} {rng}")
    return "\n".join(lines)


def register(sub) -> None:
    """Add the `margin` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "margin",
        help="margin: the harshest delay (whole ticks), loss or plant setting a run tolerates,"
        " by bisection",
        description="Find the harshest value of one setting (--over: the delay on every link in"
        " whole ticks of H by default; a loss or plant setting) for which the run converges with"
        " no contact, the others fixed, by bisection over full in-process runs on all cores;"
        " print it with the first failing value's ending.",
        epilog=knob_table() + "\nA plant knob sets the [plant] key for every component and"
        "\nevery robot without its own [[plant.robots]] value.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", help="a built-in name (see `trailerflock scenarios`) or a TOML path")
    p.add_argument(
        "--peer-model", required=True, choices=PEER_MODELS, help="the agents' peer model"
    )
    p.add_argument(
        "--over",
        default="delay",
        metavar="KNOB",
        help="the setting to bisect over (default delay; the knobs are listed below)",
    )
    p.add_argument(
        "--low", type=float, help="continuous knobs: the bracket's low end (default per knob)"
    )
    p.add_argument(
        "--high", type=float, help="continuous knobs: the bracket's high end (default per knob)"
    )
    p.add_argument(
        "--tol",
        type=float,
        help="continuous knobs: stop when the last success and the first failure are this close"
        " (absolute, in the knob's unit; default 1e-3 of the bracket)",
    )
    p.add_argument(
        "--scale",
        choices=(LINEAR, GEOMETRIC),
        help="continuous knobs: bisect at arithmetic or geometric midpoints (geometric needs"
        " --low > 0; default per knob)",
    )
    p.add_argument(
        "--harsher",
        choices=(LARGER, SMALLER),
        help="continuous knobs: which way the knob is harsher (default per knob: smaller for"
        " saturation, larger for the others; e.g. smaller for a negative gain_error bracket)",
    )
    p.add_argument("--delay", type=float, help="fixed delay on every link, seconds (default 0)")
    p.add_argument("--drop", type=float, help="fixed loss probability on every link (default 0)")
    p.add_argument("--jitter", type=float, help="fixed extra random delay, seconds (default 0)")
    p.add_argument(
        "--burst",
        type=_one(sweep.burst_list),
        default=((),),
        metavar="TO_BAD:TO_GOOD",
        help="Gilbert-Elliott burst loss on every link (default none)",
    )
    p.add_argument(
        "--range",
        type=_one(sweep.range_list),
        default=(math.inf,),
        metavar="M",
        help="link range in m (default unlimited)",
    )
    p.add_argument("--seed", type=int, default=0,
                   help="seed of every draw: loss, jitter, disturbance, pose noise")  # fmt: skip
    p.add_argument(
        "--max-delay",
        type=int,
        metavar="TICKS",
        help=f"--over delay/jitter: largest value tried ({DEFAULT_MAX_DELAY})",
    )
    p.add_argument("--t-max", type=float, help="end time of every run (default: the scenario's)")
    p.add_argument(
        "--accept-t-max",
        action="store_true",
        help="count reaching t_max without a failure as success (for a shortened --t-max)",
    )
    p.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: all cores)")
    p.add_argument(
        "--cluster",
        metavar="ADDR",
        help="run on a Dask cluster (tcp://HOST:8786 or a scheduler file): one probe per worker"
        " thread and round",
    )
    p.add_argument(
        "--json",
        metavar="FILE",
        help="also append the result as one JSON line to FILE ('-': print it after the text)",
    )
    add_plant_arguments(p)
    add_controller_arguments(p)
    p.set_defaults(func=cmd_margin)
