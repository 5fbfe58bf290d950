"""The Python API (`import trailerflock`): scenarios, runs, results, sweeps, studies, margins.

    sc = trailerflock.load("line").with_comm(delay=0.2, peer_model="hold")
    res = trailerflock.run(sc.with_time(t_max=200))     # in-process; distributed=True for Zenoh
    res.outcome, res.summary["min_clearance_robot"], res.state.shape
    res.to_dataframe(); res.plot(); res.show()
    with trailerflock.run("line", serve_web=True) as res:  # the web viewer stays up until closed
        print(res.viewer.url)

    trailerflock.margin("arrowhead", "compensate", max_delay=10).margin   # delay, ticks of H

Bad input raises an `InputError` (`ScenarioError`, `RunFolderError`, `OptionError`,
`ExperimentError` for sweeps, studies and margin searches) whose message
is the line the CLI prints after `trailerflock: error:`. The CLI is a thin layer over this module.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..agents.controllers import ControllerSpec, is_residual, spec_of
from ..agents.params import STATE_FIELDS
from ..scenario import (
    InputError,
    Scenario,
    ScenarioError,
    builtin_names,
    from_dict,
    load,
    loads,
    to_dict,
    to_toml,
)
from ..scenario.format import is_toml_value
from ..scenario.generate import GeneratorError, generate, generate_one
from . import runfolder
from .acl import acl_files
from .core import ExperimentError
from .options import DEFAULT_AGENT_TIMEOUT, RunOptions
from .runfolder import RunFolderError

if TYPE_CHECKING:
    from ..recorder.live import WebViewer
    from .margin import Margin

__all__ = [
    "as_scenario",
    "ExperimentError",
    "GeneratorError",
    "InputError",
    "OptionError",
    "Result",
    "RunFolderError",
    "RunOptions",
    "Scenario",
    "ScenarioError",
    "StudyResult",
    "SweepResult",
    "builtin_names",
    "from_dict",
    "generate",
    "generate_one",
    "load",
    "loads",
    "margin",
    "open_run",
    "options",
    "run",
    "run_with",
    "study",
    "sweep",
    "to_dict",
    "to_toml",
]

ARRAYS = ("t", "state", "sigma", "lyapunov", "clearance", "peer_age")
OPTIONAL_ARRAYS = ("power", "dissipation", "actuator", "disturbance")  # absent from older runs
SIGMA_FIELDS = ("sigma1", "sigma2", "sigma3")


class OptionError(InputError):
    """A run or sweep option out of range (agent timeout, realtime rate, wire, jobs, ...)."""


def _pandas():
    try:
        import pandas
    except ImportError:
        raise ImportError(
            "to_dataframe() needs pandas, which is not installed: pip install pandas"
        ) from None
    return pandas


@dataclass
class Result:
    """A finished run: its outcome, summary.json, and trajectory.npz as numpy arrays.

    t (K,), state (K, n, 7) = x, y, theta1, theta2, v, omega1, omega2, sigma (K, n, 3),
    lyapunov (K,), clearance (K, 2) = (robot-obstacle, robot-robot), peer_age (K, n) in ticks,
    power and dissipation (K,) (dL/dt = dissipation + power, model.md §9.5), and for robots
    that move differently from the model actuator and disturbance (K, n, 3) (None otherwise);
    row 0 is the start, then one row per tick H. `folder` holds the files. A run with
    `serve_web` keeps its web viewer (`viewer`: `.url`, `.keep()`, `.close()`) serving the
    whole run until `close()` (also at the end of a `with` block, or of the process)."""

    outcome: str
    reason: str
    summary: dict
    folder: Path
    scenario: Scenario
    t: np.ndarray
    state: np.ndarray
    sigma: np.ndarray
    lyapunov: np.ndarray
    clearance: np.ndarray
    peer_age: np.ndarray
    power: np.ndarray | None = None
    dissipation: np.ndarray | None = None
    actuator: np.ndarray | None = None
    disturbance: np.ndarray | None = None
    figures: list[Path] = field(default_factory=list)
    viewer: WebViewer | None = field(default=None, repr=False, compare=False)

    def close(self) -> None:
        """Stop the web viewer's server (if the run served one); idempotent."""
        if self.viewer is not None:
            self.viewer.close()

    def __enter__(self) -> Result:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def converged(self) -> bool:
        return self.outcome == "converged"

    @property
    def recording(self) -> Path | None:
        """recording.rrd of this run, or None for a run without a recording."""
        path = self.folder / "recording.rrd"
        return path if path.exists() else None

    def to_dataframe(self):
        """A pandas DataFrame, one row per (tick, robot): tick, t, robot, the state, sigma,
        peer_age, and the tick's lyapunov, clearance_obstacle and clearance_robot."""
        pd = _pandas()
        K, n = self.state.shape[:2]
        ids = self.scenario.ids
        cols: dict[str, Any] = {
            "tick": np.repeat(np.arange(K), n),
            "t": np.repeat(self.t, n),
            "robot": np.tile(np.array(ids, dtype=object), K),
        }
        for k, name in enumerate(STATE_FIELDS):
            cols[name] = self.state[:, :, k].reshape(-1)
        for k, name in enumerate(SIGMA_FIELDS):
            cols[name] = self.sigma[:, :, k].reshape(-1)
        cols["peer_age"] = self.peer_age.reshape(-1)
        cols["lyapunov"] = np.repeat(self.lyapunov, n)
        cols["clearance_obstacle"] = np.repeat(self.clearance[:, 0], n)
        cols["clearance_robot"] = np.repeat(self.clearance[:, 1], n)
        return pd.DataFrame(cols)

    def plot(self) -> list[Path]:
        """Write the paper's figures (PNG) into the run folder; return their paths."""
        from .plots import plot_run

        self.figures = plot_run(self.folder, self.scenario)
        return self.figures

    def show(self, *, width: int | None = None, height: int | None = None) -> None:
        """Open the recording in a notebook cell (needs rerun's notebook support)."""
        path = self.recording
        if path is None:
            raise RunFolderError(f"{self.folder} holds no recording.rrd (the run had record=False)")
        import rerun as rr
        from rerun import notebook

        if not notebook.HAS_NOTEBOOK:
            raise ImportError(
                "showing a recording in a notebook needs rerun's notebook support, which is not"
                f" installed: pip install rerun-notebook (or watch it with `rerun {path}`)"
            )
        rec = rr.RecordingStream("trailerflock", recording_id=self.folder.name)
        rec.notebook_show(width=width, height=height)
        rec.log_file_from_path(path)


