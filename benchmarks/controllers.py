"""Benchmark: what the controller interface costs (docs/controllers.md).

Usage: python benchmarks/controllers.py [SCENARIO] [--ticks 3000] [--rounds 3]

Times, in one run and best of --rounds, the in-process run of SCENARIO over --ticks ticks:
- the paper's law as it always ran (the baseline), on the fast path and on the agents' path
  (`fast=False`), against the same law named through the interface (`[controller] law = "lbcs"`
  for every robot, and an `LbCS()` object per robot through `tf.run`'s resolution): ratio
  target 1.00 (the compiled path is untouched);
- one robot under a sampled-data Python law (one call per RK4 step) under hold and predict, and
  every robot under it, against the agents' path baseline;
- every robot under the built-in `apf` law, if it is installed;
- the cost of one evaluation through the interface (Knowledge built, law called, output checked).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents.controllers import ControllerSpec, LbCS, build
from trailerflock.agents.stepping import Stepper
from trailerflock.experiment import inprocess
from trailerflock.experiment.api import with_laws


@dataclass
class Match:
    """Match the leader's speed as seen; damp the turn rates (a cheap pure-Python law)."""

    k: float = 0.5

    def sigma(self, kn):
        s = kn.flock[kn.me]
        return [-self.k * (s[4] - kn.flock[0, 4]), -self.k * s[5], -self.k * (s[6] + s[3] - s[2])]


def timed(sc: S.Scenario, rounds: int, **kw) -> tuple[float, str]:
    """The best wall time of `rounds` runs (s per tick) and the ending's outcome."""
    best, outcome = float("inf"), ""
    for _ in range(rounds):
        t0 = time.perf_counter()
        res = inprocess.run(sc, **kw)
        best = min(best, (time.perf_counter() - t0) / max(len(res.arrays["t"]) - 1, 1))
        outcome = res.ending.outcome
    return best, outcome


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="arrowhead")
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    base = S.load(args.scenario)
    base = base.with_time(t_max=args.ticks * base.H)
    named = base.with_controllers({"*": ControllerSpec("lbcs")})
    objects, _ = with_laws(base, {r: LbCS() for r in base.ids}, True)
    assert named.all_lbcs and objects.all_lbcs
    here = Match.__module__
    print(f"{args.scenario}, {args.ticks} ticks, best of {args.rounds}")

    fast = timed(base, args.rounds)
    agents = timed(base, args.rounds, fast=False, shortcut=False)
    hold = base.with_comm(peer_model="hold")
    agents_hold = timed(hold, args.rounds, fast=False)
    rows = [
        ("LbCS, fast path (baseline)", fast, fast),
        ("LbCS named [controller] lbcs, fast path", timed(named, args.rounds), fast),
        ("LbCS() objects via tf.run, fast path", timed(objects, args.rounds), fast),
        ("LbCS, agents' path, predict (baseline)", agents, agents),
        ("LbCS named, agents' path, predict", timed(named, args.rounds, fast=False,
                                                    shortcut=False), agents),  # fmt: skip
        ("LbCS, agents' path, hold (baseline)", agents_hold, agents_hold),
    ]
    named_hold = named.with_comm(peer_model="hold")
    rows.append(("LbCS named, agents' path, hold", timed(named_hold, args.rounds, fast=False),
                 agents_hold))  # fmt: skip
    law = {"A3" if "A3" in base.ids else base.ids[-1]: Match()}
    for label, sc, ref in (
        ("one robot Python law, hold", with_laws(hold, law, False)[0], agents_hold),
        ("one robot Python law, predict", with_laws(base, law, False)[0], agents),
        ("every robot Python law, hold", with_laws(hold, {"*": Match()}, False)[0], agents_hold),
        ("every robot Python law, predict", with_laws(base, {"*": Match()}, False)[0], agents),
    ):
        rows.append((label, timed(sc, args.rounds), ref))
    try:
        build(ControllerSpec("apf"))
        for pm, ref in (("hold", agents_hold), ("predict", agents)):
            sc = base.with_controllers({"*": ControllerSpec("apf")}).with_comm(peer_model=pm)
            rows.append((f"every robot apf, {pm}", timed(sc, args.rounds), ref))
    except Exception as exc:  # noqa: BLE001 - the second law may not be installed
        print(f"(apf skipped: {exc})")
    print(f"{'case':42s} {'us/tick':>9s} {'ticks/s':>9s} {'ratio':>6s}  ending")
    for label, (secs, outcome), (ref, _) in rows:
        print(f"{label:42s} {secs * 1e6:9.1f} {1 / secs:9.0f} {secs / ref:6.2f}  {outcome}")

    p = base.flock_params()
    st = Stepper(p, base.dt, base.substeps, laws=[(Match(), f"{here}:Match")] * base.n,
                 ids=tuple(base.ids))  # fmt: skip
    flock, moving, ages = base.start_state(), np.ones(base.n, bool), np.zeros(base.n, np.int64)
    reps = 2000
    t0 = time.perf_counter()
    for _ in range(reps):
        st.held(flock, moving, 0, ages)
    per = (time.perf_counter() - t0) / reps / base.n
    print(f"one evaluation through the interface (Knowledge, call, check): {per * 1e6:.1f} us")


if __name__ == "__main__":
    main()
