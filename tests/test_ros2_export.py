"""`trailerflock export RUN --mcap FILE`: the file read back with decoders that are not ours
(mcap's reader, mcap_ros2's decoder from the schema text, Rerun's MCAP loader) equals the run's
trajectory.npz; the same folder gives the same bytes; bad input is one error line."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import trailerflock as tf
from trailerflock.agents.lyapunov import body_positions
from trailerflock.agents.plant import dissipation
from trailerflock.experiment import cli
from trailerflock.ros2 import topics

INSTALL = "pip install 'trailerflock[mcap]' mcap-ros2-support"


def need_modules(*names: str) -> None:
    """Skip (with the install line) when a module is missing; fail instead when CI is set."""
    missing = [n for n in names if importlib.util.find_spec(n) is None]
    if not missing:
        return
    msg = f"{', '.join(missing)} missing; install with: {INSTALL}"
    if os.environ.get("CI"):
        pytest.fail(f"{msg} [CI is set: a missing module fails]", pytrace=False)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "short-run"
    sc = tf.as_scenario("arrowhead").with_time(t_max=5)
    tf.run(sc, distributed=False, record=False, out=out)
    return out


@pytest.fixture(scope="module")
def exported(run_dir, tmp_path_factory) -> Path:
    need_modules("mcap", "mcap_ros2", "rosbags")
    from trailerflock.ros2.export import export_mcap

    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    stats = export_mcap(run_dir, path)
    assert stats["bytes"] == path.stat().st_size > 0
    return path


@pytest.fixture(scope="module")
def decoded(exported):
    """Every message decoded by mcap_ros2 (from the schema text): topic -> [(log_time,
    publish_time, message)], the log times in file order, the metadata and the header."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = defaultdict(list)
    order = []
    with open(exported, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out[channel.topic].append((message.log_time, message.publish_time, msg))
            order.append(message.log_time)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return out, order, metadata, header


@pytest.fixture(scope="module")
def npz(run_dir):
    with np.load(run_dir / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    sc = tf.load(run_dir / "scenario.toml")
    return arrays, sc


def ns_of(run_dir: Path) -> str:
    return topics.namespace(run_dir.name)


def angle_error(a, b) -> np.ndarray:
    """|a - b| modulo 2 pi."""
    d = np.asarray(a) - np.asarray(b)
    return np.abs(np.remainder(d + np.pi, 2 * np.pi) - np.pi)


def test_odometry_and_trailer_equal_the_trajectory(decoded, npz, run_dir):
    msgs, _, _, _ = decoded
    arrays, sc = npz
    state, t = arrays["state"], arrays["t"]
    K = len(t)
    bodies = body_positions(state, sc.flock_params())
    ns = ns_of(run_dir)
    for i, rid in enumerate(sc.ids):
        odom = msgs[f"{ns}/{rid}/odom"]
        trailer = msgs[f"{ns}/{rid}/trailer"]
        assert len(odom) == len(trailer) == K
        pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for _, _, m in odom])
        twist = np.array([[m.twist.twist.linear.x, m.twist.twist.angular.z] for _, _, m in odom])
        np.testing.assert_array_equal(pos, state[:, i, :2])
        np.testing.assert_array_equal(twist, state[:, i, 4:6])
        q = np.array([[m.pose.pose.orientation.z, m.pose.pose.orientation.w] for _, _, m in odom])
        heading = 2 * np.arctan2(q[:, 0], q[:, 1])
        assert angle_error(heading, state[:, i, 2]).max() <= 1e-15
        assert {m.child_frame_id for _, _, m in odom} == {topics.tractor_frame(rid)}
        assert {m.header.frame_id for _, _, m in odom} == {topics.FRAME}
        tpos = np.array([[m.pose.position.x, m.pose.position.y] for _, _, m in trailer])
        np.testing.assert_array_equal(tpos, bodies[:, i, 1, :])
        tq = np.array([[m.pose.orientation.z, m.pose.orientation.w] for _, _, m in trailer])
        assert angle_error(2 * np.arctan2(tq[:, 0], tq[:, 1]), state[:, i, 3]).max() <= 1e-15
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in trailer]
        assert stamps == [lt for lt, _, _ in trailer] == [pt for _, pt, _ in trailer]


def test_clock_and_log_times(decoded, npz):
    msgs, order, _, header = decoded
    arrays, sc = npz
    K = len(arrays["t"])
    clock = [m.clock.sec * 10**9 + m.clock.nanosec for _, _, m in msgs["/clock"]]
    assert clock == [round(k * sc.H * 1e9) for k in range(K)]
    assert all(b > a for a, b in zip(clock, clock[1:], strict=False))
    assert [lt for lt, _, _ in msgs["/clock"]] == clock
    assert all(b >= a for a, b in zip(order, order[1:], strict=False))  # log-time order
    assert order[0] == 0 and order[-1] == clock[-1]
    for topic, got in msgs.items():
        assert all(lt == pt for lt, pt, _ in got), topic  # publish_time = log_time
        assert {lt for lt, _, _ in got} <= set(clock), topic  # every time a row's
    assert header.profile == "ros2"


