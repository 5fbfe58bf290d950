"""Stop conditions of a run, shared by the in-process run and the world process.

A run ends as `converged` (leader inside its target disc and every speed below 1e-3), `contact`
(a barrier of L reached zero: a robot touched an obstacle or another robot, or broke a dynamic
constraint), `t_max`, or (distributed only) `agent_lost` / `agent_timeout` / `interrupted`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..agents.lyapunov import domain_violations
from ..agents.params import FlockParams
from ..agents.violations import BODY_NAMES

REST_SPEED = 1e-3
OUTCOMES = ("converged", "contact", "t_max", "agent_lost", "agent_timeout", "interrupted")


@dataclass(frozen=True)
class Ending:
    outcome: str
    tick: int
    t: float
    reason: str
    contact: dict = field(default_factory=dict)


def converged(state: np.ndarray, p: FlockParams) -> bool:
    """Leader within its target disc (radius rt_1) and the whole flock at rest (model.md §8)."""
    lead = state[0]
    dist = math.hypot(lead[0] - p.target[0], lead[1] - p.target[1])
    return dist <= p.target_radius and float(np.max(np.abs(state[:, 4:7]))) < REST_SPEED


def contact_details(
    state: np.ndarray, p: FlockParams, clear: np.ndarray, ids: list[str], robot: int | None = None
) -> dict:
    """Which robots and bodies touched (from `kernel.clearances` output) and every violation."""
    info: dict = {"violations": domain_violations(state, p, ids, robot)}
    if clear[0] <= 0:
        info["obstacle_contact"] = {
            "robot": ids[int(clear[1])],
            "body": BODY_NAMES[int(clear[2])],
            "obstacle": int(clear[3]) + 1,
            "clearance": float(clear[0]),
        }
    if clear[4] <= 0:
        info["robot_contact"] = {
            "robots": [ids[int(clear[5])], ids[int(clear[7])]],
            "bodies": [BODY_NAMES[int(clear[6])], BODY_NAMES[int(clear[8])]],
            "clearance": float(clear[4]),
        }
    return info


def check_tick(
    tick: int,
    t: float,
    state: np.ndarray,
    clear: np.ndarray,
    p: FlockParams,
    ids: list[str],
    last_tick: int,
    reports: list[tuple[int, float, str]] = (),
) -> Ending | None:
    """The ending at this tick, if any. `reports`: (agent, time, text) of violations that agents met
    inside their own integration interval, which count as contacts too."""
    finite = bool(np.isfinite(state).all())
    inside = finite and clear[0] > 0 and clear[4] > 0 and clear[9] > 0
    if not inside:
        info = contact_details(state, p, clear, ids) if finite else {"violations": []}
        if not finite:
            info["violations"] = domain_violations(state, p, ids)
        info.update(t=t, tick=tick, detected_by="world")
        return Ending("contact", tick, t, "; ".join(info["violations"]) or "left the domain", info)
    if reports:
        agent, t_bad, text = min(reports, key=lambda r: r[1])
        info = {"violations": [text], "t": t_bad, "tick": tick, "detected_by": ids[agent]}
        return Ending("contact", tick, t_bad, f"{text} (inside {ids[agent]}'s integration)", info)
    if converged(state, p):
        return Ending("converged", tick, t, "leader in its target disc and the flock at rest")
    if tick >= last_tick:
        return Ending("t_max", tick, t, f"reached t_max = {t:g}")
    return None
