"""The delay findings redone on imperfect robots (docs/findings.md, "Imperfect robots").

    python studies/plant_findings.py [--out docs/findings/plant] [--jobs 2] [--t-max 800]
        [--parts ablation,delay,delay_mild,disturbance] [--formations ...] [--models ...]

Three studies, every run in-process (bitwise the distributed run), each result one JSON line:

- ablation: each part of the `realistic` profile alone (and all of it) at delay 0, per formation
  and peer model: which imperfection breaks what (ablation.jsonl);
- delay: `margin --over delay` (0..3 ticks) with the whole `realistic` profile, with no loss and
  with 10 % loss (delay.jsonl); delay_mild: the same with only the parts every formation
  tolerates at delay 0 (disturbance, gain error, saturation; delay_mild.jsonl);
- robust: the whole profile against variants of the law's own knobs (beta 1e-3, a robot-robot
  barrier 100 times stronger; the clearance eps2 + 0.05 m, i.e. wider protective discs; and
  beta 1e-3 with the dynamic-bound gains gamma at 0.1 or 1), at delay 0 and 1 tick
  (robust.jsonl);
- disturbance: `margin --over disturbance_std` (every component, every robot; Ornstein-Uhlenbeck
  with the profile's correlation time), the rest of the plant ideal, at delay 0 and 1 tick
  (disturbance.jsonl).

Runs stop at t_max (default 800 s, past every formation's first obstacle passage); reaching it
without a failure counts as a success. Prints each result as it comes and a table at the end.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import sys
import time
from pathlib import Path

from trailerflock import scenario as S
from trailerflock.experiment import inprocess
from trailerflock.experiment.core import configure, run_cell
from trailerflock.experiment.margin import margin

FORMATIONS = ("arrowhead", "double_platoon", "line", "column")
MODELS = ("hold", "predict", "compensate", "inflate")
PROFILE = "realistic"
MILD = {  # the parts of the profile every formation tolerates at delay 0 (see ablation.jsonl)
    "disturbance_std": 0.02, "correlation_time": 1.0, "gain_error": 0.02, "saturation": 1.0,
    "alternate": ["gain_error"],
}
PARTS = {  # the parts of the realistic profile, each alone (scenario/plants/realistic.toml)
    "disturbance": {"disturbance_std": 0.02, "correlation_time": 1.0},
    "lag": {"lag": 0.1},
    "gain": {"gain_error": 0.02, "alternate": ["gain_error"]},
    "saturation": {"saturation": 1.0},
    "lengths": {"L1_error": 0.03, "L2_error": -0.03, "alternate": ["L1_error", "L2_error"]},
    "pose_noise": {"pose_noise": [0.005, 0.005, 0.0087, 0.0087]},
}


def base(name: str, t_max: float) -> S.Scenario:
    return S.load(name).with_time(t_max=t_max)


def emit(path: Path, record: dict) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps(record) + "\n")


def ablation(out: Path, formations, models, t_max: float, jobs: int) -> None:
    path = out / "ablation.jsonl"
    tasks = []
    for name in formations:
        for model in models:
            for part, plant in {"none": None, **PARTS, "all": PROFILE}.items():
                sc = base(name, t_max).with_comm(peer_model=model)
                if isinstance(plant, dict):
                    sc = sc.with_plant(**plant)
                elif plant is not None:
                    sc = sc.with_plant_file(plant)
                cell = {"peer_model": model, "delay": 0.0, "jitter": 0.0, "drop": 0.0}
                tasks.append(((name, model, part), configure(sc, cell, 0).to_toml()))
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(run_cell, toml): key for key, toml in tasks}
        for fut in cf.as_completed(futures):
            (name, model, part), row = futures[fut], fut.result()
            rec = {"formation": name, "peer_model": model, "part": part,
                   "outcome": row["outcome"], "t_end": row["t_end"],
                   "robots": row["contact_robots"], "bodies": row["contact_bodies"],
                   "constraint": row["contact_constraint"], "x": row["contact_x"],
                   "y": row["contact_y"], "obstacle": row["contact_obstacle"],
                   "min_clearance_robot": row["min_clearance_robot"],
                   "power_max": row.get("power_max"), "wall_s": row["wall_s"]}  # fmt: skip
            emit(path, rec)
            print(json.dumps(rec), flush=True)


VARIANTS = {  # the law's own knobs that might buy robustness: a wider-reaching barrier, wider discs
    "paper": {},
    "beta=1e-3": {"gains": {"beta": 1e-3}},
    "eps2+0.05": {"robot": {"eps2": 0.25}},
    "beta=1e-3,gamma=0.1": {"gains": {"beta": 1e-3, "gamma": [0.1] * 4}},
    "beta=1e-3,gamma=1": {"gains": {"beta": 1e-3, "gamma": [1.0] * 4}},
}


def robust(out: Path, formations, models, t_max: float, jobs: int, variants=None) -> None:
    """The realistic profile against variants of the law's parameters, at delay 0 and 1 tick."""
    path = out / "robust.jsonl"
    tasks = []
    for name in formations:
        for variant, change in VARIANTS.items():
            if variants and variant not in variants:
                continue
            d = base(name, t_max).to_dict()
            for section, values in change.items():
                d[section].update(values)
            sc = S.from_dict(d).with_plant_file(PROFILE)
            for model in [m for m in models if m != "hold"]:
                for delay in (0.0, 0.1):
                    key = (name, variant, model, delay)
                    cell = {"peer_model": model, "delay": delay, "jitter": 0.0, "drop": 0.0}
                    tasks.append((key, configure(sc, cell, 0).to_toml()))
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(run_cell, toml): key for key, toml in tasks}
        for fut in cf.as_completed(futures):
            (name, variant, model, delay), row = futures[fut], fut.result()
            rec = {"formation": name, "variant": variant, "peer_model": model, "delay_s": delay,
                   "outcome": row["outcome"], "t_end": row["t_end"],
                   "robots": row["contact_robots"], "bodies": row["contact_bodies"],
                   "constraint": row["contact_constraint"], "x": row["contact_x"],
                   "y": row["contact_y"],
                   "min_clearance_robot": row["min_clearance_robot"]}  # fmt: skip
            emit(path, rec)
            print(json.dumps(rec), flush=True)


