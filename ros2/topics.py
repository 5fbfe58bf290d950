"""What trailerflock says in ROS 2: topics, types, QoS, frames, and the bytes of every message.

The live bridge (ros2/bridge.py) and the MCAP export (ros2/export.py) both take their messages
from `Encoder`, so a topic carries the same bytes live and in the file. docs/ros2.md is the
reader's version of this module. Pure: numpy and rosbags' definitions (ros2/cdr.py), no rclpy.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version

import numpy as np

from ..agents.lyapunov import body_positions, targets
from ..recorder.palette import OBSTACLE_COLOR, TARGET_COLOR, robot_colors
from ..recorder.shapes import outlines
from . import cdr

FRAME = "map"  # the fixed frame of every pose and marker (RViz: Fixed Frame = map)
MARKER_EVERY = 5  # ticks between two MarkerArrays of the flock (and the last row)
TRAIL_POINTS = 121  # a trail: the tractor centre every MARKER_EVERY ticks, the last 600 ticks
LINE_STRIP, LINE_LIST, CYLINDER, SPHERE, TEXT_VIEW_FACING = 4, 5, 3, 2, 9  # Marker types
HEALTH_FIELDS = ("t", "L", "dLdt", "dissipation", "power", "clearance_obstacle", "clearance_robot")
VIEW_COLUMNS = ("x", "y", "theta1", "theta2", "v", "omega1", "omega2", "tick")
VIEW_HEADER = ("tick", "t", "index", "n", "ghost_x", "ghost_y", "unused", "unused")
ANSWER_FIELDS = ("tick", "x", "y", "theta1", "theta2", "v", "omega1", "omega2",
                 "sigma1", "sigma2", "sigma3")  # fmt: skip


RowMessages = tuple[bytes, list[bytes], list[bytes]]  # /clock, odometry and trailer per robot


@dataclass(frozen=True)
class Qos:
    """A topic's QoS: reliability, history depth (0: keep all) and durability."""

    reliability: str = "reliable"  # or "best_effort"
    depth: int = 100
    durability: str = "volatile"  # or "transient_local": a late subscriber gets the last `depth`


STREAM = Qos()  # every tick's messages: a subscriber that keeps up loses none
LATCHED = Qos(depth=1, durability="transient_local")  # once per run: a late RViz sees it
# a played robot's view and answer: one question at a time, and the latest one reaches a node (or
# a bridge) that matched after it was published
LOCKSTEP = Qos(depth=1, durability="transient_local")


@dataclass(frozen=True)
class Topic:
    name: str
    typename: str
    qos: Qos
    what: str


def namespace(run: str) -> str:
    """The run's ROS namespace, /trailerflock/r<run id> with '-' as '_' (ROS names allow
    letters, digits and '_'; a token must not start with a digit)."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", run)
    return f"/trailerflock/r{token}"


def is_namespace(name: str) -> bool:
    """An absolute ROS 2 namespace: /token(/token)*, tokens of letters, digits and '_', not
    starting with a digit (the check of `--ros2-namespace`, `ros2 --namespace`, `export
    --namespace`)."""
    return re.fullmatch(r"(/[A-Za-z_][A-Za-z0-9_]*)+", name) is not None


def version_string() -> str:
    """This trailerflock's version ("unknown" when it is not installed as a package)."""
    try:
        return version("trailerflock")
    except PackageNotFoundError:
        return "unknown"


def node_name(run: str) -> str:
    """The bridge's ROS node name for run `run`: trailerflock_bridge_r<run id with '_'>."""
    return "trailerflock_bridge_r" + re.sub(r"[^A-Za-z0-9_]", "_", run)


