"""The Rerun SDK, imported once for the recorder's modules (recording.py, live.py).

rerun reads RUST_LOG when it sets up its logging on import: its file-sink notice about
`write_footer=False` (the live file, which the compacted copy replaces) is silenced unless
RUST_LOG says otherwise, and the variable is not left behind for child processes.
"""

from __future__ import annotations

import os


def _import_rerun():
    if "RUST_LOG" in os.environ:
        import rerun
    else:
        os.environ["RUST_LOG"] = "warn,re_log_encoding::rrd::file_sink=error"
        try:
            import rerun
        finally:
            del os.environ["RUST_LOG"]
    import rerun.blueprint

    return rerun, rerun.blueprint


rr, rrb = _import_rerun()
