"""The `compensate` peer model: equal to `predict` without delay, exact when the peers follow the
model, deterministic, and the same in-process and distributed."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Launch, load_run

from trailerflock import scenario as S
from trailerflock.agents.delay import PeerBuffer
from trailerflock.agents.peer_models import make_peer_model
from trailerflock.agents.stepping import Stepper
from trailerflock.experiment import inprocess


def drive(sc: S.Scenario, ticks: int, models: list | None = None):
    """The agents' loop of the in-process run, step by step: yields (k, true state at k, the
    views (n, n, 7), the ticks of their rows (n, n), the peer models)."""
    n = sc.n
    stepper = Stepper(sc.flock_params(), sc.dt, sc.substeps)
    comm = sc.comm_model()
    state = sc.start_state()
    buffers = [PeerBuffer(i, comm, state) for i in range(n)]
    models = models or [make_peer_model(sc.comm.peer_model, stepper, i) for i in range(n)]
    for k in range(ticks):
        seen = [buffers[i].view(k, state[i]) for i in range(n)]
        views = np.array([v for v, _ in seen])
        used = np.array([u for _, u in seen])
        yield k, state, views, used, models
        new = np.array([models[i].advance(views[i], used[i], k).state[i] for i in range(n)])
        for i in range(n):
            for j in range(n):
                if i != j:
                    buffers[i].receive(j, k + 1, new[j])
        state = new


def test_without_delay_compensate_is_predict_bitwise(arrowhead):
    sc = arrowhead.with_overrides(t_max=5.0)
    a = inprocess.run(sc.with_overrides(peer_model="compensate")).arrays
    b = inprocess.run(sc).arrays
    for key in ("state", "sigma", "lyapunov"):
        assert np.array_equal(a[key], b[key]), key


def test_fresh_view_takes_the_predict_step(arrowhead):
    st = Stepper(arrowhead.flock_params(), arrowhead.dt, arrowhead.substeps)
    s = arrowhead.start_state()
    used = np.full(arrowhead.n, 7)
    got = make_peer_model("compensate", st, 2).advance(s, used, 7)
    want = st.flock(s)
    assert np.array_equal(got.state, want.state) and np.array_equal(got.sigma, want.sigma)


def one_late_receiver(sc: S.Scenario, delay: float, model: str) -> S.Scenario:
    """Every message to A1 arrives `delay` s late; every other link is ideal."""
    d = S.to_dict(sc)
    d["comm"]["peer_model"] = model
    d["comm"]["links"] = [{"from": r, "to": "A1", "delay": delay} for r in sc.ids[1:]]
    return S.from_dict(d)


def test_estimate_is_exact_when_the_peers_follow_the_model(arrowhead):
    """A1 hears everything 4 ticks late; every other agent hears the true flock at once, so its
    motion is the closed loop of the true flock: A1's forwarded rows must be the true ones."""
    sc = one_late_receiver(arrowhead, 0.4, "compensate")
    worst, before = 0.0, None
    for k, state, _, used, models in drive(sc, 31):
        if before is not None:  # A1's flock as its advance at k - 1 brought it forward
            worst = max(worst, float(np.abs(models[0].known[k - 1] - before).max()))
        assert used[0, 1:].max() == max(k - 4, 0)
        before = state
    assert worst < 1e-12
    stale = 0.0  # what `predict` would use instead: the rows 4 ticks old
    for _, state, views, _, _ in drive(one_late_receiver(arrowhead, 0.4, "predict"), 30):
        stale = max(stale, float(np.abs(views[0] - state).max()))
    assert stale > 1e-4


def test_with_delay_jitter_and_loss_every_agent_replays_the_ideal_flock(arrowhead):
    """Deterministic for a seed; and since every agent's plant is the model, each agent's
    forwarded flock is the true one, so the run is the ideal (no delay) run bit for bit,
    whatever the links. `predict` on the same links is not."""
    ideal = inprocess.run(arrowhead.with_overrides(t_max=10.0)).arrays["state"]
    sc = arrowhead.with_overrides(
        peer_model="compensate", t_max=10.0, delay=0.3, jitter=0.2, drop=0.1, seed=3
    )
    a = inprocess.run(sc).arrays["state"]
    assert np.array_equal(a, inprocess.run(sc).arrays["state"])
    assert np.array_equal(a, ideal)
    stale = inprocess.run(sc.with_overrides(peer_model="predict")).arrays["state"]
    assert not np.array_equal(stale, ideal)


@pytest.mark.parametrize("model", ["compensate", "inflate"])
def test_compensate_distributed_equals_inprocess_bitwise(tmp_path, arrowhead, model):
    """Delay, jitter, drops, bursts and a range limit at once, over Zenoh and in-process."""
    d = S.to_dict(arrowhead.with_overrides(t_max=6.0))
    d["comm"].update(
        peer_model=model, delay=0.2, jitter=0.1, drop=0.05, seed=2,
        burst={"to_bad": 0.1, "to_good": 0.4}, range=12.0,
    )  # fmt: skip
    sc = S.from_dict(d)
    path = tmp_path / "scenario.toml"
    path.write_text(S.to_toml(sc))
    run = Launch([str(path), "--no-record"], tmp_path / "out")
    rc, _, err = run.wait(timeout=600)
    arrays, summary = load_run(tmp_path / "out")
    assert summary["outcome"] == "t_max", err
    ref = inprocess.run(sc)
    assert np.array_equal(arrays["state"], ref.arrays["state"])
    assert np.array_equal(arrays["peer_age"], ref.arrays["peer_age"])
    assert summary["burst_loss"] == ref.summary["burst_loss"]
