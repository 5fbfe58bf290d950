"""Per-agent access control: the router config, credentials and client configs of one fleet.

    python deploy/acl.py arrowhead --out /etc/trailerflock/acl          # rules for any run id
    python deploy/acl.py scenario.toml --run-id field-1 --out acl/      # rules for one run only

Writes into ``--out``: ``router-acl.json5`` (a router config: user/password authentication and
Zenoh ``access_control``), ``credentials.txt`` (``user:password`` lines the router reads) and one
client config per user, ``client-agent-<ID>.json5``, ``client-recorder.json5``,
``client-listener.json5`` and ``client-world.json5``. With authentication on, agent ``<ID>`` may
put only on its own state key and declare only its own liveliness token; agents, the recorder and
the listener may subscribe to the run's ticks, rows, stop, obstacles, states and the world's
token, and read the world's history (docs/wire.md); the recorder may declare its token and put
nothing; the listener may only read; the world may do anything (and the router's own session,
when the world is the router, is not subject to the rules). Passwords already in ``--out``'s
``credentials.txt`` are kept, new users get random ones; ``--example`` writes
``change-me-<user>`` placeholders instead.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import sys
from pathlib import Path
from typing import Any

from trailerflock.experiment import acl as acl_names
from trailerflock.protocol import keys
from trailerflock.scenario import ScenarioError, load

ANY_RUN = "*"
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
RECORDER, LISTENER, WORLD = acl_names.RECORDER_USER, acl_names.LISTENER_USER, "world"
ROUTER_CONFIG, CREDENTIALS = acl_names.ROUTER_CONFIG, "credentials.txt"  # names `run --acl` reads
_USER_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_PASSWORD_RE = re.compile(r"[^\s:]{1,256}")


class AclError(ValueError):
    """A robot id, run id or credentials line that cannot go into the ACL files."""


def agent_user(robot_id: str) -> str:
    """The username of robot ``robot_id``'s agent: ``agent-<ID>``."""
    user = acl_names.agent_user(robot_id)
    if _USER_RE.fullmatch(user) is None:
        raise AclError(
            f"robot id {robot_id!r} cannot be part of a username: use letters, digits, "
            "'_', '.' and '-' (at most 58 characters)"
        )
    return user


def users(robot_ids: list[str]) -> list[str]:
    """Every username of the fleet: one per agent, then the recorder, a listener, the world."""
    return [agent_user(rid) for rid in robot_ids] + [RECORDER, LISTENER, WORLD]


def run_prefix(run_id: str) -> str:
    """``trailerflock/<run_id>``, or ``trailerflock/*`` for rules that hold in every run."""
    if run_id == ANY_RUN:
        return f"{keys.ROOT}/{ANY_RUN}"
    try:
        return keys.run_prefix(run_id)
    except keys.InvalidRunId as exc:
        raise AclError(f"--run-id: {exc} (or '{ANY_RUN}' for any run)") from None


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


READ = (  # what every reader of a run may do: subscribe, read the history, watch the world
    "read-run-subscribe",
    "read-run-deliver",
    "read-history-ask",
    "read-history-deliver",
    "watch-world-subscribe",
    "watch-world-deliver",
)


