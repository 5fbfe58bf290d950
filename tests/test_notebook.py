"""examples/delay_study.ipynb runs top to bottom, and its outputs hold the numbers it claims.

The notebook is executed with nbclient on an ipykernel (in a temporary folder, so its runs/
goes there); its printed table is parsed and compared, row for row, with independent
in-process runs of the same settings, and the claims of its closing text are checked.
"""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from helpers import cell_problems, execute_notebook, stream_text  # noqa: E402

pytest.importorskip("pandas")

from trailerflock import scenario as S  # noqa: E402
from trailerflock.experiment import inprocess  # noqa: E402

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "delay_study.ipynb"
DELAYS = (0.0, 0.2, 0.5)
HEADER = "delay_s outcome t_end_s t_converge_s min_clear_robot_m min_clear_obstacle_m"


def _row(d: float, summary: dict) -> list[str]:
    """The table row as the notebook prints it, split on whitespace."""
    t_conv = f"{summary['t_end']:.1f}" if summary["outcome"] == "converged" else "-"
    return [
        f"{d:.1f}",
        summary["outcome"],
        f"{summary['t_end']:.1f}",
        t_conv,
        f"{summary['min_clearance_robot']:.4f}",
        f"{summary['min_clearance_obstacle']:.4f}",
    ]


_texts = stream_text


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    work = tmp_path_factory.mktemp("notebook")
    return execute_notebook(NOTEBOOK, work), work


def test_every_cell_ran_without_error(executed):
    nb, _ = executed
    problems = cell_problems(nb)
    assert not problems, problems


def test_table_matches_independent_runs(executed):
    nb, work = executed
    table = next(_texts(c) for c in nb.cells if _texts(c).startswith("delay_s"))
    lines = table.strip().splitlines()
    assert " ".join(lines[0].split()) == HEADER
    printed = {float(line.split()[0]): line.split() for line in lines[1:]}
    assert sorted(printed) == list(DELAYS)
    base = S.load("line")
    for d in DELAYS:
        summary = inprocess.run(base.with_comm(delay=d, peer_model="predict")).summary
        assert printed[d] == _row(d, summary), d
    assert len(list((work / "runs").iterdir())) == len(DELAYS), "one folder per run"


def test_closing_claims_hold(executed):
    """No delay: converged. 0.2 and 0.5 s: ended near t = 500 s without converging."""
    nb, _ = executed
    table = next(_texts(c) for c in nb.cells if _texts(c).startswith("delay_s"))
    rows = {float(r.split()[0]): r.split() for r in table.strip().splitlines()[1:]}
    assert rows[0.0][1] == "converged" and rows[0.0][3] != "-"
    for d in (0.2, 0.5):
        assert rows[d][1] != "converged" and rows[d][3] == "-"
        assert 400.0 < float(rows[d][2]) < 600.0
        assert float(rows[d][2]) < float(rows[0.0][2])
    reasons = next(_texts(c) for c in nb.cells if _texts(c).startswith("delay 0.2 s:"))
    assert "delay 0.5 s:" in reasons and "robot" in reasons


def test_figure_is_shown(executed):
    nb, _ = executed
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) == 1
    assert len(images[0]["data"]["image/png"]) > 10_000