def topics(ns: str, ids: Sequence[str], played: Sequence[str] = ()) -> list[Topic]:
    """Every topic of a run under namespace `ns`, for robots `ids` (`played`: robots a ROS node
    plays through the bridge). /tf is the export's only (ros2/export.py)."""
    out = [
        Topic("/clock", "rosgraph_msgs/msg/Clock", STREAM, "sim time k·H of every row"),
        Topic(f"{ns}/health", "std_msgs/msg/Float64MultiArray", STREAM,
              "per row: " + ", ".join(health_labels(ids))),
        Topic(f"{ns}/markers", "visualization_msgs/msg/MarkerArray", STREAM,
              f"the flock every {MARKER_EVERY} ticks and at the last row"),
        Topic(f"{ns}/obstacles", "visualization_msgs/msg/MarkerArray", LATCHED,
              "the obstacles and the leader's target"),
        Topic(f"{ns}/run", "std_msgs/msg/String", LATCHED, "provenance (JSON)"),
        Topic(f"{ns}/end", "std_msgs/msg/String", LATCHED, "the ending (JSON)"),
    ]  # fmt: skip
    for rid in ids:
        out.append(Topic(f"{ns}/{rid}/odom", "nav_msgs/msg/Odometry", STREAM,
                         "the tractor: pose of its centre, twist v and omega1"))  # fmt: skip
        out.append(Topic(f"{ns}/{rid}/trailer", "geometry_msgs/msg/PoseStamped", STREAM,
                         "the trailer: pose of its centre, heading theta2"))  # fmt: skip
    for rid in played:
        out.append(Topic(f"{ns}/{rid}/view", "std_msgs/msg/Float64MultiArray", LOCKSTEP,
                         "what the played robot knows at tick k (bridge -> node)"))  # fmt: skip
        out.append(Topic(f"{ns}/{rid}/answer", "std_msgs/msg/Float64MultiArray", LOCKSTEP,
                         "its state of tick k + 1 and sigma (node -> bridge)"))  # fmt: skip
    return out


def health_labels(ids: Sequence[str]) -> list[str]:
    return [*HEALTH_FIELDS, *(f"peer_age_{rid}" for rid in ids)]


def tractor_frame(rid: str) -> str:
    return f"{rid}/tractor"


def trailer_frame(rid: str) -> str:
    return f"{rid}/trailer"


