"""The delay margins of docs/findings.md ("LbCS against a second law") are what `trailerflock
margin` gives: two of the searches in docs/findings/laws/margins.jsonl, run again through the
command line, give the same margin, the same runs and the recorded columns of the same failure."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from helpers import CLI

JSONL = Path(__file__).resolve().parents[1] / "docs" / "findings" / "laws" / "margins.jsonl"


def recorded(law: str, plant: str, form: str, model: str, cap: int) -> dict:
    for line in JSONL.read_text().splitlines():
        d = json.loads(line)
        if (d["law"], d["plant"], d["scenario"], d["peer_model"], d["max_delay"]) == (
            law, plant, form, model, cap,
        ):  # fmt: skip
            return d
    raise AssertionError(f"no search {law} {plant} {form} {model} cap {cap} in {JSONL}")


@pytest.mark.parametrize(
    "cell", [("apf", "ideal", "line", "hold", 3), ("lbcs", "ideal", "arrowhead", "predict", 3)]
)
def test_a_recorded_margin_is_what_margin_gives(cell):
    want = recorded(*cell)
    args = want["command"].split()
    assert args[0] == "margin" and "--json" not in args
    out = subprocess.run([*CLI, *args, "--json", "-"], capture_output=True, text=True,
                         timeout=600, check=True)  # fmt: skip
    got = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("margin", "capped", "first_fail", "runs"):
        assert got[key] == want[key], key
    # the failing run's row: every recorded column as recorded (a column added since, e.g.
    # path_length_leader, is in `got` only: docs/extending.md §4)
    if want["failure"] is None:
        assert got["failure"] is None
    else:
        assert {k: got["failure"][k] for k in want["failure"]} == want["failure"]
    assert (got.get("controllers") is None) == (cell[0] == "lbcs")
