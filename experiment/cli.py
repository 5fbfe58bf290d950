"""The `trailerflock` command: run, scenarios, plot, sweep, and the process roles (world, agent,
record, router) that the launcher starts.

`run`, `scenarios` and `plot` are a thin layer over the Python API (experiment/api.py):
arguments -> scenario copies and RunOptions -> API call -> printed lines. Bad input of any kind
(an `InputError`) is one `trailerflock: error:` line and exit status 2."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..protocol import session
from ..scenario import PEER_MODELS, InputError, Scenario
from .lawflags import add_controller_arguments, controllers_from_args
from .options import DEFAULT_AGENT_TIMEOUT, RunOptions
from .plantflags import add_plant_arguments, plant_from_args

if TYPE_CHECKING:
    from .api import Result

EXTERNAL_TIMEOUT = 60.0  # s: the default --agent-timeout with --external (a program by hand)


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The scenario overrides of `trailerflock run` (also used by deploy/resolve_scenario.py):
    run and comm settings, and the plant flags (experiment/plantflags.py)."""
    p.add_argument("--t-max", type=float, help="end time (default: the scenario's)")
    p.add_argument("--dt", type=float, help="RK4 step (default: the scenario's, 0.02)")
    p.add_argument("--H", type=float, help="communication period (default: the scenario's, 0.1)")
    p.add_argument("--peer-model", choices=PEER_MODELS, help="how agents model peers")
    p.add_argument("--delay", type=float, help="delay on every link, seconds (rounded to ticks)")
    p.add_argument("--jitter", type=float, help="extra random delay up to this many seconds")
    p.add_argument("--drop", type=float, help="probability that a message on a link is lost")
    p.add_argument("--seed", type=int, help="seed of the delay/loss draws")
    p.add_argument(
        "--strict-delay", action="store_true", help="refuse a delay that is not a multiple of H"
    )
    add_plant_arguments(p)
    add_controller_arguments(p)


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario named on the command line with its overrides applied, validated like TOML
    (with --strict-delay: every delay a whole multiple of H)."""
    from ..scenario import load

    sc = load(args.scenario)
    sc = sc.with_time(t_max=args.t_max, dt=args.dt, H=args.H).with_comm(
        peer_model=args.peer_model,
        delay=args.delay,
        jitter=args.jitter,
        drop=args.drop,
        seed=args.seed,
    )
    sc = plant_from_args(sc, args)
    sc = controllers_from_args(sc, args)
    sc.comm_model(strict=args.strict_delay)
    return sc


def run_options(args: argparse.Namespace) -> RunOptions:
    """The RunOptions of `trailerflock run`'s arguments (OptionError for a value out of range)."""
    from . import api

    return api.options(
        out=args.out,
        overwrite=args.overwrite,
        distributed=not args.inprocess,
        record=not args.no_record,
        plots=args.plots,
        connect_viewer=args.connect_viewer,
        serve_web=args.serve_web,
        spawn=args.spawn,
        realtime=args.realtime,
        agent_timeout=(EXTERNAL_TIMEOUT if args.external else DEFAULT_AGENT_TIMEOUT)
        if args.agent_timeout is None
        else args.agent_timeout,
        wire=args.wire,
        progress=not args.quiet,
        acl=args.acl,
        external=tuple(args.external),
        linger=args.linger,
        ros2=args.ros2,
        ros2_namespace=args.ros2_namespace,
        ros2_wait=args.ros2_wait,
    )


