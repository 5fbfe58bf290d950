"""trailerflock.recorder: the Rerun recording of a run.

`recording.py` logs rows to Rerun; `live.py` the live viewers (the web viewer a run serves);
`node.py` is the recorder process; `palette.py` the colours; `sdk.py` imports rerun.
"""
