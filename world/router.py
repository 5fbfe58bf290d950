"""`trailerflock router`: a Zenoh router as a Python session in router mode (no zenohd needed)."""

from __future__ import annotations

import argparse
import signal
import threading

from ..protocol import session


def serve(args: argparse.Namespace) -> int:
    listen = args.listen or ([] if args.config else [session.tcp_endpoint(7447)])
    zs = session.open_session(
        "router",
        listen=listen,
        connect=args.connect,
        config_file=args.config,
        **session.remote_options(args.listen, args.allow_remote),
    )
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(
        f"trailerflock router {zs.zid()} listening on {', '.join(listen) or 'config'}", flush=True
    )
    try:
        done.wait()
    finally:
        zs.close()
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        help="endpoint to listen on (default tcp/127.0.0.1:7447, or the --config file's);"
        " naming a non-loopback one here is the explicit opt-in to serve other hosts",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="also permit the --config file's non-loopback listen endpoints and its multicast"
        " scouting",
    )
    p.add_argument("--connect", action="append", default=[], help="another router to join")
    p.add_argument("--config", help="Zenoh json5 config file (TLS, authentication, ...)")
