"""The Rerun recording: entities, one row per tick, outputs, interruption, and what viewers show.

The viewer tests need system tools (see tests/viewer/README.md): a Vulkan driver for the
native viewer (mesa-vulkan-drivers), Chromium, node and playwright-core for the web viewer.
`bash tests/install-tools.sh` (as root) installs them all. A test whose tool is missing skips
with its install line, or fails when CI is set (`need_tool` in tests/helpers.py).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import apt, need_tool
from pace import within
from PIL import Image

from trailerflock import scenario
from trailerflock.agents import kernel
from trailerflock.recorder.recording import (
    TICK_ENTITIES,
    Recorder,
    free_port,
    repair_rrd,
    rerun_cli,
    robot_colors,
    verify_rrd,
)

TICKS = 200
VIEWER_DIR = Path(__file__).parent / "viewer"


# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict:
    """A short arrowhead run (TICKS ticks, rows 0..TICKS-1) integrated with the kernel."""
    sc = scenario.load("arrowhead")
    pk = sc.flock_params().packed()
    s, moving = sc.start_state(), np.ones(sc.n, dtype=bool)
    t, S, SG, L = [], [], [], []
    for k in range(TICKS):
        new, sg = kernel.integrate(s, *pk, moving, sc.dt, sc.substeps)
        t.append(k * sc.H), S.append(s), SG.append(sg), L.append(kernel.lyapunov(s, *pk))
        s = new
    arrays = {
        "t": np.array(t),
        "state": np.array(S),
        "sigma": np.array(SG),
        "lyapunov": np.array(L),
    }
    npz = tmp_path_factory.mktemp("run") / "trajectory.npz"
    np.savez(npz, **arrays)
    return {"scenario": sc, "npz": npz, **arrays}


def log_run(rec: Recorder, run: dict, ticks: int = TICKS) -> None:
    for k in range(ticks):
        rec.log_tick(k, run["t"][k], run["state"][k], run["sigma"][k], run["lyapunov"][k])


def tick_rows(path: Path) -> dict[str, list[int]]:
    """Tick values of every temporal row, per entity path (leading '/' dropped)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[int]] = {}
    with warnings.catch_warnings():  # files without a footer (`rerun --save`) read fine
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    for chunk in reader.stream():
        if chunk.is_static or "tick" not in chunk.timeline_names:
            continue
        ticks = chunk.to_record_batch().column("tick").to_pylist()
        rows.setdefault(chunk.entity_path.lstrip("/"), []).extend(ticks)
    return rows


FRESH = {"rerun.controls.RowId", "RecordingInfo:start_time"}
"""Columns the SDK makes anew in every recording (row ids, the recording's start time)."""


def rrd_content(path: Path) -> dict[tuple[str, bool], dict]:
    """What a recording holds, per (entity path, static): the rows of its chunks in file order
    (the repr of each column's values but `FRESH`'s: exact, and NaN equals NaN; sorted for
    events, whose order within their chunk follows the batches' timing), each chunk's row count
    and column names. Two runs that
    logged the same things compare equal, whatever their recording ids and timestamps."""
    from rerun.chunk import RrdReader

    out: dict[tuple[str, bool], dict] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        names = [name for name in batch.schema.names if name not in FRESH]
        entry = out.setdefault((chunk.entity_path, chunk.is_static), {"rows": [], "chunks": []})
        entry["chunks"].append((batch.num_rows, tuple(names)))
        columns = [batch.column(name).to_pylist() for name in names]
        entry["rows"].extend(map(repr, zip(*columns, strict=True)))  # exact, NaN == NaN
    for (entity, _), entry in out.items():
        if entity == "/events":
            entry["rows"].sort()
    return out


