"""The leader-follower APF law (agents/laws/apf.py, docs/laws.md): its linearization against the
kinematics, formation errors that decay, repulsion that keeps a robot off a disc, speeds below
v_max, and its selection from a scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import builtin_dict

from trailerflock.agents import kernel
from trailerflock.agents.controllers import ControllerFault, ControllerSpec, Knowledge, build
from trailerflock.agents.laws.apf import LeaderFollowerAPF, hand_acceleration, hand_inputs
from trailerflock.experiment import inprocess
from trailerflock.scenario import load
from trailerflock.scenario.format import from_dict, loads, to_toml


def _scenario(name: str = "arrowhead", robots: int | None = None, obstacles=None,
              t_max: float = 400.0, law: dict | None = None):  # fmt: skip
    """A built-in as a dict, cut to its first `robots` robots, `obstacles` in place of its own,
    every robot under apf (`law`: its parameters), peer model hold, delay 0."""
    d = builtin_dict(name)
    if robots is not None:
        d["robots"] = d["robots"][:robots]
        d["formation"]["offsets"] = d["formation"]["offsets"][: robots - 1]
    if obstacles is not None:
        d["obstacles"] = obstacles
    d["controller"] = {"law": "apf", **(law or {})}
    d["comm"]["peer_model"] = "hold"
    d["run"]["t_max"] = t_max
    return from_dict(d, source=f"{name} for test_apf")


def _dpdt(s: np.ndarray, hl: float) -> np.ndarray:
    """p' of the tractor centre (model.md §1)."""
    _, _, th1, _, v, w1, _ = s
    return np.array([v * math.cos(th1) - hl * w1 * math.sin(th1),
                     v * math.sin(th1) + hl * w1 * math.cos(th1)])  # fmt: skip


def _realized(sc, flock: np.ndarray, me: int, sigma: np.ndarray, eps: float = 1e-3):
    """p'' of robot `me` under `sigma` held, by a central difference of p' along the kernel's
    own integration of the kinematics (RK4 steps of +eps and -eps)."""
    packed = sc.flock_params().packed()
    moving = np.eye(len(flock), dtype=np.bool_)[me]
    held = np.full((len(flock), 3), np.nan)
    held[me] = sigma
    ends = [kernel.rk4(flock, *packed, moving, h, 1, False, held=held)[0][me] for h in (eps, -eps)]
    hl = sc.flock_params().L1 / 2
    return (_dpdt(ends[0], hl) - _dpdt(ends[1], hl)) / (2 * eps)


def test_linearization_gives_the_requested_acceleration():
    sc = load("arrowhead")
    flock = sc.start_state()
    L1 = sc.flock_params().L1
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = flock.copy()
        s[0, 2:7] = [rng.uniform(-np.pi, np.pi), 0.0, rng.uniform(-2, 2),
                     rng.uniform(-1.5, 1.5), 0.0]  # fmt: skip
        s[0, 3] = s[0, 2]
        u = rng.uniform(-2, 2, 2)
        s1, s2 = hand_inputs(s[0], u, L1)
        sigma = np.array([s1, s2, 0.3])
        np.testing.assert_allclose(hand_acceleration(s[0], sigma, L1), u, atol=1e-12)
        np.testing.assert_allclose(_realized(sc, s, 0, sigma), u, atol=1e-5)


def test_law_realizes_its_pd_acceleration():
    """Far from every disc and unsaturated, p'' = k_v (v_target - k_p e - p')."""
    sc = _scenario("line", robots=2, obstacles=[])
    p = sc.flock_params()
    flock = sc.start_state()
    flock[0, :2] = [79.0, 13.2]  # the leader 1 m from its target
    flock[0, 4:7] = [0.05, 0.01, 0.0]
    flock[1, :2] = flock[0, :2] + [-0.3, 4.5 + 0.4]  # its ghost target 0.5 away
    flock[1, 2:7] = [0.2, 0.25, 0.1, 0.02, 0.0]
    law = LeaderFollowerAPF()
    for me in (0, 1):
        know = Knowledge(me, 0, 0.0, sc.H, sc.dt, flock, np.zeros(2, np.int64), p, sc.ids)
        sigma = law.sigma(know)
        e = flock[me, :2] - know.target[:2]
        want = law.k_v * (know.target_velocity - law.k_p * e - _dpdt(flock[me], p.L1 / 2))
        assert np.hypot(*want) < law.a_max
        np.testing.assert_allclose(_realized(sc, flock, me, sigma), want, atol=1e-5)


