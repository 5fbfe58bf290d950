"""The ROS 2 messages' bytes (ros2/topics.py, ros2/cdr.py): every fast path gives what rosbags'
serializer gives for the same message, rclpy reads them as the values put in, and the bridge's
and the export's paths give the same bytes. Pure: no process, no DDS traffic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trailerflock.agents.agent import Agent
from trailerflock.agents.lyapunov import body_positions, targets
from trailerflock.scenario import InputError, load

topics = pytest.importorskip("trailerflock.ros2.topics", reason="pip install 'trailerflock[mcap]'")
cdr = pytest.importorskip("trailerflock.ros2.cdr")
pytest.importorskip("rosbags", reason="pip install 'trailerflock[mcap]'")


@pytest.fixture(scope="module")
def enc():
    return topics.Encoder(load("arrowhead"), topics.namespace("20261224-014039-1dd820"))


@pytest.fixture(scope="module")
def flock():
    sc = load("arrowhead")
    rng = np.random.default_rng(7)
    state = sc.start_state()[None] + rng.normal(size=(40, sc.n, 7))
    state[3, 2, 2] = 7.5  # a heading beyond pi
    return np.arange(40) * sc.H + 0.05, state


def _odometry_by_rosbags(enc, i, t, s):
    """The same Odometry built field by field and serialized by rosbags (no template)."""
    T = cdr.types()
    sec, ns = (int(a[0]) for a in cdr.stamp([t]))
    cov = np.zeros(36)
    msg = T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id="map"),
        child_frame_id=f"{enc.ids[i]}/tractor",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=s[0], y=s[1], z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(s[2] / 2), w=math.cos(s[2] / 2))),
            covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=s[4], y=0.0, z=0.0),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=s[5])),
            covariance=cov),
    )  # fmt: skip
    return cdr.encode(msg, "nav_msgs/msg/Odometry")


def test_odometry_is_rosbags_bytes_and_its_values(enc, flock):
    t, state = flock
    rows = enc.rows(t, state)
    for k in (0, 3, 39):
        for i in range(len(enc.ids)):
            got = rows[k][1][i]
            assert got == _odometry_by_rosbags(enc, i, t[k], state[k, i].tolist())
            back = cdr.decode(got, "nav_msgs/msg/Odometry")
            p, q = back.pose.pose, back.pose.pose.orientation
            assert (p.position.x, p.position.y) == (state[k, i, 0], state[k, i, 1])
            assert back.twist.twist.linear.x == state[k, i, 4]
            assert back.twist.twist.angular.z == state[k, i, 5]
            d = (2 * math.atan2(q.z, q.w) - state[k, i, 2] + math.pi) % (2 * math.pi) - math.pi
            assert abs(d) <= 1e-15 * max(1.0, abs(state[k, i, 2]))


def test_a_batch_of_rows_is_its_rows_one_by_one(enc, flock):
    """The bridge publishes batches of any size, the export blocks of 2048: a row's bytes do
    not depend on the batch it came in."""
    t, state = flock
    batch = enc.rows(t, state)
    for k in range(len(t)):
        assert enc.row(t[k], state[k]) == batch[k]
    assert enc.rows(t[5:9], state[5:9]) == batch[5:9]
    clock = cdr.decode(batch[7][0], "rosgraph_msgs/msg/Clock").clock
    assert [clock.sec, clock.nanosec] == [int(a[0]) for a in cdr.stamp([t[7]])]


def test_trailer_pose_is_the_trailer_bodys_centre(enc, flock):
    t, state = flock
    b = body_positions(state, enc.p)
    rows = enc.rows(t, state)
    for i in range(len(enc.ids)):
        for k in (0, 17):
            back = cdr.decode(rows[k][2][i], "geometry_msgs/msg/PoseStamped")
            assert (back.pose.position.x, back.pose.position.y) == tuple(b[k, i, 1])
            assert back.header.frame_id == "map"


def test_stamps_are_round_t_times_1e9_ns():
    sec, ns = cdr.stamp([0.0, 0.30000000000000004, 3620.8, 1.9999999999])
    assert sec.tolist() == [0, 0, 3620, 2] and ns.tolist() == [0, 300000000, 800000000, 0]


def test_health_and_views_keep_every_bit(enc):
    rng = np.random.default_rng(3)
    values = rng.normal(size=(5, len(enc.health_labels)))
    values[4, 4] = math.nan
    msgs = enc.health(values)
    for k in range(5):
        back = cdr.decode(msgs[k], "std_msgs/msg/Float64MultiArray")
        assert back.layout.dim[0].label == ",".join(enc.health_labels)
        np.testing.assert_array_equal(back.data, values[k])
    sc = load("arrowhead")
    view = sc.start_state() + rng.normal(size=(sc.n, 7))
    ticks = np.array([4, 5, 5, -1, 3, 5])
    back = cdr.decode(enc.view(5, 0.5, 2, view, ticks), "std_msgs/msg/Float64MultiArray")
    rows = np.asarray(back.data).reshape(sc.n + 1, 8)
    ghost = targets(view[:, :2], sc.flock_params())[2]
    assert rows[0].tolist() == [5, 0.5, 2, sc.n, ghost[0], ghost[1], 0, 0]
    np.testing.assert_array_equal(rows[1:, :7], view)
    assert rows[1:, 7].tolist() == ticks.tolist()


def test_markers_one_set_per_robot_and_the_obstacles(enc, flock):
    t, state = flock
    k = 11
    trail = topics.trails(state[..., :2], [k])
    assert np.array_equal(trail[0], state[topics.trail_ticks(k), :, :2].transpose(1, 0, 2))
    msg = enc.markers(t[k : k + 1], state[k : k + 1], trail)[0]
    back = cdr.decode(msg, "visualization_msgs/msg/MarkerArray")
    by_ns: dict[str, list[int]] = {}
    for m in back.markers:
        by_ns.setdefault(m.ns, []).append(m.id)
        assert m.header.frame_id == "map"
    assert by_ns == {rid: list(range(8)) for rid in enc.ids}
    strip = back.markers[6].points  # A1's trail
    assert len(strip) == topics.TRAIL_POINTS
    assert (strip[-1].x, strip[-1].y) == tuple(state[k, 0, :2])
    obst = cdr.decode(enc.obstacles(), "visualization_msgs/msg/MarkerArray").markers
    sc = load("arrowhead")
    assert [m.ns for m in obst] == ["obstacles"] * len(sc.obstacles) + ["target"]
    assert [(m.pose.position.x, m.scale.x / 2) for m in obst[:-1]] == [
        (o.x, o.radius) for o in sc.obstacles
    ]


def test_trail_ticks_and_marker_rows():
    assert topics.trail_ticks(0).tolist() == [0] * topics.TRAIL_POINTS
    got = topics.trail_ticks(1000)
    assert got[-1] == 1000 and got[0] == 1000 - 5 * (topics.TRAIL_POINTS - 1)
    assert np.all(np.diff(got) == 5)
    assert topics.marker_rows(12) == [0, 5, 10, 12] and topics.marker_rows(10) == [0, 5, 10]


def test_names_are_ros_names():
    assert topics.namespace("20261224-014039-1dd820") == "/trailerflock/r20261224_014039_1dd820"
    assert topics.node_name("a-b") == "trailerflock_bridge_ra_b"
    names = [t.name for t in topics.topics("/ns", ["A1", "A2"], played=["A2"])]
    assert "/ns/A2/view" in names and "/ns/A2/answer" in names and "/ns/A1/view" not in names


def test_a_template_refuses_a_field_it_cannot_place():
    T = cdr.types()

    def make(data=""):  # a string field changes the size: no fixed layout
        return T["std_msgs/msg/String"](data="x" * int(data or 0))

    with pytest.raises(ValueError, match="size"):
        cdr.Template.of("std_msgs/msg/String", make, {"data": cdr.INT32})


def test_rclpy_reads_the_bytes():
    pytest.importorskip("rclpy", reason="pip install 'trailerflock[ros2]'")
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import MarkerArray

    sc = load("arrowhead")
    e = topics.Encoder(sc, "/x")
    s = sc.start_state()
    _, odom, _ = e.row(1.5, s)
    back = deserialize_message(odom[3], Odometry)
    assert back.pose.pose.position.x == s[3, 0] and back.header.stamp.sec == 1
    assert back.header.stamp.nanosec == 500_000_000 and back.child_frame_id == "A4/tractor"
    assert len(deserialize_message(e.obstacles(), MarkerArray).markers) == len(sc.obstacles) + 1


def test_agent_step_is_the_agents_own_period():
    from trailerflock.ros2.robot import AgentStep

    sc = load("arrowhead")
    me = 2
    path = _scenario_file(sc)
    step = AgentStep(path, "A3")
    agent = Agent(sc, me, "x")
    view = sc.start_state()
    used = np.zeros(sc.n, np.int64)
    want = agent.peer_model.advance(view.copy(), used.copy(), 0)
    e = topics.Encoder(sc, "/x")
    data = cdr.decode(e.view(0, 0.0, me, view, used), "std_msgs/msg/Float64MultiArray").data
    got = step.answer(data)
    assert got[0] == 1.0
    assert np.array_equal(got[1:8], want.state[me]) and np.array_equal(got[8:], want.sigma[me])
    assert step.answer(data) == got  # a view delivered twice: the same answer
    with pytest.raises(InputError, match="Z9"):
        AgentStep(path, "Z9")


def _scenario_file(sc):
    import tempfile
    from pathlib import Path

    from trailerflock.scenario import to_toml

    path = Path(tempfile.mkdtemp(prefix="tf-ros2-")) / "scenario.toml"
    path.write_text(to_toml(sc))
    return path


def test_answers_are_checked():
    from trailerflock.ros2.bridge import answer_problem

    good = [3.0, *([0.5] * 10)]
    assert answer_problem(good, 3) == ""
    assert answer_problem(good[:-1], 3).startswith("length")
    assert answer_problem(good, 4).startswith("tick")
    bad = list(good)
    bad[5] = math.inf
    assert answer_problem(bad, 3) == "not_finite: v"