def static_entities(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {c.entity_path.lstrip("/") for c in RrdReader(path).stream() if c.is_static}


def event_texts(path: Path) -> list[str]:
    from rerun.chunk import RrdReader

    out: list[str] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/events" and not chunk.is_static:
            for cell in chunk.to_record_batch().column("TextLog:text").to_pylist():
                out.extend(cell)
    return out


def _foreground_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@contextlib.contextmanager
def child(cmd: list[str], **kw) -> Iterator[subprocess.Popen]:
    """A child process (its own session) that is killed with everything in it on the way out.

    It gets SIGINT's default disposition, as a program started in a terminal would, even when
    the test suite itself runs as a background job (which inherits SIGINT as ignored)."""
    proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=_foreground_sigint, **kw)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # leftovers of an exited child's session
        proc.wait(timeout=30)


def wait_listening(port: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


class Lines:
    """Collects a child's stdout lines on a thread, so the test can wait for one."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.lines = proc, []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, prefix: str, timeout: float = 60.0) -> str:
        """The rest of the first line starting with `prefix` (fails on exit or timeout)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in list(self.lines):
                if line.startswith(prefix):
                    return line[len(prefix) :].strip()
            if self.proc.poll() is not None and not self.thread.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no {prefix!r} line (exit {self.proc.poll()}): {self.text()}")

    def text(self) -> str:
        self.thread.join(timeout=0.5 if self.proc.poll() is None else 10)
        return "\n".join(self.lines)


def colour_counts(png: Path, box=(0.0, 0.06, 0.58, 0.55)) -> tuple[list[int], float]:
    """Pixels near each robot's colour inside `box` (fractions of the image: the workspace view
    of the blueprint), scaled to a 1400-px-wide image; and the fraction of near-white pixels."""
    img = np.asarray(Image.open(png).convert("RGB")).astype(np.int32)
    h, w, _ = img.shape
    x0, y0, x1, y1 = box
    region = img[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)]
    scale = (1400 / w) ** 2
    counts = [int(scale * (np.abs(region - c).sum(axis=-1) < 60).sum()) for c in robot_colors(6)]
    white = float((region.min(axis=-1) > 235).mean())
    return counts, white


# ---------------------------------------------------------------- the file


def test_entities_and_one_row_per_tick(run, tmp_path):
    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path, batch=64) as rec:
        log_run(rec, run)
    rows = tick_rows(path)
    expected = set(TICK_ENTITIES) | {"workspace/ghost_targets", "plots/formation/error"}
    assert expected <= set(rows), f"missing: {expected - set(rows)}"
    for entity in expected:
        assert sorted(rows[entity]) == list(range(TICKS)), entity
    statics = static_entities(path)
    for entity in (
        "workspace",
        "workspace/obstacles",
        "workspace/target",
        "workspace/tractors",
        "plots/v",
    ):
        assert entity in statics, entity
    ok, text = verify_rrd(path)
    assert ok, text


def temporal_chunks(path: Path) -> dict[str, int]:
    """How many temporal chunks each entity has."""
    from rerun.chunk import RrdReader

    count: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            name = chunk.entity_path.lstrip("/")
            count[name] = count.get(name, 0) + 1
    return count


