"""`trailerflock export RUN --mcap FILE`: a finished run as an MCAP file of ROS 2 messages.

The messages are `topics.Encoder`'s, the bytes the live bridge publishes on the same topics,
plus /tf (map -> <id>/tractor, <id>/trailer). log_time = publish_time = the row's sim time
round(t * 1e9) ns, the messages' stamps; messages in log-time order. The file depends only on
the run folder and the installed versions (no wall clock, a fixed library string): the same
folder exported twice gives the same bytes. docs/ros2.md "Export to MCAP".
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..scenario import InputError

INSTALL = "pip install 'trailerflock[mcap]'"
METADATA = "trailerflock"  # the name of the file's metadata record
PROFILE = "ros2"  # the MCAP well-known profile of ROS 2 files
CHUNK_SIZE = 4 * 1024 * 1024
BLOCK = 2048  # rows encoded at once


def _need_mcap():
    """mcap's writer module, or an InputError naming the install line."""
    try:
        import mcap.writer as writer
        import rosbags.typesys  # noqa: F401  (cdr's message definitions)
    except ImportError as exc:
        raise InputError(
            f"the MCAP export needs the mcap extra ({exc.name or exc} is missing): {INSTALL}"
        ) from None
    return writer


def _compression(writer):
    """zstd when zstandard is there, else lz4, else none (fixed per installation)."""
    try:
        import zstandard  # noqa: F401

        return writer.CompressionType.ZSTD
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return writer.CompressionType.LZ4
    except ImportError:
        return writer.CompressionType.NONE


def offered_qos(qos) -> str:
    """A topic's QoS (`topics.Qos`) as rosbag2's `offered_qos_profiles` channel metadata (YAML,
    the form rosbag2 writes since Jazzy; `ros2 bag play` offers it, so /obstacles, /run and
    /end stay latched on replay). Infinite durations are RMW_DURATION_INFINITE."""
    forever = "\n    sec: 9223372036\n    nsec: 854775807"
    history = "keep_last" if qos.depth > 0 else "keep_all"
    return (f"- history: {history}\n  depth: {qos.depth}\n  reliability: {qos.reliability}\n"
            f"  durability: {qos.durability}\n  deadline:{forever}\n  lifespan:{forever}\n"
            f"  liveliness: automatic\n  liveliness_lease_duration:{forever}\n"
            "  avoid_ros_namespace_conventions: false")  # fmt: skip


def _read_run(run_dir: Path):
    """(scenario, arrays, summary, run.json's content ({} without one)) of a run folder;
    InputError when it is not one."""
    from ..scenario import load

    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    npz = run_dir / "trajectory.npz"
    if not npz.is_file():
        raise InputError(f"{run_dir} holds no trajectory.npz (not a finished run)")
    if not (run_dir / "scenario.toml").is_file():
        raise InputError(f"{run_dir} holds no scenario.toml")
    sc = load(run_dir / "scenario.toml")
    try:
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
        summary_file = run_dir / "summary.json"
        summary = json.loads(summary_file.read_text()) if summary_file.is_file() else None
        info_file = run_dir / "run.json"
        info = json.loads(info_file.read_text()) if info_file.is_file() else {}
    except (OSError, ValueError) as exc:
        raise InputError(f"{run_dir}: the run's files cannot be read ({exc})") from None
    missing = [k for k in ("t", "state", "lyapunov", "clearance", "peer_age", "power")
               if k not in arrays]  # fmt: skip
    if missing:
        raise InputError(f"{npz} lacks {', '.join(missing)}")
    if len(arrays["t"]) == 0:
        raise InputError(f"{npz} holds no rows")
    return sc, arrays, summary, info


def ending(summary: dict, t: np.ndarray) -> dict:
    """The `end` topic's JSON: outcome, reason, tick and t of summary.json (the last row's when
    it does not say)."""
    last = len(t) - 1
    return {
        "outcome": str(summary.get("outcome", "")),
        "reason": str(summary.get("reason", "")),
        "tick": int(summary.get("ticks", last)),
        "t": float(summary.get("t_end", t[last])),
    }


