"""`trailerflock generate FAMILY`: write random scenarios of a family (scenario/generate.py) as
TOML files, or print one; `trailerflock generate --list` prints the families and their knobs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..scenario import to_toml
from ..scenario.generate import FAMILIES, GeneratorError, describe_families, generate


def _knobs(args: argparse.Namespace) -> dict[str, str]:
    """--robots and every --set KNOB=VALUE, as text (the family converts and checks them)."""
    knobs: dict[str, str] = {}
    for item in args.set or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise GeneratorError(f"--set takes KNOB=VALUE, got {item!r}")
        knobs[key.strip()] = value.strip()
    if args.robots is not None:
        knobs["robots"] = str(args.robots)
    return knobs


def cmd_generate(args: argparse.Namespace) -> int:
    if args.list or args.family == "list":
        print(describe_families())
        return 0
    if args.family is None:
        raise GeneratorError(f"name a family ({', '.join(FAMILIES)}) or use --list")
    if args.n < 1:
        raise GeneratorError(f"--n must be at least 1, got {args.n}")
    scenarios = generate(args.family, args.n, args.seed, **_knobs(args))
    if args.out is None:
        if args.n != 1:
            raise GeneratorError("--out DIR is needed for more than one scenario (--n 1 prints it)")
        sys.stdout.write(to_toml(scenarios[0]))
        return 0
    if args.out.exists() and not args.out.is_dir():
        raise GeneratorError(f"--out {args.out} is a file, not a folder")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GeneratorError(f"--out {args.out} cannot be made: {exc.strerror}") from None
    texts = [(args.out / f"{sc.name}.toml", to_toml(sc)) for sc in scenarios]
    for path, text in texts:  # refuse before writing anything
        if path.is_dir() or (path.exists() and path.read_bytes() != text.encode()):
            raise GeneratorError(f"{path} exists with other content; not overwritten")
    for path, text in texts:
        if not path.exists():  # else: the same bytes are there already
            path.write_text(text)
        print(path)
    return 0


def register(sub) -> None:
    """Add the `generate` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "generate",
        help="random scenarios of a family (discs, shapes, paper) as TOML files",
        description="Generate scenario number 0..N-1 of a family for a seed; each is valid by"
        " construction and the same (family, knobs, seed, index) gives the same TOML bytes."
        " `trailerflock generate --list` prints the families and their knobs.",
    )
    p.add_argument("family", nargs="?", help=f"one of {', '.join(FAMILIES)} (or `list`)")
    p.add_argument("--n", type=int, default=8, help="how many scenarios (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of the family's draws (default 0)")
    p.add_argument("--out", type=Path, metavar="DIR", help="write DIR/NAME.toml per scenario")
    p.add_argument("--robots", type=int, help="number of robots (knob robots)")
    p.add_argument(
        "--set", action="append", metavar="KNOB=VALUE", help="set a knob (repeatable; see --list)"
    )
    p.add_argument("--list", action="store_true", help="list the families and their knobs")
    p.set_defaults(func=cmd_generate)