@pytest.mark.parametrize("compact", [True, False])
def test_close_compacts_the_file(run, tmp_path, compact):
    """Batches of 16 ticks: 13 chunks per entity as sent; one each after the compaction at
    close, with every tick still there once and the file still verifying."""
    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path, batch=16, compact=compact) as rec:
        log_run(rec, run)
    chunks = temporal_chunks(path)
    if compact:
        assert all(chunks[e] == 1 for e in TICK_ENTITIES), chunks
    else:
        assert all(chunks[e] == -(-TICKS // 16) for e in TICK_ENTITIES), chunks
    rows = tick_rows(path)
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(TICKS)), entity
    from rerun.chunk import RrdReader

    assert RrdReader(path).blueprints(), "the blueprint survives the compaction"
    ok, text = verify_rrd(path)
    assert ok, text


def test_batch_geometry_is_the_reference_geometry(run):
    """The recorder's one-pass geometry gives the values of `outlines` (float32: the float64
    ones rounded), and `events.clearances` from its bodies the minimum over every pair of
    bodies, NaN included."""
    from trailerflock.recorder import recording
    from trailerflock.world import events

    sc = run["scenario"]
    p, s = sc.flock_params(), run["state"].copy()
    s[7, 2, 0] = np.nan
    *shapes, bodies = recording._geometry(s, p)
    for fast, ref in zip(shapes, recording.outlines(s, p), strict=True):
        assert fast.dtype == np.float32
        np.testing.assert_array_equal(fast, ref.astype(np.float32))
    np.testing.assert_array_equal(bodies, events.bodies(s, p))
    for fast, ref in zip(events.clearances(s, p, bodies), _every_pair(bodies, p), strict=True):
        np.testing.assert_array_equal(fast, ref)


def _every_pair(b: np.ndarray, p) -> tuple[np.ndarray, np.ndarray]:
    """Clearances as the minimum over every body-obstacle and body-body pair, one sqrt each."""
    lead, n = b.shape[:-3], b.shape[-3]
    x, y = b[..., 0].reshape(lead + (2 * n,)), b[..., 1].reshape(lead + (2 * n,))
    r = np.tile(np.asarray(p.radii), n)
    obst = np.asarray(p.obstacles, dtype=np.float64).reshape(-1, 3)
    dx, dy = x[..., :, None] - obst[:, 0], y[..., :, None] - obst[:, 1]
    c_obst = (np.sqrt(dx * dx + dy * dy) - obst[:, 2] - r[:, None]).reshape(lead + (-1,)).min(-1)
    robot = np.repeat(np.arange(n), 2)
    ia, ib = np.triu_indices(2 * n, k=1)
    keep = robot[ia] != robot[ib]
    ia, ib = ia[keep], ib[keep]
    dx, dy = x[..., ia] - x[..., ib], y[..., ia] - y[..., ib]
    return c_obst, (np.sqrt(dx * dx + dy * dy) - r[ia] - r[ib]).min(axis=-1)


def test_no_compacted_copy_left_behind(run, tmp_path):
    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path, batch=64) as rec:
        log_run(rec, run, 100)
        assert path.with_suffix(".compact.rrd").exists()  # written during the run
    assert not path.with_suffix(".compact.rrd").exists()
    assert sorted(tick_rows(path)["workspace/tractors"]) == list(range(100))


@pytest.mark.parametrize("pieces", [(200,), (37, 27, 100, 36), (64, 64, 72)])
def test_ticks_in_blocks_record_as_one_at_a_time(run, tmp_path, pieces):
    """`log_ticks` (the in-process fast path's chunks) across batch boundaries: the same content
    as `log_tick` tick by tick, and the same compacted chunks."""
    P = np.linspace(-1.0, 1.0, TICKS)
    one, blocks = tmp_path / "one.rrd", tmp_path / "blocks.rrd"
    with Recorder(run["scenario"], one, batch=64) as rec:
        for k in range(TICKS):
            rec.log_tick(k, run["t"][k], run["state"][k], run["sigma"][k], run["lyapunov"][k], P[k])
    with Recorder(run["scenario"], blocks, batch=64) as rec:
        a = 0
        for m in pieces:
            cut = slice(a, a + m)
            rec.log_ticks(a, run["t"][cut], run["state"][cut], run["sigma"][cut],
                          run["lyapunov"][cut], P[cut])  # fmt: skip
            a += m
    assert a == TICKS
    assert rrd_content(one) == rrd_content(blocks)


def test_timelines_and_values(run, tmp_path):
    from rerun.chunk import RrdReader

    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path) as rec:
        log_run(rec, run)
    reader = RrdReader(path)
    assert reader.blueprints(), "the blueprint is stored in the file"
    for chunk in reader.stream():
        if chunk.entity_path == "/plots/v" and not chunk.is_static:
            batch = chunk.to_record_batch()
            assert set(chunk.timeline_names) == {"tick", "sim_time"}
            ticks = np.array(batch.column("tick").to_pylist())
            sim = batch.column("sim_time").cast("int64").to_numpy() / 1e9
            np.testing.assert_allclose(sim, ticks * run["scenario"].H, atol=1e-9)
            v = np.array(batch.column("Scalars:scalars").to_pylist())
            assert v.shape == (len(ticks), 6)  # one series per robot
            np.testing.assert_allclose(v, run["state"][ticks, :, 4])


