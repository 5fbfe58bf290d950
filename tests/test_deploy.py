"""Deploy paths (deploy/): a separate router, the network-namespace testbed with real delay,
loopback-only defaults, TLS between hosts and password authentication.

System tools: `ip` (iproute2) and openssl; a test whose tool is missing skips with its install
line, or fails when CI is set (`need_tool` in tests/helpers.py). The network-namespace tests also
need root and a kernel that allows namespaces, veth and bridges; without those they skip."""

from __future__ import annotations

import contextlib
import ipaddress
import itertools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import CLI, Launch, apt, load_run, need_tool

from trailerflock import scenario as S
from trailerflock.experiment import inprocess
from trailerflock.protocol import codec, keys, session
from trailerflock.protocol.messages import AgentState

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
IDS = S.load("arrowhead").ids


# ---------------------------------------------------------------- helpers


def reference(t_max: float) -> dict[str, np.ndarray]:
    return inprocess.run(S.load("arrowhead").with_overrides(t_max=t_max)).arrays


def assert_bitwise(arrays: dict, t_max: float) -> None:
    ref = reference(t_max)
    for key in ("state", "sigma", "lyapunov", "t"):
        assert np.array_equal(arrays[key], ref[key]), key


def resolved(tmp_path: Path, t_max: float) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(S.to_toml(S.load("arrowhead").with_overrides(t_max=t_max)))
    return path


class Procs:
    """Child processes of one test, each logging to a file; `kill()` ends them all by PID."""

    def __init__(self, logs: Path):
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        with open(self.logs / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def wait_line(self, name: str, pattern: str, timeout: float = 60.0) -> str:
        """The first log line of `name` matching `pattern` (the process must stay alive)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.log(name).splitlines():
                if re.search(pattern, line):
                    return line
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{name}: no line matching {pattern!r}:\n{self.log(name)}")

    def kill(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                proc.wait()


def assert_agents_ended(agents: list[subprocess.Popen], procs: Procs) -> None:
    """Every agent exits by itself once the world is done: 0 when it got the Stop, 3 when the
    world's liveliness token vanished first (the token's undeclaration travels on Zenoh's
    control priority and can overtake the Stop sample)."""
    codes = [a.wait(timeout=30) for a in agents]
    assert all(c in (0, 3) for c in codes), (codes, procs.log("agent-A1"))


def world_cmd(run_id: str, scenario: Path | str, out: Path, *extra: str) -> list[str]:
    cmd = [*CLI, "world", "--run-id", run_id, "--scenario", str(scenario), "--out", str(out)]
    return [*cmd, "--quiet", *extra]


def agent_cmd(run_id: str, rid: str, scenario: Path, *extra: str) -> list[str]:
    return [*CLI, "agent", "--run-id", run_id, "--id", rid, "--scenario", str(scenario), *extra]


def _decode_address(hexaddr: str) -> str:
    host = hexaddr.split(":")[0]
    raw = bytes.fromhex(host)
    # /proc/net/tcp{,6} prints each 32-bit word in host (little-endian) order
    raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(raw))


def listening_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, address, port) of every listening TCP and bound UDP socket of `pid`."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    found = []
    for proto, state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == state and f[9] in inodes:
                found.append((proto, _decode_address(f[1]), int(f[1].split(":")[1], 16)))
    return found


def host_addresses() -> list[str]:
    """This machine's non-loopback IPv4 addresses (from `ip`)."""
    ip = need_tool("ip", shutil.which("ip"), apt("iproute2"))
    out = subprocess.run([ip, "-o", "-4", "addr", "show"], capture_output=True, text=True)
    addrs = re.findall(r"\binet (\d+\.\d+\.\d+\.\d+)/", out.stdout)
    return [a for a in addrs if not ipaddress.ip_address(a).is_loopback]


