"""The bookkeeping of a run, free of I/O: each row of the flock is checked against the stop rules
and logged. The world process and the in-process run share it, so both end and log alike.

With a plant whose lengths differ from the model's (`Plant.mismatched`), the clearances and
contacts are measured in each robot's true geometry (`kernel.clearances` with a geometry,
`agents.violations.true_violations`); otherwise the kernel's nominal check runs, as it always
did. For every period the power P the imperfections fed into L is logged beside sigma
(model.md §9)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..agents import kernel
from ..agents.controllers import law_kind
from ..agents.peer_models import get as peer_model_of
from ..agents.plant import Plant, power, true_geometry
from ..agents.stepping import Stepper
from ..scenario import Scenario
from .assembler import Row, start_row
from .rules import FAILURES, Ending, check_tick, fault_ending, views_exact
from .trajectory import TrajectoryLog

Judge = Callable[[Row], Ending | None]  # the world's referee of a row (world/node.py)


class PowerMeter:
    """P over a period (model.md §9.5): `agents.plant.power` at the true state the period starts
    from, with the accelerations the robots really had over it (`Row.accel`) and each robot's
    true L1/2 where the lengths are mismatched (`half_l1`, None: nominal). The world's log and
    the recorder both measure with it."""

    def __init__(self, packed: tuple[np.ndarray, ...], half_l1: np.ndarray | None = None):
        self.packed = packed
        self.half_l1 = half_l1

    @staticmethod
    def of(scenario: Scenario, packed: tuple[np.ndarray, ...]) -> PowerMeter:
        plant = scenario.robot_plant()
        if not plant.mismatched:
            return PowerMeter(packed)
        return PowerMeter(packed, true_geometry(scenario.flock_params(), plant)[:, 0].copy())

    def __call__(self, state: np.ndarray, accel: np.ndarray) -> float:
        with np.errstate(all="ignore"):
            return power(state, accel, self.half_l1, self.packed)


class Lockstep:
    """Rows of the flock in, the trajectory log and the ending out (world and in-process run).

    `plant`: the flock's true plant (default: the scenario's). `laws`: robot id -> the kind of
    its law ("lbcs", "residual" or "sampled", `controllers.law_kind`) where the scenario's specs
    do not tell (a law object of this process, a learning environment's robots): a residual
    law keeps LbCS's endings, and P is measured unless every robot runs the paper's law."""

    def __init__(
        self, scenario: Scenario, plant: Plant | None = None,
        laws: dict[str, str] | None = None,
    ):  # fmt: skip
        self.sc = scenario
        self.p = scenario.flock_params()
        self.stepper = Stepper(self.p, scenario.dt, scenario.substeps)
        self.plant = plant if plant is not None else scenario.robot_plant()
        # each robot's true hl, h, r1, r2 where they differ from the model's, else None
        self.geometry = true_geometry(self.p, self.plant) if self.plant.mismatched else None
        self.half_l1 = None if self.geometry is None else self.geometry[:, 0].copy()
        self.meter = PowerMeter(self.stepper.packed, self.half_l1)
        self.carries_plant = not self.plant.moves_as_model  # agents send their plant rows
        self.ideal = self.plant.ideal  # read on every row
        kinds = {r: law_kind(c) for r, c in zip(scenario.ids, scenario.controllers(), strict=True)}
        kinds.update(laws or {})
        # P is 0 by construction only under the model's own law, as it is
        self.lbcs = all(kind == "lbcs" for kind in kinds.values())
        # robots under a sampled-data law: their agents' stale-view overlaps are not endings
        self.sampled = {r for r, kind in kinds.items() if kind == "sampled"}
        self.log = TrajectoryLog(scenario.n, self.p.delta, self.carries_plant)
        self.last_tick = int(round(scenario.t_max / scenario.H))
        # its agents' stale-view overlaps are predictions (not contacts) unless views are exact
        self.stale_predictions = peer_model_of(scenario.comm.peer_model).stale_predictions

    def start(self) -> None:
        """Log row 0 (the start state), unless a row is logged already."""
        if not self.log.t:
            self.take(start_row(self.sc))

    def clearances(self, state: np.ndarray) -> np.ndarray:
        """`kernel.clearances` at `state`, in the true geometry when it differs."""
        if self.geometry is None:
            return self.stepper.clearances(state)
        sc, _, _, obst = self.stepper.packed
        return kernel.clearances(np.ascontiguousarray(state, np.float64), sc, obst, self.geometry)

    def power(self, before: np.ndarray, row: Row, exact: bool) -> float:
        """P over the period that ended at `row`, at the true state `before` it started from;
        `exact`: `exact(row)`, where P is 0 without evaluation."""
        if row.plant is None and exact:
            return 0.0  # every agent's sigma was the law's at the true flock, applied as is
        return self.meter(before, row.accel)

    def exact(self, row: Row) -> bool:
        """Every agent integrated the true flock over the period that ended at `row`: current,
        noise-free views under a model that moves the peers, and robots that move as the model."""
        return self.ideal and views_exact(self.sc.comm.peer_model, row.peer_age)

    def take(self, row: Row, judge: Judge | None = None) -> Ending | None:
        """Log one complete row; return the ending if the run ends at it.

        `judge(row)` (the world's referee): called for every row the stop rules do not end as a
        failure (outside the domain of L a robot's motion is no longer bounded); an ending it
        returns is the run's, and the row is not logged."""
        if row.reports and (fault := fault_ending(row.tick - 1, row.t - self.sc.H, row.reports)):
            return fault  # a law failed at the previous tick: this row was never computed
        if row.tick == 0:
            if judge is not None and (ending := judge(row)) is not None:
                return ending
            start = row.state
            self.log.append(0.0, start, self.stepper.lyapunov(start), self.clearances(start))
            return None
        clear = self.clearances(row.state)
        exact = self.exact(row)
        reports = row.reports
        if self.sampled and not exact:
            # `prediction` is LbCS's ending (its law is evaluated outside the domain of L from
            # then on); another law met a peer's stale row inside its own integration, which
            # ends nothing: contacts are decided on the true flock
            reports = [v for v in reports
                       if not (v.between_robots and v.detected_by in self.sampled)]  # fmt: skip
        ending = check_tick(
            row.tick, row.t, row.state, clear, self.p, self.sc.ids, self.last_tick,
            reports,
            exact=exact or not self.stale_predictions,
            geometry=self.geometry,
        )  # fmt: skip
        judged = ending is None or ending.outcome not in FAILURES
        if judged and judge is not None and (implausible := judge(row)) is not None:
            return implausible  # not the robots' truth: nothing of the row is logged
        before = self.log.state[-1] if self.log.state else None
        P = math.nan if before is None else self.power(before, row, exact and self.lbcs)
        self.log.applied(row.sigma, P, row.plant)
        if ending is not None and not np.isfinite(row.state).all():
            return ending
        self.log.append(row.t, row.state, self.stepper.lyapunov(row.state), clear, row.peer_age)
        return ending

    def arrays(self) -> dict[str, np.ndarray]:
        final = self.log.state[-1]
        return self.log.arrays(final_sigma=self.stepper.sigma(final))
