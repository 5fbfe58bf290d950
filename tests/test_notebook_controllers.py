"""examples/controllers.ipynb runs top to bottom, and what it prints is what independent runs
give: the law of its own in A3 (in-process and distributed, bit for bit), the broken law's
ending, and the LbCS-against-apf table its closing text sums up."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from helpers import cell_problems, execute_notebook, stream_text  # noqa: E402

from trailerflock import scenario as S  # noqa: E402
from trailerflock.agents.controllers import ControllerSpec  # noqa: E402
from trailerflock.experiment import inprocess  # noqa: E402

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "controllers.ipynb"
FORMATIONS = ("arrowhead", "double_platoon", "line", "column")


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    work = tmp_path_factory.mktemp("notebook")
    nb = execute_notebook(NOTEBOOK, work, timeout=900)
    out = "\n".join(stream_text(c) for c in nb.cells if c.cell_type == "code")
    return nb, work, out


def test_every_cell_ran(executed):
    nb, work, out = executed
    problems = cell_problems(nb)
    assert not problems, problems
    assert (work / "line_lbcs_vs_apf.png").stat().st_size > 10_000


def test_the_law_of_its_own_and_the_broken_one(executed):
    _, _, out = executed
    assert "'A3': 'mylaws:Cruise(k=0.5)'" in out
    assert "distributed: t_max at t = 150.0" in out and "bitwise equal: True" in out
    lines = out.splitlines()
    i = lines.index("controller_error")
    assert lines[i + 1].startswith("robot A3's controller mylaws:Broken(k=0.5, after=5.0) raised")
    assert "ZeroDivisionError" in lines[i + 1] and lines[i + 2] == "ticks kept: 50 last t = 5.0"


def test_the_table_is_what_independent_runs_give_and_the_text_says_so(executed):
    nb, _, out = executed
    rows = {}
    for line in out.splitlines():
        m = re.fullmatch(r"(\w+)\s+(lbcs|apf)\s+(\w+)\s+([\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)", line)
        if m:
            rows[m[1], m[2]] = (m[3], float(m[4]), float(m[5]))
    assert set(rows) == {(f, law) for f in FORMATIONS for law in ("lbcs", "apf")}
    for (name, law), (outcome, t_end, clear) in rows.items():
        sc = S.load(name).with_comm(delay=0.2, peer_model="hold")
        if law == "apf":
            sc = sc.with_controllers({"*": ControllerSpec("apf")})
        s = inprocess.run(sc).summary
        assert (outcome, t_end) == (s["outcome"], round(s["t_end"], 1)), (name, law)
        assert clear == round(s["min_clearance_robot"], 4)
    text = nb.cells[-1].source
    assert "LbCS ends in `contact` on the arrowhead, the\n  double platoon and the column" in text
    lbcs = [rows[f, "lbcs"][0] for f in FORMATIONS]
    assert lbcs == ["contact", "contact", "converged", "contact"]
    assert "converges\n  only on the line (at t = 3511 s)" in text
    assert round(rows["line", "lbcs"][1]) == 3511
    assert all(rows[f, "apf"][0] == "converged" for f in FORMATIONS)
    lo, hi = (float(x) for x in re.search(r"within (\d+)–(\d+) s", text).groups())
    assert all(lo <= rows[f, "apf"][1] <= hi + 0.5 for f in FORMATIONS)
