"""The paper's figures from a run folder: `plot_run(DIR)` reads DIR/trajectory.npz and writes PNGs.

    workspace.png     Fig. 4-7: obstacles, target, trails, formation snapshots at the start,
                      when the formation is achieved, at each split and rejoin, and at the end
    lyapunov.png      Fig. 8: L(t), and dL/dt (numeric) against -Σ(δ1 v² + δ2 ω1² + δ3 ω2²);
                      with the power P the imperfections fed into L (trajectory.npz `power`,
                      model.md §9) also P and -Σδ + P, the true motion's dL/dt
    speeds.png        Fig. 9: v of A1, A2 and A6
    sigma_leader.png  Fig. 10: σ1, σ2, σ3 of the leader A1
    headings.png      Fig. 11: θ1 of every robot

Every figure is 1600 x 1000 px (Agg backend). Runs longer than 200 s get a log time axis, so the
start transient and the split/rejoin both show. Split and rejoin come from `events`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..recorder.palette import PALETTE
from ..scenario import Scenario, load
from ..world import events as ev

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from ..agents.params import FlockParams

SIZE_IN, DPI = (16.0, 10.0), 100
LOG_TIME_AFTER = 200.0  # seconds: longer runs get a log time axis
EVENT_TEXT = {
    "start": "Initial configuration",
    ev.FORMED: "Desired formation is achieved",
    ev.SPLIT: "The flock splits",
    ev.REJOIN: "The flock rejoins",
    "end": "Final configuration",
}


def color(i: int) -> str:
    """Robot i's colour, the same as in the recording."""
    r, g, b = PALETTE[i % len(PALETTE)]
    return f"#{r:02x}{g:02x}{b:02x}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": 15,
            "axes.titlesize": 18,
            "axes.labelsize": 16,
            "legend.fontsize": 14,
            "axes.grid": True,
            "axes.titlepad": 22,
            "grid.alpha": 0.3,
        }
    )
    return plt


def plot_run(directory: Path, scenario: Scenario | None = None) -> list[Path]:
    """Write the PNGs into `directory` (see the module docstring); return their paths."""
    directory = Path(directory)
    data = np.load(directory / "trajectory.npz")
    sc = scenario if scenario is not None else load(directory / "scenario.toml")
    t, state = np.asarray(data["t"], float), np.asarray(data["state"], float)
    sigma, L = np.asarray(data["sigma"], float), np.asarray(data["lyapunov"], float)
    P = np.asarray(data["power"], float) if "power" in data.files else None
    p = sc.flock_params()
    events = ev.detect_split_rejoin(t, state, p)
    outcome = ""
    summary = directory / "summary.json"
    if summary.exists():
        outcome = str(json.loads(summary.read_text()).get("outcome", ""))
    plt = _pyplot()
    out = []
    for name, draw in (
        ("workspace", lambda ax: _workspace(ax, sc, p, t, state, events, outcome)),
        ("lyapunov", None),
        ("speeds", lambda ax: _speeds(ax, sc, t, state, events)),
        ("sigma_leader", None),
        ("headings", lambda ax: _headings(ax, sc, t, state, events)),
    ):
        fig = plt.figure(figsize=SIZE_IN, dpi=DPI)
        if name == "lyapunov":
            _lyapunov(fig, p, t, state, L, events, P)
        elif name == "sigma_leader":
            _sigma_leader(fig, sc, t, sigma, events)
        else:
            draw(fig.add_subplot())
        fig.tight_layout()
        path = directory / f"{name}.png"
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
        out.append(path)
    return out


# ---------------------------------------------------------------- time plots


def _time_axis(ax: Axes, t: np.ndarray, events: list[tuple[int, str]]) -> slice:
    """Log time axis for long runs (skipping t = 0), event markers; the rows to plot."""
    rows = slice(None)
    if t[-1] > LOG_TIME_AFTER:
        ax.set_xscale("log")
        rows = slice(1, None)
        ax.set_xlim(t[1], t[-1])
    else:
        ax.set_xlim(t[0], t[-1])
    for k, kind in events:
        if kind in (ev.SPLIT, ev.REJOIN):
            ax.axvline(t[k], color="0.4", ls=":", lw=1.5)
            ax.annotate(
                kind,
                (t[k], 1.0),
                xycoords=("data", "axes fraction"),
                ha="center",
                va="bottom",
                fontsize=12,
                color="0.3",
            )
    ax.set_xlabel("time t (s)" + (", log scale" if rows.start else ""))
    return rows


