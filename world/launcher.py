"""`trailerflock run`: the in-process run, or world + agents + recorder as child processes."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..agents.stepping import warm_up
from . import inprocess
from .trajectory import write_run


def run_inprocess(args: argparse.Namespace, scenario, out: Path) -> dict:
    observers = []
    result = inprocess.run(scenario, observers=observers, progress=not args.quiet)
    write_run(out, result.arrays, result.summary, scenario)
    return result.summary


def run_command(args: argparse.Namespace) -> int:
    from .cli import default_out, load_scenario

    scenario = load_scenario(args)
    out = args.out or default_out(scenario.name)
    warm_up()
    summary = run_inprocess(args, scenario, out)
    print(
        f"{summary['outcome']} at t = {summary['t_end']:.1f} after {summary['ticks']} ticks"
        f" ({summary['wall_s']:.1f} s); formation error {summary['formation_error']:.3f};"
        f" min clearance robot {summary['min_clearance_robot']:.4f},"
        f" obstacle {summary['min_clearance_obstacle']:.4f}"
    )
    print(f"wrote {out}/ (trajectory.npz, summary.json, scenario.toml)")
    if summary["outcome"] == "contact":
        print("contact: " + json.dumps(summary.get("contact", {})), file=sys.stderr)
    return 0 if summary["outcome"] == "converged" else 1
