"""The plant: how a robot really moves, when it differs from the model its controllers use.

Every controller (its own robot's included) integrates the nominal model of model.md §1-5. The
plant of robot i adds, on its own row only (model.md §9):

- an acceleration disturbance w_i, held constant over each RK4 step (all four stages see the
  same value): a constant bias plus Gaussian noise, white per step or Ornstein-Uhlenbeck;
- actuator gain error and saturation: c_i = clip((1 + eps_i) * sigma_i, -limit_i, limit_i);
- a first-order actuation lag: a_i' = (c_i - a_i) / tau_i, applied acceleration a_i (three more
  states per robot, kept by the robot's agent and sent with its state);
- true lengths L1, L2 that differ from the nominal ones (the kinematics and the world's contact
  checks use the true geometry);
- pose noise: what robot j receives of robot i carries Gaussian noise, drawn by the receiver
  per (link, tick).

Every draw comes from a numpy PCG64 generator seeded by `SeedSequence([seed, stream, ...])`, so
the same seed gives the same bits in every process. This module is the functional core of all
of that: parameters, streams, the true geometry and the power the imperfections feed into L.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, make_dataclass

import numpy as np

from ..scenario.plant_fields import (
    ACTUATOR,
    DISTURBANCE,
    GEOMETRY,
    N_PLANT,
    OFFSETS,
    PEERS,
    PLANT_FIELDS,
)
from . import kernel
from .params import FlockParams, protective_radii

STREAM_DISTURBANCE = 11  # SeedSequence([seed, 11, robot]): robot's disturbance, step by step
STREAM_POSE = 12  # SeedSequence([seed, 12, src, dst]): what dst receives of src, tick by tick
NOISE_BLOCK = 256  # pose-noise rows drawn at a time (the stream's values do not depend on it)
PLANT_DIM = 6  # on the wire and in the trajectory: actuator (3) and disturbance (3)
INF3 = (math.inf, math.inf, math.inf)
ZERO3 = (0.0, 0.0, 0.0)
ZERO7 = (0.0,) * 7


class _RobotPlantTerms:
    """What a RobotPlant's fields amount to, read from their roles in the plant-field table."""

    __slots__ = ()

    def _any(self, role: str) -> bool:
        return any(f.differs(getattr(self, f.key)) for f in PLANT_FIELDS if f.role == role)

    @property
    def disturbed(self) -> bool:
        return self._any(DISTURBANCE)

    @property
    def random(self) -> bool:
        """Draws from the disturbance stream (some std > 0)."""
        return any(s > 0 for s in self.disturbance_std)

    @property
    def actuated(self) -> bool:
        """The actuator is not the identity (lag, gain error, a finite limit, ...)."""
        return self._any(ACTUATOR)

    @property
    def mismatched(self) -> bool:
        return self._any(GEOMETRY)

    @property
    def moves_as_model(self) -> bool:
        """The robot's own motion is the model's (pose noise aside)."""
        return not (self.disturbed or self.actuated or self.mismatched)

    @property
    def noisy(self) -> bool:
        return self._any(PEERS)

    @property
    def ideal(self) -> bool:
        return self.moves_as_model and not self.noisy


RobotPlant = make_dataclass(
    "RobotPlant",
    [(f.key, f.value_type, field(default=f.neutral)) for f in PLANT_FIELDS],
    bases=(_RobotPlantTerms,),
    frozen=True,
)
RobotPlant.__module__ = __name__  # pickles by name (make_dataclass takes module= from 3.12)
RobotPlant.__doc__ = """One robot's departures from the model: one field per row of the
plant-field table (scenario/plant_fields.py), each at its neutral default (the plant is the
model). Triples are per component of (v', omega1', omega2'); `pose_noise` is the standard
deviation of what peers receive of this robot's (x, y, theta1, theta2, v, omega1, omega2)."""


IDEAL = RobotPlant()