def test_health_equals_the_trajectory_columns(decoded, npz, run_dir):
    msgs, _, _, _ = decoded
    arrays, sc = npz
    health = msgs[f"{ns_of(run_dir)}/health"]
    got = np.array([m.data for _, _, m in health], dtype=np.float64)
    labels = topics.health_labels(sc.ids)
    assert health[0][2].layout.dim[0].label == ",".join(labels)
    col = {name: got[:, j] for j, name in enumerate(labels)}
    np.testing.assert_array_equal(col["t"], arrays["t"])
    np.testing.assert_array_equal(col["L"], arrays["lyapunov"])
    np.testing.assert_array_equal(col["power"], arrays["power"])  # NaN in the last row
    assert np.isnan(col["power"][-1]) and np.isnan(col["dLdt"][-1])
    np.testing.assert_array_equal(col["dissipation"], arrays["dissipation"])
    np.testing.assert_array_equal(col["dLdt"], arrays["dissipation"] + arrays["power"])
    np.testing.assert_array_equal(col["clearance_obstacle"], arrays["clearance"][:, 0])
    np.testing.assert_array_equal(col["clearance_robot"], arrays["clearance"][:, 1])
    for i, rid in enumerate(sc.ids):
        np.testing.assert_array_equal(col[f"peer_age_{rid}"], arrays["peer_age"][:, i])


def test_health_without_recorded_dissipation_computes_it(npz):
    arrays, sc = npz
    rest = {k: v for k, v in arrays.items() if k != "dissipation"}
    values = topics.health_values(rest, sc.gains.delta)
    np.testing.assert_array_equal(values[:, 3], dissipation(arrays["state"], sc.gains.delta))
    np.testing.assert_array_equal(values, topics.health_values(arrays))


def test_markers_one_set_per_robot_and_one_per_obstacle(decoded, npz, run_dir):
    msgs, _, _, _ = decoded
    arrays, sc = npz
    state, K = arrays["state"], len(arrays["t"])
    ns = ns_of(run_dir)
    markers = msgs[f"{ns}/markers"]
    rows = topics.marker_rows(K - 1)
    assert [lt for lt, _, _ in markers] == [round(k * sc.H * 1e9) for k in rows]
    for k, (_, _, array) in zip(rows, markers, strict=True):
        by_ns = defaultdict(list)
        for m in array.markers:
            by_ns[m.ns].append(m)
        assert sorted(by_ns) == sorted(sc.ids)
        for i, rid in enumerate(sc.ids):
            assert sorted(m.id for m in by_ns[rid]) == list(range(8))
            trail = next(m for m in by_ns[rid] if m.id == 6)
            assert len(trail.points) == topics.TRAIL_POINTS
            assert (trail.points[-1].x, trail.points[-1].y) == tuple(state[k, i, :2])
            first = topics.trail_ticks(k)[0]
            assert (trail.points[0].x, trail.points[0].y) == tuple(state[first, i, :2])
            label = next(m for m in by_ns[rid] if m.id == 7)
            assert label.text == rid
    (obstacles,) = msgs[f"{ns}/obstacles"]
    assert obstacles[0] == 0
    discs = [m for m in obstacles[2].markers if m.ns == "obstacles"]
    expected = np.asarray(sc.flock_params().obstacles).reshape(-1, 3)
    assert len(discs) == len(expected) > 0
    for m, (x, y, r) in zip(discs, expected, strict=True):
        assert (m.pose.position.x, m.pose.position.y, m.scale.x) == (x, y, 2 * r)
    assert [m.ns for m in obstacles[2].markers].count("target") == 1


def test_tf_has_two_transforms_per_robot_every_row(decoded, npz):
    msgs, _, _, _ = decoded
    arrays, sc = npz
    state = arrays["state"]
    bodies = body_positions(state, sc.flock_params())
    tfs = msgs["/tf"]
    assert len(tfs) == len(arrays["t"])
    frames = [f(rid) for rid in sc.ids for f in (topics.tractor_frame, topics.trailer_frame)]
    for k, (_, _, m) in enumerate(tfs):
        assert len(m.transforms) == 2 * len(sc.ids)
        assert [x.child_frame_id for x in m.transforms] == frames
        assert {x.header.frame_id for x in m.transforms} == {topics.FRAME}
        got = np.array([[x.transform.translation.x, x.transform.translation.y]
                        for x in m.transforms])  # fmt: skip
        np.testing.assert_array_equal(got, bodies[k].reshape(-1, 2))