def export_mcap(
    run_dir: Path | str,
    path: Path | str,
    namespace: str | None = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write run folder `run_dir` to `path` as MCAP (atomically; refused when `path` exists,
    unless `overwrite`). Namespace default: the live bridge's (run.json's `ros2.namespace`, for
    a run that had one), else `topics.namespace` of run.json's run_id, else of the folder's
    name. Returns stats: path, namespace, rows, messages, channels, bytes, seconds."""
    started = time.perf_counter()
    run_dir, path = Path(run_dir), Path(path)
    writer_mod = _need_mcap()
    sc, arrays, summary, info = _read_run(run_dir)
    run_id = info.get("run_id")
    if path.is_dir():
        raise InputError(f"{path} is a folder, not an MCAP file")
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists (--overwrite replaces it)")
    if not path.parent.is_dir():
        raise InputError(f"{path.parent}: no such folder")

    from ..world.trajectory import atomic_write
    from . import cdr, topics

    if namespace is not None and not topics.is_namespace(namespace):
        raise InputError(f"--namespace {namespace!r}: not a ROS namespace (e.g. /trailerflock/r1)")
    live = info.get("ros2") or {}  # a run that had a live bridge: the namespace it published on
    ns = namespace or live.get("namespace") or topics.namespace(run_id or run_dir.resolve().name)
    ids = list(sc.ids)
    enc = topics.Encoder(sc, ns)
    t = np.asarray(arrays["t"], dtype=np.float64)
    state = np.asarray(arrays["state"], dtype=np.float64)
    health = topics.health_values(arrays, sc.gains.delta)
    K, n = len(t), len(ids)
    stamps = cdr.stamp_ns(t).tolist()
    xy = state[..., :2]
    provenance = topics.provenance(sc, run_id)
    meta = dict(provenance)
    if summary is not None:
        meta["outcome"] = str(summary.get("outcome", ""))
        meta["reason"] = str(summary.get("reason", ""))
    marker_rows = topics.marker_rows(K - 1)
    stats = {"messages": 0}

    def write(tmp: Path) -> None:
        try:
            with open(tmp, "wb") as fh:
                _write(fh)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def _write(fh) -> None:
        from tqdm import tqdm

        w = writer_mod.Writer(fh, chunk_size=CHUNK_SIZE, compression=_compression(writer_mod))
        w.start(profile=PROFILE, library=f"trailerflock/{topics.version_string()}")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        wanted = topics.topics(ns, ids)
        if summary is None:
            wanted = [tp for tp in wanted if tp.name != f"{ns}/end"]
        wanted.append(topics.Topic("/tf", "tf2_msgs/msg/TFMessage", topics.STREAM, "/tf"))
        for tp in wanted:
            if tp.typename not in schemas:
                schemas[tp.typename] = w.register_schema(
                    tp.typename, "ros2msg", cdr.schema(tp.typename).encode()
                )
            channels[tp.name] = w.register_channel(
                tp.name, "cdr", schemas[tp.typename], {"offered_qos_profiles": offered_qos(tp.qos)}
            )
        stats["channels"] = len(channels)
        add = w.add_message
        count = 0
        c_clock, c_health, c_tf = channels["/clock"], channels[f"{ns}/health"], channels["/tf"]
        c_markers = channels[f"{ns}/markers"]
        c_odom = [channels[f"{ns}/{rid}/odom"] for rid in ids]
        c_trailer = [channels[f"{ns}/{rid}/trailer"] for rid in ids]
        t0 = stamps[0]
        for cid, data in ((channels[f"{ns}/run"], enc.json(provenance)),
                          (channels[f"{ns}/obstacles"], enc.obstacles())):  # fmt: skip
            add(cid, t0, data, t0)
            count += 1
        bar = tqdm(total=K, unit="row", desc="export", disable=not progress, delay=0.5,
                   file=sys.stderr, leave=False)  # fmt: skip
        mi = 0  # the next marker row
        for a in range(0, K, BLOCK):
            b = min(K, a + BLOCK)
            tb, sb = t[a:b], state[a:b]
            rows = enc.rows(tb, sb)
            tf = enc.tf(tb, sb)
            hb = enc.health(health[a:b])
            mrows = []
            while mi < len(marker_rows) and marker_rows[mi] < b:
                mrows.append(marker_rows[mi])
                mi += 1
            markers = {}
            if mrows:
                trail = topics.trails(xy, mrows)
                markers = dict(zip(mrows, enc.markers(t[mrows], state[mrows], trail), strict=True))
            for j, (clock, odom, trailer) in enumerate(rows):
                k = a + j
                ts = stamps[k]
                add(c_clock, ts, clock, ts)
                for i in range(n):
                    add(c_odom[i], ts, odom[i], ts)
                    add(c_trailer[i], ts, trailer[i], ts)
                add(c_tf, ts, tf[j], ts)
                add(c_health, ts, hb[j], ts)
                count += 3 + 2 * n
                if k in markers:
                    add(c_markers, ts, markers[k], ts)
                    count += 1
            bar.update(b - a)
        bar.close()
        if summary is not None:
            add(channels[f"{ns}/end"], stamps[-1], enc.json(ending(summary, t)), stamps[-1])
            count += 1
        w.add_metadata(METADATA, meta)
        w.finish()
        stats["messages"] = count

    atomic_write(path, write, durable=True)
    return {
        "path": str(path),
        "namespace": ns,
        "rows": K,
        "messages": stats["messages"],
        "channels": stats["channels"],
        "bytes": path.stat().st_size,
        "seconds": time.perf_counter() - started,
    }


def cmd_export(args) -> int:
    if args.mcap is None:
        raise InputError("export: say where to write, --mcap FILE")
    stats = export_mcap(args.run, args.mcap, args.namespace, overwrite=args.overwrite,
                        progress=not args.quiet)  # fmt: skip
    if not args.quiet:
        print(f"wrote {stats['path']}: {stats['messages']} messages on {stats['channels']}"
              f" topics, {stats['rows']} rows, {stats['bytes'] / 1e6:.1f} MB"
              f" ({stats['seconds']:.1f} s); namespace {stats['namespace']}")  # fmt: skip
    return 0


def register(sub) -> None:
    """Add the `export` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "export",
        help="write a finished run as an MCAP file of ROS 2 messages (Foxglove, Rerun, rosbag2)",
        description="Write a run folder's trajectory as an MCAP file (CDR-encoded ROS 2"
        " messages: /clock, /tf, and per robot Odometry and the trailer's pose, the health"
        " array, the flock's markers, the obstacles, provenance and the ending, under the"
        " run's namespace). Needs the mcap extra: " + INSTALL + ".",
    )
    p.add_argument("run", help="a run's output folder (holding trajectory.npz)")
    p.add_argument("--mcap", metavar="FILE", help="the MCAP file to write (refused if it exists)")
    p.add_argument("--namespace", metavar="NS", default=None,
                   help="the topics' namespace (default /trailerflock/r<run id>, the run id of"
                        " run.json, else the folder's name)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary line")
    p.set_defaults(func=cmd_export)
