"""Shared fixtures: scenarios as dicts to mutate, random feasible states."""

from __future__ import annotations

import copy

import pytest
from helpers import builtin_dict

from trailerflock import scenario as S


@pytest.fixture
def arrowhead_dict() -> dict:
    return copy.deepcopy(builtin_dict())


@pytest.fixture(scope="session")
def arrowhead() -> S.Scenario:
    return S.load("arrowhead")
