"""Bare Zenoh tick/reply barrier: how many lockstep ticks per second Python + Zenoh can do.

One coordinator publishes tick k; N worker processes each answer on their own key with a small
payload; once all N answers for k are in, the coordinator publishes k + 1. Prints ticks/s for
each N. ``--all-to-all`` makes every worker also receive every other worker's answer and wait
for all of them before answering the next tick (the traffic pattern of the real agents).
``--kernel`` makes every worker integrate the arrowhead flock (``--flock N``: the grid flock of
N robots that benchmarks/distributed.py runs) over one period before it answers, as an agent
does under ``predict``: the floor of a real run's rate, with no Python per message.

    python benchmarks/zenoh_baseline.py                  # N = 6, 12, 24, fastest settings
    python benchmarks/zenoh_baseline.py --compare        # every setting against the default
    python benchmarks/zenoh_baseline.py --topology peer --recv channel --n 6
    python benchmarks/zenoh_baseline.py --n 6 --lowlatency --bundle --kernel   # + the RK4 work
    python benchmarks/zenoh_baseline.py --put-cost --n 6   # what one put costs its caller

``--put-cost`` times one ``put`` of a Tick-sized payload (700 bytes) in the caller (wall and the
calling thread's CPU) and the whole process's CPU per put, at about 2,000 puts/s to N processes
that only subscribe, for the publishers the world could use: plain express (the lockstep's),
plain batched (express off), zenoh-ext's AdvancedPublisher with the world's caches (1,024
samples, and a whole run's 40,000), a ZBytes payload made once (no copy from bytes per put), and
with no subscriber at all; and, for the router in the caller against a router of its own
process, the same with the publisher in a client session.

Everything binds to 127.0.0.1 on free ports with multicast scouting off.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import statistics
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from trailerflock.protocol import session as zs

TOPOLOGIES = ("router", "peer", "router-proc")
RECV_MODES = ("direct", "callback", "channel")
COORD_MODES = ("chain", "event", "channel")
REPLY_PAD = 200  # about the size of an encoded AgentState
_HDR = struct.Struct("<iq")  # worker index (or -1 for ticks), tick


@dataclass(frozen=True)
class Settings:
    """One benchmark configuration (shared by coordinator and workers)."""

    topology: str = "router"
    recv: str = "callback"
    coord: str = "chain"
    express: bool = True
    congestion: str = "block"
    lowlatency: bool = False
    all_to_all: bool = False
    bundle: bool = False
    kernel: bool = False  # each worker integrates the arrowhead flock over H per tick (predict)
    flock: int = 6  # robots of the flock it integrates (6: the arrowhead; else the grid flock)
    transport: str = "tcp"  # tcp (127.0.0.1) or unix (a unixsock-stream socket in /tmp)

    def argv(self) -> list[str]:
        """Command-line flags that reproduce these settings."""
        out = ["--topology", self.topology, "--recv", self.recv, "--coord", self.coord,
               "--congestion", self.congestion]
        out += ["--express"] if self.express else ["--no-express"]
        out += ["--lowlatency"] if self.lowlatency else []
        out += ["--all-to-all"] if self.all_to_all else []
        out += ["--bundle"] if self.bundle else []
        out += ["--kernel"] if self.kernel else []
        out += ["--flock", str(self.flock)] if self.flock != 6 else []
        out += ["--transport", self.transport] if self.transport != "tcp" else []
        return out

    def label(self) -> str:
        """Short human-readable description."""
        return (f"{self.topology:11s} recv={self.recv:8s} coord={self.coord:7s} "
                f"express={int(self.express)} cc={self.congestion:5s} "
                f"lowlat={int(self.lowlatency)} a2a={int(self.all_to_all)} "
                f"bundle={int(self.bundle)} kernel={int(self.kernel)}"
                + ("" if self.transport == "tcp" else f" {self.transport}"))


def _overrides(s: Settings) -> dict:
    if s.lowlatency:
        return {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}
    return {}


def _publisher(session: zenoh.Session, key: str, s: Settings) -> zenoh.Publisher:
    cc = zenoh.CongestionControl.BLOCK if s.congestion == "block" else zenoh.CongestionControl.DROP
    return session.declare_publisher(key, congestion_control=cc, express=s.express)


def _subscribe(session: zenoh.Session, key: str, fn, recv: str):
    """Subscribe with ``fn`` per sample: on Zenoh's thread (direct), on a Python thread
    (callback) or from a FIFO drained by a new thread (channel)."""
    if recv == "direct":
        return session.declare_subscriber(key, zenoh.handlers.Callback(fn, indirect=False))
    if recv == "callback":
        return session.declare_subscriber(key, fn)
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))

    def drain() -> None:
        try:
            for sample in sub.handler:
                fn(sample)
        except Exception:  # handler closed at undeclare
            pass

    threading.Thread(target=drain, daemon=True).start()
    return sub


# ---------------------------------------------------------------- worker process


def _flock_step(robots: int = 6):
    """One period of the arrowhead flock's RK4 per call (robots != 6: the grid flock of
    benchmarks/distributed.py): an agent's numerical work per tick under `predict`
    (trailerflock.agents.stepping), so that the barrier gives the floor of a real run."""
    from trailerflock import scenario
    from trailerflock.agents.stepping import Stepper

    if robots == 6:
        sc = scenario.load("arrowhead")
    else:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from distributed import grid_flock

        sc = scenario.from_dict(grid_flock(robots, 100))
    stepper = Stepper(sc.flock_params(), sc.dt, sc.substeps)
    start = sc.start_state()

    def work() -> None:
        stepper.flock(start)

    work()
    return work


def worker(index: int, n: int, run: str, endpoint: str, s: Settings) -> None:
    """Answer every tick on ``bench/<run>/w/<index>``; exit on tick -1."""
    mode = "client" if s.topology in ("router", "router-proc") else "peer"
    listen = [zs.tcp_endpoint(0)] if mode == "peer" else []
    sess = zs.open_session(mode, listen, [endpoint], overrides=_overrides(s))
    pub = _publisher(sess, f"bench/{run}/w/{index}", s)
    pad = b"x" * REPLY_PAD
    done = threading.Event()
    lock = threading.Lock()
    peers_seen: dict[int, int] = {}  # tick -> answers of peers received
    pending = [None]  # tick waiting for peers (all-to-all only)

    work = _flock_step(s.flock) if s.kernel else None

    def answer(tick: int) -> None:
        if work is not None and tick > 0:
            work()
        pub.put(_HDR.pack(index, tick) + pad)

    def on_tick(sample: zenoh.Sample) -> None:
        _, tick = _HDR.unpack_from(sample.payload.to_bytes())
        if tick < 0:
            done.set()
            return
        if not s.all_to_all or tick == 0:
            answer(tick)
            return
        with lock:  # answer k once every peer's answer for k - 1 is in
            ready = peers_seen.get(tick - 1, 0) >= n - 1
            if not ready:
                pending[0] = tick
        if ready:
            answer(tick)

    def on_peer(sample: zenoh.Sample) -> None:
        w, tick = _HDR.unpack_from(sample.payload.to_bytes())
        if w == index:
            return
        with lock:
            peers_seen[tick] = c = peers_seen.get(tick, 0) + 1
            peers_seen.pop(tick - 3, None)
            go = c >= n - 1 and pending[0] == tick + 1
            if go:
                pending[0] = None
        if go:
            answer(tick + 1)

    subs = [_subscribe(sess, f"bench/{run}/tick", on_tick, s.recv)]
    if s.all_to_all:
        subs.append(_subscribe(sess, f"bench/{run}/w/*", on_peer, s.recv))
    token = sess.liveliness().declare_token(f"bench/{run}/alive/{index}")
    # stdin is a pipe from the coordinator: EOF means it is gone, whatever killed it
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    done.wait()
    token.undeclare()
    sess.close()


# ---------------------------------------------------------------- coordinator


class Barrier:
    """Coordinator side: count answers of the current tick, publish the next one."""

    def __init__(self, n: int, pub: zenoh.Publisher, chain: bool, extra: bytes = b"") -> None:
        self.n, self.pub, self.chain, self.extra = n, pub, chain, extra
        self.lock = threading.Lock()
        self.tick = 0
        self.seen = bytearray(n)
        self.count = 0
        self.deadline = float("inf")
        self.complete = threading.Event()  # tick self.tick fully answered
        self.stopped = threading.Event()

    def publish(self, tick: int) -> None:
        self.pub.put(_HDR.pack(-1, tick) + self.extra)

    def on_answer(self, sample: zenoh.Sample) -> None:
        w, tick = _HDR.unpack_from(sample.payload.to_bytes())
        with self.lock:
            if tick != self.tick or self.seen[w]:
                return
            self.seen[w] = 1
            self.count += 1
            if self.count < self.n:
                return
            if not self.chain or time.perf_counter() >= self.deadline:
                self.complete.set()
                return
            self._advance()
        self.publish(tick + 1)

    def _advance(self) -> None:
        self.tick += 1
        self.seen = bytearray(self.n)
        self.count = 0

    def next_tick(self) -> None:
        """Event mode: called from the main thread once ``complete`` is set."""
        with self.lock:
            self.complete.clear()
            self._advance()
            tick = self.tick
        self.publish(tick)


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), *args],
                            stdin=subprocess.PIPE)


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.stdin:
            with contextlib.suppress(OSError):
                p.stdin.close()
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(3)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _cpu_seconds(pids: list[int]) -> float:
    """user + system CPU time of these processes so far (from /proc)."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except (OSError, IndexError, ValueError):
            pass
    return total / os.sysconf("SC_CLK_TCK")


