"""`trailerflock router`: a Zenoh router as a Python session in router mode (no zenohd needed).

`python -m trailerflock.world.router [--listen tcp/HOST:PORT] [--config FILE]` forwards between
the world, agents and recorder of multi-host runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass, field

from ..protocol import lifecycle, session
from ..protocol.session import SessionOptions

DEFAULT_PORT = 7447


@dataclass(frozen=True)
class RouterOptions:
    """session: where to listen (default tcp/127.0.0.1:7447 unless the config file names
    endpoints) and which routers to join."""

    session: SessionOptions = field(default_factory=SessionOptions)

    @staticmethod
    def from_args(args: argparse.Namespace) -> RouterOptions:
        return RouterOptions(SessionOptions.from_args(args))


class RouterNode:
    """A router session that only waits for the end (`on_signal`)."""

    def __init__(self, opts: RouterOptions):
        self.opts = opts
        self.done = threading.Event()

    def on_signal(self, name: str) -> None:
        self.done.set()

    def serve(self) -> int:
        opts = self.opts.session
        default = [] if opts.zenoh_config else [session.tcp_endpoint(DEFAULT_PORT)]
        listen = list(opts.listen) or default
        lifecycle.install_signal_handlers(self.on_signal)  # also if inherited ignored/blocked
        with session.open_node(opts, "router", default_listen=default) as zs:
            where = ", ".join(listen) or "config"
            print(f"trailerflock router {zs.zid()} listening on {where}", flush=True)
            self.done.wait()
        return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    session.add_session_arguments(p, wire=False, listen_default=f"tcp/127.0.0.1:{DEFAULT_PORT}")


def serve(args: argparse.Namespace) -> int:
    """`trailerflock router`: the parsed command line to a running router."""
    return RouterNode(RouterOptions.from_args(args)).serve()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trailerflock router")
    add_arguments(ap)
    return serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