def _lyapunov(fig, p: FlockParams, t, state, L, events, P=None) -> None:
    """L(t) on top; below, dL/dt: numeric, the ideal closed loop's -Σδ (mean over each tick)
    and, given P (power[k] over the tick from t_k), P and -Σδ + P at each tick's start."""
    top, bottom = fig.subplots(2, 1, sharex=True)
    rows = _time_axis(top, t, events)
    _time_axis(bottom, t, events)
    top.plot(t[rows], L[rows], color=color(0), lw=2.5, label="L(t)")
    top.set_ylabel("Lyapunov function L")
    top.set_xlabel("")
    top.set_title("Fig. 8: the Lyapunov function and its time derivative")
    top.set_ylim(bottom=0)
    top.legend(loc="upper right")
    d1, d2, d3 = p.delta
    loss = (d1 * state[:, :, 4] ** 2 + d2 * state[:, :, 5] ** 2 + d3 * state[:, :, 6] ** 2).sum(1)
    theory = -0.5 * (loss[1:] + loss[:-1])  # mean over each tick
    numeric = np.diff(L) / np.diff(t)
    tm = t[1:]
    bottom.plot(tm, numeric, color=color(0), lw=3.5, alpha=0.7, label="dL/dt, numeric (ΔL/Δt)")
    bottom.plot(
        tm,
        theory,
        color=color(3),
        lw=1.5,
        ls="--",
        label="−Σ(δ1 v² + δ2 ω1² + δ3 ω2²), mean over the tick",
    )
    if P is not None and P.shape[0] > 1:
        start = slice(1 if t[-1] > LOG_TIME_AFTER else 0, -1)  # t_k of each tick (not 0 on log)
        ts, Ps = t[start], P[start]
        bottom.plot(ts, Ps, color=color(1), lw=1.5, label="P, power fed in (at the tick's start)")
        bottom.plot(ts, Ps - loss[start], color=color(2), lw=1.5, ls="-.",
                    label="−Σ(δ1 v² + δ2 ω1² + δ3 ω2²) + P, at the tick's start")  # fmt: skip
    bottom.set_yscale("symlog", linthresh=max(1e-3, float(np.abs(numeric[-1])) * 10 or 1e-3))
    bottom.set_ylabel("dL/dt (symlog)")
    bottom.legend(loc="lower right")


def _chosen(sc: Scenario) -> list[int]:
    """A1, A2 and A6 as in the paper's Fig. 9 (A1, A2 and the last robot in smaller flocks)."""
    n = sc.n
    return sorted({0, min(1, n - 1), 5 if n > 5 else n - 1})


def _speeds(ax: Axes, sc: Scenario, t, state, events) -> None:
    rows = _time_axis(ax, t, events)
    for i in _chosen(sc):
        ax.plot(t[rows], state[rows, i, 4], color=color(i), lw=2.2, label=f"v of {sc.ids[i]}")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("translational speed v")
    ax.set_title("Fig. 9: translational speeds")
    ax.legend(loc="upper right")


def _sigma_leader(fig, sc: Scenario, t, sigma, events) -> None:
    axes = fig.subplots(3, 1, sharex=True)
    names = ("σ11 (acceleration)", "σ12 (tractor angular accel.)", "σ13 (trailer angular accel.)")
    late = t >= min(1.0, t[-1] / 2)  # the first second holds the start kick
    for j, ax in enumerate(axes):
        rows = _time_axis(ax, t, events)
        ax.plot(t[rows], sigma[rows, 0, j], color=color(j), lw=2)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_ylabel(names[j].split(" ")[0])
        ax.set_title(names[j], fontsize=14, loc="left")
        if j < 2:
            ax.set_xlabel("")
        span = float(np.abs(sigma[late, 0, j]).max()) * 1.15 or 1.0
        ax.set_ylim(-span, span)
        peak = float(np.abs(sigma[:, 0, j]).max())
        if peak > span:
            ax.text(
                0.01,
                0.06,
                f"(clipped: |σ| reaches {peak:.3g} before t = {t[late][0]:g} s)",
                transform=ax.transAxes,
                ha="left",
                fontsize=12,
                color="0.35",
            )
    fig.suptitle(f"Fig. 10: acceleration controls of the leader {sc.ids[0]}", fontsize=18)


