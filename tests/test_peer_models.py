"""The peer models' conformance, generated from the registry (agents/peer_models.py): every
registered model gets the same tests by being registered. Its distributed run is the in-process
run bit for bit, and its traits are the ones the world reads; its in-process fast path is the
agents' run bit for bit (where its `fast_path` trait says it is covered) in tests/test_fastpath.py,
whose models are `fastpath.MODELS`, taken from the registry (without delay and under constant
delays, ideal and imperfect robots). Plus `extrapolate`'s own unit test: a peer dead-reckoned
exactly."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import Launch, load_run

from trailerflock import scenario as S
from trailerflock.agents import peer_models
from trailerflock.agents.peer_models import REGISTRY, make_peer_model
from trailerflock.agents.stepping import Stepper
from trailerflock.experiment import inprocess
from trailerflock.world import rules

MODELS = sorted(REGISTRY)
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("model", MODELS)
def test_distributed_is_inprocess_bitwise(tmp_path, arrowhead, model):
    """One short run over Zenoh (an OS process per robot) per model, 0.2 s delay on every link."""
    sc = arrowhead.with_overrides(peer_model=model, delay=0.2, t_max=2.0)
    path = tmp_path / "scenario.toml"
    path.write_text(S.to_toml(sc))
    run = Launch([str(path), "--no-record"], tmp_path / "out")
    _, _, err = run.wait(timeout=600)
    assert not run.leftovers()
    arrays, summary = load_run(tmp_path / "out")
    assert summary["outcome"] == "t_max", err
    ref = inprocess.run(sc, fast=False, shortcut=False)
    for key in ("state", "sigma", "peer_age", "lyapunov", "power"):
        assert arrays[key].tobytes() == ref.arrays[key].tobytes(), key


@pytest.mark.parametrize("model", MODELS)
def test_the_world_reads_the_traits(model):
    m = REGISTRY[model]
    current, stale = np.zeros(3, np.int64), np.array([0, 1, 0])
    assert rules.views_exact(model, current) is m.exact_when_current
    assert not rules.views_exact(model, stale)
    assert m.peers in (peer_models.CLOSED_LOOP, peer_models.HELD, peer_models.DEAD_RECKONED)
    assert m.closed_loop == (m.peers == peer_models.CLOSED_LOOP)
    assert REGISTRY[model] is peer_models.get(model)


def test_codes_are_unique_and_names_known():
    assert len({m.code for m in REGISTRY.values()}) == len(REGISTRY)
    assert peer_models.PEER_MODELS == tuple(REGISTRY) == S.PEER_MODELS
    with pytest.raises(ValueError, match="unknown peer model 'telepathy'"):
        peer_models.get("telepathy")
    with pytest.raises(ValueError, match="registered already"):
        peer_models.register(REGISTRY["hold"])


def test_no_model_name_is_tested_outside_the_registry():
    """Modules ask the registry's traits: no `peer_model == "hold"`-like test elsewhere."""
    names = "|".join(REGISTRY)
    test = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["'](?:{names})["']""")
    found = []
    for folder in ("agents", "world", "experiment", "scenario", "api", "recorder", "protocol"):
        for path in (ROOT / folder).rglob("*.py"):
            for no, line in enumerate(path.read_text().splitlines(), 1):
                if test.search(line.split("#")[0]):
                    found.append(f"{path.relative_to(ROOT)}:{no}: {line.strip()}")
    assert not found, found


def _coasted(row: np.ndarray, hl: float, dt: float, steps: int) -> np.ndarray:
    """The kinematics with zero accelerations (model.md §2: x' = v cos th1 - L1/2 w1 sin th1,
    y' = v sin th1 + L1/2 w1 cos th1, th1' = w1, th2' = w2), classical RK4, in Python floats."""
    r = [float(x) for x in row]

    def f(x):
        c1, s1 = math.cos(x[2]), math.sin(x[2])
        return [x[4] * c1 - hl * x[5] * s1, x[4] * s1 + hl * x[5] * c1, x[5], x[6], 0.0, 0.0, 0.0]

    for _ in range(steps):
        k1 = f(r)
        k2 = f([a + 0.5 * dt * b for a, b in zip(r, k1, strict=True)])
        k3 = f([a + 0.5 * dt * b for a, b in zip(r, k2, strict=True)])
        k4 = f([a + dt * b for a, b in zip(r, k3, strict=True)])
        r = [a + dt / 6.0 * (p + 2.0 * q + 2.0 * u + w)
             for a, p, q, u, w in zip(r, k1, k2, k3, k4, strict=True)]  # fmt: skip
    return np.array(r)


def test_extrapolate_dead_reckons_a_peer_exactly(arrowhead):
    """A peer row 3 ticks old, turning at constant v, omega1, omega2: after the agent's period
    it is that row advanced 3 + 1 periods by the zero-acceleration kinematics, bit for bit (its
    velocities unchanged); a current peer row is advanced one period; the own robot is LbCS's."""
    sc, me, tick = arrowhead, 0, 10
    st = Stepper(sc.flock_params(), sc.dt, sc.substeps)
    view = sc.start_state().copy()
    view[2, 4:7] = (0.8, 0.05, -0.02)
    used = np.full(sc.n, tick)
    used[2] = tick - 3
    step = make_peer_model("extrapolate", st, me).advance(view, used, tick)
    hl = float(st.packed[0][0])  # the model's L1/2
    for j, periods in ((2, 4), (1, 1), (5, 1)):
        want = _coasted(view[j], hl, sc.dt, periods * sc.substeps)
        assert step.state[j].tobytes() == want.tobytes(), j
        assert np.array_equal(step.state[j, 4:7], view[j, 4:7])
    assert np.array_equal(step.sigma[1:], np.zeros((sc.n - 1, 3)))
    seen = st.coasted(view, me, tick - used)  # its own sigma: LbCS's at the peers as it sees them
    assert seen[2].tobytes() == _coasted(view[2], hl, sc.dt, 3 * sc.substeps).tobytes()
    assert np.array_equal(step.sigma[me], st.sigma(seen)[me])
    assert not np.array_equal(step.state[me], view[me])


def test_extrapolate_under_a_sampled_law_coasts_the_same_peers(arrowhead):
    """An agent under a sampled-data law (its Python path, step by step) dead-reckons its peers
    exactly as the compiled routine does: each peer row advanced over its age and then over the
    period at zero accelerations, while its own robot follows its law."""
    from trailerflock.agents.laws.apf import LeaderFollowerAPF

    sc, me, tick = arrowhead, 1, 10
    p = sc.flock_params()
    laws = [None] * sc.n
    laws[me] = (LeaderFollowerAPF(), "LeaderFollowerAPF")
    st = Stepper(p, sc.dt, sc.substeps, laws=laws, ids=tuple(sc.ids))
    view = sc.start_state().copy()
    view[3, 4:7] = (0.7, -0.04, 0.03)
    used = np.full(sc.n, tick)
    used[3] = tick - 2
    step = make_peer_model("extrapolate", st, me).advance(view, used, tick)
    hl = float(st.packed[0][0])
    for j, periods in ((3, 3), (0, 1), (4, 1)):
        want = _coasted(view[j], hl, sc.dt, periods * sc.substeps)
        assert step.state[j].tobytes() == want.tobytes(), j
    lbcs = make_peer_model("extrapolate", Stepper(p, sc.dt, sc.substeps), me)
    assert not np.array_equal(step.state[me], lbcs.advance(view, used, tick).state[me])