def measure(n: int, s: Settings, seconds: float,
            roles: dict[str, float] | None = None) -> tuple[float, float]:
    """(ticks/s, CPU ms per tick over all processes) of one barrier with ``n`` workers;
    `roles`, if given, receives the CPU ms per tick of the coordinator and of a worker (mean)."""
    run = f"b{os.getpid()}x{time.monotonic_ns() % 10**9}"
    port = zs.free_port()
    endpoint = zs.tcp_endpoint(port)
    if s.transport == "unix":
        endpoint = f"unixsock-stream//tmp/zb-{run}.sock"
    procs: list[subprocess.Popen] = []
    try:
        if s.topology == "router-proc":
            procs.append(_spawn(["--router", endpoint]))
            sess = zs.open_session("client", [], [endpoint], overrides=_overrides(s))
        elif s.topology == "router":
            sess = zs.open_session("router", [endpoint], overrides=_overrides(s))
        else:
            sess = zs.open_session("peer", [endpoint], overrides=_overrides(s))
        lsub, wait_alive = _watch_alive(sess, run, n)
        pub = _publisher(sess, f"bench/{run}/tick", s)
        chain = s.coord == "chain"
        bar = Barrier(n, pub, chain, b"y" * (REPLY_PAD * n) if s.bundle else b"")
        if s.coord == "channel":
            sub = sess.declare_subscriber(f"bench/{run}/w/*", zenoh.handlers.FifoChannel(4096))
        else:
            sub = _subscribe(sess, f"bench/{run}/w/*", bar.on_answer,
                             "direct" if s.recv == "direct" else "callback")
        for i in range(n):
            procs.append(_spawn(["--worker", str(i), "--n", str(n), "--run", run,
                                 "--endpoint", endpoint, *s.argv()]))
        wait_alive()

        if s.coord == "channel":
            pids = [os.getpid(), *(p.pid for p in procs)]
            return _measure_channel(sub, pub, n, seconds, lambda: _cpu_seconds(pids))
        # tick 0 until everyone answered it (covers subscription propagation), then warm up
        while not bar.complete.wait(0.05) and (not chain or bar.tick == 0):
            bar.publish(0)
        warm = time.perf_counter() + min(1.0, seconds / 3)
        pids = [os.getpid(), *(p.pid for p in procs)]
        start_tick, t0 = _run_until(bar, warm, chain)
        each0 = [_cpu_seconds([p]) for p in pids]
        end_tick, t1 = _run_until(bar, t0 + seconds, chain)
        each1 = [_cpu_seconds([p]) for p in pids]
        bar.publish(-1)
        del lsub
        ticks = max(end_tick - start_tick, 1)
        each = [1e3 * (b - a) / ticks for a, b in zip(each0, each1, strict=True)]
        if roles is not None:
            roles["coordinator"] = each[0]
            roles["worker"] = sum(each[1:]) / n
        return (end_tick - start_tick) / (t1 - t0), sum(each)
    finally:
        try:
            pub = sess.declare_publisher(f"bench/{run}/tick")
            pub.put(_HDR.pack(-1, -1))
            time.sleep(0.05)
            sess.close()
        except Exception:
            pass
        _stop(procs)


