"""The batched flocks (experiment/batch.py, `kernel.batch_views` / `batch_step`) are the agents bit
for bit: for K envs with their own comm seeds, every agent's view equals
`AgentFlock.announce`'s, and every new row (state, sigma, peer_age, plant) and the world's
numbers of it (Lockstep's L, clearances and P) equal the agents' path with the same actions,
under every covered peer model, over delayed, jittered, dropped, bursty and ranged links with
robots that do not move as the model."""

from __future__ import annotations

import math

import numpy as np
import pytest

import trailerflock as tf
from trailerflock.agents import _kernel
from trailerflock.agents.controllers import ControllerSpec
from trailerflock.agents.stepping import Action
from trailerflock.experiment.batch import MODELS, BatchFlock, uncovered
from trailerflock.experiment.inprocess import AgentFlock
from trailerflock.world.assembler import start_row
from trailerflock.world.lockstep import Lockstep

SEEDS = (1, 2, 3)
TICKS = 150


def scenario(seed: int, model: str, t_max: float = 30.0, **comm) -> tf.Scenario:
    """The arrowhead over lossy links: delay 0.2 s, jitter, drop 0.1, a burst on every link,
    two ranged links; the `mild` plant."""
    base = tf.load("arrowhead")
    ids = base.ids
    settings = dict(
        delay=0.2, jitter=0.1, drop=0.1, seed=seed, peer_model=model,
        burst={"to_bad": 0.05, "to_good": 0.3},
        links=[{"from": ids[1], "to": ids[0], "range": 9.0, "range_exponent": 2.0},
               {"from": ids[2], "to": ids[3], "range": 8.0}],
    )  # fmt: skip
    settings.update(comm)
    return base.with_comm(**settings).with_plant_file("mild").with_time(t_max=t_max)


class Oracle:
    """One env on the agents' path: AgentFlock with the world's Lockstep."""

    def __init__(self, sc: tf.Scenario, laws: dict[str, str] | None = None):
        self.flock = AgentFlock(sc)
        self.book = Lockstep(sc, laws=laws)
        self.row = start_row(sc)
        self.book.take(self.row)

    def step(self, views, actions: np.ndarray, add: np.ndarray):
        acts = [None if np.isnan(a[0]) else Action(i, a.copy(), bool(p))
                for i, (a, p) in enumerate(zip(actions, add, strict=True))]  # fmt: skip
        self.row = self.flock.answer(views, acts)
        return self.book.take(self.row)