def connect_result(host: str, port: int, netns: str | None = None) -> str:
    """'connected', or the error name, of a TCP connect to host:port (from `netns` if given)."""
    code = (
        "import socket, sys\n"
        "s = socket.socket(); s.settimeout(2)\n"
        "try:\n    s.connect((sys.argv[1], int(sys.argv[2]))); print('connected')\n"
        "except OSError as e:\n    print(type(e).__name__)\n"
    )
    cmd = [sys.executable, "-c", code, host, str(port)]
    if netns:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout.strip()


# ---------------------------------------------------------------- network namespaces


def _netns_problem() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "no `ip` command"  # the `netns` fixture's need_tool reports it
    name = f"tfprobe{os.getpid()}"
    steps = [
        ["ip", "netns", "add", name],
        ["ip", "-n", name, "link", "add", "br0", "type", "bridge"],
        ["ip", "link", "add", "name", "v0", "netns", name, "type", "veth", "peer", "name", "v1",
         "netns", name],
    ]  # fmt: skip
    try:
        for cmd in steps:
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode:
                return f"kernel refuses `{' '.join(cmd)}`: {r.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


NETNS_PROBLEM = _netns_problem()


@pytest.fixture
def netns() -> None:
    """Network namespaces: `ip` is a tool (need_tool); root and the kernel are not installable,
    so without them the test skips, under CI too."""
    need_tool("ip", shutil.which("ip"), apt("iproute2"))
    if NETNS_PROBLEM:
        pytest.skip(NETNS_PROBLEM)


needs_netns = pytest.mark.usefixtures("netns")
if NETNS_PROBLEM and shutil.which("ip"):
    print(f"test_deploy: network-namespace tests skipped: {NETNS_PROBLEM}", file=sys.stderr)
_tags = itertools.count()


def our_namespaces(tag: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(f"{tag}-")]


def remove_namespaces(tag: str) -> list[str]:
    """Delete namespaces named TAG-* (killing what runs inside); returns what was left over."""
    left = our_namespaces(tag)
    for ns in left:
        pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout
        for pid in pids.split():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid), signal.SIGKILL)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    return left


def run_testbed(tmp_path: Path, *args: str, timeout: float = 150.0) -> tuple[dict, dict, dict]:
    """Run deploy/netns-testbed.sh; returns (arrays, summary, testbed.json)."""
    tag = f"t{os.getpid() % 100000}x{next(_tags)}"
    out = tmp_path / f"testbed-{tag}"
    cmd = ["bash", str(DEPLOY / "netns-testbed.sh"), "--python", sys.executable, "--tag", tag,
           "--out", str(out), *args]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        output = proc.communicate(timeout=timeout)[0].decode(errors="replace")
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # its EXIT trap stops the run and removes the namespaces
        output = proc.communicate(timeout=30)[0].decode(errors="replace")
        raise AssertionError(f"testbed timed out:\n{output}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        left = remove_namespaces(tag)
    assert not left, f"namespaces left behind: {left}"
    assert (out / "summary.json").exists(), output
    arrays, summary = load_run(out)
    return arrays, summary, json.loads((out / "testbed.json").read_text())


# ---------------------------------------------------------------- a separate router


def test_run_through_a_separate_router_equals_inprocess(tmp_path):
    """`trailerflock router` on its own; world and agents both connect to it; a stranger on the
    router publishing for agents that are not in the scenario is dropped and counted."""
    t_max, run_id = 20.0, keys.new_run_id()
    scenario = resolved(tmp_path, t_max)
    endpoint = session.tcp_endpoint(session.free_port())
    out = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    try:
        procs.start("router", [*CLI, "router", "--listen", endpoint])
        procs.wait_line("router", "listening on")
        world = procs.start("world", world_cmd(run_id, scenario, out, "--connect", endpoint))
        procs.wait_line("world", "^READY")
        stranger = session.open_session("client", connect=[endpoint])
        try:
            fake = AgentState(run_id, 6, 1, 0.1, (0.0,) * 7, (0.0,) * 3, (0,) * 7)
            for _ in range(10):
                stranger.put(keys.state_key(run_id, 6), codec.encode(fake))
                stranger.put(f"{keys.run_prefix(run_id)}/agent/A7/state", codec.encode(fake))
                time.sleep(0.03)
        finally:
            stranger.close()
        agents = [
            procs.start(f"agent-{rid}", agent_cmd(run_id, rid, scenario, "--connect", endpoint))
            for rid in IDS
        ]
        world.wait(timeout=150)
        assert_agents_ended(agents, procs)
    finally:
        procs.kill()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", procs.log("world")
    assert_bitwise(arrays, t_max)
    assert summary["dropped_messages"].get("unknown_agent", 0) >= 10, summary["dropped_messages"]


def test_delay_proxy_delays_each_direction_and_keeps_the_bytes(tmp_path):
    """deploy/delay_proxy.py on loopback in front of an echo server: a round trip costs at
    least 2 x the delay, and 1 MiB comes back intact and in order."""
    server = socket.create_server(("127.0.0.1", 0))
    upstream = server.getsockname()[1]

    def echo() -> None:
        conn, _ = server.accept()
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=echo, daemon=True).start()
    port = session.free_port()
    procs = Procs(tmp_path / "logs")
    try:
        procs.start("proxy", [sys.executable, str(DEPLOY / "delay_proxy.py"), "--listen",
                              f"127.0.0.1:{port}", "--upstream", f"127.0.0.1:{upstream}",
                              "--delay-ms", "30"])  # fmt: skip
        procs.wait_line("proxy", "^LISTENING")
        with socket.create_connection(("127.0.0.1", port), timeout=10) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rtts = []
            for _ in range(3):
                t0 = time.perf_counter()
                c.sendall(b"ping")
                assert c.recv(16) == b"ping"
                rtts.append(time.perf_counter() - t0)
            blob = os.urandom(1 << 20)
            threading.Thread(target=c.sendall, args=(blob,), daemon=True).start()
            got = bytearray()
            while len(got) < len(blob):
                got += c.recv(1 << 16)
        assert min(rtts) >= 0.060, rtts
        assert bytes(got) == blob
    finally:
        procs.kill()
        server.close()


