"""Zenoh configuration, session opening, fast publishers and liveliness.

Topology (chosen by ``benchmarks/zenoh_baseline.py`` on the 2-core development machine):
the **world process opens a router-mode session** on ``tcp/127.0.0.1:<free port>``
(:func:`open_router`) and **every agent and the recorder open a client session** connecting to
it. No separate router binary or process.

- Speed: in the bare tick/reply barrier it is as fast as a peer mesh (up to ~2.2 k ticks/s
  with 6 workers, ~0.55 k with 24, on an idle 2-core machine); a router in a third process
  (e.g. the launcher) adds a hop and was 25-45 % slower in every run.
- Robustness: a client's ``zenoh.open`` returns once it is connected to the router (it retries
  for ``connect_timeout`` s, so agents may start before the world); declarations travel in
  order on that one link, so a subscriber declared *before* the liveliness token is in place
  when the world sees the token (tested). A peer mesh has to be formed by gossip first: with 24
  peers and all-to-all traffic the barrier stalled because some peer links were missing when
  the run started, and peers do not forward for each other.
- A SIGKILLed client is seen by the router at once (TCP close): token loss arrives in ~3 ms.
  If the world dies the clients lose everything: agents should watch ``alive/world``.

Fast path (:func:`declare_fast_publisher`): ``express=True`` (skip batching),
``CongestionControl.BLOCK`` (a lockstep run cannot afford a silently dropped message), one
priority for all traffic (Zenoh keeps order only within a priority). Subscribers: plain Python
callbacks, which zenoh-python runs on its own Python thread ("indirect"). Against these,
``express=False``, ``DROP``, ``handlers.Callback(indirect=False)``, FIFO channels drained by a
thread were all within the run-to-run noise (+-20 % on a shared machine) in the bare barrier;
with all-to-all traffic the indirect callbacks were clearly fastest (730 vs 550 direct vs 420
channel ticks/s at 6 agents). ``transport/unicast/lowlatency`` (with QoS off) is on by default
(:data:`LOWLATENCY`): in the bundled barrier at 6 workers it gave 1048 / 1189 against 739 / 886
ticks/s and ~20 % less CPU per tick, and a node without it still connects (it is negotiated
per link).

Each delivered sample costs roughly 50-80 us of CPU in Python + Zenoh, so the n x (n - 1)
state deliveries per tick dominate when every agent subscribes to every other (``--all-to-all``:
~680 ticks/s at 6 agents, 43-51 at 24). The world bundling the states it collected into
``Tick.states`` (one sample per agent per tick) gives ~2000 at 6 and ~420 at 24 (``--bundle``).

Config (:func:`make_config`): multicast scouting off, gossip single-hop, loopback listen
endpoints only (unless ``allow_remote``), scouting delay 0 (otherwise opening a router blocks
for 500 ms), timestamping and shared memory off (messages are small; no /dev/shm segments left
behind by killed processes).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh
import zenoh.ext

from .messages import WIRES

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
LOOPBACK = "127.0.0.1"
_MODES = ("peer", "client", "router")
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


class RemoteEndpointError(ValueError):
    """A listen endpoint that is reachable from other hosts, without ``allow_remote``."""


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def tcp_endpoint(port: int, host: str = LOOPBACK) -> str:
    """``tcp/<host>:<port>`` (IPv6 hosts get brackets)."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"tcp/{host}:{port}"