def cmd_scenarios(args: argparse.Namespace) -> int:
    from ..scenario import builtin_names, load

    for name in builtin_names():
        sc = load(name)
        print(f"{name:16s} {sc.n} robots, {len(sc.obstacles)} obstacles  {sc.description}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from . import api

    if args.ros2:
        from ..ros2.bridge import require_rclpy

        require_rclpy()  # one line with the install command, before anything starts
    if args.keep_viewer is not None and not args.keep_viewer >= 0:
        raise api.OptionError(f"--keep-viewer must be >= 0 seconds, got {args.keep_viewer}")
    res = api.run_with(scenario_from_args(args), run_options(args))
    try:  # the files are complete and the status known: what follows cannot change them
        s = res.summary
        print(
            f"{s['outcome']} at t = {s['t_end']:.1f} after {s['ticks']} ticks"
            f" ({s['wall_s']:.1f} s); formation error {s['formation_error']:.3f};"
            f" min clearance robot {s['min_clearance_robot']:.4f},"
            f" obstacle {s['min_clearance_obstacle']:.4f}"
        )
        print(f"wrote {res.folder}/")
        for path in res.figures:
            print(f"wrote {path}")
        if not res.converged:
            print(f"{res.outcome}: {res.reason}", file=sys.stderr)
        sys.stdout.flush()  # seen while the viewer waits, also through a pipe
        keep_viewer(res, args.keep_viewer)
    except KeyboardInterrupt:  # Ctrl-C between the run's end and the wait for it
        pass
    finally:
        res.close()
    return 0 if res.converged else 1


def keep_viewer(res: Result, seconds: float | None) -> None:
    """After the run, its web viewer serves the whole run until Ctrl-C (SIGINT or SIGTERM) or
    for `seconds`; not after a run that a signal interrupted (the user asked to stop)."""
    viewer = res.viewer
    if viewer is None or seconds == 0:
        return
    if res.outcome == "interrupted":
        print(f"trailerflock: web viewer stopped; watch the run with `rerun {res.recording}`",
              file=sys.stderr)  # fmt: skip
        return
    viewer.keep(seconds)


def cmd_plot(args: argparse.Namespace) -> int:
    from . import api

    for path in api.open_run(args.dir).plot():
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
    p.add_argument(
        "--out", type=Path, help="output folder (default: runs/NAME-TIMESTAMP); never overwritten"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the run that --out already holds"
    )
    add_scenario_arguments(p)
    p.add_argument("--plots", action="store_true", help="write the PNG figures at the end")
    p.add_argument("--no-record", action="store_true", help="skip the Rerun recording")
    p.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream live to a Rerun viewer you started (rerun+http://HOST:PORT/proxy)",
    )
    p.add_argument(
        "--serve-web",
        action="store_true",
        help="serve the Rerun web viewer and print its address (http://127.0.0.1:PORT/...) at"
        " once; after the run it keeps showing the whole run until Ctrl-C or SIGTERM, with or"
        " without a terminal (bound it with --keep-viewer), unless Ctrl-C interrupted the run",
    )
    p.add_argument(
        "--keep-viewer",
        type=float,
        metavar="SECONDS",
        help="with --serve-web: keep the web viewer up for SECONDS after the run (0: stop at the"
        " end; default: until Ctrl-C)",
    )
    p.add_argument(
        "--spawn",
        action="store_true",
        help="open a native Rerun viewer (needs a display; without one: a line, and the run goes"
        " on)",
    )
    p.add_argument(
        "--realtime",
        type=float,
        metavar="RATE",
        help="free-running: ticks paced at RATE x wall-clock time",
    )
    p.add_argument(
        "--agent-timeout",
        type=float,
        help=f"seconds an agent may take for one tick (default {DEFAULT_AGENT_TIMEOUT:g}; with"
        f" --external {EXTERNAL_TIMEOUT:g}, also the time an outside program has to join)",
    )
    p.add_argument(
        "--external", action="append", metavar="ROBOT", default=[],
        help="start every process but ROBOT's agent and wait for a program that takes its place"
        " (docs/wire.md; how to join: printed, and in run.json under 'external'); repeatable",
    )  # fmt: skip
    p.add_argument(
        "--linger", type=float, default=0.0, metavar="S",
        help="distributed: the world keeps serving the run's history (docs/wire.md) for S s after"
        " the end, for programs that join late",
    )  # fmt: skip
    p.add_argument(
        "--ros2", action="store_true",
        help="publish the run on ROS 2 topics with the bridge (docs/ros2.md); with --external,"
        " the bridge plays those robots for ROS 2 nodes",
    )  # fmt: skip
    p.add_argument("--ros2-namespace", metavar="NS",
                   help="the bridge's topic namespace (default: /trailerflock/r<run id>)")
    p.add_argument("--ros2-wait", type=int, default=0, metavar="N",
                   help="the run starts once N subscribers listen to the first robot's odom")
    session.add_wire_argument(p)
    p.add_argument(
        "--acl",
        type=Path,
        metavar="DIR",
        help="authenticate every process and limit each agent to its own keys, with the configs"
        " that deploy/acl.py wrote into DIR",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("plot", help="write the paper's figures (PNG) for a finished run")
    p.add_argument("dir", help="a run's output folder (holding trajectory.npz)")
    p.set_defaults(func=cmd_plot)

    from . import generate_cmd, margin, recover, study, sweep

    sweep.register(sub)
    margin.register(sub)
    recover.register(sub)
    study.register(sub)
    generate_cmd.register(sub)

    from ..ros2 import export

    export.register(sub)

    from ..agents import node as agent_process
    from ..recorder import node as record
    from ..ros2 import bridge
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
        ("ros2", "the ROS 2 bridge of a running run (started by `run --ros2`)", bridge),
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
    except InputError as exc:
        print(f"trailerflock: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `trailerflock generate --list | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
