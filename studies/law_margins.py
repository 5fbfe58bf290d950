"""The delay margins of LbCS against the second law (apf) on the four formations (docs/findings.md,
"LbCS against a second law").

    python studies/law_margins.py [--laws lbcs,apf] [--plants ideal,mild] [--jobs 1]
        [--models hold,predict,compensate] [--max-delay 3] [--capped]

For every law x plant x formation x peer model it runs

    trailerflock margin FORMATION --controller LAW --peer-model M --max-delay D --t-max 800 \\
        --accept-t-max [--plant mild] --jobs N

(the settings of the earlier margins, docs/findings.md "Delay margins", with D = 3) and appends
its JSON line to docs/findings/laws/margins.jsonl, skipping searches the file holds already
(resumable). `--capped` runs only the cells whose largest search so far reached its cap (to
raise the cap where a margin was not found). Then it writes the table (margins.md: each cell's
search with the largest cap) and the figure (margins.png).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

FORMATIONS = ("arrowhead", "double_platoon", "line", "column")
MODELS = ("hold", "predict", "compensate")
OUT = Path(__file__).resolve().parents[1] / "docs" / "findings" / "laws"
JSONL = OUT / "margins.jsonl"


def key(law: str, plant: str, form: str, model: str) -> tuple[str, str, str, str]:
    return (law, plant, form, model)


def done() -> dict[tuple, dict[int, dict]]:
    """cell -> max_delay -> the search's JSON line."""
    out: dict[tuple, dict[int, dict]] = {}
    if JSONL.exists():
        for line in JSONL.read_text().splitlines():
            d = json.loads(line)
            cell_key = key(d["law"], d["plant"], d["scenario"], d["peer_model"])
            out.setdefault(cell_key, {})[int(d["max_delay"])] = d
    return out


def best(have: dict) -> dict[tuple, dict]:
    """Each cell's search with the largest cap."""
    return {k: v[max(v)] for k, v in have.items()}


def run_one(law: str, plant: str, form: str, model: str, jobs: int, cap: int) -> dict:
    cmd = [sys.executable, "-m", "trailerflock.experiment.cli", "margin", form,
           "--controller", law, "--peer-model", model, "--max-delay", str(cap), "--t-max",
           "800", "--accept-t-max", "--jobs", str(jobs), "--json", "-"]  # fmt: skip
    if plant != "ideal":
        cmd += ["--plant", plant]
    t0 = time.time()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d.update(law=law, plant=plant, max_delay=cap, command=" ".join(cmd[3:-2]),
             wall_total=time.time() - t0)  # fmt: skip
    return d


def cell(d: dict | None) -> str:
    if d is None:
        return "-"
    if d["margin"] < 0:
        return "none"
    return f"≥ {d['margin']}" if d["capped"] else str(d["margin"])


def plotted(d: dict | None) -> float:
    return float("nan") if d is None else float(d["margin"])


def table(results: dict, laws, plants) -> str:
    lines = []
    for plant in plants:
        lines.append(f"\n{plant} robots: delay margin in ticks of 0.1 s (≥: every delay up to the"
                     " search's cap succeeded)\n")  # fmt: skip
        head = "| formation | " + " | ".join(f"{law} {m}" for law in laws for m in MODELS) + " |"
        lines += [head, "|" + "---|" * (1 + len(laws) * len(MODELS))]
        for form in FORMATIONS:
            row = [cell(results.get(key(law, plant, form, m))) for law in laws for m in MODELS]
            lines.append(f"| {form} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def figure(results: dict, laws, plants) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(plants), figsize=(6 * len(plants), 4), squeeze=False)
    width = 0.8 / (len(laws) * len(MODELS))
    for ax, plant in zip(axes[0], plants, strict=True):
        for a, law in enumerate(laws):
            for b, m in enumerate(MODELS):
                vals = [plotted(results.get(key(law, plant, form, m))) for form in FORMATIONS]
                pos = [i + (a * len(MODELS) + b - 2.5) * width for i in range(len(FORMATIONS))]
                bars = [v + 1 for v in vals]  # none (-1) as 0 height
                ax.bar(pos, bars, width, label=f"{law} {m}", hatch="//" if law != "lbcs" else "")
        ax.set_xticks(range(len(FORMATIONS)), FORMATIONS)
        top = int(max([d["margin"] for d in results.values()] + [3]))
        ax.set_yticks(range(top + 2), ["none", *map(str, range(top + 1))])
        ax.set_title(f"delay margin, {plant} robots")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(OUT / "margins.png", dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laws", default="lbcs,apf")
    ap.add_argument("--plants", default="ideal,mild")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--formations", default=",".join(FORMATIONS))
    ap.add_argument("--max-delay", type=int, default=3)
    ap.add_argument("--capped", action="store_true", help="only cells whose search hit its cap")
    ap.add_argument("--report", action="store_true", help="only write the table and the figure")
    args = ap.parse_args()
    laws, plants = args.laws.split(","), args.plants.split(",")
    OUT.mkdir(parents=True, exist_ok=True)
    have = done()
    cells = [key(law, plant, form, m) for law in laws for plant in plants
             for form in args.formations.split(",") for m in args.models.split(",")]  # fmt: skip
    for k in [] if args.report else cells:
        runs = have.get(k, {})
        if args.max_delay in runs:
            continue
        if args.capped and not (runs and runs[max(runs)]["capped"] and max(runs) < args.max_delay):
            continue
        d = run_one(*k, args.jobs, args.max_delay)
        with open(JSONL, "a") as fh:
            fh.write(json.dumps(d) + "\n")
        have.setdefault(k, {})[args.max_delay] = d
        print(f"{' '.join(k)} (cap {args.max_delay}): {cell(d)} ({d['wall']:.0f} s)", flush=True)
    results = best(have)
    all_laws = sorted({k[0] for k in results}, key=lambda x: (x != "lbcs", x))
    (OUT / "margins.md").write_text(table(results, all_laws, plants))
    figure(results, all_laws, plants)
    print(table(results, all_laws, plants))


if __name__ == "__main__":
    main()