def _endpoint_host(endpoint: str) -> tuple[str, str]:
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        raise ValueError(f"not a Zenoh endpoint (want proto/address): {endpoint!r}")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        return proto.lower(), address[1 : address.find("]")]
    return proto.lower(), address.rsplit(":", 1)[0]


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when ``endpoint`` can only be reached from this host (127.0.0.0/8, ::1,
    localhost, or a Unix socket)."""
    proto, host = _endpoint_host(endpoint)
    if proto in _LOCAL_PROTOCOLS:
        return True
    if proto not in _IP_PROTOCOLS:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_listen_endpoints(endpoints: Iterable[str], *, allow_remote: bool = False) -> list[str]:
    """Return the endpoints as a list; raise :class:`RemoteEndpointError` for a non-loopback one
    unless ``allow_remote`` (what the CLI's ``--listen`` sets)."""
    endpoints = list(endpoints)
    if not allow_remote:
        for ep in endpoints:
            if not is_loopback_endpoint(ep):
                raise RemoteEndpointError(
                    f"refusing to listen on {ep!r}: it is reachable from other hosts; "
                    "listen on tcp/127.0.0.1:PORT or pass allow_remote=True (--listen)"
                )
    return endpoints


def _set(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def _get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


# The low-latency unicast transport (no batching, no QoS priorities: trailerflock uses one
# priority) costs about 20 % less CPU per delivered sample and gives the bare barrier ~1.3x the
# ticks/s. It is negotiated per link: a peer without it still connects, over the default one.
LOWLATENCY = True
_LOWLATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}


def make_config(
    mode: Mode = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    config_file: str | Path | None = None,
    allow_remote: bool = False,
    connect_timeout: float = 5.0,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config for one trailerflock process.

    Multicast scouting is off (on only if ``config_file`` enables it *and* ``allow_remote``);
    gossip is single-hop; listen endpoints default to ``tcp/127.0.0.1:0`` for peers and routers
    and to none for clients, and must be loopback unless ``allow_remote``. A client retries its
    connect endpoints for ``connect_timeout`` seconds before ``zenoh.open`` fails.
    ``overrides`` maps config paths (``"transport/unicast/lowlatency"``) to JSON values and is
    applied last (listen endpoints set there are checked too).
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    defaults = zenoh.Config()
    default_listen = _get(defaults, "listen/endpoints")
    file_listen = _get(config, "listen/endpoints")
    if listen:
        endpoints = list(listen)
    elif config_file and file_listen != default_listen:
        endpoints = file_listen if isinstance(file_listen, list) else file_listen.get(mode, [])
    else:
        endpoints = [] if mode == "client" else [tcp_endpoint(0)]
    _set(config, "mode", mode)
    _set(config, "listen/endpoints", check_listen_endpoints(endpoints, allow_remote=allow_remote))
    if connect:
        _set(config, "connect/endpoints", list(connect))
    multicast = _get(config, "scouting/multicast/enabled") if config_file else None
    _set(config, "scouting/multicast/enabled", bool(multicast and allow_remote))
    _set(config, "scouting/gossip/multihop", False)
    _set(config, "scouting/delay", 0)
    _set(config, "timestamping/enabled", False)
    _set(config, "transport/shared_memory/enabled", False)
    if LOWLATENCY and all(_get(config, k) == _get(defaults, k) for k in _LOWLATENCY):
        for key, value in _LOWLATENCY.items():  # unless a config file chose its transport
            _set(config, key, value)
    timeout_ms = max(1, int(connect_timeout * 1000))
    _set(config, "connect/timeout_ms", timeout_ms)
    _set(config, "connect/exit_on_failure", True)
    _set(
        config,
        "connect/retry",
        {"period_init_ms": 20, "period_max_ms": 500, "period_increase_factor": 2},
    )
    for key, value in (overrides or {}).items():
        _set(config, key, value)
    if overrides and "listen/endpoints" in overrides:
        check_listen_endpoints(overrides["listen/endpoints"], allow_remote=allow_remote)
    return config


def open_session(
    mode: Mode = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    config_file: str | Path | None = None,
    allow_remote: bool = False,
    connect_timeout: float = 5.0,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Session:
    """``zenoh.open(make_config(...))``."""
    config = make_config(
        mode,
        listen,
        connect,
        config_file=config_file,
        allow_remote=allow_remote,
        connect_timeout=connect_timeout,
        overrides=overrides,
    )
    return zenoh.open(config)


def open_router(
    host: str = LOOPBACK,
    *,
    attempts: int = 10,
    allow_remote: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[zenoh.Session, str]:
    """Open a router-mode session listening on a free TCP port of ``host``.

    Returns ``(session, endpoint)``; clients connect to ``endpoint``. Retries with another port
    when the one picked was taken in between (``free_port`` is inherently racy).
    """
    last: Exception | None = None
    for _ in range(attempts):
        endpoint = tcp_endpoint(free_port(host), host)
        try:
            session = open_session(
                "router", [endpoint], allow_remote=allow_remote, overrides=overrides
            )
            return session, endpoint
        except zenoh.ZError as exc:
            if "in use" not in str(exc):
                raise
            last = exc
    raise RuntimeError(f"no free port on {host} after {attempts} attempts: {last}")


@dataclass(frozen=True)
class SessionOptions:
    """How a process joins a run's Zenoh network; the same options for every role.

    connect: endpoints to connect to (a router or the world); listen: endpoints to listen on
    (naming a non-loopback one is the explicit opt-in to serve other hosts); allow_remote: also
    permit the config file's non-loopback endpoints and multicast scouting; zenoh_config: a
    json5 file (TLS, authentication, ...); wire: "relay" (the world's ticks carry every agent's
    state) or "p2p" (agents subscribe to each other); connect_timeout: seconds a client retries.
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    allow_remote: bool = False
    zenoh_config: str | None = None
    wire: str = "relay"
    connect_timeout: float = 10.0

    def __post_init__(self) -> None:
        if self.wire not in WIRES:
            raise ValueError(f"wire must be one of {WIRES}, got {self.wire!r}")

    @staticmethod
    def from_args(args: Any) -> SessionOptions:
        """From the parsed options of :func:`add_session_arguments`."""
        return SessionOptions(
            connect=tuple(args.connect),
            listen=tuple(args.listen),
            allow_remote=args.allow_remote,
            zenoh_config=args.zenoh_config,
            wire=getattr(args, "wire", "relay"),
            connect_timeout=args.connect_timeout,
        )


def add_session_arguments(
    parser: Any, *, connect_required: bool = False, wire: bool = True, listen_default: str = ""
) -> None:
    """The command-line options shared by every role (see :class:`SessionOptions`)."""
    where = listen_default or "tcp/127.0.0.1 on a free port"
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        required=connect_required,
        help="Zenoh endpoint to connect to (the router or the world), e.g. tcp/127.0.0.1:7447",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        help=f"Zenoh endpoint to listen on (default {where}); naming a non-loopback one here"
        " is the explicit opt-in to serve other hosts",
    )
    parser.add_argument(
        "--allow-remote",
        action="store_true",
        help="also permit the config file's non-loopback listen endpoints and its multicast"
        " scouting",
    )
    parser.add_argument(
        "--zenoh-config",
        "--config",
        dest="zenoh_config",
        help="extra Zenoh json5 config file (TLS, authentication, ...)",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        help="seconds to keep trying the --connect endpoints (default 10)",
    )
    if wire:
        add_wire_argument(parser)


def add_wire_argument(parser: Any) -> None:
    """The `--wire` option (every role, and `trailerflock run`): how peers' states travel."""
    parser.add_argument(
        "--wire",
        choices=WIRES,
        default="relay",
        help="relay (default): the world's ticks carry every agent's state, one sample per"
        " agent per tick; p2p: agents (and the recorder) subscribe to each other's states",
    )


def open_node(
    opts: SessionOptions, mode: Mode, *, default_listen: Sequence[str] = ()
) -> zenoh.Session:
    """The session of one trailerflock process (use it as ``with open_node(...) as zs:``).

    ``default_listen`` applies when ``opts.listen`` is empty (the router's well-known port).
    """
    listen = list(opts.listen) or list(default_listen)
    return open_session(
        mode,
        listen,
        list(opts.connect),
        config_file=opts.zenoh_config,
        connect_timeout=opts.connect_timeout,
        **remote_options(opts.listen, opts.allow_remote),
    )


def remote_options(listen: Sequence[str], allow_remote: bool) -> dict:
    """``open_session`` options for the CLI's listen rules.

    An endpoint named with ``--listen`` is itself the explicit opt-in to listen beyond loopback.
    ``--allow-remote`` is still needed for a config file's own non-loopback endpoints and for its
    multicast scouting (off otherwise, even when ``--listen`` is remote).
    """
    if allow_remote or not listen:
        return {"allow_remote": allow_remote}
    remote = [ep for ep in listen if not is_loopback_endpoint(ep)]
    if remote:
        print(f"listening beyond loopback on {', '.join(remote)}", file=sys.stderr, flush=True)
    return {"allow_remote": True, "overrides": {"scouting/multicast/enabled": False}}


# ---------------------------------------------------------------- fast path


def declare_fast_publisher(
    session: zenoh.Session,
    key: str,
    *,
    priority: zenoh.Priority = zenoh.Priority.DATA,
) -> zenoh.Publisher:
    """A publisher for lockstep traffic: ``express=True`` (no batching delay) and
    ``CongestionControl.BLOCK`` (a full queue waits instead of silently losing a tick).

    Use the same priority for ticks and states: Zenoh keeps order only within one priority.
    """
    return session.declare_publisher(key, **_fast_qos(priority))


def _fast_qos(priority: zenoh.Priority = zenoh.Priority.DATA) -> dict[str, Any]:
    """The QoS of every lockstep publisher, plain or with history: express, BLOCK, RELIABLE."""
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": priority,
        "express": True,
        "reliability": zenoh.Reliability.RELIABLE,
    }


def _logged(callback: Callable[[zenoh.Sample], None], what: str) -> Callable:
    """`callback`, with any exception it raises logged (naming `what`), never propagated."""

    def safe(sample: zenoh.Sample) -> None:
        try:
            callback(sample)
        except Exception:
            log.exception("%s failed", what)

    return safe


# ---------------------------------------------------------------- history and recovery

HEARTBEAT_S = 0.5  # a history publisher tells its last sequence number this often (if it moved)


def declare_history_publisher(
    session: zenoh.Session, key: str, *, keep: int
) -> zenoh.ext.AdvancedPublisher:
    """A fast publisher (as :func:`declare_fast_publisher`) that keeps its last ``keep`` samples
    and numbers them (zenoh-ext's AdvancedPublisher): a subscriber that joins late gets them as
    history, one that missed some sees the gap (sequence numbers, and a heartbeat with the last
    one) and gets them back from the cache. Cost per put: one copy into the cache; with no
    subscriber nothing is sent. A plain ``get`` of ``<key>/@adv/**`` (consolidation none,
    replies on any key) reads the cache too (docs/wire.md, "History and recovery")."""
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        **_fast_qos(),
        cache=zenoh.ext.CacheConfig(max_samples=max(1, keep)),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=HEARTBEAT_S),
        publisher_detection=True,
    )


def declare_history_subscriber(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[zenoh.Sample], None],
    *,
    on_miss: Callable[[int], None] | None = None,
) -> zenoh.ext.AdvancedSubscriber:
    """Subscribe ``callback`` to a :func:`declare_history_publisher`'s samples: first everything
    it keeps (history, also from a publisher that appears later), then live, in its order and
    each once; missed samples are fetched again from its cache (recovery on its heartbeat).
    ``on_miss(count)`` hears of samples that could not be recovered. Exceptions in the callbacks
    are logged, never propagated. Use it as a context manager to undeclare it."""
    sub = zenoh.ext.declare_advanced_subscriber(
        session,
        key_expr,
        _logged(callback, f"subscriber callback on {key_expr}"),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
        subscriber_detection=True,
    )
    if on_miss is not None:
        sub.sample_miss_listener(lambda miss: on_miss(miss.nb))
    return sub