@dataclass
class SweepResult:
    """A finished sweep: one row per run (the columns of sweep.csv), and its folder."""

    rows: list[dict]
    folder: Path

    @property
    def figure(self) -> Path:
        return self.folder / "sweep.png"

    def to_dataframe(self):
        """The rows as a pandas DataFrame (columns as in sweep.csv)."""
        from .core import COLUMNS

        return _pandas().DataFrame(self.rows, columns=list(COLUMNS))


@dataclass
class StudyResult:
    """A study's table (one row per run, plan order) and per-cell statistics, and its folder
    (study.parquet, study.csv, cells.csv, study.png)."""

    rows: list[dict]
    cells: list[dict]
    folder: Path
    complete: bool

    @property
    def figure(self) -> Path:
        return self.folder / "study.png"

    def column(self, name: str) -> np.ndarray:
        """One column of the table as a numpy array (None as NaN in a numeric column)."""
        values = [r.get(name) for r in self.rows]
        if all(v is None or isinstance(v, int | float) for v in values):
            return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        return np.array(["" if v is None else str(v) for v in values])

    def table(self):
        """The table as a pyarrow Table (as in study.parquet)."""
        import pyarrow.parquet as pq

        return pq.read_table(self.folder / "study.parquet")

    def to_dataframe(self):
        """The table as a pandas DataFrame."""
        return _pandas().DataFrame(self.rows)


# ---------------------------------------------------------------- scenarios and options


