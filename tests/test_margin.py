"""`trailerflock margin`: the k-ary bisection, and a real case with a known answer."""

from __future__ import annotations

import pytest

from trailerflock.experiment import cli
from trailerflock.experiment import margin as M
from trailerflock.experiment.sweep import Done, Setting


def fake(outcomes: dict[int, str], calls: list[int]):
    """A run function whose outcome per delay (in ticks) is given; default 'converged'."""

    def run(delays):
        calls.extend(delays)
        st = Setting("predict", 0.0, 0.0, 0.0)
        return {d: Done(st, {"outcome": outcomes.get(d, "converged")}, 0, 0.0) for d in delays}

    return run


@pytest.mark.parametrize("k", [1, 2, 5])
@pytest.mark.parametrize("threshold", [0, 1, 3, 7, 20])
def test_bisection_finds_the_threshold(k, threshold):
    calls: list[int] = []
    outcomes = {d: "contact" for d in range(threshold, 21)}
    margin, first, done, odd = M.search(fake(outcomes, calls), 20, k, accept_t_max=False)
    assert (margin, first, odd) == (threshold - 1, threshold, [])
    assert len(calls) == len(set(calls)) and len(calls) <= 21
    if k == 1:
        assert len(calls) <= 5  # log2(22) rounds of one run


def test_every_delay_succeeds_gives_a_capped_margin():
    margin, first, _, _ = M.search(fake({}, []), 6, 2, accept_t_max=False)
    assert (margin, first) == (6, None)


def test_t_max_counts_only_when_accepted():
    outcomes = {d: "t_max" for d in range(21)}
    assert M.search(fake(outcomes, []), 20, 2, accept_t_max=True)[:2] == (20, None)
    assert M.search(fake(outcomes, []), 20, 2, accept_t_max=False)[:2] == (-1, 0)


def test_a_success_above_a_failure_is_reported():
    outcomes = {d: "prediction" for d in range(2, 21)} | {17: "converged"}
    margin, first, _, odd = M.search(fake(outcomes, []), 20, 4, accept_t_max=False)
    assert (margin, first) == (1, 2) and odd == [17]


def test_probes_spread_over_the_open_interval():
    assert M.probes(-1, 21, 1) == [10]
    assert M.probes(-1, 3, 5) == [0, 1, 2]
    assert M.probes(4, 5, 3) == []
    assert all(4 < d < 40 for d in M.probes(4, 40, 6)) and len(M.probes(4, 40, 6)) == 6


def test_hold_on_the_arrowhead_has_no_margin(arrowhead):
    """Known: `hold` lets A2 and A3 touch in the gap near t = 600 even with no delay."""
    sc = arrowhead.with_overrides(t_max=700.0)
    got = M.margin(sc, "hold", max_delay=0, jobs=1)  # one run: delay 0
    assert (got.margin, got.first_fail, got.capped) == (-1, 0, False)
    assert got.failure["outcome"] == "contact"
    assert sorted(got.failure["contact_robots"].split()) == ["A2", "A3"]
    assert 550 < got.failure["t_contact"] < 700
    assert "no margin" in got.describe() and "A2" in got.describe()


def test_margin_command_prints_a_capped_margin(capsys):
    rc = cli.main(["margin", "arrowhead", "--peer-model", "predict", "--t-max", "1",
                   "--accept-t-max", "--max-delay", "3", "--jobs", "2"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and "margin >= 3 ticks (0.3 s)" in out, out


def test_margin_command_refuses_bad_input(capsys):
    with pytest.raises(SystemExit):
        cli.main(["margin", "arrowhead", "--peer-model", "oracle"])
    assert cli.main(["margin", "arrowhead", "--peer-model", "hold", "--drop", "1.5"]) == 2
    assert "--drop must be in [0, 1)" in capsys.readouterr().err
