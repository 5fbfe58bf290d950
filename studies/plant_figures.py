"""Figures and tables of the imperfect-robot findings, from the JSON lines of plant_findings.py.

    python studies/plant_figures.py [--data docs/findings/plant]

Writes ablation.png (each part of the realistic profile alone, per formation and peer model:
who fails, how, when) and margins.png (delay margins with the tolerated parts of the profile;
the largest disturbance std at delay 0 and 1 tick), and prints the markdown tables of
docs/findings.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FORMATIONS = ("arrowhead", "double_platoon", "line", "column")
MODELS = ("hold", "predict", "compensate", "inflate")
PARTS = ("none", "disturbance", "gain", "saturation", "lag", "lengths", "pose_noise", "all")
OK = ("t_max", "converged")
COLOURS = {"ok": "#2ca02c", "contact": "#d62728", "constraint": "#ff7f0e",
           "prediction": "#9467bd", "not_finite": "#7f7f7f"}  # fmt: skip


def lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]


def who(r: dict) -> str:
    what = r.get("constraint") or r.get("bodies") or ""
    return f"{r['outcome']} {r['robots']} {what} t={r['t_end']:.0f}".strip()


def ablation_table(rows: list[dict]) -> str:
    cell = {(r["formation"], r["peer_model"], r["part"]): r for r in rows}
    head = "| formation | model | " + " | ".join(PARTS) + " |"
    out = [head, "|" + "---|" * (len(PARTS) + 2)]
    for f in FORMATIONS:
        for m in MODELS:
            vals = []
            for p in PARTS:
                r = cell.get((f, m, p))
                if r is None:
                    vals.append("")
                elif r["outcome"] in OK:
                    vals.append("ok")
                else:
                    what = (r.get("constraint") or r.get("bodies") or "").replace("|", "\\|")
                    vals.append(f"{r['outcome']} {r['robots']} {what} t={r['t_end']:.0f}")
            out.append(f"| {f} | {m} | " + " | ".join(vals) + " |")
    return "\n".join(out)


def ablation_figure(rows: list[dict], path: Path) -> None:
    cell = {(r["formation"], r["peer_model"], r["part"]): r for r in rows}
    keys = [(f, m) for f in FORMATIONS for m in MODELS]
    fig, ax = plt.subplots(figsize=(12, 0.42 * len(keys) + 1.5))
    for y, (f, m) in enumerate(keys):
        for x, p in enumerate(PARTS):
            r = cell.get((f, m, p))
            if r is None:
                continue
            kind = "ok" if r["outcome"] in OK else r["outcome"]
            ax.add_patch(plt.Rectangle((x, y), 0.96, 0.9, color=COLOURS.get(kind, "#333")))
            text = "ok" if kind == "ok" else f"{r['robots']}\nt={r['t_end']:.0f}"
            ax.text(x + 0.48, y + 0.45, text, ha="center", va="center", fontsize=6.5,
                    color="white")  # fmt: skip
    ax.set_xlim(0, len(PARTS))
    ax.set_ylim(len(keys), 0)
    ax.set_xticks(np.arange(len(PARTS)) + 0.48, PARTS, rotation=20)
    ax.set_yticks(np.arange(len(keys)) + 0.45, [f"{f} / {m}" for f, m in keys], fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in COLOURS.values()]
    ax.legend(handles, list(COLOURS), ncol=5, loc="upper center", bbox_to_anchor=(0.5, 1.07),
              fontsize=8, frameon=False)  # fmt: skip
    ax.set_title("Each part of the realistic profile alone, delay 0, t <= 800 s", pad=28)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def margin_text(r: dict) -> str:
    if r["margin"] is None or (isinstance(r["margin"], (int, float)) and r["margin"] < 0):
        return "none"
    sign = "≥ " if r.get("capped") else ""
    return f"{sign}{r['margin']:.3g}" if r["knob"] != "delay" else f"{sign}{int(r['margin'])}"


def pair_table(rows: list[dict], key: str, head: tuple[str, str]) -> list[str]:
    """One line per (formation, model): the margin at key = 0 and at key = 0.1."""
    out = [f"| formation | model | {head[0]} | {head[1]} |", "|---|---|---|---|"]
    cell = {(r["formation"], r["peer_model"], r[key]): r for r in rows}
    for f in FORMATIONS:
        for m in MODELS:
            a, b = cell.get((f, m, 0.0)), cell.get((f, m, 0.1))
            if a or b:
                out.append(f"| {f} | {m} | {margin_text(a) if a else ''} |"
                           f" {margin_text(b) if b else ''} |")  # fmt: skip
    return out


def margins_tables(delay: list[dict], dist: list[dict]) -> str:
    out = pair_table(delay, "drop", ("delay margin, no loss", "10 % loss"))
    out += ["", *pair_table(dist, "delay_s", ("largest std, delay 0", "delay 1 tick"))]
    return "\n".join(out)


def margins_figure(delay: list[dict], dist: list[dict], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4))
    for ax, rows, key, title, stub in (
        (axes[0], delay, "drop", "delay margin [ticks of 0.1 s], mild profile; hatched: 10 % loss",
         0.06),
        (axes[1], dist, "delay_s", "largest disturbance std [m/s², rad/s²]; hatched: 1 tick delay",
         0.002),
    ):  # fmt: skip
        models = [m for m in MODELS if any(r["peer_model"] == m for r in rows)]
        width = 0.8 / max(1, len(models))
        cell = {(r["formation"], r["peer_model"], r[key]): r for r in rows}
        top = max([r["margin"] or 0 for r in rows] + [stub])
        for k, m in enumerate(models):
            for j, v in enumerate((0.0, 0.1)):
                for i, f in enumerate(FORMATIONS):
                    r = cell.get((f, m, v))
                    if r is None:
                        continue
                    got = r["margin"]
                    x = i + (k - len(models) / 2 + 0.5) * width + (j - 0.5) * width / 2
                    none = got is None or got < 0
                    h = stub if none or got == 0 else got
                    ax.bar(x, h, width / 2, color="white" if none else plt.cm.tab10(k),
                           edgecolor=plt.cm.tab10(k), hatch="//" if j else "",
                           alpha=1.0 if j == 0 else 0.6,
                           label=f"{m}" if (i == 0 and j == 0) else None)  # fmt: skip
                    text = "none" if none else margin_text(r)
                    ax.text(x, h + top * 0.02, text, ha="center", va="bottom", fontsize=6,
                            rotation=90)  # fmt: skip
        ax.set_xticks(range(len(FORMATIONS)), FORMATIONS)
        ax.set_ylim(0, top * 1.35)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, ncol=len(models), loc="upper left")
    fig.suptitle("Imperfect robots: margins with no failure up to t = 800 s (white bars: none)",
                 fontsize=11)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("docs/findings/plant"))
    a = ap.parse_args()
    abl = lines(a.data / "ablation.jsonl")
    if abl:
        ablation_figure(abl, a.data / "ablation.png")
        print(ablation_table(abl), "\n")
    full = lines(a.data / "delay.jsonl")
    mild = lines(a.data / "delay_mild.jsonl")
    dist = lines(a.data / "disturbance.jsonl")
    if full:
        print("full profile:\n" + margins_tables(full, []).split("\n\n")[0], "\n")
    if mild or dist:
        margins_figure(mild, dist, a.data / "margins.png")
        print("mild profile, disturbance:\n" + margins_tables(mild, dist))


if __name__ == "__main__":
    main()
