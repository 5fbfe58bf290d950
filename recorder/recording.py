"""The Rerun recording of a run: workspace view, time series, events, and a blueprint.

`Recorder` is used in-process by the run and by the recorder process. It buffers ticks in numpy
arrays and sends them in batches with `send_columns` (one row per tick on every per-tick entity,
on a `tick` sequence timeline and a `sim_time` duration timeline). Batches leave every `batch`
ticks or `flush_s` seconds (LIVE_S: a live viewer is at most that far behind the run; at the
distributed arrowhead's rate that is a few hundred ticks per call), so a recording cut short
holds everything up to its last batch.
While the run goes on, a compacted copy (FILE.compact.rrd) receives the same rows in few large
chunks (about CHUNK_BYTES each) as soon as an entity has enough of them. `close()` (also run by
`with`, and at exit after an unhandled KeyboardInterrupt) sends the last rows and the events to
the copy, which has the footer `rerun rrd verify` needs, and puts it in place of the file (with
`compact=False` the file itself gets the footer and keeps one chunk per batch and entity). SIGINT
is held back while a batch is being sent, so a batch is never half in the file. A writer killed
hard (SIGKILL) leaves the live file without a footer: `repair_rrd` rewrites such a file so that
it verifies (and removes the unfinished copy).

Entity paths (all batched: one entity per kind of thing, one instance per robot):

    workspace/obstacles, workspace/target            static
    workspace/tractors, trailers, hitches            oriented outlines (closed LineStrips2D)
    workspace/discs                                  protective discs (Ellipses2D, 2 per robot)
    workspace/ghost_targets                          ghost targets of the followers
    workspace/robots                                 labels A1..An, just below each tractor
    workspace/trails                                 tractor centres, shown with all history
    plots/lyapunov/L, plots/lyapunov/dLdt            L; dL/dt numeric vs theoretical (and + P)
    plots/lyapunov/power                             P, the power the imperfections feed into L
    plots/v, omega1, omega2, sigma1..3, theta1..2    one series per robot
    plots/formation/error, plots/formation/distortion, plots/clearance
    events                                           TextLog
"""

from __future__ import annotations

import atexit
import contextlib
import math
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from ..world import events as ev
from .levels import EVENT_KINDS, LEVELS
from .live import Viewers, free_port, has_display
from .live import say as _say
from .palette import OBSTACLE_COLOR, TARGET_COLOR, robot_colors
from .sdk import rr, rrb
from .shapes import outlines

__all__ = ["Recorder", "free_port", "has_display", "outlines", "robot_colors"]

if TYPE_CHECKING:
    from ..agents.params import FlockParams
    from ..scenario import Scenario



LIVE_S = 0.2  # s: buffered ticks are sent at least this often (live viewers lag by no more)

_SCALARS = rr.Scalars.descriptor_scalars()
_STRIPS_D = rr.LineStrips2D.descriptor_strips()
_CENTERS_D = rr.Ellipses2D.descriptor_centers()
_POSITIONS_D = rr.Points2D.descriptor_positions()

TICK_ENTITIES = (
    "workspace/tractors", "workspace/trailers", "workspace/hitches", "workspace/discs",
    "workspace/robots", "workspace/trails", "plots/lyapunov/L", "plots/lyapunov/dLdt",
    "plots/lyapunov/power", "plots/v",
    "plots/omega1", "plots/omega2", "plots/sigma1", "plots/sigma2", "plots/sigma3",
    "plots/theta1", "plots/theta2", "plots/formation/distortion", "plots/clearance",
)  # fmt: skip
"""Entities with exactly one row per tick (plus ghost targets and formation error when n > 1)."""


