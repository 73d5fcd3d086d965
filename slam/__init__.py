"""Line SLAM over the lines of :mod:`features`: the names a library user needs.

    from slam import SlamConfig, SimulatedSource, build_line_slam, run

Each name is imported on first use (``import slam`` stays cheap: gtsam, numba and the rest
load with the code that needs them). Where things live:

- :mod:`slam.line_slam` — the per-scan recipe; :mod:`slam.pipeline` — the loop over a source;
  :mod:`slam.sources` — the sources; :mod:`slam.config` — the configuration;
- :mod:`slam.core` — the estimator interface, SE(2) relative poses, models, kernels, results,
  the map's extents; :mod:`slam.frontend` — association, scan matching, loop closure;
  :mod:`slam.backends` — the registry, the EKF, the factor graph; :mod:`slam.evaluation` —
  metrics and the relations metric; :mod:`slam.io` — files and reports; :mod:`slam.jobs` —
  whole-run jobs; :mod:`slam.cli` — the command line.
"""

from __future__ import annotations

import importlib

#: each public name and the module that defines it
_NAMES = {
    "LineSlam": "slam.line_slam",
    "StepRecord": "slam.line_slam",
    "build_line_slam": "slam.line_slam",
    "SlamConfig": "slam.config",
    "command_defaults": "slam.config",
    "read_config": "slam.config",
    "resolve": "slam.config",
    "run": "slam.pipeline",
    "Observers": "slam.pipeline",
    "SimulatedSource": "slam.sources",
    "LogSource": "slam.sources",
    "LiveSource": "slam.sources",
    "ESTIMATORS": "slam.backends.registry",
    "ESTIMATOR_NAMES": "slam.backends.registry",
    "Estimator": "slam.core.estimator",
    "RunResult": "slam.core.result",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
        globals()[name] = value  # later reads skip this function
        return value
    raise AttributeError(f"module 'slam' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_NAMES))