def _headings(ax: Axes, sc: Scenario, t, state, events) -> None:
    rows = _time_axis(ax, t, events)
    for i, rid in enumerate(sc.ids):
        ax.plot(t[rows], state[rows, i, 2], color=color(i), lw=2, label=f"θ1 of {rid}")
    ax.set_ylabel("tractor heading θ1 (rad)")
    ax.set_title("Fig. 11: orientations of the first body (tractor) of every robot")
    ax.legend(loc="lower left", ncol=2)


# ---------------------------------------------------------------- workspace


def _outline(centre: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    u = np.array([np.cos(heading), np.sin(heading)])
    nrm = np.array([-u[1], u[0]])
    corners = [(1, 1), (1, -1), (-1, -1), (-1, 1), (1, 1)]
    return np.array([centre + a * length / 2 * u + b * width / 2 * nrm for a, b in corners])


def _box(s: np.ndarray, p: FlockParams) -> np.ndarray:
    """[xmin, ymin, xmax, ymax] of the flock's protective discs at state s (n, 7)."""
    b = ev.bodies(s, p).reshape(-1, 2)
    r = max(p.radii)
    return np.concatenate([b.min(axis=0) - r, b.max(axis=0) + r])


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])


def snapshots(t, state, p: FlockParams, events) -> list[tuple[int, str]]:
    """Ticks to draw [(k, kind)]: start, formed, splits, rejoins (at most 3 pairs), end.

    "formed" and "rejoin" are states that last, so their snapshot moves forward (until the next
    event) to the first tick where it no longer overlaps the previous snapshot, if there is one.
    """
    K = len(t)
    picks: list[tuple[int, str]] = [(0, "start")]
    marks = [e for e in events if e[1] == ev.FORMED][:1]
    marks += [e for e in events if e[1] in (ev.SPLIT, ev.REJOIN)][:6]
    marks.sort()
    for j, (k, kind) in enumerate(marks):
        stop = marks[j + 1][0] if j + 1 < len(marks) else K - 1
        if kind in (ev.FORMED, ev.REJOIN):
            prev = _box(state[picks[-1][0]], p)
            step = max(1, (stop - k) // 400)
            clear = (kk for kk in range(k, stop, step) if not _overlap(_box(state[kk], p), prev))
            k = next(clear, k)
        picks.append((k, kind))
    if picks[-1][0] != K - 1:
        picks.append((K - 1, "end"))
    return picks


def _label_place(
    box: np.ndarray, sc: Scenario, taken: list[tuple[float, ...]], prefer_above: bool
) -> tuple[float, float, str]:
    """(x, y, va) for a snapshot's caption: above or below its box, clear of the obstacles and
    of the captions already placed (`taken`, rectangles x0, y0, x1, y1, appended to)."""
    x, half_w, height = (box[0] + box[2]) / 2, 7.0, 4.0
    blocks = [
        (o.x - o.radius, o.y - o.radius, o.x + o.radius, o.y + o.radius) for o in sc.obstacles
    ] + taken

    def clear(y0: float, y1: float) -> bool:
        return all(
            not (b[2] > x - half_w and b[0] < x + half_w and b[3] > y0 and b[1] < y1)
            for b in blocks
        )

    tries = []
    for step in range(8):
        up, down = box[3] + 1.0 + 3 * step, box[1] - 1.0 - 3 * step
        pair = [(up, "bottom", up, up + height), (down, "top", down - height, down)]
        tries += pair if prefer_above else pair[::-1]
    y, va, y0, y1 = next((c for c in tries if clear(c[2], c[3])), tries[0])
    taken.append((x - half_w, y0, x + half_w, y1))
    return x, y, va


def _workspace(ax: Axes, sc: Scenario, p: FlockParams, t, state, events, outcome: str) -> None:
    from matplotlib.patches import Circle, Polygon

    ax.set_aspect("equal", adjustable="datalim")
    for j, o in enumerate(sc.obstacles):
        ax.add_patch(Circle((o.x, o.y), o.radius, fc="0.8", ec="0.35", lw=2, zorder=2))
        ax.text(o.x, o.y, f"FO {j + 1}", ha="center", va="center", fontsize=13, zorder=3)
    tg = sc.target
    ax.add_patch(Circle((tg.x, tg.y), tg.radius, fc="#fde9a9", ec="#e6ab02", lw=2, zorder=2))
    ax.annotate(
        "Target",
        (tg.x, tg.y - tg.radius),
        xytext=(0, -28),
        textcoords="offset points",
        ha="center",
        fontsize=13,
        arrowprops={"arrowstyle": "-", "color": "0.4"},
    )
    for i, rid in enumerate(sc.ids):
        ax.plot(
            state[:, i, 0],
            state[:, i, 1],
            color=color(i),
            lw=1.2,
            alpha=0.8,
            zorder=4,
            label=rid + (" (leader)" if i == 0 else ""),
        )
    b = ev.bodies(state, p)
    picks, taken = snapshots(t, state, p, events), []
    for j, (k, kind) in enumerate(picks):
        for i in range(sc.n):
            s = state[k, i]
            for centre, heading, length in ((b[k, i, 0], s[2], p.L1), (b[k, i, 1], s[3], p.L2)):
                ax.add_patch(
                    Polygon(
                        _outline(centre, heading, length, p.w),
                        closed=True,
                        fc=color(i),
                        ec="k",
                        lw=0.8,
                        alpha=0.85,
                        zorder=5,
                    )
                )
        box = _box(state[k], p)
        text = f"{EVENT_TEXT[kind]}\nt = {t[k]:.1f} s"
        if kind == "end" and outcome:
            text += f" ({outcome})"
        x, y, va = _label_place(box, sc, taken, prefer_above=j % 2 == 0)
        bbox = {"boxstyle": "round", "fc": "white", "ec": "0.6", "alpha": 0.9}
        ax.annotate(text, (x, y), ha="center", va=va, fontsize=13, zorder=6, bbox=bbox)
    for i, rid in enumerate(sc.ids):  # name the robots at the start, above their tractors
        ax.annotate(
            rid,
            (state[0, i, 0], state[0, i, 1] + p.w / 2 + 0.15),
            ha="center",
            va="bottom",
            fontsize=11,
            color=color(i),
            zorder=6,
        )
    xr = [
        min(state[:, :, 0].min(), *(o.x - o.radius for o in sc.obstacles), tg.x) - 6,
        max(state[:, :, 0].max(), *(o.x + o.radius for o in sc.obstacles), tg.x) + 4,
    ]
    yr = [
        min(state[:, :, 1].min(), *(o.y - o.radius for o in sc.obstacles), tg.y) - 6,
        max(state[:, :, 1].max(), *(o.y + o.radius for o in sc.obstacles), tg.y) + 6,
    ]
    ax.plot(xr, yr, alpha=0.0)  # the extent to show; equal aspect widens y to fill the axes
    ax.autoscale_view()
    ax.set_xlabel("z1 (m)")
    ax.set_ylabel("z2 (m)")
    ax.set_title(f"{sc.name}: trails and formation snapshots (FO: fixed obstacle)")
    ax.legend(loc="upper left", ncol=min(sc.n, 6), fontsize=12, framealpha=0.9)


MODEL_COLORS = {"hold": "tab:orange", "predict": "tab:blue", "compensate": "tab:green",
                "inflate": "tab:purple"}  # fmt: skip
SPARE_COLORS = ("tab:red", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
MARGIN_HATCH = ("", "//", "..", "xx")


def model_color(model: str) -> str:
    """A peer model's colour in every figure; a model without its own gets a spare one, the
    same in every figure (chosen by a hash of its name)."""
    import zlib

    known = MODEL_COLORS.get(model)
    return known or SPARE_COLORS[zlib.crc32(model.encode()) % len(SPARE_COLORS)]


def model_order(models) -> list[str]:
    """The peer models of a figure: the known ones in MODEL_COLORS order, then the others."""
    models = list(dict.fromkeys(models))
    return [m for m in MODEL_COLORS if m in models] + [m for m in models if m not in MODEL_COLORS]


def plot_margins(rows: list[dict], path: Path, max_delay: int, title: str = "") -> Path:
    """Delay margin per formation and peer model (one bar per link setting), as a PNG.

    `rows`: dicts with form, model, link, margin (ticks; -1: fails at delay 0) and capped. A
    capped bar reaches `max_delay` with an arrow on top; a bar below zero means no margin."""
    plt = _pyplot()
    forms = list(dict.fromkeys(r["form"] for r in rows))
    models = model_order(r["model"] for r in rows)
    links = list(dict.fromkeys(r["link"] for r in rows))
    fig, ax = plt.subplots(figsize=(14, 6.5), dpi=100)
    width = 0.8 / (len(models) * len(links))
    for r in rows:
        slot = models.index(r["model"]) * len(links) + links.index(r["link"])
        x = forms.index(r["form"]) - 0.4 + (slot + 0.5) * width
        h = r["margin"] + 1  # bar height: delays that succeed, 0 .. margin
        hatch = MARGIN_HATCH[links.index(r["link"]) % 4]
        ax.bar(x, max(h, 0.08), width * 0.92, color=model_color(r["model"]), hatch=hatch,
               edgecolor="black", lw=0.6)  # fmt: skip
        label = f"≥{r['margin']}" if r["capped"] else str(r["margin"]) if h > 0 else "none"
        ax.text(x, max(h, 0.08) + 0.15, label, ha="center", va="bottom", fontsize=9)
    ax.set_xticks(range(len(forms)), forms)
    ax.set_ylim(0, max_delay + 2.5)
    ax.set_ylabel("delays that succeed: margin + 1 (ticks of H = 0.1 s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=model_color(m)) for m in models]
    handles += [plt.Rectangle((0, 0), 1, 1, fc="white", ec="black", hatch=MARGIN_HATCH[k % 4])
                for k in range(len(links))]  # fmt: skip
    ax.legend(handles, [*models, *links], ncol=2, fontsize=11, loc="upper left")
    ax.set_title(title or "delay margin (largest delay in ticks with no failure)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.grid(False, axis="x")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- sweeps and studies

SWEEP_FIGSIZE, SWEEP_DPI = (12.0, 5.4), 110
STYLES = ("-", "--", ":", "-.")


def _agg():
    """pyplot on the Agg backend, with matplotlib's own style (the sweep and study figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _num(text: str) -> float:
    return float(text) if text else float("nan")


def _clearance(row: dict) -> float:
    """The run's closest approach: min of robot-robot and robot-obstacle clearance."""
    return min(_num(row["min_clearance_robot"]), _num(row["min_clearance_obstacle"]))


def _series(rows) -> tuple[list[float], list[float], list[float]]:
    """(delays, worst clearance over seeds, mean time to converge over converged seeds)."""
    delays = sorted({float(r["delay"]) for r in rows})
    worst, conv = [], []
    for d in delays:
        at = [r for r in rows if float(r["delay"]) == d]
        worst.append(min(_clearance(r) for r in at))
        tc = [_num(r["t_converge"]) for r in at if r["t_converge"]]
        conv.append(float(np.mean(tc)) if tc else float("nan"))
    return delays, worst, conv


def link_label(row: dict) -> str:
    """'drop 0.1', with the burst and range settings where they apply."""
    out = f"drop {float(row['drop']):g}"
    if row.get("burst"):
        out += f", burst {row['burst']}"
    if row.get("range"):
        out += f", range {float(row['range']):g} m"
    return out


def plot_sweep(rows: list[dict], path: Path, title: str = "") -> Path:
    """sweep.png from sweep.csv's rows (text cells): min clearance and time to converge vs
    delay, one line per (peer model, link setting).

    Lines go through the worst clearance and the mean convergence time over seeds; each run is
    a dot, and a run that ended in a contact is a cross (in the right panel at its contact time).
    """
    from ..world.rules import FAILURES

    plt = _agg()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=SWEEP_FIGSIZE, dpi=SWEEP_DPI)
    links = sorted({link_label(r) for r in rows})
    groups = sorted({(r["peer_model"], link_label(r)) for r in rows})
    for model, link in groups:
        group = [r for r in rows if r["peer_model"] == model and link_label(r) == link]
        color = model_color(model)
        style = STYLES[links.index(link) % len(STYLES)]
        delays, worst, conv = _series(group)
        ax1.plot(delays, worst, style, color=color, lw=1.5, label=f"{model}, {link}")
        ax2.plot(delays, conv, style, color=color, lw=1.5)
        for r in group:
            d = float(r["delay"])
            if r["outcome"] in FAILURES:
                mark = dict(marker="X", color=color, ms=10, mec="black", mew=0.8, ls="none")
                ax1.plot(d, _clearance(r), **mark)
                ax2.plot(d, _num(r["t_contact"]), **mark)
            else:
                ax1.plot(d, _clearance(r), "o", color=color, ms=5)
                ax2.plot(d, _num(r["t_converge"]), "o", color=color, ms=5)
    ax1.axhline(0.0, color="black", lw=0.8)
    ax1.set_yscale("symlog", linthresh=1e-5)
    ax1.margins(y=0.06)
    ax1.set_ylabel("min clearance over the run [m] (symlog)")
    ax1.set_title("closest approach (robot-robot or robot-obstacle)")
    ax2.set_ylabel("time [s]")
    ax2.set_title("time to converge (X: contact, at its time)")
    n_conv = sum(r["outcome"] == "converged" for r in rows)
    ax2.text(0.98, 0.5, f"converged: {n_conv} of {len(rows)} runs", transform=ax2.transAxes,
             ha="right", va="center", fontsize=9, bbox=dict(fc="white", ec="0.7"))  # fmt: skip
    for ax in (ax1, ax2):
        ax.set_xlabel("delay on every link [s]")
        ax.grid(True, alpha=0.3)
    handles, labels = ax1.get_legend_handles_labels()
    handles.append(plt.Line2D([], [], marker="X", color="0.6", mec="black", ms=9, ls="none"))
    labels.append("run ended at a broken barrier (contact, constraint, prediction)")
    handles.append(plt.Line2D([], [], marker="o", color="0.4", ms=5, ls="none"))
    labels.append("run without contact")
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=9)
    jit = sorted({float(r["jitter"]) for r in rows})
    extra = f", jitter {', '.join(f'{j:g}' for j in jit)} s" if jit != [0.0] else ""
    fig.suptitle(title + extra)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_study(name: str, grid: dict, cells: list[dict], path: Path) -> Path:
    """study.png: failure probability vs delay (or the first numeric grid setting) per peer
    model, the Wilson 95 % interval as a band; one panel per combination of the other settings.
    `grid`: the spec's grid (key -> values); `cells`: the per-cell statistics."""
    import math

    from .core import plain

    plt = _agg()
    keys = list(grid)
    numeric = [k for k in keys if k != "peer_model" and len(grid[k]) > 1
               and all(isinstance(v, int | float) for v in grid[k])]  # fmt: skip
    x_key = "delay" if "delay" in numeric else (numeric[0] if numeric else None)
    others = [k for k in keys if k not in (x_key, "peer_model") and len(grid[k]) > 1]
    panels = sorted({tuple(plain(c[k]) for k in others) for c in cells}, key=str) or [()]
    cols = min(3, len(panels))
    rows_ = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 4.2 * rows_), dpi=110,
                             squeeze=False)  # fmt: skip
    models = list(dict.fromkeys(c.get("peer_model", "predict") for c in cells))
    for ax, panel in zip(axes.flat, panels, strict=False):
        at = [c for c in cells if tuple(plain(c[k]) for k in others) == panel]
        for m, model in enumerate(models):
            line = [c for c in at if c.get("peer_model", "predict") == model and c["runs"]]
            if not line:
                continue
            xs = [float(c[x_key]) for c in line] if x_key else [float(m)] * len(line)
            order = sorted(range(len(xs)), key=xs.__getitem__)
            xs = [xs[i] for i in order]
            span = (max(xs) - min(xs)) or 1.0
            xs = [x + (m - (len(models) - 1) / 2) * 0.015 * span for x in xs]  # dodge
            p = [line[i]["failure_rate"] for i in order]
            lo = [line[i]["wilson_low"] for i in order]
            hi = [line[i]["wilson_high"] for i in order]
            color = model_color(model)
            ax.plot(xs, p, "-", marker="osD^v"[m % 5], color=color, label=f"{model}")
            ax.fill_between(xs, lo, hi, color=color, alpha=0.15, lw=0)
            ax.plot(xs, hi, ":", color=color, lw=0.8)
            if not x_key:
                ax.errorbar(xs, p, yerr=[[a - b for a, b in zip(p, lo, strict=True)],
                            [b - a for a, b in zip(p, hi, strict=True)]], color=color,
                            capsize=4, ls="none")  # fmt: skip
        top = max([c["wilson_high"] for c in cells if c["runs"]], default=1.0)  # one scale
        ax.set_ylim(-0.01, min(1.02, max(0.1, 1.15 * top)))  # the rates, not empty space
        ax.set_xlabel(f"{x_key} [s]" if x_key == "delay" else (x_key or "peer model"))
        ax.set_ylabel("failure probability (Wilson 95 % band)")
        ax.set_title(", ".join(f"{k}={v}" for k, v in zip(others, panel, strict=True)) or
                     name, fontsize=10)  # fmt: skip
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    n_runs = sum(c["runs"] for c in cells)
    fig.suptitle(f"{name}: {n_runs} runs, failure = contact, constraint, prediction or"
                 " not_finite", fontsize=11)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
