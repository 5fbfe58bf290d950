"""The bookkeeping of a run, free of I/O: each row of the flock is checked against the stop rules
and logged. The world process and the in-process run share it, so both end and log alike."""

from __future__ import annotations

import numpy as np

from ..agents.stepping import Stepper
from ..scenario import Scenario
from .assembler import Row, start_row
from .rules import Ending, check_tick, views_exact
from .trajectory import TrajectoryLog


class Lockstep:
    """Rows of the flock in, the trajectory log and the ending out (world and in-process run)."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        self.p = scenario.flock_params()
        self.stepper = Stepper(self.p, scenario.dt, scenario.substeps)
        self.log = TrajectoryLog(scenario.n)
        self.last_tick = int(round(scenario.t_max / scenario.H))

    def start(self) -> None:
        """Log row 0 (the start state), unless a row is logged already."""
        if not self.log.t:
            self.take(start_row(self.sc))

    def take(self, row: Row) -> Ending | None:
        """Log one complete row; return the ending if the run ends at it."""
        if row.tick == 0:
            start = row.state
            self.log.append(
                0.0, start, self.stepper.lyapunov(start), self.stepper.clearances(start)
            )
            return None
        clear = self.stepper.clearances(row.state)
        self.log.applied(row.sigma)
        ending = check_tick(
            row.tick, row.t, row.state, clear, self.p, self.sc.ids, self.last_tick,
            row.reports,
            exact=views_exact(self.sc.comm.peer_model, row.peer_age),
        )  # fmt: skip
        if ending is not None and not np.isfinite(row.state).all():
            return ending
        self.log.append(row.t, row.state, self.stepper.lyapunov(row.state), clear, row.peer_age)
        return ending

    def arrays(self) -> dict[str, np.ndarray]:
        final = self.log.state[-1]
        return self.log.arrays(final_sigma=self.stepper.sigma(final))
