"""Status codes of the compiled polar line fit, and the incidence limit behind one of them.

The fit kernels in :mod:`features._kernels` return one of these integers per segment;
:mod:`features.polar_fit` turns the failures into :class:`features.FeatureError` messages and
re-exports the names. They live in this module of their own so that the kernels need nothing
from :mod:`features.polar_fit`.

- ``FIT_OK`` (0): Gauss-Newton converged (or, for the quick fit with no iterations, the PCA
  line's geometry allows the eq. 11 covariance); alpha, d and the covariance are valid.
- ``FIT_NOT_CONVERGED`` (1): the iteration limit was reached before the step fell below the
  tolerance; :func:`features.fit_line` raises, :func:`features.fit_lines` marks the segment
  as failed.
- ``FIT_DEGENERATE`` (2): all points on one ray through the sensor, or a singular H^T H: no line
  in polar form can be fitted.
- ``FIT_INVISIBLE`` (3): no line with cos(alpha - phi_i) > ``MIN_COS_INCIDENCE`` at every beam was
  reachable (a beam would meet the line at grazing incidence or from behind).
"""

from __future__ import annotations

#: A fit is rejected when some beam meets its line at an incidence beyond acos(1e-4) ~ 89.994°
#: (a line through, or nearly through, the sensor: eq. 2 is singular there).
MIN_COS_INCIDENCE = 1e-4

FIT_OK = 0
FIT_NOT_CONVERGED = 1
FIT_DEGENERATE = 2
FIT_INVISIBLE = 3
