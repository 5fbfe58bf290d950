"""The record of a run, tick by tick, and the files it is written to (design.md "Outputs").

`trajectory.npz`: t (K,), state (K, n, 7), sigma (K, n, 3), lyapunov (K,), clearance (K, 2)
(robot-obstacle, robot-robot), peer_age (K, n) (largest age in ticks of the peer information each
agent used); row 0 is the start. sigma[k] is the acceleration applied over [t_k, t_k + H); the last
row holds sigma evaluated on the final state. Beside them (model.md §9): power (K,), the power P
the imperfections fed into L over [t_k, t_k + H), evaluated at the true state of row k with the
accelerations the robots really had (`agents.plant.power`), NaN in the last row; dissipation (K,),
-sum(delta1 v^2 + delta2 w1^2 + delta3 w2^2) at each row (`agents.plant.dissipation`), so that
along the true motion dL/dt = dissipation + power; and, only when the plant moves differently
from the model, actuator (K, n, 3) and disturbance (K, n, 3): each robot's actuator output at
the start of the period and the disturbance of its first RK4 step (NaN in the last row).
`summary.json` and `scenario.toml` beside it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..agents.plant import PLANT_DIM, Plant, RobotPlant, dissipation
from ..scenario import Scenario, to_toml
from .events import robot_errors
from .rules import Ending


@dataclass
class TrajectoryLog:
    """Grows by one row per tick; `arrays()` gives what trajectory.npz holds.

    `delta`: the gains of the dissipation (`arrays()` gives `dissipation` when known);
    `carries_plant`: the rows carry the plant's actuator and disturbance (`arrays()` gives
    them then, and whenever some row had them)."""

    n: int
    delta: tuple[float, float, float] | None = None
    carries_plant: bool = False
    t: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    sigma: list[np.ndarray] = field(default_factory=list)
    lyapunov: list[float] = field(default_factory=list)
    clearance: list[tuple[float, float]] = field(default_factory=list)
    peer_age: list[np.ndarray] = field(default_factory=list)
    power: list[float] = field(default_factory=list)  # aligned like sigma
    plant: list[np.ndarray | None] = field(default_factory=list)  # (n, 6), aligned like sigma

    def append(self, t: float, state, L: float, clear: np.ndarray, peer_age=None) -> None:
        self.t.append(float(t))
        self.state.append(np.array(state, dtype=np.float64))
        self.lyapunov.append(float(L))
        self.clearance.append((float(clear[0]), float(clear[4])))
        self.peer_age.append(
            np.zeros(self.n, np.int64) if peer_age is None else np.asarray(peer_age, np.int64)
        )

    def applied(self, sigma, power: float = math.nan, plant=None) -> None:
        """The sigma applied over the period that starts at the newest row, the power P over it
        and the robots' plant rows (n, 6: actuator, disturbance; None: not carried)."""
        self.sigma.append(np.array(sigma, dtype=np.float64))
        self.power.append(float(power))
        self.plant.append(
            None if plant is None else np.array(plant, dtype=np.float64).reshape(self.n, PLANT_DIM)
        )

    def extend(self, t, state, sigma, power, lyapunov, clear, peer_age, plant=None) -> None:
        """A block of rows at once (the in-process fast path): for each row r, `applied(sigma[r],
        power[r], plant[r])` of the period that ends at it, then `append(t[r], state[r],
        lyapunov[r], clear[r], peer_age[r])`; `clear` (m, 12) as `kernel.clearances` gives them,
        `plant` (m, n, 6) or None (not carried)."""
        m = len(t)
        self.sigma.extend(np.array(sigma, dtype=np.float64).reshape(m, self.n, 3))
        self.power.extend(np.asarray(power, dtype=np.float64).tolist())
        if plant is None:
            self.plant.extend([None] * m)
        else:
            self.plant.extend(np.array(plant, dtype=np.float64).reshape(m, self.n, PLANT_DIM))
        clear = np.asarray(clear, dtype=np.float64)
        self.t.extend(float(x) for x in t)
        self.state.extend(np.array(state, dtype=np.float64).reshape(m, self.n, 7))
        self.lyapunov.extend(np.asarray(lyapunov, dtype=np.float64).tolist())
        self.clearance.extend(zip(clear[:, 0].tolist(), clear[:, 4].tolist(), strict=True))
        self.peer_age.extend(np.asarray(peer_age, np.int64).reshape(m, self.n))

    def __len__(self) -> int:
        return len(self.t)

    def arrays(self, final_sigma: np.ndarray | None = None) -> dict[str, np.ndarray]:
        K = len(self.t)
        sig = list(self.sigma[:K])
        while len(sig) < K:
            sig.append(final_sigma if final_sigma is not None else np.full((self.n, 3), np.nan))
        state = np.array(self.state).reshape(K, self.n, 7)
        power = np.full(K, np.nan)
        power[: min(K, len(self.power))] = self.power[:K]
        out = {
            "t": np.array(self.t),
            "state": state,
            "sigma": np.array(sig).reshape(K, self.n, 3),
            "lyapunov": np.array(self.lyapunov),
            "clearance": np.array(self.clearance).reshape(K, 2),
            "peer_age": np.array(self.peer_age).reshape(K, self.n),
            "power": power,
        }
        if self.delta is not None:
            out["dissipation"] = dissipation(state, self.delta)
        rows = self.plant[:K]
        if self.carries_plant or any(r is not None for r in rows):
            plant = np.full((K, self.n, PLANT_DIM), np.nan)
            for k, r in enumerate(rows):
                if r is not None:
                    plant[k] = r
            out.update(plant_arrays(plant))
        return out