def series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, values (ticks, columns)) of a scalar series, in tick order."""
    from rerun.chunk import RrdReader

    ticks, values = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == f"/{entity}" and not chunk.is_static:
            batch = chunk.to_record_batch()
            ticks += batch.column("tick").to_pylist()
            values += batch.column("Scalars:scalars").to_pylist()
    order = np.argsort(ticks)
    return np.array(ticks)[order], np.array(values, dtype=np.float64)[order]


def _plant_rows(run: dict, mismatched: bool):
    """The fixture run as rows whose robots carry plants (actuator and disturbance made up,
    seeded), and the Plant of a scenario with those robots (true L1 5% long if `mismatched`)."""
    from trailerflock.agents.plant import Plant, RobotPlant
    from trailerflock.world.assembler import Row

    sc = run["scenario"]
    rng = np.random.default_rng(16)
    plants = rng.normal(scale=0.05, size=(TICKS, sc.n, 6))
    rp = RobotPlant(disturbance_bias=(0.01, 0.0, 0.0), L1_error=0.05 if mismatched else 0.0)
    rows = [
        Row(k, run["t"][k], run["state"][k],
            run["sigma"][k - 1] if k else np.zeros((sc.n, 3)), np.zeros(sc.n, np.int64), [],
            plant=plants[k] if k else None)
        for k in range(TICKS)
    ]  # fmt: skip
    return rows, plants, Plant(tuple(rp for _ in range(sc.n)))


@pytest.mark.parametrize("mismatched", [False, True], ids=["nominal", "true_L1"])
def test_power_series_is_the_power_of_each_period(run, tmp_path, monkeypatch, mismatched):
    """The recorder process's row logger logs P at row k for the period [t_k, t_k+1): the power
    at the true state s_k with the accelerations of row k + 1's plant (actuator + disturbance)
    and the true L1/2 when mismatched; the last row NaN. dL/dt's third line is its tick mean of
    -sum(delta ...) plus P of the period the tick ends (the NaN of tick 0 aside)."""
    from trailerflock.agents import plant as plant_mod
    from trailerflock.agents.stepping import Stepper
    from trailerflock.recorder.node import RowLogger
    from trailerflock.scenario import Scenario

    sc = run["scenario"]
    rows, plants, plant = _plant_rows(run, mismatched)
    monkeypatch.setattr(Scenario, "robot_plant", lambda self: plant, raising=False)
    p, pk = sc.flock_params(), sc.flock_params().packed()
    path = tmp_path / "power.rrd"
    with Recorder(sc, path, batch=64) as rec:
        logger = RowLogger(rec, Stepper(p, sc.dt, sc.substeps))
        for row in rows:
            logger.add(row)
        logger.finish()
    half = p.L1 * 1.05 / 2 * np.ones(sc.n) if mismatched else None
    want = [plant_mod.power(run["state"][k], plants[k + 1, :, :3] + plants[k + 1, :, 3:], half, pk)
            for k in range(TICKS - 1)] + [np.nan]  # fmt: skip
    ticks, got = series(path, "plots/lyapunov/power")
    assert list(ticks) == list(range(TICKS)) and got.shape == (TICKS, 1)
    np.testing.assert_array_equal(got[:, 0], want)
    assert np.all(np.abs(want[:-1]) > 0)
    ticks, dldt = series(path, "plots/lyapunov/dLdt")
    assert dldt.shape == (TICKS, 3)
    np.testing.assert_array_equal(dldt[1:, 2], dldt[1:, 1] + np.array(want[:-1]))
    assert np.isnan(dldt[0, 2])


def test_power_with_the_model_as_plant(run, tmp_path):
    """Without plants P is computed with accel = sigma: zero where sigma is the law at the
    state the period starts from, not zero where it is another state's (a delayed one)."""
    from trailerflock.agents import plant as plant_mod
    from trailerflock.agents.stepping import Stepper
    from trailerflock.recorder.node import RowLogger
    from trailerflock.world.assembler import Row

    sc = run["scenario"]
    pk = sc.flock_params().packed()
    late = 3  # from period `late` on, sigma of the state 3 ticks back: what a delay gives
    used = [k - late if k >= late else k for k in range(TICKS)]  # the period's sigma, at row k+1
    sig = [np.zeros((sc.n, 3))] + [run["sigma"][used[k]] for k in range(TICKS - 1)]
    path = tmp_path / "delayed.rrd"
    with Recorder(sc, path, batch=64) as rec:
        logger = RowLogger(rec, Stepper(sc.flock_params(), sc.dt, sc.substeps))
        for k in range(TICKS):
            logger.add(Row(k, run["t"][k], run["state"][k], sig[k], np.zeros(sc.n, np.int64), []))
        logger.finish()
    _, got = series(path, "plots/lyapunov/power")
    want = [plant_mod.power(run["state"][k], sig[k + 1], None, pk) for k in range(TICKS - 1)]
    np.testing.assert_array_equal(got[:-1, 0], want)
    np.testing.assert_allclose(got[:late, 0], 0.0, atol=1e-12)  # no delay yet
    assert np.abs(got[late:-1, 0]).min() > 1e-9