def quaternion_zw(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The z and w of the rotation by theta about z (x = y = 0)."""
    half = np.asarray(theta, dtype=np.float64) / 2
    return np.sin(half), np.cos(half)


def provenance(scenario, run_id: str | None, extra: dict | None = None) -> dict[str, str]:
    """What produced a run, as str -> str (the MCAP file's metadata and the `run` topic)."""
    from ..scenario import to_toml

    own = version_string()
    comm, plant = scenario.comm, scenario.plant
    laws = sorted({c.describe() for c in scenario.controllers()})
    out = {
        "trailerflock_version": own,
        "scenario": scenario.name,
        "run_id": run_id or "",
        "robots": ",".join(scenario.ids),
        "H": repr(scenario.H),
        "dt": repr(scenario.dt),
        "t_max": repr(scenario.t_max),
        "laws": ",".join(laws),
        "peer_model": comm.peer_model,
        "comm_seed": str(comm.seed),
        "delay": repr(comm.delay),
        "jitter": repr(comm.jitter),
        "drop": repr(comm.drop),
        "plant_seed": str(plant.seed),
        "scenario_toml": to_toml(scenario),
    }
    out.update(extra or {})
    return out


class Encoder:
    """The bytes of every message of one run (scenario `sc`, namespace `ns`)."""

    def __init__(self, sc, ns: str):
        self.sc, self.ns, self.ids = sc, ns, list(sc.ids)
        self.p = sc.flock_params()
        T = cdr.types()
        self.T = T
        self.health_labels = health_labels(self.ids)
        stamp = {"sec": "<i4", "nanosec": "<u4"}
        self._clock = cdr.Template.of(
            "rosgraph_msgs/msg/Clock",
            lambda clock__sec=0, clock__nanosec=0: T["rosgraph_msgs/msg/Clock"](
                clock=self._time(clock__sec, clock__nanosec)),
            {"clock.sec": "<i4", "clock.nanosec": "<u4"},
        )  # fmt: skip
        pose_fields = {"x": "<f8", "y": "<f8", "qz": "<f8", "qw": "<f8"}
        self._odom = [
            cdr.Template.of("nav_msgs/msg/Odometry", self._odometry(rid),
                            {**stamp, **pose_fields, "v": "<f8", "w1": "<f8"})
            for rid in self.ids
        ]  # fmt: skip
        self._trailer = cdr.Template.of(
            "geometry_msgs/msg/PoseStamped", self._pose_stamped, {**stamp, **pose_fields}
        )
        width = len(self.health_labels)
        self._health = cdr.Template.of(
            "std_msgs/msg/Float64MultiArray", self._array(self.health_labels, width),
            {f"data.{j}": "<f8" for j in range(width)},
        )  # fmt: skip
        n = len(self.ids)
        tf_fields = {**stamp}
        for i in range(2 * n):
            tf_fields.update({f"{i}.x": "<f8", f"{i}.y": "<f8", f"{i}.qz": "<f8",
                              f"{i}.qw": "<f8"})  # fmt: skip
        self._tf = cdr.Template.of("tf2_msgs/msg/TFMessage", self._tf_message, tf_fields)
        odom_f, pose_f = ("x", "y", "qz", "qw", "v", "w1"), ("x", "y", "qz", "qw")
        self._bundle = cdr.Bundle([(self._clock, ()), *[
            part for i in range(n) for part in ((self._odom[i], odom_f), (self._trailer, pose_f))
        ]])  # fmt: skip
        names = self._marker_fields()
        markers = cdr.Template.of(
            "visualization_msgs/msg/MarkerArray", self._marker_array,
            {**{name: cdr.FLOAT for name in names}, "sec": cdr.INT32, "nanosec": cdr.UINT32},
        )  # fmt: skip
        self._markers = cdr.Bundle([(markers, names)])
        self.view_rows = n + 1
        view_width = 8 * (n + 1)
        self._view = cdr.Template.of(
            "std_msgs/msg/Float64MultiArray", self._view_array(n),
            {f"data.{j}": "<f8" for j in range(view_width)},
        )  # fmt: skip

    # ------------------------------------------------------------ prototypes (rosbags objects)

    def _time(self, sec=0, nanosec=0):
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def _header(self, sec=0, nanosec=0, frame=FRAME):
        return self.T["std_msgs/msg/Header"](stamp=self._time(sec, nanosec), frame_id=frame)

    def _pose(self, x=0.0, y=0.0, qz=0.0, qw=0.0):
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=qw),
        )

    def _vec(self, x=0.0, y=0.0, z=0.0):
        return self.T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def _odometry(self, rid: str):
        T = self.T

        def make(sec=0, nanosec=0, x=0.0, y=0.0, qz=0.0, qw=0.0, v=0.0, w1=0.0):
            cov = np.zeros(36)
            return T["nav_msgs/msg/Odometry"](
                header=self._header(sec, nanosec),
                child_frame_id=tractor_frame(rid),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=self._pose(x, y, qz, qw), covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=self._vec(v), angular=self._vec(z=w1)),
                    covariance=cov),
            )  # fmt: skip

        return make

    def _pose_stamped(self, sec=0, nanosec=0, x=0.0, y=0.0, qz=0.0, qw=0.0):
        return self.T["geometry_msgs/msg/PoseStamped"](
            header=self._header(sec, nanosec), pose=self._pose(x, y, qz, qw)
        )

    def _array(self, labels: Sequence[str], width: int, rows: int | None = None):
        T = self.T

        def make(**kw):
            data = np.array([kw.get(f"data__{j}", 0.0) for j in range(width)], np.float64)
            if rows is None:
                dims = [T["std_msgs/msg/MultiArrayDimension"](
                    label=",".join(labels), size=width, stride=width)]  # fmt: skip
            else:
                cols = width // rows
                dims = [
                    T["std_msgs/msg/MultiArrayDimension"](
                        label=labels[0], size=rows, stride=width),
                    T["std_msgs/msg/MultiArrayDimension"](
                        label=labels[1], size=cols, stride=cols),
                ]  # fmt: skip
            return T["std_msgs/msg/Float64MultiArray"](
                layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0), data=data
            )

        return make

    def _view_array(self, n: int):
        rows = ",".join(["header", *self.ids])
        return self._array((rows, ",".join(VIEW_COLUMNS)), 8 * (n + 1), rows=n + 1)

    def _tf_message(self, sec=0, nanosec=0, **kw):
        T = self.T
        transforms = []
        for i in range(2 * len(self.ids)):
            rid = self.ids[i // 2]
            child = tractor_frame(rid) if i % 2 == 0 else trailer_frame(rid)
            g = {k: kw.get(f"{i}__{k}", 0.0) for k in ("x", "y", "qz", "qw")}
            transforms.append(T["geometry_msgs/msg/TransformStamped"](
                header=self._header(sec, nanosec), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=self._vec(g["x"], g["y"]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=g["qz"],
                                                               w=g["qw"])),
            ))  # fmt: skip
        return T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    # ------------------------------------------------------------ per-row messages, m at once

    def poses(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(m, n, 2, 2) body centres and (m, n, 2) headings (tractor, trailer) of states
        (m, n, 7), in the model's geometry."""
        s = np.asarray(state, dtype=np.float64)
        return body_positions(s, self.p), s[..., 2:4]

    def rows(self, t: np.ndarray, state: np.ndarray) -> list[RowMessages]:
        """Rows' /clock, Odometry per robot and trailer pose per robot (times t (m,), states
        (m, n, 7)), made in one assignment per batch: the tractor's centre, heading theta1 and
        twist (v, omega1), the trailer body's centre and heading theta2."""
        sec, ns = cdr.stamp(t)
        s = np.asarray(state, dtype=np.float64)
        bodies, heading = self.poses(s)
        qz, qw = quaternion_zw(heading)
        m, n = s.shape[0], s.shape[1]
        v = np.empty((m, n, 2, 4))  # per robot: odometry x y qz qw, then trailer x y qz qw
        v[..., 0], v[..., 1] = bodies[..., 0], bodies[..., 1]
        v[..., 2], v[..., 3] = qz, qw
        floats = np.concatenate([v[:, :, 0], s[:, :, 4:6], v[:, :, 1]], axis=2)  # + v, w1
        return [(p[0], p[1::2], p[2::2]) for p in self._bundle.fill(floats.reshape(m, -1), sec, ns)]

    def row(self, t: float, state: np.ndarray) -> RowMessages:
        """`rows` of one row."""
        return self.rows(np.array([t]), np.asarray(state)[None])[0]

    def health(self, values: np.ndarray) -> list[bytes]:
        """values (m, 7 + n) in the order of `health_labels` (`health_values`)."""
        v = np.asarray(values, dtype=np.float64)
        fields = {f"data.{j}": v[:, j] for j in range(v.shape[1])}
        return cdr.rows_bytes(self._health.fill(fields, len(v)))

    def tf(self, t: np.ndarray, state: np.ndarray) -> list[bytes]:
        """/tf (the export's): map -> <id>/tractor and map -> <id>/trailer for every robot."""
        sec, ns = cdr.stamp(t)
        bodies, heading = self.poses(state)
        values: dict[str, np.ndarray] = {"sec": sec, "nanosec": ns}
        for i in range(len(self.ids)):
            for m in range(2):
                qz, qw = quaternion_zw(heading[:, i, m])
                j = 2 * i + m
                values.update({f"{j}.x": bodies[:, i, m, 0], f"{j}.y": bodies[:, i, m, 1],
                               f"{j}.qz": qz, f"{j}.qw": qw})  # fmt: skip
        return cdr.rows_bytes(self._tf.fill(values, len(t)))

    def view(self, k: int, t: float, me: int, view: np.ndarray, ticks: np.ndarray) -> bytes:
        """A played robot's view of tick k: its header row and one row per robot (its state in
        the view and the tick of that state, -1: none)."""
        n = len(self.ids)
        ghost = targets(view[:, :2], self.p)[me]
        rows = np.zeros((n + 1, 8))
        rows[0, :6] = (k, t, me, n, ghost[0], ghost[1])
        rows[1:, :7] = view
        rows[1:, 7] = ticks
        flat = rows.reshape(-1)
        return self._view.one({f"data.{j}": flat[j] for j in range(flat.size)})

    # ------------------------------------------------------------ markers and one-off messages

    def markers(self, t: np.ndarray, state: np.ndarray, trail: np.ndarray) -> list[bytes]:
        """The flock at rows of times t (m,), states (m, n, 7) and trails (m, n, TRAIL_POINTS,
        2) (`trails`: the tractor centres at `trail_ticks`) as MarkerArrays. Per robot
        (marker namespace = its id): the tractor and trailer outlines (ids 0, 1), the drawbar
        (2), the two protective discs (3, 4), its ghost target (5; the leader's: its target),
        the trail (6) and the label (7)."""
        s = np.asarray(state, dtype=np.float64)
        m, n = s.shape[0], s.shape[1]
        tractor, trailer, bar = outlines(s, self.p)
        bodies = body_positions(s, self.p)
        ghosts = targets(s[..., :2], self.p)
        label = s[..., :2] + np.array([0.0, -0.8])
        parts = [tractor, trailer, bar, bodies[..., 0, :], bodies[..., 1, :], ghosts,
                 np.asarray(trail, dtype=np.float64), label]  # fmt: skip
        values = np.concatenate([x.reshape(m, n, -1) for x in parts], axis=2).reshape(m, -1)
        sec, ns = cdr.stamp(t)
        return [parts[0] for parts in self._markers.fill(values, sec, ns)]

    def _marker_array(self, **kw):
        """The flock's MarkerArray prototype; kw: the FLOAT fields (`_marker_fields`)."""
        T, r = self.T, self.p.radii
        colors = robot_colors(len(self.ids)) / 255.0
        sec, ns = kw.get("sec", 0), kw.get("nanosec", 0)
        out = []
        for i, rid in enumerate(self.ids):
            c = colors[i]

            def f(name, i=i):
                return kw.get(f"{i}__{name}", 0.0)

            def pts(name, count, i=i):
                return [T["geometry_msgs/msg/Point"](x=f(f"{name}{j}x"), y=f(f"{name}{j}y"), z=0.0)
                        for j in range(count)]  # fmt: skip

            def marker(mid, kind, points=(), x=0.0, y=0.0, scale=(0.05, 0.0, 0.0), alpha=1.0,
                       text="", rid=rid, c=c):  # fmt: skip
                return T["visualization_msgs/msg/Marker"](
                    header=self._header(sec, ns), ns=rid, id=mid, type=kind, action=0,
                    pose=self._pose(x, y, qw=1.0), scale=self._vec(*scale),
                    color=self._color(c, alpha), lifetime=self._duration(), frame_locked=False,
                    points=list(points), colors=[], texture_resource="", texture=self._image(),
                    uv_coordinates=[], text=text, mesh_resource="", mesh_file=self._mesh(),
                    mesh_use_embedded_materials=False,
                )  # fmt: skip

            out.append(marker(0, LINE_STRIP, pts("tractor", 5)))
            out.append(marker(1, LINE_STRIP, pts("trailer", 5)))
            out.append(marker(2, LINE_LIST, pts("bar", 2)))
            for b in range(2):
                d = 2 * r[b]
                out.append(marker(3 + b, CYLINDER, x=f(f"disc{b}x"), y=f(f"disc{b}y"),
                                  scale=(d, d, 0.01), alpha=0.25))  # fmt: skip
            out.append(marker(5, SPHERE, x=f("ghostx"), y=f("ghosty"), scale=(0.3, 0.3, 0.3),
                              alpha=0.6))  # fmt: skip
            out.append(marker(6, LINE_STRIP, pts("trail", TRAIL_POINTS), scale=(0.03, 0, 0),
                              alpha=0.6))  # fmt: skip
            out.append(marker(7, TEXT_VIEW_FACING, x=f("labelx"), y=f("labely"),
                              scale=(0.0, 0.0, 0.5), text=rid))  # fmt: skip
        return T["visualization_msgs/msg/MarkerArray"](markers=out)

    def _marker_fields(self) -> list[str]:
        """The FLOAT fields of the flock's MarkerArray, in `markers`' value order."""
        names = []
        for i in range(len(self.ids)):
            for part, count in (("tractor", 5), ("trailer", 5), ("bar", 2), ("disc0", 0),
                                ("disc1", 0), ("ghost", 0), ("trail", TRAIL_POINTS),
                                ("label", 0)):  # fmt: skip
                if count:
                    for j in range(count):
                        names += [f"{i}.{part}{j}x", f"{i}.{part}{j}y"]
                else:
                    names += [f"{i}.{part}x", f"{i}.{part}y"]
        return names

    def obstacles(self) -> bytes:
        """The obstacles (marker namespace `obstacles`, one cylinder each, ids 0..q-1) and the
        leader's target disc (namespace `target`, id 0)."""
        T, p = self.T, self.p
        grey = np.array(OBSTACLE_COLOR) / 255.0
        out = []

        def disc(ns, mid, x, y, radius, color, alpha):
            return T["visualization_msgs/msg/Marker"](
                header=self._header(), ns=ns, id=mid, type=3, action=0,
                pose=self._pose(float(x), float(y), qw=1.0),
                scale=self._vec(2 * float(radius), 2 * float(radius), 0.5),
                color=self._color(color, alpha), lifetime=self._duration(), frame_locked=False,
                points=[], colors=[], texture_resource="", texture=self._image(),
                uv_coordinates=[], text="", mesh_resource="", mesh_file=self._mesh(),
                mesh_use_embedded_materials=False,
            )  # fmt: skip

        for j, (x, y, radius) in enumerate(np.asarray(p.obstacles).reshape(-1, 3)):
            out.append(disc("obstacles", j, x, y, radius, grey, 1.0))
        gold = np.array(TARGET_COLOR) / 255.0
        out.append(disc("target", 0, p.target[0], p.target[1], p.target_radius, gold, 0.4))
        return cdr.encode(T["visualization_msgs/msg/MarkerArray"](markers=out),
                          "visualization_msgs/msg/MarkerArray")  # fmt: skip

    def string(self, text: str) -> bytes:
        return cdr.encode(self.T["std_msgs/msg/String"](data=text), "std_msgs/msg/String")

    def json(self, value: dict) -> bytes:
        return self.string(json.dumps(value, sort_keys=True))

    def _color(self, c, alpha):
        return self.T["std_msgs/msg/ColorRGBA"](r=float(c[0]), g=float(c[1]), b=float(c[2]),
                                                a=float(alpha))  # fmt: skip

    def _duration(self):
        return self.T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0)

    def _image(self):
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self._header(frame=""), format="", data=np.zeros(0, np.uint8)
        )

    def _mesh(self):
        return self.T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8))


