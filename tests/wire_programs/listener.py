"""A listener of a trailerflock run, written from docs/wire.md alone (zenoh, msgpack, numpy).

    python listener.py RUN_JSON --out poses.npz [--ready-file PATH] [--timeout S]

Joins the run named by RUN_JSON (a run folder's run.json: "run_id", "endpoint"; the robot count
is read from scenario.toml beside it) as a pure subscriber: it publishes nothing and declares
no token. Row 0 comes from the agents' start states (repeated until the first Tick), rows 1..T-1
from the relayed Ticks, the last row T from the Stop. On Stop it writes OUT (ticks (K,), t (K,),
state (K, n, 7), pose (K, n, 4) = x, y, theta1, theta2, sigma (K, n, 3), outcome, stop_tick,
drops, received = the tick of every Tick in the order it was taken from the inbox, repeats
included) and exits 0. Anything it cannot read is counted by reason and ignored.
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

SCHEMA = 2
F8, I4 = np.dtype("<f8"), np.dtype("<i4")
BLOCK_KEYS = {"agent", "tick", "t", "state", "sigma"}
KEYS = {
    "tick": {"type", "schema", "run_id", "tick", "t", "states"},
    "stop": {"type", "schema", "run_id", "tick", "t", "outcome", "reason", "states"},
    "agent_state": {"type", "schema", "run_id", "agent", "tick", "t", "state", "sigma",
                    "peer_ticks", "report"},
}  # fmt: skip
OPTIONAL = {"agent_state": {"plant"}}


class Drop(Exception):
    """A payload this program does not read; the message is its reason."""


def _bin(d: dict, name: str, dtype: np.dtype, count: int) -> np.ndarray:
    v = d.get(name)
    if type(v) is not bytes or len(v) != count * dtype.itemsize:
        raise Drop("bad_value")
    a = np.frombuffer(v, dtype)
    if dtype.kind == "f" and not np.isfinite(a).all():
        raise Drop("bad_value")
    return a


def _int(d: dict, name: str) -> int:
    v = d.get(name)
    if type(v) is not int or v < 0:
        raise Drop("bad_value")
    return v


def decode(payload: bytes, kind: str, run_id: str, n: int) -> dict:
    """The checked map of one message of `kind` ("tick", "stop", "agent_state")."""
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception:
        raise Drop("not_msgpack") from None
    if type(d) is not dict:
        raise Drop("not_map")
    if d.get("schema") != SCHEMA or type(d.get("schema")) is not int:
        raise Drop("bad_schema")
    if d.get("type") != kind:
        raise Drop("wrong_type")
    if d.get("run_id") != run_id:
        raise Drop("wrong_run")
    extra = set(d) - KEYS[kind]
    if not KEYS[kind] <= set(d) or not extra <= OPTIONAL.get(kind, set()):
        raise Drop("bad_fields")
    tick = _int(d, "tick")
    if type(d["t"]) is not float or not math.isfinite(d["t"]):
        raise Drop("bad_value")
    if kind == "agent_state":
        agent = _int(d, "agent")
        if agent >= n:
            raise Drop("unknown_agent")
        return {"agent": agent, "tick": tick, "t": d["t"], "state": _bin(d, "state", F8, 7),
                "sigma": _bin(d, "sigma", F8, 3)}  # fmt: skip
    b = d["states"]
    if type(b) is not dict or set(b) != BLOCK_KEYS or type(b["agent"]) is not bytes:
        raise Drop("bad_fields")
    m = len(b["agent"]) // 4
    agents = _bin(b, "agent", I4, m)
    ticks = _bin(b, "tick", I4, m)
    if m and (agents.min() < 0 or np.any(np.diff(agents) <= 0) or agents.max() >= n):
        raise Drop("unknown_agent")
    if m and (ticks.min() < 0 or ticks.max() > tick):
        raise Drop("bad_value")
    out = {"tick": tick, "t": d["t"], "agent": agents, "ticks": ticks,
           "bt": _bin(b, "t", F8, m), "state": _bin(b, "state", F8, 7 * m).reshape(m, 7),
           "sigma": _bin(b, "sigma", F8, 3 * m).reshape(m, 3)}  # fmt: skip
    if kind == "stop":
        if type(d["outcome"]) is not str or not d["outcome"] or type(d["reason"]) is not str:
            raise Drop("bad_value")
        out["outcome"], out["reason"] = d["outcome"], d["reason"]
    return out


def open_client(endpoint: str) -> zenoh.Session:
    """A client session to the run's router: its endpoint, multicast scouting off, retrying
    for up to 10 s while the router does not listen yet."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/timeout_ms", "10000")
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 20, "period_max_ms": 500}))
    return zenoh.open(config)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="listener")
    ap.add_argument("run_json")
    ap.add_argument("--out", required=True)
    ap.add_argument("--ready-file", help="touched once every subscriber is declared")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after S s of silence")
    args = ap.parse_args(argv)
    info = json.loads(Path(args.run_json).read_text())
    run_id, endpoint = info["run_id"], info["endpoint"]
    scenario = tomllib.loads((Path(args.run_json).parent / "scenario.toml").read_text())
    n = len(scenario["robots"])
    prefix = f"trailerflock/{run_id}"

    inbox: queue.Queue = queue.Queue()
    drops: dict[str, int] = {}
    rows: dict[int, np.ndarray] = {}  # tick -> (n, 7) state
    sigmas: dict[int, np.ndarray] = {}
    times: dict[int, float] = {0: 0.0}
    start = np.full((n, 7), np.nan)
    received: list[int] = []  # the tick of every Tick, in the order taken from the inbox
    stop = None

    def take(kind: str, sample: zenoh.Sample) -> None:
        inbox.put((kind, sample.payload.to_bytes()))

    def row_of(block: dict) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(tick, states, sigmas) of a bundle holding every robot at one tick, else None."""
        if len(block["agent"]) != n or len(set(block["ticks"].tolist())) != 1:
            return None
        times.setdefault(int(block["ticks"][0]), float(block["bt"][0]))
        return int(block["ticks"][0]), block["state"].copy(), block["sigma"].copy()

    with open_client(endpoint) as zs:
        subs = [
            zs.declare_subscriber(f"{prefix}/tick", lambda s: take("tick", s)),
            zs.declare_subscriber(f"{prefix}/world/stop", lambda s: take("stop", s)),
            zs.declare_subscriber(f"{prefix}/agent/*/state", lambda s: take("agent_state", s)),
        ]
        if args.ready_file:
            Path(args.ready_file).touch()
        heard, no_router = time.monotonic(), 0
        while stop is None:
            try:
                kind, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                # a SIGKILLed world sends nothing more: its router is gone
                no_router = 0 if list(zs.info.routers_zid()) else no_router + 1
                if no_router >= 2 or time.monotonic() - heard > args.timeout:
                    why = "the router was lost" if no_router >= 2 else "nothing heard"
                    print(f"listener: {why}, no Stop", file=sys.stderr)
                    return 3
                continue
            heard = time.monotonic()
            try:
                msg = decode(payload, kind, run_id, n)
            except Drop as exc:
                drops[str(exc)] = drops.get(str(exc), 0) + 1
                continue
            if kind == "agent_state":
                if msg["tick"] == 0 and np.isnan(start[msg["agent"]]).any():
                    start[msg["agent"]] = msg["state"]  # the first of the repeats
                continue
            if kind == "tick":
                received.append(msg["tick"])
            got = row_of(msg)
            if got is not None:
                k, state, sigma = got
                rows.setdefault(k, state)
                sigmas.setdefault(k, sigma)
            if kind == "stop":
                stop = msg
        for sub in subs:
            sub.undeclare()
    if not np.isnan(start).any():
        rows.setdefault(0, start)
    ticks = sorted(rows)
    np.savez(
        args.out,
        ticks=np.array(ticks, np.int64),
        t=np.array([times[k] for k in ticks], np.float64),
        state=np.array([rows[k] for k in ticks]).reshape(-1, n, 7),
        pose=np.array([rows[k][:, :4] for k in ticks]).reshape(-1, n, 4),
        sigma=np.array([sigmas.get(k, np.full((n, 3), np.nan)) for k in ticks]).reshape(-1, n, 3),
        outcome=stop["outcome"],
        reason=stop["reason"],
        stop_tick=stop["tick"],
        drops=json.dumps(drops),
        received=np.array(received, np.int64),
    )
    print(f"listener: {len(ticks)} rows, stop {stop['outcome']} at tick {stop['tick']}, "
          f"drops {drops}", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