@dataclass(frozen=True)
class Plant:
    """The flock's plant: one `RobotPlant` per robot (scenario order) and the seed of its
    streams (disturbances and pose noise; the link draws of comm.seed are separate)."""

    robots: tuple[RobotPlant, ...]
    seed: int = 0

    @staticmethod
    def ideal_for(n: int) -> Plant:
        return Plant(tuple(IDEAL for _ in range(n)))

    @property
    def ideal(self) -> bool:
        return all(r.ideal for r in self.robots)

    @property
    def moves_as_model(self) -> bool:
        return all(r.moves_as_model for r in self.robots)

    @property
    def noisy(self) -> bool:
        return any(r.noisy for r in self.robots)

    @property
    def mismatched(self) -> bool:
        return any(r.mismatched for r in self.robots)


def true_geometry(p: FlockParams, plant: Plant) -> np.ndarray:
    """(n, 4): each robot's true L1/2, h = L2/2 + d, r1, r2 (model.md §1 with its true lengths)."""
    out = np.empty((p.n, 4))
    for i, rp in enumerate(plant.robots):
        L1 = p.L1 * (1.0 + rp.L1_error)
        L2 = p.L2 * (1.0 + rp.L2_error)
        r1, r2 = protective_radii(L1, L2, p.w, p.eps1, p.eps2, p.c)
        out[i] = (L1 / 2, L2 / 2 + p.d, r1, r2)
    return out


NOISE_NONE, NOISE_WHITE, NOISE_OU = 0, 1, 2
XI_BLOCK = 512  # periods of standard normals drawn at a time (the values do not depend on it)


def _ou(rp: RobotPlant, dt: float) -> tuple[np.ndarray, float, int]:
    """The disturbance's OU innovation std sqrt(1 - rho^2) std (3), rho and noise mode."""
    T = rp.correlation_time
    if rp.random and T > 0:
        rho = math.exp(-dt / T)
        return np.array(rp.disturbance_std) * math.sqrt(1.0 - rho**2), rho, NOISE_OU
    return np.zeros(3), 0.0, NOISE_WHITE if rp.random else NOISE_NONE


Derive = Callable[[FlockParams, "RobotPlant", float], object]
DERIVED: dict[str, Derive] = {  # slots that are not their field's value as it is
    "HL": lambda p, rp, dt: p.L1 * (1.0 + rp.L1_error) / 2,  # true L1/2
    "GAIN": lambda p, rp, dt: [1.0 + e for e in rp.gain_error],  # 1 + eps
    "INNOV": lambda p, rp, dt: _ou(rp, dt)[0],
    "RHO": lambda p, rp, dt: _ou(rp, dt)[1],
    "MODE": lambda p, rp, dt: _ou(rp, dt)[2],
}


def plant_vector(p: FlockParams, rp: RobotPlant, dt: float) -> np.ndarray:
    """(N_PLANT,) for `kernel.rk4_plant`: each field's slots in the table's order
    (agents/_plant_layout.h), the field's value as it is or as DERIVED computes it."""
    v = np.zeros(N_PLANT)
    for f in PLANT_FIELDS:
        for slot in f.slots:
            derive = DERIVED.get(slot.name)
            at = OFFSETS[slot.name]  # the header's offset, not a count of its own
            v[at : at + slot.size] = derive(p, rp, dt) if derive else getattr(rp, f.key)
    return v


def _stream(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed) & (2**63 - 1),
                                                                       *key])))  # fmt: skip


class Disturbance:
    """Robot `robot`'s disturbance, period by period: `period()` gives the (substeps, 3) values
    of the RK4 steps of the next period, bias included.

    The stochastic part draws `standard_normal((substeps, 3))` from its own stream once per
    period, in tick order (row m is RK4 step m). White: w = std * xi. Ornstein-Uhlenbeck with
    correlation time T: rho = exp(-dt / T); the first step of the run is stationary, w = std * xi,
    then w <- rho w + std sqrt(1 - rho^2) xi (the exact discretisation of a process held over each
    step), so every step's value has standard deviation std and lag-1 correlation rho."""

    def __init__(self, rp: RobotPlant, seed: int, robot: int, dt: float, substeps: int):
        self.bias = np.array(rp.disturbance_bias, dtype=np.float64)
        self.std = np.array(rp.disturbance_std, dtype=np.float64)
        self.substeps = int(substeps)
        self.random = rp.random
        self.rng = _stream(seed, STREAM_DISTURBANCE, robot)
        T = rp.correlation_time
        self.rho = math.exp(-dt / T) if T > 0 else 0.0
        self.innovation = self.std * math.sqrt(1.0 - self.rho**2) if T > 0 else self.std
        self.last: np.ndarray | None = None  # the OU value of the previous step

    def period(self) -> np.ndarray:
        if not self.random:
            return np.broadcast_to(self.bias, (self.substeps, 3)).copy()
        xi = self.rng.standard_normal((self.substeps, 3))
        if self.rho == 0.0:
            return self.bias + self.std * xi
        w = np.empty((self.substeps, 3))
        last = self.last
        for m in range(self.substeps):
            last = self.std * xi[m] if last is None else self.rho * last + self.innovation * xi[m]
            w[m] = last
        self.last = last
        return self.bias + w


