"""Shared fixtures (scenarios as dicts to mutate, random feasible states) and the test tiers.

Tiers (markers registered in pyproject.toml, commands in docs/testing.md) are given here at
collection, not in each test file: a test is `distributed`, `network`, `notebook` or `viewer`
when its module is listed in MODULES, or when its source, that of a fixture it uses or of a
function of its module they call holds one of SOURCE's strings (a test that launches a run,
opens a Zenoh session, executes a notebook or needs a viewer tool says so in its code); `slow`
when its node id starts with one of SLOW's (tests measured at 5 s or more here: tests/tiers.py
lists them, re-balance from its table). A mark written on a test itself counts too.
`--tier-times FILE` writes every test's time (setup + call + teardown) and tiers as JSON, which
tests/tiers.py tabulates.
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

from trailerflock import scenario as S

TIERS = ("slow", "distributed", "network", "notebook", "viewer")

MODULES: dict[str, tuple[str, ...]] = {
    "test_distributed.py": ("distributed",),
    "test_crash.py": ("distributed",),
    "test_acl.py": ("distributed",),
    "test_signals.py": ("distributed",),
    "test_record_process.py": ("distributed",),
    "test_realtime.py": ("distributed",),
    "test_wire_conformance.py": ("distributed",),
    "test_wire_stress.py": ("distributed",),
    "test_startup.py": ("distributed", "network"),
    "test_live_viewer.py": ("distributed", "viewer"),
    "test_deploy.py": ("distributed", "network"),
    "test_protocol_zenoh.py": ("network",),
    "test_notebook.py": ("notebook",),
    "test_notebook_controllers.py": ("notebook",),
}

SOURCE: dict[str, tuple[str, ...]] = {
    "distributed": ("Launch(", "distributed=True", "run_distributed(", '"--distributed"',
                    '"-m", "trailerflock.agents.node"', '"-m", "trailerflock.world.node"',
                    '"-m", "trailerflock.recorder.node"'),
    "network": ("open_session(", "zenoh.open("),
    "notebook": ("execute_notebook(",),
    "viewer": ("need_tool(",),
}  # fmt: skip

SLOW: tuple[str, ...] = ()
"""Node id prefixes of the tests that took 5 s or more (tests/tiers.py's table)."""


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
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info else ()):
        for d in defs:
            if getattr(d, "baseid", "").startswith("tests/"):
                texts += _sources(getattr(d.func, "__wrapped__", d.func))
    for tier, needles in SOURCE.items():
        if any(needle in text for text in texts for needle in needles):
            found.add(tier)
    rel = item.nodeid
    if any(rel.startswith(prefix) or rel.startswith(f"tests/{prefix}") for prefix in SLOW):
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
        for tier in sorted(tiers_of(item)):
            item.add_marker(getattr(pytest.mark, tier))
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
