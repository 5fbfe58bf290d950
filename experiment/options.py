"""How a run is carried out (not what runs: that is the Scenario), as one typed object.

The CLI builds a `RunOptions` from its arguments, the Python API from keyword arguments; below
them (launcher, in-process run, sweeps) nothing sees an argparse Namespace.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..protocol.messages import DEFAULT_AGENT_TIMEOUT, WIRES


@dataclass(frozen=True)
class RunOptions:
    """out: the run folder (default runs/NAME-TIMESTAMP); overwrite: replace a finished run
    there; distributed: one process per robot over Zenoh (else the in-process reference);
    record: write recording.rrd; connect_viewer / serve_web / spawn: live Rerun viewing;
    realtime: free-running at this multiple of wall-clock time (None: lockstep);
    agent_timeout: seconds one tick may take; wire: "relay" or "p2p"; progress: show a
    progress line; plots: write the PNG figures at the end; acl: an ACL folder (deploy/acl.py)
    whose configs the world (as router), each agent and the recorder use (experiment/acl.py);
    external: robot ids whose agent process is not started: a program that is not trailerflock
    takes each one's place (docs/wire.md), and the run waits agent_timeout seconds for it;
    linger: seconds the world keeps serving the run's history after the end (distributed);
    ros2: start the ROS 2 bridge with the run (ros2/bridge.py; it plays the external robots for
    ROS 2 nodes), on namespace ros2_namespace (None: /trailerflock/r<run id>), first waiting
    for ros2_wait subscribers of the first robot's odometry."""

    out: Path | None = None
    overwrite: bool = False
    distributed: bool = True
    record: bool = True
    plots: bool = False
    connect_viewer: str | None = None
    serve_web: bool = False
    spawn: bool = False
    realtime: float | None = None
    agent_timeout: float = DEFAULT_AGENT_TIMEOUT
    wire: str = "relay"
    progress: bool = True
    acl: Path | None = None
    external: tuple[str, ...] = ()
    linger: float = 0.0
    ros2: bool = False
    ros2_namespace: str | None = None
    ros2_wait: int = 0

    def __post_init__(self) -> None:
        if self.ros2 and not self.distributed:
            raise ValueError("ros2: the ROS 2 bridge joins a distributed run (not --inprocess)")
        if self.ros2 and self.acl is not None:
            raise ValueError("ros2 with acl: the bridge has no ACL user yet; run without --acl")
        if (self.ros2_namespace or self.ros2_wait) and not self.ros2:
            raise ValueError("ros2_namespace and ros2_wait configure the bridge: need ros2=True")
        if self.ros2_namespace is not None and not _ros_namespace(self.ros2_namespace):
            raise ValueError(
                f"ros2_namespace must be an absolute ROS name (/a/b: letters, digits, '_'),"
                f" got {self.ros2_namespace!r}"
            )
        if self.ros2_wait < 0:
            raise ValueError(f"ros2_wait must be >= 0 subscribers, got {self.ros2_wait}")
        if self.external and not self.distributed:
            raise ValueError(
                "external robots join a distributed run over Zenoh: not with the in-process run"
            )
        if len(set(self.external)) != len(self.external):
            raise ValueError(f"external names a robot twice: {list(self.external)}")
        if self.wire not in WIRES:
            raise ValueError(f"wire must be one of {WIRES}, got {self.wire!r}")
        if not self.linger >= 0:
            raise ValueError(f"linger must be >= 0 seconds, got {self.linger}")
        if self.agent_timeout <= 0:
            raise ValueError(f"agent_timeout must be > 0 seconds, got {self.agent_timeout}")
        if self.realtime is not None and not self.realtime > 0:
            raise ValueError(f"realtime must be a rate > 0, got {self.realtime}")
        if not self.record and (self.connect_viewer or self.serve_web or self.spawn):
            raise ValueError(
                "live viewing (connect_viewer, serve_web, spawn) shows the recording: it needs"
                " record=True (no --no-record)"
            )
        if self.acl is not None and not self.distributed:
            raise ValueError("acl applies to distributed runs only (it configures their Zenoh)")


def _ros_namespace(name: str) -> bool:
    from ..ros2.topics import is_namespace  # the bridge's own check (numpy, no ROS 2 import)

    return is_namespace(name)
