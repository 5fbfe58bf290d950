"""The plant-field table (scenario/plant_fields.py) is the one declaration of the [plant] keys:
the dataclasses, the TOML reader and writer, the CLI flags and the C layout all follow it."""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trailerflock import scenario as S
from trailerflock.agents.plant import RobotPlant, plant_vector
from trailerflock.experiment.plantflags import add_plant_arguments, plant_from_args
from trailerflock.scenario import plant_fields as F

ROOT = Path(__file__).resolve().parents[1]


def test_the_checked_in_header_is_what_the_table_generates():
    assert (ROOT / "agents" / "_plant_layout.h").read_text() == F.header()
    assert '#include "_plant_layout.h"' in (ROOT / "agents" / "_kernel.c").read_text()


def test_the_layout_is_contiguous_and_its_names_unique():
    rows = F.layout()
    assert len({name for name, _, _ in rows}) == len(rows)
    at = 0
    for _, offset, size in rows:
        assert offset == at
        at += size
    assert at == F.N_PLANT


def test_the_dataclasses_have_one_field_per_row_in_table_order():
    keys = [f.key for f in F.PLANT_FIELDS]
    assert [f.name for f in dataclasses.fields(RobotPlant)] == keys
    assert [f.name for f in dataclasses.fields(S.PlantSpec)] == ["seed", *keys, "alternate",
                                                                  "robots"]  # fmt: skip
    assert [f.name for f in dataclasses.fields(S.PlantOverride)] == ["id", *keys]
    assert RobotPlant() == RobotPlant(**{f.key: f.neutral for f in F.PLANT_FIELDS})
    assert RobotPlant().ideal and S.PlantSpec().is_default
    assert tuple(keys) == S.PLANT_KEYS
    assert tuple(f.key for f in F.PLANT_FIELDS if f.alternating) == S.ALTERNATING


def test_the_flags_follow_the_table(arrowhead):
    """The parser has one flag per row, in table order, and each flag sets its own key."""
    p = argparse.ArgumentParser()
    add_plant_arguments(p)
    flags = [a.option_strings[0] for a in p._actions if a.dest.startswith("plant_")]
    assert flags == [*(f.flag for f in F.PLANT_FIELDS), "--plant-seed"]
    assert F.FIELDS["L1_error"].flag == "--L1-error"
    assert F.FIELDS["disturbance_std"].flag == "--disturbance-std"
    for f in F.PLANT_FIELDS:
        value = 0.01 if f.key != "lag" else 0.05  # inside every bound (lag >= dt / 2)
        sc = plant_from_args(arrowhead, p.parse_args([f.flag, str(value)]))
        got = getattr(sc.robot_plant().robots[0], f.key)
        assert got != f.neutral, f.key
        assert (got if f.size == 1 else got[0]) == value, (f.key, got)


def test_every_field_has_an_effect_on_its_robot():
    """A non-default value of each field makes the robot non-ideal, through its role."""
    for f in F.PLANT_FIELDS:
        x = 0.5 if f.default == 0.0 else 1.0
        rp = RobotPlant(**{f.key: f.expand(x)})
        assert not rp.ideal or f.role == F.SHAPE, f.key
        assert rp.moves_as_model == (f.role in (F.SHAPE, F.PEERS)), f.key


def test_plant_vector_packs_each_slot_at_its_offset():
    p = S.load("arrowhead").flock_params()
    rp = RobotPlant(disturbance_std=(0.1, 0.2, 0.3), disturbance_bias=(0.01, -0.02, 0.03),
                    correlation_time=2.0, lag=0.15, gain_error=(0.02, -0.01, 0.0),
                    saturation=(1.0, math.inf, 2.0), L1_error=0.03)  # fmt: skip
    dt = 0.02
    v = plant_vector(p, rp, dt)
    o = F.OFFSETS
    rho = math.exp(-dt / 2.0)
    assert v.shape == (F.N_PLANT,)
    assert v[o["HL"]] == p.L1 * 1.03 / 2
    assert v[o["TAU"]] == 0.15
    assert list(v[o["GAIN"] : o["GAIN"] + 3]) == [1.02, 0.99, 1.0]
    assert list(v[o["LIM"] : o["LIM"] + 3]) == [1.0, math.inf, 2.0]
    assert list(v[o["BIAS"] : o["BIAS"] + 3]) == [0.01, -0.02, 0.03]
    assert list(v[o["STD"] : o["STD"] + 3]) == [0.1, 0.2, 0.3]
    innov = np.array([0.1, 0.2, 0.3]) * math.sqrt(1.0 - rho**2)
    assert v[o["INNOV"] : o["INNOV"] + 3].tobytes() == innov.tobytes()
    assert v[o["RHO"]] == rho and v[o["MODE"]] == 2  # NOISE_OU


@pytest.mark.parametrize("f", F.PLANT_FIELDS, ids=lambda f: f.key)
def test_each_fields_bound_is_one_error_line(f):
    if f.bound is F.ANY:
        return
    bad = f.bound.lower - 1.0 if f.bound.lower > -math.inf else None
    sc = S.load("arrowhead")
    with pytest.raises(S.ScenarioError) as err:
        sc.with_plant(**{f.key: bad})
    text = str(err.value)
    assert "\n" not in text and f"'plant.{f.key}'" in text and f.bound.text in text


def test_the_generator_writes_the_header(tmp_path):
    out = tmp_path / "layout.h"
    subprocess.run([sys.executable, "-m", "trailerflock.scenario.plant_fields", str(out)],
                   capture_output=True, check=True, timeout=60)  # fmt: skip
    assert out.read_text() == F.header()


def test_the_format_docs_table_is_what_the_table_generates():
    text = (ROOT / "docs" / "scenario-format.md").read_text()
    assert F.with_docs_table(text) == text
    for f in F.PLANT_FIELDS:
        assert f"\n| `{f.key}` |" in text, f.key


def _probe(f: F.PlantField) -> float:
    """A value of `f` with an effect: its knob's mildest end, or a tenth of the harshest."""
    k = f.knob
    return k.low if f.differs(k.low) else k.high / 10


MOVING = [f for f in F.PLANT_FIELDS if f.role in (F.DISTURBANCE, F.ACTUATOR, F.GEOMETRY)]


@pytest.mark.parametrize("f", MOVING, ids=lambda f: f.key)
def test_each_term_of_the_robots_motion_fast_path_is_the_agents_path(arrowhead, f):
    """Every field that changes a robot's own motion, alone at a value with an effect: the fast
    path (kernel.lockstep) gives the agents' bits (a new term is covered by being in the
    table)."""
    from trailerflock.experiment import fastpath, inprocess

    sc = arrowhead.with_overrides(peer_model="predict", delay=0.1, t_max=15.0,
                                  **{f.key: _probe(f)})  # fmt: skip
    assert not sc.robot_plant().moves_as_model and fastpath.delay_ticks(sc) == 1
    fast, slow = inprocess.run(sc), inprocess.run(sc, fast=False, shortcut=False)
    assert fast.arrays.keys() == slow.arrays.keys() and "actuator" in fast.arrays
    for key, a in fast.arrays.items():
        assert a.tobytes() == slow.arrays[key].tobytes(), key
    assert fast.ending == slow.ending
    ideal = inprocess.run(arrowhead.with_overrides(delay=0.1, t_max=15.0)).arrays
    moved = [k for k in ("state", "clearance") if not np.array_equal(fast.arrays[k], ideal[k])]
    assert moved, "the value had no effect"  # L2_error moves only the trailers' bodies