class OwnPlant:
    """What the agent of robot `me` keeps of its robot beyond the model's 7 states, as the packed
    vectors of `kernel.rk4_plant`: `params` (plant_vector) and `state` (13,: lag state a(0) = 0,
    OU state, started flag, then the actuator output and disturbance of the period's start,
    written by the kernel). The kernel computes the disturbance from this period's standard
    normals, `xi()`, exactly as `Disturbance` does; call `xi()` once per period, in tick order."""

    N_STATE = 13  # the numbers of `state` (N_PSTATE in agents/_kernel.c)

    def __init__(self, me: int, params: np.ndarray, seed: int, substeps: int):
        self.me = me
        self.params = params
        self.state = np.zeros(self.N_STATE)
        self.substeps = int(substeps)
        self.random = params[OFFSETS["MODE"]] != NOISE_NONE
        self.rng = _stream(seed, STREAM_DISTURBANCE, me)
        self._block = np.zeros((self.substeps, 3))
        self._next = XI_BLOCK if self.random else 0  # periods used of the block

    @staticmethod
    def of(p: FlockParams, plant: Plant, me: int, dt: float, substeps: int) -> OwnPlant:
        return OwnPlant(me, plant_vector(p, plant.robots[me], dt), plant.seed, substeps)

    def xi(self) -> np.ndarray:
        """This period's (substeps, 3) standard normals (zeros when nothing is random)."""
        if not self.random:
            return self._block
        m = self.substeps
        if self._next == XI_BLOCK:
            self._refill()
        k = self._next
        self._next += 1
        return self._block[k * m : (k + 1) * m]

    def _refill(self) -> None:
        """The stream's next block of XI_BLOCK periods (the one definition of its draws)."""
        self._block = self.rng.standard_normal((XI_BLOCK * self.substeps, 3))
        self._next = 0

    def xi_chunk(self, k: int) -> np.ndarray:
        """The next `k` periods' normals as one (k, substeps, 3) array: k calls of `xi()` (the
        in-process fast path hands a chunk of periods to the kernel at once)."""
        m = self.substeps
        out = np.zeros((k * m, 3))
        if not self.random:
            return out.reshape(k, m, 3)
        at = 0
        while at < k:
            if self._next == XI_BLOCK:
                self._refill()
            take = min(k - at, XI_BLOCK - self._next)
            out[at * m : (at + take) * m] = self._block[self._next * m : (self._next + take) * m]
            self._next += take
            at += take
        return out.reshape(k, m, 3)

    @property
    def started(self) -> np.ndarray:
        """(6,): the actuator output and the disturbance at the start of the last period."""
        return self.state[7:13]