def test_events_are_text_log_entries(run, tmp_path):
    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path) as rec:
        log_run(rec, run)
        rec.log_event(150, 15.0, "contact", "A2 touches A3")
        with pytest.raises(ValueError, match="unknown event kind"):
            rec.log_event(1, 0.1, "explosion", "?")
    texts = event_texts(path)
    assert "contact: A2 touches A3" in texts
    assert "info: desired formation achieved" in texts  # found by events.py at t = 5.3


def test_lone_robot_without_obstacles(tmp_path):
    d = scenario.to_dict(scenario.load("arrowhead"))
    d["obstacles"], d["robots"], d["formation"] = [], d["robots"][:1], {"offsets": []}
    sc = scenario.from_dict(d)
    path = tmp_path / "solo.rrd"
    with Recorder(sc, path, batch=10) as rec:
        for k in range(25):
            rec.log_tick(k, k * sc.H, sc.start_state(), np.zeros((1, 3)), 1.0)
    assert verify_rrd(path)[0]
    assert sorted(tick_rows(path)["plots/clearance"]) == list(range(25))


@pytest.mark.parametrize("handled", [True, False], ids=["caught", "uncaught"])
def test_sigint_half_way_still_verifies(run, tmp_path, handled):
    """Ctrl-C in the middle of a run: caught by the program (`with` closes the recorder) or not
    (the recorder's atexit hook closes it); either way the file verifies, whole batches only."""
    path = tmp_path / "cut.rrd"
    loop = """
for k in range(1_000_000):
    j = k % len(T)
    rec.log_tick(k, k * sc.H, S[j], SG[j], float(L[j]))
    if k == 50:
        print("READY", flush=True)
    time.sleep(0.002)
"""
    body = (
        "with Recorder(sc, path, batch=16, flush_s=0.05) as rec:\n    try:\n"
        + textwrap.indent(loop, "        ")
        + "    except KeyboardInterrupt:\n        print('INTERRUPTED', flush=True)\n"
        if handled
        else "rec = Recorder(sc, path, batch=16, flush_s=0.05)\n" + loop
    )
    code = f"""
import time, numpy as np
from pathlib import Path
from trailerflock import scenario
from trailerflock.recorder.recording import Recorder
sc, d, path = scenario.load("arrowhead"), np.load({str(run["npz"])!r}), Path({str(path)!r})
T, S, SG, L = d["t"], d["state"], d["sigma"], d["lyapunov"]
{body}"""
    with child([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) as proc:
        lines = Lines(proc)
        lines.wait_for("READY")
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        out = lines.text()
    if handled:
        assert proc.returncode == 0 and "INTERRUPTED" in out, (proc.returncode, out)
    else:
        assert proc.returncode == -signal.SIGINT, (proc.returncode, out)
    ok, text = verify_rrd(path)
    assert ok, text
    rows = tick_rows(path)
    count = len(rows["plots/v"])
    assert count > 50
    for entity in TICK_ENTITIES:  # whole batches only: the same ticks everywhere
        assert sorted(rows[entity]) == list(range(count)), entity


def test_hard_kill_keeps_data_and_repairs(run, tmp_path):
    path = tmp_path / "killed.rrd"
    code = f"""
import os, signal, time, numpy as np
from pathlib import Path
from trailerflock import scenario
from trailerflock.recorder.recording import Recorder
sc, d = scenario.load("arrowhead"), np.load({str(run["npz"])!r})
rec = Recorder(sc, Path({str(path)!r}), batch=50)
for k in range(150):
    rec.log_tick(k, d["t"][k], d["state"][k], d["sigma"][k], float(d["lyapunov"][k]))
time.sleep(1.0)  # what was sent reaches the file on rerun's threads
os.kill(os.getpid(), signal.SIGKILL)
"""
    with child([sys.executable, "-c", code]) as proc:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    # rerun 0.41's verify wants the footer that close() writes; repair_rrd rebuilds it
    assert path.with_suffix(".compact.rrd").exists()  # the unfinished compacted copy
    assert repair_rrd(path)
    assert not path.with_suffix(".compact.rrd").exists()
    assert verify_rrd(path)[0]
    assert sorted(tick_rows(path)["plots/v"]) == list(range(150))


def test_spawn_without_display_does_not_hang(run, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    start = time.monotonic()
    with Recorder(run["scenario"], tmp_path / "r.rrd", spawn=True) as rec:
        log_run(rec, run, 10)
    assert time.monotonic() - start < within(5.0)
    err = capsys.readouterr().err
    assert err.count("no display") == 1, err


def test_connect_to_missing_viewer_warns_and_records(run, tmp_path, capsys):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with Recorder(run["scenario"], tmp_path / "r.rrd", connect=url) as rec:
        log_run(rec, run, 20)
    assert "no Rerun viewer listening" in capsys.readouterr().err
    assert verify_rrd(tmp_path / "r.rrd")[0]


def test_live_stream_to_a_headless_viewer(run, tmp_path):
    port, saved = free_port(), tmp_path / "live.rrd"
    cmd = [rerun_cli(), "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)]
    with child(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) as server:
        wait_listening(port)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        with Recorder(run["scenario"], tmp_path / "file.rrd", connect=url) as rec:
            log_run(rec, run)
        time.sleep(1.0)
        os.killpg(server.pid, signal.SIGINT)  # the `rerun` script and the viewer binary it runs
        server.wait(timeout=30)
    rows = tick_rows(saved)  # `rerun --save` writes no footer; the stream reads fine
    for entity in TICK_ENTITIES:
        assert sorted(rows[entity]) == list(range(TICKS)), entity
    assert sorted(tick_rows(tmp_path / "file.rrd")["plots/v"]) == list(range(TICKS))


# ---------------------------------------------------------------- what the viewers show


def _need_vulkan() -> None:
    icds = list(Path("/usr/share/vulkan/icd.d").glob("*.json"))
    need_tool("a Vulkan driver (/usr/share/vulkan/icd.d/*.json) for the headless Rerun viewer",
              bool(icds), apt("mesa-vulkan-drivers"))  # fmt: skip


def test_native_viewer_screenshot_shows_the_robots(run, tmp_path):
    """The headless viewer opens the file; once it reports nothing left to load, the workspace
    view shows every robot in its colour. (`--screenshot-to` shoots after a fixed number of
    frames, loaded or not, so the screenshot is asked for over the viewer's control API.)"""
    _need_vulkan()
    from rerun.experimental import ViewerClient

    path = tmp_path / "recording.rrd"
    with Recorder(run["scenario"], path) as rec:
        log_run(rec, run)
    port = free_port()
    cmd = [rerun_cli(), "--headless", "--bind", "127.0.0.1", "--port", str(port)]
    cmd += ["--window-size", "1400x900"]
    tries = []
    with child(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) as proc:
        wait_listening(port, timeout=120)
        viewer = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        viewer.open(str(path))
        end = time.monotonic() + 120
        while viewer.get_state().loading and time.monotonic() < end:
            time.sleep(0.2)
        assert not viewer.get_state().loading, "the viewer still loads the recording after 120 s"
        for attempt in range(5):  # a few frames may pass between loading and painting
            png = tmp_path / f"native{attempt}.png"
            png.write_bytes(viewer.take_screenshot())
            counts, white = colour_counts(png)
            if min(counts) >= 40 and white > 0.5:
                shutil.copy(png, tmp_path / "native.png")
                return
            tries.append(f"colours {counts}, white {white:.2f}")
            time.sleep(1.0)
        assert proc.poll() is None, "the viewer exited"
    pytest.fail("the workspace view did not show every robot's colour: " + "; ".join(tries))


def web_viewer_shows_every_robot(url: str, png: Path) -> None:
    """Open `url` in headless Chromium (tests/viewer/screenshot.mjs): a shot every 5 s, up to 12
    (the page loads the viewer and then the data, as it can), until one shows every robot's
    colour in the workspace view; fails with what the page said and the shots showed. Skips (or
    fails, with CI set) naming the install line where Chromium, node or playwright-core is
    missing."""
    given = os.environ.get("CHROMIUM")  # another browser binary, if set
    found = (given if Path(given).is_file() else None) if given else shutil.which("chromium")
    chromium = need_tool(f"Chromium ({given or 'chromium on PATH'})", found, apt("chromium"))
    node = need_tool("node", shutil.which("node"), apt("nodejs", "npm"))
    playwright = (VIEWER_DIR / "node_modules" / "playwright-core").is_dir()
    need_tool("playwright-core in tests/viewer/node_modules", playwright,
              "(cd tests/viewer && npm ci)")  # fmt: skip
    seen = []
    cmd = [node, "screenshot.mjs", url, str(png), "5000", "1400", "900", "12"]
    env = {**os.environ, "CHROMIUM": chromium}
    out = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    with child(cmd, cwd=VIEWER_DIR, env=env, **out) as browser:
        for line in browser.stdout:
            seen.append(line)
            if not line.startswith("saved "):
                continue
            counts, white = colour_counts(Path(line.split(" ", 1)[1].strip()))
            if min(counts) >= 40 and white > 0.5:
                return
            seen.append(f"colours {counts}, white {white:.2f}\n")
        browser.wait(timeout=60)
    pytest.fail("no shot showed every robot: " + "".join(seen)[-3000:])


def test_web_viewer_in_headless_chromium_shows_the_robots(run, tmp_path):
    code = f"""
import sys, numpy as np
from trailerflock import scenario
from trailerflock.recorder.recording import Recorder
sc, d = scenario.load("arrowhead"), np.load({str(run["npz"])!r})
rec = Recorder(sc, None, serve_web=True)
for k in range(len(d["t"])):
    rec.log_tick(k, d["t"][k], d["state"][k], d["sigma"][k], float(d["lyapunov"][k]))
rec.flush()
print("URL", rec.web_url, flush=True)
sys.stdin.read()
rec.close()
"""
    with child(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    ) as server:
        url = Lines(server).wait_for("URL")
        web_viewer_shows_every_robot(url, tmp_path / "web.png")
        server.stdin.close()
        server.wait(timeout=30)