def plant_arrays(plant: np.ndarray) -> dict[str, np.ndarray]:
    """`actuator` and `disturbance` (K, n, 3) from the plant rows (K, n, 6)."""
    return {"actuator": plant[:, :, :3].copy(), "disturbance": plant[:, :, 3:].copy()}


def summarize(
    arrays: dict[str, np.ndarray],
    ending: Ending,
    scenario: Scenario,
    *,
    wall_s: float,
    mode: str,
    extra: dict | None = None,
) -> dict:
    """summary.json: outcome, timing, clearances, formation error, communication settings,
    the plant (see `plant_summary`)."""
    p = scenario.flock_params()
    state = arrays["state"]
    K = state.shape[0]
    ticks = K - 1
    L = arrays["lyapunov"]
    rises = np.diff(L) / np.maximum(np.abs(L[:-1]), 1e-300) if K > 1 else np.zeros(0)
    clear = arrays["clearance"]
    ferr = robot_errors(state[-1], p)
    age = arrays["peer_age"]
    out = {
        "scenario": scenario.name,
        "mode": mode,
        "outcome": ending.outcome,
        "reason": ending.reason,
        "t_end": float(arrays["t"][-1]),
        "ticks": int(ticks),
        "wall_s": round(wall_s, 3),
        "ticks_per_s": round(ticks / wall_s, 1) if wall_s > 0 else None,
        "min_clearance_obstacle": float(np.min(clear[:, 0])),
        "min_clearance_obstacle_t": float(arrays["t"][int(np.argmin(clear[:, 0]))]),
        "min_clearance_robot": float(np.min(clear[:, 1])),
        "min_clearance_robot_t": float(arrays["t"][int(np.argmin(clear[:, 1]))]),
        "formation_error": float(np.max(ferr[1:])) if scenario.n > 1 else 0.0,
        "formation_errors": {rid: float(e) for rid, e in zip(scenario.ids, ferr, strict=True)},
        "leader_distance_to_target": float(ferr[0]),
        "lyapunov_start": float(L[0]),
        "lyapunov_end": float(L[-1]),
        "lyapunov_max_rel_rise": float(np.max(rises)) if rises.size else 0.0,
        "peer_model": scenario.comm.peer_model,
        "delay": scenario.comm.delay,
        "jitter": scenario.comm.jitter,
        "drop": scenario.comm.drop,
        "burst": asdict(scenario.comm.burst) if scenario.comm.burst else None,
        "range": scenario.comm.range,
        "seed": scenario.comm.seed,
        "dt": scenario.dt,
        "H": scenario.H,
        "peer_age_ticks": {
            "median": float(np.median(age[1:])) if K > 1 else 0.0,
            "max": int(np.max(age[1:])) if K > 1 else 0,
        },
        "dropped_messages": {},
    }
    out.update(plant_summary(arrays, scenario.robot_plant(), scenario.ids))
    if not scenario.all_lbcs:  # absent when every robot runs the paper's law
        laws = scenario.controllers()
        out["controllers"] = {r: law.describe() for r, law in zip(scenario.ids, laws, strict=True)}
    stats = scenario.comm_model().loss_stats(int(ticks))
    if stats is not None:
        out["burst_loss"] = asdict(stats)
    if ending.violations:
        out["violation"] = ending.violations[0].as_dict()
        out["violations"] = [v.as_dict() for v in ending.violations]
    if extra:
        out.update(extra)
    return out


