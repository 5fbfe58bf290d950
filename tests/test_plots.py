"""The paper's figures (`plot_run`) and the split/rejoin events they and the recorder share."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from trailerflock import scenario
from trailerflock.agents import kernel
from trailerflock.experiment.plots import plot_run, snapshots
from trailerflock.recorder.recording import robot_colors
from trailerflock.world import events as ev

NAMES = ["workspace", "lyapunov", "speeds", "sigma_leader", "headings"]
SPLIT_TICKS = 11_000  # t = 1100: past the split (t ~ 690) and the rejoin (t ~ 1000)


def integrate(sc: scenario.Scenario, ticks: int) -> dict:
    """Rows 0..ticks like trajectory.npz: sigma[k] applied over [t_k, t_k + H)."""
    pk = sc.flock_params().packed()
    s, moving = sc.start_state(), np.ones(sc.n, dtype=bool)
    S, SG, L = [s], [], [kernel.lyapunov(s, *pk)]
    for _ in range(ticks):
        s, sg = kernel.integrate(s, *pk, moving, sc.dt, sc.substeps)
        SG.append(sg), S.append(s), L.append(kernel.lyapunov(s, *pk))
    SG.append(kernel.sigma(s, *pk))
    return {
        "t": np.arange(ticks + 1) * sc.H,
        "state": np.array(S),
        "sigma": np.array(SG),
        "lyapunov": np.array(L),
    }


@pytest.fixture(scope="module")
def arrowhead() -> scenario.Scenario:
    return scenario.load("arrowhead")


@pytest.fixture(scope="module")
def split_run(arrowhead, tmp_path_factory):
    """A run folder like `trailerflock run --out DIR` leaves: through the split and rejoin."""
    out = tmp_path_factory.mktemp("split_run")
    data = integrate(arrowhead, SPLIT_TICKS)
    np.savez(out / "trajectory.npz", **data)
    (out / "scenario.toml").write_text(scenario.to_toml(arrowhead))
    (out / "summary.json").write_text(json.dumps({"outcome": "t_max"}))
    return out, data


def check_png(path, min_colours: int = 3) -> np.ndarray:
    assert path.exists() and path.stat().st_size > 20_000, path
    img = Image.open(path)
    assert img.size == (1600, 1000), (path, img.size)
    rgb = np.asarray(img.convert("RGB")).astype(np.int32)
    inked = (rgb.min(axis=-1) < 200).mean()
    assert inked > 0.01, f"{path.name} is (nearly) blank: {inked:.4f} inked"
    distinct = len(np.unique(rgb[::7, ::7].reshape(-1, 3), axis=0))
    assert distinct >= min_colours, f"{path.name}: only {distinct} colours"
    return rgb


def robot_pixels(rgb: np.ndarray, n: int) -> list[int]:
    return [int((np.abs(rgb - c).sum(axis=-1) < 40).sum()) for c in robot_colors(n)]


def test_plot_run_writes_every_figure(split_run):
    out, _ = split_run
    paths = plot_run(out)
    assert [p.name for p in paths] == [f"{name}.png" for name in NAMES]
    for path in paths:
        check_png(path, min_colours=8)
    counts = robot_pixels(check_png(out / "workspace.png"), 6)
    assert min(counts) > 250, f"every robot's outlines and trail are drawn: {counts}"
    heads = robot_pixels(check_png(out / "headings.png"), 6)
    assert min(heads) > 200, f"one θ1 curve per robot: {heads}"


def test_plot_run_short_run_with_scenario_given(arrowhead, tmp_path):
    np.savez(tmp_path / "trajectory.npz", **integrate(arrowhead, 300))  # no scenario.toml
    paths = plot_run(tmp_path, arrowhead)
    assert len(paths) == 5
    for path in paths:
        check_png(path)


def test_split_and_rejoin_of_the_arrowhead(split_run, arrowhead):
    _, data = split_run
    p = arrowhead.flock_params()
    found = ev.detect_split_rejoin(data["t"], data["state"], p)
    kinds = [kind for _, kind in found]
    assert kinds == [ev.FORMED, ev.SPLIT, ev.REJOIN], found
    t = {kind: data["t"][k] for k, kind in found}
    assert t[ev.FORMED] < 50
    assert 400 < t[ev.SPLIT] < 900, "the split between the discs at x = 40"
    assert t[ev.SPLIT] < t[ev.REJOIN] < 1100
    # the recorder feeds the same state machine in batches: same events
    tracker = ev.SplitRejoinTracker(p, arrowhead.H)
    batched = []
    for start in range(0, len(data["t"]), 500):
        rows = slice(start, start + 500)
        batched += tracker.update(np.arange(len(data["t"]))[rows], data["state"][rows])
    assert batched == found


def test_snapshots_cover_start_events_and_end(split_run, arrowhead):
    _, data = split_run
    p = arrowhead.flock_params()
    found = ev.detect_split_rejoin(data["t"], data["state"], p)
    picks = snapshots(data["t"], data["state"], p, found)
    assert [kind for _, kind in picks] == ["start", ev.FORMED, ev.SPLIT, ev.REJOIN, "end"]
    ticks = [k for k, _ in picks]
    assert ticks == sorted(ticks) and ticks[0] == 0 and ticks[-1] == len(data["t"]) - 1


def test_distortion_ignores_a_common_lag(arrowhead):
    p = arrowhead.flock_params()
    s = arrowhead.start_state()
    s[1:, :2] = s[0, :2] - p.offsets[1:] + np.array([-3.0, 0.5])  # every follower lags alike
    assert ev.distortion(s, p) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(ev.formation_error(s, p), np.hypot(3.0, 0.5))
    s[2, 0] += 1.0
    assert ev.distortion(s, p) > 0.5


def test_clearances_match_the_kernel(split_run, arrowhead):
    _, data = split_run
    sc, _, _, obst = arrowhead.flock_params().packed()
    c_obst, c_robot = ev.clearances(data["state"][::997], arrowhead.flock_params())
    for j, s in enumerate(data["state"][::997]):
        ref = kernel.clearances(s, sc, obst)
        assert c_obst[j] == pytest.approx(ref[0], abs=1e-9)
        assert c_robot[j] == pytest.approx(ref[4], abs=1e-9)


def test_margin_figure(tmp_path):
    from trailerflock.experiment.plots import plot_margins

    rows = [
        {"form": f, "model": m, "link": lk, "margin": mg, "capped": mg == 10}
        for f in ("arrowhead", "line")
        for m, mg in (("hold", -1), ("predict", 0), ("compensate", 10))
        for lk in ("none", "drop 0.1")
    ]
    png = plot_margins(rows, tmp_path / "margin.png", 10)
    with Image.open(png) as im:
        assert im.size == (1400, 650)
        px = np.asarray(im.convert("RGB")).reshape(-1, 3)
    green = np.all(np.abs(px.astype(int) - (44, 160, 44)) < 8, axis=1).sum()
    orange = np.all(np.abs(px.astype(int) - (255, 127, 14)) < 8, axis=1).sum()
    assert green > 20 * max(orange, 1)  # capped compensate bars tower over hold's stubs


def test_lyapunov_figure_draws_the_power_and_the_true_derivative(arrowhead, tmp_path):
    """With trajectory.npz's `power`, P and -Σδ + P are drawn (robot colours 1 and 2, unused by
    the figure's other curves); without it (older runs) the figure is today's."""
    data = integrate(arrowhead, 300)
    counts = {}
    for case in ("without", "with"):
        out = tmp_path / case
        out.mkdir()
        arrays = dict(data)
        if case == "with":
            arrays["power"] = np.append(0.5 * np.sin(data["t"][:-1]), np.nan)
        np.savez(out / "trajectory.npz", **arrays)
        plot_run(out, arrowhead)
        counts[case] = robot_pixels(check_png(out / "lyapunov.png"), 6)
    for i in (1, 2):
        assert counts["without"][i] < 50 < 1000 < counts["with"][i], (i, counts)
