"""The tests by tier with their times, to re-balance the tiers (docs/testing.md).

Usage:
    python -m pytest --tier-times times.json [-m EXPR]   # any selection; CI's is everything
    python tests/tiers.py times.json [--slow 1] [--top 15]

Prints, per tier (the markers tests/conftest.py gives; "quick" is a test with none of them),
the number of tests and their seconds; then the slowest tests of the quick tier, and every test
whose time disagrees with its `slow` mark (at least --slow seconds and not slow, or slow and
under it), which is what to move in conftest.py's SLOW.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

TIERS = ("slow", "distributed", "network", "notebook", "viewer", "cluster")


def table(times: dict[str, dict], slow: float, top: int) -> str:
    lines = [f"{'tier':<12} {'tests':>6} {'seconds':>9}"]
    groups: dict[str, list[float]] = {tier: [] for tier in (*TIERS, "quick")}
    for row in times.values():
        for tier in row["tiers"] or ["quick"]:
            groups[tier].append(row["s"])
    for tier, secs in groups.items():
        lines.append(f"{tier:<12} {len(secs):>6} {sum(secs):>9.1f}")
    total = sum(row["s"] for row in times.values())
    lines.append(f"{'all':<12} {len(times):>6} {total:>9.1f}")
    quick = sorted(((row["s"], nid) for nid, row in times.items() if not row["tiers"]),
                   reverse=True)[:top]  # fmt: skip
    lines += ["", f"slowest of the quick tier (top {top}):"]
    lines += [f"{s:8.2f}  {nid}" for s, nid in quick]
    move = [(row["s"], nid, "slow" in row["tiers"]) for nid, row in times.items()
            if (row["s"] >= slow) != ("slow" in row["tiers"])]  # fmt: skip
    lines += ["", f"to move in tests/conftest.py SLOW (the line between them: {slow:g} s):"]
    lines += [f"{s:8.2f}  {'drop' if marked else 'add '}  {nid}" for s, nid, marked in sorted(move)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python tests/tiers.py", description=__doc__.split("\n")[0])
    ap.add_argument("times", type=Path, help="the JSON of `pytest --tier-times FILE`")
    ap.add_argument("--slow", type=float, default=1.0, help="seconds from which a test is slow")
    ap.add_argument("--top", type=int, default=15, help="how many quick tests to list")
    args = ap.parse_args(argv)
    try:
        times = json.loads(args.times.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        print(f"tiers: cannot read {args.times}: {exc}", file=sys.stderr)
        return 2
    print(table(times, args.slow, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
