"""No honest run trips the world's referee (docs/model.md, "What the world accepts as a robot's
motion"; world/referee.py).

    python studies/referee_check.py [--out docs/findings/referee] [--jobs 1] [--discs 200]
        [--t-max-agents 800] [--groups builtins,apf,plants,discs,distributed]

Applies `world.referee.ratios` / `judge` (the world's own functions) to every period of honest
trajectories: the four built-ins under LbCS, in-process, full length, under hold, predict and
compensate at delay 0 and 0.2 s; the four under `apf` (hold and predict, delay 0); the four with
the `mild` and `realistic` plants (predict at delay 0, hold at 0.2 s); `--discs` generated
`discs` scenarios of the 3600-run study (studies/discs-delay.toml: 4 robots, seed 1), each under
one (peer model, delay) of that study's grid, with the ideal and the mild plant; and a few
distributed runs, where the world's own check ran. Runs that drive the agents (apf, pose noise)
stop at --t-max-agents s (past every formation's first obstacle passage); the rest run to their
scenario's t_max. Prints each run's worst ratio (motion / bare limit: the first period's rises
against `start_rise`) per quantity and writes runs.csv (one line per run) and worst.json (the
worst ratio of each quantity, where it happened, and the largest rise of |v|, |ω1|, |ω2| per
second in the first period and in any other, m/s² and rad/s²) under --out.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import json
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from trailerflock import scenario as S
from trailerflock.agents.controllers import ControllerSpec
from trailerflock.experiment import inprocess
from trailerflock.scenario.generate import generate_one
from trailerflock.world.referee import QUANTITIES, Bounds, judge, motion
from trailerflock.world.rules import FAILURES

OUT = Path(__file__).resolve().parents[1] / "docs" / "findings" / "referee"
FORMATIONS = ("arrowhead", "double_platoon", "line", "column")
MODELS = ("hold", "predict", "compensate")
DELAYS = (0.0, 0.1, 0.2)  # the study's grid (studies/discs-delay.toml)
GROUPS = ("builtins", "apf", "plants", "discs", "distributed")


def cases(groups: set[str], discs: int, t_agents: float) -> list[dict]:
    """Every run to check, as plain data (built into a scenario in the worker)."""
    out: list[dict] = []
    if "builtins" in groups:
        for f in FORMATIONS:
            for m in MODELS:
                for d in (0.0, 0.2):
                    out.append(dict(group="builtins", name=f, peer_model=m, delay=d))
    if "apf" in groups:
        for f in FORMATIONS:
            for m in ("hold", "predict"):
                out.append(dict(group="apf", name=f, peer_model=m, delay=0.0, law="apf",
                                t_max=t_agents))  # fmt: skip
    if "plants" in groups:
        for f in FORMATIONS:
            for plant in ("mild", "realistic"):
                for m, d in (("predict", 0.0), ("hold", 0.2)):
                    t = t_agents if plant == "realistic" else None  # pose noise: the agents
                    out.append(dict(group="plants", name=f, plant=plant, peer_model=m, delay=d,
                                    t_max=t))  # fmt: skip
    if "discs" in groups:
        rng = np.random.default_rng(24)
        for i in range(discs):
            m, d = MODELS[rng.integers(3)], DELAYS[rng.integers(3)]
            for plant in ("ideal", "mild"):
                out.append(dict(group="discs", name=f"discs-s1-{i:04d}", index=i, plant=plant,
                                peer_model=m, delay=d))  # fmt: skip
    if "distributed" in groups:
        out += [
            dict(group="distributed", name="arrowhead", peer_model="predict", delay=0.0,
                 t_max=100.0),
            dict(group="distributed", name="line", peer_model="hold", delay=0.2, t_max=100.0,
                 wire="p2p"),
            dict(group="distributed", name="column", plant="realistic", peer_model="predict",
                 delay=0.0, t_max=60.0),
            dict(group="distributed", name="double_platoon", peer_model="predict", delay=0.0,
                 t_max=100.0, realtime=20.0),
        ]  # fmt: skip
    return out


def scenario_of(case: dict) -> S.Scenario:
    if case["name"].startswith("discs-"):
        sc = generate_one("discs", 1, case["index"], robots=4)
    else:
        sc = S.load(case["name"])
    if case.get("t_max"):
        sc = sc.with_time(t_max=case["t_max"])
    if case.get("law"):
        sc = sc.with_controllers({"*": ControllerSpec(case["law"], {})})
    if case.get("plant", "ideal") != "ideal":
        sc = sc.with_plant_file(case["plant"])
    return sc.with_comm(peer_model=case["peer_model"], delay=case["delay"])


def label(case: dict) -> str:
    parts = [case["name"], case.get("law", "lbcs"), case.get("plant", "ideal"),
             f"{case['peer_model']}@{case['delay']:g}s"]  # fmt: skip
    if case.get("wire"):
        parts.append(case["wire"])
    if case.get("realtime"):
        parts.append(f"realtime x{case['realtime']:g}")
    return " ".join(parts)


def check(sc: S.Scenario, state: np.ndarray, outcome: str) -> dict:
    """The worst ratio of each quantity over the periods of `state` (K, n, 7) the world judges,
    where (tick of the period's start, robot), the largest rises per second (over every period,
    and after the first), and how many periods trip. The world does not judge the row a run
    ends at as a failure (`FAILURES`: outside the domain of L the bounds do not hold), so
    neither does this."""
    b = Bounds.of(sc.flock_params(), sc.robot_plant(), sc.H, sc.referee)
    K, n = state.shape[0] - 1 - (outcome in FAILURES), state.shape[1]
    if K < 1:
        return {"periods": 0, "trips": 0}
    before, after = state[:K].reshape(-1, 7), state[1 : K + 1].reshape(-1, 7)
    m = motion(before, after, np.tile(b.half_l1, K))  # (K n, 6)
    limits = np.tile(b.limits(), (K * n, 1))
    limits[:n] = b.limits(first=True)  # the first period, from the scenario's start state
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(np.isfinite(limits), m / limits, 0.0)
    trips = sum(judge(state[k], state[k + 1], b, first=k == 0) is not None for k in range(K))
    out = {"periods": K, "trips": int(trips)}
    for q, name in enumerate(QUANTITIES):
        j = int(np.argmax(r[:, q]))
        out[name] = {"ratio": float(r[j, q]), "value": float(m[j, q]), "tick": j // n,
                     "robot": sc.ids[j % n]}  # fmt: skip
    later = m[n:] if K > 1 else np.zeros((1, 6))
    out["max_rise_per_s_first"] = [float(m[:n, q].max() / sc.H) for q in (3, 4, 5)]
    out["max_rise_per_s"] = [float(later[:, q].max() / sc.H) for q in (3, 4, 5)]
    return out


def run_case(case: dict) -> dict:
    sc = scenario_of(case)
    t0 = time.perf_counter()
    if case["group"] == "distributed":
        import trailerflock as tf

        with tempfile.TemporaryDirectory() as tmp:
            res = tf.run(sc, distributed=True, out=Path(tmp) / "run", record=False,
                         wire=case.get("wire", "relay"), realtime=case.get("realtime"))  # fmt: skip
            outcome, state = res.outcome, res.state.copy()
            world = res.summary.get("referee")
    else:
        got = inprocess.run(sc)
        outcome, state, world = got.ending.outcome, got.arrays["state"], None
    wall = time.perf_counter() - t0
    return {"label": label(case), "group": case["group"], "outcome": outcome,
            "wall_s": round(wall, 2), "world_referee": world,
            **check(sc, state, outcome)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="referee_check")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--discs", type=int, default=200)
    ap.add_argument("--t-max-agents", type=float, default=800.0)
    ap.add_argument("--groups", default=",".join(GROUPS))
    args = ap.parse_args(argv)
    groups = set(args.groups.split(","))
    todo = cases(groups, args.discs, args.t_max_agents)
    local = [c for c in todo if c["group"] != "distributed"]
    results = []
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
        for res in pool.map(run_case, local):
            results.append(res)
            show(res)
    for case in todo:  # one at a time: each is several processes already
        if case["group"] == "distributed":
            results.append(run_case(case))
            show(results[-1])
    write(args.out, results)
    worst = summarize(results)
    print("\nworst ratio (motion / bare limit) per quantity over", len(results), "runs:")
    for name in QUANTITIES:
        w = worst[name]
        print(f"  {name:20s} {w['ratio']:.4f}  ({w['run']}, tick {w['tick']}, {w['robot']})")
    print(
        "  largest rise per second |v|, |w1|, |w2| after the first period:",
        worst["max_rise_per_s"],
        "in the first:",
        worst["max_rise_per_s_first"],
    )
    trips = [r["label"] for r in results if r["trips"]]
    implausible = [r["label"] for r in results if r["outcome"] == "implausible"]
    print(f"periods checked {worst['periods']}; runs that trip: {trips or 'none'};"
          f" distributed runs ended implausible: {implausible or 'none'}")  # fmt: skip
    return 1 if trips or implausible else 0


def show(res: dict) -> None:
    ratios = " ".join(f"{res[q]['ratio']:.3f}" for q in QUANTITIES if q in res)
    print(f"{res['label']:55s} {res['outcome']:12s} {res['periods']:6d} periods  {ratios}"
          f"  trips {res['trips']}  ({res['wall_s']:.1f} s)", flush=True)  # fmt: skip


def summarize(results: list[dict]) -> dict:
    worst: dict = {"runs": len(results), "periods": sum(r["periods"] for r in results)}
    for name in QUANTITIES:
        best = max((r for r in results if name in r), key=lambda r: r[name]["ratio"])
        worst[name] = {"run": best["label"], **best[name]}
    rises = [r["max_rise_per_s"] for r in results if "max_rise_per_s" in r]
    worst["max_rise_per_s"] = [round(max(x[q] for x in rises), 4) for q in range(3)]
    first = [r["max_rise_per_s_first"] for r in results if "max_rise_per_s" in r]
    worst["max_rise_per_s_first"] = [round(max(x[q] for x in first), 4) for q in range(3)]
    worst["trips"] = sum(r["trips"] for r in results)
    worst["by_group"] = {
        g: {name: round(max(r[name]["ratio"] for r in results if r["group"] == g and name in r), 4)
            for name in QUANTITIES}
        for g in sorted({r["group"] for r in results})
    }  # fmt: skip
    return worst


def write(out: Path, results: list[dict]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "group", "outcome", "periods", "trips", *QUANTITIES])
        for r in results:
            ratios = (f"{r[q]['ratio']:.5f}" if q in r else "" for q in QUANTITIES)
            w.writerow([r["label"], r["group"], r["outcome"], r["periods"], r["trips"], *ratios])
    (out / "worst.json").write_text(json.dumps(summarize(results), indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
