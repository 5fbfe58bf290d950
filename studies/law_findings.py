"""The tables of docs/findings.md "LbCS against a second law", from the sweeps in
docs/findings/laws/ (`sweep-LAW-PLANT[-MORE]-FORMATION/sweep.csv`, made by the commands in
docs/findings.md) and the margin searches (margins.jsonl, studies/law_margins.py).

    python studies/law_findings.py            # prints the Markdown tables
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

HERE = Path(__file__).resolve().parents[1] / "docs" / "findings" / "laws"
FORMATIONS = ("arrowhead", "double_platoon", "line", "column")
OK = ("converged", "t_max")


def sweep(law: str, plant: str, form: str) -> list[dict]:
    """The rows of every sweep of (law, plant, formation): sweep-LAW-PLANT[EXTRA]-FORMATION."""
    rows: list[dict] = []
    for path in sorted(HERE.glob(f"sweep-{law}-{plant}*-{form}/sweep.csv")):
        with open(path) as fh:
            rows += list(csv.DictReader(fh))
    return rows


def ticks(row: dict) -> int:
    return int(round(float(row["delay"]) / 0.1))


def margin_of(rows: list[dict]) -> tuple[str, str, dict | None]:
    """(margin: the largest D such that every delay 0..D ends without failure, the pattern of
    outcomes by delay, the first failing row)."""
    rows = sorted(rows, key=ticks)
    marks = "".join("." if r["outcome"] in OK else r["outcome"][0].upper() for r in rows)
    first = next((r for r in rows if r["outcome"] not in OK), None)
    if first is None:
        return f"≥ {ticks(rows[-1])}", marks, None
    d = ticks(first) - 1
    return ("none" if d < 0 else str(d)), marks, first


def where(r: dict) -> str:
    who = r["contact_robots"] or "?"
    what = r["contact_constraint"] or (r["contact_bodies"] or "")
    return (f"{r['outcome']} at {ticks(r)} ticks: {who} ({what}) at t = {float(r['t_end']):.1f},"
            f" ({float(r['contact_x']):.1f}, {float(r['contact_y']):.1f})")  # fmt: skip


def main() -> None:
    for plant in ("ideal", "mild"):
        print(f"\n{plant} robots, delays 0..10 ticks of 0.1 s; '.' no failure up to t = 800,"
              " C contact, P prediction, K constraint\n")  # fmt: skip
        print("| formation | law | peer model | margin | outcomes at 0, 1, ..., 10 ticks |")
        print("|---|---|---|---|---|")
        firsts = []
        for form in FORMATIONS:
            for law in ("lbcs", "apf"):
                rows = sweep(law, plant, form)
                for model in ("hold", "predict"):
                    mine = [r for r in rows if r["peer_model"] == model]
                    if not mine:
                        continue
                    m, marks, first = margin_of(mine)
                    marks = marks.replace("N", "K")  # not_finite never seen; keep C/P/K
                    print(f"| {form} | {law} | {model} | {m} | `{marks}` |")
                    if first is not None:
                        firsts.append(f"- {form}, {law}, {model}: {where(first)}")
        print()
        print("\n".join(firsts))
    print("\nmargin searches (margins.jsonl): law plant formation model cap -> margin")
    for line in (HERE / "margins.jsonl").read_text().splitlines():
        d = json.loads(line)
        m = "none" if d["margin"] < 0 else (f"≥ {d['margin']}" if d["capped"] else d["margin"])
        print(f"  {d['law']} {d['plant']} {d['scenario']} {d['peer_model']} cap {d['max_delay']}"
              f" -> {m}  runs {d['runs']}")  # fmt: skip


if __name__ == "__main__":
    main()
