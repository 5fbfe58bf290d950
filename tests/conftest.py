"""Shared fixtures (scenarios as dicts to mutate, random feasible states) and the test tiers.

Tiers (markers registered in pyproject.toml, commands in docs/testing.md) are given here at
collection, not in each test file: a test is `distributed`, `network`, `notebook`, `viewer` or
`cluster` when its module is listed in MODULES, when it uses a fixture of FIXTURES, or when its
source, that of a fixture it uses or of a function of its module they call holds one of
SOURCE's strings (a test that launches a run, opens a Zenoh session, executes a notebook or
needs a viewer tool says so in its code); `slow` when its node id is one of SLOW's (tests
measured at 1 s or more: tests/tiers.py lists them, re-balance from its table). A
mark written on a test itself counts too. `--tier-times FILE` writes every test's time (setup +
call + teardown) and tiers as JSON, which tests/tiers.py tabulates.
"""

from __future__ import annotations

import copy
import inspect
import json
from collections import defaultdict
from functools import cache
from pathlib import Path

import pace
import pytest
from helpers import builtin_dict
from tiers import TIERS  # the markers, declared once (tests/tiers.py)

from trailerflock import scenario as S

MODULES: dict[str, tuple[str, ...]] = {
    "test_distributed.py": ("distributed",),
    "test_crash.py": ("distributed",),
    "test_acl.py": ("distributed",),
    "test_signals.py": ("distributed",),
    "test_record_process.py": ("distributed",),
    "test_realtime.py": ("distributed",),
    "test_ros2_bridge.py": ("distributed",),  # real rclpy and DDS in child processes
    "test_wire_conformance.py": ("distributed",),
    "test_wire_stress.py": ("distributed",),
    "test_startup.py": ("distributed", "network"),
    "test_live_viewer.py": ("distributed", "viewer"),
    "test_deploy.py": ("distributed", "network"),
    "test_protocol_zenoh.py": ("network",),
    "test_notebook.py": ("notebook",),
    "test_notebook_controllers.py": ("notebook",),
    "test_notebook_env.py": ("notebook",),
    "test_study.py": ("slow",),  # its fixtures run studies: 50 s and more in all
}

SOURCE: dict[str, tuple[str, ...]] = {
    "distributed": ("Launch(", "distributed=True", "run_distributed(", '"--distributed"',
                    '"-m", "trailerflock.agents.node"', '"-m", "trailerflock.world.node"',
                    '"-m", "trailerflock.recorder.node"'),
    "network": ("open_session(", "zenoh.open("),
    "notebook": ("execute_notebook(",),
    "viewer": ("need_tool(",),
}  # fmt: skip

FIXTURES: dict[str, tuple[str, ...]] = {"cluster": ("cluster",)}
"""Fixtures whose users are in a tier: test_study.py's Dask scheduler and workers."""