def _formation_error(state: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(T, n-1) |p_i - ghost target_i| of every follower."""
    ghost = state[:, :1, :2] - offsets[None, 1:, :]
    return np.hypot(*(state[:, 1:, :2] - ghost).transpose(2, 0, 1))


def _assert_no_barrier_broken(r, p) -> None:
    s = r.summary
    assert s["min_clearance_robot"] > 0.2 and s["min_clearance_obstacle"] > 0.2
    st = r.arrays["state"]
    assert np.abs(st[..., 4]).max() < p.v_max
    assert np.abs(st[..., 6]).max() < p.omega2_max
    assert np.abs(st[..., 3] - st[..., 2]).max() < p.theta_max


def test_formation_error_decays_without_obstacles():
    sc = _scenario("line", robots=4, obstacles=[], t_max=200.0)
    r = inprocess.run(sc)
    p = sc.flock_params()
    assert r.ending.outcome == "converged", r.ending.reason
    err = _formation_error(r.arrays["state"], p.offsets)
    assert err[0].min() > 1.0
    t = r.arrays["t"]
    half = err[t <= 40].max(axis=0)  # no follower strays farther than at its start + 25 %
    assert (half < 1.25 * err[0]).all()
    cruise = (t >= 20) & (t <= 80)  # the leader at its speed cap: the feedforward keeps up
    assert np.abs(r.arrays["state"][cruise, 0, 4]).min() > 0.7
    assert (err[cruise].max(axis=0) < 0.05 * err[0]).all(), err[cruise].max(axis=0) / err[0]
    assert (err[-1] < 0.05 * err[0]).all(), err[-1] / err[0]
    _assert_no_barrier_broken(r, p)


def test_repulsion_keeps_a_robot_off_a_disc_on_its_path():
    disc = [{"x": 40.0, "y": 14.5, "radius": 2.5}]  # 0.5 off the leader's straight track
    r = inprocess.run(_scenario(robots=1, obstacles=disc, t_max=300.0))
    assert r.ending.outcome == "converged", r.ending.reason
    assert r.summary["min_clearance_obstacle"] > 0.3
    p, st = load("arrowhead").flock_params(), r.arrays["state"]
    _assert_no_barrier_broken(r, p)
    assert np.abs(st[..., 4]).max() < LeaderFollowerAPF().speed_frac * p.v_max * 1.02
    swerve = np.abs(st[:, 0, 1] - 14.0).max()
    assert swerve > 2.5  # it went round the disc, its trailer straightened out behind it
    assert abs(st[-1, 0, 3] - st[-1, 0, 2]) < 0.01 < np.abs(st[:, 0, 3] - st[:, 0, 2]).max()
    bare = inprocess.run(_scenario(robots=1, obstacles=disc, t_max=300.0,
                                   law={"eta_obstacle": 0.0}))  # fmt: skip
    assert bare.ending.outcome == "contact"


def test_speeds_saturate_below_v_max():
    """A huge position gain would ask for tens of m/s: the saturations keep |v| below their
    caps (the leader's, the followers'), and below v_max."""
    sc = _scenario("line", robots=3, obstacles=[], t_max=60.0, law={"k_p": 5.0})
    r = inprocess.run(sc)
    assert r.ending.outcome in ("t_max", "converged"), r.ending.reason
    p, law = sc.flock_params(), LeaderFollowerAPF()
    st = r.arrays["state"]
    speed = np.abs(st[..., 4])
    assert speed[:, 0].max() < law.leader_speed_frac * p.v_max * 1.05
    assert speed.max() < law.speed_frac * p.v_max * 1.05 < p.v_max
    assert speed[:, 0].max() > 0.9 * law.leader_speed_frac * p.v_max  # the cap was reached


def test_escape_from_a_disc_is_speed_capped():
    """A robot started 0.05 off a disc feels a repulsion thousands of times its cap: it backs
    off at no more than the saturated speed, without touching."""
    r1 = load("arrowhead").flock_params().radii[0]
    disc = [{"x": 10.0, "y": 14.0 + r1 + 1.0 + 0.05, "radius": 1.0}]  # just above the tractor
    sc = _scenario(robots=1, obstacles=disc, t_max=20.0)
    r = inprocess.run(sc)
    assert r.ending.outcome == "t_max", r.ending.reason
    p, st = sc.flock_params(), r.arrays["state"]
    assert r.summary["min_clearance_obstacle"] > 0.04
    assert np.abs(st[..., 4]).max() < LeaderFollowerAPF().speed_frac * p.v_max * 1.02


@pytest.mark.parametrize("peer_model", ["hold"])
def test_arrowhead_converges_under_the_defaults(peer_model):
    sc = load("arrowhead").with_controllers({"*": ControllerSpec("apf")})
    sc = sc.with_comm(peer_model=peer_model).with_time(t_max=300.0)
    r = inprocess.run(sc)
    assert r.ending.outcome == "converged", r.ending.reason
    _assert_no_barrier_broken(r, sc.flock_params())


def test_selected_from_a_scenario_and_checked():
    sc = load("arrowhead").with_controllers({"*": ControllerSpec("apf", {"k_p": 0.3})})
    text = to_toml(sc).replace('id = "A2"\n', 'id = "A2"\ncontroller = { law = "apf", k_v = 3 }\n')
    back = loads(text)
    laws = [build(spec, j) for j, spec in enumerate(back.controllers())]
    assert all(isinstance(law, LeaderFollowerAPF) for law in laws)
    assert laws[0].k_p == 0.3 and laws[1].k_v == 3.0 and laws[1].k_p == LeaderFollowerAPF().k_p
    with pytest.raises(ControllerFault, match="speed_frac must be < 1"):
        build(ControllerSpec("apf", {"speed_frac": 1.2}), 1, "A2")
    with pytest.raises(ControllerFault, match="k_p must be finite and >= 0"):
        build(ControllerSpec("apf", {"k_p": -1}), 1, "A2")
