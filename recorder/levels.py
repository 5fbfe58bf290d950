"""The recording's log level of each event kind (a split is a warning, a contact critical).

Apart from `recording.py` so that what only needs the kinds (the recorder process's command line,
`trailerflock --help`) does not import rerun."""

from __future__ import annotations

LEVELS = {"split": "WARN", "rejoin": "INFO", "contact": "CRITICAL", "constraint": "CRITICAL",
          "prediction": "ERROR", "not_finite": "CRITICAL", "agent_lost": "ERROR",
          "agent_timeout": "ERROR", "implausible": "ERROR", "recorder_lost": "ERROR",
          "world_lost": "ERROR", "info": "INFO"}  # fmt: skip
EVENT_KINDS = tuple(LEVELS)


def event_kind(outcome: str) -> str:
    """The event kind of a run's ending: the outcome itself if it is a kind, else "info"."""
    return outcome if outcome in LEVELS else "info"