# ---------------------------------------------------------------- the netns testbed


@needs_netns
def test_netns_testbed_zero_delay_equals_inprocess(tmp_path):
    arrays, summary, bed = run_testbed(tmp_path, "--t-max", "20")
    assert summary["outcome"] == "t_max"
    assert bed["hosts"] == 6 and bed["connect"] == "tcp/10.77.0.1:7447"
    assert bed["shaping"] == "none"
    assert_bitwise(arrays, 20.0)


@needs_netns
def test_netns_testbed_delay_raises_the_age_of_peer_information(tmp_path):
    """Free-running at 5x real time (20 ms per tick): 20 ms each way between agent and world
    is about two ticks more age of the peer states an agent uses."""
    common = ("--t-max", "10", "--realtime", "5", "--agents", "3")
    a0, s0, _ = run_testbed(tmp_path, *common, "--delay-ms", "0")
    a20, s20, bed = run_testbed(tmp_path, *common, "--delay-ms", "20")
    assert bed["shaping"] in ("netem", "proxy") and bed["delay_ms"] == 20
    for s, a in ((s0, a0), (s20, a20)):
        assert s["outcome"] == "t_max" and s["ticks"] == 100, s["reason"]
        assert np.all(np.isfinite(a["state"]))
    age0, age20 = s0["peer_age_ticks"], s20["peer_age_ticks"]
    assert age20["median"] > age0["median"], (age0, age20)
    assert a20["peer_age"][1:].mean() > a0["peer_age"][1:].mean() + 0.5, (age0, age20)


@needs_netns
def test_netns_testbed_cleans_up_when_stopped_mid_run(tmp_path):
    tag = f"t{os.getpid() % 100000}x{next(_tags)}"
    out = tmp_path / "stopped"
    cmd = ["bash", str(DEPLOY / "netns-testbed.sh"), "--python", sys.executable, "--tag", tag,
           "--out", str(out), "--t-max", "1000"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            with contextlib.suppress(OSError, ValueError, KeyError):
                if json.loads((out / "progress.json").read_text())["tick"] >= 5:
                    break
            time.sleep(0.1)
        assert proc.poll() is None, "the testbed ended early"
        assert len(our_namespaces(tag)) == 7
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 143
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        left = remove_namespaces(tag)
    assert not left, f"namespaces left behind: {left}"
    run_id = json.loads((out / "testbed.json").read_text())["run_id"]
    running = []
    for d in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError):
            if run_id.encode() in (d / "cmdline").read_bytes():
                running.append(d.name)
    assert not running, f"processes of run {run_id} left behind: {running}"
    _, summary = load_run(out)
    assert summary["outcome"] == "interrupted" and summary["ticks"] >= 5


