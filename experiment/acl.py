"""An ACL folder (written by `deploy/acl.py`) as `trailerflock run --acl DIR` hands it out.

The world, which is the run's router, loads `router-acl.json5` (user/password authentication and
Zenoh `access_control`); each agent connects with `client-agent-<ID>.json5`, the recorder with
`client-recorder.json5` (a listener with `client-listener.json5`), so that an agent's
credentials may put only on its own state key and declare only its own liveliness token (docs:
deploy/README.md, "Access control").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..scenario import InputError

ROUTER_CONFIG = "router-acl.json5"
RECORDER_USER = "recorder"
LISTENER_USER = "listener"  # a program that only reads a run (docs/wire.md)


def agent_user(robot_id: str) -> str:
    """The username of robot `robot_id`'s agent."""
    return f"agent-{robot_id}"


def client_file(user: str) -> str:
    """The client config of `user` in an ACL folder."""
    return f"client-{user}.json5"


@dataclass(frozen=True)
class AclFiles:
    """The Zenoh config file of each process of one run."""

    router: Path
    agents: tuple[Path, ...]  # in robot order
    recorder: Path


def acl_files(folder: Path, robot_ids: tuple[str, ...] | list[str]) -> AclFiles:
    """The files of `folder` for a flock of `robot_ids`; InputError naming the first one missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"--acl {folder}: not a folder (make one with deploy/acl.py)")
    router = folder / ROUTER_CONFIG
    agents = tuple(folder / client_file(agent_user(rid)) for rid in robot_ids)
    recorder = folder / client_file(RECORDER_USER)
    for path in (router, *agents, recorder):
        if not path.is_file():
            raise InputError(
                f"--acl {folder}: {path.name} is missing (deploy/acl.py SCENARIO --out {folder}"
                " writes one for every robot of the scenario)"
            )
    return AclFiles(router.resolve(), tuple(p.resolve() for p in agents), recorder.resolve())
