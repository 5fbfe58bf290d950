"""A ROS 2 subscriber of a trailerflock run in its own process (tests/test_ros2_bridge.py).

    python listen.py OUT NS ROBOTS GROUP [--deadline S]

GROUP `bodies`: every robot's odom and trailer pose; `world`: /clock, health, markers,
obstacles, run and end (and the first robot's odom, so that `--ros2-wait` counts it); `latched`:
obstacles and run only (a late subscriber), done when both arrived. It writes what it received
as JSON to OUT (floats as repr: exact) when done: after NS/end and every stream's rows of tick 0
to the end's tick, or at the deadline. A file OUT.ready appears once its subscriptions exist.
"""

import argparse
import json
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String
from visualization_msgs.msg import MarkerArray

STREAM = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip


def stamp(header) -> list[int]:
    return [header.stamp.sec, header.stamp.nanosec]


def _ns(stamp: list[int]) -> int:
    return stamp[0] * 1_000_000_000 + stamp[1]


def odom(m: Odometry) -> dict:
    p, q, tw = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
    return {"stamp": stamp(m.header), "frame": m.header.frame_id, "child": m.child_frame_id,
            "x": p.x, "y": p.y, "z": p.z, "q": [q.x, q.y, q.z, q.w], "v": tw.linear.x,
            "w1": tw.angular.z}  # fmt: skip


def pose(m: PoseStamped) -> dict:
    p, q = m.pose.position, m.pose.orientation
    return {"stamp": stamp(m.header), "frame": m.header.frame_id, "x": p.x, "y": p.y,
            "q": [q.x, q.y, q.z, q.w]}  # fmt: skip


def markers(m: MarkerArray) -> list[dict]:
    return [{"ns": k.ns, "id": k.id, "type": k.type, "frame": k.header.frame_id,
             "stamp": stamp(k.header), "x": k.pose.position.x, "y": k.pose.position.y,
             "scale": [k.scale.x, k.scale.y]} for k in m.markers]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("ns")
    ap.add_argument("robots")
    ap.add_argument("group", choices=("bodies", "world", "latched"))
    ap.add_argument("--deadline", type=float, default=60.0)
    a = ap.parse_args()
    ns, ids = a.ns, a.robots.split(",")
    got: dict[str, list] = {}
    rclpy.init()
    node = rclpy.create_node("listen_" + a.group)

    def sub(kind, topic, convert, qos=STREAM):
        got[topic] = []
        node.create_subscription(kind, topic, lambda m: got[topic].append(convert(m)), qos)

    if a.group == "bodies":
        for rid in ids:
            sub(Odometry, f"{ns}/{rid}/odom", odom)
            sub(PoseStamped, f"{ns}/{rid}/trailer", pose)
    if a.group == "world":
        sub(Odometry, f"{ns}/{ids[0]}/odom", lambda m: None)
        sub(Clock, "/clock", lambda m: [m.clock.sec, m.clock.nanosec])
        sub(Float64MultiArray, f"{ns}/health",
            lambda m: {"label": [d.label for d in m.layout.dim], "data": m.data.tolist()})
        sub(MarkerArray, f"{ns}/markers", markers)
    if a.group in ("world", "latched"):
        sub(MarkerArray, f"{ns}/obstacles", markers, LATCHED)
        sub(String, f"{ns}/run", lambda m: m.data, LATCHED)
    if a.group != "latched":
        sub(String, f"{ns}/end", lambda m: m.data, LATCHED)
    Path(a.out + ".ready").touch()

    def done() -> bool:
        if a.group == "latched":
            return bool(got[f"{ns}/obstacles"] and got[f"{ns}/run"])
        ends = got[f"{ns}/end"]
        if not ends:
            return False
        rows = json.loads(ends[0])["tick"] + 1
        streams = [t for t in got if t.endswith(("/odom", "/trailer", "/clock", "/health"))]
        # live MarkerArrays: some of the marker rows (one per batch of the bridge), and the last
        last = round(json.loads(ends[0])["t"] * 1e9)
        marks = got.get(f"{ns}/markers")
        if marks is not None and not (marks and _ns(marks[-1][0]["stamp"]) == last):
            return False
        return all(len(got[t]) >= rows for t in streams)

    deadline = time.monotonic() + a.deadline
    while not done() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    for _ in range(20):  # whatever else is already queued (the last MarkerArray)
        rclpy.spin_once(node, timeout_sec=0.01)
    Path(a.out).write_text(json.dumps({"done": done(), "got": got}))
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
