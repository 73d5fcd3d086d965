"""Visualisation of finished values: the trace observer (:mod:`viz.trace`), rerun recordings
(:mod:`viz.rerun_log`, the one module that calls ``rr.*``) and matplotlib figures of the demo,
the Monte Carlo comparison and the paper's experiments."""