class PoseNoise:
    """The noise receiver `me` adds to the peer rows it uses (model.md §9.3).

    The noise of link src -> me at tick k is std_src * xi, where xi is row k of the stream
    `SeedSequence([seed, STREAM_POSE, src, me])` read as standard normals in rows of 7 (drawn
    `NOISE_BLOCK` rows at a time); components whose std is 0 are left untouched."""

    def __init__(self, plant: Plant, me: int):
        self.me = me
        self.seed = plant.seed
        n = len(plant.robots)
        self.std = np.array([r.pose_noise for r in plant.robots], dtype=np.float64).reshape(n, 7)
        self.peers = np.array([j for j, r in enumerate(plant.robots) if j != me and r.noisy],
                              dtype=np.intp)  # fmt: skip
        self.rows = np.zeros((n, NOISE_BLOCK, 7))  # the current block of each link's stream
        self._blocks = [-1] * n  # which block that is
        self._rng: dict[int, np.random.Generator] = {}
        self._peer_list = self.peers.tolist()
        self._peers_f = self.peers.astype(np.float64)
        self._at = np.zeros(len(self._peer_list))

    def _load(self, src: int, block: int) -> None:
        rng = self._rng.get(src)
        if rng is None or self._blocks[src] > block:  # a new stream, or back to an earlier block
            rng = self._rng[src] = _stream(self.seed, STREAM_POSE, src, self.me)
            self._blocks[src] = -1
        while self._blocks[src] < block:
            self.rows[src] = rng.standard_normal((NOISE_BLOCK, 7))
            self._blocks[src] += 1

    def xi(self, src: int, tick: int) -> np.ndarray:
        """Row `tick` of the stream of link src -> me (7 standard normals)."""
        block = tick // NOISE_BLOCK
        if self._blocks[src] != block:
            self._load(src, block)
        return self.rows[src, tick - block * NOISE_BLOCK].copy()

    def apply(self, view: np.ndarray, used: np.ndarray) -> np.ndarray:
        """`view` with the noise of each noisy peer row added in place (rows as used)."""
        ticks = used.tolist()
        block, at = self._blocks, self._at
        for r, j in enumerate(self._peer_list):
            k = ticks[j]
            b = k // NOISE_BLOCK
            if block[j] != b:
                self._load(j, b)
            at[r] = k - b * NOISE_BLOCK
        kernel.add_noise(view, self._peers_f, at, self.rows, self.std)
        return view


def power(
    state: np.ndarray,
    accel: np.ndarray,
    half_l1: np.ndarray | None,
    packed: tuple[np.ndarray, ...],
) -> float:
    """P = grad L(s) . (s'_true - s'_model): the power the imperfections (and the information
    the agents lacked) feed into L at the true state s (model.md §9.5).

    s'_model is the closed loop of the true flock (sigma of the law at s); s'_true has the
    accelerations `accel` (n, 3) the robots really had (actuator output plus disturbance) and
    each robot's true L1/2 (`half_l1` (n,), None: nominal). Along the true motion
    dL/dt = -sum(delta1 v^2 + delta2 w1^2 + delta3 w2^2) + P exactly. Computed in the kernel;
    `power_reference` is the same in numpy."""
    s = np.ascontiguousarray(state, dtype=np.float64)
    if half_l1 is None:
        hl = np.full(len(s), packed[0][0])
    else:
        hl = np.ascontiguousarray(half_l1, np.float64)
    return float(kernel.power(s, *packed, np.ascontiguousarray(accel, np.float64), hl))


def power_reference(state, accel, half_l1, packed) -> float:
    """`power` in numpy, term by term as model.md §9.5 writes it (for tests)."""
    s = np.ascontiguousarray(state, dtype=np.float64)
    f, g = kernel.gradient(s, *packed)
    sig = kernel.sigma(s, *packed)
    v, w1, w2 = s[:, 4], s[:, 5], s[:, 6]
    da = np.asarray(accel, dtype=np.float64) - sig
    total = g[:, 2] * v * da[:, 0] + g[:, 3] * w1 * da[:, 1] + g[:, 4] * w2 * da[:, 2]
    if half_l1 is not None:
        dhl = np.asarray(half_l1, dtype=np.float64) - packed[0][0]
        dx = -dhl * w1 * np.sin(s[:, 2])
        dy = dhl * w1 * np.cos(s[:, 2])
        total = total + (f[:, 0] + f[:, 2]) * dx + (f[:, 1] + f[:, 3]) * dy
    return float(np.sum(total))


def dissipation(state: np.ndarray, delta: tuple[float, float, float]) -> float | np.ndarray:
    """-sum(delta1 v^2 + delta2 w1^2 + delta3 w2^2): the ideal closed loop's dL/dt (model.md §5)
    at a flock state (n, 7), a float; or at each of the states (..., n, 7), an array."""
    s = np.asarray(state, dtype=np.float64)
    d1, d2, d3 = delta
    out = -np.sum(d1 * s[..., 4] ** 2 + d2 * s[..., 5] ** 2 + d3 * s[..., 6] ** 2, axis=-1)
    return float(out) if out.ndim == 0 else out
