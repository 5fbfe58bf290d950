"""Per-agent access control (deploy/acl.py): the generated files, and a run in which A3's and the
recorder's credentials try to speak for others while every process runs under its own user."""

from __future__ import annotations

import contextlib
import importlib.util
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import CLI, Launch, load_run
from test_deploy import DEPLOY, IDS, Procs, agent_cmd, assert_bitwise, resolved, world_cmd

from trailerflock import scenario as S
from trailerflock.protocol import codec, keys, session
from trailerflock.protocol.messages import AgentState, Stop, Tick

GENERATOR = DEPLOY / "acl.py"
EXAMPLE = DEPLOY / "acl" / "arrowhead"
EXAMPLE_DICTIONARY = "/etc/trailerflock/acl/credentials.txt"
LISTENER = Path(__file__).parent / "wire_programs" / "listener.py"


def _load_generator():
    spec = importlib.util.spec_from_file_location("deploy_acl", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


acl = _load_generator()


def generate(out: Path, scenario: str, *args: str) -> Path:
    """Run deploy/acl.py as a user would; returns the folder it wrote."""
    assert acl.main([scenario, "--out", str(out), *args]) == 0
    return out


# ---------------------------------------------------------------- the generated files


def test_committed_arrowhead_files_are_the_generators_output(tmp_path):
    out = generate(
        tmp_path / "acl", "arrowhead", "--example", "--dictionary-file", EXAMPLE_DICTIONARY
    )
    made = sorted(p.name for p in out.iterdir())
    assert made == sorted(p.name for p in EXAMPLE.iterdir())
    for name in made:
        assert (out / name).read_text() == (EXAMPLE / name).read_text(), name
    assert zenoh.Config.from_file(str(EXAMPLE / "router-acl.json5")) is not None


def _rules_of(section: dict, user: str) -> list[dict]:
    (policy,) = [p for p in section["policies"] if p["subjects"] == [user]]
    by_id = {r["id"]: r for r in section["rules"]}
    return [by_id[r] for r in policy["rules"]]


def _allowed(section: dict, user: str, flow: str, message: str) -> set[str]:
    return {
        ke
        for r in _rules_of(section, user)
        if flow in r["flows"] and message in r["messages"] and r["permission"] == "allow"
        for ke in r["key_exprs"]
    }


def test_rules_follow_the_scenarios_robot_ids_and_run_id():
    section = acl.access_control(["Z9", "B2", "Q"], "field-1")
    p = "trailerflock/field-1"
    assert section["default_permission"] == "deny"
    assert _allowed(section, "agent-B2", "ingress", "put") == {f"{p}/agent/1/state"}
    assert _allowed(section, "agent-B2", "ingress", "liveliness_token") == {f"{p}/alive/agent/1"}
    assert _allowed(section, "agent-Q", "ingress", "put") == {f"{p}/agent/2/state"}
    history = {f"{p}/{k}/@adv/**" for k in ("tick", "world/row", "world/stop", "world/obstacles")}
    readable = {f"{p}/tick", f"{p}/world/row", f"{p}/world/stop", f"{p}/world/obstacles",
                f"{p}/agent/*/state"}  # fmt: skip
    for reader in ("agent-B2", "recorder", "listener"):
        assert _allowed(section, reader, "ingress", "declare_subscriber") == readable | history
        assert _allowed(section, reader, "ingress", "query") == history  # the world's caches
        assert _allowed(section, reader, "egress", "reply") == readable | history
    for message in acl.ALL_MESSAGES:  # a listener reads and declares nothing of its own
        if message not in ("declare_subscriber", "query", "declare_liveliness_subscriber",
                           "liveliness_query"):  # fmt: skip
            assert not _allowed(section, "listener", "ingress", message), message
    tokens = _allowed(section, "agent-B2", "egress", "liveliness_token")
    assert tokens == {f"{p}/alive/world"} | history  # and the world's history publishers
    assert _allowed(section, "agent-B2", "egress", "declare_subscriber") == {f"{p}/**"}
    assert not _allowed(section, "recorder", "egress", "declare_subscriber")
    for message in ("put", "delete", "reply", "declare_queryable"):
        assert not _allowed(section, "recorder", "ingress", message), message
    assert _allowed(section, "recorder", "ingress", "liveliness_token") == {f"{p}/alive/recorder"}
    for message in acl.ALL_MESSAGES:
        for flow in ("ingress", "egress"):
            assert _allowed(section, "world", flow, message) == {f"{p}/**"} | history
    assert _allowed(acl.access_control(["Z9"]), "agent-Z9", "ingress", "put") == {
        "trailerflock/*/agent/0/state"
    }


def test_bad_ids_are_refused_with_the_field_named(tmp_path, capsys):
    with pytest.raises(acl.AclError, match="robot id 'A:1'"):
        acl.access_control(["A1", "A:1"])
    assert acl.main(["arrowhead", "--out", str(tmp_path / "x"), "--run-id", "a/b"]) == 2
    assert "acl: error: --run-id: invalid run id 'a/b'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "credentials.txt").write_text("agent-A1 no colon\n")
    assert acl.main(["arrowhead", "--out", str(tmp_path / "y")]) == 2
    assert "credentials.txt:1: not a user:password line" in capsys.readouterr().err


def test_passwords_are_random_kept_across_runs_and_private(tmp_path):
    out = generate(tmp_path / "acl", "arrowhead")
    first = acl.read_credentials(out / "credentials.txt")
    assert sorted(first) == sorted([f"agent-{r}" for r in IDS] + ["recorder", "listener", "world"])
    assert len(set(first.values())) == len(first)
    assert all(len(pw) >= 24 and not pw.startswith("change-me") for pw in first.values())
    generate(out, "arrowhead", "--run-id", "field-2")
    assert acl.read_credentials(out / "credentials.txt") == first
    assert f'"password": "{first["agent-A3"]}"' in (out / "client-agent-A3.json5").read_text()
    assert str((out / "credentials.txt").resolve()) in (out / "router-acl.json5").read_text()
    for path in out.iterdir():
        secret = path.name != "router-acl.json5"
        assert (path.stat().st_mode & 0o077 == 0) == secret, path.name


# ---------------------------------------------------------------- a run under access control


class Observer:
    """A world-side client (the world's credentials): every sample and token of every run."""

    def __init__(self, zs: zenoh.Session, run_id: str):
        self.run_id = run_id
        self.cond = threading.Condition()
        self.samples: list[tuple[str, bytes]] = []
        self.tokens: list[tuple[str, bool]] = []
        self.deleted: list[str] = []
        self.tick = -1
        self.subs = [
            zs.declare_subscriber("trailerflock/*/**", self._on_sample),
            zs.liveliness().declare_subscriber("trailerflock/*/**", self._on_token, history=True),
        ]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if sample.kind == zenoh.SampleKind.DELETE:
            with self.cond:
                self.deleted.append(key)
            return
        tick = None
        if key == keys.tick_key(self.run_id):
            tick = codec.decode(payload, expect=Tick, run_id=self.run_id).tick
        with self.cond:
            self.samples.append((key, payload))
            if tick is not None:
                self.tick = max(self.tick, tick)
            self.cond.notify_all()

    def _on_token(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.tokens.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            self.cond.notify_all()

    def wait(self, predicate, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)

    def got(self, key: str, payload: bytes) -> bool:
        return (key, payload) in self.samples

    def token_seen(self, key: str, alive: bool) -> bool:
        return (key, alive) in self.tokens


def client(endpoint: str, config: Path) -> zenoh.Session:
    return session.open_session("client", connect=[endpoint], config_file=config)


def forged_state(sc: S.Scenario, run_id: str, index: int, tick: int) -> bytes:
    """A well-formed state for robot `index` at `tick`, 0.5 m off: taken in, it would show."""
    state = [float(v) for v in sc.start_state()[index]]
    state[0] += 0.5
    msg = AgentState(run_id, index, tick, tick * sc.H, tuple(state), (0.0,) * 3, (tick,) * sc.n)
    return codec.encode(msg)


def attack(
    imp: zenoh.Session,
    rec: zenoh.Session,
    observer: Observer,
    sc: S.Scenario,
    run_id: str,
    tick: int,
) -> list[tuple[str, bytes]]:
    """A3's credentials (`imp`) and the recorder's (`rec`) put and declare tokens as others.

    Fenced by what A3 may do, in a run nobody runs: a put on its own state key and its own
    token, seen by the observer before and after (one link keeps order), so a forged message
    that got through would have reached the observer by the time the second fence did. Asserts
    that no forged token appeared; returns the forged (key, payload) pairs."""
    fence_run = f"fence-{run_id}"
    fence_key = keys.state_key(fence_run, 2)
    fence_token_key = keys.liveliness_key(fence_run, "agent", 2)
    before, after = f"before {tick}".encode(), f"after {tick}".encode()
    # the observer's subscription reaches the router over another link than imp's put: repeat
    # the first fence until it is seen (a put that overtook the subscription is lost)
    for _ in range(50):
        imp.put(fence_key, before)
        if observer.wait(lambda: observer.got(fence_key, before), timeout=0.2):
            break
    fence_token = imp.liveliness().declare_token(fence_token_key)
    assert observer.wait(lambda: observer.got(fence_key, before))
    assert observer.wait(lambda: observer.token_seen(fence_token_key, True))
    seen_before = len(observer.tokens)
    stop = codec.encode(Stop(run_id, tick, tick * sc.H, "converged", "forged"))
    puts = [
        (imp, keys.state_key(run_id, 1), forged_state(sc, run_id, 1, tick)),  # A3 as A2
        (imp, keys.stop_key(run_id), stop),  # A3 as the world
        (imp, keys.tick_key(run_id), codec.encode(Tick(run_id, tick + 1, (tick + 1) * sc.H))),
        (rec, keys.state_key(run_id, 0), forged_state(sc, run_id, 0, tick)),  # recorder as A1
        (rec, keys.stop_key(run_id), stop),
    ]
    for zs, key, payload in puts:
        zs.put(key, payload)
    imp.delete(keys.state_key(run_id, 1))
    token_keys = [  # A2's, a seventh agent's, and A1's
        (imp, keys.liveliness_key(run_id, "agent", 1)),
        (imp, keys.liveliness_key(run_id, "agent", sc.n)),
        (rec, keys.liveliness_key(run_id, "agent", 0)),
    ]
    tokens = [zs.liveliness().declare_token(key) for zs, key in token_keys]
    imp.put(fence_key, after)
    fence_token.undeclare()
    assert observer.wait(lambda: observer.got(fence_key, after))
    assert observer.wait(lambda: observer.token_seen(fence_token_key, False))
    appeared = {key for key, alive in observer.tokens[seen_before:] if alive}
    assert not appeared & {key for _, key in token_keys}, appeared
    for token in tokens:
        token.undeclare()
    return [(key, payload) for _, key, payload in puts]


def test_impostors_are_denied_and_the_run_is_unchanged(tmp_path):
    """World = router with the generated ACL; agents and recorder each under their own user.
    Before the start and mid-run, A3's credentials put as A2 and as the world, delete A2's key,
    and declare A2's and a seventh agent's tokens; the recorder's put as A1 and declare A1's
    token. The world side receives none of it; the run equals the in-process reference."""
    t_max, run_id = 30.0, keys.new_run_id()
    scenario = resolved(tmp_path, t_max)
    sc = S.load(scenario)
    conf = generate(tmp_path / "acl", str(scenario))
    endpoint = session.tcp_endpoint(session.free_port())
    out = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    sessions: list[zenoh.Session] = []
    forged: list[tuple[str, bytes]] = []

    def as_user(user: str) -> list[str]:
        return ["--connect", endpoint, "--zenoh-config", str(conf / f"client-{user}.json5")]

    try:
        router = ["--listen", endpoint, "--zenoh-config", str(conf / "router-acl.json5")]
        wait = ["--expect-recorder", "--startup-timeout", "40"]
        world = procs.start("world", world_cmd(run_id, scenario, out, *router, *wait))
        procs.wait_line("world", "^READY")
        watcher, imp, rec = (
            client(endpoint, conf / f"client-{user}.json5")
            for user in ("world", "agent-A3", "recorder")
        )
        sessions += [watcher, imp, rec]
        observer = Observer(watcher, run_id)
        forged += attack(imp, rec, observer, sc, run_id, 0)
        record = [*CLI, "record", "--run-id", run_id, "--scenario", str(scenario)]
        procs.start("recorder", [*record, "--out", str(out), *as_user("recorder")])
        agents = [
            procs.start(f"agent-{rid}", agent_cmd(run_id, rid, scenario, *as_user(f"agent-{rid}")))
            for rid in IDS
        ]
        assert observer.wait(lambda: observer.tick >= 20, timeout=60), procs.log("world")
        forged += attack(imp, rec, observer, sc, run_id, observer.tick)
        attacked_at = observer.tick
        world.wait(timeout=60)
        codes = [a.wait(timeout=30) for a in agents]
        assert all(c in (0, 3) for c in codes), (codes, procs.log("agent-A1"))
        assert procs.procs["recorder"].wait(timeout=30) == 0, procs.log("recorder")
    finally:
        for zs in sessions:
            with contextlib.suppress(Exception):
                zs.close()
        procs.kill()
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max", (summary["reason"], procs.log("world"))
    assert summary["ticks"] > attacked_at + 50, (summary["ticks"], attacked_at)
    assert_bitwise(arrays, t_max)
    assert summary["dropped_messages"] == {}, summary["dropped_messages"]
    leaked = [(k, p[:40]) for k, p in forged if observer.got(k, p)]
    assert not leaked, leaked
    assert not observer.deleted, observer.deleted
    assert (out / "recording.rrd").stat().st_size > 0


# ---------------------------------------------------------------- trailerflock run --acl


def test_run_with_acl_authenticates_every_process_and_equals_in_process(tmp_path):
    """`trailerflock run --acl DIR`: the world routes with DIR's router config and every agent
    and the recorder connect with their own credentials; the run is the in-process run bit for
    bit. Meanwhile the run's router refuses a client with a wrong password or none, and takes the
    recorder's credentials (a router without the ACL would refuse those too). A listener with the
    listener's credentials joins mid-run and gets every row from 0, bit for bit."""
    t_max = 400.0  # 4000 ticks: the run still goes on while the clients are tried
    conf = generate(tmp_path / "acl", "arrowhead")
    good = conf / "client-recorder.json5"
    bad = tmp_path / "wrong-password.json5"
    text = good.read_text()
    password = re.search(r'"password": "([^"]+)"', text).group(1)
    bad.write_text(text.replace(password, password + "-wrong"))
    out = tmp_path / "run"
    # --linger: the listener may still be reading the history when the run is over
    run = Launch(["arrowhead", "--t-max", repr(t_max), "--acl", str(conf), "--linger", "60"], out)
    try:
        endpoint = run.info()["endpoint"]
        run.wait_tick(20)
        rows = tmp_path / "rows.npz"
        listener = subprocess.Popen(
            [sys.executable, str(LISTENER), str(out / "run.json"), "--out", str(rows),
             "--zenoh-config", str(conf / "client-listener.json5"), "--timeout", "60"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        session.open_session("client", connect=[endpoint], config_file=good).close()
        for config in (bad, None):  # a wrong password, and no credentials at all
            with pytest.raises(zenoh.ZError):
                session.open_session(
                    "client", connect=[endpoint], config_file=config, connect_timeout=1
                )
        assert run.proc.poll() is None, "the run ended before the checks: make t_max longer"
        _, listened = listener.communicate(timeout=180)
        assert listener.returncode == 0, listened
        run.proc.send_signal(signal.SIGTERM)  # the world stops lingering
        rc, _, err = run.wait(timeout=120)
    finally:
        with contextlib.suppress(NameError):
            listener.kill()
        run.cleanup()
    assert rc == 1 and "Traceback" not in err, err  # t_max is not `converged`
    arrays, summary = load_run(out)
    assert summary["outcome"] == "t_max" and summary["dropped_messages"] == {}, summary
    assert_bitwise(arrays, t_max)
    assert (out / "recording.rrd").stat().st_size > 0
    assert not run.leftovers()
    got = np.load(rows)
    assert got["ticks"].tolist() == list(range(summary["ticks"] + 1))
    assert got["state"].tobytes() == arrays["state"].tobytes()


def test_run_with_acl_refuses_a_folder_without_every_robots_config(tmp_path):
    conf = generate(tmp_path / "acl", "arrowhead")
    (conf / "client-agent-A4.json5").unlink()
    out = tmp_path / "run"
    done = subprocess.run([*CLI, "run", "arrowhead", "--acl", str(conf), "--out", str(out)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"trailerflock: error: --acl {conf}: client-agent-A4.json5 is missing"
        f" (deploy/acl.py SCENARIO --out {conf} writes one for every robot of the scenario)"
    ]
    assert not out.exists()
