"""An external agent of a trailerflock run, written from docs/wire.md alone (zenoh, msgpack,
numpy, the standard library).

    python external_agent.py JOIN_JSON [--robot A3] [--log states.npz] [--gain K]
                             [--pause-at K --paused-file P --resume-file R]

JOIN_JSON is a run.json with an "external" entry (or a file holding the entry itself): index,
endpoint, run_id, wire, n, H, dt, start (7 floats), scenario (the path of scenario.toml, for the
tractor length L1), optionally schema, zenoh_config and the keys. The program takes robot
`index`'s place: it drives its robot with its own damping law sigma = -K (v, omega1, omega2),
integrated with classical RK4 at dt on the kinodynamics of docs/model.md §1, and answers every
Tick k with its state for tick k + 1. `--log` writes every state it published (ticks (K,),
state (K, 7), sigma (K, 3)). Exit 0 on the world's Stop, 3 when the world is lost or nothing
is heard for --idle-timeout s. `--pause-at K` holds the answer to Tick K (the run waits, up to
its agent timeout) until the file --resume-file exists, touching --paused-file meanwhile.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
import tomllib
from pathlib import Path

import msgpack
import numpy as np
import zenoh

SCHEMA = 3
F8, I4 = np.dtype("<f8"), np.dtype("<i4")
START_REPEAT_S = 0.25
WORLD_GRACE_S = 1.0
TICK_KEYS = {"type", "schema", "run_id", "tick", "t", "states"}
STOP_KEYS = {"type", "schema", "run_id", "tick", "t", "outcome", "reason", "states", "announced"}
BLOCK_KEYS = {"agent", "tick", "t", "state", "sigma"}


class Drop(Exception):
    """A payload this program does not read; the message is its reason."""


# ---------------------------------------------------------------- the robot (model.md §1)


def deriv(s: np.ndarray, sigma: np.ndarray, half_l1: float) -> np.ndarray:
    """d/dt of (x, y, theta1, theta2, v, omega1, omega2) under accelerations sigma."""
    x, y, th1, th2, v, w1, w2 = s
    return np.array([
        v * math.cos(th1) - half_l1 * w1 * math.sin(th1),
        v * math.sin(th1) + half_l1 * w1 * math.cos(th1),
        w1, w2, sigma[0], sigma[1], sigma[2],
    ])  # fmt: skip


def law(s: np.ndarray, gain: float) -> np.ndarray:
    """The damping law: sigma = -K (v, omega1, omega2)."""
    return -gain * s[4:7]


def period(s: np.ndarray, H: float, dt: float, half_l1: float, gain: float) -> np.ndarray:
    """The state after H: RK4 steps of dt, the law evaluated at every stage."""
    for _ in range(int(round(H / dt))):
        k1 = deriv(s, law(s, gain), half_l1)
        a = s + 0.5 * dt * k1
        k2 = deriv(a, law(a, gain), half_l1)
        b = s + 0.5 * dt * k2
        k3 = deriv(b, law(b, gain), half_l1)
        c = s + dt * k3
        k4 = deriv(c, law(c, gain), half_l1)
        s = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


# ---------------------------------------------------------------- the wire


def agent_state(run_id, index, tick, t, state, sigma, peer_ticks) -> bytes:
    return msgpack.packb({
        "type": "agent_state", "schema": SCHEMA, "run_id": run_id,
        "agent": index, "tick": tick, "t": float(t),
        "state": np.asarray(state, F8).tobytes(), "sigma": np.asarray(sigma, F8).tobytes(),
        "peer_ticks": np.asarray(peer_ticks, I4).tobytes(), "report": [],
    }, use_bin_type=True)  # fmt: skip


def decode(payload: bytes, keys: set[str], kind: str, run_id: str, n: int) -> dict:
    """The checked map of a Tick or Stop, its bundle as arrays."""
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception:
        raise Drop("not_msgpack") from None
    if type(d) is not dict:
        raise Drop("not_map")
    if type(d.get("schema")) is not int or d["schema"] != SCHEMA:
        raise Drop("bad_schema")
    if d.get("type") != kind:
        raise Drop("wrong_type")
    if d.get("run_id") != run_id:
        raise Drop("wrong_run")
    if set(d) != keys:
        raise Drop("bad_fields")
    if type(d["tick"]) is not int or d["tick"] < 0:
        raise Drop("bad_value")
    if type(d["t"]) is not float or not math.isfinite(d["t"]):
        raise Drop("bad_value")
    b = d["states"]
    if type(b) is not dict or set(b) != BLOCK_KEYS:
        raise Drop("bad_fields")
    if any(type(b[k]) is not bytes for k in BLOCK_KEYS):
        raise Drop("bad_value")
    m = len(b["agent"]) // 4
    sizes = {"agent": 4 * m, "tick": 4 * m, "t": 8 * m, "state": 56 * m, "sigma": 24 * m}
    if any(len(b[k]) != size for k, size in sizes.items()):
        raise Drop("bad_value")
    agents, ticks = np.frombuffer(b["agent"], I4), np.frombuffer(b["tick"], I4)
    if m and (agents.min() < 0 or agents.max() >= n or np.any(np.diff(agents) <= 0)):
        raise Drop("unknown_agent")
    if m and (ticks.min() < 0 or ticks.max() > d["tick"]):
        raise Drop("bad_value")
    floats = [np.frombuffer(b[k], F8) for k in ("t", "state", "sigma")]
    if not all(np.isfinite(f).all() for f in floats):
        raise Drop("bad_value")
    return {**d, "agents": agents, "ticks": ticks, "block": floats[1].reshape(m, 7)}


def open_client(endpoint: str, config_file: str | None = None) -> zenoh.Session:
    """A client session to the run's router: its endpoint, multicast scouting off, retrying
    for up to 10 s while the router does not listen yet; `config_file` (the entry's
    zenoh_config, with --acl: the robot's credentials) underneath."""
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/timeout_ms", "10000")
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 20, "period_max_ms": 500}))
    return zenoh.open(config)