# ---------------------------------------------------------------- loopback by default


def test_world_and_run_listen_on_loopback_only_by_default(tmp_path):
    procs = Procs(tmp_path / "logs")
    launch = Launch(["arrowhead", "--no-record", "--t-max", "500"], tmp_path / "run")
    try:
        world = procs.start("world", world_cmd(keys.new_run_id(), "arrowhead", tmp_path / "w"))
        procs.wait_line("world", "^READY")
        info = launch.info()
        launch.wait_tick(1)
        assert session.is_loopback_endpoint(info["endpoint"]), info
        for pid in (world.pid, info["pids"]["world"]):
            socks = listening_sockets(pid)
            assert socks and all(addr == "127.0.0.1" for _, addr, _ in socks), socks
            for addr in host_addresses():
                for proto, _, port in socks:
                    if proto == "tcp":
                        assert connect_result(addr, port) != "connected", (addr, port)
    finally:
        procs.kill()
        launch.proc.send_signal(signal.SIGINT)  # the launcher stops its children itself
        launch.wait(timeout=60)
    assert not launch.leftovers()


def test_non_loopback_listen_in_a_config_file_needs_allow_remote(tmp_path):
    config = tmp_path / "open.json5"
    config.write_text(f'{{ listen: {{ endpoints: ["tcp/0.0.0.0:{session.free_port()}"] }} }}')
    r = subprocess.run([*CLI, "router", "--config", str(config)], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode != 0 and "RemoteEndpointError" in r.stderr, r.stderr


@needs_netns
def test_router_and_world_defaults_refuse_other_hosts(tmp_path):
    """In a namespace pair joined by a veth link: the router and the world started without
    --listen accept nothing on 10.77.0.1, a router given --listen tcp/10.77.0.1:7450 does."""
    tag = f"t{os.getpid() % 100000}x{next(_tags)}"
    host, other = f"{tag}-h", f"{tag}-o"
    procs = Procs(tmp_path / "logs")
    try:
        veth = ["name", "eth0", "netns", host, "type", "veth", "peer", "name", "eth0"]
        setup = [
            ["netns", "add", host],
            ["netns", "add", other],
            ["link", "add", *veth, "netns", other],
            ["-n", host, "addr", "add", "10.77.0.1/24", "dev", "eth0"],
            ["-n", other, "addr", "add", "10.77.0.2/24", "dev", "eth0"],
        ]
        setup += [["-n", ns, "link", "set", dev, "up"] for ns in (host, other)
                  for dev in ("lo", "eth0")]  # fmt: skip
        for cmd in setup:
            subprocess.run(["ip", *cmd], check=True, capture_output=True)
        inside = ["ip", "netns", "exec", host]
        router = procs.start("router", [*inside, *CLI, "router"])
        world = procs.start("world", [*inside, *world_cmd("defaults", "arrowhead", tmp_path)])
        explicit = [*inside, *CLI, "router", "--listen", "tcp/10.77.0.1:7450"]
        procs.start("explicit", explicit)
        procs.wait_line("router", "listening on tcp/127.0.0.1:7447")
        procs.wait_line("world", "^READY")
        procs.wait_line("explicit", "listening on tcp/10.77.0.1:7450")
        for proc in (router, world):
            socks = listening_sockets(proc.pid)
            assert socks and all(addr == "127.0.0.1" for _, addr, _ in socks), socks
            for proto, _, port in socks:
                if proto == "tcp":
                    assert connect_result("10.77.0.1", port, other) == "ConnectionRefusedError"
        assert connect_result("10.77.0.1", 7450, other) == "connected"
        assert "beyond loopback" in procs.log("explicit")
    finally:
        procs.kill()
        remove_namespaces(tag)
    assert not our_namespaces(tag)


# ---------------------------------------------------------------- TLS and passwords


def _configs(tmp_path: Path, replacements: dict[str, str], *names: str) -> list[Path]:
    out = []
    for name in names:
        text = (DEPLOY / name).read_text()
        for old, new in replacements.items():
            text = text.replace(old, new)
        path = tmp_path / Path(name).name
        path.write_text(text)
        out.append(path)
    return out


def test_tls_router_and_agents_complete_a_run(tmp_path):
    need_tool("openssl", shutil.which("openssl"), apt("openssl"))
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "tls" / "make-certs.sh"), str(certs), "IP:127.0.0.1",
                    "DNS:localhost"], check=True, capture_output=True)  # fmt: skip
    router_cfg, client_cfg = _configs(
        tmp_path, {"/etc/trailerflock/tls/": f"{certs}/"},
        "tls/router-tls.json5", "tls/client-tls.json5",
    )  # fmt: skip
    port = session.free_port()
    t_max, run_id = 5.0, keys.new_run_id()
    scenario = resolved(tmp_path, t_max)
    tls = ["--connect", f"tls/localhost:{port}", "--zenoh-config", str(client_cfg)]
    out = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    try:
        procs.start("router", [*CLI, "router", "--config", str(router_cfg), "--listen",
                               f"tls/127.0.0.1:{port}"])  # fmt: skip
        procs.wait_line("router", "listening on")
        with pytest.raises(zenoh.ZError):  # plain TCP does not get in
            session.open_session("client", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout=1)
        world = procs.start("world", world_cmd(run_id, scenario, out, *tls))
        procs.wait_line("world", "^READY")
        agents = [procs.start(f"agent-{r}", agent_cmd(run_id, r, scenario, *tls)) for r in IDS]
        world.wait(timeout=120)
        assert_agents_ended(agents, procs)
    finally:
        procs.kill()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", procs.log("world")
    assert_bitwise(arrays, t_max)