def trail_ticks(k: int, every: int = MARKER_EVERY) -> np.ndarray:
    """The ticks whose tractor centres make row k's trail: k, k - every, ... (TRAIL_POINTS of
    them, oldest first, none before 0: the start repeats until the trail is full)."""
    return np.maximum(k - every * np.arange(TRAIL_POINTS - 1, -1, -1), 0)


def trails(xy: np.ndarray, ticks: Sequence[int], every: int = MARKER_EVERY) -> np.ndarray:
    """The trails (m, n, TRAIL_POINTS, 2) of rows `ticks` (m,), from the tractor centres xy
    (K, n, 2) of every row up to them: `markers`' trail argument."""
    idx = np.stack([trail_ticks(k, every) for k in ticks])  # (m, P)
    return np.asarray(xy)[idx].transpose(0, 2, 1, 3)


def marker_rows(last: int, every: int = MARKER_EVERY) -> list[int]:
    """The rows of a run ending at `last` that get a MarkerArray: every `every`-th and the last."""
    out = list(range(0, last + 1, every))
    if out[-1] != last:
        out.append(last)
    return out


def health_values(arrays, delta: Sequence[float] | None = None) -> np.ndarray:
    """The health rows (K, 7 + n), in `health_labels` order, of a run's trajectory arrays (the
    keys of trajectory.npz: t, lyapunov, power, clearance, peer_age, and dissipation when the
    run recorded it, else computed from state with the gains' `delta`). dLdt = dissipation +
    power (NaN where power is: the last row)."""
    from ..agents.plant import dissipation

    t = np.asarray(arrays["t"], dtype=np.float64)
    if "dissipation" in arrays:
        diss = np.asarray(arrays["dissipation"], dtype=np.float64)
    elif delta is not None:
        diss = np.asarray(dissipation(arrays["state"], tuple(delta)), dtype=np.float64)
    else:
        raise ValueError("no dissipation in the arrays and no delta to compute it")
    power = np.asarray(arrays["power"], dtype=np.float64)
    clearance = np.asarray(arrays["clearance"], dtype=np.float64).reshape(len(t), 2)
    age = np.asarray(arrays["peer_age"], dtype=np.float64).reshape(len(t), -1)
    cols = [t, np.asarray(arrays["lyapunov"], dtype=np.float64), diss + power, diss, power,
            clearance[:, 0], clearance[:, 1]]  # fmt: skip
    return np.column_stack([*cols, age])
