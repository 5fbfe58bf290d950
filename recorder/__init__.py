"""trailerflock.recorder: the Rerun recording of a run.

`recording.py` logs rows to Rerun; `node.py` is the recorder process; `palette.py` the colours.
"""
