"""The tables of docs/findings.md, "Studies at scale", from a study folder.

Usage: python studies/study_findings.py docs/findings/study

Prints markdown: the per-cell failure rates with their Wilson 95 % intervals and the median time
to converge; the failure kinds; the scenarios on which the peer models disagree (paired: the
same disc field under two models); where the failures happen; and the cost per run (runs per
second per worker, from the table's wall times).
"""

from __future__ import annotations

import argparse
import collections
import math
import statistics
from pathlib import Path

import pyarrow.parquet as pq

from trailerflock.experiment.study import wilson
from trailerflock.world.rules import FAILURES

MODELS = ("hold", "predict", "compensate")


def cell_rows(rows: list[dict], plant: str, model: str, delay: float | None = None) -> list[dict]:
    """The rows of one plant and peer model (and delay, unless None)."""
    return [r for r in rows if r.get("plant", "ideal") == plant and r["peer_model"] == model
            and (delay is None or r["delay"] == delay)]  # fmt: skip


def mcnemar(b: int, c: int) -> float:
    """The exact (binomial) McNemar p-value, two-sided, of b against c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2**n
    return min(1.0, 2 * tail)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    args = ap.parse_args()
    rows = pq.read_table(args.folder / "study.parquet").to_pylist()
    plants = list(dict.fromkeys(r.get("plant", "ideal") for r in rows))
    delays = sorted({r["delay"] for r in rows})
    H = 0.1
    print(f"{len(rows)} runs, {len({r['scenario'] for r in rows})} scenarios\n")
    heads = [f"delay {round(d / H)} tick{'s' if round(d / H) != 1 else ''}" for d in delays]
    print("| plant | peer model | " + " | ".join(heads) + " |")
    print("|---|---|" + "---|" * len(delays))
    for plant in plants:
        for m in MODELS:
            cells = []
            for d in delays:
                at = cell_rows(rows, plant, m, d)
                k, n = sum(r["failed"] for r in at), len(at)
                lo, hi = wilson(k, n)
                conv = [r["t_converge"] for r in at if r["outcome"] == "converged"]
                med = statistics.median(conv) if conv else float("nan")
                cells.append(f"{k}/{n} = {k / n:.3f} [{lo:.3f}, {hi:.3f}]; {med:.0f} s")
            print(f"| {plant} | {m} | " + " | ".join(cells) + " |")
    print("\n(failures / runs = rate [Wilson 95 %]; median time to converge of the converged)\n")

    print("Failure kinds and who touched:\n")
    for plant in plants:
        for m in MODELS:
            for d in delays:
                at = [r for r in cell_rows(rows, plant, m, d) if r["failed"]]
                if not at:
                    continue
                kinds = collections.Counter(r["outcome"] for r in at)
                pairs = collections.Counter(
                    "obstacle" if r["contact_obstacle"] is not None else
                    (r["contact_constraint"] or "robot-robot") for r in at)  # fmt: skip
                t = [r["t_contact"] for r in at if r["t_contact"] is not None]
                print(f"- {plant}, {m}, {round(d / H)} ticks: {dict(kinds)}; {dict(pairs)};"
                      f" t = {min(t):.1f}..{max(t):.1f} s (median {statistics.median(t):.1f})")
    print()

    print("Paired (same scenario): failures of one model where another survives:\n")
    by = {(r.get("plant", "ideal"), r["peer_model"], r["delay"], r["scenario"]): r for r in rows}
    scenarios = sorted({r["scenario"] for r in rows})
    for plant in plants:
        for d in delays:
            for a in MODELS:
                for b in MODELS:
                    if a >= b:
                        continue
                    both = [s for s in scenarios if (plant, a, d, s) in by
                            and (plant, b, d, s) in by]  # fmt: skip
                    only_a = [s for s in both if by[(plant, a, d, s)]["failed"]
                              and not by[(plant, b, d, s)]["failed"]]  # fmt: skip
                    only_b = [s for s in both if by[(plant, b, d, s)]["failed"]
                              and not by[(plant, a, d, s)]["failed"]]  # fmt: skip
                    if only_a or only_b:
                        p = mcnemar(len(only_a), len(only_b))
                        print(f"- {plant}, {round(d / H)} ticks: {a} alone fails on"
                              f" {len(only_a)}, {b} alone on {len(only_b)}"
                              f" (exact McNemar p = {p:.2g}; e.g. {(only_a or only_b)[0]})")
    print()

    print("Examples (first failing scenario of each cell):\n")
    for plant in plants:
        for m in MODELS:
            for d in delays:
                at = [r for r in cell_rows(rows, plant, m, d) if r["failed"]]
                if at:
                    r = at[0]
                    x, y = r["contact_x"], r["contact_y"]
                    where = f"({x:.1f}, {y:.1f})" if x is not None else ""
                    print(f"- {plant}, {m}, {round(d / H)} ticks: {r['scenario']}:"
                          f" {r['outcome']} {r['contact_robots']} {r['contact_bodies']} at"
                          f" t = {r['t_contact']:.1f} {where}, near disc(s)"
                          f" {r['contact_near_obstacles'] or '-'}")
    print()

    print("How close the runs that did not fail came (min over the run of the robot-robot"
          " clearance):\n")
    for plant in plants:
        ok = [r["min_clearance_robot"] for r in rows if r.get("plant", "ideal") == plant
              and not r["failed"]]  # fmt: skip
        below = {c: sum(v < c for v in ok) for c in (1e-3, 1e-2, 0.1)}
        print(f"- {plant}: {len(ok)} runs; below 1 mm {below[1e-3]}, below 1 cm {below[1e-2]},"
              f" below 10 cm {below[0.1]}; median {statistics.median(ok):.4f} m")
    ever = {r["scenario"] for r in rows if r["failed"]}
    print(f"\nScenarios with at least one failing run: {len(ever)} of {len(scenarios)}")
    for plant in plants:
        ev = {r["scenario"] for r in rows if r["failed"] and r.get("plant", "ideal") == plant}
        print(f"- {plant}: {len(ev)}")
    print()

    wall = sum(r["wall_s"] for r in rows)
    print(f"Cost: {len(rows)} runs, {wall:.0f} s of worker time in all, {len(rows) / wall:.3f}"
          f" runs/s per worker ({sum(r['ticks'] for r in rows) / wall:,.0f} ticks/s)")
    for plant in plants:
        for m in MODELS:
            at = cell_rows(rows, plant, m)
            w = sum(r["wall_s"] for r in at)
            print(f"- {plant}, {m}: {len(at) / w:.3f} runs/s per worker, median wall"
                  f" {statistics.median(r['wall_s'] for r in at):.2f} s")
    fails = [r for r in rows if r["failed"]]
    print(f"\n{len(fails)} failures of {len(rows)} runs ({', '.join(sorted(FAILURES))})")


if __name__ == "__main__":
    main()
