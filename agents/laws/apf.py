"""Leader-follower formation law with artificial potentials and speed saturation (docs/laws.md).

The tractor centre p = (x, y) sits L1/2 ahead of the rear axle, so it is a "hand position"
(Lawton, Beard & Young 2003): p'' = R(theta1) [sigma1 - (L1/2) omega1^2; (L1/2) sigma2 + v omega1],
and any desired acceleration u of p is met exactly by

    sigma1 = u_b1 + (L1/2) omega1^2,   sigma2 = (u_b2 - v omega1) / (L1/2),   u_b = R(theta1)^T u.

The outer loop is a velocity-saturated PD on p: u = sat_a(k_v (v_ref - p')), with
v_ref = sat(sat(v_target - k_p (p - p_target)) + v_rep): the leader tracks its fixed target,
a follower its ghost target (fed forward with the leader's velocity). v_rep is the gradient of
Khatib's FIRAS potentials (1986) of every obstacle disc and every peer's tractor and trailer
disc, on both of the robot's bodies: the tractor's repulsion acts on p, the trailer's through
the Jacobian of the trailer centre's velocity in (v, omega2) (along the tractor's heading on v,
across the trailer on omega2). The trailer's rate is an input here (sigma3 = d omega2/dt): a
saturated PD keeps theta2 - theta1 small and |omega2| bounded. Final headings are ignored.

Per call it needs the robot's own row, the leader's row (a follower's ghost target) and the
peers' rows (their discs); it is pure numpy on (2, 2(n-1) + q) arrays, no loop over robots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from ..controllers import Knowledge
from ..params import FlockParams


@dataclass
class LeaderFollowerAPF:
    """The law's gains, influence distances and saturation fractions (docs/laws.md, table).

    Units: lengths in m, speeds in m/s, rates in rad/s; a fraction multiplies the scenario's
    bound it names (v_max, omega2_max, omega1_max)."""

    k_p: float = 0.25  # 1/s: position gain, v_des = v_target - k_p e
    k_v: float = 2.0  # 1/s: velocity tracking gain, u = k_v (v_ref - p')
    a_max: float = 1.5  # m/s^2: bound on |u|
    speed_frac: float = 0.7  # |v_ref| <= speed_frac v_max (followers' attraction too)
    leader_speed_frac: float = 0.35  # the leader's attraction <= leader_speed_frac v_max
    turn_frac: float = 0.7  # lateral v_ref <= (L1/2) turn_frac min(omega2_max, omega1_max)
    eta_obstacle: float = 0.5  # m^4/s: FIRAS gain of an obstacle disc
    rho0_obstacle: float = 2.0  # m: influence distance (clearance) of an obstacle disc
    eta_robot: float = 0.3  # m^4/s: FIRAS gain of a peer's disc
    rho0_robot: float = 1.0  # m: a follower's influence distance of a peer's disc
    leader_rho0_robot: float = 0.3  # m: the leader's (it yields only when a peer is this close)
    rho_floor: float = 0.02  # m: clearance floor inside the FIRAS term (keeps it finite)
    k_theta: float = 1.0  # 1/s: articulation gain, omega2_ref = omega1 - k_theta (theta2-theta1)
    k_omega2: float = 5.0  # 1/s: trailer rate gain, sigma3 = k_omega2 (omega2_ref - omega2)
    omega2_frac: float = 0.8  # |omega2_ref| <= omega2_frac omega2_max
    _cache: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in fields(self):
            if not f.init:
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{f.name} must be finite and >= 0, got {value!r}")
            setattr(self, f.name, float(value))
        for name in ("k_v", "a_max", "speed_frac", "leader_speed_frac", "turn_frac",
                     "omega2_frac", "rho_floor", "k_omega2"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("speed_frac", "leader_speed_frac", "omega2_frac"):
            if getattr(self, name) >= 1:
                raise ValueError(f"{name} must be < 1 (a fraction of a bound), got "
                                 f"{getattr(self, name)!r}")  # fmt: skip

    # -- per-scenario constants ------------------------------------------------------------
    def _constants(self, params: FlockParams, me: int) -> tuple:
        """What robot `me` needs of `params`, cached per (params, me): for every disc it sees
        (each robot's tractor, each robot's trailer, each obstacle; its own two masked out) the
        reach r_own + r_disc (2, M), the influence distance rho_0 and FIRAS gain eta (2, M);
        the geometry; the speed and rate caps."""
        c = self._cache
        if c and c[0] is params and c[1] == me:
            return c[2]
        r1, r2 = params.radii
        n, obst = params.n, np.asarray(params.obstacles, dtype=np.float64).reshape(-1, 3)
        q = len(obst)
        rho0_r = self.leader_rho0_robot if me == 0 else self.rho0_robot
        radius = np.concatenate([np.full(n, r1), np.full(n, r2), obst[:, 2]])
        reach = np.array([[r1], [r2]]) + radius[None, :]
        rho0 = np.concatenate([np.full(2 * n, rho0_r), np.full(q, self.rho0_obstacle)])
        eta = np.concatenate([np.full(2 * n, self.eta_robot), np.full(q, self.eta_obstacle)])
        rho0[[me, n + me]] = -np.inf  # its own discs: never near
        eta = np.where(rho0 > 0, eta, 0.0)
        inv_rho0 = np.where(rho0 > 0, 1 / np.where(rho0 > 0, rho0, 1), 0.0)
        w1_cap = self.turn_frac * min(params.omega2_max, params.omega1_max)
        consts = (
            reach, *(np.broadcast_to(a, reach.shape).copy() for a in (rho0, eta, inv_rho0)),
            obst[:, 0] + 1j * obst[:, 1], np.array([-params.L1 / 2, -params.h]),
            params.L1 / 2, params.h, w1_cap,
            (self.leader_speed_frac if me == 0 else self.speed_frac) * params.v_max,
            self.speed_frac * params.v_max, self.omega2_frac * params.omega2_max,
        )  # fmt: skip
        self._cache = (params, me, consts)
        return consts

    # -- the law ---------------------------------------------------------------------------
    def sigma(self, knowledge: Knowledge) -> np.ndarray:
        me = knowledge.me
        (reach, rho0, eta, inv_rho0, obst_z, arm, hl, h, w1_cap, cap_att, cap,
         w2_cap) = self._constants(knowledge.params, me)  # fmt: skip
        flock = knowledge.flock
        x, y, th1, th2, v, w1, w2 = flock[me].tolist()
        c1, s1 = math.cos(th1), math.sin(th1)
        c2, s2 = math.cos(th2), math.sin(th2)
        px, py = v * c1 - hl * w1 * s1, v * s1 + hl * w1 * c1  # p'

        # attraction: the (ghost) target, its velocity fed forward, saturated
        if me == 0:
            tx, ty = knowledge.params.target
            vtx = vty = 0.0
        else:
            tgt, vt = knowledge.target, knowledge.target_velocity
            tx, ty, vtx, vty = float(tgt[0]), float(tgt[1]), float(vt[0]), float(vt[1])
        ax, ay = _sat(vtx - self.k_p * (x - tx), vty - self.k_p * (y - ty), cap_att)

        # repulsion (FIRAS) on its tractor (row 0) and trailer (row 1) centres, as complex
        # numbers x + iy: every robot's tractor and trailer disc, then every obstacle
        z = flock[:, :2].copy().view(np.complex128)[:, 0]
        centres = np.concatenate((z, z + np.exp(flock[:, 2:4] * 1j) @ arm, obst_z))
        own = complex(x, y), complex(x - hl * c1 - h * c2, y - hl * s1 - h * s2)
        dz = np.array(own)[:, None] - centres
        dist = np.abs(dz)
        rho = dist - reach
        fx1 = fy1 = fx2 = fy2 = 0.0
        near = rho < rho0
        if near.any():
            r = np.maximum(rho, self.rho_floor)
            mag = eta * (1 / r - inv_rho0) / (r * r * np.maximum(dist, 1e-9))
            f1, f2 = (np.where(near, mag, 0.0) * dz).sum(axis=1).tolist()
            fx1, fy1, fx2, fy2 = f1.real, f1.imag, f2.real, f2.imag
        # the trailer's repulsion through its velocity Jacobian: (v along e1) and omega2
        along = fx2 * c1 + fy2 * s1
        w2_rep = (fx2 * s2 - fy2 * c2) / h

        # reference velocity of p: saturated, lateral part (in the body frame) bounded
        rx, ry = _sat(ax + fx1 + along * c1, ay + fy1 + along * s1, cap)
        fwd, lat = c1 * rx + s1 * ry, -s1 * rx + c1 * ry
        lat_cap = hl * w1_cap
        lat = min(max(lat, -lat_cap), lat_cap)
        rx, ry = c1 * fwd - s1 * lat, s1 * fwd + c1 * lat

        # PD on p, |u| saturated, then the exact linearization
        ux, uy = _sat(self.k_v * (rx - px), self.k_v * (ry - py), self.a_max)
        sigma1, sigma2 = _linearize(ux, uy, c1, s1, v, w1, hl)

        # the trailer: articulation PD, omega2 bounded
        w2_ref = w1 - self.k_theta * (th2 - th1) + w2_rep
        w2_ref = min(max(w2_ref, -w2_cap), w2_cap)
        sigma3 = self.k_omega2 * (w2_ref - w2)
        return np.array((sigma1, sigma2, sigma3))


def _sat(x: float, y: float, cap: float) -> tuple[float, float]:
    """(x, y) scaled down to length `cap` if longer."""
    n = math.hypot(x, y)
    if n <= cap:
        return x, y
    k = cap / n
    return x * k, y * k


def _linearize(
    ux: float, uy: float, c1: float, s1: float, v: float, w1: float, hl: float
) -> tuple[float, float]:
    """(sigma1, sigma2) that give the tractor centre the acceleration (ux, uy): with
    u_b = R(theta1)^T u, sigma1 = u_b1 + hl omega1^2 and sigma2 = (u_b2 - v omega1) / hl."""
    ub1, ub2 = c1 * ux + s1 * uy, -s1 * ux + c1 * uy
    return ub1 + hl * w1 * w1, (ub2 - v * w1) / hl


def hand_inputs(state: np.ndarray, u: np.ndarray, L1: float) -> tuple[float, float]:
    """(sigma1, sigma2) that give the tractor centre of `state` (7,) the acceleration u (2,):
    the exact inverse of `hand_acceleration` (docs/laws.md, "Linearization")."""
    _, _, th1, _, v, w1, _ = np.asarray(state, dtype=np.float64).tolist()
    ux, uy = np.asarray(u, dtype=np.float64).tolist()
    return _linearize(ux, uy, math.cos(th1), math.sin(th1), v, w1, L1 / 2)


def hand_acceleration(state: np.ndarray, sigma: np.ndarray, L1: float) -> np.ndarray:
    """p'' of the tractor centre for `state` under `sigma` (the linearization's forward map,
    for tests and docs): R(theta1) [sigma1 - (L1/2) omega1^2; (L1/2) sigma2 + v omega1]."""
    _, _, th1, _, v, w1, _ = np.asarray(state, dtype=np.float64)
    hl = L1 / 2
    a, b = sigma[0] - hl * w1 * w1, hl * sigma[1] + v * w1
    c, s = math.cos(th1), math.sin(th1)
    return np.array([c * a - s * b, s * a + c * b])
