"""A listener of a trailerflock run, written from docs/wire.md alone (zenoh, msgpack, numpy).

    python listener.py RUN_JSON --out rows.npz [--plain] [--zenoh-config FILE]
                       [--ready-file PATH] [--timeout S]

Joins the run named by RUN_JSON (a run folder's run.json: "run_id", "endpoint", "n") at any
moment, before tick 0, in the middle or after the end while the world still serves (its
--linger), as a pure subscriber: it publishes nothing and declares no token. It reads the run's
history and then follows it live (docs/wire.md, "History and recovery"): every Row on
P/world/row, the Obstacles and the Stop. By default with zenoh-ext's AdvancedSubscriber (history,
and recovery of a missed sample from the world's cache); with --plain with plain subscribers and
`get`s of the world's caches (P/.../@adv/**), which is what a program without zenoh-ext does. It
is done when it holds the Stop and every row 0..Stop.tick. Then it writes OUT: ticks (K,), t (K,),
state (K, n, 7), pose (K, n, 4) = x, y, theta1, theta2, sigma (K, n, 3), peer_age (K, n),
received (the tick of every Row taken, in arrival order, repeats included), obstacles (m, 3),
outcome, reason, stop_tick, announced, drops, misses; and exits 0. Anything it cannot read is
counted by reason and ignored. Exit 3: the world was lost or nothing was heard for --timeout s;
exit 4: the Stop came but rows stayed missing (OUT is written with what it has).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh
import zenoh.ext

SCHEMA = 3
F8, I4 = np.dtype("<f8"), np.dtype("<i4")
BLOCK_KEYS = {"agent", "tick", "t", "state", "sigma"}
KEYS = {
    "row": {"type", "schema", "run_id", "tick", "t", "states", "peer_age"},
    "stop": {"type", "schema", "run_id", "tick", "t", "outcome", "reason", "states",
             "announced"},
    "obstacles": {"type", "schema", "run_id", "obstacles"},
}  # fmt: skip
OPTIONAL = {"row": {"plant"}}
COMPLETE_WAIT_S = 5.0  # after the Stop, how long missing rows may take (then: query, or give up)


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


def _int(d: dict, name: str, low: int = 0) -> int:
    v = d.get(name)
    if type(v) is not int or v < low:
        raise Drop("bad_value")
    return v


def decode(payload: bytes, kind: str, run_id: str, n: int) -> dict:
    """The checked map of one message of `kind` ("row", "stop", "obstacles")."""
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
    if kind == "obstacles":
        obs = d["obstacles"]
        if type(obs) is not list or any(
            type(o) is not list or len(o) != 3 or any(type(x) is not float for x in o)
            for o in obs
        ):
            raise Drop("bad_value")
        return {"obstacles": np.array(obs, np.float64).reshape(-1, 3)}
    tick = _int(d, "tick")
    if type(d["t"]) is not float or not math.isfinite(d["t"]):
        raise Drop("bad_value")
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
           "state": _bin(b, "state", F8, 7 * m).reshape(m, 7),
           "sigma": _bin(b, "sigma", F8, 3 * m).reshape(m, 3)}  # fmt: skip
    _bin(b, "t", F8, m)
    if kind == "row":
        if m != n or np.any(ticks != tick):  # a row: every robot, all at its tick
            raise Drop("bad_value")
        out["peer_age"] = _bin(d, "peer_age", I4, n)
        if "plant" in d:
            out["plant"] = _bin(d, "plant", F8, 6 * n).reshape(n, 6)
    else:
        if type(d["outcome"]) is not str or not d["outcome"] or type(d["reason"]) is not str:
            raise Drop("bad_value")
        out.update(outcome=d["outcome"], reason=d["reason"], announced=_int(d, "announced", -1))
    return out


def open_client(endpoint: str, config_file: str | None = None) -> zenoh.Session:
    """A client session to the run's router: its endpoint, multicast scouting off, retrying
    for up to 10 s while the router does not listen yet (`config_file`, e.g. the listener's
    credentials of an --acl run, underneath)."""
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/timeout_ms", "10000")
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 20, "period_max_ms": 500}))
    return zenoh.open(config)


def ranges(missing: list[int]) -> list[tuple[int, int]]:
    """Consecutive runs of `missing` (sorted ticks) as (first, last) pairs."""
    out: list[tuple[int, int]] = []
    for k in missing:
        if out and out[-1][1] == k - 1:
            out[-1] = (out[-1][0], k)
        else:
            out.append((k, k))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="listener")
    ap.add_argument("run_json")
    ap.add_argument("--out", required=True)
    ap.add_argument("--plain", action="store_true", help="no zenoh-ext: subscribers and gets")
    ap.add_argument("--zenoh-config", help="a Zenoh config file underneath (credentials)")
    ap.add_argument("--ready-file", help="touched once every subscriber is declared")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after S s of silence")
    args = ap.parse_args(argv)
    info = json.loads(Path(args.run_json).read_text())
    run_id, endpoint, n = info["run_id"], info["endpoint"], int(info["n"])
    prefix = f"trailerflock/{run_id}"
    keys = {"row": f"{prefix}/world/row", "stop": f"{prefix}/world/stop",
            "obstacles": f"{prefix}/world/obstacles"}  # fmt: skip

    inbox: queue.Queue = queue.Queue()
    drops: dict[str, int] = {}
    misses = [0]
    rows: dict[int, dict] = {}
    received: list[int] = []
    stop = obstacles = None

    def take(kind: str):
        return lambda sample: inbox.put((kind, sample.payload.to_bytes()))

    def fetch(zs: zenoh.Session, kind: str, selector: str = "") -> None:
        """Every sample the world keeps for `kind` (its cache; `selector`: e.g. ?_sn=3..7)."""
        replies = zs.get(f"{keys[kind]}/@adv/**{selector}", timeout=5.0,
                         consolidation=zenoh.ConsolidationMode.NONE,
                         accept_replies=zenoh.ReplyKeyExpr.ANY)  # fmt: skip
        for reply in replies:
            if reply.ok is not None:
                inbox.put((kind, reply.ok.payload.to_bytes()))

    with open_client(endpoint, args.zenoh_config) as zs:
        if args.plain:
            subs = [zs.declare_subscriber(key, take(kind)) for kind, key in keys.items()]
        else:
            subs = []
            for kind, key in keys.items():
                sub = zenoh.ext.declare_advanced_subscriber(
                    zs, key, take(kind),
                    history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
                    recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
                )  # fmt: skip
                sub.sample_miss_listener(lambda miss: misses.__setitem__(0, misses[0] + miss.nb))
                subs.append(sub)
        if args.ready_file:
            Path(args.ready_file).touch()
        if args.plain:  # the past, after the subscribers (a row may come twice: keep the first)
            for kind in keys:
                fetch(zs, kind)
        heard, no_router, asked = time.monotonic(), 0, 0
        stop_at = None
        code = 0
        while True:
            if stop is not None:
                missing = [k for k in range(stop["tick"] + 1) if k not in rows]
                if not missing and obstacles is not None:
                    break
                if time.monotonic() - stop_at > COMPLETE_WAIT_S * (asked + 1):
                    if asked >= 2:
                        print(f"listener: rows {ranges(missing)} never came", file=sys.stderr)
                        code = 4
                        break
                    asked += 1  # ask the world's cache for exactly what is missing
                    for first, last in ranges(missing):
                        fetch(zs, "row", f"?_sn={first}..{last}")
                    if obstacles is None:
                        fetch(zs, "obstacles")
            try:
                kind, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                # a SIGKILLed world sends nothing more: its router is gone
                no_router = 0 if list(zs.info.routers_zid()) else no_router + 1
                if no_router >= 2 or time.monotonic() - heard > args.timeout:
                    why = "the router was lost" if no_router >= 2 else "nothing heard"
                    if stop is None:
                        print(f"listener: {why}, no Stop", file=sys.stderr)
                    else:
                        have = [k for k in range(stop["tick"] + 1) if k in rows]
                        print(f"listener: {why} after the Stop; {len(have)} rows of"
                              f" {stop['tick'] + 1}, obstacles {obstacles is not None}",
                              file=sys.stderr)  # fmt: skip
                    return 3
                continue
            heard = time.monotonic()
            try:
                msg = decode(payload, kind, run_id, n)
            except Drop as exc:
                drops[str(exc)] = drops.get(str(exc), 0) + 1
                continue
            if kind == "row":
                received.append(msg["tick"])
                rows.setdefault(msg["tick"], msg)
            elif kind == "obstacles":
                obstacles = msg["obstacles"]
            elif stop is None:
                stop, stop_at = msg, time.monotonic()
        for sub in subs:
            sub.undeclare()
    ticks = sorted(rows)
    np.savez(
        args.out,
        ticks=np.array(ticks, np.int64),
        t=np.array([rows[k]["t"] for k in ticks], np.float64),
        state=np.array([rows[k]["state"] for k in ticks]).reshape(-1, n, 7),
        pose=np.array([rows[k]["state"][:, :4] for k in ticks]).reshape(-1, n, 4),
        sigma=np.array([rows[k]["sigma"] for k in ticks]).reshape(-1, n, 3),
        peer_age=np.array([rows[k]["peer_age"] for k in ticks], np.int64).reshape(-1, n),
        received=np.array(received, np.int64),
        obstacles=np.zeros((0, 3)) if obstacles is None else obstacles,
        outcome=stop["outcome"],
        reason=stop["reason"],
        stop_tick=stop["tick"],
        announced=stop["announced"],
        drops=json.dumps(drops),
        misses=misses[0],
    )
    print(f"listener: {len(ticks)} rows, stop {stop['outcome']} at tick {stop['tick']}, "
          f"drops {drops}, misses {misses[0]}", file=sys.stderr)  # fmt: skip
    return code


if __name__ == "__main__":
    sys.exit(main())
