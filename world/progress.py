"""A progress line for long runs: sim time, L, minimum clearance, ticks/s and RK4 steps/s."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


class Progress:
    """tqdm over simulated time; cheap to call every tick (refreshes a few times a second)."""

    def __init__(self, t_max: float, substeps: int, label: str, enabled: bool = True):
        self.substeps = substeps
        self.t0 = time.perf_counter()
        self.bar = tqdm(
            total=round(t_max, 6),
            unit="s",
            desc=label,
            disable=not enabled,
            file=sys.stderr,
            dynamic_ncols=True,
            mininterval=0.25,
            bar_format="{desc} {percentage:3.0f}%|{bar:20}| t={n:.1f}/{total:.0f} {postfix}",
        )
        self._shown = 0.0
        self._next = 0.0

    def start(self) -> None:
        """Tick 0: rates count from now (not from the start of the processes)."""
        self.t0 = time.perf_counter()

    def waiting(self, text: str) -> None:
        """Before tick 0: say whom the run waits for."""
        self.bar.set_postfix_str(text, refresh=True)

    def update(self, tick: int, t: float, L: float, clearance: float, note: str = "") -> None:
        now = time.perf_counter()
        if now < self._next:
            return
        self._next = now + 0.25
        rate = tick / max(now - self.t0, 1e-9)
        self.bar.set_postfix_str(
            f"L={L:.4g} clear={clearance:.3g} {rate:,.0f} ticks/s"
            f" {rate * self.substeps:,.0f} steps/s{note}",
            refresh=False,
        )
        self.bar.update(t - self._shown)
        self._shown = t

    def close(self, message: str = "") -> None:
        self.bar.close()
        if message and not self.bar.disable:
            print(message, file=sys.stderr)