SLOW: tuple[str, ...] = (
    "test_apf.py::test_arrowhead_converges_under_the_defaults",
    "test_apf.py::test_formation_error_decays_without_obstacles",
    "test_apf.py::test_repulsion_keeps_a_robot_off_a_disc_on_its_path",
    "test_apf.py::test_speeds_saturate_below_v_max",
    "test_api.py::test_plot_writes_the_figures",
    "test_api.py::test_sweep_returns_its_rows",
    "test_api.py::test_the_command_line_and_the_recorder_process_stay_light",
    "test_batch.py::test_batch_is_the_agents_bit_for_bit",
    "test_batch.py::test_forwarding_past_the_horizon",
    "test_cli.py::test_plot_writes_the_figures_of_a_run",
    "test_cli.py::test_what_broke_the_launcher_is_one_line_in_distributed_mode",
    "test_compensate.py::test_with_delay_jitter_and_loss_every_agent_replays_the_ideal_flock",
    "test_controllers.py::test_a_sampled_law_stale_overlap_is_no_ending_a_true_contact_is",
    "test_controllers.py::test_cli_controller_flags_errors_are_one_line",
    "test_controllers.py::test_lbcs_through_the_interface_is_bitwise_today",
    "test_env.py::test_compiled_vector_env_is_the_loop_with_endings_and_a_reward_callable",
    "test_env.py::test_others_run_their_laws",
    "test_env.py::test_render_records_each_episode",
    "test_env.py::test_vector_env_is_k_single_envs",
    "test_fastpath.py::test_arrowhead_bitwise[0.0-inflate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.1-compensate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.1-inflate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.2-compensate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.2-inflate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.3-compensate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.3-inflate]",
    "test_fastpath.py::test_arrowhead_bitwise[0.3-predict]",
    "test_fastpath.py::test_each_imperfection_bitwise[compensate-0.2-lag]",
    "test_fastpath.py::test_each_imperfection_bitwise[compensate-0.2-white]",
    "test_fastpath.py::test_each_imperfection_bitwise[inflate-0.1-bias]",
    "test_fastpath.py::test_each_imperfection_bitwise[inflate-0.1-white]",
    "test_fastpath.py::test_failures_bitwise[1-predict-0.5-constraint]",
    "test_fastpath.py::test_failures_bitwise[35-predict-0.2-contact]",
    "test_fastpath.py::test_near_the_target_bitwise[hold-0.0-converged]",
    "test_fastpath.py::test_near_the_target_bitwise[predict-0.0-converged]",
    "test_fastpath.py::test_realistic_without_pose_noise_bitwise",
    "test_fastpath.py::test_should_stop_ends_at_a_chunk",
    "test_fuzz.py::test_a_wrong_type_at_every_key_names_that_key",
    "test_fuzz.py::test_real_processes_never_print_a_traceback",
    "test_fuzz.py::test_targeted_cases_refuse_bad_ids_and_long_expressions",
    "test_fuzz.py::test_the_generator_finds_both_kinds",
    "test_generate.py::test_500_seeds_give_valid_scenarios",
    "test_inprocess.py::test_arrowhead_reaches_target_when_the_paper_says",
    "test_inprocess.py::test_builtin_converges_in_formation",
    "test_inprocess.py::test_cli_inprocess_writes_outputs",
    "test_inprocess.py::test_delay_is_deterministic_and_changes_the_run",
    "test_inprocess_recording.py::test_cli_inprocess_takes_the_fast_path",
    "test_inprocess_recording.py::test_constant_delay_hold_records_the_same",
    "test_inprocess_recording.py::test_imperfect_plant_records_the_same",
    "test_inprocess_recording.py::test_observers_chunked_or_not",
    "test_inprocess_recording.py::test_sigint_mid_run_keeps_every_tick_in_the_recording",
    "test_journal.py::test_sigkill_of_the_writer_keeps_every_tick_flushed_before_it",
    "test_law_margins.py::test_a_recorded_margin_is_what_margin_gives",
    "test_layering.py::test_imports_point_down_the_layers",
    "test_links.py::test_gilbert_elliott_matches_its_stationary_loss_and_burst_length",
    "test_margin.py::test_hold_on_the_arrowhead_has_no_margin",
    "test_margin.py::test_margin_command_prints_a_capped_margin",
    "test_margin.py::test_margin_over_drop_on_the_line",
    "test_plant.py::test_disturbance_streams_white_and_ornstein_uhlenbeck",
    "test_plant_scenario.py::test_bad_plant_flag_in_a_real_distributed_run_starts_nothing",
    "test_plant_zero.py::test_zero_imperfection_is_bitwise_today[arrowhead-zero]",
    "test_plant_zero.py::test_zero_imperfection_is_bitwise_today[column-zero]",
    "test_plant_zero.py::test_zero_imperfection_is_bitwise_today[double_platoon-zero]",
    "test_plant_zero.py::test_zero_imperfection_is_bitwise_today[line-zero]",
    "test_plots.py::test_lyapunov_figure_draws_the_power_and_the_true_derivative",
    "test_plots.py::test_margin_figure",
    "test_plots.py::test_plot_run_short_run_with_scenario_given",
    "test_plots.py::test_plot_run_writes_every_figure",
    "test_recording.py::test_hard_kill_keeps_data_and_repairs",
    "test_recording.py::test_live_stream_to_a_headless_viewer",
    "test_recording.py::test_sigint_half_way_still_verifies",
    "test_recording.py::test_ticks_in_blocks_record_as_one_at_a_time[pieces1]",
    "test_ros2_bridge.py::test_a_node_plays_a3_bit_for_bit[p2p]",
    "test_ros2_bridge.py::test_a_node_plays_a3_bit_for_bit[relay]",
    "test_ros2_bridge.py::test_a_node_plays_a3_free_running",
    "test_ros2_bridge.py::test_a_node_that_never_answers_times_out",
    "test_ros2_bridge.py::test_bridge_bad_input",
    "test_ros2_bridge.py::test_every_tick_on_ros2_equals_the_trajectory",
    "test_ros2_bridge.py::test_killing_a_bridge_that_plays_nobody_ends_nothing",
    "test_ros2_bridge.py::test_killing_the_bridge_that_plays_a3_loses_a3",
    "test_ros2_bridge.py::test_late_subscriber_gets_the_latched_topics",
    "test_ros2_export.py::test_rerun_loads_one_entity_per_robot",
    "test_sweep.py::test_bad_arguments_exit_non_zero_from_the_shell",
    "test_sweep.py::test_row_agrees_with_trailerflock_run_inprocess",
    "test_sweep.py::test_same_seeds_give_identical_csv_bytes",
    "test_sweep.py::test_seeds_apply_only_where_draws_are_made",
    "test_sweep.py::test_small_sweep_writes_one_row_per_combination",
    "test_sweep.py::test_small_sweep_writes_the_figure",
    "test_tiers.py::test_modules_of_a_tier_are_out_of_the_quick_one",
    "test_tiers.py::test_tests_that_launch_runs_are_distributed_wherever_they_are",
    "test_tiers.py::test_the_quick_tier_keeps_the_core_math",
)  # fmt: skip
"""Node ids (under tests/; a name without [params] is all of them) of the tests that took 1 s or
more when the tiers were set (2 cores shared with three other engineers' work, load 4-9), but
for the core math, which stays quick whatever it takes: the golden
digests (test_plant_zero.py, each scenario once), test_gradient.py and test_kernel.py. The
meta tests of test_tiers.py that collect the whole suite are slow too. tests/tiers.py's table
says what to move."""


