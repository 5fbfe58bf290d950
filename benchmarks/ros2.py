"""Benchmark: what the live ROS 2 bridge costs a distributed run.

The distributed arrowhead with and without `--ros2`, alternated (A B A B ...) in one run of this
script, so that both see the same machine: lockstep ticks/s from summary.json, wall time, and
CPU ms per tick of each role (world, one agent, recorder, the bridge) from /proc over the
lockstep phase (benchmarks/distributed.py's `watched_run`). Target (issue 26): the bridge
costs at most 10 % of the lockstep rate. A ROS 2 subscriber process listens to every robot's
odometry during the `--ros2` runs unless `--no-subscriber` (a bridge nobody listens to costs
less).

Usage: python benchmarks/ros2.py [--t-max 900] [--rounds 2] [--full] [--no-record]
                                 [--no-subscriber]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from distributed import watched_run  # noqa: E402

SUBSCRIBER = textwrap.dedent('''
    import sys, rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from nav_msgs.msg import Odometry
    ns, ids = sys.argv[1], sys.argv[2].split(",")
    rclpy.init()
    node = rclpy.create_node("bench_subscriber")
    count = [0]
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    for rid in ids:
        node.create_subscription(Odometry, f"{ns}/{rid}/odom",
                                 lambda m: count.__setitem__(0, count[0] + 1), qos)
    try:
        rclpy.spin(node)
    except BaseException:
        pass
    print(count[0], flush=True)
''')


def one(args: list[str], out: Path, ros2: bool, subscriber: bool, env: dict) -> dict:
    sub = None
    extra = []
    if ros2:
        ns = f"/bench_{os.getpid()}_{out.name.replace('-', '_')}"
        extra = ["--ros2", "--ros2-namespace", ns]
        if subscriber:
            ids = ",".join(f"A{i}" for i in range(1, 7))
            sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, ns, ids], env=env,
                                   stdout=subprocess.PIPE, text=True)  # fmt: skip
            extra += ["--ros2-wait", "1"]
    try:
        m = watched_run([*args, *extra], out)
    finally:
        received = None
        if sub is not None:
            sub.terminate()
            try:
                received = int(sub.communicate(timeout=10)[0].strip() or 0)
            except (subprocess.TimeoutExpired, ValueError):
                sub.kill()
                sub.wait()
    s = m.summary
    return {
        "ros2": ros2,
        "ticks": s["ticks"],
        "rate": s.get("lockstep_ticks_per_s"),
        "wall": m.wall,
        "cpu": m.cpu_ms,
        "received": received,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-max", type=float, default=900.0, help="simulated seconds per run")
    ap.add_argument("--full", action="store_true", help="the full arrowhead (its own t_max)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--no-subscriber", action="store_true")
    a = ap.parse_args()
    args = ["arrowhead"] + ([] if a.full else ["--t-max", repr(a.t_max)])
    if a.no_record:
        args.append("--no-record")
    env = {**os.environ, "ROS_DOMAIN_ID": str(100 + os.getpid() % 100),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}  # fmt: skip
    os.environ.update(env)
    results = []
    with tempfile.TemporaryDirectory(prefix="tf-bench-ros2-") as tmp:
        for r in range(a.rounds):
            for ros2 in (False, True):
                out = Path(tmp) / f"{'ros2' if ros2 else 'plain'}-{r}"
                t0 = time.strftime("%H:%M:%S")
                res = one(args, out, ros2, not a.no_subscriber, env)
                results.append(res)
                cpu = "  ".join(f"{k} {v:.2f}" for k, v in sorted(res["cpu"].items()))
                got = f"  subscriber got {res['received']}" if res["received"] is not None else ""
                print(f"{t0} {'ros2 ' if ros2 else 'plain'} {res['ticks']} ticks"
                      f"  {res['rate']:.0f} ticks/s  wall {res['wall']:.1f} s"
                      f"  CPU ms/tick: {cpu}{got}", flush=True)  # fmt: skip
    plain = [x["rate"] for x in results if not x["ros2"]]
    ros2 = [x["rate"] for x in results if x["ros2"]]
    ratio = statistics.median(ros2) / statistics.median(plain)
    print(f"lockstep ticks/s: plain median {statistics.median(plain):.0f}"
          f" (min {min(plain):.0f}, max {max(plain):.0f}); --ros2 median"
          f" {statistics.median(ros2):.0f} (min {min(ros2):.0f}, max {max(ros2):.0f})")
    print(f"--ros2 / plain = {ratio:.3f} (target >= 0.90: the bridge costs at most 10 %)")


if __name__ == "__main__":
    main()