def as_scenario(source: Scenario | str | Path | dict) -> Scenario:
    """A Scenario from a Scenario, a built-in name, a TOML path, or a dict (validated)."""
    if isinstance(source, Scenario):
        return source
    if isinstance(source, dict):
        return from_dict(source)
    if isinstance(source, str | Path):
        return load(source)
    raise ScenarioError(
        f"a scenario must be a Scenario, a name, a path or a dict, got {type(source).__name__}"
    )


def options(**settings: Any) -> RunOptions:
    """RunOptions from keyword arguments; a bad value raises OptionError naming it."""
    known = {f.name for f in fields(RunOptions)}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise OptionError(f"unknown run option(s) {unknown}; known: {sorted(known)}")
    try:
        return RunOptions(**settings)
    except (ValueError, TypeError) as exc:
        raise OptionError(str(exc)) from None


# ---------------------------------------------------------------- runs


def run_with(
    sc: Scenario,
    opts: RunOptions,
    *,
    strict_delay: bool = False,
    controllers: Mapping[str, Any] | None = None,
) -> Result:
    """Run `sc` as `opts` says, in a folder claimed for the run (see runfolder); the Result.
    `controllers`: robot id -> law (see `run`)."""
    sc.comm_model(strict=strict_delay)
    sc, objects = with_laws(sc, controllers or {}, opts.distributed)
    for rid in opts.external:
        _robot(sc, rid, "external")
    if opts.acl is not None:
        acl_files(opts.acl, sc.ids)  # a missing file is refused before the folder is claimed
    from . import launcher

    viewers = None
    if opts.record and (opts.connect_viewer or opts.serve_web or opts.spawn):
        from ..recorder.live import Viewers

        connect = (opts.connect_viewer,) if opts.connect_viewer else ()
        viewers = Viewers(connect, opts.serve_web, opts.spawn)
    try:
        with runfolder.claim(opts.out, sc.name, overwrite=opts.overwrite) as claim:
            if opts.distributed:
                launcher.run_distributed(sc, opts, claim.path, viewers)
            else:
                launcher.run_inprocess(sc, opts, claim.path, viewers, objects)
            result = open_run(claim.path)
            if opts.plots:
                result.plot()
    except BaseException:
        if viewers is not None:
            viewers.close()
        raise
    result.viewer = viewers.web if viewers is not None else None
    return result


def _robot(sc: Scenario, rid: str, what: str) -> None:
    """OptionError unless `rid` is one of the scenario's robots (`what` names the option)."""
    if rid not in sc.ids:
        raise OptionError(
            f"{what}: no robot {rid!r} in scenario {sc.name} (robots: {', '.join(sc.ids)})"
        )


def with_laws(
    sc: Scenario, controllers: Mapping[str, Any], distributed: bool
) -> tuple[Scenario, dict[int, Any]]:
    """`sc` with the laws of `controllers` (robot id or "*" -> a built-in name, a dotted path,
    a ControllerSpec or a law object) written into it, and the objects that only this process
    can run (robot index -> object: neither a dataclass nor a spec; their class is named in the
    scenario). Distributed runs rebuild every law in the agent processes from the scenario."""
    specs: dict[str, ControllerSpec] = {}
    objects: dict[int, Any] = {}
    for rid, law in controllers.items():
        if rid != "*":
            _robot(sc, rid, "controllers")
        if (not isinstance(law, str | ControllerSpec) and not callable(getattr(law, "sigma", None))
                and not is_residual(law)):  # fmt: skip
            raise OptionError(
                f"controllers[{rid!r}]: {type(law).__name__} has no method sigma(knowledge)"
                " or residual(knowledge)"
            )
        spec = spec_of(law)
        if spec is not None and not is_toml_value(dict(spec.params)):
            spec = None  # fields that a scenario file cannot hold: an object of this process
        if spec is None:
            if distributed:
                raise OptionError(
                    f"controllers[{rid!r}]: a {type(law).__name__} object cannot be rebuilt in an"
                    " agent process; give a dataclass instance, a ControllerSpec or"
                    " 'package.module:Class' for a distributed run"
                )
            cls = type(law)
            spec = ControllerSpec(f"{cls.__module__}:{cls.__qualname__}".replace("<", "_"))
            for i, r in enumerate(sc.ids):
                if rid in ("*", r):
                    objects[i] = law
        elif distributed and spec.path.startswith("__main__:"):
            raise OptionError(
                f"controllers[{rid!r}]: {spec.path[9:]} is defined in __main__ (a notebook or a"
                " script), which an agent process cannot import: put it in a module on the"
                " path, or run in-process"
            )
        elif rid == "*":
            for i in range(sc.n):
                objects.pop(i, None)
        else:
            objects.pop(sc.ids.index(rid), None)
        specs[rid] = spec
    if not specs:
        return sc, objects
    try:
        return sc.with_controllers(specs), objects
    except ScenarioError as exc:
        raise OptionError(str(exc)) from None


