"""The test tiers (tests/conftest.py, docs/testing.md): the quick tier keeps the core math (the
exact dL/dt identity, gradient vs finite differences, the golden digests, the fast path bit for
bit), leaves out what starts Zenoh processes, opens sessions, executes notebooks or needs viewer
tools; tests/tiers.py tabulates a run's times by tier."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tiers import TIERS, table

QUICK = " and ".join(f"not {tier}" for tier in TIERS)
TESTS = Path(__file__).parent


def collected(*args: str) -> set[str]:
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *args],
        capture_output=True, text=True, cwd=TESTS.parent, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    return {line for line in done.stdout.splitlines() if "::" in line}


@pytest.fixture(scope="module")
def quick() -> set[str]:
    return collected("-m", QUICK)


def test_the_quick_marker_is_the_complement_of_the_tiers(quick):
    assert collected("-m", "quick") == quick


@pytest.mark.parametrize("core", [
    "tests/test_gradient.py::test_lyapunov_identity_along_closed_loop",
    "tests/test_gradient.py::test_f_and_g_match_central_differences",
    "tests/test_plant_zero.py::test_zero_imperfection_is_bitwise_today",
    "tests/test_fastpath.py::test_each_imperfection_bitwise",
    "tests/test_kernel.py::test_rk4_is_its_stages_bit_for_bit",
    "tests/test_inprocess_recording.py::test_arrowhead_records_the_same_on_the_fast_path",
])  # fmt: skip
def test_the_quick_tier_keeps_the_core_math(quick, core):
    assert any(nid == core or nid.startswith(core + "[") for nid in quick), core


@pytest.mark.parametrize("tier, module", [
    ("distributed", "test_distributed.py"), ("distributed", "test_realtime.py"),
    ("network", "test_protocol_zenoh.py"), ("notebook", "test_notebook.py"),
])  # fmt: skip
def test_modules_of_a_tier_are_out_of_the_quick_one(quick, tier, module):
    assert not [nid for nid in quick if nid.startswith(f"tests/{module}::")]
    assert collected("-m", tier, f"tests/{module}")


def test_tests_that_launch_runs_are_distributed_wherever_they_are(quick):
    """By their source: the one test of test_api.py that runs a distributed run."""
    distributed = collected("-m", "distributed", "tests/test_api.py")
    assert distributed == {
        "tests/test_api.py::test_distributed_run_through_the_api_is_bitwise_the_reference"
    }
    assert "tests/test_api.py::test_import_is_lazy" in quick  # (it names agents.node)


def test_the_table_of_times(tmp_path):
    times = {
        "tests/test_a.py::test_quick": {"s": 0.5, "tiers": []},
        "tests/test_a.py::test_long": {"s": 7.0, "tiers": []},
        "tests/test_b.py::test_run": {"s": 9.0, "tiers": ["distributed", "slow"]},
        "tests/test_b.py::test_short": {"s": 1.0, "tiers": ["slow"]},
    }
    text = table(times, slow=5.0, top=5)
    assert "quick             2       7.5" in text
    assert "slow              2      10.0" in text and "distributed       1       9.0" in text
    assert "    7.00  add   tests/test_a.py::test_long" in text
    assert "    1.00  drop  tests/test_b.py::test_short" in text
    path = tmp_path / "times.json"
    path.write_text(json.dumps(times))
    done = subprocess.run([sys.executable, str(TESTS / "tiers.py"), str(path), "--top", "5",
                           "--slow", "5"],
                          capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == text
    bad = subprocess.run([sys.executable, str(TESTS / "tiers.py"), str(tmp_path / "none.json")],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("tiers: cannot read")


def test_time_bounds_stretch_with_the_machine_never_shrink():
    import pace

    assert pace.slowdown() >= 1.0 and pace.slowdown() is pace.slowdown()  # measured once
    assert pace.within(2.0) == 2.0 * pace.slowdown() >= 2.0