def _geometry(s: np.ndarray, p: FlockParams) -> tuple[np.ndarray, ...]:
    """What `outlines` and `ev.bodies` give for states (m, n, 7), in one pass and straight into
    float32 where the recording wants float32: tractor and trailer outlines (m, n, 5, 2) and
    drawbars (m, n, 2, 2) as float32, body centres (m, n, 2, 2) as float64.

    The same arithmetic as `outlines`: its corner signs are +-1, so `centre + a * along + c *
    across` is `(centre +- along) +- across` exactly; the float32 values are its float64 ones,
    rounded.
    """
    x, y = s[..., 0], s[..., 1]
    c1, s1, c2, s2 = np.cos(s[..., 2]), np.sin(s[..., 2]), np.cos(s[..., 3]), np.sin(s[..., 3])
    b = np.empty(s.shape[:-1] + (2, 2))
    b[..., 0, 0], b[..., 0, 1] = x, y
    hx, hy = x - p.L1 / 2 * c1, y - p.L1 / 2 * s1  # the hitch: the tractor's rear axle
    b[..., 1, 0] = hx - p.h * c2
    b[..., 1, 1] = hy - p.h * s2
    hw = p.w / 2
    shapes = []
    for m, cos, sin, length in ((0, c1, s1, p.L1), (1, c2, s2, p.L2)):
        out = np.empty(s.shape[:-1] + (5, 2), np.float32)
        half = length / 2
        for axis, along, across in ((0, half * cos, hw * -sin), (1, half * sin, hw * cos)):
            front, back = b[..., m, axis] + along, b[..., m, axis] - along
            out[..., 0, axis] = front + across  # corners (1, 1), (1, -1), (-1, -1), (-1, 1)
            out[..., 1, axis] = front - across
            out[..., 2, axis] = back - across
            out[..., 3, axis] = back + across
        out[..., 4, :] = out[..., 0, :]  # closed
        shapes.append(out)
    bar = np.empty(s.shape[:-1] + (2, 2), np.float32)
    bar[..., 0, 0], bar[..., 0, 1] = hx, hy
    bar[..., 1, 0], bar[..., 1, 1] = hx - p.d * c2, hy - p.d * s2
    return shapes[0], shapes[1], bar, b


_VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
_STRIP = pa.list_(pa.field("item", _VEC2, nullable=False))


class _Arrow:
    """A ready-made arrow array used as a component batch (skips rerun's per-item conversion)."""

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _vec2(xy: np.ndarray) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(xy, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, type=_VEC2)


def _strips(pts: np.ndarray) -> pa.Array:
    """(N, P, 2) points as N line strips of P points each."""
    count, per = pts.shape[0], pts.shape[1]
    offsets = pa.array(np.arange(0, count * per + 1, per, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, _vec2(pts.reshape(-1, 2)), type=_STRIP)


def _column(descriptor: rr.ComponentDescriptor, array: pa.Array, rows: int) -> rr.ComponentColumn:
    """`array` cut into `rows` equal rows."""
    per = len(array) // rows
    offsets = np.arange(0, rows * per + 1, per, dtype=np.int32)
    return rr.ComponentColumn(descriptor, _Arrow(array), offsets=offsets)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold back SIGINT (Ctrl-C) until the block is done; a no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[tuple[int, object]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught and callable(previous):
            previous(*caught[0])


def rerun_cli() -> str:
    """The `rerun` command of this environment (next to the Python executable, else on PATH)."""
    local = Path(sys.executable).with_name("rerun")
    return str(local) if local.exists() else (shutil.which("rerun") or "rerun")


def verify_rrd(path: Path) -> tuple[bool, str]:
    """Whether `rerun rrd verify` accepts the file, and what it said."""
    out = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True)
    return out.returncode == 0, (out.stdout + out.stderr).strip()


def repair_rrd(path: Path) -> bool:
    """Rewrite a recording whose writer was killed hard (no footer) so that it verifies.

    Everything sent before the kill is kept (`rerun rrd optimize`). True if the file verifies.
    """
    path = Path(path)
    path.with_suffix(".compact.rrd").unlink(missing_ok=True)  # a killed writer's compacted copy
    if verify_rrd(path)[0]:
        return True
    tmp = path.with_suffix(".repair.rrd")
    done = subprocess.run(
        [rerun_cli(), "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True
    )
    if done.returncode != 0 or not verify_rrd(tmp)[0]:
        tmp.unlink(missing_ok=True)
        return False
    tmp.replace(path)
    return True


CHUNK_BYTES = 2 << 20  # the size of one compacted chunk (rerun's object-store profile)


def workspace_bounds(sc: Scenario, margin: float = 5.0) -> tuple[list[float], list[float]]:
    """x and y ranges that hold the start, the target and the obstacles, with a margin."""
    pts = [(r.start[0], r.start[1], 0.0) for r in sc.robots]
    pts += [(o.x, o.y, o.radius) for o in sc.obstacles] + [(sc.target.x, sc.target.y, 0.0)]
    a = np.array(pts)
    lo, hi = (a[:, :2] - a[:, 2:]).min(axis=0) - margin, (a[:, :2] + a[:, 2:]).max(axis=0) + margin
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


def blueprint(sc: Scenario) -> rrb.Blueprint:
    """Opens on the workspace (Spatial2DView) with events below and the time series beside it."""
    history = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                tl,
                start=rrb.TimeRangeBoundary.infinite(),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )
            for tl in ("tick", "sim_time")
        ]
    )
    xr, yr = workspace_bounds(sc)
    workspace = rrb.Spatial2DView(
        origin="/",
        contents="/workspace/**",
        name="Workspace",
        background=(255, 255, 255),
        visual_bounds=rrb.VisualBounds2D(x_range=xr, y_range=[-yr[1], -yr[0]]),
        overrides={"/workspace/trails": history},
    )

    def series(path: str, name: str, legend: bool = False) -> rrb.TimeSeriesView:
        leg = rrb.PlotLegend(rrb.Corner2D.RightTop, visible=legend)
        return rrb.TimeSeriesView(origin=f"/plots/{path}", name=name, plot_legend=leg)

    key = rrb.Horizontal(
        series("lyapunov/L", "Lyapunov function L"),
        series("lyapunov/dLdt", "dL/dt", True),
        series("lyapunov/power", "power P of the imperfections"),
        series("formation", "formation error (m)", True),
        series("clearance", "min clearance (m)", True),
    )
    per_robot = rrb.Grid(
        series("v", "speed v", True),
        series("omega1", "tractor rate ω1"),
        series("theta1", "tractor heading θ1"),
        series("omega2", "trailer rate ω2"),
        series("theta2", "trailer heading θ2"),
        series("sigma1", "control σ1"),
        series("sigma2", "control σ2"),
        series("sigma3", "control σ3"),
        grid_columns=2,
    )
    left = rrb.Vertical(
        workspace, key, rrb.TextLogView(origin="/events", name="Events"), row_shares=[3.2, 1.5, 0.8]
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, per_robot, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following"),
    )


