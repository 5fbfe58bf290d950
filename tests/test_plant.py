"""Imperfect robots (model.md §9): the plant against an independent integration, its noise
streams, the Lyapunov identity with the imperfections' power, and distributed runs equal to
their in-process twins."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from helpers import Launch, load_run

from trailerflock import scenario as S
from trailerflock.agents import kernel
from trailerflock.agents.plant import (
    XI_BLOCK,
    Disturbance,
    OwnPlant,
    Plant,
    PoseNoise,
    RobotPlant,
    dissipation,
    plant_vector,
    true_geometry,
)
from trailerflock.experiment import inprocess
from trailerflock.scenario.plant_fields import N_PLANT

ME = 2  # A3


def _law_derivative(s, packed, hl, me, act, lag_state, dw):
    """ds/dt of the flock written out in numpy (model.md §1, §9): every row the model with the
    law's sigma from the C kernel (the law is tested elsewhere); row `me` its plant."""
    sig = kernel.sigma(np.ascontiguousarray(s), *packed)
    out = np.empty_like(s)
    h = np.full(len(s), packed[0][0])
    if me is not None:
        h[me] = hl
    out[:, 0] = s[:, 4] * np.cos(s[:, 2]) - h * s[:, 5] * np.sin(s[:, 2])
    out[:, 1] = s[:, 4] * np.sin(s[:, 2]) + h * s[:, 5] * np.cos(s[:, 2])
    out[:, 2], out[:, 3] = s[:, 5], s[:, 6]
    out[:, 4:7] = sig
    da = np.zeros(3)
    if me is not None:
        gain, lim, tau = act
        c = np.clip(gain * sig[me], -lim, lim)
        if tau > 0:
            da = (c - lag_state) / tau
            out[me, 4:7] = lag_state + dw
        else:
            out[me, 4:7] = c + dw
    return out, da


def _rk4_period(s, a, packed, dt, steps, hl, me, act, w):
    for m in range(steps):
        dw = w[m] if w is not None else np.zeros(3)
        k1, q1 = _law_derivative(s, packed, hl, me, act, a, dw)
        k2, q2 = _law_derivative(s + dt / 2 * k1, packed, hl, me, act, a + dt / 2 * q1, dw)
        k3, q3 = _law_derivative(s + dt / 2 * k2, packed, hl, me, act, a + dt / 2 * q2, dw)
        k4, q4 = _law_derivative(s + dt * k3, packed, hl, me, act, a + dt * q3, dw)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        a = a + dt / 6 * (q1 + 2 * q2 + 2 * q3 + q4)
    return s, a


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"lag": 0.15, "saturation": [0.5, 0.02, 1.0], "L1_error": 0.03},
        {"disturbance_std": [0.01, 0.002, 0.003], "correlation_time": 0.3},
        {"disturbance_std": [0.01, 0.002, 0.003]},
    ],
    ids=["bias+gain", "bias+gain+lag+saturation+L1", "bias+gain+OU", "bias+gain+white"],
)
def test_bias_and_gain_against_an_independent_integration(extra):
    """One robot with a constant bias and a gain error: the in-process run (agents over the bus,
    the C kernel) against the flock integrated here in numpy, period by period: every other
    robot's agent integrates the model, A3's agent its plant, each from the true row."""
    bias, eps = [0.004, -0.001, 0.0005], [0.05, -0.03, 0.02]
    robot = {"id": "A3", "disturbance_bias": bias, "gain_error": eps, **extra}
    sc = S.load("arrowhead").with_time(t_max=3.0).with_plant(robots=[robot])
    res = inprocess.run(sc)
    assert res.ending.outcome == "t_max"
    p = sc.flock_params()
    packed = p.packed()
    hl = p.L1 * (1 + extra.get("L1_error", 0.0)) / 2
    lim = np.array(extra.get("saturation", [math.inf] * 3), dtype=float)
    act = (1 + np.array(eps), lim, extra.get("lag", 0.0))
    # the disturbance of every RK4 step, from the stream as model.md §9.2 defines it
    stream = Disturbance(sc.robot_plant().robots[ME], 0, ME, sc.dt, sc.substeps)
    s, a = sc.start_state(), np.zeros(3)
    state, act_log = res.arrays["state"], res.arrays["actuator"]
    for k in range(state.shape[0] - 1):
        if extra.get("lag"):  # the logged actuator output is the lag state at the tick
            assert np.max(np.abs(act_log[k, ME] - a)) < 1e-9, k
        model, _ = _rk4_period(s, a, packed, sc.dt, sc.substeps, hl, None, act, None)
        w = stream.period()
        assert np.array_equal(res.arrays["disturbance"][k, ME], w[0]), k
        plant, a = _rk4_period(s, a, packed, sc.dt, sc.substeps, hl, ME, act, w)
        s = model.copy()
        s[ME] = plant[ME]
        assert np.max(np.abs(state[k + 1] - s)) < 1e-9, k
    ideal = inprocess.run(S.load("arrowhead").with_time(t_max=3.0)).arrays["state"]
    assert np.max(np.abs(state - ideal)) > 1e-6
    if "disturbance_std" not in extra:
        assert np.allclose(res.arrays["disturbance"][:-1, ME], bias)
    assert np.all(res.arrays["disturbance"][:-1, [0, 1, 3, 4, 5]] == 0)