def access_control(robot_ids: list[str], run_id: str = ANY_RUN) -> dict[str, Any]:
    """The ``access_control`` section: default deny, one policy per user."""
    p = run_prefix(run_id)
    agent_users = [agent_user(rid) for rid in robot_ids]
    published = [f"{p}/tick", f"{p}/world/row", f"{p}/world/stop", f"{p}/world/obstacles"]
    readable = [*published, f"{p}/agent/*/state"]
    # the world's caches (zenoh-ext: a query, its publishers' tokens and heartbeats); a key's
    # `@adv` chunk is matched only by name, never by a wildcard
    history = [f"{key}/@adv/**" for key in published]
    history_in = ["declare_subscriber", "query", "declare_liveliness_subscriber",
                  "liveliness_query"]  # fmt: skip
    rules = [
        _rule("world-all-in", "ingress", list(ALL_MESSAGES), [f"{p}/**", *history]),
        _rule("world-all-out", "egress", list(ALL_MESSAGES), [f"{p}/**", *history]),
        _rule("read-run-subscribe", "ingress", ["declare_subscriber"], readable),
        # a reply from the world's cache carries the sample's own key (P/world/row, ...)
        _rule("read-run-deliver", "egress", ["put", "reply"], readable),
        _rule("read-history-ask", "ingress", history_in, history),
        _rule("read-history-deliver", "egress", ["put", "reply", "liveliness_token"], history),
        _rule(
            "watch-world-subscribe",
            "ingress",
            ["declare_liveliness_subscriber"],
            [f"{p}/alive/world"],
        ),
        _rule("watch-world-deliver", "egress", ["liveliness_token"], [f"{p}/alive/world"]),
        # a publisher sends only once it knows of a subscriber: the world's is P/**
        _rule("see-subscribers", "egress", ["declare_subscriber"], [f"{p}/**"]),
        _rule("recorder-token", "ingress", ["liveliness_token"], [f"{p}/alive/recorder"]),
    ]
    policies = [
        {"id": WORLD, "subjects": [WORLD], "rules": ["world-all-in", "world-all-out"]},
        {
            "id": RECORDER,
            "subjects": [RECORDER],
            "rules": [
                *READ,
                "recorder-token",
            ],
        },
        {"id": LISTENER, "subjects": [LISTENER], "rules": list(READ)},
    ]
    for index, user in enumerate(agent_users):
        own = f"{p}/agent/{index}/state"
        rules.append(_rule(f"{user}-state", "ingress", ["put"], [own]))
        rules.append(
            _rule(f"{user}-token", "ingress", ["liveliness_token"], [f"{p}/alive/agent/{index}"])
        )
        policies.append(
            {
                "id": user,
                "subjects": [user],
                "rules": [
                    f"{user}-state",
                    "see-subscribers",
                    f"{user}-token",
                    *READ,
                ],
            }
        )
    subjects = [{"id": user, "usernames": [user]} for user in users(robot_ids)]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(robot_ids: list[str], run_id: str, dictionary_file: str) -> dict[str, Any]:
    """A router config (for ``trailerflock router --config`` or the world's ``--zenoh-config``)."""
    return {
        "mode": "router",
        "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"multihop": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary_file}}},
        "access_control": access_control(robot_ids, run_id),
    }


def client_config(user: str, password: str) -> dict[str, Any]:
    """The client config of one user (``--zenoh-config`` of an agent, the recorder or world)."""
    return {
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }


def read_credentials(path: Path) -> dict[str, str]:
    """``user -> password`` from a ``user:password`` file ({} if there is none)."""
    if not path.exists():
        return {}
    found: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        user, sep, password = line.partition(":")
        if not sep or _USER_RE.fullmatch(user) is None or _PASSWORD_RE.fullmatch(password) is None:
            raise AclError(f"{path}:{number}: not a user:password line")
        found[user] = password
    return found


def passwords(names: list[str], known: dict[str, str], example: bool) -> dict[str, str]:
    """A password per user: the known one (never a placeholder), a placeholder (``example``)
    or a random one."""
    if example:
        return {u: f"change-me-{u}" for u in names}
    kept = {u: pw for u, pw in known.items() if not pw.startswith("change-me-")}
    return {u: kept.get(u) or secrets.token_urlsafe(18) for u in names}


def _flat(value: Any) -> bool:
    if isinstance(value, dict):
        return all(not isinstance(v, dict | list) or _flat_list(v) for v in value.values())
    return _flat_list(value) if isinstance(value, list) else True


def _flat_list(value: Any) -> bool:
    return isinstance(value, list) and not any(isinstance(v, dict | list) for v in value)


