"""Visualisation of finished values: what a recording shows of a step (:mod:`viz.trace`), the
live observer that sends it while a run maps (:mod:`viz.live`), the watcher that finishes a
killed session's ``.rrd`` (:mod:`viz.rrd_guard`), rerun recordings (:mod:`viz.rerun_log`, the
one module that calls ``rr.*``) and matplotlib figures of runs, the demo, the Monte Carlo
comparison and the paper's experiments."""