def declare_history_queue(
    session: zenoh.Session, key_expr: str, *, capacity: int = 1 << 16
) -> zenoh.ext.AdvancedSubscriber:
    """:func:`declare_history_subscriber`'s samples (history, then live, recovered) kept in a
    queue for the caller's thread to take (`sub.handler.try_recv()`, None when empty), with no
    callback: no thread wakes per sample, for a reader that takes them in batches (the ROS 2
    bridge). A full queue holds the sender back; it never drops. A context manager."""
    return zenoh.ext.declare_advanced_subscriber(
        session,
        key_expr,
        zenoh.handlers.FifoChannel(capacity),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
        subscriber_detection=True,
    )


def declare_subscriber(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[zenoh.Sample], None],
    *,
    remote_only: bool = False,
) -> zenoh.Subscriber:
    """Subscribe ``callback`` to ``key_expr``; an exception in it is logged, never propagated.
    With ``remote_only``, samples published by this session itself are not delivered.

    The callback runs on a Python thread owned by zenoh-python (one per subscriber, samples in
    order), not on the caller's thread: share state with locks/events. Use the subscriber as a
    context manager (``with declare_subscriber(...):``) to undeclare it on exit.
    """
    origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
    safe = _logged(callback, f"subscriber callback on {key_expr}")
    return session.declare_subscriber(key_expr, safe, allowed_origin=origin)


# ---------------------------------------------------------------- liveliness


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token; it vanishes when the session closes or the process dies."""
    return session.liveliness().declare_token(key)


def watch_liveliness(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[zenoh.Sample], None],
    *,
    history: bool = True,
) -> zenoh.Subscriber:
    """Call ``callback(sample)`` whenever a token matching ``key_expr`` appears
    (``sample.kind`` PUT) or disappears (DELETE); with ``history``, tokens that exist already are
    reported first. Exceptions in the callback are logged, never propagated."""
    safe = _logged(callback, f"liveliness callback on {key_expr}")
    return session.liveliness().declare_subscriber(key_expr, safe, history=history)