def _run_until(bar: Barrier, deadline: float, chain: bool) -> tuple[int, float]:
    """Drive the barrier until ``deadline``; returns (completed tick, time)."""
    if chain:
        with bar.lock:
            bar.deadline = deadline
            bar.complete.clear()
            restart = bar.count >= bar.n
            if restart:
                bar._advance()
                tick = bar.tick
        if restart:
            bar.publish(tick)
        bar.complete.wait(deadline - time.perf_counter() + 10)
        return bar.tick, time.perf_counter()
    while True:
        if not bar.complete.wait(10):
            raise RuntimeError("barrier stalled")
        now = time.perf_counter()
        if now >= deadline:
            return bar.tick, now
        bar.next_tick()


def _measure_channel(sub, pub: zenoh.Publisher, n: int, seconds: float,
                     cpu) -> tuple[float, float]:
    """Coordinator drains a FIFO handler in the main thread."""
    tick, got = 0, bytearray(n)
    count = 0
    t_warm = t0 = None
    start = time.perf_counter()
    pub.put(_HDR.pack(-1, 0))
    last_send = start
    ticks_at_t0 = 0
    while True:
        sample = sub.handler.try_recv() if tick == 0 else sub.handler.recv()
        if sample is None:
            if time.perf_counter() - last_send > 0.05:
                pub.put(_HDR.pack(-1, 0))
                last_send = time.perf_counter()
            time.sleep(0.001)
            continue
        w, k = _HDR.unpack_from(sample.payload.to_bytes())
        if k != tick or got[w]:
            continue
        got[w] = 1
        count += 1
        if count < n:
            continue
        now = time.perf_counter()
        if t_warm is None:
            t_warm = now + min(1.0, seconds / 3)
        elif t0 is None and now >= t_warm:
            t0, ticks_at_t0, cpu0 = now, tick, cpu()
        elif t0 is not None and now >= t0 + seconds:
            pub.put(_HDR.pack(-1, -1))
            ticks = tick - ticks_at_t0
            return ticks / (now - t0), 1e3 * (cpu() - cpu0) / max(ticks, 1)
        tick += 1
        got = bytearray(n)
        count = 0
        pub.put(_HDR.pack(-1, tick))


