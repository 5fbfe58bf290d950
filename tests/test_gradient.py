"""The compiled gradient (f, g), sigma and the Lyapunov identity, against the numpy reference."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import random_feasible_state

from trailerflock.agents import kernel
from trailerflock.agents.lyapunov import body_positions, lyapunov, lyapunov_coords
from trailerflock.agents.params import TH1, TH2, W1, W2, V


def param_sets(arrowhead):
    """Table 1's parameters, plus variants where every barrier term is large enough to matter
    in a finite difference (strong beta, obstacles in the middle of the flock, bounded steering)."""
    p = arrowhead.flock_params()
    crowded = dataclasses.replace(
        p,
        beta=0.5,
        alpha=3.0,
        gamma=(0.3, 0.2, 0.4, 0.5),
        obstacles=np.array([[36.0, 4.0, 1.5], [42.0, 22.0, 2.0], [27.0, 20.0, 1.0]]),
        headings=np.linspace(-0.5, 0.5, 12).reshape(6, 2),
    )
    bounded = dataclasses.replace(crowded, phi_max=1.2)
    return {"table1": p, "crowded": crowded, "bounded_steering": bounded}


def fd_gradient(state, p, h=1e-5):
    """Fourth-order central differences of L, trailer centres independent (model.md §4)."""
    s = np.array(state)
    bodies = body_positions(s, p)
    theta = s[:, [TH1, TH2]].copy()
    vel = s[:, [V, W1, W2]].copy()
    n = s.shape[0]
    f = np.zeros((n, 4))
    dL_dth = np.zeros((n, 2))
    dL_dvel = np.zeros((n, 3))

    def d(arr, idx):
        x0 = arr[idx]
        vals = []
        for k in (-2, -1, 1, 2):
            arr[idx] = x0 + k * h
            vals.append(lyapunov_coords(bodies, theta, vel, p))
        arr[idx] = x0
        return (vals[0] - 8 * vals[1] + 8 * vals[2] - vals[3]) / (12 * h)

    for i in range(n):
        for m in range(2):
            for c in range(2):
                f[i, 2 * m + c] = d(bodies, (i, m, c))
        for c in range(2):
            dL_dth[i, c] = d(theta, (i, c))
        for c in range(3):
            dL_dvel[i, c] = d(vel, (i, c))
    return f, dL_dth, dL_dvel


@pytest.mark.parametrize("which", ["table1", "crowded", "bounded_steering"])
def test_f_and_g_match_central_differences(arrowhead, which):
    p = param_sets(arrowhead)[which]
    rng = np.random.default_rng(7)
    for _ in range(3):
        s = random_feasible_state(p, rng, spread=1.5)
        f, g = kernel.gradient(s, *p.packed())
        f_fd, th_fd, vel_fd = fd_gradient(s, p)
        # rounding noise of the differences is about 1e-16 |L| / h
        atol = max(1e-8, 1e-10 * abs(lyapunov(s, p)))
        np.testing.assert_allclose(f, f_fd, rtol=1e-6, atol=atol)
        np.testing.assert_allclose(g[:, :2], th_fd, rtol=1e-6, atol=atol)
        np.testing.assert_allclose(g[:, 2:] * s[:, [V, W1, W2]], vel_fd, rtol=1e-6, atol=atol)


def test_barrier_terms_are_exercised(arrowhead):
    """The crowded set must make the robot-robot and obstacle terms visible in f, or the FD test
    above could pass with them missing."""
    p = param_sets(arrowhead)["crowded"]
    s = random_feasible_state(p, np.random.default_rng(7), spread=1.5)
    f_all, _ = kernel.gradient(s, *p.packed())
    f_nobeta, _ = kernel.gradient(s, *dataclasses.replace(p, beta=1e-300).packed())
    f_noalpha, _ = kernel.gradient(s, *dataclasses.replace(p, alpha=1e-300).packed())
    assert np.abs(f_all - f_nobeta).max() > 1e-3
    assert np.abs(f_all - f_noalpha).max() > 1e-3


@pytest.mark.parametrize("which", ["table1", "crowded", "bounded_steering"])
def test_lyapunov_identity_along_closed_loop(arrowhead, which):
    """dL/dt by central difference along s' equals -sum(d1 v^2 + d2 w1^2 + d3 w2^2)."""
    p = param_sets(arrowhead)[which]
    pk = p.packed()
    rng = np.random.default_rng(11)
    moving = np.ones(p.n, dtype=np.bool_)
    for _ in range(4):
        s = random_feasible_state(p, rng, spread=1.5)
        sdot = kernel.derivative(s, *pk, moving)
        eps = 1e-4 / max(1.0, np.abs(sdot).max())
        Ls = [lyapunov(s + k * eps * sdot, p) for k in (-2, -1, 1, 2)]
        numeric = (Ls[0] - 8 * Ls[1] + 8 * Ls[2] - Ls[3]) / (12 * eps)  # fourth-order central
        d1, d2, d3 = p.delta
        theory = -np.sum(d1 * s[:, V] ** 2 + d2 * s[:, W1] ** 2 + d3 * s[:, W2] ** 2)
        assert numeric == pytest.approx(theory, rel=1e-6)


def test_compiled_and_reference_lyapunov_agree(arrowhead):
    p = param_sets(arrowhead)["crowded"]
    rng = np.random.default_rng(3)
    for _ in range(5):
        s = random_feasible_state(p, rng)
        assert kernel.lyapunov(s, *p.packed()) == pytest.approx(lyapunov(s, p), rel=1e-12)


def test_arrowhead_start_value(arrowhead):
    s0 = arrowhead.start_state()
    p = arrowhead.flock_params()
    assert lyapunov(s0, p) == pytest.approx(2579.09, abs=0.01)
    assert kernel.lyapunov(s0, *p.packed()) == pytest.approx(2579.09, abs=0.01)


def test_unbounded_steering_is_explicit(arrowhead):
    """phi_max = pi/2: the omega1 constraint is absent (g_i4 = 1), not a huge finite bound."""
    p = arrowhead.flock_params()
    assert p.phi_max == math.pi / 2
    assert math.isinf(p.omega1_max)
    s = arrowhead.start_state()
    s[:, W1] = 50.0  # any angular rate is allowed
    _, g = kernel.gradient(s, *p.packed())
    assert np.all(g[:, 3] == 1.0)
    bounded = dataclasses.replace(p, phi_max=1.2)
    assert bounded.omega1_max == pytest.approx(p.v_max * math.tan(1.2) / p.L1)
    _, gb = kernel.gradient(arrowhead.start_state(), *bounded.packed())
    assert np.all(gb[:, 3] > 1.0)