def run(
    scenario: Scenario | str | Path,
    *,
    distributed: bool = False,
    out: Path | str | None = None,
    overwrite: bool = False,
    record: bool = True,
    plots: bool = False,
    progress: bool = False,
    strict_delay: bool = False,
    realtime: float | None = None,
    agent_timeout: float = DEFAULT_AGENT_TIMEOUT,
    wire: str = "relay",
    connect_viewer: str | None = None,
    serve_web: bool = False,
    spawn: bool = False,
    controllers: Mapping[str, Any] | None = None,
    external: Iterable[str] = (),
    linger: float = 0.0,
) -> Result:
    """Run a scenario (a Scenario, built-in name or TOML path) to its end; return the Result.

    In this process by default (the bitwise reference), or with `distributed=True` as world,
    agent and recorder processes over Zenoh. The files go to `out` (default runs/NAME-TIMESTAMP),
    which must not hold another run unless `overwrite`. `strict_delay` refuses delays that are
    not whole multiples of H; the other settings are those of `trailerflock run`. With
    `serve_web`, the web viewer's address is printed when it listens, before the run starts, and
    the Result keeps it serving until `Result.close()` (or `with tf.run(...) as res:`).

    `controllers` (robot id, or "*" for every robot -> a law: a built-in name such as "apf", a
    dotted path "package.module:Class", a ControllerSpec, or a law object, e.g.
    `{"A3": MyLaw(gain=2.0)}`) replace the scenario's laws (docs/controllers.md); a law object
    that is not a dataclass runs in-process only. `external` (robot ids; distributed only)
    starts every process but those robots' agents and waits `agent_timeout` s for programs that
    take their place (docs/wire.md); run.json's `external` says how to join. `linger` (s,
    distributed) keeps the world serving the run's history after the end."""
    sc = as_scenario(scenario)
    opts = options(
        out=None if out is None else Path(out),
        overwrite=overwrite,
        distributed=distributed,
        record=record,
        plots=plots,
        connect_viewer=connect_viewer,
        serve_web=serve_web,
        spawn=spawn,
        realtime=realtime,
        agent_timeout=agent_timeout,
        wire=wire,
        progress=progress,
        external=tuple(external),
        linger=linger,
    )
    return run_with(sc, opts, strict_delay=strict_delay, controllers=controllers)


def open_run(folder: Path | str) -> Result:
    """The Result of a finished run, read from its folder."""
    folder = Path(folder)
    missing = [
        name
        for name in ("trajectory.npz", "summary.json", "scenario.toml")
        if not (folder / name).is_file()
    ]
    if missing:
        raise RunFolderError(f"{folder} holds no finished run (no {', '.join(missing)})")
    try:
        summary = json.loads((folder / "summary.json").read_text())
        with np.load(folder / "trajectory.npz") as z:
            arrays = {k: z[k] for k in ARRAYS}
            arrays.update({k: z[k] for k in OPTIONAL_ARRAYS if k in z.files})
    except (OSError, ValueError, KeyError) as exc:
        raise RunFolderError(f"{folder}: the run's files cannot be read ({exc})") from None
    sc = load(folder / "scenario.toml")
    return Result(
        outcome=str(summary["outcome"]),
        reason=str(summary.get("reason", "")),
        summary=summary,
        folder=folder,
        scenario=sc,
        **arrays,
    )


# ---------------------------------------------------------------- sweeps


