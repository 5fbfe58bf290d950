"""A ROS 2 node that plays one robot of a trailerflock run (docs/ros2.md).

    trailerflock run arrowhead --external A3 --ros2      # prints the run folder, waits for A3
    python examples/ros2_play_robot.py RUN_FOLDER A3

It answers each view the bridge publishes on NS/A3/view with A3's next state and sigma on
NS/A3/answer. Here the answer is trailerflock's own LbCS step (AgentStep), so the run is bit for
bit the run without ROS; put your controller in `on_view` instead.
"""

import json
import sys
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from trailerflock.ros2.robot import AgentStep
from trailerflock.ros2.topics import namespace

QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)  # the view's and the answer's QoS: one question at a time, seen by a late node too


class PlayRobot(Node):
    def __init__(self, run_folder: Path, robot: str, ns: str | None = None):
        super().__init__(f"play_{robot}")
        run = json.loads((run_folder / "run.json").read_text())
        ns = ns or namespace(run["run_id"])
        self.step = AgentStep(run_folder / "scenario.toml", robot)
        self.answers = self.create_publisher(Float64MultiArray, f"{ns}/{robot}/answer", QOS)
        self.create_subscription(Float64MultiArray, f"{ns}/{robot}/view", self.on_view, QOS)

    def on_view(self, view: Float64MultiArray) -> None:
        # view.data: (n + 1) rows of 8: [tick k, t, index, n, ghost_x, ghost_y, 0, 0], then per
        # robot [x, y, theta1, theta2, v, omega1, omega2, tick of that state (-1: none)]
        answer = Float64MultiArray()
        answer.data = self.step.answer(view.data)  # [k + 1, 7 state values, 3 sigma values]
        self.answers.publish(answer)


def main() -> None:
    rclpy.init()
    node = PlayRobot(Path(sys.argv[1]), sys.argv[2], *sys.argv[3:4])
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