@cache
def _source(obj: object) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _sources(func: object, depth: int = 2) -> list[str]:
    """`func`'s source and that of the functions of its module it calls, `depth` calls down."""
    texts = [_source(func)]
    code, module = getattr(func, "__code__", None), inspect.getmodule(func)
    if code is None or module is None or depth == 0:
        return texts
    for name in code.co_names:
        callee = getattr(module, name, None)
        mine = inspect.isfunction(callee) and inspect.getmodule(callee) is module
        if mine and callee is not func:
            texts += _sources(callee, depth - 1)
    return texts


def tiers_of(item: pytest.Item) -> set[str]:
    """The tiers of one collected test (see the module docstring)."""
    module = item.path.name
    found = set(MODULES.get(module, ()))
    texts = _sources(getattr(item, "function", None))
    for name, tiers in FIXTURES.items():
        if name in getattr(item, "fixturenames", ()):
            found.update(tiers)
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info else ()):
        for d in defs:
            if getattr(d, "baseid", "").startswith("tests/"):
                texts += _sources(getattr(d.func, "__wrapped__", d.func))
    for tier, needles in SOURCE.items():
        if any(needle in text for text in texts for needle in needles):
            found.add(tier)
    rel = item.nodeid.removeprefix("tests/")
    if any(rel == name or rel.startswith(name + "[") for name in SLOW):
        found.add("slow")
    return found


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--tier-times", metavar="FILE", default=None,
        help="write each test's seconds and tiers as JSON (tests/tiers.py tabulates it)",
    )  # fmt: skip


_TIMES: dict[str, float] = defaultdict(float)
_TIERS: dict[str, list[str]] = {}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        tiers = sorted(tiers_of(item))
        for tier in tiers:
            item.add_marker(getattr(pytest.mark, tier))
        if not tiers and not set(TIERS) & {m.name for m in item.iter_markers()}:
            item.add_marker(pytest.mark.quick)  # in no other tier: `pytest -m quick`
        _TIERS[item.nodeid] = sorted({m.name for m in item.iter_markers()} & set(TIERS))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A module that bounds times with `pace.within` has the machine's pace measured before its
    first test starts, not inside the window a test times."""
    if getattr(getattr(item, "module", None), "within", None) is pace.within:
        pace.slowdown()


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _TIMES[report.nodeid] += report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    path = session.config.getoption("--tier-times")
    if path:
        rows = {nid: {"s": round(s, 3), "tiers": _TIERS.get(nid, [])} for nid, s in _TIMES.items()}
        Path(path).write_text(json.dumps(rows, indent=1))


@pytest.fixture
def arrowhead_dict() -> dict:
    return copy.deepcopy(builtin_dict())


@pytest.fixture(scope="session")
def arrowhead() -> S.Scenario:
    return S.load("arrowhead")
