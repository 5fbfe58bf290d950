"""trailerflock.experiment: what a user drives.

The launcher, the in-process run, sweeps, plots, run files, the CLI and the Python API.
"""
