"""A ROS 2 node that takes a played robot's views and never answers (tests/test_ros2_bridge.py).

    python silent.py OUT NS ROBOT

It writes the ticks of the views it got on NS/ROBOT/view to OUT (a JSON list) after each one,
and runs until it is killed (or for 60 s).
"""

import json
import sys
import time
from pathlib import Path

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip


def main() -> None:
    out, ns, robot = sys.argv[1:4]
    rclpy.init()
    node = rclpy.create_node(f"silent_{robot}")
    views = []

    def on_view(m: Float64MultiArray) -> None:
        views.append(m.data[0])
        Path(out).write_text(json.dumps(views))

    node.create_subscription(Float64MultiArray, f"{ns}/{robot}/view", on_view, QOS)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