def test_wrong_password_is_refused_and_the_world_names_the_agent(tmp_path):
    credentials = tmp_path / "credentials.txt"
    credentials.write_text("agent:right-one\nrouter:router-pw\n")
    replace = {"/etc/trailerflock/auth/credentials.txt": str(credentials),
               "change-me-agent": "right-one"}  # fmt: skip
    router_cfg, good_cfg = _configs(
        tmp_path, replace, "auth/router-auth.json5", "auth/client-auth.json5"
    )
    bad_cfg = tmp_path / "bad-auth.json5"
    bad_cfg.write_text(good_cfg.read_text().replace("right-one", "wrong-one"))
    endpoint = session.tcp_endpoint(session.free_port())
    run_id, scenario = keys.new_run_id(), resolved(tmp_path, 5.0)
    out = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    try:
        world = procs.start("world", world_cmd(
            run_id, scenario, out, "--listen", endpoint, "--zenoh-config", str(router_cfg),
            "--startup-timeout", "15",
        ))  # fmt: skip
        procs.wait_line("world", "^READY")
        for rid in IDS:
            cfg = bad_cfg if rid == "A6" else good_cfg
            procs.start(f"agent-{rid}", agent_cmd(
                run_id, rid, scenario, "--connect", endpoint, "--zenoh-config", str(cfg),
                "--connect-timeout", "2",
            ))  # fmt: skip
        refused = procs.procs["agent-A6"]
        assert refused.wait(timeout=60) != 0
        world.wait(timeout=60)
    finally:
        procs.kill()
    assert "Unable to connect" in procs.log("agent-A6"), procs.log("agent-A6")
    _, summary = load_run(out)
    assert summary["outcome"] == "agent_timeout", summary["reason"]
    assert summary["ticks"] == 0
    assert re.search(r"from A6 within 15 s", summary["reason"]), summary["reason"]