def delay_margins(out: Path, formations, models, t_max: float, jobs: int, mild: bool) -> None:
    path = out / ("delay_mild.jsonl" if mild else "delay.jsonl")
    for name in formations:
        for model in models:
            for drop in (0.0, 0.1):
                sc = base(name, t_max)
                sc = sc.with_plant(**MILD) if mild else sc.with_plant_file(PROFILE)
                m = margin(sc, model, over="delay", drop=drop, max_delay=3, accept_t_max=True,
                           jobs=jobs)  # fmt: skip
                profile = "mild" if mild else PROFILE
                rec = {"formation": name, "profile": profile, "drop": drop, **m.to_json()}
                emit(path, rec)
                print(m.describe(), flush=True)


def disturbance_margins(out: Path, formations, models, t_max: float, jobs: int) -> None:
    path = out / "disturbance.jsonl"
    for name in formations:
        for model in [m for m in models if m != "inflate"]:
            for delay in (0.0, 0.1):
                sc = base(name, t_max).with_plant(correlation_time=1.0)
                m = margin(sc, model, over="disturbance_std", delay=delay, low=0.005, high=1.0,
                           tol=0.01, accept_t_max=True, jobs=jobs)  # fmt: skip
                rec = {"formation": name, "delay_s": delay, **m.to_json()}
                emit(path, rec)
                print(m.describe(), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/findings/plant"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--t-max", type=float, default=800.0)
    ap.add_argument("--parts", default="ablation,delay,delay_mild,disturbance")
    ap.add_argument("--formations", default=",".join(FORMATIONS))
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--variants", default="", help="robust: only these, ';'-separated")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    forms, models = a.formations.split(","), a.models.split(",")
    inprocess.run(base("line", 1.0))  # load the kernels
    t0 = time.perf_counter()
    for part in a.parts.split(","):
        if part == "ablation":
            ablation(a.out, forms, models, a.t_max, a.jobs)
        elif part in ("delay", "delay_mild"):
            delay_margins(a.out, forms, models, a.t_max, a.jobs, part == "delay_mild")
        elif part == "robust":
            chosen = a.variants.split(";") if a.variants else None
            robust(a.out, forms, models, a.t_max, a.jobs, chosen)
        elif part == "disturbance":
            disturbance_margins(a.out, forms, models, a.t_max, a.jobs)
        else:
            print(f"unknown part {part!r}", file=sys.stderr)
            return 2
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
