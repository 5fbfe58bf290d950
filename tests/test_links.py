"""Link models applied by the receiver: Gilbert-Elliott burst loss and range-limited links."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_compensate import drive

from trailerflock import scenario as S
from trailerflock.agents.delay import Burst, CommModel, LinkModel, PeerBuffer


@pytest.mark.parametrize(
    "burst",
    [Burst(0.05, 0.25), Burst(0.02, 0.1, loss_good=0.02, loss_bad=0.8)],
    ids=["bad-loses-all", "lossy-both"],
)
def test_gilbert_elliott_matches_its_stationary_loss_and_burst_length(burst):
    ticks = 100_000
    comm = CommModel.uniform_links(2, LinkModel(burst=burst), seed=11)
    lost = np.array([comm.dropped(0, 1, k) for k in range(1, ticks + 1)])
    # batch means: the standard error of the loss rate under the chain's correlation
    batches = lost.reshape(100, -1).mean(axis=1)
    se_loss = batches.std(ddof=1) / math.sqrt(len(batches))
    assert abs(lost.mean() - burst.mean_loss) < 4 * se_loss
    runs = int(np.sum(lost[1:] & ~lost[:-1])) + bool(lost[0])
    assert abs(lost.sum() / runs - burst.mean_burst) < 0.06 * burst.mean_burst
    stats = comm.loss_stats(ticks)  # both links, 0 -> 1 measured above and 1 -> 0
    assert stats.links == 2 and stats.messages == 2 * ticks
    assert abs(stats.loss - burst.mean_loss) < 4 * se_loss
    assert abs(stats.mean_burst - burst.mean_burst) < 0.06 * burst.mean_burst
    assert (stats.stationary_loss, stats.stationary_burst) == (burst.mean_loss, burst.mean_burst)


def test_stationary_values_of_the_burst_model():
    b = Burst(0.05, 0.25)
    assert b.p_bad == pytest.approx(1 / 6)
    assert b.mean_loss == pytest.approx(1 / 6)
    assert b.mean_burst == pytest.approx(4.0)  # 1 / to_good when the bad state loses all
    with pytest.raises(ValueError, match="to_bad must be a probability"):
        Burst(1.5, 0.1)
    with pytest.raises(ValueError, match="cannot both be 0"):
        Burst(0.0, 0.0)


def test_lockstep_completeness_stays_exact_with_bursts():
    n = 4
    comm = CommModel.uniform_links(n, LinkModel(drop=0.1, burst=Burst(0.2, 0.3)), seed=5)
    buf = PeerBuffer(0, comm, np.zeros((n, 7)))
    for k in range(1, 300):
        coming = [j for j in range(1, n) if not comm.dropped(j, 0, k)]
        for j in range(1, n):
            if j not in coming:
                buf.receive(j, k, np.full(7, k))  # the transport delivers; the receiver discards
        for m, j in enumerate(coming):
            assert not buf.complete(k)
            buf.receive(j, k, np.full(7, k))
            assert buf.complete(k) == (m == len(coming) - 1)
        if not coming:
            assert buf.complete(k)


def ranged_line(radius: float, exponent: float = 0.0) -> S.Scenario:
    d = S.to_dict(S.load("line").with_overrides(t_max=10.0, peer_model="compensate"))
    d["comm"]["range"] = radius
    if exponent:
        d["comm"]["range_exponent"] = exponent
    return S.from_dict(d)


@pytest.mark.parametrize("exponent", [0.0, 2.0])
def test_messages_from_beyond_the_range_never_arrive(exponent):
    """The line is 20 m wide: with a 10 m range the outer robots never hear each other."""
    radius = 10.0
    sc = ranged_line(radius, exponent)
    xy = []
    heard = lost_near = 0
    for k, state, _, used, _ in drive(sc, 60):
        xy.append(state[:, :2].copy())
        for i in range(sc.n):
            for j in range(sc.n):
                if i == j:
                    continue
                m = int(used[i, j])
                if m > 0:  # a message of tick m arrived: sent from within the range
                    assert float(np.hypot(*(xy[m][i] - xy[m][j]))) <= radius, (k, i, j, m)
                    heard += 1
                if k > 0 and float(np.hypot(*(xy[k][i] - xy[k][j]))) <= radius and m < k:
                    lost_near += 1
    assert heard > 0
    a5, a6 = sc.ids.index("A5"), sc.ids.index("A6")
    assert used[a5, a6] == 0 and used[a6, a5] == 0
    assert (lost_near > 0) == (exponent > 0)  # inside the range only the exponent loses messages


def test_range_and_burst_in_the_scenario_format(arrowhead):
    d = S.to_dict(arrowhead)
    d["comm"].update(range=25.0, range_exponent=3.0, burst={"to_bad": 0.1, "to_good": 0.5})
    d["comm"]["links"] = [{"from": "A2", "to": "A3", "range": 5.0, "burst": {
        "to_bad": 0.2, "to_good": 0.2, "loss_bad": 0.5}}]  # fmt: skip
    sc = S.from_dict(d)
    assert S.loads(S.to_toml(sc)) == sc
    cm = sc.comm_model()
    assert cm.link(0, 1) == LinkModel(burst=Burst(0.1, 0.5), range=25.0, range_exponent=3.0)
    assert cm.link(1, 2) == LinkModel(burst=Burst(0.2, 0.2, 0.0, 0.5), range=5.0,
                                      range_exponent=3.0)  # fmt: skip
    for key, value, msg in [
        ("range", -1.0, "'comm.range' must be positive"),
        ("range_exponent", 1.0, None),
        ("burst", {"to_bad": 2.0, "to_good": 0.1}, "'comm.burst.to_bad' must be a probability"),
        ("burst", {"to_good": 0.1}, "'comm.burst.to_bad' is missing"),
        ("burst", {"to_bad": 0.1, "to_good": 0.1, "p": 1}, "unknown key"),
    ]:
        bad = S.to_dict(arrowhead)
        bad["comm"][key] = value
        if msg is None:
            with pytest.raises(S.ScenarioError, match="'comm.range_exponent' needs a 'range'"):
                S.from_dict(bad)
        else:
            with pytest.raises(S.ScenarioError, match=msg):
                S.from_dict(bad)


@pytest.mark.parametrize(
    "link", [LinkModel(), LinkModel(delay=2, jitter=1, drop=0.2)], ids=["ideal", "lossy"]
)
def test_a_whole_row_is_the_same_as_each_peer_row(link):
    """`receive_row` (a lockstep bundle, kept whole on ideal links) gives the views and the
    completeness that receiving every peer's row on its own gives, also when single peer
    messages (the p2p wire, a late duplicate, a row from the future) come in between."""
    n, me = 5, 2
    rng = np.random.default_rng(3)
    comm = CommModel.uniform_links(n, link, seed=11)
    whole, single = (PeerBuffer(me, comm, np.zeros((n, 7))) for _ in range(2))
    for k in range(1, 200):
        states = rng.normal(size=(n, 7))
        extra = []
        if k % 7 == 0:
            extra.append((1, k + 1, rng.normal(size=7)))  # a peer already at the next tick
        if k % 11 == 0:
            extra.append((3, k - 1, rng.normal(size=7)))  # a late duplicate
        order = rng.permutation(len(extra) + 1)
        for item in order:
            if item == len(extra):
                whole.receive_row(k, states)
                for j in range(n):
                    single.receive(j, k, states[j])
            else:
                whole.receive(*extra[item])
                single.receive(*extra[item])
        assert whole.complete(k) == single.complete(k)
        own = rng.normal(size=7)
        (va, ua), (vb, ub) = whole.view(k, own), single.view(k, own)
        assert np.array_equal(va, vb) and np.array_equal(ua, ub), k