def _actions(rng: np.random.Generator, K: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot 1 a residual, robot 3 now and then a held sigma (the law's otherwise, NaN), the
    others their law."""
    acts = np.full((K, n, 3), np.nan)
    add = np.zeros((K, n), bool)
    acts[:, 1] = rng.normal(scale=0.02, size=(K, 3))
    add[:, 1] = True
    held = rng.random(K) < 0.2
    acts[held, 3] = rng.normal(scale=0.05, size=(int(held.sum()), 3))
    return acts, add


def _same(a, b) -> bool:
    return np.asarray(a, np.float64).tobytes() == np.asarray(b, np.float64).tobytes()


def check_tick(bf: BatchFlock, oracles: list[Oracle], k: int, rng) -> None:
    """One tick of the batch against every env's agents."""
    V, U = bf.views()
    acts, add = _actions(rng, bf.K, bf.n)
    out = bf.step(acts, add)
    for e, orc in enumerate(oracles):
        views = orc.flock.announce(orc.row)
        for i, v in enumerate(views):
            assert v.tick == k
            assert _same(v.view, V[e, i]), (k, e, i)
            assert np.array_equal(v.used, U[e, i]), (k, e, i, v.used, U[e, i])
        ending = orc.step(views, acts[e], add[e])
        r, log = orc.row, orc.book.log
        assert _same(r.state, out.state[e]) and _same(r.sigma, out.sigma[e]), (k, e)
        assert np.array_equal(r.peer_age, out.peer_age[e]), (k, e)
        assert (r.plant is None) == (out.plant is None), (k, e)
        assert r.plant is None or _same(r.plant, out.plant[e]), (k, e)
        assert _same(log.lyapunov[-1], out.lyapunov[e]), (k, e)
        assert _same(orc.book.clearances(r.state), out.clearance[e]), (k, e)
        assert _same(log.clearance[-1], out.clearance[e, [0, 4]]), (k, e)
        assert _same(log.power[-1], out.power[e]), (k, e)
        assert ending is None or out.stop[e], (k, e, ending)  # every ending is flagged
        row = bf.row(e)
        assert row.tick == r.tick and _same(row.state, r.state) and row.t == r.t
        assert [v.as_dict() for v in row.reports] == [v.as_dict() for v in r.reports]


@pytest.mark.parametrize("model", MODELS)
def test_batch_is_the_agents_bit_for_bit(model):
    scs = [scenario(s, model) for s in SEEDS]
    bf = BatchFlock(scs)
    oracles = [Oracle(sc) for sc in scs]
    rng = np.random.default_rng(7)
    for k in range(TICKS):
        check_tick(bf, oracles, k, rng)
    assert (bf.tick == TICKS).all()
    # the links did lose messages: stale rows were used, and some of them by range
    ages = np.array([a for o in oracles for a in o.book.log.peer_age])
    assert ages.max() >= 3
    assert sum(a.buffer.range_lost for o in oracles for a in o.flock.agents) > 0


@pytest.mark.parametrize("plant", ["ideal", "lengths", "residual"])
def test_other_plants(plant):
    """The ideal plant (P is 0 where every view is current: Lockstep.exact; measured with a
    robot told to the world as under a residual law) and true lengths that differ from the
    model's (clearances in the true geometry, P with the true L1/2)."""
    base = tf.load("arrowhead")
    if plant == "lengths":
        base = base.with_plant(L1_error=0.05, L2_error=-0.04, lag=0.05, alternate=["L1_error"])
    scs = [base.with_comm(drop=0.3, seed=s, peer_model="predict").with_time(t_max=10)
           for s in SEEDS]  # fmt: skip
    laws = {"A2": "residual"} if plant == "residual" else None
    bf = BatchFlock(scs, laws)
    oracles = [Oracle(sc, laws) for sc in scs]
    rng = np.random.default_rng(11)
    for k in range(60):
        check_tick(bf, oracles, k, rng)
    powers = np.array([p for o in oracles for p in o.book.log.power])
    assert (powers == 0).any() == (plant == "ideal")


@pytest.mark.parametrize("model", ["compensate", "inflate"])
def test_forwarding_past_the_horizon(model):
    """A peer never heard from (out of range from the start): its row grows older than
    Compensate's horizon (300 ticks), whose bookkeeping then stops revisiting it."""
    sc = scenario(4, model, t_max=40.0, burst=None,
                  links=[{"from": "A2", "to": "A1", "range": 1e-3}])  # fmt: skip
    bf, orc = BatchFlock([sc]), Oracle(sc)
    for k in range(320):
        V, _ = bf.views()
        out = bf.step()
        views = orc.flock.announce(orc.row)
        assert all(_same(v.view, V[0, i]) for i, v in enumerate(views)), k
        orc.step(views, np.full((bf.n, 3), np.nan), np.zeros(bf.n, bool))
        assert _same(orc.row.state, out.state[0]) and _same(orc.row.sigma, out.sigma[0]), k
        assert _same(orc.book.log.power[-1], out.power[0]), k
    assert out.peer_age[0, 0] > 300


def test_reset_mid_run_reproduces():
    scs = [scenario(s, "predict") for s in SEEDS]
    bf = BatchFlock(scs)
    rng = np.random.default_rng(3)
    first = []
    first_views = bf.views()[0][1]
    for _ in range(40):
        bf.views()
        acts, add = _actions(rng, bf.K, bf.n)
        first.append((acts, add, bf.step(acts, add).state[1].copy()))
    views = bf.views()
    bf.reset(1)  # between views() and step(): env 1 is viewed again, the others are not
    with pytest.raises(RuntimeError, match="reset"):
        bf.row(1)
    assert bf.tick.tolist() == [40, 0, 40]
    again = bf.views()
    assert _same(again[0][[0, 2]], views[0][[0, 2]]) and _same(again[0][1], first_views)
    for acts, add, state in first:
        assert _same(bf.step(acts, add).state[1], state)
        bf.views()
    # a new scenario of the same shape: env 1 is that scenario's agents
    other = scenario(9, "predict")
    bf.reset(1, other)
    orc = Oracle(other)
    oracles = [orc]
    for k in range(30):
        V, U = bf.views()
        acts, add = _actions(rng, bf.K, bf.n)
        out = bf.step(acts, add)
        views = orc.flock.announce(orc.row)
        assert all(_same(v.view, V[1, i]) for i, v in enumerate(views)), k
        oracles[0].step(views, acts[1], add[1])
        assert _same(orc.row.state, out.state[1]), k
    with pytest.raises(ValueError, match="shape"):
        bf.reset(0, scenario(1, "hold"))


@pytest.mark.parametrize("model", ["predict", "compensate"])
def test_threads_give_the_same_bits(model):
    scs = [scenario(s, model) for s in (1, 2, 3, 4, 5)]
    one, two = BatchFlock(scs), BatchFlock(scs, threads=2)
    rng = np.random.default_rng(2)
    for _ in range(40):
        acts, add = _actions(rng, one.K, one.n)
        assert all(_same(a, b) for a, b in zip(one.views(), two.views(), strict=True))
        a, b = one.step(acts, add), two.step(acts, add)
        for key in ("state", "sigma", "plant", "bad_step", "lyapunov", "clearance", "power"):
            assert _same(getattr(a, key), getattr(b, key)), key
        assert np.array_equal(a.peer_age, b.peer_age) and np.array_equal(a.stop, b.stop)


def test_envs_not_live_wait():
    """`live`: the envs it leaves out keep their tick and state (and their links and plants
    their draws), and then go on as if they had not waited."""
    scs = [scenario(s, "compensate") for s in SEEDS]
    bf, ref = BatchFlock(scs), BatchFlock(scs)
    rng = np.random.default_rng(4)
    for k in range(30):
        acts, add = _actions(rng, bf.K, bf.n)
        bf.views()
        wait = k % 3 == 1
        out = bf.step(acts, add, live=np.array([True, not wait, True]))
        if wait:
            assert np.isnan(out.state[1]).all() and not out.stop[1]
            with pytest.raises(RuntimeError, match="live"):
                bf.row(1)
            bf.views()
            out = bf.step(acts, add, live=np.array([False, True, False]))
            assert bf.tick.tolist() == [k + 1] * 3
        ref.views()
        assert _same(ref.step(acts, add).state[1], out.state[1]), k


def test_uncovered_names_what_the_batch_cannot_run():
    sc = scenario(1, "predict")
    assert uncovered(sc) is None
    assert "pose noise" in uncovered(sc.with_plant(pose_noise=0.01))
    apf = sc.with_controllers({"A2": ControllerSpec("apf")})
    assert "LbCS" in uncovered(apf)
    with pytest.raises(ValueError, match="pose noise"):
        BatchFlock([sc, sc.with_plant(pose_noise=0.01)])


@pytest.mark.parametrize(
    "model, robot, held, outcome",
    [("predict", 1, (1.0, 0.8, 0.0), "constraint"), ("hold", 3, (0.3, 0.0, 0.0), "prediction")],
)
def test_an_ending_stops_its_env(model, robot, held, outcome):
    """A held sigma that drives a robot out of the domain of L (a constraint; into a peer's
    predicted row): `stop` is set at every row the world ends the run at, and the world's
    Lockstep fed the batch's rows (`row(e)`, its agents' reports) ends as on the agents' path."""
    scs = [scenario(s, model) for s in SEEDS]
    bf = BatchFlock(scs)
    oracles = [Oracle(sc) for sc in scs]
    books = [Lockstep(sc) for sc in scs]
    for sc, book in zip(scs, books, strict=True):
        book.take(start_row(sc))
    ended = set()
    for k in range(60):
        bf.views()
        acts = np.full((bf.K, bf.n, 3), np.nan)
        acts[:, robot] = held
        add = np.zeros((bf.K, bf.n), bool)
        out = bf.step(acts, add)
        for e, orc in enumerate(oracles):
            ending = orc.step(orc.flock.announce(orc.row), acts[e], add[e])
            assert _same(orc.row.state, out.state[e]), (k, e)
            assert books[e].take(bf.row(e)) == ending, (k, e)
            if ending is not None:
                assert out.stop[e] and ending.outcome == outcome, (k, e, ending)
                ended.add(e)
        if ended:
            break
    assert ended


def test_stop_at_the_last_tick():
    bf = BatchFlock([scenario(1, "hold", t_max=0.5)])
    for _ in range(5):
        bf.views()
        out = bf.step(None, None)
    assert out.stop[0] and bf.tick[0] == 5


def test_hypot_is_math_hypot():
    rng = np.random.default_rng(0)
    scale = rng.choice([1e-310, 1e-3, 1.0, 30.0, 1e300], size=(20000, 1))
    for x, y in (rng.normal(size=(20000, 2)) * scale).tolist():
        assert _kernel.hypot(x, y) == math.hypot(x, y)


def test_envs_with_different_numbers_of_discs():
    """A generated family's fields differ in their number of discs: each env keeps its own."""
    scs = [tf.generate_one("discs", 0, i, robots=6, t_max=20.0)
           .with_comm(delay=0.2, drop=0.1, seed=i, peer_model="hold").with_plant_file("mild")
           for i in (0, 4, 5)]  # fmt: skip
    counts = [len(sc.obstacles) for sc in scs]
    assert len(set(counts)) > 1
    bf = BatchFlock(scs, max_obstacles=max(counts) + 1)
    oracles = [Oracle(sc) for sc in scs]
    rng = np.random.default_rng(3)
    for k in range(60):
        check_tick(bf, oracles, k, rng)
    with pytest.raises(ValueError, match="max_obstacles"):
        BatchFlock(scs, max_obstacles=0)
    small = BatchFlock(scs[:1])
    with pytest.raises(ValueError, match="max_obstacles"):
        small.reset(0, max(scs, key=lambda sc: len(sc.obstacles)))