def join_entry(path: str, robot: str | None) -> dict:
    """The external entry of JOIN_JSON: the file itself, or one of its "external" entries."""
    data = json.loads(Path(path).read_text())
    if "index" in data:
        return data
    entries = data["external"]
    if robot is None:
        if len(entries) != 1:
            raise SystemExit(f"external_agent: name one of {sorted(entries)} with --robot")
        robot = next(iter(entries))
    return entries[robot]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="external_agent")
    ap.add_argument("join_json")
    ap.add_argument("--robot", help="which external entry (when there are several)")
    ap.add_argument("--log", help="write the states published to this .npz")
    ap.add_argument("--gain", type=float, default=0.2, help="K of sigma = -K (v, w1, w2)")
    ap.add_argument("--idle-timeout", type=float, default=90.0)
    ap.add_argument("--pause-at", type=int, help="hold the answer to this Tick")
    ap.add_argument("--paused-file", help="touched while the answer is held")
    ap.add_argument("--resume-file", help="answer once this file exists")
    args = ap.parse_args(argv)
    e = join_entry(args.join_json, args.robot)
    run_id, me, n, H, dt = e["run_id"], int(e["index"]), int(e["n"]), float(e["H"]), float(e["dt"])
    if e.get("wire", "relay") != "relay":
        raise SystemExit("external_agent: this program speaks the relay wire only")
    if e.get("schema", SCHEMA) != SCHEMA:
        raise SystemExit(f"external_agent: the run speaks schema {e['schema']}, not {SCHEMA}")
    half_l1 = 0.5 * float(tomllib.loads(Path(e["scenario"]).read_text())["robot"]["L1"])
    p = f"trailerflock/{run_id}"
    keys = {"tick": f"{p}/tick", "stop": f"{p}/world/stop", "state": f"{p}/agent/{me}/state",
            "token": f"{p}/alive/agent/{me}", "world_token": f"{p}/alive/world"}  # fmt: skip
    for name, key in e.get("keys", {}).items():
        if name in keys and keys[name] != key:
            raise SystemExit(f"external_agent: key {name} is {key}, docs/wire.md says {keys[name]}")

    state = np.array(e["start"], np.float64)
    assert state.shape == (7,)
    tick = 0  # the tick of `state`
    published: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (state, np.zeros(3))}
    inbox: queue.Queue = queue.Queue()
    drops: dict[str, int] = {}
    world_seen = started = False
    why, code = "", 3

    with open_client(e["endpoint"], e.get("zenoh_config")) as zs:
        pub = zs.declare_publisher(
            keys["state"],
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA,
            express=True,
            reliability=zenoh.Reliability.RELIABLE,
        )
        def put(kind: str):
            return lambda sample: inbox.put((kind, sample.payload.to_bytes()))

        subs = [
            zs.declare_subscriber(keys["tick"], put("tick")),
            zs.declare_subscriber(keys["stop"], put("stop")),
            zs.liveliness().declare_subscriber(
                keys["world_token"],
                lambda s: inbox.put(("world", s.kind == zenoh.SampleKind.PUT)),
                history=True,
            ),
        ]  # fmt: skip
        token = zs.liveliness().declare_token(keys["token"])  # after the subscribers
        start_msg = agent_state(run_id, me, 0, 0.0, state, np.zeros(3), np.zeros(n))
        heard = last_start = next_router_check = time.monotonic()
        world_gone_at = None
        had_router, no_router = False, 0
        while True:
            now = time.monotonic()
            if now >= next_router_check:  # a SIGKILLed world sends no DELETE: its router goes
                next_router_check = now + 0.1
                if list(zs.info.routers_zid()):
                    had_router, no_router = True, 0
                elif had_router:
                    no_router += 1
                    if no_router >= 2:
                        why = "the world's router was lost"
                        break
            if world_seen and not started and now - last_start >= START_REPEAT_S:
                pub.put(start_msg)  # until the first Tick shows the world has it
                last_start = now
            if world_gone_at is not None and now - world_gone_at > WORLD_GRACE_S:
                why = "the world disappeared"
                break
            if now - heard > args.idle_timeout:
                why = f"nothing heard for {args.idle_timeout:g} s"
                break
            try:
                kind, payload = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            heard = time.monotonic()
            if kind == "world":
                if payload:
                    world_seen, world_gone_at = True, None
                    if not started:
                        pub.put(start_msg)
                        last_start = heard
                else:
                    world_gone_at = heard
                continue
            try:
                msg = decode(payload, TICK_KEYS if kind == "tick" else STOP_KEYS, kind, run_id, n)
            except Drop as exc:
                drops[str(exc)] = drops.get(str(exc), 0) + 1
                continue
            if kind == "stop":
                why, code = f"the world ended the run: {msg['outcome']}", 0
                break
            k = msg["tick"]
            started = True
            if k != tick:  # a repeat, or a tick we cannot answer: nothing to do
                continue
            if k == args.pause_at and args.resume_file:
                if args.paused_file:
                    Path(args.paused_file).touch()
                while not Path(args.resume_file).exists():
                    time.sleep(0.01)
            sigma = law(state, args.gain)
            state = period(state, H, dt, half_l1, args.gain)
            tick = k + 1
            used = np.full(n, -1)  # the law uses no peer state
            used[me] = k
            pub.put(agent_state(run_id, me, tick, tick * H, state, sigma, used))
            published[tick] = (state, sigma)
        token.undeclare()
        for sub in subs:
            sub.undeclare()
        pub.undeclare()
    print(f"external_agent {me}: {why} at tick {tick}; drops {drops}", file=sys.stderr)
    if args.log:
        ticks = sorted(published)
        np.savez(args.log, ticks=np.array(ticks, np.int64),
                 state=np.array([published[k][0] for k in ticks]),
                 sigma=np.array([published[k][1] for k in ticks]))  # fmt: skip
    return code


if __name__ == "__main__":
    sys.exit(main())