def test_metadata_run_and_end(decoded, npz, run_dir):
    msgs, _, metadata, _ = decoded
    arrays, sc = npz
    summary = json.loads((run_dir / "summary.json").read_text())
    meta = metadata["trailerflock"]
    assert meta["scenario"] == "arrowhead"
    assert meta["comm_seed"] == str(sc.comm.seed) and meta["plant_seed"] == str(sc.plant.seed)
    assert meta["laws"] == "lbcs"
    assert meta["trailerflock_version"] == tf.__version__
    assert meta["outcome"] == summary["outcome"] == "t_max"
    ns = ns_of(run_dir)
    (run,) = msgs[f"{ns}/run"]
    assert run[0] == 0
    assert json.loads(run[2].data) == topics.provenance(sc, None)
    (end,) = msgs[f"{ns}/end"]
    assert end[0] == round((len(arrays["t"]) - 1) * sc.H * 1e9)
    assert json.loads(end[2].data) == {"outcome": "t_max", "reason": summary["reason"],
                                       "tick": summary["ticks"], "t": summary["t_end"]}  # fmt: skip
    expected = {"/clock", "/tf", f"{ns}/health", f"{ns}/markers", f"{ns}/obstacles",
                f"{ns}/run", f"{ns}/end"}  # fmt: skip
    expected |= {f"{ns}/{rid}/{what}" for rid in sc.ids for what in ("odom", "trailer")}
    assert set(msgs) == expected


def test_channels_offer_their_qos_to_rosbag2(exported, run_dir):
    """rosbag2's `offered_qos_profiles` of every channel, parsed by rosbags' reader: the latched
    topics are transient_local with depth 1, the streams reliable and volatile."""
    from mcap.reader import make_reader
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    ns = ns_of(run_dir)
    with open(exported, "rb") as fh:
        channels = make_reader(fh).get_summary().channels.values()
    offered = {c.topic: parse_qos(c.metadata["offered_qos_profiles"]) for c in channels}
    latched = {f"{ns}/obstacles", f"{ns}/run", f"{ns}/end"}
    for topic, (qos,) in offered.items():
        assert qos.reliability == QosReliability.RELIABLE and qos.history == QosHistory.KEEP_LAST
        if topic in latched:
            assert (qos.durability, qos.depth) == (QosDurability.TRANSIENT_LOCAL, 1), topic
        else:
            assert (qos.durability, qos.depth) == (QosDurability.VOLATILE, 100), topic
        assert qos.deadline.sec == 9223372036 and not qos.avoid_ros_namespace_conventions


def test_the_same_folder_gives_the_same_bytes(exported, run_dir, tmp_path, capsys):
    again = tmp_path / "again.mcap"
    assert cli.main(["export", str(run_dir), "--mcap", str(again), "--quiet"]) == 0
    assert again.read_bytes() == exported.read_bytes()
    copy = tmp_path / run_dir.name  # the same name elsewhere: the same namespace, same bytes
    shutil.copytree(run_dir, copy)
    third = tmp_path / "third.mcap"
    assert cli.main(["export", str(copy), "--mcap", str(third), "--quiet"]) == 0
    assert subprocess.run(["cmp", str(exported), str(third)]).returncode == 0
    assert not list(tmp_path.glob(".*.tmp-*"))