def _dump(value: Any, level: int = 0) -> str:
    """JSON with one line per rule, subject and policy."""
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict) and not (level and _flat(value)):
        items = [f"{inner}{json.dumps(k)}: {_dump(v, level + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list) and not _flat_list(value):
        items = [f"{inner}{_dump(v, level + 1)}" for v in value]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(value, separators=(", ", ": "))


def _json5(header: str, value: dict[str, Any]) -> str:
    lines = "".join(f"// {line}".rstrip() + "\n" for line in header.splitlines())
    return lines + _dump(value) + "\n"


def _write_secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write(
    out: Path,
    robot_ids: list[str],
    run_id: str = ANY_RUN,
    *,
    dictionary_file: str | None = None,
    example: bool = False,
    source: str = "",
) -> list[Path]:
    """Write the router config, credentials and client configs into ``out``; returns the paths."""
    run_prefix(run_id)
    names = users(robot_ids)
    out.mkdir(parents=True, exist_ok=True)
    secret = passwords(names, read_credentials(out / CREDENTIALS), example)
    dictionary = dictionary_file or str((out / CREDENTIALS).resolve())
    command = f"python deploy/acl.py {source} --run-id '{run_id}'" + (" --example" * example)
    made = f"Made by `{command}`; edit the scenario, not this."
    router_header = (
        f"Router with per-agent access control for robots {', '.join(robot_ids)}.\n{made}\n\n"
        f"  trailerflock router --config {ROUTER_CONFIG} --listen tcp/10.0.0.1:7447\n"
        f"  trailerflock world ... --listen tcp/10.0.0.1:7447 --zenoh-config {ROUTER_CONFIG}\n\n"
        "Default deny. agent-<ID> may put only on its own state key and declare only its own\n"
        "liveliness token; agents, the recorder and the listener may subscribe to tick, row,\n"
        "stop, obstacles, states and the world's token and read the world's history; the\n"
        "recorder declares its token and puts nothing; the listener only reads; the world may\n"
        "do anything. A denied message is dropped at the router without an error.\n"
        "See deploy/README.md, 'Per-agent access control'."
    )
    path = out / ROUTER_CONFIG
    path.write_text(_json5(router_header, router_config(robot_ids, run_id, dictionary)))
    written = [path]
    _write_secret(out / CREDENTIALS, "".join(f"{u}:{secret[u]}\n" for u in names))
    written.append(out / CREDENTIALS)
    for user in names:
        header = (
            f"Credentials of `{user}` for a router with {ROUTER_CONFIG}; copy to its host only.\n"
            f"{made}\n\n  trailerflock ... --connect tcp/10.0.0.1:7447 --zenoh-config "
            f"{acl_names.client_file(user)}"
        )
        path = out / acl_names.client_file(user)
        _write_secret(path, _json5(header, client_config(user, secret[user])))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="acl", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="a built-in name or a TOML path (its robot ids are used)")
    ap.add_argument("--out", required=True, type=Path, help="folder to write the files into")
    ap.add_argument(
        "--run-id",
        default=ANY_RUN,
        help=f"the run the rules hold for (default '{ANY_RUN}': every run on this router)",
    )
    ap.add_argument(
        "--dictionary-file",
        help="path of credentials.txt as the router host sees it (default: the one written)",
    )
    ap.add_argument("--example", action="store_true", help="placeholder passwords change-me-<user>")
    args = ap.parse_args(argv)
    try:
        robot_ids = load(args.scenario).ids
        written = write(
            args.out,
            robot_ids,
            args.run_id,
            dictionary_file=args.dictionary_file,
            example=args.example,
            source=Path(args.scenario).name,
        )
    except (ScenarioError, AclError, OSError) as exc:
        print(f"acl: error: {exc}", file=sys.stderr)
        return 2
    prefix = run_prefix(args.run_id)
    for index, rid in enumerate(robot_ids):
        print(
            f"{agent_user(rid)}: puts {prefix}/agent/{index}/state, token "
            f"{prefix}/alive/agent/{index}"
        )
    print(f"{RECORDER}: subscribes only (token {prefix}/alive/recorder); {LISTENER}: reads only;"
          f" {WORLD}: everything")  # fmt: skip
    print(f"wrote {len(written)} files into {args.out} (credentials.txt and client-*: 0600)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
