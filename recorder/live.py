"""Live viewing of a run: the web viewer served from this process, a native viewer, a viewer to
stream to.

`WebViewer` hosts a Rerun gRPC server on 127.0.0.1, which keeps what it receives (up to
SERVER_MEMORY) for viewers that connect late, and the web viewer's page; it prints its address as
soon as both listen. It lives in the process that starts a run (the launcher, or the in-process
run's own process): a distributed run's recorder streams to it as to any viewer, and it outlives
the run until `close()` (`keep()` waits for Ctrl-C first) or the end of the process, so a short
run can still be watched whole. `Viewers` is what one run streams to (`trailerflock run
--connect-viewer/--serve-web/--spawn`): `start()` gives the gRPC addresses for the recorder,
every problem said in one line on the terminal, in either mode.
"""

from __future__ import annotations

import atexit
import os
import socket
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from ..protocol import lifecycle
from ..protocol.session import free_port

SERVER_MEMORY = "1GiB"  # what the web viewer's server keeps for late viewers (oldest dropped)
LISTEN_TIMEOUT_S = 10.0


def say(text: str) -> None:
    print(f"trailerflock: {text}", file=sys.stderr, flush=True)


def _listening(host: str, port: int, timeout: float = 1.0) -> bool:
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError:
        return False
    return True


def reachable(url: str, timeout: float = 1.0) -> bool:
    """Whether something accepts TCP connections at the host and port of a rerun+http URL."""
    parts = urllib.parse.urlsplit(url)
    if not parts.hostname or not parts.port:
        return True  # let rerun resolve defaults and report
    return _listening(parts.hostname, parts.port, timeout)


def _await_listening(port: int, what: str) -> None:
    deadline = time.monotonic() + LISTEN_TIMEOUT_S
    while not _listening("127.0.0.1", port, 0.2):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the {what} did not listen on 127.0.0.1:{port}")
        time.sleep(0.02)


def has_display() -> bool:
    """Whether a native viewer could open a window ($DISPLAY or $WAYLAND_DISPLAY is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


_page: list[int] = []  # the port of this process's web viewer page (served once, for every run)


def _page_port() -> int:
    """The web viewer's page (HTML and Wasm, no data) over HTTP, started once per process: rerun
    cannot stop it, and every WebViewer's address names its own gRPC server in `?url=`."""
    if not _page:
        from .sdk import rr

        port = free_port()
        rr.serve_web_viewer(web_port=port, open_browser=False)
        _await_listening(port, "web viewer's page")
        _page.append(port)
    return _page[0]


class WebViewer:
    """The web viewer of one recording, served from this process until `close()`.

    Recorders stream to `grpc_url` (``rerun+http://127.0.0.1:PORT/proxy``); a browser opens
    `url`. The server's own stream carries the recording's application and recording id, so the
    viewer sees one recording. Closed at exit at the latest."""

    def __init__(self, application_id: str, recording_id: str, *, memory: str = SERVER_MEMORY):
        from .sdk import rr

        port = free_port()
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
        sink = rr.GrpcServerSink("127.0.0.1", port, server_memory_limit=memory)
        self._rec.set_sinks(sink)
        self._closed = False
        atexit.register(self.close)
        try:
            _await_listening(port, "web viewer's gRPC server")
            self.grpc_url: str = sink.uri
            query = urllib.parse.quote(self.grpc_url, safe="")
            self.url = f"http://127.0.0.1:{_page_port()}/?url={query}"
        except BaseException:
            self.close()
            raise
        say(f"web viewer at {self.url}")

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop the gRPC server (the page stays served, without data); idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self._rec.disconnect()

    def keep(self, seconds: float | None = None) -> None:
        """Keep serving for `seconds` (None: until SIGINT or SIGTERM), saying so, then close.

        Signals are taken in the main thread only (elsewhere only `seconds` ends the wait); the
        previous handlers come back afterwards."""
        if self._closed:
            return
        stop = threading.Event()
        main = threading.current_thread() is threading.main_thread()
        until = "Ctrl-C to stop" if seconds is None else f"for {seconds:g} s; Ctrl-C to stop sooner"
        previous = lifecycle.current_handlers() if main else {}
        try:
            if main:
                lifecycle.install_signal_handlers(lambda _name: stop.set())
            say(f"the run is over; the web viewer stays up at {self.url}; {until}")
            stop.wait(seconds)
        finally:
            if main:
                lifecycle.restore_handlers(previous)
            self.close()
        say("web viewer stopped")

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def spawn_viewer(rrd: Path | None = None) -> str | None:
    """Open a native viewer; its gRPC address, or None (said in one line) without a display."""
    later = f"`rerun {rrd}`" if rrd is not None else "`rerun FILE.rrd`"
    if not has_display():
        say(f"no display ($DISPLAY and $WAYLAND_DISPLAY unset): not opening a viewer; open the"
            f" recording later with {later}")  # fmt: skip
        return None
    from .sdk import rr

    port = free_port()
    try:
        rr.spawn(port=port, connect=False, hide_welcome_screen=True)
    except Exception as exc:  # no viewer binary, or a display that does not answer
        say(f"could not open a native viewer ({exc}); open the recording later with {later}")
        return None
    return f"rerun+http://127.0.0.1:{port}/proxy"


def connectable(url: str) -> bool:
    """Whether a viewer listens at `url`; if not, says so in one line."""
    if reachable(url):
        return True
    say(f"no Rerun viewer listening at {url}: not streaming live (start one first, e.g."
        " `rerun --port PORT`)")  # fmt: skip
    return False


@dataclass
class Viewers:
    """What one run streams to live: viewers at `connect`, a web viewer (`serve_web`), a native
    viewer (`spawn`). `start()` opens them; `web` is the WebViewer it started, if any."""

    connect: tuple[str, ...] = ()
    serve_web: bool = False
    spawn: bool = False
    web: WebViewer | None = field(default=None, init=False)

    def start(self, recording_id: str, rrd: Path | None, application_id: str = "trailerflock"
              ) -> list[str]:  # fmt: skip
        """Open the viewers; the gRPC addresses to stream the recording to (those that listen)."""
        urls = [url for url in dict.fromkeys(self.connect) if connectable(url)]
        if self.serve_web and self.web is None:
            self.web = WebViewer(application_id, recording_id)
        if self.web is not None:
            urls.append(self.web.grpc_url)
        if self.spawn and (url := spawn_viewer(rrd)):
            urls.append(url)
        return urls

    def close(self) -> None:
        """Stop the web viewer's server, if one was started."""
        if self.web is not None:
            self.web.close()