def test_namespace_from_run_json_and_from_the_flag(run_dir, tmp_path):
    need_modules("mcap", "mcap_ros2", "rosbags")
    from mcap.reader import make_reader

    from trailerflock.ros2.export import export_mcap

    copy = tmp_path / "folder"
    shutil.copytree(run_dir, copy)
    (copy / "run.json").write_text(json.dumps({"run_id": "20261224-0135-ab12"}))
    stats = export_mcap(copy, tmp_path / "a.mcap")
    assert stats["namespace"] == "/trailerflock/r20261224_0135_ab12"
    with open(tmp_path / "a.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
        names = {c.topic for c in summary.channels.values()}
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    assert "/trailerflock/r20261224_0135_ab12/A1/odom" in names
    assert meta["trailerflock"]["run_id"] == "20261224-0135-ab12"
    stats = export_mcap(copy, tmp_path / "b.mcap", namespace="/fleet/one")
    assert stats["namespace"] == "/fleet/one"
    with open(tmp_path / "b.mcap", "rb") as fh:
        names = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    assert "/fleet/one/A1/trailer" in names and "/tf" in names
    # a run that had a live bridge: its namespace, so that the file and the live topics agree
    live = {"run_id": "20261224-0135-ab12", "ros2": {"namespace": "/flock/live"}}
    (copy / "run.json").write_text(json.dumps(live))
    assert export_mcap(copy, tmp_path / "c.mcap")["namespace"] == "/flock/live"


def test_rerun_loads_one_entity_per_robot(exported, npz, run_dir, tmp_path):
    """Rerun's MCAP loader (`rerun mcap convert`, the CLI of rerun-sdk) turns the file into an
    .rrd holding every robot's odom and trailer entities, the trailer poses and /tf decoded."""
    from rerun.chunk import RrdReader

    arrays, sc = npz
    rrd = tmp_path / "run.rrd"
    convert = [sys.executable, "-m", "rerun", "mcap", "convert", str(exported), "-o", str(rrd),
               "--timeline-type", "duration", "--application-id", "trailerflock"]  # fmt: skip
    done = subprocess.run(convert, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    verify = [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)]
    done = subprocess.run(verify, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    columns = defaultdict(set)
    rows = defaultdict(int)
    translations = defaultdict(list)
    times = defaultdict(list)
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        columns[chunk.entity_path] |= set(batch.schema.names)
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
            times[chunk.entity_path] += batch.column("message_log_time").cast("int64").to_pylist()
            if "InstancePoses3D:translations" in batch.schema.names:
                translations[chunk.entity_path] += batch.column(
                    "InstancePoses3D:translations").to_pylist()  # fmt: skip
    ns, K = ns_of(run_dir), len(arrays["t"])
    bodies = body_positions(arrays["state"], sc.flock_params())
    for i, rid in enumerate(sc.ids):
        mine = {e for e in columns if f"{ns}/{rid}/" in e}
        assert mine == {f"{ns}/{rid}/odom", f"{ns}/{rid}/trailer"}
        assert rows[f"{ns}/{rid}/odom"] == rows[f"{ns}/{rid}/trailer"] == K
        got = np.array([p[0] for p in translations[f"{ns}/{rid}/trailer"]])
        np.testing.assert_allclose(got[:, :2], bodies[:, i, 1], rtol=1e-6)  # float32
        assert sorted(times[f"{ns}/{rid}/trailer"]) == [round(k * sc.H * 1e9) for k in range(K)]
    assert rows["/tf"] == 2 * len(sc.ids) * K
    assert "Transform3D:translation" in columns["/tf"]
    assert "Scalars:scalars" in columns[f"{ns}/health"]
    assert "trailerflock" in columns["/__mcap_metadata"]


def error_line(capsys, *args: str) -> str:
    rc = cli.main(["export", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("trailerflock: error: ") and err.count("\n") == 1, err
    return err


def test_bad_input_is_one_error_line(run_dir, exported, tmp_path, capsys):
    need_modules("mcap", "rosbags")
    target = tmp_path / "x.mcap"
    missing = tmp_path / "nowhere"
    assert str(missing) in error_line(capsys, str(missing), "--mcap", str(target))
    empty = tmp_path / "empty"
    empty.mkdir()
    err = error_line(capsys, str(empty), "--mcap", str(target))
    assert str(empty) in err and "trajectory.npz" in err
    before = exported.read_bytes()
    err = error_line(capsys, str(run_dir), "--mcap", str(exported))
    assert str(exported) in err and "--overwrite" in err
    assert exported.read_bytes() == before
    assert "--mcap" in error_line(capsys, str(run_dir))
    assert not target.exists()
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(b"old")
    assert cli.main(["export", str(run_dir), "--mcap", str(copy), "--overwrite", "--quiet"]) == 0
    assert copy.read_bytes() == before  # same folder name: the same namespace and bytes


def test_without_the_mcap_extra_the_error_names_the_install_line(run_dir, tmp_path, capsys,
                                                                 monkeypatch):  # fmt: skip
    monkeypatch.setitem(sys.modules, "mcap.writer", None)
    err = error_line(capsys, str(run_dir), "--mcap", str(tmp_path / "x.mcap"))
    assert "pip install 'trailerflock[mcap]'" in err
    assert not (tmp_path / "x.mcap").exists()


def test_quaternion_tolerance_is_met_by_the_encoding():
    """The heading check above is sound: 2 atan2(sin(θ/2), cos(θ/2)) is θ within 1e-15 over
    (-π, π] (so a swapped or halved angle in the encoder would fail it)."""
    theta = np.linspace(-math.pi, math.pi, 10001)
    z, w = topics.quaternion_zw(theta)
    assert angle_error(2 * np.arctan2(z, w), theta).max() <= 1e-15
    assert angle_error(2 * np.arctan2(w, z), theta).max() > 0.1