def codec_timings(n_agents: int = 24, reps: int = 20000) -> None:
    """Print encode/decode cost of the real messages (trailerflock.protocol.codec)."""
    import timeit

    from trailerflock.protocol.codec import decode, encode
    from trailerflock.protocol.messages import AgentState, Tick

    run = "bench-codec"
    st = AgentState(run, 3, 1234, 123.4, (1.0, 2.0, 0.1, 0.2, 0.5, 0.01, 0.02),
                    (0.1, 0.2, 0.3), tuple(range(n_agents)))
    bundle = Tick(run, 1234, 123.4, tuple(
        AgentState(run, i, 1234, 123.4, st.state, st.sigma, st.peer_ticks)
        for i in range(n_agents)))
    tick = Tick(run, 5, 0.5)
    planted = AgentState(run, 3, 1234, 123.4, st.state, st.sigma, st.peer_ticks,
                         plant=(0.1, 0.2, 0.3, 0.01, -0.02, 0.0))  # a robot unlike the model
    p_st, p_tick, p_bundle = encode(st), encode(tick), encode(bundle)
    p_planted = encode(planted)
    cases = [
        ("AgentState encode", lambda: encode(st), reps),
        ("AgentState decode",
         lambda: decode(p_st, expect=AgentState, run_id=run, n_agents=n_agents), reps),
        ("AgentState+plant decode",
         lambda: decode(p_planted, expect=AgentState, run_id=run, n_agents=n_agents), reps),
        ("Tick encode", lambda: encode(tick), reps),
        ("Tick decode", lambda: decode(p_tick, expect=Tick, run_id=run), reps),
        (f"Tick+{n_agents} states encode", lambda: encode(bundle), reps // 20),
        (f"Tick+{n_agents} states decode",
         lambda: decode(p_bundle, expect=Tick, run_id=run, n_agents=n_agents), reps // 20),
    ]
    print(f"# codec, n_agents={n_agents}: AgentState is {len(p_st)} bytes, "
          f"a {n_agents}-state Tick {len(p_bundle)} bytes")
    for name, fn, k in cases:
        best = min(timeit.repeat(fn, number=k, repeat=5)) / k
        print(f"{name:28s} {best * 1e6:8.2f} µs")


def router_main(endpoint: str) -> None:
    """A bare router process (topology router-proc)."""
    sess = zs.open_session("router", [endpoint])
    try:
        sys.stdin.read()  # until the coordinator goes away
    finally:
        sess.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12, 24])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--topology", choices=TOPOLOGIES, default="router")
    ap.add_argument("--recv", choices=RECV_MODES, default="callback")
    ap.add_argument("--coord", choices=COORD_MODES, default="chain")
    ap.add_argument("--congestion", choices=("block", "drop"), default="block")
    ap.add_argument("--express", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--lowlatency", action="store_true")
    ap.add_argument("--all-to-all", action="store_true",
                    help="workers also receive each other's answers and wait for them")
    ap.add_argument("--bundle", action="store_true",
                    help="each tick carries all N answers of the previous tick (N*200 bytes)")
    ap.add_argument("--transport", choices=("tcp", "unix"), default="tcp",
                    help="tcp on 127.0.0.1, or a unixsock-stream socket")
    ap.add_argument("--flock", type=int, default=6,
                    help="with --kernel: the flock's robots (6: arrowhead, else the grid flock)")
    ap.add_argument("--kernel", action="store_true",
                    help="workers integrate the arrowhead flock over H before each answer")
    ap.add_argument("--compare", action="store_true", help="vary one setting at a time")
    ap.add_argument("--codec", action="store_true", help="only time the message codec")
    ap.add_argument("--put-cost", action="store_true", help="time one put in its caller")
    ap.add_argument("--sink", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=1, help="interleaved rounds; prints medians")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--run", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--router", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    s = Settings(a.topology, a.recv, a.coord, a.express, a.congestion, a.lowlatency,
                 a.all_to_all, a.bundle, a.kernel, a.flock, a.transport)
    if a.router:
        router_main(a.router)
        return
    if a.worker is not None:
        worker(a.worker, a.n[0], a.run, a.endpoint, s)
        return
    if a.sink is not None:
        sink(a.sink, a.run, a.endpoint)
        return
    if a.put_cost:
        print("# one put of 700 bytes to N subscriber processes, about 2,000 puts/s")
        for n in a.n:
            for name, wall, thread, cpu in put_cost(n):
                print(f"N={n:3d}  {name:58s} {wall:7.1f} µs wall {thread:7.1f} µs thread CPU"
                      f" {cpu:7.1f} µs process CPU", flush=True)
        return
    if a.codec:
        codec_timings(max(a.n))
        return
    variants = [s]
    if a.compare:
        variants = [s, *_one_change(s)]
    print(f"# {os.cpu_count()} cpus, {a.seconds:g} s per point, {a.repeat} round(s)")
    results: dict[tuple[Settings, int], list[tuple[float, float]]] = {}
    for _round, v, n in itertools.product(range(a.repeat), variants, a.n):
        try:
            rate, cpu_ms = measure(n, v, a.seconds)
            results.setdefault((v, n), []).append((rate, cpu_ms))
            print(f"{v.label()}  N={n:3d}  {rate:8.0f} ticks/s  {cpu_ms:6.2f} cpu-ms/tick  "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
        except Exception as exc:
            print(f"{v.label()}  N={n:3d}  FAILED: {exc}", flush=True)
    if a.repeat > 1:
        print("# ticks/s: best, median (min-max); cpu-ms/tick: median. Other load on the machine"
              " only slows a point down, so 'best' estimates an idle machine.")
        for (v, n), rows in results.items():
            rates = [r for r, _ in rows]
            cpu_ms = statistics.median(c for _, c in rows)
            print(f"{v.label()}  N={n:3d}  best {max(rates):6.0f}  median "
                  f"{statistics.median(rates):6.0f} ({min(rates):.0f}-{max(rates):.0f})  "
                  f"{cpu_ms:6.2f} cpu-ms/tick")


def _watch_alive(sess: zenoh.Session, run: str, n: int):
    """(the liveliness subscriber, wait()): wait() returns once n worker processes of `run`
    have declared their token, and raises after 60 s naming how many did."""
    alive: set[str] = set()
    all_alive = threading.Event()

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(str(sample.key_expr))
        if len(alive) >= n:
            all_alive.set()

    def wait() -> None:
        if not all_alive.wait(60):
            raise RuntimeError(f"only {len(alive)}/{n} workers came up")

    sub = sess.liveliness().declare_subscriber(f"bench/{run}/alive/*", on_alive, history=True)
    return sub, wait


def sink(index: int, run: str, endpoint: str) -> None:
    """A process that subscribes to the ticks and does nothing with them (--put-cost)."""
    sess = zs.open_session("client", [], [endpoint])
    sub = sess.declare_subscriber(f"bench/{run}/tick", lambda _sample: None)
    token = sess.liveliness().declare_token(f"bench/{run}/alive/{index}")
    sys.stdin.read()
    del sub, token
    sess.close()


def _publishers(sess: zenoh.Session, key: str, run: str, data: bytes) -> list[tuple]:
    """(name, make the publisher, payload) of each variant --put-cost times."""
    return [
        ("plain express", lambda: zs.declare_fast_publisher(sess, key), data),
        ("plain, express off", lambda: sess.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, express=False), data),
        ("advanced, cache 1024", lambda: zs.declare_history_publisher(sess, key,
                                                                      keep=1024), data),
        ("advanced, cache 40000", lambda: zs.declare_history_publisher(sess, key,
                                                                       keep=40000), data),
        ("plain express, ZBytes made once", lambda: zs.declare_fast_publisher(sess, key),
         zenoh.ZBytes(data)),
        ("plain express, no subscriber", lambda: zs.declare_fast_publisher(
            sess, f"bench/{run}/nobody"), data),
    ]


def put_cost(n: int, puts: int = 4000, size: int = 700) -> list[tuple[str, float, float, float]]:
    """(variant, wall µs per put call, caller-thread CPU µs per put, process CPU µs per put)
    with n subscriber processes (see the module docstring)."""
    out = []
    for topology in ("router", "router-proc"):
        run = f"p{os.getpid()}x{time.monotonic_ns() % 10**9}"
        endpoint = zs.tcp_endpoint(zs.free_port())
        procs: list[subprocess.Popen] = []
        try:
            if topology == "router-proc":
                procs.append(_spawn(["--router", endpoint]))
                time.sleep(0.5)
                sess = zs.open_session("client", [], [endpoint])
            else:
                sess = zs.open_session("router", [endpoint])
            lsub, wait_alive = _watch_alive(sess, run, n)
            for i in range(n):
                procs.append(_spawn(["--sink", str(i), "--run", run, "--endpoint", endpoint]))
            wait_alive()
            time.sleep(0.3)
            key = f"bench/{run}/tick"
            data = b"x" * size
            variants = _publishers(sess, key, run, data)
            if topology == "router-proc":
                variants = variants[:1] + variants[2:3]
            for name, make, payload in variants:
                pub = make()
                for _ in range(200):
                    pub.put(payload)
                wall = thread = 0
                cpu0 = _cpu_seconds([os.getpid()])
                for _ in range(puts):
                    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                    pub.put(payload)
                    wall += time.perf_counter_ns() - t0
                    thread += time.thread_time_ns() - c0
                    time.sleep(0.0003)
                cpu = _cpu_seconds([os.getpid()]) - cpu0
                pub.undeclare()
                where = "router in the caller" if topology == "router" else "router process"
                out.append((f"{name} ({where})", wall / puts / 1e3, thread / puts / 1e3,
                            1e6 * cpu / puts))
            del lsub
            sess.close()
        finally:
            _stop(procs)
    return out


def _one_change(s: Settings) -> list[Settings]:
    from dataclasses import replace

    out = [replace(s, topology=t) for t in TOPOLOGIES if t != s.topology]
    out += [replace(s, recv=r) for r in RECV_MODES if r != s.recv]
    out += [replace(s, coord=c) for c in COORD_MODES if c != s.coord]
    out += [replace(s, express=not s.express), replace(s, lowlatency=not s.lowlatency)]
    out += [replace(s, transport="unix" if s.transport == "tcp" else "tcp")]
    out += [replace(s, congestion="drop" if s.congestion == "block" else "block")]
    return out


if __name__ == "__main__":
    main()