def _stats_close(x: np.ndarray, mean: float, std: float, what: str) -> None:
    n = len(x)
    se_mean = std / math.sqrt(n)
    se_std = std / math.sqrt(2 * n)
    assert abs(x.mean() - mean) < 4 * se_mean, (what, x.mean(), mean)
    assert abs(x.std() - std) < 4 * se_std, (what, x.std(), std)


def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-1], x[1:]) / np.dot(x, x))


def test_disturbance_streams_white_and_ornstein_uhlenbeck():
    std = (0.02, 0.001, 0.005)
    white = Disturbance(RobotPlant(disturbance_std=std, disturbance_bias=(0.01, 0, 0)), 7, 0,
                        0.02, 5)  # fmt: skip
    w = np.concatenate([white.period() for _ in range(8000)])  # 40,000 RK4 steps
    for c in range(3):
        _stats_close(w[:, c], (0.01, 0, 0)[c], std[c], f"white {c}")
        assert abs(_lag1(w[:, c])) < 4 / math.sqrt(len(w))
    T, dt = 0.5, 0.02
    ou = Disturbance(RobotPlant(disturbance_std=std, correlation_time=T), 7, 0, dt, 5)
    o = np.concatenate([ou.period() for _ in range(40000)])  # 200,000 steps, ~8,000 T
    rho = math.exp(-dt / T)
    n_eff = len(o) * (1 - rho) / (1 + rho)  # independent samples of a lag-1 correlated series
    for c in range(3):
        x = o[:, c]
        assert abs(x.mean()) < 4 * std[c] / math.sqrt(n_eff), (c, x.mean())
        assert abs(x.std() / std[c] - 1) < 4 / math.sqrt(2 * n_eff), (c, x.std())
        assert abs(_lag1(x) - rho) < 4 * (1 - rho**2) / math.sqrt(len(o)) + 1e-3, _lag1(x)
    # robots get independent streams; the same (seed, robot) the same bits
    x0 = Disturbance(RobotPlant(disturbance_std=(1, 1, 1)), 7, 0, dt, 5).period()
    r0 = Disturbance(RobotPlant(disturbance_std=(1, 1, 1)), 7, 0, dt, 5)
    r1 = Disturbance(RobotPlant(disturbance_std=(1, 1, 1)), 7, 1, dt, 5)
    u = np.concatenate([r0.period() for _ in range(4000)]).ravel()
    v = np.concatenate([r1.period() for _ in range(4000)]).ravel()
    assert abs(np.corrcoef(u, v)[0, 1]) < 4 / math.sqrt(len(u))
    assert np.array_equal(u[:15], x0.ravel())


def test_xi_chunk_is_xi_period_by_period():
    """OwnPlant.xi_chunk(k) (the fast path's chunks) gives what k calls of xi() give, across
    the XI_BLOCK boundaries and mixed with xi(); zeros for a robot without randomness."""
    rp = RobotPlant(disturbance_std=(0.1, 0.2, 0.3), correlation_time=1.0)
    vec = plant_vector(S.load("arrowhead").flock_params(), rp, 0.02)
    ref, got = OwnPlant(1, vec, 7, 5), OwnPlant(1, vec, 7, 5)
    parts = [got.xi()[None].copy(), got.xi_chunk(XI_BLOCK - 3), got.xi_chunk(0),
             got.xi_chunk(2 * XI_BLOCK + 7), got.xi()[None].copy(), got.xi_chunk(3)]  # fmt: skip
    chunked = np.concatenate(parts)
    assert len(chunked) == 3 * XI_BLOCK + 9
    want = np.stack([ref.xi().copy() for _ in range(len(chunked))])
    assert chunked.tobytes() == want.tobytes()
    quiet = OwnPlant(0, np.zeros(N_PLANT), 7, 5)
    assert quiet.xi_chunk(4).shape == (4, 5, 3) and not quiet.xi_chunk(4).any()


