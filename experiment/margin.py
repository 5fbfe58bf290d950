"""`trailerflock margin`: the delay margin, the largest delay a formation tolerates.

    trailerflock margin arrowhead --peer-model compensate [--drop 0.1] [--jitter 0]
        [--burst TO_BAD:TO_GOOD] [--range R] [--seed 0] [--max-delay 20] [--t-max T]
        [--accept-t-max] [--jobs N]

The margin is the largest delay D, in whole ticks of H on every link, for which the run ends
`converged` (with `--accept-t-max`, also `t_max`: no failure up to t_max), found by a k-ary
bisection over full in-process runs: each round runs `jobs` delays of the open interval at once,
on all cores. It assumes failure is monotone in the delay (a delay that fails above one that
succeeds is reported as `non_monotone`). Prints the margin and the first failing delay's ending:
which robots and bodies, which bound, when and where.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from ..scenario import PEER_MODELS, Scenario, ScenarioError
from . import sweep
from .plantflags import add_plant_arguments, plant_from_args
from .sweep import Done, Setting


class MarginError(ScenarioError):
    """Invalid margin arguments."""


@dataclass(frozen=True)
class Margin:
    """The result of a margin search.

    margin: the largest delay in ticks that succeeded (-1: even delay 0 fails); capped: every
    delay up to max_delay succeeded, so the margin is at least max_delay. first_fail: the
    smallest failing delay found (None when capped) and `failure` its CSV row (sweep.COLUMNS).
    runs: (delay in ticks, outcome) of every run made, by delay.
    """

    scenario: str
    peer_model: str
    H: float
    margin: int
    capped: bool
    first_fail: int | None
    failure: dict | None
    runs: tuple[tuple[int, str], ...]
    non_monotone: tuple[int, ...] = ()
    wall_s: float = 0.0
    settings: dict = field(default_factory=dict)

    @property
    def margin_s(self) -> float:
        return max(self.margin, 0) * self.H

    def describe(self) -> str:
        """The result in a few lines (what the command prints)."""
        link = ", ".join(f"{k} {v}" for k, v in self.settings.items() if v not in ("", None))
        head = f"{self.scenario}, {self.peer_model}" + (f" ({link})" if link else "")
        if self.capped:
            lines = [f"{head}: margin >= {self.margin} ticks ({self.margin_s:g} s), every delay"
                     f" tried succeeded"]  # fmt: skip
        elif self.margin < 0:
            lines = [f"{head}: no margin: fails at delay 0"]
        else:
            lines = [f"{head}: margin {self.margin} ticks ({self.margin_s:g} s)"]
        if self.failure is not None:
            f = self.failure
            who = f["contact_robots"] or "?"
            if f["contact_bodies"]:
                who += f" ({f['contact_bodies']})"
            what = f["contact_constraint"] or (
                f"obstacle {f['contact_obstacle']}" if f["contact_obstacle"] not in (None, "")
                else "")  # fmt: skip
            where = ""
            if f["contact_x"] is not None:
                where = f" at ({f['contact_x']:.2f}, {f['contact_y']:.2f})"
                if f["contact_near_obstacles"]:
                    where += f" near obstacle(s) {f['contact_near_obstacles']}"
            lines.append(
                f"first failure at {self.first_fail} ticks ({self.first_fail * self.H:g} s):"
                f" {f['outcome']} of {who}{' ' + what if what else ''}, t = {f['t_contact']:.2f}"
                f"{where}, seen by {f['contact_detected_by']}"
            )
            lines.append(f"  {f['contact_reason']}")
        if self.non_monotone:
            odd = list(self.non_monotone)
            lines.append(f"not monotone: delays {odd} succeeded above a failure")
        tried = " ".join(f"{d}:{o}" for d, o in self.runs)
        lines.append(f"runs (ticks:outcome): {tried}; wall {self.wall_s:.1f} s")
        return "\n".join(lines)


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
    run: Callable[[Sequence[int]], dict[int, Done]],
    max_delay: int,
    k: int,
    accept_t_max: bool,
) -> tuple[int, int | None, dict[int, Done], list[int]]:
    """k-ary bisection for the largest succeeding delay in 0..max_delay.

    `run(delays)` runs each delay (in ticks) and returns its Done. Returns (margin, first failing
    delay or None, every Done by delay, delays that succeeded above a failure)."""
    lo, hi = -1, max_delay + 1  # lo: largest known success, hi: smallest known failure
    done: dict[int, Done] = {}
    while todo := probes(lo, hi, k):
        done.update(run(todo))
        fails = [d for d in todo if not ok(done[d].row["outcome"], accept_t_max)]
        if fails:
            hi = min(fails)
        lo = max([lo] + [d for d in todo if d < hi and ok(done[d].row["outcome"], accept_t_max)])
    odd = sorted(d for d, x in done.items() if d > hi and ok(x.row["outcome"], accept_t_max))
    return lo, (hi if hi <= max_delay else None), done, odd


def margin(
    base: Scenario,
    peer_model: str,
    *,
    drop: float = 0.0,
    jitter: float = 0.0,
    burst: tuple[float, ...] = (),
    range_m: float = math.inf,
    seed: int = 0,
    max_delay: int = 20,
    accept_t_max: bool = False,
    jobs: int | None = None,
) -> Margin:
    """The delay margin of `base` under `peer_model` and these link settings (module doc)."""
    if max_delay < 0:
        raise MarginError(f"--max-delay must not be negative, got {max_delay}")
    if peer_model not in PEER_MODELS:
        known = ", ".join(PEER_MODELS)
        raise MarginError(f"unknown peer model {peer_model!r}; choose from {known}")
    sweep.check_ranges([0.0], [jitter], [drop])
    jobs = jobs or os.cpu_count() or 1

    def setting(d: int) -> Setting:
        return Setting(peer_model, d * base.H, jitter, drop, tuple(burst), range_m, seed)

    sweep.validate(base, [setting(0), setting(max_delay)], strict=False)
    t0 = time.perf_counter()
    with _Runner(base, jobs) as runner:
        lo, hi, done, odd = search(lambda ds: runner(ds, setting), max_delay, jobs, accept_t_max)
    st = setting(0)
    return Margin(
        scenario=base.name,
        peer_model=peer_model,
        H=base.H,
        margin=lo,
        capped=hi is None,
        first_fail=hi,
        failure=done[hi].row if hi is not None else None,
        runs=tuple((d, done[d].row["outcome"]) for d in sorted(done)),
        non_monotone=tuple(odd),
        wall_s=time.perf_counter() - t0,
        settings={
            "drop": st.drop or "",
            "jitter": st.jitter or "",
            "burst": sweep.burst_text(st.burst),
            "range": "" if math.isinf(st.range) else st.range,
        },
    )


class _Runner:
    """Runs settings in-process: in a pool of `jobs` spawned workers, or here for one job."""

    def __init__(self, base: Scenario, jobs: int):
        self.base, self.jobs = base, jobs
        self.pool: cf.ProcessPoolExecutor | None = None

    def __enter__(self) -> _Runner:
        if self.jobs > 1:
            ctx = multiprocessing.get_context("spawn")
            self.pool = cf.ProcessPoolExecutor(
                self.jobs, mp_context=ctx, initializer=sweep._warm_up
            )
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=exc[0] is None, cancel_futures=True)

    def __call__(self, delays: Sequence[int], setting: Callable[[int], Setting]) -> dict[int, Done]:
        if self.pool is None or len(delays) == 1:
            return {d: sweep.run_inprocess(self.base, setting(d)) for d in delays}
        futures = {d: self.pool.submit(sweep.run_inprocess, self.base, setting(d)) for d in delays}
        return {d: f.result() for d, f in futures.items()}


def cmd_margin(args: argparse.Namespace) -> int:
    from ..scenario import load

    try:
        if args.jobs is not None and args.jobs < 1:
            raise MarginError(f"--jobs must be at least 1, got {args.jobs}")
        base = load(args.scenario)
        if args.t_max is not None:
            if args.t_max <= 0:
                raise MarginError(f"--t-max must be positive, got {args.t_max!r}")
            base = base.with_overrides(t_max=args.t_max)
        base = plant_from_args(base, args)
        (burst,) = args.burst
        (range_m,) = args.range
        result = margin(
            base,
            args.peer_model,
            drop=args.drop,
            jitter=args.jitter,
            burst=burst,
            range_m=range_m,
            seed=args.seed,
            max_delay=args.max_delay,
            accept_t_max=args.accept_t_max,
            jobs=args.jobs,
        )
    except ScenarioError as exc:
        print(f"trailerflock margin: error: {exc}", file=sys.stderr)
        return 2
    print(result.describe())
    return 0


def _one(parse: Callable[[str], tuple]) -> Callable[[str], tuple]:
    def one(text: str) -> tuple:
        values = parse(text)
        if len(values) != 1:
            raise argparse.ArgumentTypeError(f"expected one value, got {text!r}")
        return values

    return one


def register(sub) -> None:
    """Add the `margin` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "margin",
        help="delay margin: the largest delay (whole ticks) a run tolerates, by bisection",
        description="Find the largest delay on every link, in whole ticks of H, for which the"
        " run converges with no contact, by bisection over full in-process runs on all cores;"
        " print it with the first failing delay's ending.",
    )
    p.add_argument("scenario", help="a built-in name (see `trailerflock scenarios`) or a TOML path")
    p.add_argument(
        "--peer-model", required=True, choices=PEER_MODELS, help="the agents' peer model"
    )
    p.add_argument("--drop", type=float, default=0.0, help="loss probability on every link")
    p.add_argument("--jitter", type=float, default=0.0, help="extra random delay, seconds")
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
    p.add_argument("--seed", type=int, default=0, help="seed of the loss and jitter draws")
    p.add_argument(
        "--max-delay", type=int, default=20, metavar="TICKS", help="largest delay tried (20)"
    )
    p.add_argument("--t-max", type=float, help="end time of every run (default: the scenario's)")
    p.add_argument(
        "--accept-t-max",
        action="store_true",
        help="count reaching t_max without a failure as success (for a shortened --t-max)",
    )
    p.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: all cores)")
    add_plant_arguments(p)
    p.set_defaults(func=cmd_margin)
