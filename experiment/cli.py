"""The `trailerflock` command: run, scenarios, plot, sweep, and the process roles (world, agent,
record, router) that the launcher starts."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..protocol import session
from ..scenario import ScenarioError


def _add_scenario_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("--t-max", type=float, help="end time (default: the scenario's)")
    p.add_argument("--dt", type=float, help="RK4 step (default: the scenario's, 0.02)")
    p.add_argument("--H", type=float, help="communication period (default: the scenario's, 0.1)")
    p.add_argument("--peer-model", choices=("predict", "hold"), help="how agents model peers")
    p.add_argument("--delay", type=float, help="delay on every link, seconds (rounded to ticks)")
    p.add_argument("--jitter", type=float, help="extra random delay up to this many seconds")
    p.add_argument("--drop", type=float, help="probability that a message on a link is lost")
    p.add_argument("--seed", type=int, help="seed of the delay/loss draws")
    p.add_argument(
        "--strict-delay", action="store_true", help="refuse a delay that is not a multiple of H"
    )


def load_scenario(args: argparse.Namespace):
    """The scenario named on the command line with the command line's overrides applied."""
    from ..scenario import load

    sc = load(args.scenario)
    sc = sc.with_overrides(
        t_max=args.t_max,
        dt=args.dt,
        H=args.H,
        peer_model=args.peer_model,
        delay=args.delay,
        jitter=args.jitter,
        drop=args.drop,
        seed=args.seed,
    )
    sc.comm_model(strict=args.strict_delay)
    return sc


def default_out(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_scenarios(args: argparse.Namespace) -> int:
    from ..scenario import builtin_names, load

    for name in builtin_names():
        sc = load(name)
        print(f"{name:16s} {sc.n} robots, {len(sc.obstacles)} obstacles  {sc.description}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from . import launcher

    return launcher.run_command(args)


def cmd_plot(args: argparse.Namespace) -> int:
    from .plots import plot_run

    for path in plot_run(Path(args.dir)):
        print(path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="trailerflock",
        description="A flock of steerable 1-trailer robots under the Lyapunov-based control"
        " scheme, one OS process per robot over Eclipse Zenoh.",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run a scenario (distributed by default)")
    p.add_argument("scenario", help="a built-in name (see `trailerflock scenarios`) or a TOML path")
    p.add_argument("--inprocess", action="store_true", help="one process, no Zenoh (reference)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/NAME-TIMESTAMP)")
    _add_scenario_overrides(p)
    p.add_argument("--plots", action="store_true", help="write the PNG figures at the end")
    p.add_argument("--no-record", action="store_true", help="skip the Rerun recording")
    p.add_argument("--connect-viewer", metavar="URL", help="stream live to a Rerun viewer")
    p.add_argument("--serve-web", action="store_true", help="serve the Rerun web viewer")
    p.add_argument("--spawn", action="store_true", help="open a native Rerun viewer")
    p.add_argument(
        "--realtime",
        type=float,
        metavar="RATE",
        help="free-running: ticks paced at RATE x wall-clock time",
    )
    p.add_argument(
        "--agent-timeout",
        type=float,
        default=10.0,
        help="seconds an agent may take for one tick (default 10)",
    )
    session.add_wire_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("plot", help="write the paper's figures (PNG) for a finished run")
    p.add_argument("dir", help="a run's output folder (holding trajectory.npz)")
    p.set_defaults(func=cmd_plot)

    from . import sweep

    sweep.register(sub)

    from ..agents import node as agent_process
    from ..recorder import node as record
    from ..world import node as world_process
    from ..world import router

    roles = (
        ("world", "the world process (started by `run`)", world_process),
        (
            "agent",
            "one robot's agent process (started by `run`, or by hand on another host)",
            agent_process,
        ),
        ("record", "the recorder process (started by `run`)", record),
        ("router", "a Zenoh router for multi-host runs", router),
    )
    for name, help_text, module in roles:
        p = sub.add_parser(name, help=help_text)
        module.add_arguments(p)
        p.set_defaults(func=module.serve)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        print(f"trailerflock: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
