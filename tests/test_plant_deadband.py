"""The actuator dead band (`deadband`, model.md §9.1), added by docs/extending.md §3: read and
written like every [plant] key, zero is no band bit for bit, a band applies
sign(c) max(|c| - d, 0) to the actuator's command, and the fast path has it bit for bit."""

from __future__ import annotations

import argparse
import hashlib

import numpy as np
import pytest

from trailerflock import scenario as S
from trailerflock.experiment import fastpath, inprocess
from trailerflock.experiment.plantflags import add_plant_arguments, plant_from_args

ME = 2  # A3
BAND = np.array([0.02, 0.05, 0.002])  # inside and outside the band in every component


def band(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """sign(c) max(|c| - d, 0), written as the kernel computes it."""
    return np.where(c > d, c - d, np.where(c < -d, c + d, 0.0))


def test_toml_round_trip(arrowhead):
    sc = arrowhead.with_plant(deadband=0.02, robots=[{"id": "A2", "deadband": [0.1, 0.0, 0.3]}])
    text = sc.to_toml()
    assert "deadband = 0.02\n" in text and "deadband = [\n    0.1,\n    0.0,\n    0.3,\n]" in text
    back = S.loads(text)
    assert back.plant == sc.plant
    robots = back.robot_plant().robots
    assert robots[0].deadband == (0.02,) * 3 and robots[1].deadband == (0.1, 0.0, 0.3)
    assert not robots[0].moves_as_model and robots[0].actuated


@pytest.mark.parametrize(
    "plant, message",
    [
        ({"deadband": -0.1}, "'plant.deadband' must not be negative, got -0.1"),
        ({"deadband": [0.1, -2.0, 0.0]}, "'plant.deadband[1]' must not be negative, got -2.0"),
        ({"deadband": [0.1, 0.2]}, "'plant.deadband' must be a number or a list of 3 numbers"),
        ({"deadband": "x"}, "'plant.deadband' must be a number, got the string 'x'"),
        ({"robots": [{"id": "A4", "deadband": -1}]},
         "'plant.robots[0].deadband' (robot A4) must not be negative, got -1.0"),
        ({"alternate": ["deadband"]}, "'plant.alternate' must be a list of keys from"),
    ],
)  # fmt: skip
def test_bad_values_are_one_line_naming_the_field(arrowhead, plant, message):
    with pytest.raises(S.ScenarioError) as err:
        arrowhead.with_plant(**plant)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_the_flag(arrowhead):
    p = argparse.ArgumentParser()
    add_plant_arguments(p)
    sc = plant_from_args(arrowhead, p.parse_args(["--deadband", "0.01,0.02,0"]))
    assert sc.robot_plant().robots[3].deadband == (0.01, 0.02, 0.0)
    with pytest.raises(S.ScenarioError) as err:
        plant_from_args(arrowhead, p.parse_args(["--deadband", "-1"]))
    assert str(err.value).startswith("--deadband '-1': ") and "'plant.deadband'" in str(err.value)


# sha256 of t, state, sigma, lyapunov, clearance, peer_age, actuator of the run below, computed by
# the code before the dead band existed (c2f2888), on the agents' path and the fast path alike
BEFORE_THE_BAND = "051df5010fc72387fb9704bcaf5f9b10f01d39126f8c6cedf47136cc8c24ebed"


@pytest.mark.parametrize("fast", [False, True])
def test_zero_band_is_the_plant_before_the_band_bit_for_bit(arrowhead, fast):
    """deadband 0 beside every other actuator term (gain error, lag, saturation): the kernel's
    plant path gives the bits the code before the band gave for the same plant (the golden
    digests of the ideal plant are tests/test_plant_zero.py's)."""
    sc = arrowhead.with_time(t_max=20.0).with_plant(
        gain_error=0.05, alternate=["gain_error"], lag=0.1, saturation=1.0, deadband=0.0
    )
    a = inprocess.run(sc, fast=fast).arrays
    h = hashlib.sha256()
    for k in ("t", "state", "sigma", "lyapunov", "clearance", "peer_age", "actuator"):
        h.update(np.ascontiguousarray(a[k]).tobytes())
    assert h.hexdigest() == BEFORE_THE_BAND
    assert arrowhead.with_plant(deadband=0.0).robot_plant().ideal


def test_a_band_applies_its_rule_to_sigma(arrowhead):
    """Unit case: A3 has only a band (gain 1, no limit, no lag, no disturbance), at delay 0
    under predict, so its agent's view is the true state: the logged actuator output at each
    tick is exactly the band rule applied to the logged sigma, and the run differs from the
    ideal one."""
    sc = arrowhead.with_time(t_max=10.0).with_plant(robots=[{"id": "A3", "deadband": list(BAND)}])
    res = inprocess.run(sc)
    assert res.ending.outcome == "t_max"
    c, act = res.arrays["sigma"][:-1, ME], res.arrays["actuator"][:-1, ME]
    assert act.tobytes() == band(c, BAND).tobytes()
    inside = np.abs(c) <= BAND
    assert inside.any(axis=0).all() and (~inside).any(axis=0).all()  # both sides, each component
    assert np.all(res.arrays["disturbance"][:-1] == 0.0)
    ideal = inprocess.run(arrowhead.with_time(t_max=10.0)).arrays["state"]
    state = res.arrays["state"]
    assert np.array_equal(state[0], ideal[0]) and not np.array_equal(state[1:, ME], ideal[1:, ME])


@pytest.mark.parametrize("model, delay", [("predict", 0.0), ("hold", 0.1), ("compensate", 0.2)])
def test_fast_path_is_the_agents_path_with_a_band(arrowhead, model, delay):
    sc = arrowhead.with_overrides(peer_model=model, delay=delay, t_max=25.0, deadband=0.004,
                                  gain_error=0.02, alternate=["gain_error"])  # fmt: skip
    assert fastpath.delay_ticks(sc) == round(delay / sc.H)
    fast = inprocess.run(sc)
    slow = inprocess.run(sc, fast=False, shortcut=False)
    assert fast.arrays.keys() == slow.arrays.keys() and "actuator" in fast.arrays
    for key, a in fast.arrays.items():
        assert a.tobytes() == slow.arrays[key].tobytes(), key
    assert fast.ending == slow.ending
    timing = ("wall_s", "ticks_per_s")
    strip = lambda s: {k: v for k, v in s.items() if k not in timing}  # noqa: E731
    assert strip(fast.summary) == strip(slow.summary)
    assert (fast.arrays["actuator"][:-1] == 0.0).any()  # the band did hold some commands at 0
