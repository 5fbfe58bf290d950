"""The guide keeps up with the code: its list of run endings is `world.rules.OUTCOMES`."""

from __future__ import annotations

import re
from pathlib import Path

from trailerflock.world.rules import OUTCOMES

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "running.md"
HEADING = "A run ends with one `outcome` (`world/rules.OUTCOMES`):"


def readme_outcomes() -> list[tuple[str, str]]:
    """(name, words) of each `- \\`name\\`: words` item of the list under HEADING."""
    lines = GUIDE.read_text().splitlines()
    assert HEADING in lines, f"docs/running.md has no line {HEADING!r}"
    items = []
    for line in lines[lines.index(HEADING) + 1 :]:
        if not line.strip() and not items:
            continue  # the blank line before the list
        if not line.startswith("- "):
            break
        m = re.fullmatch(r"- `([a-z_]+)`: (\S.*)", line)
        assert m, f"docs/running.md outcome item not `- \\`name\\`: words`: {line!r}"
        items.append((m[1], m[2]))
    return items


def test_readme_lists_every_outcome_in_order_each_with_words():
    items = readme_outcomes()
    assert [name for name, _ in items] == list(OUTCOMES)
    assert all(len(words.split()) >= 3 for _, words in items), items
