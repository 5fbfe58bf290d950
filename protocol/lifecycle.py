"""How a process of a run notices that it must end: a signal, its parent's death, its router's loss.

Each watcher calls its callback at most once, from its own daemon thread (signals: from the main
thread), and never raises into the caller; the node decides what "end" means (the world ends the
run as `interrupted`, an agent stops stepping, the recorder closes its recording).

- `install_signal_handlers`: SIGINT and SIGTERM call back even when the process inherited SIGINT
  as ignored (a background job: `cmd &`) or blocked, which Python alone does not undo.
- `ParentWatch`: the launcher passes its pid (`--parent-pid`); the child learns of the
  launcher's death at once through a pidfd (polling where pidfds are missing).
- `RouterWatch`: a client whose router (the world) is SIGKILLed gets no liveliness DELETE, but
  `session.info.routers_zid()` is empty within milliseconds; a thread polls it.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)
ROUTER_POLL_S = 0.1  # router loss is noticed within about 2 polls
PARENT_POLL_S = 0.2  # only where pidfd_open is missing
PARENT_GRACE_S = 1.0  # a child whose launcher died waits this long for the world's Stop


Handlers = dict[int, Any]


def install_signal_handlers(
    callback: Callable[[str], None], signals: Iterable[int] = SIGNALS
) -> Handlers:
    """Call `callback(signal name)` on each of `signals`; returns the previous handlers.

    The handlers are installed whatever the inherited disposition (SIG_IGN included), and the
    signals are unblocked in this thread's mask, which exec also inherits. Main thread only.
    """
    sigs = list(signals)
    previous = {
        sig: signal.signal(sig, lambda signum, _frame: callback(signal.Signals(signum).name))
        for sig in sigs
    }
    signal.pthread_sigmask(signal.SIG_UNBLOCK, sigs)
    return previous


def interrupt_once(signals: Iterable[int] = SIGNALS) -> Handlers:
    """SIGINT/SIGTERM raise KeyboardInterrupt in the main thread the first time only; later ones
    are noted on stderr, so that an orderly shutdown already under way is not cut short.
    Returns the previous handlers (for `restore_handlers`); outside the main thread, does
    nothing (signals are the main thread's)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    fired: list[str] = []

    def handler(name: str) -> None:
        if fired:
            print(f"({name} again: already stopping)", file=sys.stderr, flush=True)
            return
        fired.append(name)
        raise KeyboardInterrupt(name)

    return install_signal_handlers(handler, signals)


def current_handlers(signals: Iterable[int] = SIGNALS) -> Handlers:
    """The handlers in place now, to restore later. Take them *before* `interrupt_once` inside
    a `try`: a signal that was pending while blocked is delivered the moment it unblocks, so
    the KeyboardInterrupt may come from `interrupt_once` itself."""
    return {sig: signal.getsignal(sig) for sig in signals}


def restore_handlers(previous: Handlers) -> None:
    """Put back the handlers `install_signal_handlers` or `interrupt_once` replaced (outside
    the main thread there is nothing to put back: `interrupt_once` did nothing there)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig, handler in previous.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def add_arguments(parser: Any) -> None:
    """The `--parent-pid` option every role takes (the launcher sets it)."""
    parser.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        metavar="PID",
        help="end the run when process PID (the launcher) dies",
    )


def process_age() -> float:
    """Seconds since this process started (Linux /proc: the interpreter's start and the imports
    included), so that a startup figure counts them; 0.0 where /proc cannot tell."""
    try:
        with open("/proc/self/stat") as fh:
            started = int(fh.read().rsplit(")", 1)[1].split()[19])  # field 22: starttime
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        return max(0.0, uptime - started / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


class _Once:
    """A callback that runs at most once, whichever thread calls it."""

    def __init__(self, callback: Callable[[], None]):
        self._callback = callback
        self._lock = threading.Lock()
        self.fired = False

    def __call__(self) -> None:
        with self._lock:
            if self.fired:
                return
            self.fired = True
        self._callback()


class ParentWatch:
    """Calls `on_gone()` once process `pid` has ended (at once if it is already gone).

    `pid=None` watches nothing (a role started by hand). Uses a pidfd, so the notice comes within
    milliseconds of the parent's death and costs nothing while it lives.
    """

    def __init__(self, pid: int | None, on_gone: Callable[[], None]):
        self.pid = pid
        self._on_gone = _Once(on_gone)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if pid is None:
            return
        if pid <= 0:
            raise ValueError(f"parent pid must be > 0, got {pid}")
        self._thread = threading.Thread(target=self._watch, name="parent-watch", daemon=True)
        self._thread.start()

    @property
    def fired(self) -> bool:
        return self._on_gone.fired

    def _watch(self) -> None:
        fd = None
        with contextlib.suppress(AttributeError, OSError):
            fd = os.pidfd_open(self.pid)
        try:
            if fd is not None and pid_alive(self.pid):
                poller = select.poll()
                poller.register(fd, select.POLLIN)
                while not self._stop.is_set():
                    if poller.poll(250):
                        break
            else:
                while pid_alive(self.pid) and not self._stop.wait(PARENT_POLL_S):
                    pass
        finally:
            if fd is not None:
                os.close(fd)
        if not self._stop.is_set():
            self._on_gone()

    def stop(self) -> None:
        """Stop watching (the process is ending for another reason)."""
        self._stop.set()


class RouterWatch:
    """Calls `on_lost()` once a client session has had a router and has none any more.

    `session` is a Zenoh session (anything with `info.routers_zid()` and `is_closed()`). Two
    empty polls in a row count as a loss; a closed session or `stop()` ends the watch silently.
    """

    def __init__(self, session: Any, on_lost: Callable[[], None], interval: float = ROUTER_POLL_S):
        self.session = session
        self.interval = interval
        self._on_lost = _Once(on_lost)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="router-watch", daemon=True)
        self._thread.start()

    @property
    def fired(self) -> bool:
        return self._on_lost.fired

    def _has_router(self) -> bool | None:
        """True/False, or None once the session is closed (or cannot be asked)."""
        try:
            if self.session.is_closed():
                return None
            return bool(list(self.session.info.routers_zid()))
        except Exception:
            return None

    def _watch(self) -> None:
        had, empty = False, 0
        while not self._stop.wait(self.interval if had else self.interval / 4):
            now = self._has_router()
            if now is None:
                return
            if now:
                had, empty = True, 0
                continue
            empty += 1
            if had and empty >= 2 and not self._stop.is_set():
                self._on_lost()
                return

    def stop(self) -> None:
        """Stop watching (before closing the session)."""
        self._stop.set()


class Watches:
    """The watchers of one node process (see `watch`); `stop()` before closing its session."""

    def __init__(self, *watchers: ParentWatch | RouterWatch | None):
        self.watchers = [w for w in watchers if w is not None]

    def stop(self) -> None:
        for w in self.watchers:
            w.stop()


def watch(
    session: Any = None,
    parent_pid: int | None = None,
    *,
    on_router_lost: Callable[[], None] | None = None,
    on_parent_gone: Callable[[], None] | None = None,
    parent_grace: float = 0.0,
) -> Watches:
    """A node's watchers in one call: its router (a client `session`, if `on_router_lost`) and
    its parent (`parent_pid`, if `on_parent_gone`, called `parent_grace` s after the death, so
    that the world's Stop can come first)."""
    router = RouterWatch(session, on_router_lost) if on_router_lost is not None else None
    parent = None
    if on_parent_gone is not None and parent_pid is not None:
        gone = on_parent_gone
        if parent_grace > 0:

            def gone() -> None:
                start_timer(parent_grace, on_parent_gone)

        parent = ParentWatch(parent_pid, gone)
    return Watches(router, parent)


def start_timer(seconds: float, fn: Callable[..., Any], *args: Any) -> threading.Timer:
    """Call `fn(*args)` after `seconds` on a daemon thread (e.g. a grace period before ending)."""
    timer = threading.Timer(seconds, fn, args=args)
    timer.daemon = True
    timer.start()
    return timer


def die_with_parent(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send `sig` to this process when its parent dies (Linux prctl
    PR_SET_PDEATHSIG), so a worker of a SIGKILLed pool does not outlive it; False elsewhere."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(sig), 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            return False
    except (OSError, AttributeError):
        return False
    return os.getppid() != 1  # the parent may have died before the call
