"""Write the fully resolved scenario.toml that every host of a multi-host run must share.

    python deploy/resolve_scenario.py arrowhead --t-max 60 --delay 0.2 > scenario.toml

Takes a built-in name or a TOML path and the same overrides as ``trailerflock run`` (--t-max,
--dt, --H, --peer-model, --delay, --jitter, --drop, --seed, and the plant flags --plant,
--lag, --gain-error, ...); prints the TOML and, on stderr, its sha256 so hosts can check they
hold the same file.
"""

from __future__ import annotations

import argparse
import hashlib
import sys

from trailerflock.experiment import cli
from trailerflock.scenario import ScenarioError, to_toml


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="resolve_scenario", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="a built-in name or a TOML path")
    cli.add_scenario_arguments(ap)
    args = ap.parse_args(argv)
    try:
        text = to_toml(cli.scenario_from_args(args))
    except ScenarioError as exc:
        print(f"resolve_scenario: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    print(f"sha256 {hashlib.sha256(text.encode()).hexdigest()}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
