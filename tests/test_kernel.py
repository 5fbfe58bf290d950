"""The compiled kernel's own-row evaluation (the `hold` model) against its full evaluation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import random_feasible_state

from trailerflock.agents import kernel


def crowded(p):
    """Strong barriers and obstacles among the robots, so every term moves the result."""
    return dataclasses.replace(
        p,
        beta=0.5,
        alpha=3.0,
        gamma=(0.3, 0.2, 0.4, 0.5),
        obstacles=np.array([[36.0, 4.0, 1.5], [42.0, 22.0, 2.0], [27.0, 20.0, 1.0]]),
        headings=np.linspace(-0.5, 0.5, 2 * p.n).reshape(p.n, 2),
    )


def one_hot(n: int, i: int) -> np.ndarray:
    return np.eye(n, dtype=np.bool_)[i]


@pytest.mark.parametrize("which", ["table1", "crowded"])
def test_own_row_derivative_is_the_full_row_bit_for_bit(arrowhead, which):
    p = arrowhead.flock_params()
    p = crowded(p) if which == "crowded" else p
    pk = p.packed()
    rng = np.random.default_rng(5)
    for _ in range(20):
        s = random_feasible_state(p, rng, spread=1.5)
        full = kernel.derivative(s, *pk, np.ones(p.n, dtype=np.bool_))
        for i in range(p.n):
            own = kernel.derivative(s, *pk, one_hot(p.n, i))
            forced = kernel.derivative(s, *pk, one_hot(p.n, i), own_row=False)
            assert own.tobytes() == forced.tobytes()
            assert own[i].tobytes() == full[i].tobytes()
            assert not np.delete(own, i, axis=0).any()


def test_own_row_rk4_evaluates_only_that_row(arrowhead):
    """Under one mover sigma at s0 is only its row (the rest NaN): the full flock is not
    evaluated; the forced full evaluation gives the same state and row."""
    p = arrowhead.flock_params()
    pk = p.packed()
    s = arrowhead.start_state()
    for i in range(p.n):
        st, sg, bad, _ = kernel.rk4(s, *pk, one_hot(p.n, i), 0.02, 5, True)
        st_f, sg_f, bad_f, _ = kernel.rk4(s, *pk, one_hot(p.n, i), 0.02, 5, True, own_row=False)
        assert st.tobytes() == st_f.tobytes() and bad == bad_f == -1
        assert sg[i].tobytes() == sg_f[i].tobytes()
        assert np.isnan(np.delete(sg, i, axis=0)).all()
        assert np.isfinite(sg_f).all()


def test_own_row_domain_check_matches_the_full_check(arrowhead):
    """Fast robots near each other and near obstacles: the first step outside the domain of L
    and the state after it agree, whether the contact is the mover's or among frozen peers."""
    p = crowded(arrowhead.flock_params())
    pk = p.packed()
    rng = np.random.default_rng(9)
    seen_bad = 0
    for _ in range(40):
        s = random_feasible_state(p, rng, spread=2.5)
        s[:, 4] *= 1.1  # push the speeds toward the constraint
        for i in range(p.n):
            a = kernel.rk4(s, *pk, one_hot(p.n, i), 0.05, 20, True)
            b = kernel.rk4(s, *pk, one_hot(p.n, i), 0.05, 20, True, own_row=False)
            assert a[2] == b[2]
            assert a[0].tobytes() == b[0].tobytes() and a[3].tobytes() == b[3].tobytes()
            seen_bad += a[2] >= 0
    assert seen_bad > 0  # the check was exercised
    # two frozen peers overlapping: the mover's step is outside the domain from step 0
    s = random_feasible_state(p, rng)
    s[2, :2] = s[1, :2]
    for mode in (True, False):
        assert kernel.rk4(s, *pk, one_hot(p.n, 0), 0.02, 5, True, own_row=mode)[2] == 0


