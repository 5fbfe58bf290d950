"""The world as referee (world/referee.py; docs/model.md, "What the world accepts as a robot's
motion"): the pure checks at and just beyond each limit, then real distributed runs in which
robot A3 is a program that lies to the world (tests/referee_liar.py, trailerflock's own agent
with its messages altered): a wrong start state or `t` is refused (counted) and, never
corrected, ends the run as `agent_timeout` naming A3; a jump of 10 m, 1 rad or 1 m/s ends it as
`implausible` naming A3 and the quantity, every row before the jump bit for bit the in-process
twin's; random values in every AgentState field never crash the world nor change a row."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import Launch, load_run

from trailerflock import scenario as S
from trailerflock.agents.violations import Violation
from trailerflock.experiment import inprocess
from trailerflock.protocol import codec
from trailerflock.world.assembler import Row, start_row
from trailerflock.world.lockstep import Lockstep
from trailerflock.world.referee import (
    QUANTITIES,
    REFUSALS,
    WRONG_START,
    WRONG_TIME,
    Bounds,
    Implausible,
    Referee,
    Refusals,
    judge,
    motion,
    ratios,
    refusal,
)
from trailerflock.world.rules import OUTCOMES, Ending

LIAR = Path(__file__).resolve().parent / "referee_liar.py"
WAIT = 8.0  # s the world waits for a state that never comes (the liar must have joined by then)
SC = S.load("arrowhead")
P = SC.flock_params()
BOUNDS = Bounds.of(P, SC.robot_plant(), SC.H)


def cruising(n: int = 6) -> np.ndarray:
    """A row of robots on the move (none at a sign change of its rates)."""
    s = np.zeros((n, 7))
    s[:, 0], s[:, 1] = np.arange(n) * 5.0, 3.0
    s[:, 2], s[:, 3] = 0.3, 0.2
    s[:, 4:7] = 0.6, 0.05, 0.02
    return s


# ---------------------------------------------------------------- refusals


def test_a_start_state_must_be_the_scenarios_bit_for_bit_and_t_must_be_tick_times_h():
    start = SC.start_state()[2]
    H = SC.H
    assert refusal(0, 0.0, start.copy(), start.tobytes(), H) is None
    off = start.copy()
    off[0] = np.nextafter(off[0], math.inf)
    assert refusal(0, 0.0, off, start.tobytes(), H) == WRONG_START
    neg = start.copy()
    neg[2] = -0.0  # theta1 = 0.0 in the scenario: -0.0 is another bit pattern
    assert refusal(0, 0.0, neg, start.tobytes(), H) == WRONG_START
    assert refusal(3, 3 * H, off, start.tobytes(), H) is None  # later states are judged
    assert 3 * H != 0.3 and refusal(3, 0.3, off, start.tobytes(), H) == WRONG_TIME
    assert refusal(7, 7 * H, off, b"", H) is None
    assert refusal(0, 1e-300, start, start.tobytes(), H) == WRONG_TIME
    assert set(REFUSALS).isdisjoint(codec.REASONS)


def test_pose_noise_is_the_receivers_so_an_honest_start_state_is_the_scenarios():
    """An agent of the `realistic` plant (pose noise, lag, length errors) sends its scenario
    start bit for bit: the noise is added by whoever receives it (model.md §9.3)."""
    from trailerflock.agents.agent import Agent

    sc = SC.with_plant_file("realistic")
    for me in range(sc.n):
        msg = Agent(sc, me, "r").first_message()
        assert refusal(0, msg.t, msg.state, sc.start_state()[me].tobytes(), sc.H) is None


def test_refusals_name_what_was_refused_for_the_tick_the_world_waits_for():
    r = Refusals()
    for _ in range(4):
        r.add(2, 0, WRONG_START, 0)
    r.add(2, 0, WRONG_TIME, 0)
    r.add(1, 10**9, WRONG_TIME, 0)  # far beyond what any agent can have been told: forgotten
    assert r.describe(2, 0) == "4 refused as wrong_start and 1 refused as wrong_time"
    ids = SC.ids
    assert r.note([2], 0, ids) == ": 4 refused as wrong_start and 1 refused as wrong_time"
    assert r.note([1, 2], 0, ids) == ": A3: 4 refused as wrong_start and 1 refused as wrong_time"
    assert r.note([1], 0, ids) == "" and r.describe(1, 10**9) == ""
    r.forget_before(1)
    assert r.note([2], 0, ids) == ""


# ---------------------------------------------------------------- the bounds


def moved(quantity: str, amount: float, n: int = 6, robot: int = 2) -> tuple:
    """(before, after): robot `robot` of a cruising row moved by `amount` in `quantity` alone
    (the hitch kept where it was for a heading)."""
    before = cruising(n)
    after = before.copy()
    hl = BOUNDS.half_l1[0]
    i = robot
    if quantity == "hitch displacement":
        after[i, 0] += amount * 0.6
        after[i, 1] += amount * 0.8
    elif quantity == "trailer heading":
        after[i, 3] += amount
    elif quantity == "tractor heading":
        after[i, 2] += amount
        th0, th1 = before[i, 2], after[i, 2]
        after[i, 0] += hl * (math.cos(th1) - math.cos(th0))  # the hitch does not move
        after[i, 1] += hl * (math.sin(th1) - math.sin(th0))
    else:
        after[i, 4 + ("speed rise", "tractor rate rise", "trailer rate rise").index(quantity)] += (
            amount
        )
    return before, after


@pytest.mark.parametrize("q", [q for q in QUANTITIES if q != "tractor heading"])
def test_each_bound_holds_at_its_limit_and_trips_just_beyond(q):
    allowed = BOUNDS.allowed()[QUANTITIES.index(q)]
    assert judge(*moved(q, allowed * (1 - 1e-9)), BOUNDS) is None
    found = judge(*moved(q, allowed * (1 + 1e-6)), BOUNDS)
    assert found == Implausible(2, q, found.value, allowed)
    assert found.value == pytest.approx(allowed * (1 + 1e-6), rel=1e-9)
    # within the tolerance: beyond the bare limit, not beyond what is allowed
    bare = BOUNDS.limits()[QUANTITIES.index(q)]
    assert judge(*moved(q, bare * (1 + 0.5 * BOUNDS.rel_tol)), BOUNDS) is None


def test_the_bounds_are_the_models_dynamic_bounds_over_one_period():
    H = SC.H
    limits = BOUNDS.limits()
    assert limits[0] == H * P.v_max  # the hitch moves with velocity v (cos th1, sin th1)
    assert limits[1] == H * P.omega2_max
    assert limits[2] == math.inf  # phi_max = pi/2: unbounded steering
    assert tuple(limits[3:] / H) == pytest.approx(BOUNDS.rise)
    # the paper's robot: 0.22 m, far less than a 10 m jump or the 0.96 m of a 1 rad turn
    assert limits[0] == pytest.approx(0.22)
    assert 2 * BOUNDS.half_l1[0] * math.sin(0.5) > 4 * limits[0]


def test_unbounded_steering_bounds_no_tractor_heading_and_bounded_steering_does():
    before, after = moved("tractor heading", 1.0)
    assert judge(before, after, BOUNDS) is None  # the hitch stayed: a turn about it
    bounded = replace(BOUNDS, omega1_max=P.v_max * math.tan(1.0) / P.L1)
    allowed = bounded.allowed()[2]
    assert judge(*moved("tractor heading", allowed * (1 - 1e-9)), bounded) is None
    found = judge(*moved("tractor heading", allowed * (1 + 1e-6)), bounded)
    assert (found.robot, found.quantity) == (2, "tractor heading")
    # a 1 rad turn of the tractor about its centre moves the hitch: caught whatever the steering
    before = cruising()
    after = before.copy()
    after[2, 2] += 1.0
    found = judge(before, after, BOUNDS)
    assert found.quantity == "hitch displacement" and found.value == pytest.approx(
        2 * BOUNDS.half_l1[2] * math.sin(0.5)
    )


def test_a_rise_counts_away_from_zero_and_through_it_and_a_fall_never():
    before = cruising()
    after = before.copy()
    after[:, 4] = [0.6 + 0.01, 0.0, -0.6, -0.3, 0.6 - 0.5, -0.2]
    m = motion(before, after, BOUNDS.half_l1)[:, 3]
    assert m == pytest.approx([0.01, 0.0, 0.6, 0.3, -0.5, 0.2])
    before[:, 4] = 0.0
    after[:, 4] = [0.2, -0.2, 0.0, 0.0, 0.0, 0.0]
    assert motion(before, after, BOUNDS.half_l1)[:, 3] == pytest.approx([0.2, 0.2, 0, 0, 0, 0])


def test_the_first_robot_beyond_a_limit_is_named_and_nan_passes():
    before, after = cruising(), cruising()
    after[4, 0] += 10.0
    after[1, 6] += 1.0
    found = judge(before, after, BOUNDS)
    assert (found.robot, found.quantity) == (1, "trailer rate rise")
    assert "robot A2: trailer rate rise of 1 rad/s in one period" in found.describe(SC.ids)
    d = found.as_dict(SC.ids)
    assert d == {"robot": "A2", "quantity": "trailer rate rise", "value": found.value,
                 "limit": found.limit, "unit": "rad/s"}  # fmt: skip
    nan = cruising()
    nan[0, 0] = math.nan
    assert judge(cruising(), nan, BOUNDS) is None


def test_the_check_is_vectorized_over_any_number_of_robots():
    for n in (1, 24):
        b = replace(BOUNDS, half_l1=np.full(n, BOUNDS.half_l1[0]))
        before, after = moved("speed rise", 1.0, n=n, robot=n - 1)
        assert judge(before, after, b).robot == n - 1
        assert ratios(before, after, b).shape == (n, len(QUANTITIES))


def test_the_referee_judges_from_the_last_row_it_accepted_and_keeps_the_worst_ratios():
    ref = Referee(BOUNDS)
    a = cruising()
    assert ref.take(a) is None and ref.summary() == dict.fromkeys(QUANTITIES, 0.0)
    b = a.copy()
    b[:, 4] += 0.5 * BOUNDS.limits(first=True)[3]  # the first period
    assert ref.take(b) is None
    assert ref.summary()["speed rise"] == pytest.approx(0.5, abs=1e-4)
    jump = b.copy()
    jump[3, 0] += 10.0
    assert ref.take(jump).quantity == "hitch displacement"
    assert ref.before is b  # the implausible row was not accepted
    assert ref.take(b) is None


def test_a_lagged_robots_rises_are_not_judged_its_pose_is():
    """With an actuator lag the speed loop is a lightly damped oscillator (the line under
    delay 0.1 s with lag 0.15 s: A2's |v| rises 0.35 m/s in one period, honestly): only the
    lagged robot's rises go unjudged, not its pose nor the other robots'."""
    from trailerflock.agents.plant import Plant, RobotPlant

    plant = Plant(tuple(RobotPlant(lag=0.15 if i == 2 else 0.0) for i in range(SC.n)))
    bounds = Bounds.of(P, plant, SC.H)
    assert bounds.lagged.tolist() == [i == 2 for i in range(SC.n)]
    assert Bounds.of(P, SC.robot_plant(), SC.H).lagged is None  # the model: every rise judged
    a = cruising()
    for robot, want in ((2, None), (3, "speed rise")):
        b = a.copy()
        b[robot, 4] += 1.0  # a 1 m/s jump
        found = judge(a, b, bounds)
        assert (found and found.quantity) == want, robot
    b = a.copy()
    b[2, 0] += 10.0
    assert judge(a, b, bounds).quantity == "hitch displacement"
    ref = Referee(bounds)
    ref.take(a)
    b = a.copy()
    b[2, 4] += 1.0
    assert ref.take(b) is None and ref.summary()["speed rise"] == 0.0


# ---------------------------------------------------------------- the lockstep's judge


def row_at(k: int, state: np.ndarray, reports=()) -> Row:
    n = state.shape[0]
    return Row(k, k * SC.H, state, np.zeros((n, 3)), np.zeros(n, np.int64), list(reports))


def test_the_lockstep_judges_rows_the_stop_rules_do_not_end_as_failures():
    sc = SC.with_time(t_max=10)
    seen: list[int] = []

    def judge_row(row: Row) -> Ending | None:
        seen.append(row.tick)
        return Ending("implausible", row.tick - 1, 0.0, "no") if row.tick == 2 else None

    book = Lockstep(sc)
    start = start_row(sc)
    assert book.take(start, judge_row) is None
    s1 = start.state.copy()
    s1[:, 0] += 0.01
    assert book.take(row_at(1, s1), judge_row) is None
    ending = book.take(row_at(2, s1), judge_row)
    assert ending.outcome == "implausible" and seen == [0, 1, 2]
    assert len(book.log.t) == 2 and len(book.log.sigma) == 1  # nothing of row 2 was logged
    # a row that ends the run as a failure is the stop rules': not judged
    touching = s1.copy()
    touching[1, :2] = touching[0, :2]
    assert book.take(row_at(2, touching), judge_row).outcome == "contact" and seen[-1] == 2
    assert len(seen) == 3
    fault = Violation("controller_error", ("A3",), t=0.1, detected_by="A3").as_dict()
    book2 = Lockstep(sc)
    book2.take(start, judge_row)
    got = book2.take(row_at(1, s1, [Violation.from_dict(fault)]), judge_row)
    assert got.outcome == "controller_error" and seen[-1] == 0


def test_implausible_is_an_outcome_beside_the_others():
    assert "implausible" in OUTCOMES
    from trailerflock.recorder.levels import LEVELS

    assert LEVELS["implausible"] == "ERROR"


# ---------------------------------------------------------------- a lying robot in a real run


def lying_run(tmp_path: Path, lie: str, *extra: str, t_max: float = 5.0, timeout: float = 10.0,
              run_args: tuple[str, ...] = ()) -> tuple[dict, dict, dict, str]:  # fmt: skip
    """A distributed arrowhead run whose A3 is tests/referee_liar.py telling `lie`: (trajectory,
    summary, what A3 sent as its truth, the liar's log)."""
    out, sent = tmp_path / "run", tmp_path / "sent.npz"
    run = Launch(["arrowhead", "--t-max", f"{t_max:g}", "--no-record", "--external", "A3",
                  "--agent-timeout", f"{timeout:g}", *run_args], out)  # fmt: skip
    log = tmp_path / "liar.log"
    try:
        run.info()
        with open(log, "wb") as fh:
            liar = subprocess.Popen(
                [sys.executable, str(LIAR), str(out / "run.json"), "--lie", lie, "--log",
                 str(sent), *extra], stdout=fh, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL)  # fmt: skip
        try:
            run.wait(timeout=120)
            liar.wait(timeout=30)
        finally:
            if liar.poll() is None:
                liar.kill()
                liar.wait()
        assert not run.leftovers(), "child processes left behind"
    finally:
        run.cleanup()
    arrays, summary = load_run(out)
    with np.load(sent) as z:
        got = {k: z[k] for k in z.files}
    return arrays, summary, got, log.read_text()


def twin(t_max: float = 5.0) -> np.ndarray:
    """The in-process twin's states (every robot honest)."""
    return inprocess.run(SC.with_time(t_max=t_max)).arrays["state"]


def test_a_wrong_start_never_corrected_ends_as_agent_timeout_naming_a3(tmp_path):
    arrays, summary, _, log = lying_run(tmp_path, "start", timeout=WAIT)
    assert summary["outcome"] == "agent_timeout", summary["reason"]
    assert summary["reason"].startswith(f"no valid state for start from A3 within {WAIT:g} s: ")
    n = summary["dropped_messages"]["wrong_start"]
    assert n >= 2 and summary["reason"].endswith(f": {n} refused as wrong_start"), summary
    assert set(summary["dropped_messages"]) == {"wrong_start"}
    assert summary["ticks"] == 0 and arrays["state"][0].tobytes() == SC.start_state().tobytes()


def test_refused_start_and_time_then_corrected_are_counted_and_change_no_row(tmp_path):
    """Two wrong start states, then the true one; at tick 3 a state whose t is one ulp off,
    then the true one: the run goes on as if nothing happened."""
    arrays, summary, _, _ = lying_run(tmp_path, "start", "--times", "2")
    assert summary["outcome"] == "t_max", summary["reason"]
    assert summary["dropped_messages"] == {"wrong_start": 2}
    assert arrays["state"].tobytes() == twin().tobytes()
    arrays, summary, _, _ = lying_run(tmp_path / "t", "time", "--at", "3", "--times", "1")
    assert summary["outcome"] == "t_max", summary["reason"]
    assert summary["dropped_messages"] == {"wrong_time": 1}
    assert arrays["state"].tobytes() == twin().tobytes()


def test_a_wrong_time_never_corrected_ends_as_agent_timeout_naming_a3(tmp_path):
    arrays, summary, _, _ = lying_run(tmp_path, "time", "--at", "3", timeout=WAIT)
    assert summary["outcome"] == "agent_timeout", summary["reason"]
    want = f"no valid state for tick 3 from A3 within {WAIT:g} s: 1 refused as wrong_time"
    assert summary["reason"] == want
    assert summary["dropped_messages"] == {"wrong_time": 1}
    assert summary["ticks"] == 2
    assert arrays["state"].tobytes() == twin()[:3].tobytes()


JUMPS = [("x10", "hitch displacement"), ("theta1", "hitch displacement"), ("v1", "speed rise")]


@pytest.mark.parametrize("lie, quantity", JUMPS)
def test_a_jump_ends_the_run_as_implausible_at_the_row_before_bit_for_bit(tmp_path, lie, quantity):
    k = 20
    arrays, summary, sent, log = lying_run(tmp_path, lie, "--at", str(k))
    assert summary["outcome"] == "implausible", summary["reason"]
    assert summary["reason"].startswith(f"robot A3: {quantity} of "), summary["reason"]
    found = summary["implausible"]
    assert found["robot"] == "A3" and found["quantity"] == quantity
    assert found["value"] > found["limit"], found
    if lie == "x10":
        assert found["value"] == pytest.approx(10.0, abs=0.3)
    if lie == "v1":
        assert found["value"] == pytest.approx(1.0, abs=0.01) and found["limit"] < 0.6
    assert summary["ticks"] == k - 1 and summary["t_end"] == (k - 1) * SC.H
    assert arrays["state"].tobytes() == twin()[:k].tobytes()  # rows 0..k-1: the honest run's
    assert summary["dropped_messages"] == {}
    assert summary["referee"]["hitch displacement"] < 1.0
    assert "the world ended the run: implausible" in log, log


def test_free_running_jumps_are_judged_and_starts_checked_too(tmp_path):
    k = 20
    arrays, summary, sent, log = lying_run(
        tmp_path, "x10", "--at", str(k), run_args=("--realtime", "5")
    )
    assert summary["outcome"] == "implausible", summary["reason"]
    assert summary["implausible"]["robot"] == "A3" and summary["ticks"] == k - 1
    me = SC.ids.index("A3")
    assert arrays["state"][:, me].tobytes() == sent["state"][:k].tobytes()
    arrays, summary, _, _ = lying_run(
        tmp_path / "s", "start", timeout=WAIT, run_args=("--realtime", "5")
    )
    assert summary["outcome"] == "agent_timeout" and "refused as wrong_start" in summary["reason"]


def test_random_values_in_every_field_never_crash_the_world_nor_change_a_row(tmp_path):
    """20 random AgentState maps after each honest state of A3 (none a valid state for a tick
    still to come): the run ends at t_max with every row the twin's, every drop counted under a
    known reason."""
    arrays, summary, _, log = lying_run(tmp_path, "fuzz", "--seed", "7")
    assert summary["outcome"] in OUTCOMES
    assert summary["outcome"] == "t_max", summary["reason"]
    assert arrays["state"].tobytes() == twin().tobytes()
    drops = summary["dropped_messages"]
    known = {*codec.REASONS, *REFUSALS, "key_mismatch", "foreign_key"} - {"internal"}
    assert sum(drops.values()) > 300 and set(drops) <= known, drops
    assert {"wrong_time", "wrong_start", "bad_value"} <= set(drops), drops


# ---------------------------------------------------------------- the scenario's [referee]


def test_a_scenarios_referee_section_sets_the_rises_and_tolerance_and_is_checked():
    from helpers import builtin_dict

    assert "referee" not in S.to_dict(SC)  # the defaults: scenario.toml as it was
    data = builtin_dict("line")
    data["referee"] = {"rise": [1.0, 2.0, 3.0], "rel_tol": 0.1}
    sc = S.from_dict(data)
    assert sc.referee == S.RefereeSpec(rise=(1.0, 2.0, 3.0), rel_tol=0.1)
    assert S.loads(sc.to_toml()).referee == sc.referee
    b = Bounds.of(sc.flock_params(), sc.robot_plant(), sc.H, sc.referee)
    assert b.rise == (1.0, 2.0, 3.0) and b.rel_tol == 0.1 and b.abs_tol == S.RefereeSpec().abs_tol
    for bad, msg in [
        ({"rise": [1.0, 0.0, 1.0]}, "'referee.rise[1]' must be positive, got 0.0"),
        ({"rise": 2.0}, "'referee.rise' must be a list of 3 numbers"),
        ({"rel_tol": -0.1}, "'referee.rel_tol' must not be negative"),
        ({"slack": 1}, "unknown key(s) ['slack'] in 'referee'"),
    ]:
        data["referee"] = bad
        with pytest.raises(S.ScenarioError, match=re.escape(msg)):
            S.from_dict(data)


def test_the_first_period_from_the_scenarios_start_has_its_own_allowance():
    """The start state is the scenario's, not the law's: the first period's transient is the
    largest an honest robot shows (the column's leader turns 0.88 rad/s in it)."""
    assert all(s >= r for s, r in zip(BOUNDS.start_rise, BOUNDS.rise, strict=True))
    q = "tractor rate rise"
    between = 0.5 * (BOUNDS.allowed()[4] + BOUNDS.allowed(first=True)[4])
    assert judge(*moved(q, between), BOUNDS, first=True) is None
    assert judge(*moved(q, between), BOUNDS).quantity == q
    ref = Referee(BOUNDS)
    before, after = moved(q, between)
    assert ref.take(before) is None and ref.take(after) is None  # the first period
    again = after.copy()
    again[2, 5] += between
    assert ref.take(again).quantity == q  # any later one
    sc = inprocess.run(S.load("column").with_time(t_max=1)).arrays["state"]
    b = Bounds.of(S.load("column").flock_params(), SC.robot_plant(), SC.H)
    assert judge(sc[0], sc[1], b) is not None and judge(sc[0], sc[1], b, first=True) is None


def _motion_reference(before, after, half_l1):
    """The referee's motion as docs/model.md §10 defines it, in numpy (the kernel computes it)."""
    def axle(s):
        return np.stack((s[:, 0] - half_l1 * np.cos(s[:, 2]), s[:, 1] - half_l1 * np.sin(s[:, 2])))

    d = axle(after) - axle(before)
    out = np.empty((before.shape[0], 6))
    np.hypot(d[0], d[1], out=out[:, 0])
    np.abs(after[:, 3:1:-1] - before[:, 3:1:-1], out=out[:, 1:3])
    rates = after[:, 4:7]
    same = rates * before[:, 4:7] > 0
    np.subtract(np.abs(rates), np.abs(before[:, 4:7]) * same, out=out[:, 3:6])
    return out


def test_the_kernels_motion_is_the_definition_bit_for_bit():
    from helpers import random_feasible_state

    from trailerflock.world.referee import _motion, hitch, motion

    rng = np.random.default_rng(3)
    p = SC.flock_params()
    for _ in range(200):
        a, b = random_feasible_state(p, rng), random_feasible_state(p, rng)
        b[rng.random(b.shape) < 0.2] *= -1.0  # rates through 0
        b[0, 4] = 0.0
        hl = np.full(p.n, p.packed()[0][0]) if rng.integers(2) else rng.uniform(0.1, 0.3, p.n)
        want = _motion_reference(a, b, hl)
        assert motion(a, b, hl).tobytes() == want.tobytes()
        m, hb = _motion(a, hitch(a, hl), b, hl)  # the referee's pass, with known hitches
        assert m.tobytes() == want.tobytes() and hb.tobytes() == hitch(b, hl).tobytes()