def _values(value: Any) -> tuple:
    return tuple(value) if isinstance(value, Iterable) and not isinstance(value, str) else (value,)


def sweep(
    scenario: Scenario | str | Path,
    *,
    delay: float | Iterable[float] = 0.0,
    jitter: float | Iterable[float] = 0.0,
    drop: float | Iterable[float] = 0.0,
    peer_model: str | Iterable[str] = "predict",
    seeds: int = 1,
    t_max: float | None = None,
    jobs: int | None = None,
    distributed: bool = False,
    strict_delay: bool = False,
    out: Path | str | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> SweepResult:
    """Run every combination of peer model x delay x jitter x drop, with seeds 0..seeds-1 (see
    `trailerflock sweep`); the rows of sweep.csv, also written with sweep.png into `out`
    (default runs/sweep-NAME-TIMESTAMP)."""
    import os

    from . import sweep as sw

    base = as_scenario(scenario)
    if t_max is not None:
        base = base.with_time(t_max=t_max)
    delays, jitters, drops = _values(delay), _values(jitter), _values(drop)
    models = _peer_models(_values(peer_model))
    if jobs is not None and jobs < 1:
        raise ExperimentError(f"jobs must be at least 1, got {jobs}")
    sw.check_ranges(delays, jitters, drops)
    tasks = sw.plan(base, sw.cells(models, delays, jitters, drops), seeds, strict=strict_delay)
    with runfolder.claim(out, f"sweep-{base.name}", overwrite=overwrite) as claim:
        rows = sw.sweep(base, tasks, claim.path, jobs=jobs or os.cpu_count() or 1,
                        distributed=distributed, progress=progress)  # fmt: skip
    return SweepResult(rows=rows, folder=claim.path)


def _peer_models(models: tuple) -> tuple[str, ...]:
    from ..scenario import PEER_MODELS

    unknown = [m for m in models if not isinstance(m, str) or m not in PEER_MODELS]
    if unknown:
        raise ExperimentError(f"unknown peer model(s) {unknown}; choose from {list(PEER_MODELS)}")
    return models


def margin(scenario: Scenario | str | Path, peer_model: str, **settings: Any) -> Margin:
    """The margin of a scenario under `peer_model`, as `trailerflock margin` finds and prints it
    (the command calls this): the harshest value of the knob `over` (default "delay"; "delay"
    and "jitter" in whole ticks of H up to `max_delay`, "drop" or a [plant] field bisected over
    [low, high] to `tol`) for which the run converges (with `accept_t_max=True`, also reaches
    t_max without a failure), every other setting fixed: delay, jitter (s), drop, burst
    ((to_bad, to_good)), range_m, seed, t_max, jobs, cluster (the keywords of
    experiment.margin.margin). The Margin's `margin`, `first_fail`, `failure` (that run's row),
    `runs`; `describe()` is the command's text and `to_json()` its --json line."""
    from . import margin as mg

    return mg.margin(as_scenario(scenario), peer_model, **settings)


def study(
    spec: str | Path | dict,
    out: str | Path | None = None,
    *,
    jobs: int | None = None,
    cluster: str | None = None,
    progress: bool = False,
    flush_s: float = 2.0,
) -> StudyResult:
    """Run a study (docs/studies.md): `spec` is a TOML path or the same table as a dict; `out`
    its folder (default runs/study-NAME). Resumes a folder that holds this spec's table;
    `cluster` is a Dask scheduler address or scheduler file (the `cluster` extra); the table is
    rewritten at most every `flush_s` seconds as runs finish (0: after every run)."""
    import tomli_w

    from . import study as st

    if isinstance(spec, dict):
        parsed = st.parse_spec(spec)
        text = tomli_w.dumps(spec)
        folder = Path(out) if out is not None else Path("runs") / f"study-{parsed.name}"
    else:
        parsed, text = st.read_spec(spec)
        folder = Path(out) if out is not None else st.default_folder(Path(spec))
    res = st.study(parsed, text, folder, jobs=jobs, cluster=cluster, progress=progress,
                   flush_s=flush_s)
    return StudyResult(res.rows, res.cells, res.folder, res.complete)
