"""The observer process: streams the run to rerun, checks it against the paper's theorems,
writes ``trajectory.npz``, ``report.json`` and ``run.rrd``, and exits with the verdict.

The only package that imports rerun. Imports ``swarm`` only otherwise.
"""