class Recorder:
    """Writes a run to Rerun: an .rrd file and/or a live viewer (see the module docstring).

    `path`: the .rrd file (None: no file). `connect`: also stream to running viewers at
    ``rerun+http://HOST:PORT/proxy`` (one address or several). `serve_web`: serve the web viewer
    from this process (live.WebViewer; its address is printed and kept in `web_url`; it stops at
    `close`: a run that keeps it longer starts its own and passes its `grpc_url` in `connect`).
    `spawn`: open a native viewer if there is a display, else print one line and go on.
    Ticks are buffered and sent every `batch` ticks or `flush_s` seconds, whichever comes first.
    `compact`: also write a copy in few large chunks during the run and put it in place of the
    file at `close`; a file cut short (SIGKILL) keeps its batches as they were sent
    (`repair_rrd` adds the footer).
    """

    def __init__(
        self,
        scenario: Scenario,
        path: Path | None,
        *,
        connect: str | Sequence[str] | None = None,
        serve_web: bool = False,
        spawn: bool = False,
        application_id: str = "trailerflock",
        recording_id: str | None = None,
        batch: int = 4096,
        flush_s: float = LIVE_S,
        compact: bool = True,
    ) -> None:
        self.scenario, self.path = scenario, None if path is None else Path(path)
        self.params = scenario.flock_params()
        self.n, self.batch, self.flush_s = scenario.n, int(batch), float(flush_s)
        self.compact = compact and self.path is not None
        self.application_id = application_id
        # the compacted copy: its stream, and per entity path what it has not been sent yet,
        # (ticks, times, descriptor, array, rows) per batch, and the rows per compacted chunk
        self._crec: rr.RecordingStream | None = None
        self._pending: dict[str, list[tuple]] = {}
        self._steps: dict[str, int] = {}
        self._blueprint = blueprint(scenario)
        self._events: list[tuple[int, float, str, str]] = []
        self.web_url: str | None = None
        self.grpc_url: str | None = None
        self.recording_id = recording_id or uuid.uuid4().hex
        self._closed = False
        self._rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        urls = (connect,) if isinstance(connect, str) else tuple(connect or ())
        self._viewers = Viewers(urls, serve_web, spawn)
        sinks = self._sinks()
        self.enabled = bool(sinks)
        self._alloc()
        self._tracker = ev.SplitRejoinTracker(self.params, scenario.H)
        self._prev: tuple[float, ...] | None = None  # t, L, dissipation, P of the last tick
        if not self.enabled:
            self._closed = True
            return
        self._rec.set_sinks(*sinks)
        self._rec.send_blueprint(self._blueprint)
        self._log_static(self._rec)
        if self.compact:
            self._open_compact()
        self._last_send = time.monotonic()
        atexit.register(self.close)

    # ------------------------------------------------------------------ outputs

    def _sinks(self) -> list:
        sinks: list = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # the compacted copy replaces this file at close: the live file needs no footer
            sinks.append(rr.FileSink(self.path, write_footer=not self.compact))
        urls = self._viewers.start(self.recording_id, self.path, self.application_id)
        if self._viewers.web is not None:
            self.web_url, self.grpc_url = self._viewers.web.url, self._viewers.web.grpc_url
        return sinks + [rr.GrpcSink(url) for url in urls]

    def _log_static(self, rec: rr.RecordingStream) -> None:
        sc, p, n = self.scenario, self.params, self.n
        col, ids = robot_colors(n), [str(i) for i in sc.ids]
        faint = np.concatenate([col, np.full((n, 1), 90, np.uint8)], axis=1)
        r1, r2 = p.radii
        obst, tg = np.asarray(p.obstacles).reshape(-1, 3), sc.target
        q, rings = len(obst), np.arange(0.05, 1.0, 0.04)
        fill = np.repeat((obst[:, 2:3] * rings).reshape(-1, 1), 2, axis=1)
        # fmt: off
        items = [
            # 2D views draw y downwards: the workspace frame flips it back (model y up).
            ("workspace", rr.Transform3D(scale=(1.0, -1.0, 1.0))),
            # filled discs as concentric rings (Points2D would be shaded like balls)
            ("workspace/obstacles/fill", rr.Ellipses2D(
                centers=np.repeat(obst[:, :2], len(rings), axis=0), half_sizes=fill,
                colors=(200, 200, 200), line_radii=0.03 * obst[:, 2].max(initial=1.0),
                draw_order=0.5)),
            ("workspace/obstacles", rr.Ellipses2D(
                centers=obst[:, :2], half_sizes=np.repeat(obst[:, 2:], 2, axis=1),
                colors=OBSTACLE_COLOR, line_radii=0.1, draw_order=1.0)),
            # labels on points: Ellipses2D labels ignore the flipping transform
            ("workspace/obstacles/labels", rr.Points2D(
                obst[:, :2], radii=0.01, colors=(30, 30, 30), show_labels=True,
                labels=[f"FO {i + 1}" for i in range(q)], draw_order=2.0)),
            ("workspace/target", rr.Ellipses2D(
                centers=[(tg.x, tg.y)], half_sizes=[(tg.radius, tg.radius)], colors=TARGET_COLOR,
                line_radii=0.08, draw_order=2.0)),
            ("workspace/target/label", rr.Points2D(
                [(tg.x, tg.y - tg.radius)], radii=0.01, colors=TARGET_COLOR, labels=["target"],
                show_labels=True, draw_order=2.0)),
            *[(f"workspace/{name}", rr.LineStrips2D.from_fields(
                colors=col, radii=0.06, draw_order=30.0))
              for name in ("tractors", "trailers", "hitches")],
            ("workspace/discs", rr.Ellipses2D.from_fields(
                half_sizes=[(r1, r1)] * n + [(r2, r2)] * n, colors=np.concatenate([faint, faint]),
                line_radii=0.03, draw_order=20.0)),
            ("workspace/ghost_targets", rr.Ellipses2D.from_fields(
                half_sizes=[(0.3, 0.3)] * (n - 1), colors=col[1:], line_radii=0.05,
                draw_order=25.0)),
            ("workspace/robots", rr.Points2D.from_fields(
                colors=col, radii=0.02, labels=ids, show_labels=True, draw_order=40.0)),
            ("workspace/trails", rr.Points2D.from_fields(colors=col, radii=0.07, draw_order=10.0)),
            *[(f"plots/{path}", rr.SeriesLines(colors=col, names=ids)) for path in
              ("v", "omega1", "omega2", "sigma1", "sigma2", "sigma3", "theta1", "theta2")],
            ("plots/formation/error", rr.SeriesLines(colors=col[1:], names=ids[1:])),
            ("plots/formation/distortion", rr.SeriesLines(
                colors=(150, 150, 150), names="distortion (shape)", widths=2.5)),
            ("plots/lyapunov/L", rr.SeriesLines(colors=(31, 119, 180), names="L", widths=2.0)),
            ("plots/lyapunov/dLdt", rr.SeriesLines(
                colors=[(31, 119, 180), (214, 39, 40), (44, 160, 44)], widths=[3.0, 1.5, 1.5],
                names=["dL/dt numeric (ΔL/Δt)", "−Σ(δ1v²+δ2ω1²+δ3ω2²), tick mean",
                       "−Σδ + P"])),
            ("plots/lyapunov/power", rr.SeriesLines(
                colors=(148, 103, 189), names="P", widths=2.0)),
            ("plots/clearance", rr.SeriesLines(
                colors=[OBSTACLE_COLOR, (214, 39, 40)], names=["robot–obstacle", "robot–robot"])),
        ]
        # fmt: on
        for path, archetype in items:
            if q or not path.startswith("workspace/obstacles"):
                rec.log(path, archetype, static=True)

    # ------------------------------------------------------------------ ticks

    def _alloc(self) -> None:
        b, n = self.batch, self.n
        self._k = np.empty(b, np.int64)
        self._t = np.empty(b)
        self._s = np.empty((b, n, 7))
        self._sg = np.empty((b, n, 3))
        self._L = np.empty(b)
        self._P = np.empty(b)
        self._fill = 0

    def log_tick(
        self,
        k: int,
        t: float,
        state: np.ndarray,
        sigma: np.ndarray,
        lyapunov: float,
        power: float = math.nan,
    ) -> None:
        """Record tick k at time t: state (n, 7), sigma (n, 3), L, and P over the period
        starting at tick k (agents.plant.power; NaN: not known). Cheap: sent in batches."""
        if self._closed:
            return
        i = self._fill
        self._k[i], self._t[i], self._L[i], self._P[i] = k, t, lyapunov, power
        self._s[i] = state
        self._sg[i] = sigma
        self._fill = i + 1
        if self._fill == self.batch or time.monotonic() - self._last_send > self.flush_s:
            self.flush()

    def log_ticks(
        self,
        k0: int,
        t: np.ndarray,
        state: np.ndarray,
        sigma: np.ndarray,
        lyapunov: np.ndarray,
        power: np.ndarray,
    ) -> None:
        """Record ticks k0 .. k0+m-1 at once (t, L, P (m,), state (m, n, 7), sigma (m, n, 3)):
        the same rows as m calls of `log_tick` (the in-process fast path hands over its chunks
        so)."""
        m, a = len(t), 0
        while a < m and not self._closed:
            i = self._fill
            b = min(m, a + self.batch - i)
            j = i + b - a
            self._k[i:j] = np.arange(k0 + a, k0 + b)
            self._t[i:j], self._L[i:j], self._P[i:j] = t[a:b], lyapunov[a:b], power[a:b]
            self._s[i:j] = state[a:b]
            self._sg[i:j] = sigma[a:b]
            self._fill, a = j, b
            if self._fill == self.batch or time.monotonic() - self._last_send > self.flush_s:
                self.flush()

    def log_event(self, k: int, t: float, kind: str, text: str) -> None:
        """An event (split, rejoin, contact, agent_lost, info) as a TextLog entry at tick k."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}: expected one of {EVENT_KINDS}")
        if self._closed:
            return
        idx = [rr.TimeColumn("tick", sequence=[k]), rr.TimeColumn("sim_time", duration=[t])]
        cols = rr.TextLog.columns(text=[f"{kind}: {text}"], level=[LEVELS[kind]])
        self._rec.send_columns("events", idx, cols)
        if self.compact:
            self._events.append((k, t, f"{kind}: {text}", LEVELS[kind]))

    def flush(self) -> None:
        """Send the buffered ticks and flush the sinks (without waiting for them)."""
        m, self._fill = self._fill, 0
        if m:
            with _sigint_deferred():  # a batch is sent whole or not at all
                self._send(m)
        self._last_send = time.monotonic()

    def _send(self, m: int) -> None:
        p, n = self.params, self.n
        # Copies: rerun keeps zero-copy views of the arrays it is given and encodes them later,
        # so the reused buffers must not reach it (every array below is freshly computed).
        k, t, L, P = self._k[:m].copy(), self._t[:m].copy(), self._L[:m].copy(), self._P[:m].copy()
        s, sg = self._s[:m], self._sg[:m]
        idx = (k, t, [rr.TimeColumn("tick", sequence=k), rr.TimeColumn("sim_time", duration=t)])
        send, scalars = self._put, self._scalars
        tractor, trailer, bar, b = _geometry(s, p)
        for name, pts in (("tractors", tractor), ("trailers", trailer), ("hitches", bar)):
            send(f"workspace/{name}", idx, _STRIPS_D, _strips(pts.reshape(m * n, -1, 2)), m)
        centres = _vec2(np.concatenate([b[:, :, 0], b[:, :, 1]], axis=1))
        send("workspace/discs", idx, _CENTERS_D, centres, m)
        send("workspace/trails", idx, _POSITIONS_D, _vec2(s[:, :, :2]), m)
        below = s[:, :, :2] - (0.0, p.radii[0] + 0.1)  # a label hangs below its anchor
        send("workspace/robots", idx, _POSITIONS_D, _vec2(below), m)
        if n > 1:
            g = ev.ghost_targets(s, p)
            send("workspace/ghost_targets", idx, _CENTERS_D, _vec2(g[:, 1:]), m)
            scalars("plots/formation/error", idx, ev.formation_error(s, p, g))
            dist = ev.distortion(s, p, g)
        else:
            dist = np.zeros(m)

        d1, d2, d3 = p.delta
        diss = (d1 * s[:, :, 4] ** 2 + d2 * s[:, :, 5] ** 2 + d3 * s[:, :, 6] ** 2).sum(axis=1)
        t_prev = np.concatenate([[np.nan], t[:-1]])
        L_prev = np.concatenate([[np.nan], L[:-1]])
        diss_prev = np.concatenate([[np.nan], diss[:-1]])
        P_prev = np.concatenate([[np.nan], P[:-1]])
        if self._prev is not None:
            t_prev[0], L_prev[0], diss_prev[0], P_prev[0] = self._prev
        self._prev = (float(t[-1]), float(L[-1]), float(diss[-1]), float(P[-1]))
        numeric = (L - L_prev) / (t - t_prev)
        theory = np.where(np.isnan(diss_prev), -diss, -0.5 * (diss + diss_prev))
        # along the true motion dL/dt = -sum(delta ...) + P (model.md §9): over the tick that
        # ends here, the tick mean of the first plus P of the tick's period (at its start)
        scalars("plots/lyapunov/L", idx, L)
        scalars("plots/lyapunov/dLdt", idx, np.stack([numeric, theory, theory + P_prev], axis=1))
        scalars("plots/lyapunov/power", idx, P)
        for j, name in enumerate(("v", "omega1", "omega2")):
            scalars(f"plots/{name}", idx, s[:, :, 4 + j])
        for j in range(3):
            scalars(f"plots/sigma{j + 1}", idx, sg[:, :, j])
        scalars("plots/theta1", idx, s[:, :, 2])
        scalars("plots/theta2", idx, s[:, :, 3])
        scalars("plots/formation/distortion", idx, dist)
        c_obst, c_robot = ev.clearances(s, p, b)
        clear = np.stack([c_obst, c_robot], axis=1)
        scalars("plots/clearance", idx, np.where(np.isfinite(clear), clear, np.nan))
        for ek, kind, et in self._tracker.feed(k, t, dist, c_obst):
            text = {
                ev.FORMED: "desired formation achieved",
                ev.SPLIT: "the flock splits near the obstacles",
                ev.REJOIN: "the flock rejoins its formation",
            }[kind]
            self.log_event(ek, et, "info" if kind == ev.FORMED else kind, text)

    def _scalars(self, path: str, idx: tuple, values: np.ndarray) -> None:
        flat = pa.array(np.array(values, dtype=np.float64).reshape(-1))  # always a copy
        self._put(path, idx, _SCALARS, flat, idx[0].shape[0])

    def _put(self, path: str, idx: tuple, descriptor, array: pa.Array, rows: int) -> None:
        """Send one batch of one entity (and pass it on to the compacted copy)."""
        k, t, columns = idx
        self._rec.send_columns(path, columns, [_column(descriptor, array, rows)])
        if self._crec is not None:
            self._pending.setdefault(path, []).append((k, t, descriptor, array, rows))
            self._compact_out(path, final=False)

    # ------------------------------------------------------------------ the compacted copy

    def _open_compact(self) -> None:
        """Start the compacted copy (written next to the file while the run goes on)."""
        assert self.path is not None
        self._ctmp = self.path.with_suffix(".compact.rrd")
        self._crec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        self._crec.set_sinks(rr.FileSink(self._ctmp))
        self._crec.send_blueprint(self._blueprint)
        self._log_static(self._crec)

    def _compact_out(self, path: str, *, final: bool) -> None:
        """Send whole chunks of about CHUNK_BYTES of `path`'s pending rows to the compacted copy
        (and, if `final`, the rest); keep the rest pending."""
        pieces = self._pending.get(path)
        if not pieces:
            return
        rows = sum(piece[4] for piece in pieces)
        step = self._steps.get(path)
        if step is None:  # every row of an entity has the same size: from its first batch
            size, first = pieces[0][3].nbytes, pieces[0][4]
            step = self._steps[path] = max(1, int(CHUNK_BYTES * first / max(size + 16 * first, 1)))
        if rows < step and not final:
            return
        k = np.concatenate([piece[0] for piece in pieces])
        t = np.concatenate([piece[1] for piece in pieces])
        array = pa.concat_arrays([piece[3] for piece in pieces])
        descriptor, per = pieces[0][2], len(array) // rows
        a = 0
        while rows - a >= step or (final and a < rows):
            b = min(rows, a + step)
            idx = [rr.TimeColumn("tick", sequence=k[a:b]),
                   rr.TimeColumn("sim_time", duration=t[a:b])]  # fmt: skip
            part = array.slice(a * per, (b - a) * per)
            self._crec.send_columns(path, idx, [_column(descriptor, part, b - a)])
            a = b
        if a < rows:
            rest = array.slice(a * per)
            self._pending[path] = [(k[a:], t[a:], descriptor, rest, rows - a)]
        else:
            del self._pending[path]

    def _finish_compact(self) -> None:
        """Send what is pending and the events to the compacted copy, close it and put it in
        place of the file (if any tick was recorded; else drop it)."""
        if not self._steps:
            self._crec.disconnect()
            self._ctmp.unlink(missing_ok=True)
            return
        for path in list(self._pending):
            self._compact_out(path, final=True)
        rec = self._crec
        if self._events:
            ek, et, text, level = zip(*self._events, strict=True)
            idx = [rr.TimeColumn("tick", sequence=np.array(ek, np.int64)),
                   rr.TimeColumn("sim_time", duration=np.array(et))]  # fmt: skip
            rec.send_columns("events", idx, rr.TextLog.columns(text=text, level=level))
        rec.flush(timeout_sec=60.0)
        rec.disconnect()
        self._ctmp.replace(self.path)

    # ------------------------------------------------------------------ end

    def close(self) -> None:
        """Send the buffer, flush and close every sink (then the .rrd verifies), compact the
        file; idempotent."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            atexit.unregister(self.close)
            try:
                self._rec.flush(timeout_sec=10.0)
            except RuntimeError as exc:  # a live viewer that went away; the file is complete
                _say(f"recording: {exc}")
            self._rec.disconnect()
            self._viewers.close()  # a web viewer of its own (serve_web) stops with it
        if self._crec is not None:
            with _sigint_deferred():  # the file is replaced whole or not at all
                self._finish_compact()
            self._crec, self._pending, self._events = None, {}, []

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