def plant_summary(arrays: dict[str, np.ndarray], plant: Plant, ids: list[str]) -> dict:
    """The summary's plant fields (model.md §9).

    `plant`: {"ideal": true} for the ideal plant, else {"ideal": false, "seed": ..., "robots":
    {id: the robot's settings}} (the fields of `agents.plant.RobotPlant`; a saturation limit of
    null is none); `power_max`: the largest P over the run (null with no period); and
    `lyapunov_max_rise`: the largest L[k+1] - L[k] (absolute; 0 with no period). For robots with
    a disturbance, `disturbance_mean` / `disturbance_std` {id: [3]}: mean and standard
    deviation (ddof 0) of the logged per-tick first-step values (omitted when none is
    disturbed or none was logged)."""
    power = arrays.get("power")
    finite = power[np.isfinite(power)] if power is not None else np.zeros(0)
    L = arrays["lyapunov"]
    out: dict = {
        "plant": {"ideal": True}
        if plant.ideal
        else {
            "ideal": False,
            "seed": plant.seed,
            "robots": {rid: robot_settings(rp) for rid, rp in zip(ids, plant.robots, strict=True)},
        },
        "power_max": float(np.max(finite)) if finite.size else None,
        "lyapunov_max_rise": float(np.max(np.diff(L))) if L.shape[0] > 1 else 0.0,
    }
    w = arrays.get("disturbance")
    if w is None:
        return out
    mean, std = {}, {}
    for i, (rid, rp) in enumerate(zip(ids, plant.robots, strict=True)):
        rows = w[:-1, i]
        rows = rows[np.isfinite(rows).all(axis=1)]
        if rp.disturbed and rows.shape[0]:
            mean[rid] = [float(x) for x in rows.mean(axis=0)]
            std[rid] = [float(x) for x in rows.std(axis=0)]
    if mean:
        out["disturbance_mean"], out["disturbance_std"] = mean, std
    return out


def robot_settings(rp: RobotPlant) -> dict:
    """A robot's plant settings as plain data (lists for tuples, None for an infinite limit)."""

    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return None if isinstance(v, float) and math.isinf(v) else v

    return {k: plain(v) for k, v in asdict(rp).items()}


def atomic_write(path: Path, write, durable: bool = True) -> None:
    """`write(tmp)` to a hidden file beside `path`, flush it to the disk (`durable`), then rename
    it over `path`: a reader, a kill or (when durable) a power cut never sees half of it. The one
    atomic writer of the project (run files, manifests, study tables); a cut-short write leaves
    `.NAME.tmp-PID`. `durable=False` skips the fsync, for a file rewritten every fraction of a
    second whose content is only as durable as the journal it points at (progress.json)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write(tmp)
    if durable:
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_run(
    directory: Path, arrays: dict[str, np.ndarray], summary: dict, scenario: Scenario
) -> None:
    """Write trajectory.npz, summary.json and scenario.toml (each atomically) into `directory`."""
    directory.mkdir(parents=True, exist_ok=True)

    def npz(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(directory / "trajectory.npz", npz)
    atomic_write(
        directory / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2))
    )
    atomic_write(directory / "scenario.toml", lambda tmp: tmp.write_text(to_toml(scenario)))