def test_pose_noise_streams_per_link_and_tick():
    std = (0.005, 0.005, 0.0087, 0.0087, 0, 0, 0)
    plant = Plant(tuple(RobotPlant(pose_noise=std) for _ in range(4)), seed=3)
    rx = PoseNoise(plant, 1)
    ticks = np.arange(0, 6000)
    xi = np.array([rx.xi(0, int(k)) for k in ticks])
    for c in range(7):
        _stats_close(xi[:, c], 0.0, 1.0, f"pose {c}")
    # the value of (link, tick) does not depend on the order of reading
    late = PoseNoise(plant, 1)
    assert np.array_equal(late.xi(0, 5999), xi[5999])
    assert np.array_equal(late.xi(0, 3), xi[3])  # back to an earlier block
    # links are independent streams: 0 -> 1, 2 -> 1 and 0 -> 2
    other_src = np.array([rx.xi(2, int(k)) for k in ticks]).ravel()
    other_dst = np.array([PoseNoise(plant, 2).xi(0, int(k)) for k in ticks[:2000]]).ravel()
    for other in (other_src, other_dst):
        m = len(other)
        assert abs(np.corrcoef(xi.ravel()[:m], other)[0, 1]) < 4 / math.sqrt(m)
    # only the components with a std are touched, and the receiver's own row never
    view = np.tile(np.arange(7.0), (4, 1))
    rx.apply(view, np.array([10, 10, 10, 10]))
    assert np.array_equal(view[1], np.arange(7.0))
    assert np.array_equal(view[:, 4:], np.tile(np.arange(4.0, 7.0), (4, 1)))
    assert np.allclose(view[0, :4] - np.arange(4.0), np.array(std[:4]) * rx.xi(0, 10)[:4])


def test_streams_are_the_same_bits_in_another_process():
    code = (
        "import numpy as np, sys\n"
        "from trailerflock.agents.plant import Disturbance, RobotPlant, Plant, PoseNoise\n"
        "d = Disturbance(RobotPlant(disturbance_std=(0.1, 0.2, 0.3), correlation_time=1.0),"
        " 5, 3, 0.02, 5)\n"
        "w = np.concatenate([d.period() for _ in range(50)])\n"
        "x = PoseNoise(Plant(tuple(RobotPlant(pose_noise=(1,) * 7) for _ in range(4)), 5), 2)"
        ".xi(3, 700)\n"
        "sys.stdout.write(np.concatenate([w.ravel(), x]).tobytes().hex())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    d = Disturbance(RobotPlant(disturbance_std=(0.1, 0.2, 0.3), correlation_time=1.0), 5, 3,
                    0.02, 5)  # fmt: skip
    w = np.concatenate([d.period() for _ in range(50)])
    x = PoseNoise(Plant(tuple(RobotPlant(pose_noise=(1,) * 7) for _ in range(4)), 5), 2).xi(3, 700)
    assert out.stdout == np.concatenate([w.ravel(), x]).tobytes().hex()


DISTURBED = {
    "seed": 4,
    "disturbance_std": [0.002, 0.0005, 0.0005],
    "correlation_time": 0.5,
    "disturbance_bias": [0.0005, 0.0, -0.0001],
    "lag": 0.1,
    "gain_error": 0.02,
    "robots": [{"id": "A2", "L1_error": 0.03, "L2_error": -0.03, "gain_error": -0.02}],
}


def test_lyapunov_identity_with_the_power_of_the_imperfections():
    """dL/dt by a central difference of L along the true motion equals -sum(delta v^2 ...) + P
    at every sampled tick of a disturbed run (model.md §9.5)."""
    sc = S.load("arrowhead").with_time(t_max=20.0).with_plant(**DISTURBED)
    res = inprocess.run(sc)
    a = res.arrays
    p = sc.flock_params()
    packed = p.packed()
    hl = true_geometry(p, sc.robot_plant())[:, 0]
    assert np.isnan(a["power"][-1]) and np.max(np.abs(a["power"][:-1])) > 0
    checked = 0
    for k in range(0, a["state"].shape[0] - 1, 7):
        s = a["state"][k]
        acc = a["actuator"][k] + a["disturbance"][k]
        sd = np.empty_like(s)
        sd[:, 0] = s[:, 4] * np.cos(s[:, 2]) - hl * s[:, 5] * np.sin(s[:, 2])
        sd[:, 1] = s[:, 4] * np.sin(s[:, 2]) + hl * s[:, 5] * np.cos(s[:, 2])
        sd[:, 2], sd[:, 3], sd[:, 4:] = s[:, 5], s[:, 6], acc
        h = 1e-6
        numeric = (kernel.lyapunov(s + h * sd, *packed) - kernel.lyapunov(s - h * sd, *packed)) / (
            2 * h
        )
        theory = dissipation(s, p.delta) + a["power"][k]
        assert a["dissipation"][k] == dissipation(s, p.delta)
        scale = max(abs(numeric), abs(dissipation(s, p.delta)), abs(a["power"][k]), 1e-9)
        assert abs(numeric - theory) / scale < 1e-6, (k, numeric, theory)
        checked += 1
    assert checked >= 25
    s = res.summary
    assert s["power_max"] == pytest.approx(float(np.nanmax(a["power"])))
    assert s["lyapunov_max_rise"] == pytest.approx(float(np.max(np.diff(a["lyapunov"]))))