def test_hold_run_own_row_equals_full_evaluation(arrowhead):
    """A 200-tick hold run (every robot from the flock of the last tick): each robot's step by
    the own-row path is bitwise the forced full evaluation's."""
    p = arrowhead.flock_params()
    pk = p.packed()
    s = arrowhead.start_state()
    for _ in range(200):
        new = s.copy()
        for i in range(p.n):
            st, sg, _, _ = kernel.rk4(s, *pk, one_hot(p.n, i), arrowhead.dt, arrowhead.substeps,
                                      True)
            st_f, sg_f, _, _ = kernel.rk4(s, *pk, one_hot(p.n, i), arrowhead.dt,
                                          arrowhead.substeps, True, own_row=False)
            assert st.tobytes() == st_f.tobytes() and sg[i].tobytes() == sg_f[i].tobytes()
            new[i] = st[i]
        s = new
    assert np.abs(s - arrowhead.start_state()).max() > 1.0  # the flock moved


def test_bad_buffers_are_refused(arrowhead):
    pk = arrowhead.flock_params().packed()
    s = arrowhead.start_state()
    with pytest.raises(ValueError):
        kernel._kernel.sigma(s, pk[0][:5], *pk[1:], np.empty((s.shape[0], 3)))
    with pytest.raises(ValueError):
        kernel._kernel.sigma(s, *pk, np.empty((s.shape[0], 2)))


def test_other_layouts_are_converted(arrowhead):
    """Lists, Fortran order and int flags go through the conversion path to the same bits."""
    pk = arrowhead.flock_params().packed()
    s = arrowhead.start_state()
    ref = kernel.rk4(s, *pk, np.ones(s.shape[0], dtype=np.bool_), 0.02, 5, True)[0]
    for state, moving in ((s.tolist(), [1] * s.shape[0]), (np.asfortranarray(s), None)):
        moving = np.ones(s.shape[0], dtype=np.bool_) if moving is None else moving
        assert kernel.rk4(state, *pk, moving, 0.02, 5, True)[0].tobytes() == ref.tobytes()
    assert kernel.sigma(s[:, :7:1].copy(order="F"), *pk).tobytes() == kernel.sigma(s, *pk).tobytes()


def rk4_by_stages(s, pk, moving, dt, steps):
    """RK4 as separate derivative calls (fresh scratch each), with rk4's operand order."""
    half, sixth = 0.5 * dt, dt / 6.0
    states = []
    for _ in range(steps):
        k1 = kernel.derivative(s, *pk, moving)
        k2 = kernel.derivative(s + half * k1, *pk, moving)
        k3 = kernel.derivative(s + half * k2, *pk, moving)
        k4 = kernel.derivative(s + dt * k3, *pk, moving)
        s = s + sixth * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        states.append(s)
    return states


@pytest.mark.parametrize("which", ["table1", "crowded"])
def test_rk4_is_its_stages_bit_for_bit(arrowhead, which):
    """One rk4 call reuses cos/sin across its stages (frozen rows, the checked state) and
    terms within an evaluation: its state, sigma at s0 and first bad step are those of
    independent evaluations."""
    p = arrowhead.flock_params()
    p = crowded(p) if which == "crowded" else p
    pk = p.packed()
    rng = np.random.default_rng(11)
    for trial in range(6):
        s = random_feasible_state(p, rng, spread=1.5)
        if trial % 2:  # omega1 = 0: the first stage moves theta2 but leaves theta1's bits
            s[::2, 5] = 0.0
        for moving in [np.ones(p.n, dtype=np.bool_)] + [one_hot(p.n, i) for i in (0, 4)]:
            st, sg, bad, s_bad = kernel.rk4(s, *pk, moving, 0.05, 8, True)
            states = rk4_by_stages(s, pk, moving, 0.05, 8)
            assert st.tobytes() == states[-1].tobytes()
            sg_ref = kernel.sigma(s, *pk)
            rows = moving if moving.sum() == 1 else slice(None)
            assert sg[rows].tobytes() == sg_ref[rows].tobytes()
            ok = [kernel.feasible(x, pk[0], pk[3]) for x in states]
            first = ok.index(False) if False in ok else -1
            assert bad == first
            if bad >= 0:
                assert s_bad.tobytes() == states[bad].tobytes()