def test_ideal_plant_has_no_power_and_no_plant_arrays():
    res = inprocess.run(S.load("arrowhead").with_time(t_max=5.0))
    assert np.all(res.arrays["power"][:-1] == 0.0)
    assert "actuator" not in res.arrays and "disturbance" not in res.arrays


IMPERFECTIONS = {
    "disturbance": {"seed": 2, "disturbance_std": [0.003, 0.001, 0.001], "correlation_time": 0.3},
    "lag": {"lag": 0.1},
    "gain_saturation": {"gain_error": [0.05, -0.02, 0.02], "saturation": [0.5, 0.05, 0.05]},
    "mismatch": {"robots": [{"id": "A4", "L1_error": 0.03, "L2_error": -0.03}]},
    "pose_noise": {"seed": 9, "pose_noise": [0.005, 0.005, 0.0087, 0.0087]},
    "deadband": {"deadband": [0.002, 0.01, 0.0005]},
    "all": {**DISTURBED, "saturation": 2.0, "pose_noise": [0.005, 0.005, 0.0087, 0.0087]},
}


@pytest.mark.parametrize("wire", ["relay", "p2p"])
def test_each_imperfection_distributed_equals_in_process(tmp_path, wire):
    """Each imperfection alone and all together: the agents as processes give the bits of the
    in-process run, trajectories and plant arrays alike, on both wires."""
    for name, plant in IMPERFECTIONS.items():
        sc = S.load("line").with_time(t_max=4.0).with_comm(delay=0.1).with_plant(**plant)
        path = tmp_path / f"{name}.toml"
        path.write_text(sc.to_toml())
        out = tmp_path / f"run-{name}-{wire}"
        run = Launch([str(path), "--no-record", "--wire", wire], out)
        rc, _, err = run.wait(timeout=300)
        assert not run.leftovers(), "child processes left behind"
        arrays, summary = load_run(out)
        assert summary["outcome"] == "t_max", (name, err)
        ref = inprocess.run(sc).arrays
        for key in ("state", "sigma", "lyapunov", "power", "actuator", "disturbance"):
            if key in ref or key in arrays:
                assert np.array_equal(arrays[key], ref[key], equal_nan=True), (name, key)
        moved = inprocess.run(S.load("line").with_time(t_max=4.0).with_comm(delay=0.1)).arrays
        assert not np.array_equal(arrays["state"], moved["state"]), name


def test_api_result_has_the_plant_arrays(tmp_path):
    import trailerflock as tf

    sc = tf.load("line").with_time(t_max=3.0).with_plant(lag=0.1, disturbance_std=0.01)
    res = tf.run(sc, out=tmp_path / "run", record=False)
    assert res.actuator.shape == res.disturbance.shape == (31, 6, 3)
    assert res.power.shape == res.dissipation.shape == (31,) and np.isnan(res.power[-1])
    ideal = tf.run(sc.with_plant(lag=0.0, disturbance_std=0.0), out=tmp_path / "i", record=False)
    assert ideal.actuator is None and ideal.power[0] == 0.0


def test_power_in_the_kernel_is_the_numpy_reference():
    from trailerflock.agents.plant import power, power_reference

    sc = S.load("column")
    p = sc.flock_params()
    packed = p.packed()
    rng = np.random.default_rng(5)
    s = sc.start_state()
    errors = rng.uniform(-0.05, 0.05, sc.n)
    hl = true_geometry(p, Plant(tuple(RobotPlant(L1_error=e) for e in errors)))
    for _ in range(20):
        s = s + rng.normal(scale=0.01, size=s.shape) * [1, 1, 1, 1, 0.1, 0.1, 0.1]
        acc = kernel.sigma(s, *packed) + rng.normal(scale=0.01, size=(sc.n, 3))
        for half in (None, hl[:, 0]):
            want = power_reference(s, acc, half, packed)
            assert power(s, acc, half, packed) == pytest.approx(want, rel=1e-12, abs=1e-12)
